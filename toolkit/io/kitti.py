"""KITTI 3D object benchmark: Velodyne scans, calibration and ``label_2`` boxes.

Frames (KITTI's own): **velodyne** x forward, y left, z up; **rect** = rectified camera 0, OpenCV
axes (x right, y down, z forward); **cam2** = the left colour camera (``image_2``), the rect frame
shifted by its stereo baseline. The calibration maps a Velodyne point X (homogeneous) to a pixel
as ``x = P2 · R0_rect · Tr_velo_to_cam · X``.

:func:`read_calib_matrices` parses the file (matrices, checked, and the image size: from the
frame's ``image_2`` header or the caller, never a default) into a plain :class:`KittiMatrices`;
turning them into the toolkit's camera model — a ``Camera`` with ``K = P2[:, :3]`` and a ``Pose``
camera -> velodyne, P2's fourth column (the stereo baseline) folded into the pose — is geometry's
job: :func:`toolkit.geometry.kitti.read_calib` (io sits below geometry and never imports it).

Velodyne ``.bin`` files carry no per-point time: ``gps_time`` is NaN (the record's "no time"
value; LAS output writes it as 0). Reflectance 0..1 becomes ``intensity`` = round(r · 65535).

>>> obj = parse_label_line("Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57")
>>> obj.type, obj.box2d, obj.dimensions
('Car', (387.63, 181.54, 423.81, 203.12), (1.67, 1.87, 3.69))
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, PointFileError
from ..records import PointCloud

_CALIB_SHAPES = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
_ODOMETRY_SHAPES = {"P2": (3, 4), "Tr": (3, 4)}
_MAX_BIN_BYTES = 64 * 2 ** 20      # a 64-beam scan is ~2 MB; anything far larger is not a KITTI scan


def read_velodyne(path) -> PointCloud:
    """Read a KITTI ``velodyne/NNNNNN.bin`` (float32 x, y, z, reflectance) as a :class:`PointCloud`."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise PointFileError(where, "file not found", "check the path")
    size = path.stat().st_size
    if size % 16:
        raise PointFileError(where, f"{size} bytes is not a whole number of 16-byte points (float32 x, y, z, r)",
                             "the file is truncated or not a KITTI velodyne scan")
    if size > _MAX_BIN_BYTES:
        raise PointFileError(where, f"{size} bytes is far larger than a KITTI scan", "pass one velodyne .bin scan")
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    cloud = PointCloud.from_fields(
        x=raw[:, 0].astype(np.float64), y=raw[:, 1].astype(np.float64), z=raw[:, 2].astype(np.float64),
        gps_time=np.full(len(raw), np.nan),
        intensity=np.round(np.clip(np.nan_to_num(raw[:, 3]), 0.0, 1.0) * 65535).astype(np.uint16))
    cloud.check_finite(where)
    return cloud


@dataclass(frozen=True)
class KittiMatrices:
    """One frame's calibration as the file gives it: ``P2``, ``R0_rect``, ``Tr_velo_to_cam`` and the
    size (width, height) of ``image_2``. :class:`toolkit.geometry.kitti.KittiCalib` adds the
    camera model."""

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    image_size: tuple[int, int]

    def velo_to_rect(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) Velodyne points -> rectified camera-0 coordinates (the frame of ``label_2``)."""
        pts = np.asarray(points, dtype=np.float64)
        return (pts @ self.Tr_velo_to_cam[:, :3].T + self.Tr_velo_to_cam[:, 3]) @ self.R0_rect.T

    def project_matrix(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """KITTI's own formula ``P2 · R0_rect · Tr_velo_to_cam · X``: (u, v, depth) — a reference."""
        rect = self.velo_to_rect(points)
        h = rect @ self.P2[:, :3].T + self.P2[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            return h[:, 0] / h[:, 2], h[:, 1] / h[:, 2], h[:, 2]


def image_size(image) -> tuple[int, int]:
    """(width, height) of an image file, from its header; an unreadable file is an :class:`InputError`."""
    from PIL import Image, UnidentifiedImageError   # reads only the header

    image = Path(image)
    try:
        with Image.open(image) as img:
            return img.size
    except FileNotFoundError:
        raise InputError(image, "image not found", "restore the image or check the path") from None
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise InputError(image, f"unreadable image ({exc})", "replace it with an intact PNG/JPEG") from None


def _image_size(calib_path: Path) -> tuple[int, int]:
    image = calib_path.parent.parent / "image_2" / (calib_path.stem + ".png")
    if not image.is_file():
        raise InputError(calib_path, f"image size unknown: no {image} beside the calibration",
                         "pass image_size=(width, height), or keep the frame's image_2 PNG in the KITTI layout")
    return image_size(image)


def _read_matrices(path: Path, shapes: dict, fix: str) -> dict:
    if not path.is_file():
        raise InputError(path, "calibration file not found", "check the path")
    mats = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if ":" not in line:
            continue
        key, _, values = line.partition(":")
        key = key.strip()
        if key not in shapes:
            continue
        try:
            arr = np.array(values.split(), dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}:{lineno}", f"{key} holds a value that is not a number", "") from None
        shape = shapes[key]
        if arr.size != shape[0] * shape[1] or not np.isfinite(arr).all():
            raise InputError(f"{path}:{lineno}", f"{key} needs {shape[0] * shape[1]} finite numbers, got {arr.size}",
                             fix)
        mats[key] = arr.reshape(shape)
    missing = [k for k in shapes if k not in mats]
    if missing:
        raise InputError(path, f"missing {', '.join(missing)}", fix)
    return mats


def read_calib_matrices(path, image_size: tuple[int, int] | None = None) -> KittiMatrices:
    """Read ``calib/NNNNNN.txt``; ``image_size`` (width, height) defaults to the frame's ``image_2``
    PNG (read from its header). Without either the size is unknown: an :class:`InputError`, never
    a guess (KITTI frames are 1224..1242 px wide)."""
    path = Path(path)
    mats = _read_matrices(path, _CALIB_SHAPES, "use an unmodified KITTI object calib file")
    return _matrices(path, mats["P2"], mats["R0_rect"], mats["Tr_velo_to_cam"], image_size)


def read_odometry_matrices(path, image_size: tuple[int, int] | None = None) -> KittiMatrices:
    """Read a KITTI odometry ``calib.txt`` (``P0..P3``, ``Tr`` = Velodyne -> camera 0; the images are
    already rectified, so ``R0_rect`` is the identity). ``image_size`` is needed for the camera model
    (there is no per-frame image beside an odometry calibration): pass the size read from an image."""
    path = Path(path)
    mats = _read_matrices(path, _ODOMETRY_SHAPES, "use an unmodified KITTI odometry calib.txt (P2 and Tr rows)")
    if image_size is None:
        raise InputError(path, "image size unknown for an odometry calibration",
                         "pass image_size=(width, height) read from one of the sequence's images")
    return _matrices(path, mats["P2"], np.eye(3), mats["Tr"], image_size)


def _matrices(path: Path, P2: np.ndarray, R0: np.ndarray, Tr: np.ndarray, image_size) -> KittiMatrices:
    K = P2[:, :3]
    if abs(K[1, 0]) > 1e-9 or abs(K[2, 0]) > 1e-9 or abs(K[2, 1]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9 or abs(K[0, 1]) > 1e-9:
        raise InputError(path, "P2[:, :3] is not an upper-triangular K with zero skew", "")
    size = image_size or _image_size(path)
    return KittiMatrices(P2, R0, Tr, (int(size[0]), int(size[1])))


@dataclass(frozen=True)
class KittiObject:
    """One ``label_2`` row. Box dimensions (h, w, l) in metres; ``location`` is the box's bottom
    centre in rectified camera-0 coordinates; ``rotation_y`` turns the box about the camera y
    axis (0 = length along camera x)."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    box2d: tuple[float, float, float, float]      # x1, y1, x2, y2 in pixels
    dimensions: tuple[float, float, float]        # h, w, l
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None

    @property
    def is_dontcare(self) -> bool:
        return self.type == "DontCare"

    def contains_rect(self, rect_points: np.ndarray) -> np.ndarray:
        """Boolean mask: which (n, 3) rectified camera-0 points lie inside the 3D box."""
        h, w, l = self.dimensions
        pts = np.asarray(rect_points, dtype=np.float64) - np.asarray(self.location)
        c, s = np.cos(self.rotation_y), np.sin(self.rotation_y)
        # Object frame = R_y(ry)^T · (p - location); R_y = [[c, 0, s], [0, 1, 0], [-s, 0, c]].
        lx = c * pts[:, 0] - s * pts[:, 2]
        lz = s * pts[:, 0] + c * pts[:, 2]
        ly = pts[:, 1]
        return (np.abs(lx) <= l / 2) & (np.abs(lz) <= w / 2) & (ly <= 0.0) & (ly >= -h)

    def corners_rect(self) -> np.ndarray:
        """(8, 3) box corners in rectified camera-0 coordinates."""
        h, w, l = self.dimensions
        x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
        y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
        z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
        c, s = np.cos(self.rotation_y), np.sin(self.rotation_y)
        return np.stack([c * x + s * z, y, -s * x + c * z], axis=1) + np.asarray(self.location)


def parse_label_line(line: str, where: str = "label_2") -> KittiObject:
    parts = line.split()
    if len(parts) not in (15, 16):
        raise InputError(where, f"expected 15 values (16 with a score), got {len(parts)}",
                         "use an unmodified KITTI label_2 file")
    try:
        v = [float(p) for p in parts[1:]]
    except ValueError:
        raise InputError(where, "a value after the type is not a number", "") from None
    return KittiObject(parts[0], v[0], int(v[1]), v[2], tuple(v[3:7]), tuple(v[7:10]), tuple(v[10:13]), v[13],
                       v[14] if len(v) == 15 else None)


def read_labels(path) -> list[KittiObject]:
    """Read ``label_2/NNNNNN.txt`` (one object per line; DontCare rows included)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "label file not found", "check the path")
    return [parse_label_line(line, f"{path}:{i}")
            for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if line.strip()]


def points_in_box(velodyne_points: np.ndarray, obj: KittiObject, calib: KittiMatrices) -> np.ndarray:
    """Boolean mask: which (n, 3) Velodyne points lie inside ``obj``'s 3D box."""
    return obj.contains_rect(calib.velo_to_rect(velodyne_points))


@dataclass(frozen=True)
class KittiFrame:
    """Paths of one frame of a KITTI object ``training`` directory."""

    root: Path
    frame: str

    @property
    def velodyne(self) -> Path:
        return self.root / "velodyne" / f"{self.frame}.bin"

    @property
    def calib(self) -> Path:
        return self.root / "calib" / f"{self.frame}.txt"

    @property
    def labels(self) -> Path:
        return self.root / "label_2" / f"{self.frame}.txt"

    @property
    def image(self) -> Path:
        return self.root / "image_2" / f"{self.frame}.png"


def frames(root) -> list[KittiFrame]:
    """Every frame of a KITTI object directory (``training`` or ``testing``) that has a scan."""
    root = Path(root)
    return [KittiFrame(root, p.stem) for p in sorted((root / "velodyne").glob("*.bin"))]
