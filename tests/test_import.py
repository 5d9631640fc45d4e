"""lt-import: KITTI object, KITTI odometry / SemanticKITTI and nuScenes layouts -> datasets.

Synthetic layouts written by the test (toolkit.importers.synthetic) check the logic without real
data; the ../shared samples check it on real files and skip cleanly without them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import shared_path
from toolkit.dataset import FRAME_SPACING, open_dataset
from toolkit.importers import read_boxes, synthetic
from toolkit.geometry import kitti
from toolkit.io.las import read_points
from toolkit.label_maps import SEMANTICKITTI_TO_TRAIN_ID
from tools import import_ as tool


def _inside(box: dict, xyz: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Points inside an lt-boxes-1 box (gravity centre, l w h, yaw about +z) — the contract, coded here."""
    d = xyz - np.asarray(box["center"])
    c, s = np.cos(box["yaw"]), np.sin(box["yaw"])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    l, w, h = box["size"]
    return (np.abs(lx) <= l / 2 + margin) & (np.abs(ly) <= w / 2 + margin) & (np.abs(d[:, 2]) <= h / 2 + margin)


def _run(argv, capsys=None):
    return tool.run([str(a) for a in argv] + ["-q"])


# -- KITTI object ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def kitti_src(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti") / "training"
    return root, synthetic.write_kitti_object(root, frames=3, seed=1)


@pytest.fixture(scope="module")
def kitti_ds(kitti_src, tmp_path_factory):
    root, _ = kitti_src
    out = tmp_path_factory.mktemp("kds") / "ds"
    assert _run(["kitti-object", root, "--out", out]) == 0
    return out


def test_kitti_object_manifest_points_cameras(kitti_src, kitti_ds):
    root, facts = kitti_src
    ds = open_dataset(kitti_ds, deep=True)
    (c,) = ds.campaigns
    assert c.is_frames and c.labels_dir == kitti_ds / "labels" and c.boxes_path == kitti_ds / "boxes.json"
    assert [s.name for s in c.strips] == [f"{k}.laz" for k in facts]
    # two distinct calibrations over three frames: two cameras, sizes read from the images
    assert sorted(ds.cameras) == ["image_2", "image_2_1"]
    assert {(cam.width, cam.height, round(cam.fx, 2)) for cam in ds.cameras.values()} == {(124, 37, 70.7), (126, 38, 72.15)}
    for k, (im, (frame, f)) in enumerate(zip(c.images, facts.items())):
        assert im.path == (root / "image_2" / f"{frame}.png").resolve()     # referenced, not copied
        assert (ds.cameras[im.camera].width, ds.cameras[im.camera].height) == f["size"]
        assert im.time == k * FRAME_SPACING
        pts = read_points(c.strips[k])
        assert len(pts) == f["points"]
        assert np.all(pts["gps_time"] == k * FRAME_SPACING)
        raw = np.fromfile(root / "velodyne" / f"{frame}.bin", dtype="<f4").reshape(-1, 4)
        np.testing.assert_allclose(pts.xyz, raw[:, :3], atol=6e-4)          # 1 mm LAS quantisation
    assert not any(p.name.startswith(".lt-tmp") for p in kitti_ds.parent.iterdir())


def test_kitti_object_boxes_round_trip(kitti_src, kitti_ds):
    root, facts = kitti_src
    ds = open_dataset(kitti_ds)
    boxes = read_boxes(ds.campaigns[0].boxes_path)
    assert json.loads((kitti_ds / "boxes.json").read_text())["format"] == "lt-boxes-1"
    strips = [str(Path(s).relative_to(kitti_ds)) for s in ds.campaigns[0].strips]
    images = {str(im.path) for im in ds.campaigns[0].images}
    assert len(boxes) == 3 * len(facts)
    for frame, f in facts.items():
        strip = f"strips/{frame}.laz"
        assert strip in strips
        mine = [b for b in boxes if b["strip"] == strip]
        assert [b["category"] for b in mine] == ["Car", "Pedestrian", "DontCare"]
        assert [b["train_id"] for b in mine] == [13, 11, None]
        dc = mine[2]
        assert dc["center"] is None and dc["size"] is None and dc["bbox2d"] == [10.0, 5.0, 30.0, 20.0]
        assert all(b["image"] in images for b in mine)
        xyz = read_points(kitti_ds / strip).xyz
        calib = kitti.read_calib(root / "calib" / f"{frame}.txt")
        for b, (typ, loc, dims, ry, n, bbox) in zip(mine, f["objects"]):
            assert b["size"] == [dims[2], dims[1], dims[0]]                  # l, w, h
            assert b["bbox2d"] == list(bbox)
            # the same points as KITTI's own definition of the box (bottom centre, rotation_y in rect)
            obj = kitti.KittiObject(typ, 0, 0, 0, bbox, dims, loc, ry)
            theirs = kitti.points_in_box(xyz, obj, calib)
            ours = _inside(b, xyz)
            assert theirs.sum() >= n - 5 and (ours != theirs).sum() <= 3, (typ, theirs.sum(), (ours != theirs).sum())


def test_kitti_object_box_points_project_into_their_2d_rectangle(kitti_src, kitti_ds):
    """Calibration sanity: through the manifest's camera (not KITTI's matrices), the points of each
    3-D box land inside the 2-D rectangle KITTI's formula drew for it."""
    ds = open_dataset(kitti_ds)
    c = ds.campaigns[0]
    boxes = read_boxes(c.boxes_path)
    for k, im in enumerate(c.images):
        xyz = read_points(c.strips[k]).xyz
        cam = ds.cameras[im.camera]
        for b in boxes:
            if b["strip"] != f"strips/{c.strips[k].stem}.laz" or b["center"] is None:
                continue
            pts = xyz[_inside(b, xyz)]
            proj = cam.project(pts, cam.pose_at(c.trajectory, im.time))
            x1, y1, x2, y2 = b["bbox2d"]
            ok = proj.valid
            assert ok.mean() > 0.9
            inside = (proj.u[ok] >= x1 - 0.6) & (proj.u[ok] <= x2 + 0.6) & (proj.v[ok] >= y1 - 0.6) & (proj.v[ok] <= y2 + 0.6)
            assert inside.all(), (b["category"], inside.mean())


def test_kitti_frames_get_votes_only_from_their_own_image(kitti_src, kitti_ds, tmp_path):
    from tools import transfer

    ds = open_dataset(kitti_ds)
    c = ds.campaigns[0]
    # frame k's label image is all class k (road, sidewalk, building): a vote from another frame shows
    for k, im in enumerate(c.images):
        cam = ds.cameras[im.camera]
        Image.fromarray(np.full((cam.height, cam.width), k, np.uint8)).save(c.label_path_for(im))
    assert transfer.run(["--dataset", str(kitti_ds), "--out", str(tmp_path / "t"), "--occlusion", "none", "-q"]) == 0
    names = ["hist_road", "hist_sidewalk", "hist_building"]
    for k, strip in enumerate(c.strips):
        out = read_points(tmp_path / "t" / c.name / strip.name)
        seen = out["n_views"] > 0
        assert seen.sum() > 500
        assert (out[names[k]][seen] == 1).all()
        assert all((out[n] == 0).all() for j, n in enumerate(names) if j != k)
    # a window that reaches the next frame is refused, in one line
    assert transfer.run(["--dataset", str(kitti_ds), "--out", str(tmp_path / "t2"), "--time-window", "1500", "-q"]) == 2


def test_kitti_object_errors(kitti_src, tmp_path, capsys):
    root, _ = kitti_src
    out = tmp_path / "ds"
    assert _run(["kitti-object", root, "--out", out]) == 0
    assert _run(["kitti-object", root, "--out", out]) == 2
    assert "output exists already" in capsys.readouterr().err
    assert _run(["kitti-object", root, "--out", out, "--overwrite", "--frames", "000001"]) == 0
    assert len(open_dataset(out).campaigns[0].strips) == 1

    def broken(what):
        src = tmp_path / what / "training"
        synthetic.write_kitti_object(src, frames=2, seed=2)
        return src

    cases = {}
    src = broken("calib")
    (src / "calib" / "000001.txt").unlink()
    cases["calib"] = (src, "no calibration")
    src = broken("bin")
    with open(src / "velodyne" / "000000.bin", "ab") as fh:
        fh.write(b"\0" * 6)
    cases["bin"] = (src, "16-byte")
    src = broken("image")
    (src / "image_2" / "000001.png").write_bytes(b"not a png")
    cases["image"] = (src, "unreadable image")
    src = broken("nolabel")
    (src / "label_2" / "000000.txt").unlink()
    cases["nolabel"] = (src, "no label file")
    for what, (src, message) in cases.items():
        capsys.readouterr()
        target = tmp_path / f"out_{what}"
        assert _run(["kitti-object", src, "--out", target]) == 2, what
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0] and ";" in err[0], err
        assert not target.exists()
        assert not any(p.name.startswith(".lt-tmp") for p in tmp_path.iterdir())


def test_kitti_testing_split_without_label_2_has_no_boxes(tmp_path):
    synthetic.write_kitti_object(tmp_path / "testing", frames=2, labels=False)
    assert _run(["kitti-object", tmp_path / "testing", "--out", tmp_path / "ds"]) == 0
    ds = open_dataset(tmp_path / "ds", deep=True)
    assert ds.campaigns[0].boxes_path is None and not (tmp_path / "ds" / "boxes.json").exists()
    assert "boxes" not in ds.raw["campaigns"][0]


def test_read_calib_never_assumes_an_image_size(tmp_path):
    synthetic.write_kitti_object(tmp_path / "training", frames=1)
    calib = tmp_path / "training" / "calib" / "000000.txt"
    assert (kitti.read_calib(calib).camera.width, kitti.read_calib(calib).camera.height) == (124, 37)
    (tmp_path / "training" / "image_2" / "000000.png").unlink()
    with pytest.raises(kitti.InputError, match="image size unknown"):
        kitti.read_calib(calib)
    assert kitti.read_calib(calib, image_size=(10, 20)).camera.height == 20


# -- KITTI odometry / SemanticKITTI ---------------------------------------------------------------

def test_odometry_with_poses_is_one_trajectory_campaign(tmp_path):
    facts = synthetic.write_kitti_odometry(tmp_path / "00", scans=5, step=1.5)
    out = tmp_path / "ds"
    assert _run(["kitti-odometry", tmp_path / "00", "--out", out, "--scans-per-strip", "2"]) == 0
    ds = open_dataset(out, deep=True)
    (c,) = ds.campaigns
    assert not c.is_frames and c.ground_truth == "field:gt_label"
    assert len(c.strips) == 3 and len(c.images) == 5 and list(ds.cameras) == ["image_2"]
    np.testing.assert_allclose(c.trajectory.positions[:, 0], 1.5 * np.arange(5), atol=1e-6)
    np.testing.assert_allclose(c.trajectory.positions[:, 1:], 0, atol=1e-6)
    pts = [read_points(s) for s in c.strips]
    allpts = np.concatenate([p.xyz for p in pts])
    gt = np.concatenate([p["gt_label"] for p in pts])
    assert len(allpts) == sum(facts["points"])
    # the static wall lies at world x = 30 m in every scan (poses conjugated by Tr the right way round)
    wall = gt == 2
    np.testing.assert_allclose(allpts[wall, 0], facts["wall_x"], atol=2e-3)
    assert (gt[~wall] == 0).all()
    np.testing.assert_allclose(np.unique(np.concatenate([p["gps_time"] for p in pts])), 0.1 * np.arange(5), atol=1e-9)


def test_odometry_without_poses_is_frames(tmp_path):
    synthetic.write_kitti_odometry(tmp_path / "00", scans=3, poses=False, images=False)
    (tmp_path / "00" / "calib.txt").unlink()
    out = tmp_path / "ds"
    assert _run(["kitti-odometry", tmp_path / "00", "--out", out]) == 0
    ds = open_dataset(out)
    assert ds.campaigns[0].is_frames and not ds.cameras and len(ds.campaigns[0].strips) == 3
    t = [np.unique(read_points(s)["gps_time"]).tolist() for s in ds.campaigns[0].strips]
    assert t == [[0.0], [FRAME_SPACING], [2 * FRAME_SPACING]]


def test_odometry_errors(tmp_path, capsys):
    synthetic.write_kitti_odometry(tmp_path / "00", scans=2)
    (tmp_path / "00" / "calib.txt").unlink()
    assert _run(["kitti-odometry", tmp_path / "00", "--out", tmp_path / "ds"]) == 2
    assert "--calib" in capsys.readouterr().err
    synthetic.write_kitti_odometry(tmp_path / "01", scans=2)
    (tmp_path / "01" / "labels" / "000001.label").write_bytes(b"\0" * 8)
    assert _run(["kitti-odometry", tmp_path / "01", "--out", tmp_path / "ds"]) == 2
    assert "uint32 labels" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


@pytest.mark.shared_data
def test_semantickitti_sample_gt_label_is_the_table(tmp_path):
    src = shared_path("semantickitti_sample")
    out = tmp_path / "sk"
    assert _run(["kitti-odometry", src, "--calib", src / "calib_sequence00.txt", "--out", out]) == 0
    ds = open_dataset(out, deep=True)
    (c,) = ds.campaigns
    assert c.is_frames and c.ground_truth == "field:gt_label"
    counts = []
    for strip in c.strips:
        pts = read_points(strip)
        raw = np.fromfile(src / "labels" / f"{strip.stem}.label", dtype="<u4")
        expected = np.array([SEMANTICKITTI_TO_TRAIN_ID.get(int(v) & 0xFFFF, 255) for v in raw], dtype=np.uint8)
        np.testing.assert_array_equal(pts["gt_label"], expected)
        counts.append(len(pts))
        assert len(pts) == (src / "velodyne" / f"{strip.stem}.bin").stat().st_size // 16
    assert counts == [124_668, 124_605, 124_478]          # the sample's README


# -- nuScenes -------------------------------------------------------------------------------------

def test_nuscenes_synthetic_import(tmp_path):
    facts = synthetic.write_nuscenes(tmp_path / "nus")
    out = tmp_path / "ds"
    assert _run(["nuscenes", tmp_path / "nus", "--out", out]) == 0
    ds = open_dataset(out, deep=True)
    (c,) = ds.campaigns
    assert c.is_frames and sorted(ds.cameras) == ["CAM_BACK", "CAM_FRONT"]
    assert {n: (cam.width, cam.height) for n, cam in ds.cameras.items()} == facts["sizes"]
    pts = read_points(c.strips[0])
    assert len(pts) == facts["points"]
    boxes = read_boxes(c.boxes_path)
    assert [(b["category"], b["train_id"]) for b in boxes] == [("car", 13), ("pedestrian", 11)]
    for b, (_, centre, lwh, yaw, n) in zip(boxes, facts["boxes"]):
        assert b["strip"] == "strips/x__LIDAR_TOP__1.laz" and b["image"] is None and b["bbox2d"] is None
        np.testing.assert_allclose(b["center"], centre)
        assert b["size"] == list(lwh) and b["yaw"] == yaw
        assert _inside(b, pts.xyz).sum() == n


@pytest.mark.shared_data
def test_nuscenes_sample_import(tmp_path):
    from toolkit.geometry import nuscenes

    src = shared_path("nuscenes_sample")
    out = tmp_path / "nus"
    assert _run(["nuscenes", src, "--out", out]) == 0
    ds = open_dataset(out, deep=True)
    c = ds.campaigns[0]
    assert len(ds.cameras) == 6 and len(c.images) == 6
    pts = read_points(c.strips[0])
    assert len(pts) == 34_688
    boxes = read_boxes(c.boxes_path)
    assert len(boxes) == 69
    official = np.array([b.num_lidar_pts for b in nuscenes.read_boxes(src / "boxes.json")])
    ours = np.array([_inside(b, pts.xyz).sum() for b in boxes])
    assert np.mean(ours == official) >= 0.85          # as the reader's own test: boundary points aside
    rig = nuscenes.read_calib(src / "calib.json")
    for im in c.images:
        cam = ds.cameras[im.camera]
        assert (cam.width, cam.height) == Image.open(im.path).size
        ref = rig[im.camera]
        a = cam.project(pts.xyz, cam.pose_at(c.trajectory, im.time))
        b = ref.camera.project(pts.xyz, ref.pose)
        assert (a.valid == b.valid).mean() > 0.999
        np.testing.assert_allclose(a.u[a.valid & b.valid], b.u[a.valid & b.valid], atol=0.05)


# -- KITTI object sample --------------------------------------------------------------------------

@pytest.mark.shared_data
def test_kitti_object_sample_import(tmp_path):
    src = shared_path("kitti_object", "training")
    out = tmp_path / "k"
    assert _run(["kitti-object", src, "--out", out]) == 0
    ds = open_dataset(out, deep=True)
    c = ds.campaigns[0]
    # 000000 is fx 707.05 on 1224 x 370; 000001 and 000002 share fx 721.54 on 1242 x 375
    assert len(ds.cameras) == 2 and [im.camera for im in c.images] == ["image_2", "image_2_1", "image_2_1"]
    for im in c.images:
        cam = ds.cameras[im.camera]
        assert (cam.width, cam.height) == Image.open(im.path).size
    for k, im in enumerate(c.images):
        # the manifest's camera (orthonormalised rotation) reproduces KITTI's own projection formula
        xyz = read_points(c.strips[k]).xyz
        calib = kitti.read_calib(src / "calib" / f"{c.strips[k].stem}.txt")
        cam = ds.cameras[im.camera]
        proj = cam.project(xyz, cam.pose_at(c.trajectory, im.time))
        u, v, depth = calib.project_matrix(xyz)
        ok = proj.valid
        assert ok.sum() > 10_000
        assert np.abs(proj.u[ok] - u[ok]).max() < 0.05 and np.abs(proj.v[ok] - v[ok]).max() < 0.05
    boxes = read_boxes(c.boxes_path)
    assert sum(b["category"] == "DontCare" for b in boxes) == 4
    checked = 0
    for k, im in enumerate(c.images):
        xyz = read_points(c.strips[k]).xyz
        calib = kitti.read_calib(src / "calib" / f"{c.strips[k].stem}.txt")
        cam = ds.cameras[im.camera]
        objs = [o for o in kitti.read_labels(src / "label_2" / f"{c.strips[k].stem}.txt") if not o.is_dontcare]
        mine = [b for b in boxes if b["strip"] == f"strips/{c.strips[k].stem}.laz" and b["center"] is not None]
        for b, obj in zip(mine, objs):
            inside = _inside(b, xyz)
            theirs = kitti.points_in_box(xyz, obj, calib)
            assert (inside != theirs).sum() <= max(2, 0.02 * theirs.sum()), (b["category"], inside.sum(), theirs.sum())
            if inside.sum() < 10:
                continue
            proj = cam.project(xyz[inside], cam.pose_at(c.trajectory, im.time))
            x1, y1, x2, y2 = b["bbox2d"]
            ok = proj.valid
            share = np.mean((proj.u[ok] >= x1 - 2) & (proj.u[ok] <= x2 + 2) & (proj.v[ok] >= y1 - 2) & (proj.v[ok] <= y2 + 2))
            assert share > 0.97, (b["category"], share)
            checked += 1
    assert checked >= 3


# -- lt-info on .bin scans ------------------------------------------------------------------------

def test_info_reads_bin_scans(tmp_path, capsys):
    from tools import info

    facts = synthetic.write_kitti_object(tmp_path / "training", frames=1)
    scan = tmp_path / "training" / "velodyne" / "000000.bin"
    assert info.run([str(scan), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    raw = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    assert rep["points"] == facts["000000"]["points"] == len(raw)
    np.testing.assert_allclose(rep["bounds_min"], raw[:, :3].min(axis=0), rtol=1e-6)
    nus = synthetic.write_nuscenes(tmp_path / "nus")
    assert info.run([str(tmp_path / "nus" / "x__LIDAR_TOP__1.pcd.bin"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["points"] == nus["points"] and rep["features"] == 5 and rep["field_ranges"]["ring"][1] <= 31
    with open(scan, "ab") as fh:
        fh.write(b"\0" * 4)
    assert info.run([str(scan)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "16-byte" in err[0]


def test_lt_segment_writes_labels_where_the_import_expects_them(kitti_src, tmp_path):
    from tools import segment

    root, facts = kitti_src
    out = tmp_path / "ds"
    assert _run(["kitti-object", root, "--out", out]) == 0
    made = tmp_path / "made"
    made.mkdir()
    for frame, f in facts.items():
        Image.fromarray(np.full(f["size"][::-1], 13, np.uint8)).save(made / f"{frame}.png")
    assert segment.run(["--dataset", str(out), "--model", "labels", "--labels-from", str(made),
                        "--label-kind", "train_ids", "-q"]) == 0
    ds = open_dataset(out, deep=True)
    c = ds.campaigns[0]
    assert sorted(p.name for p in c.labels_dir.iterdir()) == [f"{k}.png" for k in facts]
    assert all(c.label_path_for(im).is_file() for im in c.images)


def test_align_and_occupancy_skip_frames_campaigns(kitti_ds, tmp_path, capsys, caplog):
    from tools import align, occupancy

    for tool_, name in ((align, "align"), (occupancy, "occupancy")):
        assert tool_.run(["--dataset", str(kitti_ds), "--out", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        # one error line naming the skipped frames, after the skip line of each frames campaign
        assert sum(line.startswith("error:") for line in err) == 1, err
        assert err[-1].startswith("error:") and "frames campaign(s) skipped" in err[-1], err
        assert any("single frames (no trajectory), skipped" in line for line in err[:-1]), err


# -- the stage as a library call -------------------------------------------------------------------

def test_importers_run_is_lt_import_without_argv(kitti_src, kitti_ds, tmp_path):
    """toolkit.importers.run writes the same dataset as lt-import (manifest, import.json, strips' points)
    and returns import.json's content; creation_date reaches every strip's LAS header."""
    import datetime

    from toolkit import importers
    from toolkit.errors import InputError, OutputExistsError
    from toolkit.io.las import LasSource

    root, _ = kitti_src
    day = datetime.date(2021, 6, 1)
    report = importers.run("kitti-object", root, tmp_path / "ds", creation_date=day)
    assert isinstance(report, importers.ImportReport) and Path(report.manifest) == tmp_path / "ds" / "dataset.toml"
    assert report.to_dict() == json.loads((kitti_ds / "import.json").read_text())
    assert (tmp_path / "ds" / "dataset.toml").read_bytes() == (kitti_ds / "dataset.toml").read_bytes()
    assert report.summary_line().startswith(f"wrote {report.manifest}; next: lt-segment --dataset")
    strips = sorted((kitti_ds / "strips").glob("*.laz"))
    assert len(strips) == 3
    for strip in strips:
        mine = tmp_path / "ds" / "strips" / strip.name
        assert LasSource(mine).header.creation_date == day != LasSource(strip).header.creation_date
        a, b = read_points(strip), read_points(mine)
        assert all(np.array_equal(a[n], b[n]) for n in a.field_names)
    one = importers.run("kitti-object", root, tmp_path / "one", importers.ImportOptions(frames=("000001",),
                                                                                       name="solo"))
    assert (one.content["frames"], one.content["name"]) == (1, "solo")
    with pytest.raises(OutputExistsError):
        importers.run("kitti-object", root, tmp_path / "one")
    with pytest.raises(InputError, match="unknown source format"):
        importers.run("kitti", root, tmp_path / "x")
