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
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError
from .evaluation_boxes import MARGIN
from .histogram import majority_label
from .io.textfiles import read_json_or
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
            data = read_json_or(path, {})
            return (data.get("options", {}) or {}) if isinstance(data, dict) else {}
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
