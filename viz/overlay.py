"""Geometry debugging pictures: points over the photo, occlusion decisions, voxel slices, ICP residuals.

* :func:`overlay_on_photo` — project points with the camera's full model (lens distortion
  included) into its photo and draw them, far first so near points stay on top, coloured by
  depth or by any colour mode; a misaligned calibration shows at once.
* :func:`occlusion_colors` — kept vs occluded for one image's decisions (a boolean mask from the
  transfer's occlusion test), to draw over the photo or render in 3D.
* :func:`voxel_slice` — one horizontal (or vertical) slab of a voxel grid as an image, each
  occupied cell coloured by its most frequent label, its point count, or any per-point value.
* :func:`icp_residuals` / :func:`residual_colors` — each point's distance to the nearest point
  of a reference cloud (after alignment), as colours.

>>> from toolkit.geometry import Camera, Pose
>>> cam = Camera("c", 8, 6, 4.0, 4.0, 3.5, 2.5)
>>> photo = np.zeros((6, 8, 3), np.uint8)
>>> out = overlay_on_photo(photo, np.array([[0.0, 0.0, 5.0]]), cam, Pose.identity(),
...                        colors=np.array([[255, 0, 0]], np.uint8), point_size=1)
>>> out.image[2, 3].tolist() == [255, 0, 0] or out.image[3, 4].tolist() == [255, 0, 0]
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from toolkit.errors import InputError
from toolkit.labels import CITYSCAPES

from .colors import Legend, mask_colors, ramp_colors


@dataclass(frozen=True)
class Overlay:
    image: np.ndarray        # (h, w, 3) uint8 photo with points drawn
    legend: Legend | None
    drawn: int               # points that fell inside the image


def overlay_on_photo(photo: np.ndarray, xyz: np.ndarray, camera, pose, colors: np.ndarray | None = None,
                     legend: Legend | None = None, point_size: int = 2, max_depth: float | None = None,
                     alpha: float = 1.0, dim_photo: float = 0.0) -> Overlay:
    """Draw points into ``photo`` (RGB, the camera's size); without ``colors``, colour by depth."""
    photo = np.asarray(photo)
    if photo.ndim == 2:
        photo = np.repeat(photo[..., None], 3, axis=2)
    if photo.shape[:2] != (camera.height, camera.width):
        raise InputError("photo", f"photo is {photo.shape[1]}x{photo.shape[0]}, camera {camera.name!r} is "
                         f"{camera.width}x{camera.height}", "pass the photo taken by this camera")
    proj = camera.project(np.asarray(xyz, dtype=np.float64), pose)
    ok = proj.valid.copy()
    if max_depth is not None:
        ok &= proj.depth <= max_depth
    idx = np.flatnonzero(ok)
    if colors is None:
        d = proj.depth[idx]
        hi = float(np.percentile(d, 98)) if len(d) else 1.0
        cols, legend = ramp_colors(d, 0.0, hi, "turbo", "depth [m]", ("0", f"{hi:.0f} m"))
    else:
        cols = np.asarray(colors, dtype=np.uint8)[idx]
    order = np.argsort(-proj.depth[idx], kind="stable")          # far first; near points end on top
    idx, cols = idx[order], cols[order]
    row = np.floor(proj.v[idx] + 0.5).astype(np.intp)
    col = np.floor(proj.u[idx] + 0.5).astype(np.intp)
    out = photo.astype(np.float32) * (1.0 - dim_photo)
    h, w = photo.shape[:2]
    s = max(1, int(point_size))
    lo, hi_ = (s - 1) // 2, s // 2
    for dr in range(-lo, hi_ + 1):
        for dc in range(-lo, hi_ + 1):
            r = np.clip(row + dr, 0, h - 1)
            c = np.clip(col + dc, 0, w - 1)
            out[r, c] = (1.0 - alpha) * out[r, c] + alpha * cols
    return Overlay(np.clip(out + 0.5, 0, 255).astype(np.uint8), legend, int(len(idx)))


def occlusion_colors(occluded: np.ndarray, in_view: np.ndarray | None = None) -> tuple[np.ndarray, Legend]:
    """Green = kept (the camera sees the point), red = occluded, for one image's decisions.

    With ``in_view`` the legend counts only the points inside the image (the others were not tested).
    """
    occluded = np.asarray(occluded, dtype=bool)
    rgb, legend = mask_colors(occluded if in_view is None else occluded[in_view], ("kept", "occluded"),
                              title="occlusion test" + ("" if in_view is None else " (points in view)"))
    if in_view is not None:
        rgb, _ = mask_colors(occluded)
    return rgb, legend


def voxel_slice(xyz: np.ndarray, voxel_size: float = 0.1, axis: str = "z", level: float | None = None,
                thickness: float | None = None, values: np.ndarray | None = None, labels: np.ndarray | None = None,
                scale: int | None = None, max_cells: int = 4_000_000, max_side: int = 1600) -> tuple[np.ndarray, Legend, dict]:
    """An image of the occupied cells of one slab of a voxel grid.

    The slab is ``thickness`` (default one voxel) around ``level`` along ``axis`` (default the
    median). Cells are coloured by their most frequent trainId when ``labels`` are given, by
    the mean of ``values`` when given, else by their point count. Image rows run along the
    other two axes in increasing order, north (or z) up; each cell is ``scale`` pixels (default:
    as many as keep the longer side within ``max_side``).
    Returns (image, legend, info with the grid origin, size and occupied count).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    axes = {"x": 0, "y": 1, "z": 2}
    if axis not in axes:
        raise InputError("--axis", f"slice axis must be x, y or z, got {axis!r}", "")
    if not voxel_size > 0:
        raise InputError("--voxel-size", f"voxel size must be > 0, got {voxel_size}", "the paper uses 0.1 m")
    a = axes[axis]
    u_ax, v_ax = [i for i in range(3) if i != a]
    level = float(np.median(xyz[:, a])) if level is None else float(level)
    thickness = voxel_size if thickness is None else float(thickness)
    # Cells on a fixed grid anchored at 0, so slices of different clouds line up.
    cell = np.floor(xyz / voxel_size).astype(np.int64)
    lo_k = int(np.floor((level - thickness / 2) / voxel_size + 1e-9))
    hi_k = int(np.floor((level + thickness / 2) / voxel_size - 1e-9))
    sel = (cell[:, a] >= lo_k) & (cell[:, a] <= hi_k)
    if not sel.any():
        raise InputError("--level", f"no points within {thickness} m of {axis} = {level:.2f}",
                         f"choose a level between {xyz[:, a].min():.2f} and {xyz[:, a].max():.2f}")
    cu, cv = cell[sel, u_ax], cell[sel, v_ax]
    u0, v0 = int(cu.min()), int(cv.min())
    nu, nv = int(cu.max()) - u0 + 1, int(cv.max()) - v0 + 1
    if nu * nv > max_cells:
        raise InputError("--voxel-size", f"the slice has {nu} x {nv} cells, more than {max_cells:,}",
                         "use bigger voxels or crop the cloud")
    flat = (cu - u0) * nv + (cv - v0)
    counts = np.bincount(flat, minlength=nu * nv)
    occupied = counts > 0
    if labels is not None:
        lab = CITYSCAPES.bins_from_train_ids(np.asarray(labels)[sel], where="labels")
        votes = np.zeros((nu * nv, CITYSCAPES.num_bins), np.int64)
        np.add.at(votes, (flat, lab), 1)
        cell_bin = np.argmax(votes, axis=1)
        from .colors import VOID_GREY

        palette = CITYSCAPES.colors.copy()
        palette[-1] = VOID_GREY
        rgb = palette[cell_bin]
        present = np.unique(cell_bin[occupied])
        legend = Legend(f"{axis} = {level:.2f} m, {voxel_size * 100:g} cm voxels",
                        tuple((CITYSCAPES.names[b], tuple(int(c) for c in palette[b])) for b in present))
    else:
        if values is not None:
            sums = np.bincount(flat, weights=np.asarray(values, dtype=np.float64)[sel], minlength=nu * nv)
            val = np.divide(sums, counts, out=np.zeros(nu * nv), where=occupied)
            title = "mean value"
        else:
            val = counts.astype(np.float64)
            title = "points per voxel"
        hi = float(np.percentile(val[occupied], 99)) if occupied.any() else 1.0
        rgb, legend = ramp_colors(val, 0.0, max(hi, 1e-9), "viridis", f"{title}, {axis} = {level:.2f} m")
    img = np.full((nu * nv, 3), 255, np.uint8)
    img[occupied] = rgb[occupied]
    img = img.reshape(nu, nv, 3).transpose(1, 0, 2)[::-1]   # rows = v axis (up = increasing), cols = u axis
    if scale is None:
        scale = int(np.clip(max_side // max(nu, nv), 1, 8))
    img = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
    info = {"axis": axis, "level": level, "thickness": thickness, "voxel_size": voxel_size,
            "origin": [u0 * voxel_size, v0 * voxel_size], "cells": [nu, nv], "occupied": int(occupied.sum())}
    return np.ascontiguousarray(img), legend, info


def icp_residuals(source: np.ndarray, reference: np.ndarray, max_distance: float | None = None,
                  workers: int = 1, to_plane: bool = False, normal_neighbours: int = 12) -> np.ndarray:
    """Distance of each source point to the reference (inf beyond ``max_distance``).

    Point-to-point by default: to the nearest reference point. With ``to_plane``: along the
    nearest reference point's normal (from its ``normal_neighbours`` nearest neighbours) — what
    point-to-plane ICP minimises, and free of the scan-line spacing that point-to-point shows.
    """
    from scipy.spatial import cKDTree

    ref = np.asarray(reference, dtype=np.float64)
    src = np.asarray(source, dtype=np.float64)
    centre = ref.mean(axis=0) if len(ref) else np.zeros(3)     # keep UTM-sized numbers small
    ref, src = ref - centre, src - centre
    tree = cKDTree(ref)
    d, idx = tree.query(src, k=1, distance_upper_bound=np.inf if max_distance is None else float(max_distance),
                        workers=workers)
    if not to_plane:
        return d
    found = np.isfinite(d)
    normals = reference_normals(ref, tree, normal_neighbours, workers)
    out = np.full(len(src), np.inf)
    j = idx[found]
    out[found] = np.abs(np.einsum("ij,ij->i", src[found] - ref[j], normals[j]))
    return out


def reference_normals(points: np.ndarray, tree=None, k: int = 12, workers: int = 1,
                      chunk: int = 200_000) -> np.ndarray:
    """(n, 3) unit normals: the smallest principal axis of each point's ``k`` nearest neighbours."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    tree = tree or cKDTree(pts)
    k = int(min(max(3, k), len(pts)))
    out = np.empty_like(pts)
    for start in range(0, len(pts), chunk):
        block = pts[start:start + chunk]
        _, nn = tree.query(block, k=k, workers=workers)
        nb = pts[nn] - pts[nn].mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", nb, nb)
        _, vecs = np.linalg.eigh(cov)
        out[start:start + chunk] = vecs[:, :, 0]
    return out


def residual_colors(residuals: np.ndarray, vmax: float | None = None) -> tuple[np.ndarray, Legend]:
    """Colour residuals from 0 (dark) to ``vmax`` (bright; default the 95th percentile); inf -> grey."""
    r = np.asarray(residuals, dtype=np.float64)
    finite = np.isfinite(r)
    if vmax is None:
        vmax = float(np.percentile(r[finite], 95)) if finite.any() else 1.0
    vmax = max(vmax, 1e-6)
    rgb, legend = ramp_colors(np.where(finite, r, 0.0), 0.0, vmax, "magma", "ICP residual",
                              ("0", f"{vmax * 100:.1f} cm"))
    rgb[~finite] = (160, 160, 160)
    return rgb, legend


def occlusion_decisions(xyz: np.ndarray, view, voxel_size: float = 0.10, margin: float | None = None,
                        margin_rel: float = 0.03, levels: int = 5, options=None, times: np.ndarray | None = None,
                        exposure_time: float | None = None) -> np.ndarray:
    """(n,) bool: True where the transfer's occlusion test hides a point from ``view``'s camera.

    The transfer's own decision (:func:`toolkit.transfer.core.occlusion_decisions`) with
    ``options`` (a :class:`~toolkit.transfer.core.TransferOptions`; default lt-transfer's
    defaults with the given voxel size, levels and margins). Points outside the image or the
    depth limits are not asked and count as not occluded.
    """
    from toolkit.transfer.core import TransferOptions, occlusion_decisions as decide

    if options is None:
        options = TransferOptions(voxel_size=voxel_size, levels=levels, margin=margin, margin_rel=margin_rel)
    return decide(xyz, view.camera, view.pose, options, times=times, exposure_time=exposure_time).hidden
