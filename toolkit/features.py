"""Per-point features for the label-noise cleaners.

A :class:`FeatureSpec` says which features a model uses; :func:`point_features` builds them as one
float32 matrix with named columns, so a saved model can be applied to any strip that carries the
same fields. The features (the paper's section 5 plus its future work):

* ``h_<class>``: the normalised 20-bin label histogram (:func:`toolkit.histogram.normalize`);
* ``n_views`` and ``entropy`` of the histogram;
* ``v_norm``: in how many campaigns the point's voxel was seen, normalised (``lt-occupancy``);
* neighbourhood aggregates over the points of the same strip in a cube of 3 x 3 x 3 voxels of
  ``cell`` metres around the point: the mean normalised histogram ``nb_h_<class>``, the mean
  ``nb_v_norm``, the neighbour count ``nb_log_count``, the entropy of the mean histogram
  ``nb_entropy`` and ``nb_agree``, the neighbourhood's share of the point's own majority class
  (left out with ``exclude_self``).
  With ``exclude_self`` the point's own histogram is left out of its neighbourhood (the
  ground-truth-free cleaner needs features that do not simply repeat the point's label);
* local shape (``geometry``), from the same 3 x 3 x 3-voxel cube: the covariance of the points'
  coordinates gives ``geo_normal_z`` (how vertical the normal is), ``geo_linearity`` and
  ``geo_planarity`` (from its eigenvalues), ``geo_sz`` (the spread in height) and ``geo_dz`` (the
  point's height over the cube's mean); ``geo_height`` is its height over the lowest point of the
  3 x 3 columns of ``4 cell`` metres around it (height above the local ground). They carry no
  label at all, so a model that has only them and the neighbours' votes can still say "this
  flat point at ground level is unlikely a car" where the votes say car.

Neighbourhoods come from voxel hashing: points are binned into ``cell``-sized voxels (packed
int64 keys, ``np.unique``), per-voxel sums are formed once, and each voxel adds up its 27
neighbours with ``np.searchsorted``, so the cost is O(n log n) per block with no tree to build.

>>> spec = FeatureSpec(v_norm=False)
>>> spec.names()[:2], len(spec.names())
(('h_road', 'h_sidewalk'), 22)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from .arrays import pack_voxel_keys, unique_rows
from .errors import InputError
from .histogram import entropy as hist_entropy
from .histogram import majority_label, normalize
from .labels import CITYSCAPES, NUM_BINS, VOID_BIN
from .records import PointCloud

_CLASS_KEYS = tuple(n.replace(" ", "_") for n in CITYSCAPES.names)


@dataclass(frozen=True)
class FeatureSpec:
    """Which per-point features a cleaner uses (stored in a model's JSON sidecar)."""

    histogram: bool = True        # own normalised histogram h_*
    n_views: bool = True
    entropy: bool = True
    v_norm: bool = True           # needs lt-occupancy's v_norm field
    neighbourhood: bool = False   # nb_* aggregates
    cell: float = 0.5             # neighbourhood voxel edge [m]; the neighbourhood is 3x3x3 voxels
    exclude_self: bool = False    # leave the point's own histogram out of its neighbourhood
    derived: bool = False         # top_share, top2_margin, second_label (cheap, from the histogram)
    geometry: bool = False        # geo_* local shape features (no labels involved)

    def names(self) -> tuple[str, ...]:
        out: list[str] = []
        if self.histogram:
            out += [f"h_{k}" for k in _CLASS_KEYS]
        if self.n_views:
            out.append("n_views")
        if self.entropy:
            out.append("entropy")
        if self.derived:
            out += list(DERIVED_NAMES)
        if self.v_norm:
            out.append("v_norm")
        if self.neighbourhood:
            out += [f"nb_h_{k}" for k in _CLASS_KEYS]
            # nb_agree is a function of the point's own label: left out when the label must not leak
            out += ["nb_entropy"] + ([] if self.exclude_self else ["nb_agree"]) + ["nb_log_count"]
            if self.v_norm:
                out.append("nb_v_norm")
        if self.geometry:
            out += list(GEOMETRY_NAMES)
        return tuple(out)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)

    @classmethod
    def union(cls, specs: list["FeatureSpec"]) -> "FeatureSpec":
        """A spec with every column of ``specs`` (which must share ``cell`` and ``exclude_self``)."""
        flags = {f.name: any(getattr(s, f.name) for s in specs) for f in fields(cls)
                 if f.type in (bool, "bool") and f.name != "exclude_self"}
        return cls(**flags, cell=specs[0].cell, exclude_self=specs[0].exclude_self)

    @property
    def needs_context(self) -> bool:
        """Whether the features look at neighbouring points (so chunks need a halo)."""
        return self.neighbourhood or self.geometry

    def required_fields(self) -> tuple[str, ...]:
        return CITYSCAPES.field_names + (("v_norm",) if self.v_norm else ())


DERIVED_NAMES = ("top_share", "top2_margin", "second_label")
GEOMETRY_NAMES = ("geo_normal_z", "geo_linearity", "geo_planarity", "geo_sz", "geo_dz", "geo_height")


def derived_features(hn: np.ndarray) -> np.ndarray:
    """(n, 3) float32: the top vote share, its margin over the runner-up, the runner-up's trainId.

    The runner-up is -1 where the histogram has a single voted class (or none). Trees could find
    these in the normalised histogram, but only through many splits; given directly they are one.

    >>> derived_features(np.array([[0.75, 0.0, 0.25] + [0.0] * 17])).tolist()
    [[0.75, 0.5, 2.0]]
    """
    hn = np.asarray(hn, np.float32)
    out = np.empty((len(hn), 3), np.float32)
    if not len(hn):
        return out
    # Two largest per row without a full sort; ties go to the lower bin, as majority_label does.
    top = np.argmax(hn, axis=1)
    rows = np.arange(len(hn))
    top_v = hn[rows, top]
    rest = hn.copy()
    rest[rows, top] = -1.0
    second = np.argmax(rest, axis=1)
    second_v = rest[rows, second]
    out[:, 0] = top_v
    out[:, 1] = top_v - np.maximum(second_v, 0.0)
    out[:, 2] = np.where(second_v > 0, second, -1)
    return out


def check_fields(pc: PointCloud, spec: FeatureSpec, where: str = "point record") -> None:
    """Clear errors for the fields a spec needs but the points lack."""
    missing = [n for n in CITYSCAPES.field_names if n not in pc]
    if missing:
        raise InputError(where, f"no label histogram (missing {missing[0]} ...)", "run lt-transfer first")
    if spec.v_norm and "v_norm" not in pc:
        raise InputError(where, "no v_norm field (campaign occupancy) but the model uses it",
                         "run lt-occupancy first, or train a model without v_norm (--no-v)")


def voxel_keys(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Packed int64 keys of the ``cell``-sized voxels (21 bits per axis, one voxel margin)."""
    idx = np.floor(np.asarray(xyz, dtype=np.float64) / cell).astype(np.int64)
    lo = idx.min(axis=0) - 1
    idx -= lo
    if (idx.max(axis=0) >= (1 << 21) - 1).any():
        raise InputError("neighbourhood", f"block spans more than {(1 << 21) - 2} voxels of {cell} m on one axis",
                         "use a larger cell or smaller chunks")
    return pack_voxel_keys(idx[:, 0], idx[:, 1], idx[:, 2], 21, 21)


_OFFSETS = np.array([(dx << 42) + (dy << 21) + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)],
                    dtype=np.int64)


def neighbourhood_sums(xyz: np.ndarray, values: np.ndarray, cell: float,
                       query: slice | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sums of ``values`` (n, k) and point counts over each point's 3x3x3-voxel neighbourhood.

    All n points contribute; results are returned for the points selected by ``query`` (default
    all), so a block can be given with a halo of context points that only contribute.

    >>> xyz = np.array([[0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0]])
    >>> s, c = neighbourhood_sums(xyz, np.ones((3, 1)), cell=0.5)
    >>> c.tolist()
    [2, 2, 1]
    """
    acc, cnt, where = voxel_neighbourhood_sums(xyz, values, cell, query)
    return acc[where], cnt[where]


def voxel_neighbourhood_sums(xyz: np.ndarray, values: np.ndarray, cell: float,
                             query: slice | np.ndarray | None = None
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`neighbourhood_sums` per queried voxel: (sums, counts, voxel row of each queried point).

    Points of one voxel share their neighbourhood, so anything derived from the sums alone (a
    covariance's eigenvalues) need be computed once per voxel.
    """
    values = np.asarray(values, dtype=np.float64)
    n, k = values.shape
    if n == 0:
        return np.zeros((0, k)), np.zeros(0, np.int64), np.zeros(0, np.intp)
    keys = voxel_keys(xyz, cell)
    uniq, inv = np.unique(keys, return_inverse=True)
    m = len(uniq)
    vsum = np.zeros((m, k))
    order = np.argsort(inv, kind="stable")
    starts = np.searchsorted(inv[order], np.arange(m))
    vsum[:] = np.add.reduceat(values[order], starts, axis=0)
    vcount = np.bincount(inv, minlength=m).astype(np.int64)
    qinv = inv if query is None else inv[query]
    need = np.unique(qinv)
    acc = np.zeros((len(need), k))
    cnt = np.zeros(len(need), np.int64)
    base = uniq[need]
    for off in _OFFSETS:
        nk = base + off
        pos = np.searchsorted(uniq, nk)
        pos = np.minimum(pos, m - 1)
        hit = uniq[pos] == nk
        acc[hit] += vsum[pos[hit]]
        cnt[hit] += vcount[pos[hit]]
    where = np.searchsorted(need, qinv)
    return acc, cnt, where


def geometry_features(xyz: np.ndarray, cell: float, context_xyz: np.ndarray | None = None) -> np.ndarray:
    """(n, 6) float32: the ``geo_*`` columns (see the module docstring) of the points ``xyz``.

    ``context_xyz`` are further points that count as neighbours (a chunk's halo). A cube with
    fewer than three points has no shape: its shape columns are 0.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    out = np.zeros((n, len(GEOMETRY_NAMES)), np.float32)
    if n == 0:
        return out
    pts = xyz if context_xyz is None or not len(context_xyz) else np.concatenate([xyz, context_xyz])
    # Centred on the block, so the second moments keep their precision in map coordinates.
    q = pts - pts.mean(axis=0)
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    moments = np.stack([x, y, z, x * x, y * y, z * z, x * y, x * z, y * z], axis=1)
    acc, cnt, where = voxel_neighbourhood_sums(pts, moments, cell, query=slice(0, n))
    c = np.maximum(cnt, 1)[:, None].astype(np.float64)
    m = acc[:, :3] / c
    e = acc[:, 3:] / c
    cov = np.empty((len(acc), 3, 3))
    cov[:, 0, 0] = e[:, 0] - m[:, 0] ** 2
    cov[:, 1, 1] = e[:, 1] - m[:, 1] ** 2
    cov[:, 2, 2] = e[:, 2] - m[:, 2] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = e[:, 3] - m[:, 0] * m[:, 1]
    cov[:, 0, 2] = cov[:, 2, 0] = e[:, 4] - m[:, 0] * m[:, 2]
    cov[:, 1, 2] = cov[:, 2, 1] = e[:, 5] - m[:, 1] * m[:, 2]
    w, v = np.linalg.eigh(cov)                      # ascending eigenvalues
    w = np.maximum(w, 0.0)
    l1 = w[:, 2]
    shaped = (cnt >= 3) & (l1 > 1e-12)
    safe = np.where(shaped, l1, 1.0)
    per_voxel = np.zeros((len(acc), 4))
    per_voxel[:, 0] = np.abs(v[:, 2, 0])             # z of the normal (smallest eigenvalue's vector)
    per_voxel[:, 1] = (w[:, 2] - w[:, 1]) / safe
    per_voxel[:, 2] = (w[:, 1] - w[:, 0]) / safe
    per_voxel[:, 3] = np.sqrt(np.maximum(cov[:, 2, 2], 0.0))
    per_voxel[~shaped] = 0.0
    out[:, :4] = per_voxel[where]
    out[:, 4] = np.where(shaped[where], z[:n] - m[where, 2], 0.0)
    out[:, 5] = z[:n] - _column_floor(pts[:, :2], z, 4.0 * cell)[:n]
    return out


def _column_floor(xy: np.ndarray, z: np.ndarray, size: float) -> np.ndarray:
    """Per point: the lowest z among the points of the 3 x 3 vertical columns of ``size`` around it.

    The columns lie on a lattice of the map coordinates ``xy`` (not of the block), so a chunk
    and its halo see the same columns as the whole strip.
    """
    ij = np.floor(xy / size).astype(np.int64)
    ij -= ij.min(axis=0) - 1
    keys = (ij[:, 0] << 32) | ij[:, 1]
    uniq, inv = np.unique(keys, return_inverse=True)
    low = np.full(len(uniq), np.inf)
    np.minimum.at(low, inv, z)
    floor = low.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx == dy == 0:
                continue
            nk = uniq + (dx << 32) + dy
            pos = np.minimum(np.searchsorted(uniq, nk), len(uniq) - 1)
            hit = uniq[pos] == nk
            floor[hit] = np.minimum(floor[hit], low[pos[hit]])
    return floor[inv]


def point_features(pc: PointCloud, spec: FeatureSpec, context: PointCloud | None = None,
                   where: str = "point record") -> np.ndarray:
    """(n, len(spec.names())) float32 features of ``pc``.

    ``context`` (optional) holds further points of the same strip (e.g. the neighbouring chunks)
    that count as neighbours but get no features themselves.
    """
    check_fields(pc, spec, where)
    hist = pc.histogram()
    # The histogram columns are functions of the vote counts alone, and few distinct vote
    # histograms occur: compute them once per distinct histogram and scatter back.
    first, inverse = unique_rows(hist)
    distinct = hist[first] if len(first) <= len(hist) // 2 else hist
    hn = normalize(distinct)
    hist_cols: list[np.ndarray] = []
    if spec.histogram:
        hist_cols.append(hn)
    if spec.n_views:
        hist_cols.append(distinct.sum(axis=1, dtype=np.int64).astype(np.float32)[:, None])
    if spec.entropy:
        hist_cols.append(hist_entropy(distinct)[:, None])
    if spec.derived:
        hist_cols.append(derived_features(hn))
    other: list[np.ndarray] = []
    if spec.v_norm:
        other.append(np.asarray(pc["v_norm"], dtype=np.float32)[:, None])
    if spec.neighbourhood:
        other.append(neighbourhood_features(pc, spec, context, hn if distinct is hist else hn[inverse], where))
    if spec.geometry:
        other.append(geometry_features(pc.xyz, spec.cell, None if context is None else context.xyz))
    k = sum(c.shape[1] for c in hist_cols)
    out = np.empty((len(pc), k + sum(c.shape[1] for c in other)), np.float32)
    if hist_cols:
        block = np.concatenate(hist_cols, axis=1)
        out[:, :k] = block if distinct is hist else block[inverse]  # one gather for all of them
    for c in other:
        out[:, k:k + c.shape[1]] = c
        k += c.shape[1]
    return out


def neighbourhood_features(pc: PointCloud, spec: FeatureSpec, context: PointCloud | None,
                           hn: np.ndarray | None = None, where: str = "point record") -> np.ndarray:
    """The ``nb_*`` columns of :func:`point_features`."""
    if hn is None:
        hn = normalize(pc.histogram())
    n = len(pc)
    xyz, vals = pc.xyz, [hn]
    if spec.v_norm:
        vals.append(np.asarray(pc["v_norm"], np.float32)[:, None])
    vals = np.concatenate(vals, axis=1)
    if context is not None and len(context):
        check_fields(context, spec, where)
        cv = [normalize(context.histogram())]
        if spec.v_norm:
            cv.append(np.asarray(context["v_norm"], np.float32)[:, None])
        xyz = np.concatenate([xyz, context.xyz])
        all_vals = np.concatenate([vals, np.concatenate(cv, axis=1)])
    else:
        all_vals = vals
    sums, counts = neighbourhood_sums(xyz, all_vals, spec.cell, query=slice(0, n))
    if spec.exclude_self:
        sums = sums - vals
        counts = counts - 1
    denom = np.maximum(counts, 1)[:, None].astype(np.float64)
    mean = sums / denom
    nb_h = mean[:, :NUM_BINS]
    total = nb_h.sum(axis=1, keepdims=True)
    p = np.divide(nb_h, total, out=np.zeros_like(nb_h), where=total > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        nb_ent = np.where(p > 0, -p * np.log2(np.where(p > 0, p, 1.0)), 0.0).sum(axis=1)
    out = [nb_h, nb_ent[:, None]]
    if not spec.exclude_self:
        own = majority_label(pc.histogram()).astype(np.intp)
        own_bin = np.where(own < VOID_BIN, own, VOID_BIN)
        out.append(p[np.arange(n), own_bin][:, None])
    out.append(np.log1p(counts)[:, None])
    if spec.v_norm:
        out.append(mean[:, NUM_BINS:NUM_BINS + 1])
    return np.concatenate(out, axis=1).astype(np.float32)
