"""k-means clustering of per-point label histograms (the paper's figure 4).

Points whose histograms mix the same classes in the same proportions fall into one cluster: a
façade seen through a tree crown carries building *and* vegetation votes and forms its own
cluster, apart from pure building and pure vegetation. That is what makes label-policy noise
separable from the histograms alone.

Features are the normalised histograms (:func:`toolkit.histogram.normalize`, all 20 bins).
Points without any vote have no histogram to cluster and get :data:`NO_CLUSTER`.

:class:`HistogramKMeans` is shaped like a scikit-learn estimator: parameters in ``__init__``,
``fit`` returns ``self``, results in trailing-underscore attributes. It fits exact k-means
(:class:`sklearn.cluster.KMeans`) on small data and :class:`~sklearn.cluster.MiniBatchKMeans`
on a bounded random sample of large data, then assigns every point to its nearest centre in
chunks, so memory is bounded whatever the number of points. Clusters are numbered in a fixed
order (by the dominant class of the centre, then by how pure it is), so cluster ids mean the
same thing across runs with the same seed.

Per strip, :func:`sample_voted_histograms` draws the fitting sample, :func:`cluster_strip` streams
a LAS/LAZ file, writes it again with the ``cluster`` field and returns per-cluster sums;
:func:`summarize` turns those sums into the report of each cluster's mean histogram (which classes
it mixes). :func:`run` is the stage (what ``lt-cluster`` and the pipeline call): sample every
strip, fit, assign every point, write ``clusters.json`` / ``.md``, return a :class:`ClusterReport`.

>>> rng = np.random.default_rng(0)
>>> pure = np.zeros((50, 20), np.uint16); pure[:, 2] = 4                 # building only
>>> mixed = np.zeros((50, 20), np.uint16); mixed[:, 2] = 2; mixed[:, 8] = 2  # building + vegetation
>>> km = HistogramKMeans(n_clusters=2, random_state=0).fit(np.vstack([pure, mixed]))
>>> ids = km.predict(np.vstack([pure[:1], mixed[:1], np.zeros((1, 20), np.uint16)]))
>>> bool(ids[0] != ids[1]), int(ids[2]) == NO_CLUSTER
(True, True)
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .histogram import normalize
from .labels import CITYSCAPES, NUM_BINS
from .progress import log

NO_CLUSTER = 65535          # cluster id of points with no votes (the ``cluster`` field is uint16)
MAX_CLUSTERS = 65535
EXACT_LIMIT = 50_000        # up to this many distinct fitted histograms, exact KMeans; above, MiniBatchKMeans


def _features(hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(normalised float64 histograms, mask of points with at least one vote)."""
    hist = np.asarray(hist)
    if hist.ndim != 2 or hist.shape[1] != NUM_BINS:
        raise InputError("histograms", f"need an (n, {NUM_BINS}) array, got shape {hist.shape}",
                         "pass the hist_* fields of a transferred cloud (PointCloud.histogram())")
    voted = hist.sum(axis=1, dtype=np.int64) > 0
    return normalize(hist).astype(np.float64), voted


def nearest_center(features: np.ndarray, centers: np.ndarray, chunk_size: int = 262_144) -> np.ndarray:
    """(n,) index of the nearest centre (squared Euclidean distance; ties go to the lower index)."""
    features = np.asarray(features, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64)
    out = np.empty(len(features), dtype=np.intp)
    c_sq = (centers ** 2).sum(axis=1)
    for start in range(0, len(features), chunk_size):
        block = features[start:start + chunk_size]
        # ||x - c||^2 = ||x||^2 - 2 x.c + ||c||^2; ||x||^2 is the same for every centre.
        d = c_sq[None, :] - 2.0 * (block @ centers.T)
        out[start:start + chunk_size] = np.argmin(d, axis=1)
    return out


def _canonical_order(centers: np.ndarray) -> np.ndarray:
    """Permutation that sorts centres by dominant class, then by decreasing peak share."""
    dominant = np.argmax(centers, axis=1)
    peak = centers.max(axis=1)
    return np.lexsort((-peak, dominant))


class HistogramKMeans:
    """k-means on normalised label histograms.

    Parameters
    ----------
    n_clusters : int
        k (the paper uses 32).
    max_sample : int
        At most this many voted histograms are used to fit; the rest are only assigned.
    batch_size : int
        Mini-batch size of :class:`~sklearn.cluster.MiniBatchKMeans`.
    n_init : int
        Restarts; the best (lowest inertia) is kept.
    max_iter : int
        Iterations (exact) or passes over the sample (mini-batch).
    random_state : int, numpy Generator/RandomState or None
        Seed of the sampling and of k-means++ initialisation.

    Attributes
    ----------
    cluster_centers_ : (n_clusters, 20) float64 mean normalised histograms, canonical order
    inertia_ : float, sum of squared distances of the fitted sample to their centres
    n_iter_ : int
    n_samples_fit_ : int, voted histograms actually used to fit
    n_distinct_fit_ : int, distinct normalised histograms among them (k-means runs on these, weighted)
    algorithm_ : "exact" or "minibatch" (exact k-means up to 50 000 distinct histograms)
    """

    def __init__(self, n_clusters: int = 32, *, max_sample: int = 200_000, batch_size: int = 4096,
                 n_init: int = 3, max_iter: int = 100, random_state=None):
        self.n_clusters = n_clusters
        self.max_sample = max_sample
        self.batch_size = batch_size
        self.n_init = n_init
        self.max_iter = max_iter
        self.random_state = random_state

    def _check_params(self) -> None:
        if not isinstance(self.n_clusters, (int, np.integer)) or not 1 <= self.n_clusters < MAX_CLUSTERS:
            raise InputError("--k", f"number of clusters must be 1..{MAX_CLUSTERS - 1}, got {self.n_clusters!r}",
                             "the paper uses 32")
        if int(self.max_sample) < int(self.n_clusters):
            raise InputError("--sample", f"sample size {self.max_sample} is smaller than k={self.n_clusters}",
                             "fit on at least k histograms")

    def fit(self, hist: np.ndarray, y=None) -> "HistogramKMeans":
        """Fit on (n, 20) vote histograms (points without votes are ignored)."""
        from sklearn.cluster import KMeans, MiniBatchKMeans
        from sklearn.utils import check_random_state

        self._check_params()
        rs = check_random_state(self.random_state)
        x, voted = _features(hist)
        x = x[voted]
        if len(x) > self.max_sample:
            x = x[np.sort(rs.choice(len(x), size=int(self.max_sample), replace=False))]
        # Vote histograms are very discrete (few views, small counts): many points share one
        # normalised histogram. Weighted k-means on the distinct rows is the same problem, smaller.
        rows, weight = (np.unique(x, axis=0, return_counts=True) if len(x) else (x, np.zeros(0, np.int64)))
        if len(rows) < self.n_clusters:
            raise InputError("histograms", f"only {len(rows)} distinct voted histograms for k={self.n_clusters} clusters",
                             "lower --k, or cluster more points (did the transfer see these points?)")
        seed = int(rs.randint(0, 2 ** 31 - 1))
        if len(rows) <= EXACT_LIMIT:
            km = KMeans(self.n_clusters, n_init=self.n_init, max_iter=max(self.max_iter, 300), random_state=seed)
            self.algorithm_ = "exact"
        else:
            km = MiniBatchKMeans(self.n_clusters, batch_size=self.batch_size, n_init=self.n_init,
                                 max_iter=self.max_iter, random_state=seed)
            self.algorithm_ = "minibatch"
        km.fit(rows, sample_weight=weight.astype(np.float64))
        self.n_distinct_fit_ = int(len(rows))
        order = _canonical_order(km.cluster_centers_)
        self.cluster_centers_ = np.asarray(km.cluster_centers_, dtype=np.float64)[order]
        self.inertia_ = float(km.inertia_)
        self.n_iter_ = int(km.n_iter_)
        self.n_samples_fit_ = int(len(x))
        self.n_features_in_ = NUM_BINS
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "cluster_centers_"):
            raise InputError("HistogramKMeans", "not fitted yet", "call fit() first, or build it with from_dict()")

    def predict(self, hist: np.ndarray, chunk_size: int = 262_144) -> np.ndarray:
        """(n,) uint16 cluster id per point; :data:`NO_CLUSTER` where the histogram is empty."""
        self._check_fitted()
        x, voted = _features(hist)
        ids = np.full(len(x), NO_CLUSTER, dtype=np.uint16)
        if voted.any():
            ids[voted] = nearest_center(x[voted], self.cluster_centers_, chunk_size)
        return ids

    def fit_predict(self, hist: np.ndarray, y=None) -> np.ndarray:
        return self.fit(hist).predict(hist)

    # -- plain-data form (JSON next to the outputs, arguments of worker tasks) -----------------
    def to_dict(self) -> dict:
        self._check_fitted()
        return {"n_clusters": int(self.n_clusters), "algorithm": self.algorithm_,
                "inertia": self.inertia_, "n_iter": self.n_iter_, "n_samples_fit": self.n_samples_fit_,
                "random_state": self.random_state if isinstance(self.random_state, (int, type(None))) else None,
                "bins": list(CITYSCAPES.names), "centers": self.cluster_centers_.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> "HistogramKMeans":
        centers = np.asarray(data["centers"], dtype=np.float64)
        if centers.ndim != 2 or centers.shape[1] != NUM_BINS:
            raise InputError("cluster model", f"centres have shape {centers.shape}, need (k, {NUM_BINS})",
                             "use a model written by lt-cluster")
        km = cls(n_clusters=len(centers), random_state=data.get("random_state"))
        km.cluster_centers_ = centers
        km.algorithm_ = data.get("algorithm", "exact")
        km.inertia_ = float(data.get("inertia", float("nan")))
        km.n_iter_ = int(data.get("n_iter", 0))
        km.n_samples_fit_ = int(data.get("n_samples_fit", 0))
        km.n_features_in_ = NUM_BINS
        return km


# -- per-strip work (pure functions of paths and plain data, mappable on Dask) ------------------

def sample_voted_histograms(path: str, rate: float, seed: int, chunk_size: int = 1_000_000) -> np.ndarray:
    """A Bernoulli(``rate``) sample of the voted histograms of one strip, (m, 20) uint16."""
    from .io.las import LasSource

    rng = np.random.default_rng(seed)
    parts = []
    for chunk in LasSource(path).chunks(chunk_size):
        hist = chunk.histogram()
        voted = hist.sum(axis=1, dtype=np.int64) > 0
        pick = voted & (rng.random(len(hist)) < rate)
        parts.append(hist[pick])
    return np.concatenate(parts) if parts else np.zeros((0, NUM_BINS), np.uint16)


def cluster_strip(paths: tuple[str, str], model: dict, overwrite: bool = False,
                  chunk_size: int = 1_000_000, creation_date=None) -> dict:
    """Assign every point of one strip to a cluster and write the strip with a ``cluster`` field.

    ``paths`` is (input, output); ``model`` is :meth:`HistogramKMeans.to_dict`. Returns small sums
    per cluster (the last row is :data:`NO_CLUSTER`): point counts, summed normalised histograms,
    and — when the strip has ``gt_label`` — how many points' majority label disagrees with it.
    """
    from .histogram import majority_label
    from .io.las import LasSource, LasWriter

    src, dst = paths
    km = HistogramKMeans.from_dict(model)
    k = km.n_clusters
    counts = np.zeros(k + 1, dtype=np.int64)
    sums = np.zeros((k + 1, NUM_BINS), dtype=np.float64)
    gt_known = np.zeros(k + 1, dtype=np.int64)
    gt_wrong = np.zeros(k + 1, dtype=np.int64)
    has_gt = False
    source = LasSource(src)
    with LasWriter(dst, overwrite=overwrite, crs=source.crs, creation_date=creation_date,
                   classification_from="label" if "label" in source.extra_names else None) as writer:
        for chunk in source.chunks(chunk_size):
            hist = chunk.histogram()
            ids = km.predict(hist)
            row = np.where(ids == NO_CLUSTER, k, ids).astype(np.intp)
            counts += np.bincount(row, minlength=k + 1)
            norm = normalize(hist)
            for b in range(NUM_BINS):
                sums[:, b] += np.bincount(row, weights=norm[:, b], minlength=k + 1)
            if "gt_label" in chunk:
                has_gt = True
                gt = chunk["gt_label"]
                known = (gt != 255) & (ids != NO_CLUSTER)   # no votes: no label to be wrong
                wrong = known & (majority_label(hist) != gt)
                gt_known += np.bincount(row, weights=known, minlength=k + 1).astype(np.int64)
                gt_wrong += np.bincount(row, weights=wrong, minlength=k + 1).astype(np.int64)
            writer.write(chunk.with_fields(cluster=ids))
    out = {"input": str(src), "output": str(dst), "points": int(counts.sum()),
           "counts": counts.tolist(), "hist_sums": sums.tolist()}
    if has_gt:
        out["gt_known"] = gt_known.tolist()
        out["gt_wrong"] = gt_wrong.tolist()
    return out


@dataclass(frozen=True)
class ClusterSummary:
    """What one cluster holds: its size and mean normalised histogram."""

    cluster: int
    points: int
    share: float
    mean_histogram: tuple
    dominant: str
    mixes: tuple            # (class, share) pairs with share >= the mixing threshold, largest first
    wrong_share: float | None = None   # share of points whose majority label disagrees with gt_label


def summarize(strip_results: list[dict], mix_threshold: float = 0.1) -> list[ClusterSummary]:
    """Combine :func:`cluster_strip` results into one :class:`ClusterSummary` per cluster (incl. none)."""
    if not strip_results:
        return []
    counts = np.sum([r["counts"] for r in strip_results], axis=0)
    sums = np.sum([r["hist_sums"] for r in strip_results], axis=0)
    with_gt = [r for r in strip_results if "gt_known" in r]
    known = np.sum([r["gt_known"] for r in with_gt], axis=0) if with_gt else None
    wrong = np.sum([r["gt_wrong"] for r in with_gt], axis=0) if with_gt else None
    total = max(int(counts.sum()), 1)
    k = len(counts) - 1
    out = []
    for c in range(k + 1):
        n = int(counts[c])
        if c == k and n == 0:
            continue
        mean = sums[c] / n if n else np.zeros(NUM_BINS)
        order = np.argsort(-mean, kind="stable")
        mixes = tuple((CITYSCAPES.names[b], round(float(mean[b]), 4)) for b in order if mean[b] >= mix_threshold)
        dominant = CITYSCAPES.names[int(order[0])] if n and c != k else "none"
        ws = None
        if known is not None and known[c] > 0:
            ws = round(float(wrong[c]) / float(known[c]), 4)
        out.append(ClusterSummary(NO_CLUSTER if c == k else c, n, round(n / total, 6),
                                  tuple(round(float(v), 5) for v in mean), dominant, mixes, ws))
    return out


def _clusters_dict(summaries) -> list[dict]:
    return [{"cluster": s.cluster, "points": s.points, "share": s.share, "dominant": s.dominant,
             "mixes": [list(m) for m in s.mixes], "wrong_share": s.wrong_share,
             "mean_histogram": dict(zip(CITYSCAPES.names, s.mean_histogram))}
            for s in summaries]


def report_markdown(summaries: list[ClusterSummary], mixed_min: float = 0.2) -> str:
    """A table of clusters; a cluster whose second class holds >= ``mixed_min`` is marked mixed."""
    has_gt = any(s.wrong_share is not None for s in summaries)
    lines = ["# Histogram clusters", "",
             "Each row is one k-means cluster of normalised label histograms: its size and the classes "
             "its mean histogram mixes (share of votes). *Mixed* clusters (second class "
             f"≥ {mixed_min:.0%}) are where label noise concentrates (paper, fig. 4).", "",
             "| cluster | points | share | dominant | mixes | mixed |" + (" majority ≠ truth |" if has_gt else ""),
             "|---:|---:|---:|---|---|:---:|" + ("---:|" if has_gt else "")]
    for s in summaries:
        name = "none (no votes)" if s.cluster == NO_CLUSTER else str(s.cluster)
        mix = ", ".join(f"{c} {v:.0%}" for c, v in s.mixes) or "—"
        mixed = "yes" if len(s.mixes) > 1 and s.mixes[1][1] >= mixed_min else ""
        row = f"| {name} | {s.points:,} | {s.share:.2%} | {s.dominant} | {mix} | {mixed} |"
        if has_gt:
            row += f" {s.wrong_share:.1%} |" if s.wrong_share is not None else " — |"
        lines.append(row)
    return "\n".join(lines) + "\n"


# -- the stage -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ClusterOptions:
    """The clustering stage's options, the one place their defaults live (lt-cluster's ``--help``,
    the pipeline's ``[cluster]`` table, :func:`run`).

    ``k``: clusters (the paper uses 32); ``sample``: voted histograms sampled to fit
    (MiniBatchKMeans above 50 000 distinct ones); ``seed``: sampling and k-means++; ``n_init``:
    k-means restarts; ``chunk_size``: points per read / write block.
    """

    k: int = 32
    sample: int = 200_000
    seed: int = 0
    n_init: int = 3
    chunk_size: int = 1_000_000


@dataclass(frozen=True)
class ClusterReport:
    """The fitted model and each cluster's summary: :meth:`to_dict` is ``clusters.json``,
    :meth:`markdown` ``clusters.md``; ``outputs`` names the files :func:`run` wrote."""

    model: dict                      # HistogramKMeans.to_dict()
    summaries: tuple                 # ClusterSummary per cluster (the voteless last)
    strips: tuple                    # cluster_strip results
    outputs: dict = field(default_factory=dict, compare=False)

    @property
    def points(self) -> int:
        return int(sum(s.points for s in self.summaries))

    def to_dict(self) -> dict:
        return {"model": self.model, "points": self.points,
                "strips": [{"input": r["input"], "output": r["output"], "points": r["points"]} for r in self.strips],
                "clusters": _clusters_dict(self.summaries)}

    def markdown(self) -> str:
        return report_markdown(list(self.summaries))

    def summary_line(self) -> str:
        """What lt-cluster prints."""
        n = sum(r["points"] for r in self.strips)
        return (f"clustered {n:,} points of {len(self.strips)} strip(s) into {self.model['n_clusters']} clusters "
                f"({self.model['algorithm']} k-means on {self.model['n_samples_fit']:,} histograms); "
                f"summary: {self.outputs.get('markdown')}")


def write_report(report: ClusterReport, out_dir, overwrite: bool = False) -> dict[str, Path]:
    """Write ``clusters.json`` and ``clusters.md`` into ``out_dir`` atomically."""
    from .io.atomic import write_text_atomic

    out_dir = Path(out_dir)
    paths = {"report": out_dir / "clusters.json", "markdown": out_dir / "clusters.md"}
    write_text_atomic(paths["report"], json.dumps(report.to_dict(), indent=2), overwrite)
    write_text_atomic(paths["markdown"], report.markdown(), overwrite)
    return paths


def _sample_task(item, rate: float, chunk_size: int) -> np.ndarray:
    path, seed = item
    return sample_voted_histograms(path, rate, seed, chunk_size)


def run(inputs, out, options: ClusterOptions | None = None, *, executor=None, overwrite: bool = False,
        creation_date=None) -> ClusterReport:
    """k-means on the strips' label histograms: every strip written again with a ``cluster`` field
    (``<out>/<campaign>/<strip>.laz``, mirroring the input layout) plus ``clusters.json`` / ``.md``.

    ``inputs``: LAS/LAZ strips with ``hist_*`` fields or directories of them (a path or a list).
    The model is fitted on a Bernoulli sample of every strip's voted histograms, each strip in
    proportion to its size, seeded by ``options.seed``. ``executor``: a
    :class:`~toolkit.parallel.Executor` (None: in-process); ``creation_date``: the LAS header date
    (None: today). Every output is checked for collisions before anything is written
    (:class:`~toolkit.errors.OutputExistsError` unless ``overwrite``).
    """
    from .io.atomic import check_writable
    from .io.las import LasSource
    from .io.lock import output_lock
    from .io.strips import find_strips, output_path
    from .parallel import Executor

    opt = ClusterOptions() if options is None else options
    if inputs is None or (isinstance(inputs, (list, tuple)) and not inputs):
        raise InputError("--in", "no input given", "pass strips or directories of them (lt-transfer output)")
    inputs = list(inputs) if isinstance(inputs, (list, tuple)) else [inputs]
    strips = find_strips(inputs)
    out_dir = Path(out)
    with output_lock(out_dir, "lt-cluster"):
        jobs = [(str(src), str(output_path(out_dir, rel))) for rel, src in strips]
        for _, dst in jobs:                       # refuse before any work, not half way through
            check_writable(dst, overwrite)
        for name in ("clusters.json", "clusters.md"):
            check_writable(out_dir / name, overwrite)
        # Each strip contributes to the fitting sample in proportion to its size.
        sizes = [LasSource(src).point_count for src, _ in jobs]
        total = max(sum(sizes), 1)
        rate = min(1.0, 1.5 * opt.sample / total)   # a margin: not every point has votes
        seeds = np.random.SeedSequence(opt.seed).generate_state(len(jobs))
        ex = executor or Executor("sync")
        with ex if ex.client is None else contextlib.nullcontext():
            parts = ex.map(_sample_task, list(zip([s for s, _ in jobs], [int(s) for s in seeds])),
                           desc="sampling", unit="strip", rate=rate, chunk_size=opt.chunk_size)
            sample = np.concatenate(parts) if parts else np.zeros((0, 20), np.uint16)
            if len(sample) == 0:
                raise InputError(", ".join(map(str, inputs)), "no point has any label vote",
                                 "run lt-transfer first (or check that images saw the strips)")
            km = HistogramKMeans(opt.k, max_sample=opt.sample, n_init=opt.n_init, random_state=opt.seed)
            km.fit(sample)
            log.info("fitted %d clusters (%s) on %d histograms", opt.k, km.algorithm_, km.n_samples_fit_)
            results = ex.map(cluster_strip, jobs, desc="clustering", unit="strip", model=km.to_dict(),
                             overwrite=overwrite, chunk_size=opt.chunk_size, creation_date=creation_date)
        report = ClusterReport(km.to_dict(), tuple(summarize(results)), tuple(results))
        paths = write_report(report, out_dir, overwrite=overwrite)
    return ClusterReport(report.model, report.summaries, report.strips, paths)
