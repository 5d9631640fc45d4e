"""Occlusion tests for the label transfer: voxel ray tracing (two tracers) and a z-buffer.

Ray tracing (the paper's section 3.2.2): a point ``P`` is *occluded* for a camera centred at
``C`` when the segment from ``P`` to ``C`` meets an occupied voxel of the strip's grid. The
point's own voxel and its immediate surroundings must not count, or every surface would hide
itself; so the segment starts at ``P' = P + s (C - P) / |C - P|``, pulled back towards the
camera by ``s = margin + margin_rel * |C - P|`` metres. The absolute part (default 2 voxels, more
than a voxel's diagonal) leaves the point's own voxel behind; the relative part covers grazing
views, where a ray from a road point stays inside the one-voxel-thick road layer for
``voxel / tan(elevation)`` metres — a distance that grows with the range. Segments shorter than
``s`` are never occluded. ``camera_margin`` likewise stops the segment short of the camera, for
rigs whose scanner sees the vehicle the cameras sit on (nuScenes' LiDAR hits its own car). Both tracers answer the same question, "does the closed segment
``[P', C]`` meet an occupied voxel", so they agree except on rays that graze a voxel edge:

* :func:`occluded_pyramid` — our own tracer: a 3-D DDA (Amanatides & Woo) over the voxel
  pyramid of :class:`~toolkit.transfer.voxels.VoxelGrid`. At each step it takes the coarsest
  level whose cell around the current position is empty and jumps to that cell's exit, so the
  empty space between a camera and the scene costs a few steps; only near surfaces does it walk
  single voxels. A compiled numba kernel, parallel over rays.
* :class:`Open3DTracer` — the reference: Open3D's ``RaycastingScene`` over a triangle mesh of the
  grid's *exposed* faces (faces between an occupied and an empty voxel). Rays are cast from
  ``C`` with the unnormalised direction ``P' - C`` and ``tfar = 1``, so one scalar ``tfar``
  serves every ray. (``compute_occupancy`` would be wrong on a mesh of closed boxes; exposed faces
  form closed surfaces and the hit test does not care.)

The z-buffer (:func:`zbuffer_visible`) is the fast alternative: the same points splatted into a
per-image depth buffer (square footprints of about one voxel), a point is visible when its depth
is within a tolerance of the nearest depth in its pixel.
"""

from __future__ import annotations

import numpy as np

from ..errors import MissingDependencyError
from ._kernels import (_depth_test, _group_keys, _groups_of_sorted, _pack_level, _pack_rows_kernel, _splat_min_depth,
                       _answer_queries, _group_ids, _group_probes, _query_keys, _split_queries, _trace_grouped, _trace_grouped_extremes, _trace_grouped_fps,
                       _trace_probes, _trace_pulled, _trace_segments, _voxel_groups)
from .voxels import VoxelGrid, cell_indices, unpack_keys

TRACERS = ("pyramid", "open3d")


# -- pull-back of the segment start --------------------------------------------------------------
def pulled_back(points: np.ndarray, centre: np.ndarray, margin: float, margin_rel: float,
                camera_margin: float = 0.0):
    """Segment starts ``P'``, ends ``C'`` and a mask of the points whose segment is long enough to trace."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(centre, dtype=np.float64)[None, :] - pts
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    skip = margin + margin_rel * length
    ok = length > skip + camera_margin
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(ok, skip / length, 0.0)
        g = np.where(ok, 1.0 - camera_margin / length, 1.0)
    return pts + d * f[:, None], pts + d * g[:, None], ok


# -- our pyramid DDA -------------------------------------------------------------------------------
def occluded_pyramid(grid: VoxelGrid, points: np.ndarray, centre: np.ndarray, margin: float, margin_rel: float = 0.0,
                     far_level: int = 0, near: float = 0.0, camera_margin: float = 0.0,
                     near_rel: float = 0.0) -> np.ndarray:
    """(n,) bool: is the segment from each (pulled-back) point to ``centre`` blocked?

    The coarse level ``far_level`` blocks beyond ``near + near_rel * |C - P|`` metres from the
    segment's start."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    centre = np.ascontiguousarray(centre, dtype=np.float64).reshape(3)
    cell_indices(centre[None], grid.origin, grid.voxel_size, where="camera centre")  # range check
    out = np.empty(len(pts), dtype=np.bool_)
    if len(pts):
        _trace_pulled(grid.table, grid.levels, pts, centre, grid.origin, 1.0 / grid.voxel_size,
                      float(margin), float(margin_rel), float(camera_margin), int(min(far_level, grid.levels)),
                      float(near), float(near_rel), out)
    return out


def occluded_pyramid_grouped(grid: VoxelGrid, points: np.ndarray, centre: np.ndarray, margin: float,
                             margin_rel: float = 0.0, far_level: int = 0, near: float = 0.0, camera_margin: float = 0.0,
                             near_rel: float = 0.0, group_level: int = 0, return_refined: bool = False,
                             probes: int = 2):
    """:func:`occluded_pyramid` with probes per cell of pyramid level ``group_level`` (0: the voxel),
    in one compiled pass: where a cell's probes agree its other points take their answer, where
    they differ every point of the cell is traced (see :func:`occluded_by_voxel`). ``probes``: 6
    (its extreme points along x, y and z, ties broken lexicographically, so the answer does not
    depend on the order of the points; cells of at most six points are traced point by point —
    what the transfer uses), 2 (the cell's first point and the one farthest from it) or another
    number (farthest-point sampling). Measured on the bench street's views (1.7 M points, 0.34-1.0 M queries per view):
    level 0 / 2 probes 1.4-1.8x faster than tracing every point, 99.92-99.95 % equal decisions;
    level 2 / 6 probes 2.65-3.0x, 99.97-99.99 %; level 1 / 6 probes 1.7-2.3x, 99.99 %.

    ``return_refined``: also the share of the points that were traced one by one.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    centre = np.ascontiguousarray(centre, dtype=np.float64).reshape(3)
    cell_indices(centre[None], grid.origin, grid.voxel_size, where="camera centre")  # range check
    n = len(pts)
    out = np.empty(n, dtype=np.bool_)
    if not n:
        return (out, 0.0) if return_refined else out
    keys = np.empty(n, dtype=np.int64)
    _pack_level(cell_indices(pts, grid.origin, grid.voxel_size), int(group_level), keys)
    order = np.argsort(keys)
    group_start = np.empty(n + 1, dtype=np.int64)
    probe_b = np.empty(n, dtype=np.int64)
    ng = _groups_of_sorted(keys[order], pts, order, group_start, probe_b)
    refined = np.empty(ng, dtype=np.bool_)
    if probes == 6:
        _trace_grouped_extremes(grid.table, grid.levels, pts, order, group_start[:ng + 1], centre, grid.origin,
                                1.0 / grid.voxel_size, float(margin), float(margin_rel), float(camera_margin),
                                int(min(far_level, grid.levels)), float(near), float(near_rel), out, refined)
    elif probes != 2:
        _trace_grouped_fps(grid.table, grid.levels, pts, order, group_start[:ng + 1], centre, grid.origin,
                           1.0 / grid.voxel_size, float(margin), float(margin_rel), float(camera_margin),
                           int(min(far_level, grid.levels)), float(near), float(near_rel), int(probes), out, refined)
    else:
        _trace_grouped(grid.table, grid.levels, pts, order, group_start[:ng + 1], probe_b[:ng], centre, grid.origin,
                   1.0 / grid.voxel_size, float(margin), float(margin_rel), float(camera_margin),
                       int(min(far_level, grid.levels)), float(near), float(near_rel), out, refined)
    if return_refined:
        sizes = np.diff(group_start[:ng + 1])
        return out, float(sizes[refined].sum()) / n
    return out


def occluded_pyramid_grouped_keys(grid: VoxelGrid, points: np.ndarray, qidx: np.ndarray, qkeys: np.ndarray,
                                  centre: np.ndarray, margin: float, margin_rel: float = 0.0, far_level: int = 0,
                                  near: float = 0.0, camera_margin: float = 0.0, near_rel: float = 0.0,
                                  group_level: int = 2, split_level: int | None = None) -> np.ndarray:
    """:func:`occluded_pyramid_grouped` with six probes for the queries ``points[qidx]`` whose cell
    keys of level ``group_level`` (:func:`~toolkit.transfer._kernels.pack_key`; the queries must be
    occupied in ``grid``, so its cells of that level bound the groups) are given: what ``core._decide``'s
    one-pass kernel hands over. Groups come from a hash of the keys (no sort, no gather of the
    queries); the decisions are those of :func:`occluded_pyramid_grouped` (its probes do not
    depend on the order of a cell's points). ``split_level`` (< ``group_level``; None: off): a cell
    whose probes differ is split into its child cells, each probed the same way, down to that
    level, where the cells whose probes differ are traced point by point (fewer rays, decisions
    no longer exactly those of :func:`occluded_pyramid_grouped`). Returns (len(qidx),) bool in
    ``qidx`` order."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    centre = np.ascontiguousarray(centre, dtype=np.float64).reshape(3)
    cell_indices(centre[None], grid.origin, grid.voxel_size, where="camera centre")  # range check
    if not len(qidx):
        return np.zeros(0, dtype=np.bool_)
    args = (centre, grid.origin, 1.0 / grid.voxel_size, float(margin), float(margin_rel), float(camera_margin),
            int(min(far_level, grid.levels)), float(near), float(near_rel))
    finest = 7 if split_level is None else int(max(0, split_level))
    return _probe_cells(grid, pts, np.ascontiguousarray(qidx, dtype=np.int64),
                        np.ascontiguousarray(qkeys, dtype=np.int64), finest, args)


def _probe_cells(grid: VoxelGrid, pts: np.ndarray, qidx: np.ndarray, qkeys: np.ndarray, finest: int,
                 args: tuple) -> np.ndarray:
    """The decisions of :func:`occluded_pyramid_grouped_keys` for the queries ``pts[qidx]`` (their
    cell keys ``qkeys``, any levels): one pass groups them, one picks each cell's six probes, the
    probes are traced, one pass gives every query its cell's answer or traces it; cells coarser
    than ``finest`` whose probes differ are split into their child cells instead."""
    n = len(qidx)
    gid = np.empty(n, dtype=np.int64)
    # The queries are occupied, so the grid's cells of their levels bound the groups (and size
    # the hash table: sized by the key runs alone it can be many times the cells, out of cache).
    present = np.flatnonzero(np.bincount((qkeys >> 60) & 7, minlength=8))
    bound = int(sum(grid.counts[lv] for lv in present)) if present.max() <= grid.levels else 0
    ng = _group_ids(qkeys, bound, gid)
    probe = np.empty((ng, 6), dtype=np.int64)
    ext = np.empty((ng, 6, 3), dtype=np.float64)
    size = np.empty(ng, dtype=np.int64)
    _group_probes(qidx, gid, pts, probe, ext, size)
    answer = np.empty(ng, dtype=np.int8)
    _trace_probes(grid.table, grid.levels, pts, probe, size, ng, *args, answer)
    m = 0
    if finest < 7:
        sel = np.empty(n, dtype=np.int64)
        members = np.empty(n, dtype=np.int64)
        child = np.empty(n, dtype=np.int64)
        m = _split_queries(pts, qidx, qkeys, gid, answer, size, grid.origin, args[2], int(finest), sel, members, child)
        if m:
            sub = _probe_cells(grid, pts, members[:m], child[:m], finest, args)
    out = np.empty(n, dtype=np.bool_)
    _answer_queries(grid.table, grid.levels, pts, qidx, gid, answer, *args, out)
    if m:
        out[sel[:m]] = sub
    return out


def segments_blocked_pyramid(grid: VoxelGrid, starts: np.ndarray, end: np.ndarray, far_level: int = 0,
                             near: float = 0.0) -> np.ndarray:
    """(n,) bool for segments ``starts[i] -> end`` given in world coordinates (no pull-back)."""
    inv = 1.0 / grid.voxel_size
    a = (np.ascontiguousarray(starts, dtype=np.float64).reshape(-1, 3) - grid.origin) * inv
    b = (np.asarray(end, dtype=np.float64).reshape(3) - grid.origin) * inv
    out = np.empty(len(a), dtype=np.bool_)
    if len(a):
        _trace_segments(grid.table, grid.levels, np.ascontiguousarray(a), np.ascontiguousarray(b),
                        int(min(far_level, grid.levels)), float(near) * inv, out)
    return out


# -- Open3D reference over exposed voxel faces ------------------------------------------------------
# For each of the six face directions: the neighbour offset and the face's four corners, as
# offsets from the voxel's minimum corner.
_FACES = []
for _axis in range(3):
    for _side in (0, 1):
        _nb = np.zeros(3, dtype=np.int64)
        _nb[_axis] = 1 if _side else -1
        _u, _w = [a for a in range(3) if a != _axis]
        _corners = np.zeros((4, 3))
        _corners[:, _axis] = _side
        for _c, (_du, _dw) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
            _corners[_c, _u] = _du
            _corners[_c, _w] = _dw
        _FACES.append((_nb, _corners))


def exposed_faces(grid: VoxelGrid, offset: np.ndarray | None = None, level: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of the faces between occupied and empty cells of one pyramid level.

    Returns (vertices (4F, 3) float32 in metres relative to ``offset`` (default: the grid origin),
    triangles (2F, 3) uint32). Vertices are not shared between faces.
    """
    keys = grid.level_keys(level)
    cells = unpack_keys(keys)
    size = grid.voxel_size * (1 << int(level))
    base = (grid.origin if offset is None else grid.origin - np.asarray(offset, dtype=np.float64))
    verts, tris = [], []
    count = 0
    for nb, corners in _FACES:
        packed = _pack_rows(cells + nb, level)
        pos = np.searchsorted(keys, packed)
        present = (pos < len(keys)) & (keys[np.minimum(pos, len(keys) - 1)] == packed)
        faces = cells[~present]
        if not len(faces):
            continue
        v = (faces[:, None, :] + corners[None, :, :]) * size + base
        verts.append(v.reshape(-1, 3))
        first = count + 4 * np.arange(len(faces), dtype=np.int64)
        t = np.stack([np.stack([first, first + 1, first + 2], 1), np.stack([first, first + 2, first + 3], 1)], 1)
        tris.append(t.reshape(-1, 3))
        count += 4 * len(faces)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return (np.concatenate(verts).astype(np.float32), np.concatenate(tris).astype(np.uint32))


def _pack_rows(ijk: np.ndarray, level: int = 0) -> np.ndarray:
    out = np.empty(len(ijk), dtype=np.int64)
    _pack_rows_kernel(np.ascontiguousarray(ijk, dtype=np.int64), int(level), out)
    return out


def _open3d():
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover - open3d is an optional extra
        raise MissingDependencyError("open3d", "the open3d occlusion tracer", "open3d") from None
    return o3d


class Open3DTracer:
    """Open3D ``RaycastingScene`` over the exposed faces of a :class:`VoxelGrid`.

    ``offset`` (default: the grid origin) is subtracted from all coordinates so that float32
    keeps millimetres; pass a point near the queries (e.g. the camera centre). With
    ``far_level`` > 0 a second scene holds the exposed faces of that pyramid level, used for the
    part of each segment farther than ``near`` metres from its start (as the pyramid tracer does).
    """

    def __init__(self, grid: VoxelGrid, offset: np.ndarray | None = None, far_level: int = 0):
        self.grid = grid
        self.offset = np.asarray(grid.origin if offset is None else offset, dtype=np.float64)
        self.far_level = int(min(far_level, grid.levels))
        self.scene, self.n_triangles = self._scene(0)
        self.far_scene, self.n_far_triangles = self._scene(self.far_level) if self.far_level else (None, 0)

    def _scene(self, level: int):
        o3d = _open3d()
        vertices, triangles = exposed_faces(self.grid, self.offset, level)
        scene = o3d.t.geometry.RaycastingScene()
        if len(triangles):
            scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
        return scene, len(triangles)

    @staticmethod
    def _test(scene, n_triangles, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Segments a[i] -> b[i] (offset coordinates): any hit with 0 <= t <= 1."""
        if not len(a) or n_triangles == 0:
            return np.zeros(len(a), dtype=np.bool_)
        o3d = _open3d()
        rays = np.empty((len(a), 6), dtype=np.float32)
        rays[:, :3] = a
        rays[:, 3:] = b - a
        return scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy().astype(np.bool_)

    def segments_blocked(self, starts: np.ndarray, end: np.ndarray, near=0.0) -> np.ndarray:
        """(n,) bool: does the segment from each start to ``end`` (one point or one per start) meet an occupied cell?
        ``near``: one distance or one per start."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3) - self.offset
        end = np.asarray(end, dtype=np.float64)
        c = np.broadcast_to(end.reshape(-1, 3) - self.offset, starts.shape)
        if self.far_scene is None:
            return self._test(self.scene, self.n_triangles, c, starts)   # cast from the camera centre
        d = c - starts
        length = np.sqrt(np.einsum("ij,ij->i", d, d))
        f = np.minimum(1.0, np.divide(near, length, out=np.ones_like(length), where=length > 0))
        split = starts + d * f[:, None]
        hit = self._test(self.scene, self.n_triangles, split, starts)
        far = (f < 1.0) & ~hit
        hit[far] = self._test(self.far_scene, self.n_far_triangles, c[far], split[far])
        return hit

    def occluded(self, points: np.ndarray, centre: np.ndarray, margin: float, margin_rel: float = 0.0,
                 near: float = 0.0, camera_margin: float = 0.0, near_rel: float = 0.0) -> np.ndarray:
        starts, ends, ok = pulled_back(points, centre, margin, margin_rel, camera_margin)
        out = np.zeros(len(starts), dtype=np.bool_)
        if ok.any():
            if near_rel:
                d = np.asarray(centre, dtype=np.float64)[None, :] - np.asarray(points, dtype=np.float64).reshape(-1, 3)
                near = near + near_rel * np.sqrt(np.einsum("ij,ij->i", d, d))[ok]
            out[ok] = self.segments_blocked(starts[ok], ends[ok] if camera_margin > 0 else centre, near)
        return out


def occluded(grid: VoxelGrid, points: np.ndarray, centre: np.ndarray, margin: float, margin_rel: float = 0.0,
             tracer: str = "pyramid", far_level: int = 0, near: float = 0.0, camera_margin: float = 0.0,
             per_voxel: bool = False, near_rel: float = 0.0, group_level: int = 0,
             split_level: int | None = None, group_rel: float = 0.0) -> np.ndarray:
    """Occlusion of ``points`` seen from ``centre`` with the chosen tracer (see module docstring).

    ``per_voxel``: trace probes per cell instead of every point: with the pyramid tracer per cell
    of ``group_level`` (:func:`occluded_pyramid_grouped`, the cell's extreme points along x, y,
    z; :func:`occluded_pyramid_grouped_keys`, with ``split_level`` as there), with Open3D two
    probes per voxel (:func:`occluded_by_voxel`).
    """
    if tracer == "pyramid":
        if per_voxel:
            pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
            cell_indices(pts, grid.origin, grid.voxel_size)        # range check
            keys = np.empty(len(pts), dtype=np.int64)
            _query_keys(pts, np.ascontiguousarray(centre, dtype=np.float64).reshape(3), grid.origin,
                        1.0 / grid.voxel_size, int(group_level), float(group_rel),
                        0 if split_level is None else int(max(split_level, 0)), keys)
            return occluded_pyramid_grouped_keys(grid, pts, np.arange(len(pts), dtype=np.int64), keys, centre, margin,
                                                 margin_rel, far_level, near, camera_margin, near_rel,
                                                 int(group_level), split_level)

        def trace(p):
            return occluded_pyramid(grid, p, centre, margin, margin_rel, far_level, near, camera_margin, near_rel)
    elif tracer == "open3d":
        o3d_tracer = Open3DTracer(grid, offset=centre, far_level=far_level)

        def trace(p):
            return o3d_tracer.occluded(p, centre, margin, margin_rel, near, camera_margin, near_rel)
    else:
        raise ValueError(f"unknown tracer {tracer!r}; use one of {TRACERS}")
    return occluded_by_voxel(grid, points, trace) if per_voxel else trace(points)


def occluded_by_voxel(grid: VoxelGrid, points: np.ndarray, trace) -> np.ndarray:
    """Per-point occlusion from two traced probes per voxel; ``trace(points) -> (n,) bool`` is any tracer.

    The points of one level-0 voxel have nearly the same segment to the camera (their starts lie
    within a voxel diagonal, and the segments converge on the camera centre), so they are mostly
    all occluded or all not. Per voxel, two probes are traced: the voxel's first point and the
    point farthest from it. If they agree, every point of the voxel takes their answer; if they
    disagree (a shadow edge crosses the voxel) every point of the voxel is traced on its own. The
    probes always get their own exact answers; a point can only differ from its own trace when
    both probes lie on one side of an edge and it lies on the other (measured: 99.98 % of the
    decisions agree with tracing every point on the bench street, ``lt-bench`` case
    ``transfer_vs_naive`` reports it; 99.5 % on an adversarial scene of boxes over a noisy plane).
    With about two points per voxel this saves little; at mobile-mapping densities (5-10 points
    per 10 cm voxel on nearby surfaces) it traces a fraction of the rays.

    >>> g = VoxelGrid.from_points(np.array([[5.05, 0.05, 0.05]]), 0.1, origin=np.zeros(3))
    >>> pts = np.array([[7.01, 0.02, 0.02], [7.05, 0.05, 0.05], [7.09, 0.08, 0.08], [3.0, 3.0, 3.0]])
    >>> occluded_by_voxel(g, pts, lambda p: occluded_pyramid(g, p, np.array([2.0, 0.05, 0.05]), 0.2)).tolist()
    [True, True, True, False]
    """
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    if n < 3:
        return np.asarray(trace(pts), dtype=np.bool_)
    keys = np.empty(n, dtype=np.int64)
    _pack_level(cell_indices(pts, grid.origin, grid.voxel_size), 0, keys)
    order = np.argsort(keys, kind="stable")
    ps = np.ascontiguousarray(pts[order])
    group_start = np.empty(n + 1, dtype=np.int64)
    probe_b = np.empty(n, dtype=np.int64)
    ng = _voxel_groups(keys[order], ps, group_start, probe_b)
    group_start, probe_b = group_start[:ng + 1], probe_b[:ng]
    probe_a = group_start[:-1]
    counts = np.diff(group_start)
    two = probe_b != probe_a
    answers = np.asarray(trace(ps[np.concatenate([probe_a, probe_b[two]])]), dtype=np.bool_)
    ra = answers[:ng]
    rb = ra.copy()
    rb[two] = answers[ng:]
    out_sorted = np.repeat(ra, counts)
    out_sorted[probe_b] = rb
    split = np.flatnonzero(ra != rb)
    if len(split):
        lengths = counts[split]
        members = np.repeat(group_start[split] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths) + \
            np.arange(int(lengths.sum()), dtype=np.int64)
        out_sorted[members] = np.asarray(trace(ps[members]), dtype=np.bool_)
    out = np.empty(n, dtype=np.bool_)
    out[order] = out_sorted
    return out


# -- z-buffer --------------------------------------------------------------------------------------
def zbuffer_visible(u: np.ndarray, v: np.ndarray, depth: np.ndarray, occluders: np.ndarray, queries: np.ndarray,
                    width: int, height: int, focal: float, footprint: float = 0.10, max_radius: int = 4,
                    tol_abs: float = 0.2, tol_rel: float = 0.02) -> np.ndarray:
    """(len(queries),) bool: which query points are visible in a depth buffer of the occluders.

    ``u, v, depth`` are the projections of all points; ``occluders`` and ``queries`` are index
    arrays into them (queries must lie inside the image). Each occluder covers a square of about
    ``footprint`` metres (at most ``2 max_radius + 1`` pixels wide); a query is visible when its
    depth exceeds the buffer's by no more than ``max(tol_abs, tol_rel * depth)``.
    """
    zbuf = np.full((int(height), int(width)), np.inf, dtype=np.float64)
    u = np.ascontiguousarray(u, dtype=np.float64)
    v = np.ascontiguousarray(v, dtype=np.float64)
    depth = np.ascontiguousarray(depth, dtype=np.float64)
    occ = np.ascontiguousarray(occluders, dtype=np.int64)
    q = np.ascontiguousarray(queries, dtype=np.int64)
    _splat_min_depth(u, v, depth, occ, float(focal), float(footprint), int(max_radius), zbuf)
    out = np.empty(len(q), dtype=np.bool_)
    _depth_test(u, v, depth, q, zbuf, float(tol_abs), float(tol_rel), out)
    return out
