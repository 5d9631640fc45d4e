"""Label transfer: voxel pyramid, tracers, z-buffer, per-view votes, the streamed strip driver, lt-transfer.

Known answers come from exact geometry (a synthetic street whose label images are rendered by
casting one ray per pixel through the same analytic scene the scanner sampled), from an
independent brute-force occupancy walk, and from Open3D's RaycastingScene.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import strips_by_both_tracers

from toolkit.dataset import open_dataset
from toolkit.errors import InputError
from toolkit.geometry import Camera, Pose
from toolkit.histogram import HIST_MAX
from toolkit.io.images import write_label_image
from toolkit.io.las import LasSource, read_points, write_points
from toolkit.labels import CITYSCAPES, NUM_BINS
from toolkit.records import PointCloud
from toolkit.transfer.core import TransferOptions, View, add_pixel_votes, transfer_labels
from toolkit.transfer.occlusion import (Open3DTracer, exposed_faces, occluded, occluded_by_voxel, occluded_pyramid, pulled_back,
                                        segments_blocked_pyramid, zbuffer_visible)
from toolkit.transfer.strip import StripTask, transfer_strip
from toolkit.transfer.views import frustum_mask, time_slice
from toolkit.transfer.voxels import VoxelGrid, sorted_unique
from tools import transfer as tool

CAR, ROAD, BUILDING = CITYSCAPES.index("car"), CITYSCAPES.index("road"), CITYSCAPES.index("building")


# -- fixtures ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def transferred(street, tmp_path_factory) -> dict:
    """lt-transfer run in each occlusion mode over the street: mode -> report."""
    out = {}
    for mode in ("none", "zbuffer", "raytrace"):
        dest = tmp_path_factory.mktemp(f"out_{mode}")
        # the occlusion modes alone (the bleed guard, on by default, also keeps thing labels off what lies behind)
        assert tool.run(["--dataset", str(street), "--out", str(dest), "--occlusion", mode, "--bleed-px", "0", "-q",
                         "--overwrite"]) == 0
        out[mode] = json.loads((dest / "transfer.json").read_text())
        out[mode]["dir"] = dest
    return out


def box_surface(lo, hi, spacing, rng):
    """Points on the six faces of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = []
    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        nu = max(2, int((hi[u] - lo[u]) / spacing))
        nw = max(2, int((hi[w] - lo[w]) / spacing))
        gu, gw = np.meshgrid(np.linspace(lo[u], hi[u], nu), np.linspace(lo[w], hi[w], nw))
        for side in (lo[axis], hi[axis]):
            p = np.zeros((gu.size, 3))
            p[:, axis], p[:, u], p[:, w] = side, gu.ravel(), gw.ravel()
            pts.append(p)
    return np.concatenate(pts) + rng.normal(0, 0.003, (sum(len(p) for p in pts), 3))


def brute_blocked(grid: VoxelGrid, a: np.ndarray, b: np.ndarray, step: float = 0.002) -> bool:
    """Independent answer: sample the segment densely and look each sample up in the sorted keys."""
    n = int(np.linalg.norm(b - a) / step) + 2
    line = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    ijk = np.floor((line - grid.origin) / grid.voxel_size).astype(np.int64)
    occupied = {tuple(c) for c in grid.cells0().tolist()}
    return any(tuple(c) in occupied for c in ijk.tolist())


# -- voxel grid --------------------------------------------------------------------------------------
def test_voxel_grid_levels_are_unions_of_children(rng):
    pts = rng.uniform(-3, 3, (5000, 3))
    grid = VoxelGrid.from_points(pts, 0.1, origin=np.full(3, -3.2), levels=3)
    ijk = np.floor((pts + 3.2) / 0.1).astype(np.int64)
    truth = {tuple(c) for c in ijk.tolist()}
    assert grid.counts[0] == len(truth) == len(grid.cells0())
    assert {tuple(c) for c in grid.cells0().tolist()} == truth
    for level in range(1, 4):
        parents = {tuple(c) for c in (ijk >> level).tolist()}
        assert grid.counts[level] == len(parents)
    probe = rng.uniform(-3.5, 3.5, (4000, 3))
    pijk = np.floor((probe + 3.2) / 0.1).astype(np.int64)
    expect = np.array([tuple(c) in truth for c in pijk.tolist()])
    assert expect.any() and not expect.all()
    np.testing.assert_array_equal(grid.occupied(probe), expect)
    level2 = {tuple(p) for p in (ijk >> 2).tolist()}
    np.testing.assert_array_equal(grid.occupied(probe, level=2), [tuple(c) in level2 for c in (pijk >> 2).tolist()])


def test_sorted_unique_matches_numpy(rng):
    a = rng.integers(-50, 50, 1000)
    np.testing.assert_array_equal(sorted_unique(a), np.unique(a))


def test_voxel_grid_refuses_points_beyond_key_range():
    with pytest.raises(InputError, match="km from the grid origin"):
        VoxelGrid.from_points(np.array([[0.0, 0, 0], [1e6, 0, 0]]), 0.1, origin=np.zeros(3))


# -- tracers -----------------------------------------------------------------------------------------
def test_pyramid_tracer_matches_brute_force_walk(rng):
    pts = np.concatenate([box_surface([1, -1, 0], [2, 1, 2], 0.05, rng),
                          box_surface([-2, 0.5, 0], [-1.4, 3, 1], 0.05, rng)])
    grid = VoxelGrid.from_points(pts, 0.1, levels=4)
    starts = rng.uniform(-4, 4, (100, 3))
    end = np.array([0.1, -0.2, 1.1])
    fast = segments_blocked_pyramid(grid, starts, end)
    slow = np.array([brute_blocked(grid, s, end) for s in starts])
    assert 10 < slow.sum() < 90          # both outcomes are exercised
    assert (fast == slow).mean() >= 0.99  # a sample step can still miss a corner a ray only grazes


def boxes_on_plane(rng, plane_points: int, box_spacing: float) -> np.ndarray:
    """A noisy 20 m plane with 15 random boxes standing on or above it (box faces sampled every ``box_spacing`` m)."""
    parts = [np.stack([rng.uniform(-10, 10, plane_points), rng.uniform(-10, 10, plane_points),
                       rng.normal(0, 0.01, plane_points)], 1)]
    for _ in range(15):
        c = rng.uniform(-8, 8, 3)
        c[2] = rng.uniform(0.5, 2.0)
        s = rng.uniform(0.4, 3.0, 3)
        parts.append(box_surface(c - s / 2, c + s / 2, box_spacing, rng))
    return np.concatenate(parts)


@pytest.mark.parametrize("far_level", [0, 1])
def test_pyramid_and_open3d_agree(rng, far_level):
    pytest.importorskip("open3d")
    pts = boxes_on_plane(rng, 30000, 0.12)   # sparse: leaves gaps between samples
    grid = VoxelGrid.from_points(pts, 0.1, levels=5)
    centre = np.array([0.4, -0.3, 2.4])
    q = pts[rng.choice(len(pts), 10000, replace=False)]
    ours = occluded_pyramid(grid, q, centre, 0.2, 0.03, far_level, 1.0)
    ref = Open3DTracer(grid, offset=centre, far_level=far_level).occluded(q, centre, 0.2, 0.03, near=1.0)
    assert 0.1 < ours.mean() < 0.9
    assert (ours == ref).mean() >= 0.999


def test_exposed_faces_of_a_solid_block():
    ijk = np.stack(np.meshgrid(np.arange(3), np.arange(3), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    grid = VoxelGrid.from_cells(ijk, 0.1, np.zeros(3), levels=2)
    verts, tris = exposed_faces(grid)
    assert len(tris) == 6 * 9 * 2            # only the 54 outer faces, none between voxels
    np.testing.assert_allclose(verts.min(0), 0.0, atol=1e-6)
    np.testing.assert_allclose(verts.max(0), 0.3, atol=1e-6)


def test_pull_back_excludes_own_voxel_and_short_segments():
    pts = np.array([[0.05, 0.05, 0.05], [0.0, 0.0, 0.1]])
    starts, ends, ok = pulled_back(pts, np.array([0.0, 0.0, 0.0]), 0.2, 0.0)
    assert ok.tolist() == [False, False]
    grid = VoxelGrid.from_points(np.array([[5.05, 0.05, 0.05]]), 0.1, origin=np.zeros(3))
    # A point on the only occupied voxel, seen from 3 m away: its own voxel never hides it.
    assert occluded_pyramid(grid, np.array([[5.05, 0.05, 0.05]]), np.array([2.0, 0.05, 0.05]), 0.2).tolist() == [False]
    # ... but it hides a point behind it.
    assert occluded_pyramid(grid, np.array([[7.05, 0.05, 0.05]]), np.array([2.0, 0.05, 0.05]), 0.2).tolist() == [True]


def test_zbuffer_hides_far_point_behind_near_one():
    u = np.array([10.0, 10.4, 30.0])
    v = np.array([10.0, 10.2, 30.0])
    depth = np.array([5.0, 9.0, 9.0])
    vis = zbuffer_visible(u, v, depth, np.arange(3), np.arange(3), 64, 48, focal=50.0, footprint=0.1)
    assert vis.tolist() == [True, False, True]


# -- views and votes ---------------------------------------------------------------------------------
def test_time_slice_and_frustum():
    assert time_slice(np.arange(10.0), 4.0, 1.5) == (3, 6)
    assert time_slice(np.arange(10.0), 4.0, None) == (0, 10)
    cam = Camera("c", 100, 80, 50.0, 50.0, 49.5, 39.5)
    pts = np.array([[0, 0, 10.0], [0, 0, -10.0], [30, 0, 10.0], [0, 0, 200.0], [10.5, 0, 10.0]])
    assert frustum_mask(pts, cam, Pose.identity(), far=80.0).tolist() == [True, False, False, False, False]
    # x/z = 1.05 lies 0.5 m outside the image edge x/z = 1 at z = 10: a 1 m margin takes it in.
    assert frustum_mask(pts, cam, Pose.identity(), far=80.0, margin=1.0)[4]


def test_votes_saturate_and_land_in_the_pixel_bin():
    hist = np.zeros((2, NUM_BINS), dtype=np.uint16)
    hist[0, 5] = HIST_MAX
    labels = np.zeros((4, 4), dtype=np.uint8)
    labels[1, 2] = 5
    labels[3, 0] = 13
    add_pixel_votes(hist, np.array([0, 1]), np.array([2.2, -0.4]), np.array([0.6, 2.7]), labels)
    assert hist[0, 5] == HIST_MAX and hist[1, 13] == 1 and hist.sum(dtype=np.int64) == HIST_MAX + 1


def _wall_and_box_scene():
    """A wall (building) at z = 20 with a box (car) in front of its centre; a camera at the origin."""
    cam = Camera("c", 160, 120, 100.0, 100.0, 79.5, 59.5)
    gx, gy = np.meshgrid(np.arange(-8, 8, 0.05), np.arange(-6, 6, 0.05))
    wall = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 20.0)], 1)
    bx, by = np.meshgrid(np.arange(-1, 1, 0.05), np.arange(-1, 1, 0.05))
    front = np.stack([bx.ravel(), by.ravel(), np.full(bx.size, 10.0)], 1)
    pts = np.concatenate([wall, front])
    truth = np.r_[np.full(len(wall), BUILDING), np.full(len(front), CAR)]
    # Exact label image: the box covers |x/z|, |y/z| < 0.1 -> pixels within 10 px of the centre.
    rr, cc = np.mgrid[0:120, 0:160]
    labels = np.where((np.abs(cc - 79.5) < 10) & (np.abs(rr - 59.5) < 10), CAR, BUILDING).astype(np.uint8)
    return cam, pts, truth, labels


@pytest.mark.parametrize("mode", ["raytrace", "zbuffer"])
def test_occlusion_keeps_box_label_off_the_wall(mode):
    cam, pts, truth, labels = _wall_and_box_scene()
    # the occlusion alone: the bleed guard (on by default) would keep the box's label off the wall too
    none = transfer_labels(pts, [(cam, Pose.identity(), labels)], occlusion="none", bleed_px=0)
    hist = transfer_labels(pts, [(cam, Pose.identity(), labels)], occlusion=mode, bleed_px=0)
    assert (transfer_labels(pts, [(cam, Pose.identity(), labels)], occlusion="none")[len(pts) - 1600:].sum(1) > 0).all()
    seen_none = none.sum(1) > 0
    seen = hist.sum(1) > 0
    wrong_none = ((none.argmax(1) != truth) & seen_none).sum()
    wrong = ((hist.argmax(1) != truth) & seen).sum()
    assert wrong_none > 500                    # without occlusion the wall behind the box turns "car"
    assert wrong < 0.05 * wrong_none
    assert seen[truth == CAR].all()            # the box itself stays visible


def test_two_overlapping_cameras_give_two_votes():
    cam = Camera("c", 100, 80, 60.0, 60.0, 49.5, 39.5)
    labels = np.full((80, 100), ROAD, dtype=np.uint8)
    pts = np.array([[0.0, 0.0, 10.0], [-12.0, 0.0, 10.0], [12.0, 0.0, 10.0]])
    yaw = np.radians(30)   # half the field of view is 39.8 deg: the centre point is in both
    left = Pose(np.array([[np.cos(yaw), 0, -np.sin(yaw)], [0, 1, 0], [np.sin(yaw), 0, np.cos(yaw)]]), np.zeros(3))
    right = Pose(left.R.T.copy(), np.zeros(3))
    hist = transfer_labels(pts, [(cam, left, labels), (cam, right, labels)], occlusion="raytrace")
    assert hist[:, ROAD].tolist() == [2, 1, 1]


def test_time_window_limits_candidates():
    cam = Camera("c", 100, 80, 60.0, 60.0, 49.5, 39.5)
    labels = np.full((80, 100), ROAD, dtype=np.uint8)
    pts = np.array([[0.0, 0.0, 10.0], [0.1, 0.0, 12.0], [0.0, 0.1, 14.0]])
    times = np.array([100.0, 105.0, 90.0])
    hist = transfer_labels(pts, [View(cam, Pose.identity(), labels, time=101.0)], occlusion="none",
                           times=times, time_window=3.0)
    assert hist[:, ROAD].tolist() == [1, 0, 0]


def test_view_rejects_bad_label_images():
    cam = Camera("c", 100, 80, 60.0, 60.0, 49.5, 39.5)
    with pytest.raises(InputError, match="100x80"):
        View(cam, Pose.identity(), np.zeros((50, 60), np.uint8))
    with pytest.raises(InputError, match="outside 0..19"):
        View(cam, Pose.identity(), np.full((80, 100), 255, np.uint8))


def test_soft_histograms_sum_probabilities():
    cam = Camera("c", 20, 10, 10.0, 10.0, 9.5, 4.5)
    probs = np.zeros((10, 20, NUM_BINS), dtype=np.float16)
    probs[..., ROAD] = 0.75
    probs[..., CAR] = 0.25
    pts = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0]])
    hist, phist = transfer_labels(pts, [(cam, Pose.identity(), probs), (cam, Pose.identity(), probs)],
                                  occlusion="none", soft=True)
    assert hist[0, ROAD] == 2 and hist[1].sum() == 0
    np.testing.assert_allclose(phist[0, [ROAD, CAR]], [1.5, 0.5])
    assert phist[1].sum() == 0


# -- the strip driver and the tool ------------------------------------------------------------------
def test_raytrace_accuracy_and_ordering_of_modes(transferred):
    acc = {m: r["total"]["gt_accuracy_seen"] for m, r in transferred.items()}
    assert acc["raytrace"] >= 0.97
    assert acc["raytrace"] > acc["none"] + 0.02
    assert acc["zbuffer"] > acc["none"] + 0.02
    assert transferred["raytrace"]["total"]["seen_share"] > 0.8


def test_output_strip_keeps_fields_and_adds_results(street, transferred):
    ds = open_dataset(street)
    src = read_points(ds.campaigns[0].strips[0])
    out = read_points(transferred["raytrace"]["dir"] / "c0" / "strip_000.laz")
    assert len(out) == len(src)
    for name in ("x", "y", "z", "gps_time", "intensity", "gt_label"):
        np.testing.assert_allclose(out[name], src[name])
    hist = out.histogram()
    assert (out["n_views"] == hist.sum(1)).all()
    assert ((out["n_views"] == 0) == (out["never_seen"] == 1)).all()
    seen = out["n_views"] > 0
    assert (out["label"][seen] == hist[seen, :19].argmax(1)).all()
    assert (out["campaign_id"] == 0).all()
    assert set(s["strip"] for s in transferred["raytrace"]["strips"]) == {"strip_000.laz", "strip_001.laz"}


def test_streaming_matches_whole_strip_and_unsorted_input(street, tmp_path):
    ds = open_dataset(street)
    opts = TransferOptions()
    ref = transfer_strip(StripTask(str(ds.path), 0, 0, str(tmp_path / "a.laz"), opts))
    small = transfer_strip(StripTask(str(ds.path), 0, 0, str(tmp_path / "b.laz"),
                                     TransferOptions(chunk_size=3000, time_window=0.3)))
    assert ref["mode"] == small["mode"] == "streamed"
    assert small["window_peak_points"] < 0.6 * small["points"]     # memory bounded by the window
    transfer_strip(StripTask(str(ds.path), 0, 0, str(tmp_path / "c.laz"), TransferOptions(time_window=0.3)))
    np.testing.assert_array_equal(read_points(tmp_path / "b.laz").histogram(), read_points(tmp_path / "c.laz").histogram())
    a = read_points(tmp_path / "a.laz")
    # The same strip shuffled: read whole, sorted, written back in its own order, same votes.
    shuffled_dir = tmp_path / "shuffled"
    shutil.copytree(street, shuffled_dir)
    src = read_points(shuffled_dir / "c0" / "strip_000.laz")
    perm = np.random.default_rng(0).permutation(len(src))
    write_points(shuffled_dir / "c0" / "strip_000.laz", src[perm], overwrite=True, offset=[-20.0, -20.0, 0.0])
    res = transfer_strip(StripTask(str(shuffled_dir / "dataset.toml"), 0, 0, str(tmp_path / "d.laz"), opts))
    assert res["mode"].startswith("whole")
    np.testing.assert_array_equal(read_points(tmp_path / "d.laz").histogram(), a.histogram()[perm])


def test_open3d_tracer_gives_the_same_strip(street, tmp_path):
    pytest.importorskip("open3d")
    (a, b), (ha, hb) = strips_by_both_tracers(street, 1, tmp_path)
    assert abs(a["occluded"] - b["occluded"]) <= 0.001 * a["in_image"]
    assert (ha == hb).all(axis=1).mean() >= 0.995


def _copy(street, tmp_path) -> Path:
    dest = tmp_path / "ds"
    shutil.copytree(street, dest)
    return dest


def _run_error(ds_dir, tmp_path, capsys, *extra) -> str:
    rc = tool.run(["--dataset", str(ds_dir), "--out", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ")
    return err[0]


def test_bad_input_missing_image(street, tmp_path, capsys):
    ds = _copy(street, tmp_path)
    (ds / "c0" / "images" / "front_0002.png").unlink()
    assert "front_0002.png is listed but missing" in _run_error(ds, tmp_path, capsys)


def test_bad_input_exposure_outside_trajectory(street, tmp_path, capsys):
    ds = _copy(street, tmp_path)
    csv = ds / "c0" / "images.csv"
    lines = csv.read_text().splitlines()
    name, cam, _ = lines[3].split(",")
    lines[3] = f"{name},{cam},5000.0"
    csv.write_text("\n".join(lines) + "\n")
    line = _run_error(ds, tmp_path, capsys)
    assert "row 4" in line and "outside the trajectory" in line


@pytest.mark.parametrize("problem", ["size", "ids"])
def test_bad_input_label_image(street, tmp_path, capsys, problem):
    ds = _copy(street, tmp_path)
    path = ds / "c0" / "labels" / "rear_0001.png"
    if problem == "size":
        write_label_image(path, np.zeros((50, 60), np.uint8))
        assert "60x50" in _run_error(ds, tmp_path, capsys)
    else:
        write_label_image(path, np.full((96, 128), 40, np.uint8))
        assert "outside the label set" in _run_error(ds, tmp_path, capsys)


def test_ground_truth_directory_must_match_point_count(street, tmp_path, capsys):
    ds = _copy(street, tmp_path)
    (ds / "gt").mkdir()
    src = read_points(ds / "c0" / "strip_000.laz")
    write_points(ds / "gt" / "strip_000.laz", src[:100], overwrite=True)
    write_points(ds / "gt" / "strip_001.laz", read_points(ds / "c0" / "strip_001.laz"), overwrite=True)
    toml = ds / "dataset.toml"
    toml.write_text(toml.read_text().replace('ground_truth = "field:gt_label"', 'ground_truth = "gt"'))
    line = _run_error(ds, tmp_path, capsys)
    assert "ground truth has 100 points" in line


def test_soft_transfer_through_the_tool(street, tmp_path):
    ds = _copy(street, tmp_path)
    from toolkit.io.images import read_label_image
    for png in (ds / "c0" / "labels").glob("*.png"):
        bins = read_label_image(png)
        probs = np.zeros(bins.shape + (NUM_BINS,), np.float16)
        np.put_along_axis(probs, bins[..., None].astype(np.intp), 1.0, axis=2)
        np.save(png.with_suffix(".npy"), probs)
    out = tmp_path / "out"
    assert tool.run(["--dataset", str(ds), "--out", str(out), "--soft", "-q"]) == 0
    pc = read_points(out / "c0" / "strip_001.laz")
    phist = np.stack([pc["p" + n] for n in CITYSCAPES.field_names], 1)
    np.testing.assert_allclose(phist, pc.histogram().astype(np.float32))
    assert LasSource(out / "c0" / "strip_001.laz").point_count == len(pc)


def test_ground_truth_directory_gives_the_same_accuracy_as_the_field(street, transferred, tmp_path):
    """The manifest's ground truth as a directory of LAS files (one per strip, ``gt_label`` 1:1 in
    point order) instead of a field of the strips: the strips here carry a *wrong* ``gt_label``
    (everything road), so only the directory can give the right figure."""
    ds = _copy(street, tmp_path)
    (ds / "gt").mkdir()
    truth = {}
    for strip in sorted((ds / "c0").glob("strip_*.laz")):
        src = read_points(strip)
        truth[strip.name] = np.asarray(src["gt_label"]).copy()
        gt_only = PointCloud.from_fields(x=src["x"], y=src["y"], z=src["z"], gps_time=src["gps_time"],
                                         gt_label=src["gt_label"])
        write_points(ds / "gt" / strip.name, gt_only, overwrite=True, offset=[-20.0, -20.0, 0.0])
        fake = src.with_fields(gt_label=np.full(len(src), ROAD, dtype=np.uint8))
        write_points(strip, fake, overwrite=True, offset=[-20.0, -20.0, 0.0])
    toml = ds / "dataset.toml"
    toml.write_text(toml.read_text().replace('ground_truth = "field:gt_label"', 'ground_truth = "gt"'))
    assert open_dataset(ds).campaigns[0].ground_truth_path(Path("strip_000.laz")) == ds / "gt" / "strip_000.laz"
    out = tmp_path / "out"
    assert tool.run(["--dataset", str(ds), "--out", str(out), "--occlusion", "raytrace", "--bleed-px", "0", "-q"]) == 0
    report = json.loads((out / "transfer.json").read_text())           # the fixture's options
    ok = correct = 0
    for s in report["strips"]:
        pc = read_points(out / "c0" / s["strip"])
        gt = truth[s["strip"]]
        np.testing.assert_array_equal(pc["gt_label"], gt)        # the directory's labels, not the strip's
        seen = (pc["n_views"] > 0) & (gt != 255) & (pc["label"] != 255)
        ok += int(seen.sum())
        correct += int((pc["label"][seen] == gt[seen]).sum())
        assert s["gt_points_seen"] == int(seen.sum())
    # Independent figure from the written labels and the truth; the field form's run agrees.
    assert report["total"]["gt_accuracy_seen"] == pytest.approx(correct / ok, abs=1e-12)
    assert report["total"]["gt_accuracy_seen"] == pytest.approx(transferred["raytrace"]["total"]["gt_accuracy_seen"],
                                                                abs=1e-12)
    assert report["total"]["gt_accuracy_seen"] >= 0.97


# -- fused projection + vote, per-voxel probes ---------------------------------------------------------
def test_fused_project_votes_match_project_then_vote(rng):
    cam = Camera("c", 320, 240, 250.0, 260.0, 159.5, 119.5, (-0.12, 0.03, 0.001, -0.0005, 0.002))
    pose = Pose(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), np.array([1.0, 2.0, 1.5]))
    pts = np.column_stack([rng.uniform(-5, 60, 50_000), rng.uniform(-30, 30, 50_000), rng.uniform(-5, 8, 50_000)])
    labels = rng.integers(0, NUM_BINS, (240, 320)).astype(np.uint8)
    proj = cam.project(pts, pose)
    keep = proj.valid & (proj.depth >= 0.5) & (proj.depth <= 40.0)
    assert 1000 < keep.sum() < len(pts) - 1000                 # every test exercised both ways
    expect = np.zeros((len(pts), NUM_BINS), np.uint16)
    add_pixel_votes(expect, np.flatnonzero(keep), proj.u, proj.v, labels)
    hist = np.zeros_like(expect)
    assert cam.project_votes(pts, pose, labels, hist, 0.5, 40.0) == keep.sum()
    np.testing.assert_array_equal(hist, expect)
    # A subset by index, votes landing in mapped rows (as the transfer's candidates do).
    index = np.sort(rng.choice(len(pts), 20_000, replace=False))
    rows = rng.permutation(len(pts))
    hist = np.zeros_like(expect)
    cam.project_votes(pts, pose, labels, hist, 0.5, 40.0, index=index, rows=rows)
    sub = np.zeros_like(expect)
    sel = index[keep[index]]
    add_pixel_votes(sub, sel, proj.u, proj.v, labels)
    np.testing.assert_array_equal(hist[rows], sub)
    with pytest.raises(InputError, match="label image"):
        cam.project_votes(pts, pose, labels[:10], hist)


def test_per_voxel_probes_agree_with_tracing_every_point(rng):
    pts = boxes_on_plane(rng, 60000, 0.03)   # dense: several points per voxel
    grid = VoxelGrid.from_points(pts, 0.1, levels=5)
    centre = np.array([0.4, -0.3, 2.4])
    calls = []

    def trace(p):
        calls.append(len(p))
        return occluded_pyramid(grid, p, centre, 0.2, 0.03, 2, 2.0)

    every = trace(pts)
    calls.clear()
    probed = occluded_by_voxel(grid, pts, trace)
    assert 0.1 < every.mean() < 0.9
    # An adversarial scene (boxes over a noisy plane, grazing rays everywhere): 99.5 % measured
    # here; the bench street (lt-bench transfer_vs_naive, extra.decision_agreement) gives more.
    assert (probed == every).mean() >= 0.99
    assert sum(calls) < 0.6 * len(pts)            # far fewer rays than points
    # The transfer's switch: the same probes in one compiled pass, per voxel and per 40 cm cell.
    for level in (0, 2):
        fast = occluded(grid, pts, centre, 0.2, 0.03, "pyramid", 2, 2.0, per_voxel=True, group_level=level)
        assert (fast == every).mean() >= 0.99, level
    from toolkit.transfer.occlusion import occluded_pyramid_grouped
    _, traced_alone = occluded_pyramid_grouped(grid, pts, centre, 0.2, 0.03, 2, 2.0, group_level=2, probes=6,
                                               return_refined=True)
    assert traced_alone < 0.6


def test_per_voxel_probes_trace_every_point_of_a_voxel_they_split():
    # One occupied voxel hides the upper half of a voxel behind it: probes disagree, all are traced.
    grid = VoxelGrid.from_cells(np.array([[50, 0, 1]]), 0.1, np.zeros(3), levels=2)
    centre = np.array([2.0, 0.05, 0.25])         # rays from z < 0.151 at x = 8.05 meet it at x = 5.05
    behind = np.array([[8.05, 0.05, z] for z in (0.101, 0.13, 0.16, 0.199, 0.115, 0.185)])

    def trace(p):
        return occluded_pyramid(grid, p, centre, 0.2)

    every = trace(behind)
    assert every.any() and not every.all()
    np.testing.assert_array_equal(occluded_by_voxel(grid, behind, trace), every)
    from toolkit.transfer.occlusion import occluded_pyramid_grouped
    many = np.concatenate([behind, behind + [0.0, 0.02, 0.0]])       # > 6 points: probes, then all traced
    for level, probes in ((0, 2), (2, 6)):
        got, alone = occluded_pyramid_grouped(grid, many, centre, 0.2, group_level=level, probes=probes,
                                              return_refined=True)
        np.testing.assert_array_equal(got, trace(many))
        assert alone == 1.0
