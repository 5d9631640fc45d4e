"""Sparse voxel occupancy with a pyramid of coarser levels, for occlusion tracing.

The strip's points are sorted into a grid of ``voxel_size`` cells (10 cm by default, as in the
paper). Occupancy is stored sparsely — a long strip never becomes a dense array over its bounding
box — as an open-addressing hash set of packed integer keys ``(level, i, j, k)``. Level 0 holds
the occupied voxels; level ``l`` holds every cell of edge ``voxel_size * 2**l`` that contains an
occupied voxel, so an empty coarse cell proves that all the fine cells inside it are empty and a
ray can skip it in one step (the paper's "voxel pyramid").

Cell indices are taken relative to a grid ``origin``; keeping that origin the same for every
grid of a strip keeps the voxel boundaries identical however the points are tiled.

>>> pts = np.array([[0.05, 0.05, 0.05], [0.95, 0.05, 0.05], [0.96, 0.02, 0.01]])
>>> grid = VoxelGrid.from_points(pts, voxel_size=0.1, origin=np.zeros(3), levels=4)
>>> grid.counts          # occupied cells per level: 2 voxels, then 2 / 2 / 2 / 1 coarser cells
(2, 2, 2, 2, 1)
>>> grid.occupied(np.array([[0.01, 0.09, 0.0], [0.5, 0.05, 0.05]])).tolist()
[True, False]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

from ._kernels import (COORD_BIAS, EMPTY_KEY, MAX_LEVELS, _cell_indices,
                       _contains_many, _insert_all, _pack_level, _parent_keys, _unpack_keys)


def sorted_unique(keys: np.ndarray) -> np.ndarray:
    """Sorted distinct values of an int64 array (sort + neighbour test; numpy 2.4's
    ``np.unique`` is ~50x slower on int64 here)."""
    s = np.sort(np.asarray(keys, dtype=np.int64))
    if len(s) < 2:
        return s
    keep = np.empty(len(s), dtype=np.bool_)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    """Packed keys -> (n, 3) int64 cell indices of their level."""
    keys = np.ascontiguousarray(keys, dtype=np.int64)
    out = np.empty((len(keys), 3), dtype=np.int64)
    _unpack_keys(keys, out)
    return out


def cell_indices(points: np.ndarray, origin: np.ndarray, voxel_size: float, where: str = "points") -> np.ndarray:
    """(n, 3) int64 level-0 cell indices of ``points``; refuses points beyond the key range."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty((len(pts), 3), dtype=np.int64)
    if not _cell_indices(pts, np.ascontiguousarray(origin, dtype=np.float64), 1.0 / float(voxel_size), out):
        span = COORD_BIAS * float(voxel_size) / 1000.0
        raise InputError(where, f"points lie more than {span:.0f} km from the grid origin (or are not finite)",
                         "split the strip, or use a larger voxel size")
    return out


@dataclass(frozen=True)
class VoxelGrid:
    """Occupied voxels of a point set and their pyramid, as a hash set of packed keys.

    ``table`` is the open-addressing hash table (``EMPTY_KEY`` marks free slots; its length is a
    power of two), ``counts[l]`` the number of occupied cells at level ``l`` and ``keys0`` the
    sorted packed keys of level 0 (for the exposed-face mesh and for tests).
    """

    origin: np.ndarray
    voxel_size: float
    levels: int
    table: np.ndarray
    counts: tuple
    keys0: np.ndarray

    @classmethod
    def from_points(cls, points: np.ndarray, voxel_size: float = 0.10, origin: np.ndarray | None = None,
                    levels: int = 5) -> "VoxelGrid":
        """Grid of ``points`` ((n, 3) world coordinates) with ``levels`` coarser levels above level 0."""
        if not voxel_size > 0:
            raise InputError("--voxel-size", f"must be > 0, got {voxel_size}", "use e.g. 0.1 (metres)")
        if not 0 <= int(levels) <= MAX_LEVELS:
            raise InputError("levels", f"pyramid levels must be 0..{MAX_LEVELS}, got {levels}", "")
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if origin is None:
            top = voxel_size * (1 << int(levels))
            origin = np.floor(pts.min(axis=0) / top) * top if len(pts) else np.zeros(3)
        origin = np.asarray(origin, dtype=np.float64)
        ijk = cell_indices(pts, origin, voxel_size)
        return cls.from_cells(ijk, voxel_size, origin, levels)

    @classmethod
    def from_cells(cls, ijk: np.ndarray, voxel_size: float, origin: np.ndarray, levels: int = 5) -> "VoxelGrid":
        ijk = np.ascontiguousarray(ijk, dtype=np.int64).reshape(-1, 3)
        packed = np.empty(len(ijk), dtype=np.int64)
        _pack_level(ijk, 0, packed)
        return cls.from_keys(packed, voxel_size, origin, levels)

    @classmethod
    def from_keys(cls, packed: np.ndarray, voxel_size: float, origin: np.ndarray, levels: int = 5) -> "VoxelGrid":
        """Grid of packed level-0 voxel keys (any order, repeats allowed), e.g. what
        ``core._decide``'s one-pass kernel writes; the same grid as :meth:`from_cells` of their cells."""
        keys0 = sorted_unique(packed)
        per_level = [keys0]
        for level in range(1, int(levels) + 1):
            k = np.empty(len(per_level[-1]), dtype=np.int64)
            _parent_keys(per_level[-1], level, k)
            per_level.append(sorted_unique(k))
        total = sum(len(k) for k in per_level)
        size = 1 << max(4, int(np.ceil(np.log2(max(2 * total, 16)))))
        table = np.full(size, EMPTY_KEY, dtype=np.int64)
        for k in per_level:
            _insert_all(table, k)
        return cls(np.asarray(origin, dtype=np.float64), float(voxel_size), int(levels), table,
                   tuple(len(k) for k in per_level), keys0)

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes + self.keys0.nbytes)

    def occupied(self, points: np.ndarray, level: int = 0) -> np.ndarray:
        """Whether the level-``level`` cell holding each point is occupied."""
        ijk = cell_indices(points, self.origin, self.voxel_size)
        keys = np.empty(len(ijk), dtype=np.int64)
        _pack_level(ijk, int(level), keys)
        out = np.empty(len(keys), dtype=np.bool_)
        _contains_many(self.table, keys, out)
        return out

    def cells0(self) -> np.ndarray:
        """(m, 3) int64 indices of the occupied level-0 voxels (sorted by packed key)."""
        return unpack_keys(self.keys0)

    def level_keys(self, level: int) -> np.ndarray:
        """Sorted packed keys of the occupied cells of ``level`` (edge ``voxel_size * 2**level``)."""
        keys = self.keys0
        for lv in range(1, int(level) + 1):
            k = np.empty(len(keys), dtype=np.int64)
            _parent_keys(keys, lv, k)
            keys = sorted_unique(k)
        return keys
