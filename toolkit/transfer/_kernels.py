"""Compiled kernels of the transfer, kept in one module on purpose.

numba's on-disk cache is keyed by the source file of each function: a kernel that inlines a
function from another file would keep a stale copy after that file changes. So the hash set,
the voxel-pyramid tracer, the z-buffer and the vote kernels all live here.
"""

from __future__ import annotations

import numba
import numpy as np

COORD_BITS = 19                     # cell index range per axis: -2**19 .. 2**19 - 1
COORD_BIAS = 1 << COORD_BITS
COORD_MASK = (1 << (COORD_BITS + 1)) - 1
MAX_LEVELS = 7                      # levels 0..7 fit the 3 level bits of a key
EMPTY_KEY = -1
# Multipliers of a murmur-style finaliser, as signed 64-bit ints (numba keeps int64 arithmetic,
# which wraps like unsigned; the masks make the right shifts logical).
_HASH_M1 = np.int64(-49064778989728563)      # 0xFF51AFD7ED558CCD
_HASH_M2 = np.int64(-4265267296055464877)    # 0xC4CEB9FE1A85EC53


@numba.njit(cache=True, inline="always")
def pack_key(level, i, j, k):
    """(level, i, j, k) -> one non-negative int64 (level in bits 60..62, 20 bits per axis)."""
    return ((np.int64(level) << 60) | ((np.int64(i) + COORD_BIAS) << 40)
            | ((np.int64(j) + COORD_BIAS) << 20) | (np.int64(k) + COORD_BIAS))


@numba.njit(cache=True, inline="always")
def _slot(key, mask):
    h = key ^ ((key >> 33) & 0x7FFFFFFF)
    h = h * _HASH_M1
    h = h ^ ((h >> 33) & 0x7FFFFFFF)
    h = h * _HASH_M2
    h = h ^ ((h >> 33) & 0x7FFFFFFF)
    return h & mask


@numba.njit(cache=True)
def _insert_all(table, keys):
    mask = np.int64(len(table) - 1)
    for n in range(len(keys)):
        key = keys[n]
        s = _slot(key, mask)
        while True:
            cur = table[s]
            if cur == key:
                break
            if cur == EMPTY_KEY:
                table[s] = key
                break
            s = (s + 1) & mask


@numba.njit(cache=True, inline="always")
def table_contains(table, mask, key):
    s = _slot(key, mask)
    while True:
        cur = table[s]
        if cur == key:
            return True
        if cur == EMPTY_KEY:
            return False
        s = (s + 1) & mask


@numba.njit(cache=True)
def _contains_many(table, keys, out):
    mask = np.int64(len(table) - 1)
    for n in range(len(keys)):
        out[n] = table_contains(table, mask, keys[n])


@numba.njit(cache=True)
def _cell_indices(pts, origin, inv_size, out):
    """floor((p - origin) / size) per axis; returns False when an index leaves the key range."""
    ok = True
    lim = COORD_BIAS
    for n in range(pts.shape[0]):
        for a in range(3):
            c = np.floor((pts[n, a] - origin[a]) * inv_size)
            if not (c >= -lim and c < lim):
                ok = False
                c = 0.0
            out[n, a] = np.int64(c)
    return ok


@numba.njit(cache=True)
def _pack_level(ijk, level, out):
    for n in range(ijk.shape[0]):
        out[n] = pack_key(level, ijk[n, 0] >> level, ijk[n, 1] >> level, ijk[n, 2] >> level)


@numba.njit(cache=True, inline="always")
def _exit_t(ci, cj, ck, s, ax, ay, az, dx, dy, dz, ix, iy, iz):
    """Segment parameter where it leaves cell (ci, cj, ck) of edge ``s`` (voxel units)."""
    inf = np.inf
    if dx > 0.0:
        tx = ((ci + 1) * s - ax) * ix
    elif dx < 0.0:
        tx = (ci * s - ax) * ix
    else:
        tx = inf
    if dy > 0.0:
        ty = ((cj + 1) * s - ay) * iy
    elif dy < 0.0:
        ty = (cj * s - ay) * iy
    else:
        ty = inf
    if dz > 0.0:
        tz = ((ck + 1) * s - az) * iz
    elif dz < 0.0:
        tz = (ck * s - az) * iz
    else:
        tz = inf
    return min(tx, min(ty, tz))


@numba.njit(cache=True, nogil=True)
def _segment_blocked(table, mask, top, ax, ay, az, bx, by, bz, far_level, near):
    """True if the segment a->b (voxel units, relative to the grid origin) meets an occupied voxel.

    Farther than ``near`` voxels from ``a``, an occupied cell of level ``far_level`` already
    blocks (coarser occupancy closes the gaps between sparse scan lines); 0 disables that.
    """
    dx = bx - ax
    dy = by - ay
    dz = bz - az
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    if length == 0.0:
        return False
    inf = np.inf
    ix = 1.0 / dx if dx != 0.0 else inf
    iy = 1.0 / dy if dy != 0.0 else inf
    iz = 1.0 / dz if dz != 0.0 else inf
    # Step past a cell boundary by 1e-7 voxel: far above float64 rounding at any index the keys
    # allow, far below anything that could skip a voxel a ray really crosses.
    eps = 1e-7 / length
    t_near = near / length
    t = 0.0
    lvl = top
    while t <= 1.0:
        px = ax + t * dx
        py = ay + t * dy
        pz = az + t * dz
        # Descend from the current level while the cell around the position is occupied.
        while True:
            s = float(1 << lvl)
            ci = np.int64(np.floor(px / s))
            cj = np.int64(np.floor(py / s))
            ck = np.int64(np.floor(pz / s))
            if table_contains(table, mask, pack_key(lvl, ci, cj, ck)):
                if lvl == 0:
                    return True
                # An occupied coarse cell blocks if the segment is still inside it beyond `near`.
                if lvl <= far_level and t_near < 1.0 and \
                        _exit_t(ci, cj, ck, s, ax, ay, az, dx, dy, dz, ix, iy, iz) > t_near:
                    return True
                lvl -= 1
            else:
                break
        # Leave that empty cell through the nearest of its exit planes.
        tn = _exit_t(ci, cj, ck, s, ax, ay, az, dx, dy, dz, ix, iy, iz)
        if tn < t:
            tn = t
        t = tn + eps
        if lvl < top:
            lvl += 1     # try one level coarser at the next cell
    return False


@numba.njit(cache=True, parallel=True)
def _trace_segments(table, top, starts, end, far_level, near, out):
    mask = np.int64(len(table) - 1)
    for n in numba.prange(starts.shape[0]):
        out[n] = _segment_blocked(table, mask, top, starts[n, 0], starts[n, 1], starts[n, 2],
                                  end[0], end[1], end[2], far_level, near)


@numba.njit(cache=True, nogil=True, inline="always")
def _trace_point(table, mask, top, px, py, pz, centre, origin, inv_v, margin, margin_rel, camera_margin, far_level,
                 near, near_rel):
    """Pull-back + trace of one point (world) towards the centre (world); see :func:`_trace_pulled`."""
    dx = centre[0] - px
    dy = centre[1] - py
    dz = centre[2] - pz
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    skip = margin + margin_rel * length
    if not length > skip + camera_margin:
        return False
    f = skip / length
    g = 1.0 - camera_margin / length
    ax = (px + dx * f - origin[0]) * inv_v
    ay = (py + dy * f - origin[1]) * inv_v
    az = (pz + dz * f - origin[2]) * inv_v
    bx = (px + dx * g - origin[0]) * inv_v
    by = (py + dy * g - origin[1]) * inv_v
    bz = (pz + dz * g - origin[2]) * inv_v
    return _segment_blocked(table, mask, top, ax, ay, az, bx, by, bz, far_level, (near + near_rel * length) * inv_v)


@numba.njit(cache=True, parallel=True)
def _trace_pulled(table, top, pts, centre, origin, inv_v, margin, margin_rel, camera_margin, far_level, near,
                  near_rel, out):
    """Fused pull-back + trace for points (world) towards one centre (world).

    The segment runs from ``margin + margin_rel * |C - P|`` metres off the point to
    ``camera_margin`` metres off the camera centre; the coarse level blocks beyond
    ``near + near_rel * |C - P|`` metres from the segment's start.
    """
    mask = np.int64(len(table) - 1)
    for n in numba.prange(pts.shape[0]):
        out[n] = _trace_point(table, mask, top, pts[n, 0], pts[n, 1], pts[n, 2], centre, origin, inv_v, margin,
                              margin_rel, camera_margin, far_level, near, near_rel)


@numba.njit(cache=True, parallel=True)
def _trace_grouped(table, top, pts, order, group_start, probe_b, centre, origin, inv_v, margin, margin_rel,
                   camera_margin, far_level, near, near_rel, out, refined):
    """Per group of points (consecutive in ``order``): trace two probes (the group's first point
    and ``probe_b``); if they agree every member takes their answer, else every member is traced.
    ``refined[g]`` says which groups were traced point by point."""
    mask = np.int64(len(table) - 1)
    for g in numba.prange(group_start.shape[0] - 1):
        s = group_start[g]
        e = group_start[g + 1]
        ia = order[s]
        a = _trace_point(table, mask, top, pts[ia, 0], pts[ia, 1], pts[ia, 2], centre, origin, inv_v, margin,
                         margin_rel, camera_margin, far_level, near, near_rel)
        out[ia] = a
        pb = probe_b[g]
        same = True
        if pb != s:
            ib = order[pb]
            b = _trace_point(table, mask, top, pts[ib, 0], pts[ib, 1], pts[ib, 2], centre, origin, inv_v, margin,
                             margin_rel, camera_margin, far_level, near, near_rel)
            out[ib] = b
            same = a == b
        refined[g] = not same
        for k in range(s, e):
            i = order[k]
            if k == s or k == pb:
                continue
            if same:
                out[i] = a
            else:
                out[i] = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v,
                                      margin, margin_rel, camera_margin, far_level, near, near_rel)


@numba.njit(cache=True, parallel=True)
def _trace_grouped_fps(table, top, pts, order, group_start, centre, origin, inv_v, margin, margin_rel,
                       camera_margin, far_level, near, near_rel, probes, out, refined):
    """Per group of points (consecutive in ``order``): ``probes`` members spread over the group
    (farthest-point sampling from its first member) are traced; if they agree every member
    takes their answer, else every member is traced. ``refined[g]``: traced point by point."""
    mask = np.int64(len(table) - 1)
    for g in numba.prange(group_start.shape[0] - 1):
        s = group_start[g]
        e = group_start[g + 1]
        size = e - s
        if size <= probes:
            for k in range(s, e):
                i = order[k]
                out[i] = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v,
                                      margin, margin_rel, camera_margin, far_level, near, near_rel)
            refined[g] = False
            continue
        dist = np.full(size, np.inf)
        is_probe = np.zeros(size, dtype=np.bool_)
        cur = 0
        first = True
        answer = False
        same = True
        for _ in range(probes):
            i = order[s + cur]
            is_probe[cur] = True
            r = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v, margin,
                             margin_rel, camera_margin, far_level, near, near_rel)
            out[i] = r
            if first:
                answer = r
                first = False
            elif r != answer:
                same = False
                break
            best = -1.0
            nxt = 0
            for k in range(size):
                j = order[s + k]
                dx = pts[j, 0] - pts[i, 0]
                dy = pts[j, 1] - pts[i, 1]
                dz = pts[j, 2] - pts[i, 2]
                d = dx * dx + dy * dy + dz * dz
                if d < dist[k]:
                    dist[k] = d
                if not is_probe[k] and dist[k] > best:
                    best = dist[k]
                    nxt = k
            cur = nxt
        refined[g] = not same
        for k in range(size):
            if is_probe[k]:
                continue
            i = order[s + k]
            if same:
                out[i] = answer
            else:
                out[i] = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v,
                                      margin, margin_rel, camera_margin, far_level, near, near_rel)


@numba.njit(cache=True, inline="always")
def _lex_less(pts, i, j, a):
    """Point i before point j comparing axis a first, then the next two axes."""
    for q in range(3):
        b = (a + q) % 3
        if pts[i, b] < pts[j, b]:
            return True
        if pts[i, b] > pts[j, b]:
            return False
    return False


@numba.njit(cache=True, parallel=True)
def _trace_grouped_extremes(table, top, pts, order, group_start, centre, origin, inv_v, margin, margin_rel,
                            camera_margin, far_level, near, near_rel, out, refined):
    """Per group of points (consecutive in ``order``): its extreme members along x, y and z (up
    to six probes) are traced; if they agree every member takes their answer, else every
    member is traced. ``refined[g]``: traced point by point."""
    mask = np.int64(len(table) - 1)
    for g in numba.prange(group_start.shape[0] - 1):
        s = group_start[g]
        e = group_start[g + 1]
        if e - s <= 6:
            for k in range(s, e):
                i = order[k]
                out[i] = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v,
                                      margin, margin_rel, camera_margin, far_level, near, near_rel)
            refined[g] = False
            continue
        lo0 = lo1 = lo2 = hi0 = hi1 = hi2 = order[s]
        for k in range(s + 1, e):         # lexicographic ties: the probes do not depend on the point order
            i = order[k]
            if _lex_less(pts, i, lo0, 0):
                lo0 = i
            if _lex_less(pts, hi0, i, 0):
                hi0 = i
            if _lex_less(pts, i, lo1, 1):
                lo1 = i
            if _lex_less(pts, hi1, i, 1):
                hi1 = i
            if _lex_less(pts, i, lo2, 2):
                lo2 = i
            if _lex_less(pts, hi2, i, 2):
                hi2 = i
        probe = (lo0, hi0, lo1, hi1, lo2, hi2)
        answer = _trace_point(table, mask, top, pts[lo0, 0], pts[lo0, 1], pts[lo0, 2], centre, origin, inv_v,
                              margin, margin_rel, camera_margin, far_level, near, near_rel)
        same = True
        for q in range(1, 6):
            i = probe[q]
            dup = False
            for r in range(q):
                if probe[r] == i:
                    dup = True
            if dup:
                continue
            if _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v, margin,
                            margin_rel, camera_margin, far_level, near, near_rel) != answer:
                same = False
                break
        refined[g] = not same
        for k in range(s, e):
            i = order[k]
            if same:
                out[i] = answer
            else:
                out[i] = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v,
                                      margin, margin_rel, camera_margin, far_level, near, near_rel)


@numba.njit(cache=True)
def _groups_of_sorted(keys_sorted, pts, order, group_start, probe_b):
    """Groups of equal keys in sorted keys (``order`` maps sorted positions to points): their
    first position, and per group the position of the member farthest from the first member.
    Returns the number of groups."""
    n = keys_sorted.shape[0]
    g = 0
    s = 0
    while s < n:
        e = s + 1
        while e < n and keys_sorted[e] == keys_sorted[s]:
            e += 1
        first = order[s]
        best = s
        best_d = -1.0
        for k in range(s, e):
            i = order[k]
            dx = pts[i, 0] - pts[first, 0]
            dy = pts[i, 1] - pts[first, 1]
            dz = pts[i, 2] - pts[first, 2]
            d = dx * dx + dy * dy + dz * dz
            if d > best_d:
                best_d = d
                best = k
        group_start[g] = s
        probe_b[g] = best
        g += 1
        s = e
    group_start[g] = n
    return g


@numba.njit(cache=True)
def _splat_min_depth(u, v, depth, sel, focal, footprint, max_radius, zbuf):
    h, w = zbuf.shape
    for n in range(sel.shape[0]):
        i = sel[n]
        z = depth[i]
        if not z > 0.0:
            continue
        r = int(0.5 * focal * footprint / z)
        if r > max_radius:
            r = max_radius
        col = int(np.floor(u[i] + 0.5))
        row = int(np.floor(v[i] + 0.5))
        if col + r < 0 or col - r >= w or row + r < 0 or row - r >= h:
            continue
        r0 = max(row - r, 0)
        r1 = min(row + r, h - 1)
        c0 = max(col - r, 0)
        c1 = min(col + r, w - 1)
        for rr in range(r0, r1 + 1):
            for cc in range(c0, c1 + 1):
                if z < zbuf[rr, cc]:
                    zbuf[rr, cc] = z


@numba.njit(cache=True)
def _depth_test(u, v, depth, sel, zbuf, tol_abs, tol_rel, out):
    for n in range(sel.shape[0]):
        i = sel[n]
        col = int(np.floor(u[i] + 0.5))
        row = int(np.floor(v[i] + 0.5))
        z = depth[i]
        out[n] = z <= zbuf[row, col] + max(tol_abs, tol_rel * z)


@numba.njit(cache=True)
def _pack_rows_kernel(ijk, level, out):
    for n in range(ijk.shape[0]):
        out[n] = pack_key(level, ijk[n, 0], ijk[n, 1], ijk[n, 2])


@numba.njit(cache=True)
def _vote(hist, idx, u, v, labels):
    """One saturating vote per index: the bin of the pixel the point falls in."""
    for n in range(idx.shape[0]):
        i = idx[n]
        b = labels[int(np.floor(v[i] + 0.5)), int(np.floor(u[i] + 0.5))]
        if hist[i, b] < 65535:
            hist[i, b] += 1




@numba.njit(cache=True)
def _unpack_keys(keys, out):
    for n in range(keys.shape[0]):
        key = keys[n]
        out[n, 0] = ((key >> 40) & COORD_MASK) - COORD_BIAS
        out[n, 1] = ((key >> 20) & COORD_MASK) - COORD_BIAS
        out[n, 2] = (key & COORD_MASK) - COORD_BIAS


@numba.njit(cache=True)
def _parent_keys(keys, level, out):
    """Keys of cells at ``level - 1`` -> the keys of their parent cells at ``level``."""
    for n in range(keys.shape[0]):
        key = keys[n]
        i = ((key >> 40) & COORD_MASK) - COORD_BIAS
        j = ((key >> 20) & COORD_MASK) - COORD_BIAS
        k = (key & COORD_MASK) - COORD_BIAS
        out[n] = pack_key(level, i >> 1, j >> 1, k >> 1)


@numba.njit(cache=True)
def _vote_projected(hist, u, v, valid, depth, min_depth, max_depth, labels):
    """Votes for every point that projects into the image within the depth limits (one pass)."""
    n_votes = 0
    for i in range(u.shape[0]):
        if valid[i] and depth[i] >= min_depth and depth[i] <= max_depth:
            b = labels[int(np.floor(v[i] + 0.5)), int(np.floor(u[i] + 0.5))]
            if hist[i, b] < 65535:
                hist[i, b] += 1
            n_votes += 1
    return n_votes


@numba.njit(cache=True)
def _vote_rows(hist, rows, sel, u, v, labels):
    """Votes of the local points ``sel`` into histogram rows ``rows[sel]`` (saturating)."""
    for n in range(sel.shape[0]):
        i = sel[n]
        b = labels[int(np.floor(v[i] + 0.5)), int(np.floor(u[i] + 0.5))]
        r = rows[i]
        if hist[r, b] < 65535:
            hist[r, b] += 1


@numba.njit(cache=True)
def _gather_rows3(xyz, rows, out):
    for n in range(rows.shape[0]):
        r = rows[n]
        out[n, 0] = xyz[r, 0]
        out[n, 1] = xyz[r, 1]
        out[n, 2] = xyz[r, 2]


@numba.njit(cache=True)
def _voxel_groups(keys_sorted, pts_sorted, group_start, probe_b):
    """Groups of equal keys in sorted keys: their first index, and per group the point farthest
    from the group's first point (the second probe). Returns the number of groups.

    The same scan as :func:`_groups_of_sorted` over points already in key order; kept apart
    because routing it through the ``order`` indirection measured ~20 % slower (0.028 vs
    0.034 CPU-s per 2 M points) on the hot path of every traced view."""
    n = keys_sorted.shape[0]
    g = 0
    s = 0
    while s < n:
        e = s + 1
        while e < n and keys_sorted[e] == keys_sorted[s]:
            e += 1
        best = s
        best_d = -1.0
        for i in range(s, e):
            dx = pts_sorted[i, 0] - pts_sorted[s, 0]
            dy = pts_sorted[i, 1] - pts_sorted[s, 1]
            dz = pts_sorted[i, 2] - pts_sorted[s, 2]
            d = dx * dx + dy * dy + dz * dz
            if d > best_d:
                best_d = d
                best = i
        group_start[g] = s
        probe_b[g] = best
        g += 1
        s = e
    group_start[g] = n
    return g


@numba.njit(cache=True, inline="always")
def group_level_of(d2, group_level, group_rel, voxel, floor):
    """The probe-cell level of a query ``sqrt(d2)`` metres from the camera: ``group_level``, made
    finer (down to level ``floor``) while its cell edge exceeds ``group_rel`` x that distance
    (``group_rel`` <= 0: fixed)."""
    lv = np.int64(group_level)
    if group_rel > 0.0:
        lim = group_rel * np.sqrt(d2)
        while lv > floor and voxel * float(np.int64(1) << lv) > lim:
            lv -= 1
    return lv


# -- one view's occlusion inputs in one pass (core._decide's fused path) ---------------------------
@numba.njit(cache=True)
def _view_queries_occluders(pts, valid, depth, min_depth, max_depth, R, C, xmin, xmax, ymin, ymax, near, far,
                            margin, origin, inv_v, group_level, ego_r2, qidx, qkeys, okeys, ego_d, group_rel=0.0,
                            group_floor=0):
    """One pass over a view's candidates: the queries (in the image and the depth limits), the
    occluders (queries, and points in the frustum widened by ``margin``: the test of
    ``views._frustum_kernel``) as level-0 voxel keys, and the distances to ``C`` of the occluders
    nearer than ``sqrt(ego_r2)`` (for ``core.ego_margin``).

    Writes ``qidx`` (query indices), ``qkeys`` (their cell keys of level ``group_level``, finer
    near the camera with ``group_rel`` > 0: :func:`group_level_of`),
    ``okeys`` (occluder voxel keys, runs of equal consecutive keys written once) and ``ego_d``.
    Returns (queries, occluders, occluder keys written, ego distances, keys in range)."""
    nq = 0
    n_occ = 0
    nk = 0
    ne = 0
    ok = True
    lim = COORD_BIAS
    last = np.int64(-1)
    gl = np.int64(group_level)
    voxel = 1.0 / inv_v
    for i in range(pts.shape[0]):
        q = valid[i] and depth[i] >= min_depth and depth[i] <= max_depth
        dx = pts[i, 0] - C[0]
        dy = pts[i, 1] - C[1]
        dz = pts[i, 2] - C[2]
        if not q:
            zc = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz
            if not (zc > near and zc <= far):
                continue
            xc = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
            yc = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
            if not ((xc >= xmin * zc - margin) and (xc <= xmax * zc + margin) and
                    (yc >= ymin * zc - margin) and (yc <= ymax * zc + margin)):
                continue
        n_occ += 1
        fi = np.floor((pts[i, 0] - origin[0]) * inv_v)
        fj = np.floor((pts[i, 1] - origin[1]) * inv_v)
        fk = np.floor((pts[i, 2] - origin[2]) * inv_v)
        if not (fi >= -lim and fi < lim and fj >= -lim and fj < lim and fk >= -lim and fk < lim):
            ok = False
            fi = fj = fk = 0.0
        ci = np.int64(fi)
        cj = np.int64(fj)
        ck = np.int64(fk)
        key = pack_key(0, ci, cj, ck)
        if key != last:
            okeys[nk] = key
            nk += 1
            last = key
        d2 = dx * dx + dy * dy + dz * dz
        if q:
            qidx[nq] = i
            lv = group_level_of(d2, gl, group_rel, voxel, group_floor)
            qkeys[nq] = pack_key(lv, ci >> lv, cj >> lv, ck >> lv)
            nq += 1
        if d2 < ego_r2:
            ego_d[ne] = np.sqrt(d2)
            ne += 1
    return nq, n_occ, nk, ne, ok


@numba.njit(cache=True)
def _group_keys(keys, idx, max_groups, order, group_start):
    """Groups of equal ``keys`` (any order) without sorting: :func:`_group_ids` (a hash of the
    distinct keys), then a stable counting sort. ``order`` gets ``idx`` grouped (group g is
    ``order[group_start[g]:group_start[g + 1]]``, members in their input order). Returns the number
    of groups."""
    n = keys.shape[0]
    if n == 0:
        group_start[0] = 0
        return 0
    gid = np.empty(n, dtype=np.int64)
    ng = _group_ids(keys, max_groups, gid)
    count = np.zeros(ng + 1, dtype=np.int64)
    for i in range(n):
        count[gid[i] + 1] += 1
    for g in range(ng):
        count[g + 1] += count[g]
    for g in range(ng + 1):
        group_start[g] = count[g]
    for i in range(n):
        g = gid[i]
        order[count[g]] = idx[i]
        count[g] += 1
    return ng


@numba.njit(cache=True)
def _queries_far(valid, depth, min_depth, max_depth):
    """(number of queries, their largest depth) of a view: points in the image and the depth limits."""
    nq = 0
    far = -np.inf
    for i in range(depth.shape[0]):
        if valid[i] and depth[i] >= min_depth and depth[i] <= max_depth:
            nq += 1
            if depth[i] > far:
                far = depth[i]
    return nq, far


# -- probes per cell without sorting the queries (occlusion.occluded_pyramid_grouped_keys) ----------
@numba.njit(cache=True, inline="always")
def _lex_less_at(pts, i, ext, g, q, a):
    """Point i before the probe ``ext[g, q]`` comparing axis a first, then the next two axes."""
    for r in range(3):
        b = (a + r) % 3
        if pts[i, b] < ext[g, q, b]:
            return True
        if pts[i, b] > ext[g, q, b]:
            return False
    return False


@numba.njit(cache=True, inline="always")
def _lex_more_at(pts, i, ext, g, q, a):
    for r in range(3):
        b = (a + r) % 3
        if pts[i, b] > ext[g, q, b]:
            return True
        if pts[i, b] < ext[g, q, b]:
            return False
    return False


@numba.njit(cache=True)
def _group_ids(keys, max_groups, gid):
    """The group of each of ``keys`` (any order; equal keys, one group), numbered in order of
    first appearance, from a hash of the distinct keys (at most ``max_groups`` of them when > 0:
    it sizes the table). Returns the number of groups."""
    n = keys.shape[0]
    if n == 0:
        return 0
    runs = 1
    for i in range(1, n):
        if keys[i] != keys[i - 1]:
            runs += 1
    if max_groups > 0 and max_groups < runs:
        runs = max_groups
    tsize = 16
    while tsize < 2 * runs:
        tsize *= 2
    table = np.full(tsize, EMPTY_KEY, dtype=np.int64)
    gid_of = np.empty(tsize, dtype=np.int64)
    mask = np.int64(tsize - 1)
    ng = 0
    for n_ in range(n):
        key = keys[n_]
        if n_ > 0 and key == keys[n_ - 1]:
            gid[n_] = gid[n_ - 1]
            continue
        s = _slot(key, mask)
        while True:
            cur = table[s]
            if cur == key:
                gid[n_] = gid_of[s]
                break
            if cur == EMPTY_KEY:
                table[s] = key
                gid_of[s] = ng
                gid[n_] = ng
                ng += 1
                break
            s = (s + 1) & mask
    return ng


@numba.njit(cache=True)
def _group_probes(idx, gid, pts, probe, ext, size):
    """One pass over the queries ``idx`` (in input order) and their groups ``gid``: each group's
    size and its six probes (``probe[g]``: the members extreme along -x, +x, -y, +y, -z, +z,
    lexicographic ties, the first in input order on equal points: those of
    :func:`_trace_grouped_extremes`; ``ext`` their coordinates); a row per group."""
    size[:] = 0
    for n_ in range(idx.shape[0]):
        i = idx[n_]
        g = gid[n_]
        size[g] += 1
        if size[g] == 1:
            for q in range(6):
                probe[g, q] = i
                ext[g, q, 0] = pts[i, 0]
                ext[g, q, 1] = pts[i, 1]
                ext[g, q, 2] = pts[i, 2]
            continue
        for a in range(3):
            if _lex_less_at(pts, i, ext, g, 2 * a, a):
                probe[g, 2 * a] = i
                ext[g, 2 * a, 0] = pts[i, 0]
                ext[g, 2 * a, 1] = pts[i, 1]
                ext[g, 2 * a, 2] = pts[i, 2]
            if _lex_more_at(pts, i, ext, g, 2 * a + 1, a):
                probe[g, 2 * a + 1] = i
                ext[g, 2 * a + 1, 0] = pts[i, 0]
                ext[g, 2 * a + 1, 1] = pts[i, 1]
                ext[g, 2 * a + 1, 2] = pts[i, 2]


@numba.njit(cache=True, parallel=True)
def _trace_probes(table, top, pts, probe, size, ng, centre, origin, inv_v, margin, margin_rel, camera_margin,
                  far_level, near, near_rel, answer):
    """Per group of more than six members: its probes traced (each distinct one once, stopping at
    the first that differs); ``answer[g]`` 0 all free, 1 all blocked, 2 they differ or the group
    has at most six members (its members are traced one by one)."""
    mask = np.int64(len(table) - 1)
    for g in numba.prange(ng):
        if size[g] <= 6:
            answer[g] = 2
            continue
        i0 = probe[g, 0]
        a = _trace_point(table, mask, top, pts[i0, 0], pts[i0, 1], pts[i0, 2], centre, origin, inv_v, margin,
                         margin_rel, camera_margin, far_level, near, near_rel)
        res = np.int8(1 if a else 0)
        for q in range(1, 6):
            i = probe[g, q]
            dup = False
            for r in range(q):
                if probe[g, r] == i:
                    dup = True
            if dup:
                continue
            if _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v, margin,
                            margin_rel, camera_margin, far_level, near, near_rel) != a:
                res = np.int8(2)
                break
        answer[g] = res


@numba.njit(cache=True, parallel=True)
def _answer_queries(table, top, pts, idx, gid, answer, centre, origin, inv_v, margin, margin_rel, camera_margin,
                    far_level, near, near_rel, out):
    """Each query's decision in input order: its group's answer, or its own trace where the
    group's probes differ (or the group is small); queries of groups answered 3 (split into
    their child cells by the caller) are left alone."""
    mask = np.int64(len(table) - 1)
    for n in numba.prange(idx.shape[0]):
        a = answer[gid[n]]
        if a == 3:
            continue
        if a == 2:
            i = idx[n]
            out[n] = _trace_point(table, mask, top, pts[i, 0], pts[i, 1], pts[i, 2], centre, origin, inv_v, margin,
                                  margin_rel, camera_margin, far_level, near, near_rel)
        else:
            out[n] = a == 1


@numba.njit(cache=True)
def _split_queries(pts, idx, keys, gid, answer, size, origin, inv_v, finest, sel, members, child):
    """The queries of the groups whose probes differ (``answer`` 2, more than six members, cells
    coarser than level ``finest``; their answer becomes 3): positions ``sel`` in ``idx``, point
    indices ``members`` and the keys of their child cells ``child`` (one level finer; the cell
    indices as :func:`_view_queries_occluders` computes them). Returns how many."""
    for n in range(idx.shape[0]):
        g = gid[n]
        if answer[g] == 2 and size[g] > 6 and ((keys[n] >> 60) & 7) > finest:
            answer[g] = 3
    m = 0
    for n in range(idx.shape[0]):
        if answer[gid[n]] != 3:
            continue
        i = idx[n]
        lv = ((keys[n] >> 60) & 7) - 1
        ci = np.int64(np.floor((pts[i, 0] - origin[0]) * inv_v))
        cj = np.int64(np.floor((pts[i, 1] - origin[1]) * inv_v))
        ck = np.int64(np.floor((pts[i, 2] - origin[2]) * inv_v))
        sel[m] = n
        members[m] = i
        child[m] = pack_key(lv, ci >> lv, cj >> lv, ck >> lv)
        m += 1
    return m


@numba.njit(cache=True)
def _query_keys(pts, C, origin, inv_v, group_level, group_rel, group_floor, keys):
    """The probe-cell keys :func:`_view_queries_occluders` gives queries ``pts`` seen from ``C``."""
    gl = np.int64(group_level)
    voxel = 1.0 / inv_v
    for i in range(pts.shape[0]):
        dx = pts[i, 0] - C[0]
        dy = pts[i, 1] - C[1]
        dz = pts[i, 2] - C[2]
        ci = np.int64(np.floor((pts[i, 0] - origin[0]) * inv_v))
        cj = np.int64(np.floor((pts[i, 1] - origin[1]) * inv_v))
        ck = np.int64(np.floor((pts[i, 2] - origin[2]) * inv_v))
        lv = group_level_of(dx * dx + dy * dy + dz * dz, gl, group_rel, voxel, group_floor)
        keys[i] = pack_key(lv, ci >> lv, cj >> lv, ck >> lv)
