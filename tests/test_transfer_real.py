"""Label transfer on the real KITTI and nuScenes frames in ../shared/data (skipped without them).

Known answers: the datasets' own projection formulas (KITTI's P2 · R0_rect · Tr_velo_to_cam,
nuScenes' K · lidar2cam) for which points each camera sees; Open3D for the tracer; the KITTI
pedestrian box for the transferred class.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_path
from toolkit.geometry import kitti, nuscenes
from toolkit.io.images import read_label_image, write_label_image
from toolkit.io.las import read_points
from toolkit.labels import CITYSCAPES
from toolkit.transfer.core import TransferOptions, transfer_labels
from toolkit.transfer.frames import write_frame_dataset
from toolkit.transfer.occlusion import Open3DTracer, occluded_pyramid
from toolkit.transfer.voxels import VoxelGrid
from tools import transfer as tool

pytestmark = pytest.mark.shared_data
PERSON = CITYSCAPES.index("person")


@pytest.fixture(scope="module")
def kitti_frame():
    root = shared_path("kitti_object", "training")
    frame = kitti.frames(root)[0]
    cal = kitti.read_calib(frame.calib)
    label_png = shared_path("espnet_cityscapes", "reference", "kitti_000000__decoder_q8.png")
    labels = read_label_image(label_png, (cal.camera.width, cal.camera.height))
    return frame, kitti.read_velodyne(frame.velodyne), cal, labels, label_png


@pytest.fixture(scope="module")
def nuscenes_rig():
    calib = shared_path("nuscenes_sample", "calib.json")
    return nuscenes.read_calib(calib), nuscenes.read_sweep(nuscenes.sweep_path(calib)), json.loads(calib.read_text())


def test_kitti_votes_where_kittis_formula_puts_points_in_the_image(kitti_frame):
    frame, pc, cal, labels, _ = kitti_frame
    # the bleed guard (a vote filter after projection) is off: this checks the projection alone
    hist = transfer_labels(pc.xyz, [(cal.camera, cal.pose, labels)], occlusion="none", bleed_px=0)
    u, v, depth = cal.project_matrix(pc.xyz)
    w, h = cal.camera.width, cal.camera.height
    inside = (depth >= 0.5) & (depth <= 80) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    assert inside.sum() > 10_000
    assert (hist.sum(1) == inside).mean() > 0.9999          # one view: one vote exactly where KITTI says
    col = np.floor(u[inside] + 0.5).astype(int)
    row = np.floor(v[inside] + 0.5).astype(int)
    agree = hist[inside].argmax(1) == labels[row, col]
    assert agree.mean() > 0.999


def test_kitti_raytrace_tracers_agree_and_pedestrian_is_person(kitti_frame):
    pytest.importorskip("open3d")
    frame, pc, cal, labels, _ = kitti_frame
    xyz = pc.xyz
    grid = VoxelGrid.from_points(xyz, 0.1, levels=5)
    p = cal.camera.project(xyz, cal.pose)
    q = xyz[p.valid & (p.depth >= 0.5) & (p.depth <= 80)]
    ours = occluded_pyramid(grid, q, cal.pose.t, 0.2, 0.03, 2, 2.0)
    ref = Open3DTracer(grid, cal.pose.t, far_level=2).occluded(q, cal.pose.t, 0.2, 0.03, near=2.0)
    assert 0.05 < ours.mean() < 0.6
    assert (ours == ref).mean() >= 0.999
    hist = transfer_labels(xyz, [(cal.camera, cal.pose, labels)], occlusion="raytrace")
    ped = [o for o in kitti.read_labels(frame.labels) if o.type == "Pedestrian"][0]
    inside = kitti.points_in_box(xyz, ped, cal)
    seen = hist[inside].sum(1) > 0
    assert seen.sum() > 100
    assert (hist[inside][seen].argmax(1) == PERSON).mean() > 0.7


def _independent_in_image(raw: dict, name: str, xyz: np.ndarray) -> np.ndarray:
    cam = raw["cameras"][name]
    K, T = np.asarray(cam["cam2img"]), np.asarray(cam["lidar2cam"])
    c = xyz @ T[:3, :3].T + T[:3, 3]
    pix = c @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = pix[:, 0] / pix[:, 2], pix[:, 1] / pix[:, 2]
    return (c[:, 2] >= 0.5) & (c[:, 2] <= 80) & (u >= -0.5) & (u < 1599.5) & (v >= -0.5) & (v < 899.5)


def test_nuscenes_overlapping_cameras_give_two_votes(nuscenes_rig):
    cams, sweep, raw = nuscenes_rig
    xyz = sweep.xyz
    names = list(cams)
    # Each camera labels everything with its own class, so a point's bins say which cameras saw it.
    views = [(cams[n].camera, cams[n].pose, np.full((900, 1600), i, np.uint8)) for i, n in enumerate(names)]
    hist = transfer_labels(xyz, views, occlusion="none")
    expect = np.stack([_independent_in_image(raw, n, xyz) for n in names], 1)
    np.testing.assert_array_equal(hist[:, :len(names)] > 0, expect)
    counts = np.bincount(hist.sum(1), minlength=3)
    assert counts[2] > 1500 and counts[1] > 15_000          # README: ~1.9 k in two cameras, ~18.3 k in one
    two = hist.sum(1) == 2
    assert ((hist[two] > 0).sum(1) == 2).all()             # two votes from two different cameras


def test_nuscenes_raytrace_needs_the_camera_margin_and_tracers_agree(nuscenes_rig):
    pytest.importorskip("open3d")
    cams, sweep, raw = nuscenes_rig
    xyz = sweep.xyz
    views = [(c.camera, c.pose, np.full((900, 1600), i, np.uint8)) for i, c in enumerate(cams.values())]
    # The sweep holds the ego car around the cameras: without a camera margin it hides everything.
    blind = transfer_labels(xyz, views, occlusion="raytrace", ego_margin=False)
    seen = transfer_labels(xyz, views, occlusion="raytrace", camera_margin=1.5)
    assert (blind.sum(1) > 0).sum() < 0.5 * (seen.sum(1) > 0).sum()
    assert (seen.sum(1) == 2).sum() > 1000
    grid = VoxelGrid.from_points(xyz, 0.1, levels=5)
    for c in cams.values():
        p = c.camera.project(xyz, c.pose)
        q = xyz[p.valid & (p.depth >= 0.5) & (p.depth <= 80)]
        ours = occluded_pyramid(grid, q, c.pose.t, 0.2, 0.03, 2, 2.0, 1.5)
        ref = Open3DTracer(grid, c.pose.t, far_level=2).occluded(q, c.pose.t, 0.2, 0.03, 2.0, 1.5)
        assert (ours == ref).mean() >= 0.999


def test_nuscenes_keyframe_gets_its_coverage_without_a_hand_set_camera_margin(nuscenes_rig):
    """The default derives each camera's margin from the sweep (the ego body around it): the
    keyframe's coverage (in-image points within range that got a vote) is that of the hand-set
    1.5 m, where without a margin the body hides most of it."""
    from toolkit.transfer.core import _bounds, ego_margin
    from toolkit.transfer.views import frustum_mask

    cams, sweep, raw = nuscenes_rig
    xyz = sweep.xyz
    views = [(c.camera, c.pose, np.full((900, 1600), i, np.uint8)) for i, c in enumerate(cams.values())]
    in_image = transfer_labels(xyz, views, occlusion="none").sum(1) > 0
    origin = np.zeros(3)                            # a frame: the LiDAR at the origin, as lt-transfer takes it
    cover = {}
    for name, kw in {"default": {}, "hand-set 1.5 m": {"camera_margin": 1.5, "ego_margin": False},
                     "no margin": {"ego_margin": False}}.items():
        seen = transfer_labels(xyz, views, occlusion="raytrace", scanner=origin, **kw).sum(1) > 0
        assert not (seen & ~in_image).any()
        cover[name] = seen.sum() / in_image.sum()
    assert in_image.sum() > 15_000
    assert cover["default"] >= 0.95 and cover["default"] >= cover["hand-set 1.5 m"] - 0.01, cover
    assert cover["no margin"] < 0.6, cover
    opts = TransferOptions()
    margins = {}
    for name, c in cams.items():
        occ = frustum_mask(xyz, c.camera, c.pose, far=80.0, margin=np.sqrt(3) * 0.1, bounds=_bounds(c.camera))
        margins[name] = ego_margin(xyz[occ], c.pose.t, opts)
    # Each camera sits on the body (the roof within centimetres); none needs more than 2.5 m.
    assert sum(m > 0 for m in margins.values()) >= 4 and max(margins.values()) < 2.5, margins


def test_lt_transfer_on_real_frames(kitti_frame, nuscenes_rig, tmp_path):
    frame, pc, cal, labels, label_png = kitti_frame
    ds = write_frame_dataset(tmp_path / "kitti", pc, [("image_2", cal.camera, cal.pose, label_png, frame.image)], "kitti")
    assert tool.run(["--dataset", str(ds), "--out", str(tmp_path / "kout"), "-q"]) == 0
    out = read_points(tmp_path / "kout" / "kitti" / "strip_000.laz")
    direct = transfer_labels(pc.xyz, [(cal.camera, cal.pose, labels)], occlusion="raytrace", scanner=np.zeros(3))
    assert len(out) == len(pc)
    assert (out.histogram() == direct).all(axis=1).mean() > 0.999
    cams, sweep, raw = nuscenes_rig
    ref = {"CAM_FRONT": "nuscenes_CAM_FRONT__decoder_q8.png", "CAM_BACK": "nuscenes_CAM_BACK__decoder_q8.png"}
    entries = []
    for name, c in cams.items():
        if name in ref:
            png = shared_path("espnet_cityscapes", "reference", ref[name])
        else:                                               # no reference map: a constant "road" image
            png = tmp_path / f"{name}.png"
            write_label_image(png, np.zeros((900, 1600), np.uint8))
        entries.append((name, c.camera, c.pose, png, c.image))
    ds = write_frame_dataset(tmp_path / "nus", sweep, entries, "nuscenes")
    assert tool.run(["--dataset", str(ds), "--out", str(tmp_path / "nout"), "--camera-margin", "1.5", "-q"]) == 0
    rep = json.loads((tmp_path / "nout" / "transfer.json").read_text())
    assert rep["total"]["images_used"] == 6
    out = read_points(tmp_path / "nout" / "nuscenes" / "strip_000.laz")
    assert (out["n_views"] == 2).sum() > 1000
