"""nuScenes keyframe: LiDAR sweep (``.pcd.bin``), six-camera calibration, annotated 3D boxes.

Reads the plain-JSON export used in ``../shared/data/nuscenes_sample`` (``calib.json``,
``boxes.json``; see its README). Frames: **lidar** = LIDAR_TOP (x right, y forward, z up), the
"world" of one keyframe; every camera is OpenCV-oriented (x right, y down, z forward).
``lidar2cam`` maps LiDAR -> camera and already contains the ego motion between the LiDAR and
camera time stamps, so one pose per camera suffices. :func:`read_calib_matrices` returns each
camera's matrices as the file gives them (plus its image size); the camera model — a pose
camera -> lidar such that ``camera.project(lidar_points, pose)`` equals
``K · (lidar2cam · [x y z 1])[:3] / depth``, the calibrated rotation kept exactly — is made in
geometry: :func:`toolkit.geometry.nuscenes.read_calib`.

The sweep has no per-point time (``gps_time`` is NaN); ``intensity`` keeps nuScenes' 0..255 scale
and the beam index goes to the ``ring`` field.

Boxes: ``[x, y, z, l, w, h, yaw]`` with (x, y, z) the gravity centre in the LiDAR frame, l along
the heading, yaw about +z; :meth:`NuscenesBox.contains` tests points against the closed box.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, PointFileError
from ..records import PointCloud
from .textfiles import load_json

CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
_MAX_SWEEP_BYTES = 256 * 2 ** 20


def read_sweep(path, features: int = 5) -> PointCloud:
    """Read a ``.pcd.bin`` sweep (float32 x, y, z, intensity, ring) as a :class:`PointCloud`."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise PointFileError(where, "file not found", "check the path")
    size = path.stat().st_size
    record = 4 * features
    if size % record:
        raise PointFileError(where, f"{size} bytes is not a whole number of {features} x float32 points",
                             "the file is truncated, or pass the right number of features per point")
    if size > _MAX_SWEEP_BYTES:
        raise PointFileError(where, f"{size} bytes is far larger than one LiDAR sweep", "pass one .pcd.bin sweep")
    raw = np.fromfile(path, dtype="<f4").reshape(-1, features)
    columns = dict(x=raw[:, 0].astype(np.float64), y=raw[:, 1].astype(np.float64), z=raw[:, 2].astype(np.float64),
                   gps_time=np.full(len(raw), np.nan))
    if features >= 4:
        columns["intensity"] = np.round(np.clip(np.nan_to_num(raw[:, 3]), 0, 65535)).astype(np.uint16)
    if features >= 5:
        columns["ring"] = np.clip(np.nan_to_num(raw[:, 4]), 0, 255).astype(np.uint8)
    cloud = PointCloud.from_fields(**columns)
    cloud.check_finite(where)
    return cloud


@dataclass(frozen=True)
class NuscenesMatrices:
    """One camera of the rig as ``calib.json`` gives it: intrinsics ``K`` (3 x 3), ``lidar2cam``
    (4 x 4), its image file and time stamp, and the image size (width, height)."""

    name: str
    K: np.ndarray
    lidar2cam: np.ndarray
    image: Path | None
    timestamp: float | None
    image_size: tuple[int, int]


def _matrix(value, shape, key: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or not np.isfinite(arr).all():
        raise InputError(key, f"expected a {shape[0]}x{shape[1]} matrix of finite numbers", "use an unmodified calib.json")
    return arr


def read_calib_matrices(path, image_size: tuple[int, int] | None = None) -> dict[str, NuscenesMatrices]:
    """Read ``calib.json`` -> {camera name: :class:`NuscenesMatrices`}.

    ``image_size`` (width, height) defaults to each camera's image file (read from its header); a
    camera without either is an :class:`InputError`, never a guessed size.
    """
    path = Path(path)
    data = load_json(path, "calibration file", "check the path", "use an unmodified calib.json")
    cams = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(cams, dict) or not cams:
        raise InputError(f"{path}: cameras", "missing or empty", "use an unmodified calib.json")
    out = {}
    for name, table in cams.items():
        key = f"{path}: cameras.{name}"
        if not isinstance(table, dict):
            raise InputError(key, "must be an object", "")
        K = _matrix(table.get("cam2img"), (3, 3), f"{key}.cam2img")
        T = _matrix(table.get("lidar2cam"), (4, 4), f"{key}.lidar2cam")
        image = path.parent / table["file"] if isinstance(table.get("file"), str) else None
        size = image_size
        if size is None:
            if image is None or not image.is_file():
                raise InputError(key, f"image size unknown: image {image} not found",
                                 "keep the camera images beside calib.json, or pass image_size=(width, height)")
            from .kitti import image_size as _size   # reads only the header
            size = _size(image)
        out[name] = NuscenesMatrices(name, K, T, image, table.get("timestamp"), (int(size[0]), int(size[1])))
    return out


@dataclass(frozen=True)
class NuscenesBox:
    """An annotated 3D box in the LiDAR frame."""

    label: str
    center: tuple[float, float, float]     # gravity centre [m]
    size: tuple[float, float, float]       # l (along heading), w, h [m]
    yaw: float                             # about +z [rad]
    num_lidar_pts: int
    valid: bool = True

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the (n, 3) LiDAR-frame points inside the closed box."""
        pts = np.asarray(points, dtype=np.float64) - np.asarray(self.center)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        lx = c * pts[:, 0] + s * pts[:, 1]        # rotate by -yaw into the box frame
        ly = -s * pts[:, 0] + c * pts[:, 1]
        l, w, h = self.size
        return (np.abs(lx) <= l / 2) & (np.abs(ly) <= w / 2) & (np.abs(pts[:, 2]) <= h / 2)


def read_boxes(path) -> list[NuscenesBox]:
    """Read ``boxes.json`` (``boxes`` list of ``label``, ``bbox_3d_lidar_xyz_lwh_yaw``, ``num_lidar_pts``)."""
    path = Path(path)
    data = load_json(path, "box file", "check the path", "use an unmodified boxes.json")
    rows = data.get("boxes") if isinstance(data, dict) else None
    if not isinstance(rows, list):
        raise InputError(f"{path}: boxes", "missing", "use an unmodified boxes.json")
    out = []
    for i, row in enumerate(rows):
        key = f"{path}: boxes[{i}]"
        try:
            v = np.asarray(row["bbox_3d_lidar_xyz_lwh_yaw"], dtype=np.float64)
            if v.shape != (7,) or not np.isfinite(v).all() or (v[3:6] <= 0).any():
                raise ValueError
            out.append(NuscenesBox(str(row["label"]), tuple(v[:3]), tuple(v[3:6]), float(v[6]),
                                   int(row.get("num_lidar_pts", -1)), bool(row.get("valid", True))))
        except (KeyError, TypeError, ValueError):
            raise InputError(key, "needs label and bbox_3d_lidar_xyz_lwh_yaw (7 finite numbers, positive size)",
                             "use an unmodified boxes.json") from None
    return out


def points_in_boxes(points: np.ndarray, boxes: list[NuscenesBox]) -> np.ndarray:
    """(n_boxes,) number of points inside each box."""
    return np.array([int(b.contains(points).sum()) for b in boxes], dtype=np.int64)


def sweep_path(calib_path) -> Path:
    """The LiDAR sweep named by ``calib.json`` (``lidar.file``)."""
    calib_path = Path(calib_path)
    data = load_json(calib_path, "calibration file", "check the path", "use an unmodified calib.json")
    try:
        return calib_path.parent / data["lidar"]["file"]
    except (KeyError, TypeError):
        raise InputError(f"{calib_path}: lidar.file", "missing", "use an unmodified calib.json") from None
