"""Readers for the real sensor data in ../shared/data: KITTI object frames and a nuScenes keyframe.

Known answers come from the datasets themselves: KITTI's matrix formula
``P2 · R0_rect · Tr_velo_to_cam · X`` and its 2D boxes; nuScenes' ``lidar2cam``/``cam2img``
and the official ``num_lidar_pts`` of each box.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_path
from toolkit.errors import InputError, PointFileError
from toolkit.geometry import kitti, nuscenes

# A point inside a label_2 3D box must project inside the box's 2D rectangle grown by this margin.
# Why a margin at all: the 2D rectangle is annotated in the image, the 3D box in the point cloud,
# and the 3D box is drawn a little looser than the object (its projected corners overhang the 2D
# rectangle by up to ~10 px on these frames). Points inside it are object points (plus the odd
# ground return under the wheels), so they overhang far less: at most 2.2 px measured here.
KITTI_BOX_MARGIN_PX = 5.0


def _kitti_frames():
    return kitti.frames(shared_path("kitti_object", "training"))


def test_kitti_velodyne_reader():
    for frame in _kitti_frames():
        cloud = kitti.read_velodyne(frame.velodyne)
        raw = np.fromfile(frame.velodyne, dtype="<f4").reshape(-1, 4)
        assert len(cloud) == len(raw) > 100_000
        np.testing.assert_array_equal(cloud["x"], raw[:, 0].astype(np.float64))
        np.testing.assert_array_equal(cloud["intensity"], np.round(raw[:, 3] * 65535).astype(np.uint16))
        assert np.isnan(cloud["gps_time"]).all()


def test_kitti_projection_equals_the_matrix_formula():
    for frame in _kitti_frames():
        calib = kitti.read_calib(frame.calib)
        assert (calib.camera.width, calib.camera.height) in ((1242, 375), (1224, 370))
        points = kitti.read_velodyne(frame.velodyne).xyz
        proj = calib.camera.project(points, calib.pose)
        u, v, depth = calib.project_matrix(points)
        front = depth > 0.1
        assert front.sum() > 20_000
        np.testing.assert_allclose(proj.u[front], u[front], rtol=0, atol=1e-6)
        np.testing.assert_allclose(proj.v[front], v[front], rtol=0, atol=1e-6)
        np.testing.assert_allclose(proj.depth, depth, rtol=0, atol=1e-9)
        # The numpy reference path agrees too.
        ref = calib.camera.project_numpy(points, calib.pose)
        np.testing.assert_array_equal(ref.valid, proj.valid)


def test_kitti_points_in_3d_boxes_project_inside_2d_boxes():
    checked = 0
    for frame in _kitti_frames():
        calib = kitti.read_calib(frame.calib)
        points = kitti.read_velodyne(frame.velodyne).xyz
        proj = calib.camera.project(points, calib.pose)
        for obj in kitti.read_labels(frame.labels):
            if obj.is_dontcare:
                continue
            inside = kitti.points_in_box(points, obj, calib) & proj.valid
            assert inside.sum() >= 5, f"{frame.frame} {obj.type}: no points in its box"
            x1, y1, x2, y2 = obj.box2d
            m = KITTI_BOX_MARGIN_PX
            u, v = proj.u[inside], proj.v[inside]
            assert (u >= x1 - m).all() and (u <= x2 + m).all(), f"{frame.frame} {obj.type}"
            assert (v >= y1 - m).all() and (v <= y2 + m).all(), f"{frame.frame} {obj.type}"
            # Exact geometry: inside the rectangle of the projected 3D corners.
            corners = obj.corners_rect()
            h = corners @ calib.P2[:, :3].T + calib.P2[:, 3]
            cu, cv = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
            assert (u >= cu.min() - 1e-6).all() and (u <= cu.max() + 1e-6).all()
            assert (v >= cv.min() - 1e-6).all() and (v <= cv.max() + 1e-6).all()
            checked += 1
    assert checked == 6   # Pedestrian; Truck, Car, Cyclist; Misc, Car


def test_kitti_boxes_hold_the_right_points():
    frame = _kitti_frames()[0]
    calib = kitti.read_calib(frame.calib)
    [ped] = [o for o in kitti.read_labels(frame.labels) if o.type == "Pedestrian"]
    points = kitti.read_velodyne(frame.velodyne).xyz
    inside = kitti.points_in_box(points, ped, calib)
    # Every point in the box is within the box's half-diagonal of its centre (rect frame) ...
    rect = calib.velo_to_rect(points[inside])
    centre = np.asarray(ped.location) - [0, ped.dimensions[0] / 2, 0]
    assert (np.linalg.norm(rect - centre, axis=1) <= np.linalg.norm(ped.dimensions) / 2 + 1e-9).all()
    # ... and the corners themselves are inside (closed box), a box shifted by its length is empty.
    assert ped.contains_rect(ped.corners_rect() * 0.999 + np.asarray(ped.location) * 0.001).all()
    shifted = kitti.KittiObject(ped.type, 0, 0, 0, ped.box2d, ped.dimensions,
                                (ped.location[0] + 3 * ped.dimensions[2], *ped.location[1:]), ped.rotation_y)
    assert not (kitti.points_in_box(points[inside], shifted, calib)).any()


def test_kitti_bad_files(tmp_path):
    bad = tmp_path / "000000.bin"
    bad.write_bytes(b"\0" * 18)
    with pytest.raises(PointFileError, match="16-byte"):
        kitti.read_velodyne(bad)
    nan = tmp_path / "nan.bin"
    np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 0.1]], dtype="<f4").tofile(nan)
    with pytest.raises(InputError, match="non-finite x"):
        kitti.read_velodyne(nan)
    calib = tmp_path / "calib.txt"
    calib.write_text("P2: 1 0 0 0 0 1 0 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(InputError, match="Tr_velo_to_cam"):
        kitti.read_calib(calib)
    with pytest.raises(InputError, match="15 values"):
        kitti.parse_label_line("Car 0 0 1.0")


# -- nuScenes -------------------------------------------------------------------------------------

def _nuscenes():
    calib_path = shared_path("nuscenes_sample", "calib.json")
    cloud = nuscenes.read_sweep(nuscenes.sweep_path(calib_path))
    return calib_path, cloud


def test_nuscenes_sweep_reader():
    calib_path, cloud = _nuscenes()
    raw = np.fromfile(nuscenes.sweep_path(calib_path), dtype="<f4").reshape(-1, 5)
    assert len(cloud) == len(raw) == 34_688
    np.testing.assert_array_equal(cloud["z"], raw[:, 2].astype(np.float64))
    np.testing.assert_array_equal(cloud["ring"], raw[:, 4].astype(np.uint8))
    assert cloud["ring"].max() == 31 and cloud["intensity"].max() <= 255


def test_nuscenes_cameras_reproduce_the_calibration():
    calib_path, cloud = _nuscenes()
    rig = nuscenes.read_calib(calib_path)
    assert tuple(rig) == nuscenes.CAMERA_NAMES
    raw = json.loads(calib_path.read_text())["cameras"]
    points = cloud.xyz
    for name, cam in rig.items():
        assert (cam.camera.width, cam.camera.height) == (1600, 900)
        T, K = np.array(raw[name]["lidar2cam"]), np.array(raw[name]["cam2img"])
        h = (points @ T[:3, :3].T + T[:3, 3]) @ K.T
        proj = cam.camera.project(points, cam.pose)
        ok = proj.valid
        assert ok.sum() > 1000
        np.testing.assert_allclose(proj.u[ok], h[ok, 0] / h[ok, 2], rtol=0, atol=1e-6)
        np.testing.assert_allclose(proj.v[ok], h[ok, 1] / h[ok, 2], rtol=0, atol=1e-6)
        np.testing.assert_allclose(proj.depth, h[:, 2], rtol=0, atol=1e-9)


def test_nuscenes_camera_overlap_counts():
    calib_path, cloud = _nuscenes()
    points = cloud.xyz
    views = np.zeros(len(points), dtype=np.int64)
    for cam in nuscenes.read_calib(calib_path).values():
        views += cam.camera.project(points, cam.pose).valid
    counts = np.bincount(views, minlength=3)
    # README: about 18.3 k points in exactly one camera, 1.9 k in two, 14.5 k in none.
    assert abs(counts[1] - 18_300) < 200 and abs(counts[2] - 1_900) < 100 and abs(counts[0] - 14_500) < 200
    assert len(counts) == 3   # no point is seen by three cameras


def test_nuscenes_points_in_boxes_reproduce_num_lidar_pts():
    calib_path, cloud = _nuscenes()
    boxes = nuscenes.read_boxes(calib_path.parent / "boxes.json")
    assert len(boxes) == 69
    ours = nuscenes.points_in_boxes(cloud.xyz, boxes)
    official = np.array([b.num_lidar_pts for b in boxes])
    exact = np.mean(ours == official)
    within = np.mean(np.abs(ours - official) <= np.maximum(1, 0.1 * official))
    # Measured: 88 % exact, all within ±10 % (or ±1 point); boundary points decide the rest.
    assert exact >= 0.85 and within == 1.0, (exact, within)
    # A wrong convention (l and w swapped, or z taken as the bottom instead of the centre) is far off:
    # measured 667 and 537 points of error in total against 29 for the right one (1009 points in all).
    swapped = [nuscenes.NuscenesBox(b.label, b.center, (b.size[1], b.size[0], b.size[2]), b.yaw, b.num_lidar_pts)
               for b in boxes]
    bottom = [nuscenes.NuscenesBox(b.label, (b.center[0], b.center[1], b.center[2] + b.size[2] / 2), b.size,
                                   b.yaw, b.num_lidar_pts) for b in boxes]
    error = np.abs(ours - official).sum()
    assert error <= 0.05 * official.sum()
    for wrong in (swapped, bottom):
        assert np.abs(nuscenes.points_in_boxes(cloud.xyz, wrong) - official).sum() > 10 * error


def test_nuscenes_bad_files(tmp_path):
    sweep = tmp_path / "x.pcd.bin"
    sweep.write_bytes(b"\0" * 24)
    with pytest.raises(PointFileError, match="5 x float32"):
        nuscenes.read_sweep(sweep)
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({"cameras": {"CAM_FRONT": {"cam2img": [[1, 0], [0, 1]], "lidar2cam": np.eye(4).tolist()}}}))
    with pytest.raises(InputError, match="cam2img"):
        nuscenes.read_calib(calib)
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"boxes": [{"label": "car", "bbox_3d_lidar_xyz_lwh_yaw": [0, 0, 0, 1, 1, -1, 0]}]}))
    with pytest.raises(InputError, match=r"boxes\[0\]"):
        nuscenes.read_boxes(boxes)
