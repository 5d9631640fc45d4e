"""Ground-truth-free relabelling over the voxel neighbourhood of whole point clouds (issue 19, part 4).

The cleaners of :mod:`.gtfree` see one point's feature row at a time. The ones here see a
whole block of points (a tile of the street with every campaign's points, a chunk with its
halo, a single real frame) and relabel it from its label histograms and its geometry alone:

* **vote smoothing** (``mode="mean"``): each point's score is ``self_weight`` x its own
  normalised votes plus the weighted mean of its neighbours' (the points in the
  ``(2 reach + 1)^3`` voxels of ``cell`` metres around its voxel, itself left out);
  neighbours are weighted by voxel distance (Gaussian of ``sigma`` cells; None: all alike) and
  by confidence (``confidence="entropy"``: ``2 ** -entropy`` of their histogram, ``"views"``:
  ``log2(1 + n_views)``); ``iterations > 1`` smooths the smoothed distributions again, so
  evidence travels further than one cube;
* **mean-field CRF** (``mode="crf"``): a Potts model with unary ``-log(h_i + eps)`` and a
  pairwise term over the same weighted neighbourhood, solved by ``iterations`` mean-field
  updates ``Q_i = softmax(log(h_i + eps) + strength * mean_nb(Q))``;
* **across campaigns** (``campaigns=True``): neighbours come from every strip given
  (every campaign that scanned the place: independent images, independent segmenter errors
  and occluders) instead of the point's own strip only; with ``static_only`` only points whose
  voxel several campaigns saw (``v_count >= 2``) take the other campaigns' votes, so a parked
  car that one campaign saw is not voted away by the road the others saw around it.

A point without any class vote keeps its label (void). Only the fields named in
:data:`READS` are read — never a truth field (``tests/test_cleaning_smoothing.py`` removes
and scrambles them and gets the same labels).

>>> xyz = np.array([[0.1, 0.1, 0.1], [0.2, 0.1, 0.1], [0.3, 0.1, 0.1], [0.2, 0.2, 0.1]])
>>> h = np.zeros((4, 20), np.uint16); h[:3, 0] = 3; h[3, 13] = 1; h[3, 0] = 0
>>> smooth_labels(xyz, h, SmoothOptions(self_weight=0.5)).tolist()
[0, 0, 0, 0]
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ..histogram import entropy as hist_entropy
from ..histogram import majority_label, normalize
from ..labels import NUM_CLASSES as K
from ..labels import VOID_TRAIN_ID as VOID

#: The point fields these cleaners may read (coordinates besides); nothing else is looked at.
READS = ("hist_*", "n_views", "v_count", "campaign_id")
MODES = ("mean", "crf")
CONFIDENCE = ("none", "entropy", "views")


@dataclass(frozen=True)
class SmoothOptions:
    """How to relabel a block of points from its neighbourhood (see the module docstring)."""

    mode: str = "mean"
    cell: float = 0.25             # the defaults are the measured choice (docs/results/gtfree.md)
    reach: int = 1                 # neighbourhood half-width in voxels (1: 3 x 3 x 3)
    sigma: float | None = None     # distance weighting: Gaussian sigma [voxels]; None: uniform
    confidence: str = "entropy"    # neighbour weights: none | entropy | views
    self_weight: float = 0.5       # mean: weight of the point's own votes against the neighbours' mean
    iterations: int = 1
    strength: float = 4.0          # crf: pairwise weight
    eps: float = 0.05              # crf: added to the normalised votes before the log
    campaigns: bool = True         # neighbours from every strip given, not only the point's own
    static_only: bool = False      # other strips' votes only for points with v_count >= 2

    def check(self) -> "SmoothOptions":
        bad = None
        if self.mode not in MODES:
            bad = ("mode", f"unknown mode {self.mode!r}", f"use one of {', '.join(MODES)}")
        elif self.confidence not in CONFIDENCE:
            bad = ("confidence", f"unknown weighting {self.confidence!r}", f"use one of {', '.join(CONFIDENCE)}")
        elif not (self.cell > 0 and np.isfinite(self.cell)):
            bad = ("cell", f"{self.cell} is not a positive length", "use e.g. 0.5 (metres)")
        elif not (isinstance(self.reach, (int, np.integer)) and 1 <= self.reach <= 3):
            bad = ("reach", f"{self.reach!r} is not 1, 2 or 3", "use 1 (3 x 3 x 3 voxels)")
        elif not (isinstance(self.iterations, (int, np.integer)) and 1 <= self.iterations <= 50):
            bad = ("iterations", f"{self.iterations!r} is not in 1..50", "use e.g. 1 or 3")
        elif self.sigma is not None and not self.sigma > 0:
            bad = ("sigma", f"{self.sigma} is not positive", "use e.g. 1.0 (voxels) or None")
        elif not (self.self_weight >= 0 and self.strength >= 0 and self.eps > 0):
            bad = ("self_weight/strength/eps", "negative weight or non-positive eps", "use the defaults")
        if bad:
            raise InputError(*bad)
        return self

    def to_dict(self) -> dict:
        return asdict(self)


def _offsets(reach: int, sigma: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Voxel index offsets (m, 3) of the cube and their weights (m,)."""
    r = np.arange(-reach, reach + 1)
    off = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    d2 = (off ** 2).sum(axis=1).astype(np.float64)
    w = np.ones(len(off)) if sigma is None else np.exp(-d2 / (2.0 * sigma ** 2))
    return off, w


class VoxelNeighbourhood:
    """The voxels of a block and, per voxel, its neighbours in the cube with their weights.

    ``mean(values, ...)`` gives each point the weighted mean of ``values`` over the points of
    its neighbourhood (its own row left out), optionally only over chosen source points.
    """

    def __init__(self, xyz: np.ndarray, cell: float, reach: int = 1, sigma: float | None = None):
        idx = np.floor(np.asarray(xyz, np.float64) / cell).astype(np.int64)
        idx -= idx.min(axis=0) - reach
        span = idx.max(axis=0) + reach + 1
        if len(idx) and float(np.prod(span.astype(np.float64))) >= 2.0 ** 62:
            raise InputError("smoothing", "block too large for the voxel keys", "use a larger cell or smaller blocks")
        self.mul = np.array([span[1] * span[2], span[2], 1], np.int64) if len(idx) else np.ones(3, np.int64)
        keys = idx @ self.mul
        self.voxels, self.inv = np.unique(keys, return_inverse=True)
        self.inv = self.inv.ravel()
        off, w = _offsets(reach, sigma)
        self.self_weight = float(w[(off == 0).all(axis=1)][0])
        pairs_a, pairs_b, pairs_w = [], [], []
        m = len(self.voxels)
        for o, wo in zip(off @ self.mul, w):
            pos = np.minimum(np.searchsorted(self.voxels, self.voxels + o), max(m - 1, 0))
            hit = np.flatnonzero(self.voxels[pos] == self.voxels + o) if m else np.zeros(0, np.int64)
            pairs_a.append(hit)
            pairs_b.append(pos[hit])
            pairs_w.append(np.full(len(hit), wo))
        from scipy.sparse import csr_matrix
        a, b, ww = np.concatenate(pairs_a), np.concatenate(pairs_b), np.concatenate(pairs_w)
        self.adjacency = csr_matrix((ww, (a, b)), shape=(m, m))   # row voxel <- column voxel

    def voxel_sums(self, values: np.ndarray) -> np.ndarray:
        out = np.zeros((len(self.voxels), values.shape[1]))
        _add_rows(out, self.inv, values)
        return out

    def mean(self, values: np.ndarray, weight: np.ndarray, source: np.ndarray | None = None,
             own: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(weighted mean over each point's neighbours without itself, total neighbour weight).

        ``weight`` (n,) weighs each point as a neighbour; ``source`` (n,) bool: only those points
        count as neighbours; ``own`` (n,) bool — the point itself is among the sources (its row is
        then taken out)."""
        w = weight if source is None else np.where(source, weight, 0.0)
        num = self.adjacency @ self.voxel_sums(values * w[:, None])
        den = self.adjacency @ self.voxel_sums(w[:, None])
        num, den = num[self.inv], den[self.inv, 0]
        mine = w if own is None else np.where(own, w, 0.0)
        num = num - self.self_weight * mine[:, None] * values
        den = np.maximum(den - self.self_weight * mine, 0.0)
        mean = np.divide(num, den[:, None], out=np.zeros_like(num), where=den[:, None] > 1e-12)
        return mean, den


def _add_rows(out: np.ndarray, inv: np.ndarray, values: np.ndarray) -> None:
    """out[inv[i]] += values[i] (row sums per voxel), through a sort and reduceat."""
    if not len(inv):
        return
    order = np.argsort(inv, kind="stable")
    sinv = inv[order]
    starts = np.flatnonzero(np.r_[True, sinv[1:] != sinv[:-1]])
    out[sinv[starts]] += np.add.reduceat(values[order], starts, axis=0)


def neighbour_weights(hist: np.ndarray, n_views: np.ndarray | None, confidence: str) -> np.ndarray:
    """Per point: how much its votes count as a neighbour's (0 without a class vote)."""
    voted = np.asarray(hist)[:, :K].sum(axis=1) > 0
    if confidence == "entropy":
        w = 2.0 ** -hist_entropy(hist).astype(np.float64)
    elif confidence == "views":
        nv = np.asarray(hist)[:, :K].sum(axis=1) if n_views is None else np.asarray(n_views)
        w = np.log2(1.0 + nv.astype(np.float64))
    else:
        w = np.ones(len(hist))
    return np.where(voted, w, 0.0)


def smooth_scores(xyz, hist, options: SmoothOptions | None = None, group=None, v_count=None,
                  n_views=None) -> np.ndarray:
    """(n, 19) scores per class of every point (higher = more likely; rows sum to 1 where voted).

    ``group`` (n,) ints: the strip of each point (neighbours only within the own group unless
    ``options.campaigns``); ``v_count`` (n,): campaigns that saw the point's voxel (for
    ``static_only``); ``n_views`` (n,): for ``confidence="views"`` (default: the votes' sum).
    """
    o = (options or SmoothOptions()).check()
    xyz = np.asarray(xyz, np.float64)
    hist = np.asarray(hist)
    n = len(xyz)
    if hist.shape != (n, 20):
        raise InputError("smoothing", f"histograms of shape {hist.shape} for {n} points", "pass (n, 20) vote counts")
    h = normalize(hist)[:, :K].astype(np.float64)
    own_votes = h.sum(axis=1) > 0
    h = np.divide(h, h.sum(axis=1, keepdims=True), out=np.zeros_like(h), where=own_votes[:, None])
    if n == 0:
        return h
    w = neighbour_weights(hist, n_views, o.confidence)
    groups = np.zeros(n, np.int64) if group is None else np.asarray(group, np.int64)
    if o.static_only and v_count is None:
        raise InputError("static_only", "needs v_count (lt-occupancy)", "run lt-occupancy or leave static_only off")
    static = None if v_count is None else np.asarray(v_count) >= 2

    def own_mean(values):
        out = np.zeros_like(values)
        den = np.zeros(n)
        for g in np.unique(groups):
            sel = groups == g
            nb = _cache.get(g) or _cache.setdefault(g, VoxelNeighbourhood(xyz[sel], o.cell, o.reach, o.sigma))
            out[sel], den[sel] = nb.mean(values[sel], w[sel])
        return out, den

    def neighbours_mean(values):
        """Mean over the neighbourhood: the own strip, or every strip as the options say."""
        if not o.campaigns or len(np.unique(groups)) == 1:
            return own_mean(values)
        nb = _cache.get("all") or _cache.setdefault("all", VoxelNeighbourhood(xyz, o.cell, o.reach, o.sigma))
        mean, den = nb.mean(values, w)
        if o.static_only:
            m_own, d_own = own_mean(values)
            mean = np.where(static[:, None], mean, m_own)
            den = np.where(static, den, d_own)
        return mean, den

    _cache: dict = {}
    q = h.copy()
    for _ in range(o.iterations):
        nb_mean, den = neighbours_mean(q)
        if o.mode == "mean":
            score = o.self_weight * h + nb_mean
        else:
            logit = np.log(h + o.eps) + o.strength * nb_mean
            logit -= logit.max(axis=1, keepdims=True)
            score = np.exp(logit)
        total = score.sum(axis=1, keepdims=True)
        q_new = np.divide(score, total, out=np.zeros_like(score), where=total > 0)
        # Points without votes and without voted neighbours have nothing to say.
        q = np.where((own_votes | (den > 0))[:, None], q_new, 0.0)
    return q


def smooth_labels(xyz, hist, options: SmoothOptions | None = None, group=None, v_count=None,
                  n_views=None) -> np.ndarray:
    """(n,) uint8 relabelled classes: the argmax of :func:`smooth_scores`; a point without a class
    vote of its own keeps its (void) label."""
    hist = np.asarray(hist)
    label = majority_label(hist)
    q = smooth_scores(xyz, hist, options, group, v_count, n_views)
    new = np.argmax(q, axis=1).astype(np.uint8)
    return np.where((label == VOID) | (q.max(axis=1) <= 0), label, new).astype(np.uint8)


def cloud_arrays(pc, group=None) -> dict:
    """The arrays :func:`smooth_labels` reads from a :class:`~toolkit.records.PointCloud` (only
    :data:`READS`), as keywords: ``smooth_labels(**cloud_arrays(pc), options=o)``."""
    out = {"xyz": np.asarray(pc.xyz, np.float64), "hist": pc.histogram()}
    names = set(pc.field_names)
    out["n_views"] = np.asarray(pc["n_views"]) if "n_views" in names else None
    out["v_count"] = np.asarray(pc["v_count"]) if "v_count" in names else None
    if group is None and "campaign_id" in names:
        group = np.asarray(pc["campaign_id"], np.int64)
    out["group"] = group
    return out


def smooth_strip(item: tuple[str, str], options: dict | None = None, chunk_size: int = 1_000_000,
                 overwrite: bool = False, creation_date=None) -> dict:
    """Relabel one strip from its own points (``item = (input, output)``; a pure unit: map it over
    strips). Chunks are smoothed with the previous and the next chunk as halo; the strip is
    written again with ``clean_label``, ``keep`` (all kept) and ``clean_action`` (0 keep, 1 flip).
    Other strips' (campaigns') points are not seen: a single real frame is one strip."""
    from ..io.atomic import check_writable
    from ..io.las import LasSource, LasWriter
    from ..records import PointCloud
    from .base import ACTION_FLIP, ACTION_KEEP
    from .neighbourhood import chunks_with_context

    o = SmoothOptions(**(options or {})).check()
    src_path, out_path = item
    check_writable(out_path, overwrite)
    src = LasSource(src_path)
    flipped = n = 0
    with LasWriter(out_path, overwrite=overwrite, crs=src.crs, classification_from="clean_label",
                   creation_date=creation_date) as writer:
        for pc, ctx in chunks_with_context(src, chunk_size):
            block = pc if ctx is None else PointCloud(np.concatenate([pc.data, ctx.data]))
            a = cloud_arrays(block, group=np.zeros(len(block), np.int64))
            new = smooth_labels(**a, options=o)[:len(pc)]
            label = majority_label(pc.histogram())
            action = np.where(new != label, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)
            writer.write(pc.with_fields(clean_label=new, keep=np.ones(len(pc), np.uint8), clean_action=action))
            flipped += int((action == ACTION_FLIP).sum())
            n += len(pc)
    return {"strip": str(src_path), "out": str(out_path), "points": n, "flipped": flipped}


def halo_of(options: SmoothOptions) -> float:
    """Metres around a block beyond which no point changes its labels: each iteration reaches
    ``reach`` voxels further, and a border voxel reaches at most one more cell out."""
    o = options.check()
    return (o.iterations * o.reach + 1) * o.cell


def smooth_campaigns(inputs, out, options: SmoothOptions | None = None, tile: float = 25.0,
                     overwrite: bool = False, creation_date=None, chunk_size: int = 1_000_000) -> dict:
    """Relabel the strips of every campaign together (``campaigns=True``: every campaign's points
    count as neighbours) and write each strip again under ``out`` (``clean_label``, ``keep``,
    ``clean_action``; every field kept).

    The street is processed in square tiles of ``tile`` metres with a halo of
    :func:`halo_of` metres, so the labels are those of one block over everything (tests check
    it) while the neighbourhood structures stay bounded by one tile. The inputs' coordinates,
    votes, ``n_views`` and ``v_count`` are held in memory (about 70 bytes per point), which suits
    the simulator's presets, not a 1e9-point campaign (streaming tiles from disk is left to do).
    A strip's group (its campaign) is its directory. Reads only :data:`READS`.
    """
    from ..io.atomic import check_writable
    from ..io.las import LasSource, LasWriter
    from ..io.strips import find_strips, output_path
    from ..labels import CITYSCAPES
    from .base import ACTION_FLIP, ACTION_KEEP

    o = (options or SmoothOptions()).check()
    if not tile > 0:
        raise InputError("tile", f"{tile} is not a positive length", "use e.g. 25 (metres)")
    items = find_strips(inputs)
    if not items:
        raise InputError(str(inputs), "no strips", "pass lt-transfer / lt-occupancy output")
    targets = [output_path(out, rel) for rel, _ in items]
    for t in targets:
        check_writable(t, overwrite)
    dirs = {d: i for i, d in enumerate(sorted({str(p.parent) for _, p in items}))}
    xyz, hist, n_views, v_count, group, sizes = [], [], [], [], [], []
    for _, p in items:
        src = LasSource(p)
        missing = [f for f in CITYSCAPES.field_names if f not in src.extra_names]
        if missing:
            raise InputError(p, f"no label histogram (missing {missing[0]} ...)", "run lt-transfer first")
        k = 0
        for pc in src.chunks(chunk_size):
            xyz.append(pc.xyz)
            hist.append(pc.histogram())
            n_views.append(np.asarray(pc["n_views"]) if "n_views" in pc else hist[-1][:, :K].sum(axis=1))
            v_count.append(np.asarray(pc["v_count"]) if "v_count" in pc else np.full(len(pc), -1))
            k += len(pc)
        group.append(np.full(k, dirs[str(p.parent)], np.int64))
        sizes.append(k)
    xyz, hist = np.concatenate(xyz), np.concatenate(hist)
    n_views, v_count, group = np.concatenate(n_views), np.concatenate(v_count), np.concatenate(group)
    if o.static_only and (v_count < 0).any():
        raise InputError(items[0][1], "static_only needs v_count on every strip", "run lt-occupancy first")
    new = smooth_blocks(xyz, hist, o, tile, group=group, v_count=None if (v_count < 0).any() else v_count,
                        n_views=n_views)
    flipped = 0
    start = 0
    for (_, p), target, k in zip(items, targets, sizes):
        src = LasSource(p)
        mine = new[start:start + k]
        at = 0
        with LasWriter(target, overwrite=overwrite, crs=src.crs, classification_from="clean_label",
                       creation_date=creation_date) as writer:
            for pc in src.chunks(chunk_size):
                lab = mine[at:at + len(pc)]
                action = np.where(lab != majority_label(pc.histogram()), ACTION_FLIP, ACTION_KEEP).astype(np.uint8)
                writer.write(pc.with_fields(clean_label=lab, keep=np.ones(len(pc), np.uint8), clean_action=action))
                flipped += int((action == ACTION_FLIP).sum())
                at += len(pc)
        start += k
    return {"out": str(out), "strips": len(items), "points": int(len(new)), "flipped": flipped,
            "options": o.to_dict(), "tile": tile}


def smooth_blocks(xyz, hist, options: SmoothOptions, tile: float, group=None, v_count=None,
                  n_views=None) -> np.ndarray:
    """:func:`smooth_labels` over square tiles of ``tile`` metres, each with its halo
    (:func:`halo_of`): the labels of one block over all points, in bounded pieces."""
    xyz = np.asarray(xyz, np.float64)
    out = majority_label(hist)
    if not len(xyz):
        return out
    halo = halo_of(options)
    ij = np.floor(xyz[:, :2] / tile).astype(np.int64)
    keys, inv = np.unique(ij, axis=0, return_inverse=True)
    inv = inv.ravel()
    pick = lambda a, m: None if a is None else np.asarray(a)[m]
    for t, (i, j) in enumerate(keys):
        lo = np.array([i, j]) * tile - halo
        hi = np.array([i + 1, j + 1]) * tile + halo
        near = ((xyz[:, :2] >= lo) & (xyz[:, :2] < hi)).all(axis=1)
        mine = inv[near] == t
        lab = smooth_labels(xyz[near], np.asarray(hist)[near], options, pick(group, near), pick(v_count, near),
                            pick(n_views, near))
        out[np.flatnonzero(near)[mine]] = lab[mine]
    return out
