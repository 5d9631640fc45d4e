"""Train/test protocols for the cleaners: spatially disjoint tiles along the street (the default)
or the paper's random 15 % of the ground-truth points.

A random split puts every test point beside training points of the same objects, seen by the
same campaigns: its neighbourhood and shape features nearly repeat theirs, so the test score is
close to the training score and says little about a street the model has not seen. The spatial
protocol cuts the street into tiles along its main direction (``tile`` metres each), holds out
a seeded choice of whole tiles — every campaign's points of a tile fall on the same side — and
leaves a ``buffer`` either side of each test tile out of training, so no training point shares a
neighbourhood (3 x 3 x 3 voxels, the 3 x 3 ground columns of ``geo_height``) with a test point.
The tiles also group the training points for the cross-validation (random search, out-of-fold
probabilities): a fold never holds part of a tile.

The street's axis comes from the strips' tracks (strips are ordered by time: the way from the
centroid of a strip's first points to that of its last ones), its extent from their LAS headers
(bounding boxes), so the split is known before the sampling pass and the test tiles can be
sampled more densely than the training area (enough test points per class to score it).

>>> s = TileSplit(origin=(0.0, 0.0), axis=(1.0, 0.0), length=100.0, tile=20.0, test_tiles=(2,), buffer=3.0)
>>> s.role(np.array([[10.0, 0], [45.0, 5], [38.0, 0], [61.0, 0], [70.0, 0]])).tolist()
[0, 1, -1, -1, 0]
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError

# A street's rare classes (a rider, a traffic light) often have fewer points in a sample than the
# search has folds; scikit-learn then spreads them unstratified and warns on every fit, which
# floods a pipeline's output with a line the user can do nothing about.
warnings.filterwarnings("ignore", message="The least populated class in y has only", category=UserWarning)

TRAIN, TEST, BUFFER = 0, 1, -1
PROTOCOLS = ("spatial", "random")
DEFAULT_TILE = 25.0      # m along the street
DEFAULT_BUFFER = 4.0     # m: beyond the 3 m reach of geo_height's ground columns at cell 0.5 m


@dataclass(frozen=True)
class TileSplit:
    """Tiles of ``tile`` metres along ``axis`` from ``origin``; ``test_tiles`` are held out."""

    origin: tuple
    axis: tuple
    length: float
    tile: float
    test_tiles: tuple
    buffer: float = DEFAULT_BUFFER

    def along(self, xy) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        return (xy[:, 0] - self.origin[0]) * self.axis[0] + (xy[:, 1] - self.origin[1]) * self.axis[1]

    def tile_of(self, xy) -> np.ndarray:
        return np.floor(self.along(xy) / self.tile).astype(np.int64)

    def role(self, xy) -> np.ndarray:
        """Per point: 1 test (in a test tile), -1 buffer (within ``buffer`` of one), 0 train."""
        s = self.along(xy)
        test_ids = np.asarray(self.test_tiles, np.int64)
        t = np.floor(s / self.tile).astype(np.int64)
        test = np.isin(t, test_ids)
        near = (np.isin(np.floor((s + self.buffer) / self.tile).astype(np.int64), test_ids)
                | np.isin(np.floor((s - self.buffer) / self.tile).astype(np.int64), test_ids))
        return np.where(test, TEST, np.where(near, BUFFER, TRAIN)).astype(np.int8)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TileSplit":
        return cls(tuple(d["origin"]), tuple(d["axis"]), float(d["length"]), float(d["tile"]),
                   tuple(int(t) for t in d["test_tiles"]), float(d.get("buffer", DEFAULT_BUFFER)))

    @classmethod
    def from_boxes(cls, boxes, counts, test_size: float = 0.15, seed: int = 0, tile: float = DEFAULT_TILE,
                   buffer: float = DEFAULT_BUFFER, tracks=None) -> "TileSplit":
        """The split of strips with 2-D bounding boxes ``boxes`` (n, 2, 2: min and max x, y) and
        ``counts`` points: the axis is the mean direction of the strips' ``tracks`` (n, 2, 2:
        start and end xy) where they move, else the main direction of the boxes' centres (or
        the longer side of their union when there is one box); the test tiles are a seeded random
        choice whose expected share of the points (each strip's spread evenly over its extent
        along the axis) first reaches ``test_size``."""
        if not 0.0 < test_size < 1.0:
            raise InputError("--test-size", f"{test_size} is not in (0, 1)", "use e.g. 0.15")
        if not (tile > 0 and 0 <= buffer < tile):
            raise InputError("--tile", f"tile {tile} m with buffer {buffer} m", "use a tile longer than the buffer")
        boxes = np.asarray(boxes, np.float64).reshape(-1, 2, 2)
        counts = np.asarray(counts, np.float64)
        centres = boxes.mean(axis=1)
        c = centres - centres.mean(axis=0)
        extent = float(np.linalg.norm(boxes[:, 1].max(axis=0) - boxes[:, 0].min(axis=0)))
        moves = None
        if tracks is not None:
            d = np.asarray(tracks, np.float64).reshape(-1, 2, 2)
            d = d[:, 1] - d[:, 0]
            ref = d[np.argmax(np.linalg.norm(d, axis=1))]
            d = np.where((d @ ref < 0)[:, None], -d, d)          # campaigns drive either way
            if np.linalg.norm(d.sum(axis=0)) > 0.1 * extent:
                moves = d.sum(axis=0) / np.linalg.norm(d.sum(axis=0))
        if moves is not None:
            axis = moves
        elif len(boxes) > 1 and np.linalg.norm(c, axis=1).max() > 0.1 * extent:
            axis = np.linalg.svd(c, full_matrices=False)[2][0]
        else:
            lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
            axis = np.array([1.0, 0.0]) if hi[0] - lo[0] >= hi[1] - lo[1] else np.array([0.0, 1.0])
        axis = axis if axis[np.argmax(np.abs(axis))] > 0 else -axis
        corners = np.stack([boxes[:, [0, 0, 1, 1], 0], boxes[:, [0, 1, 0, 1], 1]], axis=-1)  # (n, 4, 2)
        s = corners @ axis
        s_lo, s_hi = s.min(axis=1), s.max(axis=1)
        origin_s = float(s_lo.min())
        origin = tuple(float(v) for v in axis * origin_s)
        length = float(s_hi.max() - origin_s)
        n_tiles = max(1, int(np.ceil(length / tile)))
        if n_tiles < 2:
            raise InputError("--tile", f"the street is {length:.0f} m long: one tile of {tile} m",
                             "use shorter tiles (--tile) or the random protocol (--protocol random)")
        # Expected points per tile: each strip's points spread evenly over its extent along the axis.
        edges = np.arange(n_tiles + 1) * tile
        a, b = s_lo - origin_s, s_hi - origin_s
        span = np.maximum(b - a, 1e-9)
        overlap = np.clip(np.minimum(b[:, None], edges[None, 1:]) - np.maximum(a[:, None], edges[None, :-1]), 0, None)
        expected = (counts[:, None] * overlap / span[:, None]).sum(axis=0)
        share = expected / max(expected.sum(), 1e-9)
        rng = np.random.default_rng(seed)
        order = rng.permutation(np.flatnonzero(share > 0))
        chosen, total = [], 0.0
        for t in order:
            if total >= test_size or len(chosen) >= n_tiles - 1:
                break
            chosen.append(int(t))
            total += share[t]
        return cls(origin, tuple(float(v) for v in axis), length, float(tile), tuple(sorted(chosen)), float(buffer))


def split_from_strips(paths, test_size: float = 0.15, seed: int = 0, tile: float = DEFAULT_TILE,
                      buffer: float = DEFAULT_BUFFER) -> TileSplit:
    """:meth:`TileSplit.from_boxes` over the strips' LAS header bounds."""
    from ..io.las import LasSource
    boxes, counts, tracks = [], [], []
    for p in paths:
        src = LasSource(p)
        h = src.header
        boxes.append([[float(h.mins[0]), float(h.mins[1])], [float(h.maxs[0]), float(h.maxs[1])]])
        counts.append(src.point_count)
        tracks.append(strip_track(src))
    return TileSplit.from_boxes(boxes, counts, test_size, seed, tile, buffer, tracks)


def strip_track(src, n: int = 20_000) -> list:
    """[start xy, end xy]: centroids of a strip's first and last ``n`` points (at most a tenth)."""
    k = max(1, min(n, src.point_count // 10))
    ends = []
    for a, b in ((0, k), (src.point_count - k, src.point_count)):
        xyz = np.concatenate([x for x, _ in src.coordinates(k, a, b)]) if src.point_count else np.zeros((1, 3))
        ends.append(xyz[:, :2].mean(axis=0).tolist())
    return ends


def cv_splitter(folds: int, seed: int, groups=None, y=None):
    """Stratified K-fold, or — with ``groups`` (tile ids) — stratified *group* K-fold, so that a
    fold never splits a tile (at most as many folds as there are groups; plain stratified when
    there is a single group)."""
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold
    if groups is not None:
        n_groups = len(np.unique(groups))
        if n_groups >= 2:
            return StratifiedGroupKFold(int(min(folds, n_groups)), shuffle=True, random_state=seed)
    return StratifiedKFold(int(folds), shuffle=True, random_state=seed)
