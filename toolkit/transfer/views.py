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
