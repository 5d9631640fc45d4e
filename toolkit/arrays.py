"""Shared array kernels of the bottom layer: distinct rows and packed voxel keys.

Stages import these instead of reaching into each other (``features`` used to import
``unique_rows`` from ``cleaning``). Nothing here imports another toolkit module.

>>> pack_voxel_keys(np.array([1]), np.array([2]), np.array([3]), 21, 21).tolist()
[4398050705411]
>>> (1 << 42) + (2 << 21) + 3
4398050705411
"""

from __future__ import annotations

import numba
import numpy as np


def pack_voxel_keys(i: np.ndarray, j: np.ndarray, k: np.ndarray, j_bits: int, k_bits: int) -> np.ndarray:
    """One int64 key per voxel: ``i << (j_bits + k_bits) | j << k_bits | k``.

    The caller makes the indices non-negative and checks that ``j`` and ``k`` fit their bits (each
    layout has its own range check and error message). Used by ``features.voxel_keys`` (21 / 21
    bits over a block's own corner) and ``occupancy.Grid.pack_local`` (tile-local x / y, 20 / 23
    bits). The transfer's ``_kernels.pack_key`` is not this function: its keys carry a pyramid level
    in bits 60..62 and biased signed indices, and it is inlined into compiled kernels.
    """
    return ((np.asarray(i, dtype=np.int64) << np.int64(j_bits + k_bits))
            | (np.asarray(j, dtype=np.int64) << np.int64(k_bits)) | np.asarray(k, dtype=np.int64))


@numba.njit(cache=True, nogil=True)
def _unique_rows_kernel(words, inverse, first):
    """Open-addressing hash table over rows of uint32 words; returns the number of distinct rows."""
    n, d = words.shape
    size = 16
    while size < 2 * n:
        size <<= 1
    mask = np.uint64(size - 1)
    table = np.full(size, -1, np.int64)
    m = 0
    for i in range(n):
        h = np.uint64(14695981039346656037)
        for k in range(d):
            h = (h ^ np.uint64(words[i, k])) * np.uint64(1099511628211)
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
        slot = np.int64(h & mask)
        while True:
            g = table[slot]
            if g < 0:
                table[slot] = m
                first[m] = i
                inverse[i] = m
                m += 1
                break
            r = first[g]
            same = True
            for k in range(d):
                if words[r, k] != words[i, k]:
                    same = False
                    break
            if same:
                inverse[i] = g
                break
            slot = (slot + 1) & np.int64(mask)
    return m


def unique_rows(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(first, inverse)``: index of each distinct row's first occurrence, and each row's group.

    Float rows are compared as float32, integer rows as they are (e.g. uint16 vote histograms),
    bit for bit (so ``X[first][inverse]`` equals ``X`` exactly; 0.0 and -0.0,
    or two NaN payloads, count as different rows, which only costs a few extra evaluations).

    >>> X = np.array([[1, 2], [3, 4], [1, 2]], np.float32)
    >>> first, inverse = unique_rows(X)
    >>> first.tolist(), inverse.tolist()
    ([0, 1], [0, 1, 0])
    """
    X = np.asarray(X)
    X = np.ascontiguousarray(X, dtype=np.float32 if X.dtype.kind == "f" else None)  # integers: as they are
    n = X.shape[0]
    inverse = np.empty(n, np.int64)
    first = np.empty(n, np.int64)
    if n == 0:
        return first, inverse
    row = X.reshape(n, -1)
    words = row.view(np.uint32) if row.nbytes % (4 * n) == 0 and X.dtype.itemsize <= 4 else row.view(np.uint8)
    m = _unique_rows_kernel(words, inverse, first)
    return first[:m].copy(), inverse
