"""Label-quality figures as plain numbers: confusion counts that add up, IoU, the evaluation summary.

The vocabulary that both the cleaners (:mod:`toolkit.cleaning`, which score their decisions on
a training split) and the evaluation stage (:mod:`toolkit.evaluation`, which streams strips and
writes reports) speak; it imports nothing but the label table, so any layer may use it. The
conventions (IoU, best case, removed and unlabelled points) are those of
:mod:`toolkit.evaluation`'s docstring.

>>> truth = np.array([0, 0, 1, 1, 13])
>>> pred = np.array([0, 1, 1, 1, 0])
>>> ev = Evaluation.from_counts(count_labels(truth, pred), classes=("road", "sidewalk", "car"))
>>> [round(v, 3) for v in ev.iou.values()]
[0.333, 0.667, 0.0]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .errors import InputError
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




def sum_parts(cls, parts: Iterable[dict | None]):
    """The sum of additive counts given as ``to_dict()`` parts (None parts skipped; None if none):
    what the strips' tasks return, summed on the client. ``cls`` has ``from_dict`` and ``+``."""
    total = None
    for p in parts:
        if p is None:
            continue
        c = cls.from_dict(p)
        total = c if total is None else total + c
    return total


def sum_counts(parts: Iterable[dict | None]) -> Counts | None:
    return sum_parts(Counts, parts)


# -- figures of these numbers (matplotlib, imported when drawn) ---------------------------

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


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
