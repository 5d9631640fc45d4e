"""Which points a view has to consider: a time window around the exposure and the view frustum.

A mobile-mapping camera sees only the part of a strip scanned shortly before or after its
exposure, so the candidates of an image are first cut by time — points sorted by ``gps_time``
and two ``searchsorted`` calls give a contiguous slice — and then by the view frustum up to a
maximum range. Never is every point of a strip projected into every image.

Two frustum sets are used per view: the *queries* (points inside the image, between the
minimum depth and the maximum range, which may receive a vote) and the *occluders* (points whose
voxel can block a ray towards the camera: in front of the camera, within the range, inside the
frustum widened by a voxel diagonal). Only the occluders go into the view's voxel grid, so its
size is bounded by what one camera can see, not by the strip's length.

>>> times = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
>>> time_slice(times, 1.0, 0.5)
(1, 4)
"""

from __future__ import annotations

import numba
import numpy as np

from ..geometry import Camera, Pose


def time_slice(sorted_times: np.ndarray, t: float, window: float | None) -> tuple[int, int]:
    """Index range [lo, hi) of the points with |time - t| <= window (all points if window is None)."""
    if window is None:
        return 0, len(sorted_times)
    lo = int(np.searchsorted(sorted_times, t - window, side="left"))
    hi = int(np.searchsorted(sorted_times, t + window, side="right"))
    return lo, hi


def frustum_bounds(camera: Camera) -> np.ndarray:
    """(xmin, xmax, ymin, ymax) of the image in undistorted normalised coordinates x/z, y/z.

    The bounding box of the undistorted image border (so it is conservative for any lens).
    """
    w, h = camera.width, camera.height
    n = 64
    edge = np.concatenate([
        np.stack([np.linspace(-0.5, w - 0.5, n), np.full(n, -0.5)], 1),
        np.stack([np.linspace(-0.5, w - 0.5, n), np.full(n, h - 0.5)], 1),
        np.stack([np.full(n, -0.5), np.linspace(-0.5, h - 0.5, n)], 1),
        np.stack([np.full(n, w - 0.5), np.linspace(-0.5, h - 0.5, n)], 1)])
    if camera.is_distorted:
        import cv2
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        pix = edge.reshape(-1, 1, 2)
        if hasattr(cv2, "undistortPointsIter"):    # OpenCV 4.x; 5.x folded it into undistortPoints
            xy = cv2.undistortPointsIter(pix, camera.K, camera.dist_coeffs, None, None, crit)
        else:
            xy = cv2.undistortPoints(pix, camera.K, camera.dist_coeffs, R=None, P=None, criteria=crit)
        xy = xy.reshape(-1, 2)
    else:
        xy = np.stack([(edge[:, 0] - camera.cx) / camera.fx, (edge[:, 1] - camera.cy) / camera.fy], 1)
    return np.array([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()])


@numba.njit(cache=True)
def _frustum_kernel(pts, R, C, xmin, xmax, ymin, ymax, near, far, margin, out):
    for i in range(pts.shape[0]):
        dx = pts[i, 0] - C[0]
        dy = pts[i, 1] - C[1]
        dz = pts[i, 2] - C[2]
        zc = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
        if not (zc > near and zc <= far):
            out[i] = False
            continue
        xc = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
        yc = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
        out[i] = (xc >= xmin * zc - margin) and (xc <= xmax * zc + margin) and \
                 (yc >= ymin * zc - margin) and (yc <= ymax * zc + margin)


def frustum_mask(points: np.ndarray, camera: Camera, pose: Pose, far: float, margin: float = 0.0,
                 near: float = 1e-6, bounds: np.ndarray | None = None) -> np.ndarray:
    """(n,) bool: points with near < depth <= far + margin inside the frustum widened by ``margin`` metres."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    b = frustum_bounds(camera) if bounds is None else bounds
    # A plane x = xmin z moved sideways by m is only m / sqrt(1 + xmin^2) away from the old one.
    margin = float(margin) * float(np.sqrt(1.0 + np.max(np.abs(b)) ** 2))
    out = np.empty(len(pts), dtype=np.bool_)
    _frustum_kernel(pts, np.ascontiguousarray(pose.R, dtype=np.float64), np.ascontiguousarray(pose.t, dtype=np.float64),
                    float(b[0]), float(b[1]), float(b[2]), float(b[3]), float(near), float(far) + margin,
                    margin, out)
    return out


# -- block culling: time-ordered points are spatially coherent, so blocks of consecutive points
# have small bounding boxes; a view skips every block whose box misses its frustum. ------------
BLOCK = 2048


@numba.njit(cache=True)
def _block_bounds_kernel(pts, block, lo, hi):
    for b in range(lo.shape[0]):
        s = b * block
        e = min(s + block, pts.shape[0])
        for a in range(3):
            lo[b, a] = np.inf
            hi[b, a] = -np.inf
        for i in range(s, e):
            for a in range(3):
                v = pts[i, a]
                if v < lo[b, a]:
                    lo[b, a] = v
                if v > hi[b, a]:
                    hi[b, a] = v


def block_bounds(points: np.ndarray, block: int = BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned boxes (lo, hi), each (B, 3), of consecutive blocks of ``block`` points."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    nb = (len(pts) + block - 1) // block
    lo = np.empty((nb, 3))
    hi = np.empty((nb, 3))
    _block_bounds_kernel(pts, int(block), lo, hi)
    return lo, hi


def frustum_planes(camera: Camera, pose: Pose, far: float, margin: float = 0.0, near: float = 0.0,
                   bounds: np.ndarray | None = None) -> np.ndarray:
    """(6, 4) world planes (n, d), unit n, inside where n . x + d >= -margin: 4 sides, near, far."""
    b = frustum_bounds(camera) if bounds is None else bounds
    xmin, xmax, ymin, ymax = (float(v) for v in b)
    normals = np.array([[1.0, 0.0, -xmin], [-1.0, 0.0, xmax], [0.0, 1.0, -ymin], [0.0, -1.0, ymax],
                        [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    d = np.array([0.0, 0.0, 0.0, 0.0, -near, far]) + margin
    n_world = normals @ np.asarray(pose.R).T
    return np.column_stack([n_world, d - n_world @ np.asarray(pose.t)])


def boxes_in_frustum(lo: np.ndarray, hi: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """(B,) bool: boxes that may intersect the frustum (conservative: never drops one that does)."""
    n = planes[:, :3]
    # For each plane, the box corner farthest along its normal.
    far_corner = np.where(n[None, :, :] > 0, hi[:, None, :], lo[:, None, :])
    return (np.einsum("bpk,pk->bp", far_corner, n) + planes[None, :, 3] >= 0).all(axis=1)


def candidates(block_lo: np.ndarray, block_hi: np.ndarray, block_start: np.ndarray, lo: int, hi: int,
               camera: Camera, pose: Pose, far: float, margin: float, bounds: np.ndarray | None = None) -> np.ndarray:
    """Indices in [lo, hi) of the points in blocks whose boxes meet the view's frustum (up to ``far``)."""
    if hi <= lo or not len(block_start):
        return np.zeros(0, dtype=np.int64)
    b0 = max(int(np.searchsorted(block_start, lo, side="right")) - 1, 0)
    b1 = int(np.searchsorted(block_start, hi, side="left"))
    sel = b0 + np.flatnonzero(boxes_in_frustum(block_lo[b0:b1], block_hi[b0:b1],
                                               frustum_planes(camera, pose, far, margin, 0.0, bounds)))
    if not len(sel):
        return np.zeros(0, dtype=np.int64)
    starts = np.maximum(block_start[sel], lo)
    ends = np.minimum(np.append(block_start, np.iinfo(np.int64).max)[sel + 1], hi)
    return _ranges(starts, ends)


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    lengths = np.maximum(ends - starts, 0)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.repeat(starts - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return np.arange(total, dtype=np.int64) + offsets
