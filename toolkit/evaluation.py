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
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError
from .histogram import majority_label
from .labels import CITYSCAPES, NUM_BINS, VOID_TRAIN_ID
from .metrics import (NUM_CLASSES, PAPER_BEST_CASE_MIOU, PAPER_ORIGINAL_MIOU, PAPER_TABLE1,  # noqa: F401
                      PAPER_TABLE1_COLUMNS, PAPER_TABLE1_MEAN, Counts, Evaluation, _name, _plt, check_truth,
                      class_ids, count_labels, iou_from_confusion, normalise, plot_iou_bars, sum_counts)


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




# -- figures ----------------------------------------------------------------------------------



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
    md = "# Label quality\n\n" + "\n".join(ev.markdown(k) for k, ev in evaluations.items())
    write_text_atomic(md_path, md, overwrite=True)
    written["json"], written["markdown"] = json_path, md_path
    return written
