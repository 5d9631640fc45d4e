"""Streaming a strip in chunks with a spatial halo, so neighbourhood features need no whole strip.

Strips are ordered by time, so consecutive chunks are neighbours in space. A chunk's
neighbourhood features (:func:`toolkit.features.neighbourhood_features`) are computed with the
previous and the next chunk as context: memory stays bounded by three chunks, and a point near a
chunk border sees the same neighbours as one in the middle (up to neighbours more than one chunk
away, which a 3-voxel cube never reaches unless a chunk is shorter than the cube).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from ..features import FeatureSpec, point_features
from ..io.las import LasSource
from ..records import PointCloud


def chunks_with_context(source: LasSource, chunk_size: int, context: bool = True
                        ) -> Iterator[tuple[PointCloud, PointCloud | None]]:
    """Yield ``(chunk, context)`` where context is the previous and the next chunk (or None)."""
    it = source.chunks(chunk_size)
    prev = None
    cur = next(it, None)
    while cur is not None:
        nxt = next(it, None)
        ctx = None
        if context:
            parts = [c for c in (prev, nxt) if c is not None and len(c)]
            if parts:
                ctx = PointCloud(np.concatenate([_same_fields(p, cur).data for p in parts]))
        yield cur, ctx
        prev, cur = cur, nxt


def _same_fields(pc: PointCloud, like: PointCloud) -> PointCloud:
    return pc if pc.field_names == like.field_names else PointCloud(pc.data[list(like.field_names)])


def strip_features(path, spec: FeatureSpec, chunk_size: int = 1_000_000
                   ) -> Iterator[tuple[PointCloud, np.ndarray]]:
    """Yield ``(chunk, features)`` for every chunk of one strip (neighbourhood halo included)."""
    src = LasSource(Path(path))
    for pc, ctx in chunks_with_context(src, chunk_size, context=spec.needs_context):
        yield pc, point_features(pc, spec, context=ctx, where=str(path))
