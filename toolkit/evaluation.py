"""Label quality against per-point ground truth: IoU, best case, confusion matrices, distributions.

Everything is accumulated as integer counts (:class:`Counts`) that add up over chunks and strips,
so an evaluation streams over any number of points with memory bounded by a chunk, and per-strip
counts computed on separate workers sum to the same result.

Conventions (the paper's section 4):

* IoU of class c = TP / (TP + FP + FN) over the points whose ground truth is a class (void
  ground truth, trainId 255, is ignored);
* the mean IoU is taken over a configurable class list (default the paper's 14 classes);
* the *best case* counts a point as correct when its histogram has any vote for the true class;
* confusion matrices have the truth in rows and the prediction in columns; normalised per column
  the diagonal is the precision, normalised per row it is the recall;
* points a cleaning removed (``keep == 0``) are excluded from the IoU and reported separately (how
  many, of which true and which original class); points with no class vote at all (label 255) are
  excluded by default as well and reported as *unlabelled* (``unlabelled="wrong"`` counts them as
  misses of their true class instead).

>>> truth = np.array([0, 0, 1, 1, 13])
>>> pred = np.array([0, 1, 1, 1, 0])
>>> ev = Evaluation.from_counts(count_labels(truth, pred), classes=("road", "sidewalk", "car"))
>>> [round(v, 3) for v in ev.iou.values()]
[0.333, 0.667, 0.0]
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .errors import InputError
from .evaluation_boxes import MARGIN
from .histogram import majority_label
from .labels import CITYSCAPES, NUM_BINS, NUM_CLASSES, PAPER_EVAL_CLASSES, VOID_BIN, VOID_TRAIN_ID

# Figures the paper reports for its own (real) data set, for side-by-side comparisons.
PAPER_ORIGINAL_MIOU = 34.91
PAPER_BEST_CASE_MIOU = 57.0
PAPER_TABLE1 = {
    # class: (Original, Entropy, Removed, Flipped, PSPNet) — the paper's Table 1
    "road": (84.3, 93.41, 94.01, 91.96, 98.68), "sidewalk": (24.71, 11.64, 42.25, 55.35, 86.92),
    "building": (85.59, 93.45, 93.08, 91.85, 93.46), "wall": (16.15, 4.89, 31.13, 52.5, 98.68),
    "fence": (4.09, 2.3, 1.32, 23.4, 63.67), "pole": (20.6, 14.65, 31.62, 45.15, 67.67),
    "traffic light": (17.37, 6.22, 32.0, 55.82, 76.12), "traffic sign": (12.8, 14.1, 22.25, 50.53, 80.47),
    "vegetation": (78.23, 87.85, 87.4, 86.51, 93.63), "terrain": (56.99, 57.73, 78.22, 75.34, 72.2),
    "person": (12.51, 10.74, 31.47, 59.56, 69.32), "rider": (7.55, 0.0, 34.18, 75.41, 69.32),
    "car": (37.88, 61.45, 85.25, 76.16, 90.27), "bicycle": (29.91, 34.79, 52.91, 53.48, 63.5),
}
PAPER_TABLE1_MEAN = (34.91, 35.23, 51.22, 63.79, 81.19)
PAPER_TABLE1_COLUMNS = ("Original", "Entropy", "Removed", "Flipped", "PSPNet")


def class_ids(classes: Sequence[str | int] | None) -> np.ndarray:
    """trainIds of a class list given by names or ids (default: the paper's 14 classes)."""
    classes = PAPER_EVAL_CLASSES if classes is None else classes
    out = []
    for c in classes:
        if isinstance(c, (int, np.integer)) or (isinstance(c, str) and c.strip().isdigit()):
            cid = int(c)
            if not 0 <= cid < NUM_CLASSES:
                raise InputError("--classes", f"class id {cid} is not a trainId 0..{NUM_CLASSES - 1}",
                                 "use Cityscapes trainIds or class names")
            out.append(cid)
        else:
            cid = CITYSCAPES.index(str(c))
            if cid >= NUM_CLASSES:
                raise InputError("--classes", "void cannot be evaluated", "leave it out of the class list")
            out.append(cid)
    if not out:
        raise InputError("--classes", "the class list is empty", "name at least one class")
    return np.asarray(out, dtype=np.intp)


def check_truth(truth: np.ndarray, where: str = "gt_label") -> None:
    """Raise if ground-truth ids are not trainIds 0..18 or 255."""
    truth = np.asarray(truth)
    bad = (truth > NUM_CLASSES - 1) & (truth != VOID_TRAIN_ID)
    if truth.dtype.kind == "i":
        bad |= truth < 0
    if bad.any():
        ids = np.unique(truth[bad])[:8].tolist()
        raise InputError(where, f"ground-truth ids {ids} are not Cityscapes trainIds (0..18, 255 = void)",
                         "convert the ground truth to trainIds")


def _bins(labels: np.ndarray) -> np.ndarray:
    """trainIds (0..18, 255) -> 0..19 with 19 standing for 'no label'."""
    labels = np.asarray(labels).astype(np.intp)
    return np.where((labels >= 0) & (labels < NUM_CLASSES), labels, VOID_BIN)


@dataclass
class Counts:
    """Additive integer counts of one evaluation (sum them over chunks and strips with ``+``).

    ``confusion[t, p]``: kept, labelled points of true class t predicted as p.
    ``best_confusion``: the same with the prediction replaced by the truth where the histogram
    has a vote for it. ``removed[t, o]``: points removed by cleaning, by true class t and original
    label o (o = 19: unlabelled). ``unlabelled[t]``: kept points without a class vote.
    ``dataset[b]``: all points by predicted label (b = 19 unlabelled or removed); ``truth[b]``:
    all points by ground truth (b = 19 void).
    """

    confusion: np.ndarray = field(default_factory=lambda: np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64))
    best_confusion: np.ndarray = field(default_factory=lambda: np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64))
    removed: np.ndarray = field(default_factory=lambda: np.zeros((NUM_CLASSES + 1, NUM_BINS), np.int64))
    unlabelled: np.ndarray = field(default_factory=lambda: np.zeros(NUM_CLASSES + 1, np.int64))
    dataset: np.ndarray = field(default_factory=lambda: np.zeros(NUM_BINS, np.int64))
    truth: np.ndarray = field(default_factory=lambda: np.zeros(NUM_BINS, np.int64))
    has_best: bool = False

    def __add__(self, other: "Counts") -> "Counts":
        return Counts(self.confusion + other.confusion, self.best_confusion + other.best_confusion,
                      self.removed + other.removed, self.unlabelled + other.unlabelled,
                      self.dataset + other.dataset, self.truth + other.truth, self.has_best or other.has_best)

    @property
    def points(self) -> int:
        return int(self.truth.sum())

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "Counts":
        return cls(**{k: (np.asarray(v, dtype=np.int64) if k != "has_best" else bool(v)) for k, v in d.items()})


def count_labels(truth: np.ndarray, pred: np.ndarray, hist: np.ndarray | None = None,
                 keep: np.ndarray | None = None, original: np.ndarray | None = None,
                 where: str = "gt_label") -> Counts:
    """Counts for one block of points.

    ``truth``/``pred``/``original`` are trainIds (255 = void / none); ``keep`` is a boolean mask
    (False = removed by cleaning; ``None`` keeps all); ``original`` (default ``pred``) is the label
    before cleaning, used to report which classes were removed; ``hist`` (n, 20) enables the best
    case.
    """
    truth = np.asarray(truth)
    pred = np.asarray(pred)
    n = len(truth)
    if len(pred) != n:
        raise InputError(where, f"{len(pred)} predictions for {n} ground-truth points", "give one label per point")
    check_truth(truth, where)
    t = _bins(truth)
    p = _bins(pred)
    o = p if original is None else _bins(original)
    keep = np.ones(n, bool) if keep is None else np.asarray(keep, bool)
    c = Counts()
    c.truth = np.bincount(t, minlength=NUM_BINS).astype(np.int64)
    c.dataset = np.bincount(np.where(keep, p, VOID_BIN), minlength=NUM_BINS).astype(np.int64)
    gt = t < NUM_CLASSES
    rem = gt & ~keep
    c.removed = np.bincount(t[rem] * NUM_BINS + o[rem], minlength=(NUM_CLASSES + 1) * NUM_BINS
                            ).reshape(NUM_CLASSES + 1, NUM_BINS).astype(np.int64)
    kept = gt & keep
    unl = kept & (p == VOID_BIN)
    c.unlabelled = np.bincount(t[unl], minlength=NUM_CLASSES + 1).astype(np.int64)
    # Unlabelled points stay out of the matrix; Evaluation.from_counts adds them as misses (FN of
    # their true class) when asked to with unlabelled="wrong".
    sel = kept & (p != VOID_BIN)
    tt, pp = t[sel], p[sel]
    c.confusion = _confusion(tt, pp)
    if hist is not None:
        hist = np.asarray(hist)
        if hist.shape != (n, NUM_BINS):
            raise InputError(where, f"histogram of shape {hist.shape}, need ({n}, {NUM_BINS})", "")
        h = hist[sel]
        has_vote = h[np.arange(len(tt)), tt] > 0
        best = np.where(has_vote, tt, pp)
        c.best_confusion = _confusion(tt, best)
        c.has_best = True
    return c


def _confusion(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """19x19 confusion of truth t (0..18) vs prediction p (0..19; 19 = no label, left out here
    because :attr:`Counts.unlabelled` holds those points)."""
    valid = p < NUM_CLASSES
    cm = np.bincount(t[valid] * NUM_CLASSES + p[valid], minlength=NUM_CLASSES * NUM_CLASSES)
    return cm.reshape(NUM_CLASSES, NUM_CLASSES).astype(np.int64)


def iou_from_confusion(cm: np.ndarray, misses: np.ndarray | None = None) -> np.ndarray:
    """Per-class IoU = TP / (TP + FP + FN) (NaN where a class has no truth and no prediction)."""
    cm = np.asarray(cm, dtype=np.float64)
    tp = np.diag(cm)
    fp = cm.sum(axis=0) - tp
    fn = cm.sum(axis=1) - tp
    if misses is not None:
        fn = fn + misses
    denom = tp + fp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, tp / np.where(denom > 0, denom, 1), np.nan)


def normalise(cm: np.ndarray, axis: int) -> np.ndarray:
    """Confusion normalised per column (axis=0: precision on the diagonal) or per row (axis=1: recall)."""
    cm = np.asarray(cm, dtype=np.float64)
    s = cm.sum(axis=axis, keepdims=True)
    return np.divide(cm, s, out=np.zeros_like(cm), where=s > 0)


@dataclass(frozen=True)
class Evaluation:
    """The figures of one evaluation, derived from :class:`Counts` (see module docstring)."""

    classes: tuple[str, ...]
    class_ids: tuple[int, ...]
    iou: dict
    mean_iou: float
    best_iou: dict | None
    best_mean_iou: float | None
    precision: dict
    recall: dict
    confusion: np.ndarray
    points: int
    evaluated: int
    removed: int
    removed_share: float
    removed_by_truth: dict
    removed_by_original: dict
    unlabelled: int
    counts: Counts

    @classmethod
    def from_counts(cls, counts: Counts, classes: Sequence[str | int] | None = None,
                    unlabelled: str = "exclude") -> "Evaluation":
        if unlabelled not in ("exclude", "wrong"):
            raise InputError("--unlabelled", f"unknown policy {unlabelled!r}", "use 'exclude' or 'wrong'")
        ids = class_ids(classes)
        names = tuple(CITYSCAPES.names[i] for i in ids)
        misses = counts.unlabelled[:NUM_CLASSES] if unlabelled == "wrong" else None
        iou_all = iou_from_confusion(counts.confusion, misses)
        # A class with ground truth whose every point was removed scores 0, not "absent": a
        # cleaner must not raise the mean by deleting a hard class (the paper's rider: 0.0).
        iou_all = np.where(np.isnan(iou_all) & (counts.truth[:NUM_CLASSES] > 0), 0.0, iou_all)
        prec = np.diag(normalise(counts.confusion, 0))
        rec_cm = counts.confusion.astype(np.float64)
        row = rec_cm.sum(axis=1) + (misses if misses is not None else 0)
        recall = np.divide(np.diag(rec_cm), row, out=np.full(NUM_CLASSES, np.nan), where=row > 0)
        iou = {n: _f(iou_all[i]) for n, i in zip(names, ids)}
        best = best_mean = None
        if counts.has_best:
            b = iou_from_confusion(counts.best_confusion, misses)
            best = {n: _f(b[i]) for n, i in zip(names, ids)}
            best_mean = _nanmean([b[i] for i in ids])
        gt_points = int(counts.truth[:NUM_CLASSES].sum())
        removed = int(counts.removed.sum())
        return cls(
            classes=names, class_ids=tuple(int(i) for i in ids), iou=iou,
            mean_iou=_nanmean([iou_all[i] for i in ids]), best_iou=best, best_mean_iou=best_mean,
            precision={n: _f(prec[i]) for n, i in zip(names, ids)},
            recall={n: _f(recall[i]) for n, i in zip(names, ids)},
            confusion=counts.confusion, points=counts.points, evaluated=int(counts.confusion.sum()),
            removed=removed, removed_share=removed / gt_points if gt_points else 0.0,
            removed_by_truth={CITYSCAPES.names[i]: int(v) for i, v in enumerate(counts.removed[:NUM_CLASSES].sum(1)) if v},
            removed_by_original={_name(i): int(v) for i, v in enumerate(counts.removed.sum(0)) if v},
            unlabelled=int(counts.unlabelled.sum()), counts=counts)

    def to_dict(self) -> dict:
        names = list(CITYSCAPES.names[:NUM_CLASSES])
        c = self.counts
        return {
            "classes": list(self.classes), "iou": self.iou, "mean_iou": self.mean_iou,
            "best_iou": self.best_iou, "best_mean_iou": self.best_mean_iou,
            "precision": self.precision, "recall": self.recall,
            "points": self.points, "evaluated": self.evaluated, "removed": self.removed,
            "removed_share": self.removed_share, "removed_by_truth": self.removed_by_truth,
            "removed_by_original_label": self.removed_by_original, "unlabelled": self.unlabelled,
            "confusion": {"rows_truth_cols_pred": names, "counts": self.confusion.tolist(),
                          "per_column": np.round(normalise(self.confusion, 0), 6).tolist(),
                          "per_row": np.round(normalise(self.confusion, 1), 6).tolist()},
            "dataset_distribution": _dist(c.dataset), "truth_distribution": _dist(c.truth),
            "counts": c.to_dict(),
        }

    def markdown(self, title: str = "Evaluation") -> str:
        lines = [f"## {title}", "",
                 f"{self.points:,} points; {self.evaluated:,} evaluated; {self.removed:,} removed "
                 f"({100 * self.removed_share:.2f} % of the points with ground truth); "
                 f"{self.unlabelled:,} without a class vote.", "",
                 "| class | IoU % | best-case IoU % | precision % | recall % | truth points | removed |",
                 "|---|---:|---:|---:|---:|---:|---:|"]
        for n, cid in zip(self.classes, self.class_ids):
            b = self.best_iou[n] if self.best_iou else None
            lines.append(f"| {n} | {_pct(self.iou[n])} | {_pct(b)} | {_pct(self.precision[n])} | "
                         f"{_pct(self.recall[n])} | {int(self.counts.truth[cid]):,} | "
                         f"{int(self.counts.removed[cid].sum()):,} |")
        lines.append(f"| **mean** | **{_pct(self.mean_iou)}** | **{_pct(self.best_mean_iou)}** | | | | |")
        if self.removed_by_original:
            lines += ["", "Removed points by original label: " +
                      ", ".join(f"{k} {v:,}" for k, v in sorted(self.removed_by_original.items(), key=lambda kv: -kv[1]))]
        return "\n".join(lines) + "\n"


def _name(b: int) -> str:
    return CITYSCAPES.names[b] if b < NUM_CLASSES else "unlabelled"


def _dist(v: np.ndarray) -> dict:
    total = v.sum()
    return {_name(i): float(x / total) if total else 0.0 for i, x in enumerate(v)}


def _f(x) -> float | None:
    return None if not np.isfinite(x) else float(x)


def _nanmean(values) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")


def _pct(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.2f}"


# -- streaming over strips -------------------------------------------------------------------

def _truth_source(path: Path, truth_path: Path | None):
    from .io.las import LasSource
    src = LasSource(path)
    if truth_path is None:
        if "gt_label" not in src.extra_names:
            raise InputError(path, "no gt_label field", "pass --truth with strips that carry gt_label, "
                             "or evaluate a dataset that has ground truth")
        return src, None
    tsrc = LasSource(truth_path)
    if "gt_label" not in tsrc.extra_names:
        raise InputError(truth_path, "ground-truth file has no gt_label field", "point --truth at strips with gt_label")
    if tsrc.point_count != src.point_count:
        raise InputError(truth_path, f"ground truth has {tsrc.point_count} points but {path} has {src.point_count}: "
                         "it does not match the points", "pass the ground truth of these very strips")
    return src, tsrc


def evaluate_strip(path: str, truth_path: str | None = None, chunk_size: int = 1_000_000) -> dict:
    """Counts of one strip (a pure function over one unit: map it over strips and sum).

    Returns ``{"original": Counts-dict, "cleaned": Counts-dict or None, "points": n}``. The
    original label is the histogram's majority (or the ``label`` field without a histogram); the
    cleaned one is ``clean_label`` with ``keep`` when the strip has them.
    """
    path = Path(path)
    src, tsrc = _truth_source(path, Path(truth_path) if truth_path else None)
    names = set(src.extra_names)
    hist_names = CITYSCAPES.field_names
    has_hist = all(n in names for n in hist_names)
    if not has_hist and "label" not in names:
        raise InputError(path, "no label histogram and no label field", "run lt-transfer first")
    cleaned = "clean_label" in names
    orig = Counts()
    clean = Counts() if cleaned else None
    tchunks = tsrc.chunks(chunk_size) if tsrc is not None else None
    for pc in src.chunks(chunk_size):
        if tchunks is not None:
            tpc = next(tchunks)
            if len(tpc) != len(pc) or not (np.allclose(tpc["x"], pc["x"], atol=2e-3)
                                           and np.allclose(tpc["y"], pc["y"], atol=2e-3)
                                           and np.allclose(tpc["z"], pc["z"], atol=2e-3)):
                raise InputError(truth_path, f"ground-truth points differ in position from {path}: "
                                 "it does not match the points", "pass the ground truth of these very strips")
            truth = tpc["gt_label"]
        else:
            truth = pc["gt_label"]
        where = f"{truth_path or path}: gt_label"
        hist = pc.histogram() if has_hist else None
        label = majority_label(hist) if has_hist else pc["label"]
        orig += count_labels(truth, label, hist=hist, where=where)
        if cleaned:
            keep = pc["keep"].astype(bool) if "keep" in pc else pc["clean_label"] != VOID_TRAIN_ID
            clean += count_labels(truth, pc["clean_label"], hist=hist, keep=keep, original=label,
                                  where=where)
    return {"original": orig.to_dict(), "cleaned": clean.to_dict() if clean is not None else None,
            "points": src.point_count}


def sum_counts(parts: Iterable[dict | None]) -> Counts | None:
    total = None
    for p in parts:
        if p is None:
            continue
        c = Counts.from_dict(p)
        total = c if total is None else total + c
    return total


# -- figures ----------------------------------------------------------------------------------

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_confusion(cm: np.ndarray, class_ids_: Sequence[int], path, axis: int, title: str = "") -> Path:
    """A confusion matrix over ``class_ids_``, normalised per column (axis=0) or row (axis=1), as PNG."""
    plt = _plt()
    ids = list(class_ids_)
    sub = np.asarray(cm)[np.ix_(ids, ids)]
    norm = normalise(sub, axis)
    names = [CITYSCAPES.names[i] for i in ids]
    fig, ax = plt.subplots(figsize=(0.55 * len(ids) + 2.5, 0.55 * len(ids) + 2))
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    for (r, c), v in np.ndenumerate(norm):
        if v >= 0.005:
            ax.text(c, r, f"{100 * v:.0f}", ha="center", va="center", fontsize=7,
                    color="white" if v > 0.6 else "black")
    ax.set_xticks(range(len(ids)), names, rotation=90)
    ax.set_yticks(range(len(ids)), names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("truth")
    ax.set_title(title or ("normalised per column (precision)" if axis == 0 else "normalised per row (recall)"))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_iou_bars(series: dict[str, dict], path, title: str = "IoU per class") -> Path:
    """Grouped bars: one group per class, one bar per method (``{method: {class: iou}}``)."""
    plt = _plt()
    methods = list(series)
    classes = list(next(iter(series.values())))
    width = 0.8 / max(1, len(methods))
    # At most 12 inches wide (1320 px): a report shows it at about its own size, so the legend
    # and the labels stay legible instead of being scaled down by half.
    fig, ax = plt.subplots(figsize=(min(12, max(8, 0.7 * len(classes) * max(1, len(methods)) / 2)), 4.6))
    x = np.arange(len(classes))
    for k, m in enumerate(methods):
        vals = [100 * (series[m].get(c) or 0.0) for c in classes]
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, vals, width, label=m)
    ax.set_xticks(x, classes, rotation=60, ha="right", fontsize=10)
    ax.set_ylabel("IoU %")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ncol = min(5, max(1, len(methods)))
    ax.set_title(title, fontsize=12, pad=14 + 17 * -(-len(methods) // ncol))
    ax.legend(fontsize=10, ncol=ncol, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_distributions(counts: Counts, path) -> Path:
    """Class distribution of the data set (majority labels) and of the ground truth (figure 7)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    names = [_name(i) for i in range(NUM_BINS)]
    colors = CITYSCAPES.colors / 255.0
    for ax, v, title in ((axes[0], counts.dataset, "data set (label)"), (axes[1], counts.truth, "ground truth")):
        share = v / v.sum() if v.sum() else v.astype(float)
        ax.bar(range(NUM_BINS), 100 * share, color=colors)
        ax.set_xticks(range(NUM_BINS), names, rotation=90)
        ax.set_yscale("log")
        ax.set_title(title)
    axes[0].set_ylabel("share of points %")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_report(out_dir, evaluations: dict[str, Evaluation], overwrite: bool = False,
                 figures: bool = True) -> dict[str, Path]:
    """``evaluation.json``, ``evaluation.md`` and PNG figures for one or more evaluations."""
    from .io.atomic import check_writable, write_text_atomic
    out_dir = Path(out_dir)
    json_path, md_path = out_dir / "evaluation.json", out_dir / "evaluation.md"
    for p in (json_path, md_path):
        check_writable(p, overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    if figures:
        for key, ev in evaluations.items():
            for axis, tag in ((0, "precision"), (1, "recall")):
                p = out_dir / f"confusion_{key}_{tag}.png"
                plot_confusion(ev.confusion, ev.class_ids, p, axis, f"{key}: normalised per "
                               + ("column (precision)" if axis == 0 else "row (recall)"))
                written[p.stem] = p
            p = out_dir / f"distribution_{key}.png"
            plot_distributions(ev.counts, p)
            written[p.stem] = p
        series = {k: ev.iou for k, ev in evaluations.items()}
        first = next(iter(evaluations.values()))
        if first.best_iou is not None:
            series = {**series, "best case": first.best_iou}
        p = out_dir / "iou.png"
        plot_iou_bars(series, p)
        written["iou"] = p
    write_text_atomic(json_path, json.dumps({k: ev.to_dict() for k, ev in evaluations.items()}, indent=1),
                      overwrite=True)
    write_text_atomic(md_path, report_markdown(evaluations), overwrite=True)
    written["json"], written["markdown"] = json_path, md_path
    return written


# -- the stage: lt-evaluate as one library call --------------------------------------------------

@dataclass(frozen=True)
class EvaluateOptions:
    """Options of :func:`run` (``lt-evaluate``, the pipeline's ``[evaluate]`` tables).

    classes: classes of the mean IoU, names or trainIds (None: the paper's 14; with boxes: car,
        person and every class the boxes give).
    unlabelled: points without any class vote: ``exclude`` (left out, reported) or ``wrong``
        (counted as misses of their true class).
    figures: also the PNG figures (confusion matrices, distributions, IoU bars).
    chunk_size: points per read block.
    margin: [m] with boxes: the shell around every box that is ignored.
    min_depth, max_range, time_window: with boxes: the in-image points nearer / farther than these
        metres, or exposed more than this many seconds away, are not scored (None: the transfer's,
        from ``<in>/transfer.json``, else 0.5 m, 80 m and 10 s; a time window of 0: all images).
    """

    classes: tuple[str | int, ...] | None = None
    unlabelled: str = "exclude"
    figures: bool = True
    chunk_size: int = 1_000_000
    margin: float = MARGIN
    min_depth: float | None = None
    max_range: float | None = None
    time_window: float | None = None


@dataclass(frozen=True)
class EvaluateReport:
    """What :func:`run` found and wrote.

    ``kind`` is ``points`` (per-point ground truth: ``results`` maps "original" / "cleaned" to an
    :class:`Evaluation`) or ``boxes`` (the scorecard: :class:`~toolkit.evaluation_boxes.BoxScore`
    per key, ``per_strip`` and ``meta`` as in ``scorecard.json``). ``to_dict()`` is the JSON file's
    content, ``markdown()`` the Markdown file's; ``files`` the paths written.
    """

    kind: str
    results: dict
    files: dict
    per_strip: dict | None = None
    meta: dict | None = None

    def to_dict(self) -> dict:
        if self.kind == "boxes":
            from .evaluation_boxes import scorecard_dict
            return scorecard_dict(self.results, self.per_strip, self.meta)
        return {k: ev.to_dict() for k, ev in self.results.items()}

    def markdown(self) -> str:
        if self.kind == "boxes":
            from .evaluation_boxes import scorecard_markdown
            return scorecard_markdown(self.results, self.per_strip, self.meta)
        return report_markdown(self.results)

    @property
    def original(self):
        return self.results["original"]

    def summary_lines(self) -> list[str]:
        """The lines ``lt-evaluate`` prints: one per evaluation, then where the report is."""
        lines = []
        for key, r in self.results.items():
            if self.kind == "boxes":
                figs = ", ".join(f"{n} IoU {_pct1(f['iou'])} % (precision {_pct1(f['precision'])} %, recall "
                                 f"{_pct1(f['recall'])} %)" for n, f in r.classes.items() if f["truth_points"])
                lines.append(f"{key}: coverage {_pct1(r.coverage)} % of {r.in_view:,} in-image points; "
                             f"{figs or 'no box points'}")
            else:
                best = (f", best case {100 * r.best_mean_iou:.2f} %"
                        if r.best_mean_iou is not None and key == "original" else "")
                lines.append(f"{key}: mean IoU {100 * r.mean_iou:.2f} % over {len(r.classes)} classes{best}; "
                             f"{r.evaluated:,} points evaluated, {r.removed:,} removed "
                             f"({100 * r.removed_share:.2f} %)")
        lines.append(f"report: {self.files['markdown']}")
        return lines


def _pct1(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def report_markdown(evaluations: dict[str, Evaluation]) -> str:
    """``evaluation.md``: every evaluation's table under one heading."""
    return "# Label quality\n\n" + "\n".join(ev.markdown(k) for k, ev in evaluations.items())


def _as_list(inputs) -> list:
    return [inputs] if isinstance(inputs, (str, Path)) else list(inputs)


def run(inputs, out, options: EvaluateOptions | None = None, *, truth=None, dataset=None, boxes=None,
        executor=None, overwrite: bool = False, creation_date=None) -> EvaluateReport:
    """Evaluate the labels of the strips ``inputs`` (files or directories laid out
    ``<dir>/<campaign>/<strip>.laz``) and write the report into ``out``.

    Per-point ground truth: the strips' ``gt_label``, or the strips of ``truth`` (a directory laid
    out like the input, or one strip) — ``evaluation.json`` / ``.md`` and figures. With ``boxes``
    (``True``: the campaigns' ``boxes`` key of ``dataset``; a path: that ``lt-boxes-1`` file) the
    scorecard against 3-D boxes instead — ``scorecard.json`` / ``.md``; it needs ``dataset``, the
    dataset the strips were transferred from (a path or an opened Dataset).
    ``executor``: a :class:`toolkit.parallel.Executor` (None: in-process). ``creation_date`` is
    accepted for the stage signature; evaluation writes no LAS file.
    """
    from .io.atomic import check_writable
    from .io.lock import output_lock
    from .io.strips import find_strips
    from .parallel import Executor

    options = EvaluateOptions() if options is None else options
    inputs, out = _as_list(inputs), Path(out)
    if boxes is not None and boxes is not False:
        plan = _boxes_plan(inputs, options, dataset, boxes)
        names = ("scorecard.json", "scorecard.md")
    else:
        if options.unlabelled not in ("exclude", "wrong"):
            raise InputError("--unlabelled", f"unknown policy {options.unlabelled!r}", "use 'exclude' or 'wrong'")
        class_ids(options.classes)
        items = []
        truth = None if truth is None else Path(truth)
        for item in inputs:
            for rel, path in find_strips(item):
                t = None
                if truth is not None:
                    t = truth / rel if truth.is_dir() else truth
                    if not t.is_file():
                        raise InputError(t, "no ground-truth strip for " + str(path),
                                         "lay --truth out like --in (<dir>/<campaign>/<strip>.laz)")
                    t = str(t)
                items.append((str(path), t))
        names = ("evaluation.json", "evaluation.md")
    for name in names:
        check_writable(out / name, overwrite)
    ex = Executor("sync") if executor is None else executor
    with output_lock(out, "lt-evaluate"):
        if boxes is not None and boxes is not False:
            return _run_boxes(plan, out, options, ex, overwrite)
        parts = ex.map(_evaluate_item, items, desc="evaluating", unit="strip", chunk_size=options.chunk_size)
        evaluations = {"original": Evaluation.from_counts(sum_counts(p["original"] for p in parts),
                                                          options.classes, options.unlabelled)}
        cleaned = sum_counts(p["cleaned"] for p in parts)
        if cleaned is not None:
            evaluations["cleaned"] = Evaluation.from_counts(cleaned, options.classes, options.unlabelled)
        written = write_report(out, evaluations, overwrite=overwrite, figures=options.figures)
        return EvaluateReport("points", evaluations, written)


def _evaluate_item(item, chunk_size):
    return evaluate_strip(item[0], item[1], chunk_size)


def _score_item(item, **kw):
    from .evaluation_boxes import score_strip
    return score_strip(*item, **kw)


def transfer_options(inputs) -> dict:
    """The options of the transfer that wrote ``inputs`` (its ``transfer.json``), or {}."""
    for item in _as_list(inputs):
        path = Path(item) / "transfer.json"
        if path.is_file():
            try:
                return json.loads(path.read_text(encoding="utf-8")).get("options", {}) or {}
            except (OSError, ValueError):
                return {}
    return {}


def _boxes_plan(inputs, options: EvaluateOptions, dataset, boxes) -> dict:
    """Everything the scorecard needs, checked before anything is written."""
    from .dataset import Dataset, open_dataset
    from .evaluation_boxes import boxes_for_campaign, has_boxes, read_boxes
    from .io.strips import find_strips
    from .transfer.strip import strip_output_path

    if dataset is None:
        raise InputError("--boxes", "needs --dataset (the cameras and images the points were transferred from)",
                         "add --dataset DIR")
    if not options.margin >= 0:
        raise InputError("--margin", f"must be >= 0, got {options.margin}", "give metres")
    ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
    box_file = None if boxes is True or boxes == "" else boxes
    box_list = read_boxes(box_file) if box_file else None
    if box_list is None and not has_boxes(ds):
        raise InputError(ds.path, "no campaign has a boxes key", "import the dataset with lt-import (it carries "
                         "KITTI / nuScenes boxes) or pass --boxes FILE")
    topts = transfer_options(inputs)
    min_depth = options.min_depth if options.min_depth is not None else float(topts.get("min_depth", 0.5))
    max_range = options.max_range if options.max_range is not None else float(topts.get("max_range", 80.0))
    window = options.time_window if options.time_window is not None else topts.get("time_window", 10.0)
    window = float(window) if window else None
    # lt-transfer writes <out>/<campaign>/<strip stem>.laz: match the inputs to the dataset's strips so.
    available = {p.resolve() for item in inputs for _, p in find_strips(item)}
    items, names = [], []
    for c in ds.campaigns:
        by_strip = boxes_for_campaign(ds, c, box_list, ds.root)
        for j, strip in enumerate(c.strips):
            for item in inputs:
                path = strip_output_path(item, c, strip) if Path(item).is_dir() else Path(item)
                if path.resolve() in available and path.parent.name == c.name and path.stem == strip.stem:
                    items.append((str(path), str(ds.path), c.index, j, [b.to_dict() for b in by_strip[j]]))
                    names.append(f"{c.name}/{strip.stem}")
                    break
    if not items:
        raise InputError(", ".join(str(i) for i in inputs), f"holds none of the strips of {ds.path}",
                         "point --in at the lt-transfer output of --dataset (<in>/<campaign>/<strip>.laz)")
    if not any(it[4] for it in items):
        raise InputError(box_file or ds.path, "no box names a strip of --in",
                         "a box's strip must be the strip path as the campaign lists it")
    meta = {"dataset": str(ds.path), "boxes": str(box_file) if box_file else "the campaigns' boxes key",
            "in": ", ".join(str(i) for i in inputs), "margin_m": options.margin, "min_depth_m": min_depth,
            "max_range_m": max_range, "time_window_s": window, "unlabelled": options.unlabelled}
    if topts:
        meta["transfer"] = ", ".join(f"{k}={topts[k]}" for k in ("occlusion", "tracer", "voxel_size", "far_level",
                                                                   "near", "margin", "margin_rel", "camera_margin")
                                     if k in topts)
    return {"items": items, "names": names, "meta": meta, "min_depth": min_depth, "max_range": max_range,
            "window": window}


def _run_boxes(plan: dict, out: Path, options: EvaluateOptions, ex, overwrite: bool) -> EvaluateReport:
    from .evaluation_boxes import BoxCounts, BoxScore, sum_box_counts, write_scorecard

    parts = ex.map(_score_item, plan["items"], desc="scoring", unit="strip", margin=options.margin,
                   min_depth=plan["min_depth"], max_range=plan["max_range"], time_window=plan["window"],
                   chunk_size=options.chunk_size)
    scores = {"original": BoxScore.from_counts(sum_box_counts(p["original"] for p in parts), options.classes,
                                               options.unlabelled)}
    cleaned = sum_box_counts(p["cleaned"] for p in parts)
    if cleaned is not None:
        scores["cleaned"] = BoxScore.from_counts(cleaned, options.classes, options.unlabelled)
    per_strip = {n: BoxScore.from_counts(BoxCounts.from_dict(p["original"]), options.classes, options.unlabelled)
                 for n, p in zip(plan["names"], parts)}
    written = write_scorecard(out, scores, per_strip, plan["meta"], overwrite=overwrite)
    return EvaluateReport("boxes", scores, written, per_strip, plan["meta"])
