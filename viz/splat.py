"""A pure-numpy/numba z-buffer splat renderer: the backend that works everywhere.

Each point is projected with the toolkit's camera model (lens distortion included, so a render
from an exposure pose lines up with the photo) and drawn as a square of ``point_size`` pixels;
per pixel the nearest point wins. Besides the image, the result holds the depth buffer and the
index of the point seen at each pixel (-1 where none), which tests and overlays use.

Sizes: ``point_size`` is in pixels; ``world_size`` (metres) makes near points bigger than far
ones (diameter f * world_size / depth, clipped to 1 .. ``max_size`` pixels).

>>> from viz.views import look_at
>>> v = look_at((0, 0, 0), (10, 0, 0), width=32, height=24, fov_deg=60)
>>> r = render_splat(np.array([[10.0, 0, 0], [12.0, 0, 0]]), np.array([[255, 0, 0], [0, 0, 255]], np.uint8), v)
>>> r.image[12, 16].tolist(), int(r.index[12, 16])            # the nearer red point hides the blue one
([255, 0, 0], 0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from toolkit.errors import InputError


@dataclass(frozen=True)
class RenderResult:
    image: np.ndarray    # (h, w, 3) uint8
    depth: np.ndarray    # (h, w) float32, inf where empty
    index: np.ndarray    # (h, w) int64 point index seen at the pixel, -1 where empty

    @property
    def covered(self) -> np.ndarray:
        return self.index >= 0


@numba.njit(cache=True, nogil=True)
def _splat_kernel(u, v, depth, valid, half_lo, half_hi, width, height, zbuf, index):
    for i in range(u.shape[0]):
        if not valid[i]:
            continue
        col = int(np.floor(u[i] + 0.5))
        row = int(np.floor(v[i] + 0.5))
        d = depth[i]
        r0 = max(row - half_lo[i], 0)
        r1 = min(row + half_hi[i], height - 1)
        c0 = max(col - half_lo[i], 0)
        c1 = min(col + half_hi[i], width - 1)
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if d < zbuf[r, c]:
                    zbuf[r, c] = d
                    index[r, c] = i


def splat_sizes(depth: np.ndarray, fx: float, point_size: float, world_size: float | None,
                max_size: int) -> np.ndarray:
    """Per-point splat diameter in whole pixels."""
    if world_size is None:
        return np.full(len(depth), max(1, int(round(point_size))), dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        size = fx * world_size / np.where(depth > 0, depth, np.inf)
    return np.clip(np.round(size), 1, max_size).astype(np.int64)


def render_splat(xyz: np.ndarray, rgb: np.ndarray, view, point_size: float = 2.0, world_size: float | None = None,
                 max_size: int = 8, background=(255, 255, 255)) -> RenderResult:
    """Render coloured points from ``view`` (a :class:`viz.views.View`)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    rgb = np.asarray(rgb, dtype=np.uint8)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or rgb.shape != xyz.shape:
        raise InputError("render", f"need (n, 3) points and (n, 3) colours, got {xyz.shape} and {rgb.shape}", "")
    h, w = view.height, view.width
    proj = view.project(xyz)
    sizes = splat_sizes(proj.depth, view.camera.fx, point_size, world_size, max_size)
    half_lo = (sizes - 1) // 2
    half_hi = sizes // 2
    zbuf = np.full((h, w), np.inf, dtype=np.float64)
    index = np.full((h, w), -1, dtype=np.int64)
    _splat_kernel(proj.u, proj.v, proj.depth, proj.valid, half_lo, half_hi, w, h, zbuf, index)
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = np.asarray(background, dtype=np.uint8)
    hit = index >= 0
    image[hit] = rgb[index[hit]]
    return RenderResult(image, zbuf.astype(np.float32), index)
