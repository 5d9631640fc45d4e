"""Viewpoints for renders: a camera model plus a camera -> world pose.

Every backend draws through the same :class:`View` (the toolkit's OpenCV-convention
:class:`~toolkit.geometry.Camera` and a :class:`~toolkit.geometry.Pose`), so a render from the
camera at an image's exposure lines up with that photo pixel for pixel (the numpy splat renderer
applies the lens distortion too; OpenGL backends draw an undistorted pinhole).

Constructors:

* :func:`from_exposure` — the camera at an exposure time (trajectory pose ∘ mounting);
* :func:`from_image` — the same, looked up by image name in a dataset manifest;
* :func:`from_trajectory` — a chase view behind and above the vehicle at a time;
* :func:`birds_eye` — straight down onto a set of points, the long axis horizontal;
* :func:`look_at` — an explicit eye, target and up vector.

>>> v = look_at(eye=(0, 0, 0), target=(10, 0, 0), width=64, height=48, fov_deg=90)
>>> p = v.project(np.array([[10.0, 0.0, 0.0], [10.0, -5.0, 0.0]]))
>>> [round(float(a), 1) for a in p.u], [round(float(a), 1) for a in p.v]   # right of centre = world -y
([31.5, 47.5], [23.5, 23.5])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.errors import InputError
from toolkit.geometry import Camera, Pose, Projection


@dataclass(frozen=True)
class View:
    """Where a render looks from: intrinsics (``camera``) and the camera -> world ``pose``."""

    camera: Camera
    pose: Pose
    name: str = "view"

    @property
    def width(self) -> int:
        return int(self.camera.width)

    @property
    def height(self) -> int:
        return int(self.camera.height)

    @property
    def centre(self) -> np.ndarray:
        return np.asarray(self.pose.t, dtype=np.float64)

    def project(self, xyz: np.ndarray) -> Projection:
        return self.camera.project(xyz, self.pose)

    def world_to_camera(self) -> np.ndarray:
        """4x4 extrinsic matrix (world -> camera, OpenCV axes), as OpenGL backends want it."""
        return self.pose.inverse().matrix()

    def resized(self, width: int, height: int) -> "View":
        """The same view at another image size (intrinsics scaled; keeps the field of view)."""
        from dataclasses import replace

        sx, sy = width / self.camera.width, height / self.camera.height
        c = self.camera
        cam = replace(c, width=int(width), height=int(height), fx=c.fx * sx, fy=c.fy * sy,
                      cx=(c.cx + 0.5) * sx - 0.5, cy=(c.cy + 0.5) * sy - 0.5)
        return View(cam, self.pose, self.name)


def _pinhole(width: int, height: int, fov_deg: float, name: str) -> Camera:
    if not 1.0 <= fov_deg < 179.0:
        raise InputError("--fov", f"field of view must be 1..179 degrees, got {fov_deg}", "")
    f = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    return Camera(name, int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def _rotation_looking(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_from_camera with camera z = forward, x = right, y = down (OpenCV)."""
    z = np.asarray(forward, dtype=np.float64)
    norm = np.linalg.norm(z)
    if not norm > 0:
        raise InputError("view", "eye and target are the same point", "give a target away from the eye")
    z = z / norm
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:       # looking along the up vector: any right vector will do
        x = np.cross(z, np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def look_at(eye, target, up=(0.0, 0.0, 1.0), width: int = 960, height: int = 540, fov_deg: float = 60.0,
            name: str = "look_at") -> View:
    """A pinhole view from ``eye`` towards ``target`` (world coordinates), ``up`` pointing up in the image."""
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    R = _rotation_looking(target - eye, up)
    return View(_pinhole(width, height, fov_deg, name), Pose(R, eye), name)


def from_exposure(camera: Camera, trajectory, time: float, name: str | None = None) -> View:
    """The camera's own view at an exposure time (``Camera.pose_at``), distortion included."""
    return View(camera, camera.pose_at(trajectory, time), name or f"{camera.name}@{time:.3f}")


def from_image(dataset, image: str, campaign=None) -> tuple[View, object]:
    """(view, image record) of an image named in a dataset's image list (file name or stem)."""
    campaigns = dataset.campaigns if campaign is None else [dataset.campaign(campaign)]
    for c in campaigns:
        for rec in c.images:
            if image in (rec.path.name, rec.path.stem, str(rec.path)):
                if rec.camera not in dataset.cameras:
                    raise InputError(f"{c.images_path}", f"camera {rec.camera!r} is not in the manifest", "")
                return from_exposure(dataset.cameras[rec.camera], c.trajectory, rec.time, rec.path.stem), rec
    raise InputError("--image", f"no image {image!r} in the dataset's image lists",
                     "give a file name or stem from a campaign's images.csv")


def from_trajectory(trajectory, time: float, back: float = 10.0, above: float = 5.0, ahead: float = 15.0,
                    width: int = 960, height: int = 540, fov_deg: float = 60.0) -> View:
    """A chase view: ``back`` m behind and ``above`` m over the vehicle, looking ``ahead`` m in front."""
    body = trajectory.pose_at(float(time))
    eye = body.apply(np.array([[-back, 0.0, above]]))[0]
    target = body.apply(np.array([[ahead, 0.0, 0.0]]))[0]
    return look_at(eye, target, (0.0, 0.0, 1.0), width, height, fov_deg, name=f"trajectory@{time:.3f}")


def birds_eye(xyz: np.ndarray, width: int = 960, height: int | None = None, fov_deg: float = 20.0,
              margin: float = 0.05, align: bool = True) -> View:
    """Straight down onto ``xyz``; with ``align`` the points' long horizontal axis runs left-right.

    A narrow field of view from high up is close to orthographic. Without ``height`` the image
    takes the aspect ratio of the points' footprint (clipped to 1:4 .. 4:1).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        raise InputError("points", "nothing to render", "give a cloud with points")
    sample = xyz[:: max(1, len(xyz) // 200_000)]
    centre_xy = np.median(sample[:, :2], axis=0) if len(sample) else np.zeros(2)
    axis = np.array([1.0, 0.0])
    if align and len(sample) > 2:
        d = sample[:, :2] - centre_xy
        w, vecs = np.linalg.eigh(d.T @ d)
        axis = vecs[:, int(np.argmax(w))]
        if axis[0] < 0:
            axis = -axis
    right = np.array([axis[0], axis[1], 0.0])
    down = np.array([axis[1], -axis[0], 0.0])          # image down = 90° clockwise from right, seen from above
    rel = xyz[:, :2] - centre_xy
    a = rel @ axis
    b = rel @ down[:2]
    lo_a, hi_a, lo_b, hi_b = np.percentile(a, 0.1), np.percentile(a, 99.9), np.percentile(b, 0.1), np.percentile(b, 99.9)
    ext_a, ext_b = max(hi_a - lo_a, 1e-3) * (1 + 2 * margin), max(hi_b - lo_b, 1e-3) * (1 + 2 * margin)
    if height is None:
        height = int(np.clip(round(width * ext_b / ext_a), width // 4, width * 4))
    mid = centre_xy + axis * (lo_a + hi_a) / 2 + down[:2] * (lo_b + hi_b) / 2
    cam = _pinhole(width, height, fov_deg, "birds_eye")
    # altitude above the highest point so that the footprint fits at that height
    alt = max(cam.fx * ext_a / width, cam.fy * ext_b / height)
    eye = np.array([mid[0], mid[1], float(np.percentile(xyz[:, 2], 99.9)) + alt])
    R = np.stack([right, down, np.array([0.0, 0.0, -1.0])], axis=1)
    if np.linalg.det(R) < 0:              # keep a proper rotation (x right, y down, z into the ground)
        R[:, 1] = -R[:, 1]
    return View(cam, Pose(R, eye), "birds_eye")


def parse_vector(text: str, where: str, n: int = 3) -> np.ndarray:
    """'x,y,z' -> array (for command-line options)."""
    try:
        vals = np.array([float(v) for v in str(text).split(",")], dtype=np.float64)
    except ValueError:
        raise InputError(where, f"expected {n} comma-separated numbers, got {text!r}", "e.g. 10,2.5,1.8") from None
    if vals.shape != (n,) or not np.isfinite(vals).all():
        raise InputError(where, f"expected {n} comma-separated numbers, got {text!r}", "e.g. 10,2.5,1.8")
    return vals
