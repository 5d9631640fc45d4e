"""Counting distinct campaigns per voxel: the compiled kernel and its reference.

Each point carries a packed voxel key (int64, see :class:`toolkit.geometry.grid.Grid`) and the
index of its campaign. :func:`count_distinct_campaigns` answers, for every point, in how many
distinct campaigns its voxel was measured, holding a bitmask of campaigns per voxel
(``ceil(N / 64)`` 64-bit words, so any number of campaigns works). No sort is needed: the cost is
linear in the number of points. Two ways to find a voxel's mask:

- dense (the usual case): a tile's x/y voxel columns each use a few metres of height, so one pass
  finds every column's z range and the voxels of all ranges are numbered end to end; a voxel's
  mask is then ``masks[base[column] + z]`` — two array reads, no hashing;
- hash (keys spread over a huge z range or arbitrary keys, where the dense arrays would be more than
  a few words per point): an open-addressing hash table per sub-tile of 16 x 16 columns.

:func:`count_distinct_reference` does the same with ``np.unique`` (sort-based); tests compare the
two and ``toolkit.bench.occupancy.benchmark_counting`` times them against each other on one synthetic tile.

>>> keys = np.array([5, 5, 7, 5, 7, 9], dtype=np.int64)
>>> camps = np.array([0, 1, 1, 1, 1, 2], dtype=np.uint16)
>>> count_distinct_campaigns(keys, camps, 3).tolist()
[2, 2, 1, 2, 1, 1]
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from ..errors import InputError

_EMPTY = np.int64(-1)          # packed keys are never negative
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIN_TABLE_BITS = 12
_SUB_TILE_BITS = 4            # sub-tiles of 16 x 16 voxel columns (0.8 m at 5 cm): tables stay in L1/L2


@nb.njit(cache=True, inline="always")
def _popcount64(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@nb.njit(cache=True, inline="always")
def _slot_of(table_keys, key, shift, mask):
    # Fibonacci hashing spreads neighbouring voxel keys over the table; linear probing after.
    s = np.int64((np.uint64(key) * _GOLDEN) >> shift)
    while True:
        t = table_keys[s]
        if t == key or t == _EMPTY:
            return s
        s = (s + 1) & mask


@nb.njit(cache=True)
def _grow(table_keys, table_masks, bits):
    new_bits = bits + 1
    size = np.int64(1) << new_bits
    new_keys = np.full(size, _EMPTY, dtype=np.int64)
    new_masks = np.zeros((size, table_masks.shape[1]), dtype=np.uint64)
    shift = np.uint64(64 - new_bits)
    mask = size - 1
    for s in range(table_keys.shape[0]):
        k = table_keys[s]
        if k != _EMPTY:
            d = _slot_of(new_keys, k, shift, mask)
            new_keys[d] = k
            new_masks[d, :] = table_masks[s, :]
    return new_keys, new_masks, new_bits


@nb.njit(cache=True)
def _insert_range(part_keys, part_camps, lo, hi, table_keys, table_masks, used_slots, used, shift, mask, limit):
    """OR each point's campaign bit into its voxel's slot; stops after the insert that passes ``limit``."""
    last_key = _EMPTY
    last_slot = np.int64(0)
    for p in range(lo, hi):
        k = part_keys[p]
        if k != last_key:
            s = _slot_of(table_keys, k, shift, mask)
            if table_keys[s] == _EMPTY:
                table_keys[s] = k
                used_slots[used] = s
                used += 1
            last_key = k
            last_slot = s
        c = np.int64(part_camps[p])
        table_masks[last_slot, c >> 6] |= np.uint64(1) << np.uint64(c & 63)
        if used > limit:
            return p + 1, used
    return hi, used


@nb.njit(cache=True)
def _lookup_and_clear(part_keys, part_index, lo, hi, table_keys, table_masks, used_slots, used, shift, mask, out):
    """Every point of the range gets its voxel's campaign count; then the used slots are emptied."""
    n_words = table_masks.shape[1]
    last_key = _EMPTY
    cnt = np.uint16(0)
    for p in range(lo, hi):
        k = part_keys[p]
        if k != last_key:
            s = _slot_of(table_keys, k, shift, mask)
            tot = np.uint64(0)
            for w in range(n_words):
                tot += _popcount64(table_masks[s, w])
            cnt = np.uint16(tot)
            last_key = k
        out[part_index[p]] = cnt
    for u in range(used):
        s = used_slots[u]
        table_keys[s] = _EMPTY
        for w in range(n_words):
            table_masks[s, w] = 0


_LOCAL_MASK = np.int64((1 << 20) - 1)


@nb.njit(cache=True)
def _count_kernel(keys, campaigns, n_words, sub_bits, out):
    """Fill ``out`` with distinct-campaign counts; returns (largest table slots, distinct voxels).

    The points are first partitioned by sub-tile (a counting sort on the upper bits of the local
    x/y voxel index) so that each sub-tile's hash table stays small enough for the core's cache;
    then each sub-tile is counted on its own, reusing (and only clearing the used slots of) one
    table.
    """
    n = keys.shape[0]
    if n == 0:
        return 0, 0
    max_lx = np.int64(0)
    max_ly = np.int64(0)
    for i in range(n):
        lx = keys[i] >> 43
        ly = (keys[i] >> 23) & _LOCAL_MASK
        if lx > max_lx:
            max_lx = lx
        if ly > max_ly:
            max_ly = ly
    # Keys from one tile make few sub-tiles; arbitrary keys would make too many: coarsen them.
    while ((max_lx >> sub_bits) + 1) * ((max_ly >> sub_bits) + 1) > max(4096, n // 64):
        sub_bits += 1
    max_sx = max_lx >> sub_bits
    max_sy = max_ly >> sub_bits
    nsy = max_sy + 1
    n_sub = (max_sx + 1) * nsy
    start = np.zeros(n_sub + 1, dtype=np.int64)
    for i in range(n):
        s = ((keys[i] >> 43) >> sub_bits) * nsy + (((keys[i] >> 23) & _LOCAL_MASK) >> sub_bits)
        start[s + 1] += 1
    for s in range(n_sub):
        start[s + 1] += start[s]
    fill = start[:-1].copy()
    part_keys = np.empty(n, dtype=np.int64)
    part_camps = np.empty(n, dtype=campaigns.dtype)
    part_index = np.empty(n, dtype=np.int32)   # a tile holds < 2**31 points
    for i in range(n):
        s = ((keys[i] >> 43) >> sub_bits) * nsy + (((keys[i] >> 23) & _LOCAL_MASK) >> sub_bits)
        p = fill[s]
        fill[s] = p + 1
        part_keys[p] = keys[i]
        part_camps[p] = campaigns[i]
        part_index[p] = i
    bits = _MIN_TABLE_BITS
    size = np.int64(1) << bits
    table_keys = np.full(size, _EMPTY, dtype=np.int64)
    table_masks = np.zeros((size, n_words), dtype=np.uint64)
    used_slots = np.empty(size, dtype=np.int64)
    total_voxels = 0
    largest = size
    for b in range(n_sub):
        lo = start[b]
        hi = start[b + 1]
        if lo == hi:
            continue
        used = 0
        p = lo
        while True:
            shift = np.uint64(64 - bits)
            mask = size - 1
            p, used = _insert_range(part_keys, part_camps, p, hi, table_keys, table_masks, used_slots, used,
                                    shift, mask, size // 2)
            if p >= hi:
                break
            # Load factor above 1/2: grow outside the hot loop (reassigning arrays inside it would
            # cost reference counting on every point), then go on from where it stopped.
            table_keys, table_masks, bits = _grow(table_keys, table_masks, bits)
            size = np.int64(1) << bits
            used_slots = np.empty(size, dtype=np.int64)
            used = 0
            for t in range(size):
                if table_keys[t] != _EMPTY:
                    used_slots[used] = t
                    used += 1
        _lookup_and_clear(part_keys, part_index, lo, hi, table_keys, table_masks, used_slots, used,
                          np.uint64(64 - bits), size - 1, out)
        total_voxels += used
        if size > largest:
            largest = size
    return largest, total_voxels


_Z_MASK = np.int64((1 << 23) - 1)


@nb.njit(cache=True, boundscheck=False)
def _column_extent(keys):
    """Smallest and largest local x / y voxel index of the keys (one sequential pass)."""
    min_lx = np.int64(1) << 40
    min_ly = np.int64(1) << 40
    max_lx = np.int64(-1)
    max_ly = np.int64(-1)
    for i in range(keys.shape[0]):
        k = keys[i]
        lx = k >> 43
        ly = (k >> 23) & _LOCAL_MASK
        min_lx = min(min_lx, lx)
        max_lx = max(max_lx, lx)
        min_ly = min(min_ly, ly)
        max_ly = max(max_ly, ly)
    return min_lx, max_lx, min_ly, max_ly


@nb.njit(cache=True, boundscheck=False)
def _dense_layout(keys, min_lx, min_ly, ny, n_cols):
    """Per x/y voxel column the used z range, laid end to end: (column base, dense size).

    A street tile's columns use only a few metres of height each, so numbering the voxels of every
    column's [z_min, z_max] consecutively gives a dense index space of the order of the number of
    points: the campaign masks then sit in a plain array, no hashing, no sorting.
    """
    # One int32 pair per column, side by side (one cache line); z_max kept negated so both
    # updates are a branch-free min.
    ext = np.full(2 * n_cols, np.int32(1 << 30), dtype=np.int32)
    for i in range(keys.shape[0]):
        k = keys[i]
        col = ((k >> 43) - min_lx) * ny + (((k >> 23) & _LOCAL_MASK) - min_ly)
        z = np.int32(k & _Z_MASK)
        ext[2 * col] = min(ext[2 * col], z)
        ext[2 * col + 1] = min(ext[2 * col + 1], -z)
    base = np.empty(n_cols, dtype=np.int64)
    total = np.int64(0)
    for c in range(n_cols):
        lo = ext[2 * c]
        if lo < (1 << 30):
            base[c] = total - lo       # dense index = base[col] + z
            total += -ext[2 * c + 1] - lo + 1
        else:
            base[c] = 0
    return base, total


@nb.njit(cache=True, boundscheck=False)
def _dense_count(keys, campaigns, n_words, min_lx, min_ly, ny, base, n_dense, out):
    """Campaign bits into the dense masks, then every point's popcount; returns distinct voxels."""
    n = keys.shape[0]
    masks = np.zeros(n_dense * n_words, dtype=np.uint64)
    dense = np.empty(n, dtype=np.int32)         # n_dense < 2**31 (checked by the caller)
    for i in range(n):
        k = keys[i]
        col = ((k >> 43) - min_lx) * ny + (((k >> 23) & _LOCAL_MASK) - min_ly)
        d = base[col] + (k & _Z_MASK)
        dense[i] = np.int32(d)
        c = np.int64(campaigns[i])
        masks[d * n_words + (c >> 6)] |= np.uint64(1) << np.uint64(c & 63)
    voxels = 0
    counts = np.empty(n_dense, dtype=np.uint16)
    for d in range(n_dense):
        tot = np.uint64(0)
        for w in range(n_words):
            tot += _popcount64(masks[d * n_words + w])
        counts[d] = np.uint16(tot)
        voxels += tot > 0
    for i in range(n):
        out[i] = counts[dense[i]]
    return voxels


# The dense path is taken when its arrays stay within a few words per point; otherwise (keys spread
# over a huge z range, arbitrary keys) the hash-table kernel, whose size follows the distinct voxels.
_DENSE_SLACK = 4
_DENSE_MIN = 1 << 16


def _count_into(keys, campaigns, n_words, out):
    """Fill ``out``; returns (method, slots, bytes of the working arrays, distinct voxels)."""
    n = len(keys)
    if n == 0:
        return "dense", 0, 0, 0
    min_lx, max_lx, min_ly, max_ly = _column_extent(keys)
    ny = max_ly - min_ly + 1
    n_cols = (max_lx - min_lx + 1) * ny
    limit = _DENSE_SLACK * n + _DENSE_MIN
    if n_cols <= limit:
        base, n_dense = _dense_layout(keys, min_lx, min_ly, ny, n_cols)
        if n_dense * n_words <= limit and n_dense < 2**31:
            voxels = _dense_count(keys, campaigns, n_words, min_lx, min_ly, ny, base, n_dense, out)
            work = n_cols * (4 + 4 + 8) + n_dense * (8 * n_words + 2) + n * 4
            return "dense", int(n_dense), int(work), int(voxels)
    size, voxels = _count_kernel(keys, campaigns, n_words, _SUB_TILE_BITS, out)
    work = n * (8 + campaigns.itemsize + 4) + int(size) * (8 + 8 * n_words + 8)
    return "hash", int(size), int(work), int(voxels)


@dataclass(frozen=True)
class CountStats:
    """What one counting call used: points, distinct voxels, hash-table slots, bytes of its arrays."""

    points: int
    voxels: int
    table_slots: int              # dense voxel slots, or hash-table slots
    n_words: int
    peak_bytes: int
    method: str = "dense"         # "dense" (per-column z ranges) or "hash" (spread-out keys)


def count_distinct_campaigns(keys: np.ndarray, campaigns: np.ndarray, n_campaigns: int,
                             return_stats: bool = False):
    """Per point: in how many distinct campaigns its voxel (``keys``) was measured (uint16).

    ``campaigns`` holds campaign indices ``0 .. n_campaigns-1``. The result does not depend on the
    order of the points. With ``return_stats`` also a :class:`CountStats`.
    """
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    campaigns = np.ascontiguousarray(campaigns)
    if keys.shape != campaigns.shape or keys.ndim != 1:
        raise InputError("occupancy", f"keys {keys.shape} and campaigns {campaigns.shape} differ",
                         "give one campaign index per key")
    if len(keys) >= 2**31:
        raise InputError("occupancy", f"{len(keys)} points in one tile", "use smaller tiles (--tile-size)")
    if n_campaigns < 1 or n_campaigns > 65535:
        raise InputError("occupancy", f"{n_campaigns} campaigns; need 1..65535", "")
    if len(campaigns) and (int(campaigns.min()) < 0 or int(campaigns.max()) >= n_campaigns):
        raise InputError("occupancy", f"campaign indices outside 0..{n_campaigns - 1}", "")
    if len(keys) and int(keys.min()) < 0:
        raise InputError("occupancy", "negative voxel keys", "pack keys with Grid.pack_local")
    n_words = (n_campaigns + 63) // 64
    out = np.empty(len(keys), dtype=np.uint16)
    method, slots, work, used = _count_into(keys, campaigns, n_words, out)
    if not return_stats:
        return out
    # Inputs, output and the kernel's own working arrays (dense masks or hash table).
    peak = keys.nbytes + campaigns.nbytes + out.nbytes + work
    return out, CountStats(len(keys), used, slots, n_words, int(peak), method)


def count_distinct_reference(keys: np.ndarray, campaigns: np.ndarray, n_campaigns: int) -> np.ndarray:
    """The same answer through ``np.unique`` (sort-based; the independent check and the baseline)."""
    keys = np.asarray(keys, dtype=np.int64)
    voxels, voxel_of_point = np.unique(keys, return_inverse=True)
    pairs = np.unique(voxel_of_point.astype(np.int64) * n_campaigns + np.asarray(campaigns, dtype=np.int64))
    per_voxel = np.bincount(pairs // n_campaigns, minlength=len(voxels))
    return per_voxel[voxel_of_point].astype(np.uint16)


def synthetic_scan_keys(n_points: int, n_campaigns: int, voxel: float = 0.05, tile: float = 50.0,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Packed voxel keys and campaign indices of a street tile scanned ``n_campaigns`` times.

    Each campaign sweeps scan profiles (ground across the street, two facades) along the tile in
    scan order, with a random shift per campaign and centimetre noise, so the key stream has the
    locality and the voxel sharing of real mobile-mapping strips.
    """
    from ..geometry.grid import Grid

    rng = np.random.default_rng(seed)
    grid = Grid(voxel=voxel, tile=tile)
    per_campaign = n_points // n_campaigns
    pts_per_profile = 2000
    keys, camps = [], []
    for c in range(n_campaigns):
        m = per_campaign if c < n_campaigns - 1 else n_points - per_campaign * (n_campaigns - 1)
        n_prof = max(1, m // pts_per_profile + 1)
        xs = np.sort(rng.uniform(0.0, tile, n_prof))
        u = np.tile(np.linspace(0.0, 40.0, pts_per_profile, endpoint=False), n_prof)[:m]
        x = np.repeat(xs, pts_per_profile)[:m] + rng.normal(0, 0.01, m)
        # Profile coordinate u: 0..10 left facade (z up), 10..30 ground (y across), 30..40 right facade.
        y = np.where(u < 10, -10.0, np.where(u < 30, u - 20.0, 10.0)) + rng.normal(0, 0.01, m)
        z = np.where(u < 10, 10.0 - u, np.where(u < 30, 0.0, u - 30.0)) + rng.normal(0, 0.01, m)
        xyz = np.stack([x, np.clip(y + 15.0, 0, tile - 1e-6), z], axis=1)
        ix, iy, iz = grid.voxel_indices(xyz)
        keys.append(grid.pack_local(ix, iy, iz))
        camps.append(np.full(m, c, dtype=np.uint8 if n_campaigns <= 255 else np.uint16))
    return np.concatenate(keys), np.concatenate(camps)
