"""Object consistency after the transfer: one label per compact object (``TransferOptions.objects``).

A car or a person is one rigid thing: its points should carry one label. The votes of single
pixels do not know that — a mask that covers only half of a car, a pixel of the wall behind a
person's shoulder, a vote the confidence filter dropped — so the transferred labels of one
object come out mixed, and a stray thing vote lands on the road beside it. This pass groups the
points into objects and decides each object from all of its votes:

1. **ground** — a point lies on the ground when it is less than ``ground_height`` above the lowest
   point of the ``ground_cell`` metre grid cells around it (a 3 x 3 block: a car's body never
   fills a block, so some ground or its lowest rim is always in it);
2. **objects** — the other points are linked when closer than ``link_factor`` (1.5) x the distance
   to their ``link_knn``-th (8th) nearest neighbour, within ``[link, link_max]`` (0.25–1 m): the
   scan's own spacing where the point lies, so a 32-beam sweep's rings 0.4 m apart at 17 m link
   and a dense profile strip links at 0.25 m, without knowing the sensor (a fixed range-scaled
   radius merged a KITTI car with the hedge behind it); an object is a connected component
   (scipy's ``connected_components`` on the neighbour graph of a k-d tree);
3. **decision** — an object is decided by the thing class (person, rider, car, truck, bus, train,
   motorcycle, bicycle) most of its points carry: when at least ``share`` (half) of the object's
   points carry it and the object's extent fits that class (:data:`MAX_EXTENT`: a cluster larger
   than any car is a wall, a hedge or several objects, never one car), every point of it, the
   ones without a vote included, takes the class. Counting points, not votes, keeps a pole that
   a person hides (a few bled votes, the rest unvoted) from becoming a person;
4. **stray thing votes** — a ground point whose majority is a thing class with no off-ground point
   of that class within ``stray_reach`` metres (horizontally) loses its thing votes (a car's label
   on the road two metres before it); the feet of a person and the wheels' contact points stay,
   they lie under their object.

``evidence`` may give the votes the objects are decided by (e.g. the votes before the confidence filter:
many concordant low-confidence votes on one compact object are strong evidence even where each
single pixel is not); the points' own histograms decide otherwise.

>>> xyz = np.array([[x, 0.0, z] for x in np.arange(10.0, 14.0, 0.2) for z in (0.5, 1.0)]
...                + [[x, y, 0.0] for x in np.arange(5.0, 20.0, 0.5) for y in np.arange(-5.0, 5.0, 0.5)])
>>> hist = np.zeros((len(xyz), 20), np.uint16)
>>> hist[:30, 13] = 1                         # 30 of the car's 40 points voted car
>>> hist[30:35, 2] = 1                        # 5 voted building (the mask missed them)
>>> res = object_labels(xyz, hist)
>>> int((res.label[:40] == 13).sum()), res.promoted
(40, 10)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..labels import CITYSCAPES, NUM_BINS, VOID_TRAIN_ID

THING_CLASSES = ("person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle")
THING_BINS = np.array([CITYSCAPES.index(n) for n in THING_CLASSES], dtype=np.int64)
#: Largest horizontal extent and height [m] of one object of a thing class (generous: a long
#: estate car with its mirrors, a person with a bag; an articulated bus, a tram).
MAX_EXTENT = {"person": (1.6, 2.3), "rider": (2.6, 2.5), "car": (6.5, 2.6), "truck": (20.0, 4.5),
              "bus": (20.0, 4.5), "train": (60.0, 5.0), "motorcycle": (2.8, 2.2), "bicycle": (2.5, 2.2)}


@dataclass(frozen=True)
class ObjectParams:
    """The parameters of :func:`object_labels` (fixed; lt-transfer --objects uses these defaults)."""

    ground_cell: float = 1.0
    ground_height: float = 0.25
    link: float = 0.25
    link_knn: int = 8
    link_factor: float = 1.5
    link_max: float = 1.0
    share: float = 0.5
    stray_reach: float = 1.0
    min_points: int = 3


@dataclass
class ObjectResult:
    """What the pass decided: the final ``label`` per point (trainIds, 255 none), ``hist`` (the
    votes with stray thing votes removed), ``forced`` (points whose label the object decided),
    the object id of each point (-1 ground), and counts."""

    label: np.ndarray
    hist: np.ndarray
    forced: np.ndarray
    object_id: np.ndarray
    objects: int = 0
    thing_objects: int = 0
    promoted: int = 0          # points whose label changed to their object's class (unvoted included)
    filled: int = 0            # of those, points without a vote
    stray: int = 0             # ground points whose thing votes were dropped

    def summary(self) -> dict:
        return {"objects": self.objects, "thing_objects": self.thing_objects, "objects_promoted": self.promoted,
                "objects_filled": self.filled, "objects_stray": self.stray}


def ground_mask(xyz: np.ndarray, cell: float = 1.0, height: float = 0.25) -> np.ndarray:
    """Points less than ``height`` above the lowest point of the 3 x 3 block of ``cell`` grid cells around them."""
    from scipy import ndimage

    xyz = np.asarray(xyz, dtype=np.float64)
    if not len(xyz):
        return np.zeros(0, bool)
    ij = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / cell).astype(np.int64)
    shape = ij.max(axis=0) + 1
    low = np.full(tuple(int(s) for s in shape), np.inf)
    np.minimum.at(low, (ij[:, 0], ij[:, 1]), xyz[:, 2])
    low = ndimage.minimum_filter(low, size=3, mode="constant", cval=np.inf)
    return xyz[:, 2] - low[ij[:, 0], ij[:, 1]] < height


def link_radius(xyz: np.ndarray, p: "ObjectParams") -> np.ndarray:
    """Each point's link radius: ``link_factor`` x the distance to its ``link_knn``-th nearest
    neighbour, within ``[link, link_max]`` (the scan's own spacing where the point lies)."""
    from scipy.spatial import cKDTree

    n = len(xyz)
    if n <= p.link_knn:
        return np.full(n, p.link)
    d, _ = cKDTree(xyz).query(xyz, k=int(p.link_knn) + 1)
    return np.clip(p.link_factor * d[:, -1], p.link, p.link_max)


def link_components(xyz: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Connected components of the points, two linked when closer than the larger of their radii."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(xyz)
    if not n:
        return np.zeros(0, np.int64)
    tree = cKDTree(xyz)
    rows, cols = [], []
    # Links from each point within its own radius (the larger radius of a pair links it).
    for lo in range(0, n, 200_000):
        hi = min(n, lo + 200_000)
        nbrs = tree.query_ball_point(xyz[lo:hi], radius[lo:hi])
        lens = np.fromiter((len(a) for a in nbrs), np.int64, hi - lo)
        rows.append(np.repeat(np.arange(lo, hi), lens))
        cols.append(np.fromiter((j for a in nbrs for j in a), np.int64, int(lens.sum())))
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    return connected_components(graph, directed=True, connection="weak")[1].astype(np.int64)


def object_labels(xyz: np.ndarray, hist: np.ndarray, evidence: np.ndarray | None = None,
                  params: ObjectParams | None = None) -> ObjectResult:
    """Object-consistent labels of one scan or strip (see the module docstring).

    xyz : (n, 3) points; hist : (n, 20) their votes.
    evidence : (n, 20) the votes the objects are decided by (None: ``hist``).
    """
    p = params or ObjectParams()
    xyz = np.asarray(xyz, dtype=np.float64)
    hist = np.array(hist, copy=True)
    n = len(xyz)
    ev = hist if evidence is None else np.asarray(evidence)
    label = _majority(hist)
    forced = np.zeros(n, bool)
    object_id = np.full(n, -1, np.int64)
    if not n:
        return ObjectResult(label, hist, forced, object_id)
    ground = ground_mask(xyz, p.ground_cell, p.ground_height)
    idx = np.flatnonzero(~ground)
    radius = link_radius(xyz[idx], p)
    comp = link_components(xyz[idx], radius)
    object_id[idx] = comp
    n_obj = int(comp.max()) + 1 if len(comp) else 0
    # Each object's thing class: the thing label most of its points carry (by their own votes, or
    # by ``evidence``); it decides the object when at least ``share`` of the object's points carry it.
    own = label[idx] if evidence is None else _majority(ev[idx])
    size = np.bincount(comp, minlength=n_obj)
    is_thing = np.isin(own, THING_BINS)
    pair = comp[is_thing] * NUM_BINS + own[is_thing].astype(np.int64)
    uniq, cnt = np.unique(pair, return_counts=True)
    best = np.full(n_obj, -1, np.int64)
    best_n = np.zeros(n_obj, np.int64)
    order = np.lexsort((-cnt, uniq // NUM_BINS))          # per object, the largest count first
    first = np.unique(uniq[order] // NUM_BINS, return_index=True)[1]
    top = order[first]
    best[uniq[top] // NUM_BINS] = uniq[top] % NUM_BINS
    best_n[uniq[top] // NUM_BINS] = cnt[top]
    lo = np.full((n_obj, 3), np.inf)
    hi = np.full((n_obj, 3), -np.inf)
    np.minimum.at(lo, comp, xyz[idx])
    np.maximum.at(hi, comp, xyz[idx])
    span = hi - lo
    fits = np.zeros(n_obj, bool)
    for name, (horiz, height) in MAX_EXTENT.items():
        sel = best == CITYSCAPES.index(name)
        fits[sel] = (np.hypot(span[sel, 0], span[sel, 1]) <= horiz) & (span[sel, 2] <= height)
    thing = (best >= 0) & (size >= p.min_points) & (best_n >= p.share * size) & fits
    cls_of = np.where(thing, best, -1)
    member_cls = cls_of[comp]
    chosen = idx[member_cls >= 0]
    new = member_cls[member_cls >= 0].astype(np.uint8)
    changed = label[chosen] != new
    unvoted = hist[chosen, :NUM_BINS - 1].sum(axis=1) == 0
    label[chosen] = new
    forced[chosen] = True
    # Stray thing votes on the ground: no off-ground point of that class within stray_reach.
    gidx = np.flatnonzero(ground)
    glabel = label[gidx]
    is_thing_g = np.isin(glabel, THING_BINS)
    stray = 0
    if is_thing_g.any():
        from scipy.spatial import cKDTree

        cand = gidx[is_thing_g]
        keep_c = np.zeros(len(cand), bool)
        for b in np.unique(label[cand]):
            members = idx[label[idx] == b]         # off-ground points of that class (own votes or object)
            sel = label[cand] == b
            if len(members):
                d, _ = cKDTree(xyz[members, :2]).query(xyz[cand[sel], :2], distance_upper_bound=p.stray_reach)
                keep_c[np.flatnonzero(sel)[np.isfinite(d)]] = True
        drop = cand[~keep_c]
        stray = len(drop)
        if stray:
            hist[np.ix_(drop, THING_BINS)] = 0
            label[drop] = _majority(hist[drop])
    return ObjectResult(label, hist, forced, object_id, n_obj, int(thing.sum()), int(changed.sum()),
                        int((changed & unvoted).sum()), stray)


def _majority(hist: np.ndarray) -> np.ndarray:
    classes = np.asarray(hist)[:, :NUM_BINS - 1]
    label = np.argmax(classes, axis=1).astype(np.uint8)
    label[classes.max(axis=1) == 0] = VOID_TRAIN_ID
    return label


EVIDENCE = ("unfiltered", "votes")


def applies_to(opts, campaign) -> bool:
    """Whether the object pass runs on ``campaign``'s strips: ``objects`` true, or ``"frames"`` and a
    ``kind = "frames"`` campaign (single scans: the pass holds a whole strip in memory, which a
    long trajectory strip would not bound)."""
    return opts.objects is True or (opts.objects == "frames" and campaign.is_frames)


def check_options(opts) -> None:
    """The object options of a :class:`~toolkit.transfer.core.TransferOptions` (one error line)."""
    from ..errors import InputError

    if not (isinstance(opts.objects, bool) or opts.objects == "frames"):
        raise InputError("--objects", f"expected true, false or \"frames\", got {opts.objects!r}",
                         "write true, false or \"frames\" (on for single-scan frame campaigns only)")
    if opts.objects_evidence not in EVIDENCE:
        raise InputError("--objects-evidence", f"unknown choice {opts.objects_evidence!r}",
                         f"use one of {', '.join(EVIDENCE)}")


def object_votes(hist: np.ndarray, label: np.ndarray, forced: np.ndarray) -> tuple[np.ndarray, int]:
    """``hist`` with the votes an object adds: a forced point whose majority is not its object's
    class gets just enough votes of that class to make it the majority (one more than its top
    class; a point without a vote gets one). Returns (new hist, votes added)."""
    from ..histogram import HIST_MAX

    out = np.array(hist, copy=True)
    idx = np.flatnonzero(forced & (label != VOID_TRAIN_ID))
    if not len(idx):
        return out, 0
    cls = label[idx].astype(np.int64)
    rows = out[idx, :NUM_BINS - 1].astype(np.int64)
    top = rows.max(axis=1)
    have = rows[np.arange(len(idx)), cls]
    need = np.where(have >= top, 0, top + 1 - have)              # ties go to the object's class
    need = np.where(top == 0, 1, need)
    # the majority rule breaks ties by the lowest bin: raise to a strict majority where needed
    tie = (have + need == top) & (np.argmax(rows, axis=1) < cls)
    need = need + tie
    new = np.minimum(have + need, HIST_MAX)
    out[idx, cls] = new.astype(out.dtype)
    return out, int((new - have).sum())


def apply_to_strip(path, opts, evidence_path=None, creation_date=None) -> dict:
    """Rewrite one transferred strip (``<out>/<campaign>/<strip>.laz``) with object-consistent
    votes: stray thing votes dropped, object votes added (:func:`object_votes`); the result
    fields (``label``, ``n_views``, ``entropy``, ``never_seen``) follow. ``evidence_path``: the same
    strip transferred without the vote filters (``objects_evidence = "unfiltered"``). Returns
    the counts for the strip's summary."""
    from ..errors import InputError
    from ..histogram import summary_fields
    from ..io.las import LasSource, LasWriter
    from ..labels import CITYSCAPES

    src = LasSource(path)
    cloud = src.read()
    hist = cloud.histogram()
    evidence = None
    if evidence_path is not None:
        ev = LasSource(evidence_path).read()
        if len(ev) != len(cloud):
            raise InputError(evidence_path, f"{len(ev)} points, the strip has {len(cloud)}",
                             "rerun lt-transfer (the evidence pass reads the same strip)")
        evidence = ev.histogram()
    res = object_labels(cloud.xyz, hist, evidence)
    new_hist, added = object_votes(res.hist, res.label, res.forced)
    fields = {name: new_hist[:, i] for i, name in enumerate(CITYSCAPES.field_names)}
    fields.update(summary_fields(new_hist))
    out = cloud.with_fields(**fields)
    with LasWriter(path, overwrite=True, offset=src.header.offsets, scale=float(np.min(src.header.scales)),
                   crs=src.crs, creation_date=creation_date) as writer:
        for s in range(0, max(len(out), 1), int(opts.chunk_size)):
            writer.write(out[s:s + int(opts.chunk_size)])
    seen = out["n_views"] > 0
    counts = {**res.summary(), "object_votes": added, "seen": int(seen.sum()),
              "seen_share": float(seen.mean()) if len(out) else 0.0}
    if "gt_label" in out:
        ok = seen & (out["gt_label"] != VOID_TRAIN_ID) & (out["label"] != VOID_TRAIN_ID)
        counts["gt_points_seen"] = int(ok.sum())
        if ok.any():
            counts["gt_accuracy_seen"] = float((out["label"][ok] == out["gt_label"][ok]).mean())
    return counts
