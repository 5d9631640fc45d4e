"""Pinhole camera with OpenCV's lens distortion (k1, k2, p1, p2, k3).

Pixel convention (OpenCV's): the centre of the top-left pixel is (0, 0); pixel (row, col) covers
u in [col - 0.5, col + 0.5). A point is *in the image* when its distorted pixel lies inside
[-0.5, width - 0.5) x [-0.5, height - 0.5) and its depth is positive.

The polynomial distortion model folds back on itself far outside the field of view (the radial
factor r (1 + k1 r^2 + k2 r^4 + k3 r^6) stops growing), which would put points from behind the
image edge into the image. :class:`Camera` therefore finds the largest normalised radius up to
which the model is monotonic and rejects points beyond it.

>>> cam = Camera("c", 640, 480, 500.0, 500.0, 319.5, 239.5)
>>> p = cam.project(np.array([[0.0, 0.0, 10.0]]), Pose.identity())
>>> float(p.u[0]), float(p.v[0]), bool(p.valid[0])
(319.5, 239.5, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from ..errors import InputError
from .pose import Pose


@dataclass(frozen=True)
class Projection:
    """Result of :meth:`Camera.project`: distorted pixel coordinates, depth along the optical
    axis, and ``valid`` = in front of the camera, inside the image, within the distortion's
    monotonic range."""

    u: np.ndarray
    v: np.ndarray
    depth: np.ndarray
    valid: np.ndarray

    def pixel_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) integer indices of the pixel each point falls in (meaningful where valid;
        -1 for points behind the camera, whose pixel coordinates are NaN)."""
        v = np.nan_to_num(self.v, nan=-1.0, posinf=-1.0, neginf=-1.0)
        u = np.nan_to_num(self.u, nan=-1.0, posinf=-1.0, neginf=-1.0)
        return (np.floor(v + 0.5).astype(np.intp), np.floor(u + 0.5).astype(np.intp))


# The projection maths lives in one inlined helper shared by both kernels below, in this one
# file: numba's on-disk cache is keyed by each function's own source file, so a kernel inlining a
# helper from another file would keep a stale copy after that file changed.
@numba.njit(cache=True, fastmath=False, inline="always")
def _camera_point(pts, i, R, C):
    """Camera coordinates R^T (X - C) of point i (R is world_from_camera)."""
    dx = pts[i, 0] - C[0]
    dy = pts[i, 1] - C[1]
    dz = pts[i, 2] - C[2]
    xc = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
    yc = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
    zc = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
    return xc, yc, zc


@numba.njit(cache=True, fastmath=False, inline="always")
def _distorted_pixel(xc, yc, zc, fx, fy, cx, cy, k1, k2, p1, p2, k3):
    """(u, v, r2) of a camera point in front of the camera (OpenCV's Brown model)."""
    x = xc / zc
    y = yc / zc
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return fx * xd + cx, fy * yd + cy, r2


@numba.njit(cache=True, fastmath=False, nogil=True)
def _project_kernel(pts, R, C, fx, fy, cx, cy, k1, k2, p1, p2, k3, r2_max, width, height, min_depth,
                    u, v, depth, valid):
    for i in range(pts.shape[0]):
        xc, yc, zc = _camera_point(pts, i, R, C)
        depth[i] = zc
        if not zc > min_depth:
            valid[i] = False
            u[i] = np.nan
            v[i] = np.nan
            continue
        uu, vv, r2 = _distorted_pixel(xc, yc, zc, fx, fy, cx, cy, k1, k2, p1, p2, k3)
        u[i] = uu
        v[i] = vv
        valid[i] = (r2 <= r2_max) and (uu >= -0.5) and (uu < width - 0.5) and (vv >= -0.5) and (vv < height - 0.5)


@numba.njit(cache=True, fastmath=False, nogil=True)
def _project_vote_kernel(pts, idx, rows, R, C, fx, fy, cx, cy, k1, k2, p1, p2, k3, r2_max, width, height,
                         cam_min_depth, min_depth, max_depth, labels, hist):
    """Fused projection + in-image / depth test + saturating vote, no intermediate arrays.

    Point ``idx[n]`` of ``pts`` (all points when ``idx`` is empty) votes into histogram row
    ``rows[idx[n]]`` (row ``idx[n]`` when ``rows`` is empty) for the bin ``labels[row, col]`` of
    its pixel. The same float64 operations as :func:`_project_kernel`, so the same pixels.
    Returns the number of votes.
    """
    use_idx = idx.shape[0] > 0
    use_rows = rows.shape[0] > 0
    n = idx.shape[0] if use_idx else pts.shape[0]
    n_votes = 0
    for k in range(n):
        i = idx[k] if use_idx else k
        xc, yc, zc = _camera_point(pts, i, R, C)
        if not (zc > cam_min_depth and zc >= min_depth and zc <= max_depth):
            continue
        uu, vv, r2 = _distorted_pixel(xc, yc, zc, fx, fy, cx, cy, k1, k2, p1, p2, k3)
        if not ((r2 <= r2_max) and (uu >= -0.5) and (uu < width - 0.5) and (vv >= -0.5) and (vv < height - 0.5)):
            continue
        b = labels[int(np.floor(vv + 0.5)), int(np.floor(uu + 0.5))]
        r = rows[i] if use_rows else i
        if hist[r, b] < 65535:
            hist[r, b] += 1
        n_votes += 1
    return n_votes


_NO_INDEX = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class Camera:
    """A calibrated camera.

    Parameters
    ----------
    name : str
    width, height : int
        Image size in pixels.
    fx, fy, cx, cy : float
        Intrinsics in pixels (OpenCV convention).
    distortion : (5,) k1, k2, p1, p2, k3 (OpenCV order); zeros for an undistorted image.
    mounting : Pose
        camera -> body transform: ``R`` = boresight (body_from_camera), ``t`` = lever arm
        (camera centre in body coordinates, metres).
    time_offset : float
        Seconds added to every listed exposure time (a camera clock's known offset).
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    mounting: Pose = field(default_factory=Pose.identity)
    time_offset: float = 0.0
    min_depth: float = 1e-6

    def __post_init__(self):
        dist = tuple(float(d) for d in self.distortion)
        if len(dist) < 5:
            dist = dist + (0.0,) * (5 - len(dist))
        if len(dist) != 5:
            raise InputError(f"cameras.{self.name}.distortion", f"need 5 coefficients (k1,k2,p1,p2,k3), got {len(dist)}",
                             "the rational/thin-prism models are not supported")
        object.__setattr__(self, "distortion", dist)
        for key in ("fx", "fy"):
            if not getattr(self, key) > 0:
                raise InputError(f"cameras.{self.name}.{key}", f"focal length must be > 0, got {getattr(self, key)}", "")
        if not (int(self.width) > 0 and int(self.height) > 0):
            raise InputError(f"cameras.{self.name}", f"image size {self.width}x{self.height} is not positive", "")
        object.__setattr__(self, "_r2_max", self._monotonic_radius() ** 2)

    # -- intrinsics helpers ---------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    def _monotonic_radius(self) -> float:
        """Largest normalised radius up to which r * radial(r) grows, capped well outside the image."""
        k1, k2, _, _, k3 = self.distortion
        # Normalised radius of the farthest image corner (undistorted model) with a margin.
        corners = np.array([[-0.5, -0.5], [self.width - 0.5, -0.5], [-0.5, self.height - 0.5],
                            [self.width - 0.5, self.height - 0.5]])
        xn = (corners[:, 0] - self.cx) / self.fx
        yn = (corners[:, 1] - self.cy) / self.fy
        r_cap = 4.0 * float(np.sqrt(xn ** 2 + yn ** 2).max()) + 1.0
        if not self.is_distorted:
            return float("inf")
        r = np.linspace(0.0, r_cap, 20001)
        r2 = r * r
        deriv = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 ** 2 + 7.0 * k3 * r2 ** 3
        bad = np.flatnonzero(deriv <= 0.0)
        return float(r[bad[0] - 1]) if bad.size else r_cap

    # -- projection -----------------------------------------------------------------------------
    def project(self, points: np.ndarray, pose: Pose) -> Projection:
        """Project (n, 3) world points with the camera at ``pose`` (camera -> world).

        Runs a compiled kernel: one pass, no temporaries (about 5x numpy on one core).
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError("points", f"need an (n, 3) array, got shape {pts.shape}", "")
        n = len(pts)
        u = np.empty(n)
        v = np.empty(n)
        depth = np.empty(n)
        valid = np.empty(n, dtype=np.bool_)
        k1, k2, p1, p2, k3 = self.distortion
        _project_kernel(pts, np.ascontiguousarray(pose.R, dtype=np.float64),
                        np.ascontiguousarray(pose.t, dtype=np.float64),
                        float(self.fx), float(self.fy), float(self.cx), float(self.cy),
                        k1, k2, p1, p2, k3, float(self._r2_max), float(self.width), float(self.height),
                        float(self.min_depth), u, v, depth, valid)
        return Projection(u, v, depth, valid)

    def project_votes(self, points: np.ndarray, pose: Pose, labels: np.ndarray, hist: np.ndarray,
                      min_depth: float = 0.0, max_depth: float = np.inf, index: np.ndarray | None = None,
                      rows: np.ndarray | None = None) -> int:
        """Project and vote in one compiled pass: every point inside the image with
        ``min_depth <= depth <= max_depth`` adds one (saturating) vote to ``hist[row, labels[pixel]]``.

        ``index`` (optional): only these points of ``points``; ``rows`` (optional): the histogram
        row of each point of ``points`` (default: its own index). ``hist`` is (rows, bins) uint16,
        ``labels`` an (height, width) array of bins. Returns the number of votes. The pixels are
        those of :meth:`project` (same float64 operations), without writing u, v, depth, valid.

        >>> cam = Camera("c", 4, 4, 4.0, 4.0, 1.5, 1.5)
        >>> hist = np.zeros((2, 20), dtype=np.uint16)
        >>> cam.project_votes(np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0]]), Pose.identity(),
        ...                   np.full((4, 4), 7, np.uint8), hist)
        1
        >>> hist[:, 7].tolist()
        [1, 0]
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError("points", f"need an (n, 3) array, got shape {pts.shape}", "")
        lab = np.ascontiguousarray(labels)
        if lab.shape != (self.height, self.width):
            raise InputError("labels", f"label image is {lab.shape}, the camera's is ({self.height}, {self.width})", "")
        if hist.dtype != np.uint16 or hist.ndim != 2 or not hist.flags.c_contiguous:
            raise InputError("hist", f"need a C-contiguous (n, bins) uint16 array, got {hist.dtype} {hist.shape}", "")
        idx = _NO_INDEX if index is None else np.ascontiguousarray(index, dtype=np.int64)
        rws = _NO_INDEX if rows is None else np.ascontiguousarray(rows, dtype=np.int64)
        n_rows = len(pts) if rows is None else len(rws)
        if rows is not None and len(rws) != len(pts):
            raise InputError("rows", f"need one row per point ({len(pts)}), got {len(rws)}", "")
        if len(hist) < (int(rws.max()) + 1 if rows is not None and len(rws) else n_rows):
            raise InputError("hist", f"has {len(hist)} rows, the points need {n_rows}", "")
        if index is not None and len(idx) and (int(idx.min()) < 0 or int(idx.max()) >= len(pts)):
            raise InputError("index", "indices outside the points", "")
        if index is not None and not len(idx):
            return 0
        if lab.size and int(lab.max()) >= hist.shape[1]:
            raise InputError("labels", f"bin {int(lab.max())} outside the histogram's {hist.shape[1]} bins", "")
        k1, k2, p1, p2, k3 = self.distortion
        return int(_project_vote_kernel(pts, idx, rws, np.ascontiguousarray(pose.R, dtype=np.float64),
                                        np.ascontiguousarray(pose.t, dtype=np.float64),
                                        float(self.fx), float(self.fy), float(self.cx), float(self.cy),
                                        k1, k2, p1, p2, k3, float(self._r2_max), float(self.width),
                                        float(self.height), float(self.min_depth), float(min_depth),
                                        float(max_depth), lab, hist))

    def project_numpy(self, points: np.ndarray, pose: Pose) -> Projection:
        """Reference implementation of :meth:`project` in plain numpy (same results)."""
        pc = (np.asarray(points, dtype=np.float64) - pose.t) @ pose.R
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = pc[:, 0] / z
            y = pc[:, 1] / z
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        u = self.fx * xd + self.cx
        v = self.fy * yd + self.cy
        front = z > self.min_depth
        u = np.where(front, u, np.nan)
        v = np.where(front, v, np.nan)
        with np.errstate(invalid="ignore"):
            valid = front & (r2 <= self._r2_max) & (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)
        return Projection(u, v, z, valid)

    def pose_at(self, trajectory, exposure_time: float) -> Pose:
        """Camera -> world pose at an exposure: trajectory pose at (time + offset) composed with the mounting."""
        return trajectory.pose_at(float(exposure_time) + self.time_offset) @ self.mounting

    def pixel_rays(self, rows: np.ndarray | None = None, cols: np.ndarray | None = None) -> np.ndarray:
        """Unit viewing directions in camera coordinates through pixel centres, distortion removed.

        Without arguments, returns an (height, width, 3) array for every pixel.
        """
        import cv2

        if rows is None or cols is None:
            rr, cc = np.mgrid[0:self.height, 0:self.width]
            shape = (self.height, self.width)
        else:
            rr, cc = np.asarray(rows), np.asarray(cols)
            shape = rr.shape
        pix = np.stack([cc.ravel(), rr.ravel()], axis=1).astype(np.float64).reshape(-1, 1, 2)
        if self.is_distorted:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            if hasattr(cv2, "undistortPointsIter"):   # OpenCV 4.x; 5.x folded it into undistortPoints
                norm = cv2.undistortPointsIter(pix, self.K, self.dist_coeffs, None, None, crit).reshape(-1, 2)
            else:
                norm = cv2.undistortPoints(pix, self.K, self.dist_coeffs, R=None, P=None, criteria=crit).reshape(-1, 2)
        else:
            norm = np.stack([(pix[:, 0, 0] - self.cx) / self.fx, (pix[:, 0, 1] - self.cy) / self.fy], axis=1)
        d = np.column_stack([norm, np.ones(len(norm))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d.reshape(shape + (3,))

    def with_mounting(self, mounting: Pose) -> "Camera":
        from dataclasses import replace
        return replace(self, mounting=mounting)
