"""lt-evaluate: label quality of strips against per-point ground truth.

    lt-evaluate --in transfer_out/ --out eval/                    # strips carry gt_label
    lt-evaluate --in cleaned/ --truth sim_strips/ --out eval/     # ground truth in other strips
    lt-evaluate --in occ/ --out eval/ --calibration               # our start next to the paper's
    lt-evaluate --in transfer_out/ --dataset real/ --boxes --out score/   # 3-D boxes as partial truth
    lt-evaluate --in transfer_out/ --dataset real/ --boxes boxes.json --out score/

Per-class IoU = TP / (TP + FP + FN), the mean over ``--classes`` (default: the paper's 14), the
best case (a vote for the true class anywhere in the histogram), confusion matrices normalised
per column (precision) and per row (recall), class distributions; cleaned strips (clean_label,
keep) are evaluated next to their original labels, with the removed points reported. Writes
``evaluation.json``, ``evaluation.md`` and PNG figures into ``--out``. Streams strip by strip.

``--boxes`` scores against 3-D boxes instead (real data without per-point truth; see
toolkit.evaluation_boxes): per box class IoU, precision and recall of the points inside boxes
against the in-image points in range that lie in no box (ignore boxes, DontCare regions and a
``--margin`` shell ignored), and the coverage (share of in-image points in range with a vote)
next to them, per class and distance band; ``scorecard.json`` / ``scorecard.md``. The boxes come
from the campaigns' ``boxes`` key of ``--dataset`` (lt-import writes it) or from ``--boxes FILE``.
"""

from __future__ import annotations

import json
from pathlib import Path

from toolkit.errors import InputError
from toolkit.evaluation import Evaluation, evaluate_strip, sum_counts, write_report
from toolkit.evaluation_boxes import (MARGIN, BoxCounts, BoxScore, boxes_for_campaign, has_boxes, read_boxes,
                                      score_strip, sum_box_counts, write_scorecard)
from toolkit.io.strips import find_strips
from toolkit.parallel import executor_from_args

from ._options import add_execution_options, make_parser, run_tool


def build_parser():
    p = make_parser("lt-evaluate", "Evaluate strips' labels against per-point ground truth (IoU, best case, "
                                   "confusion matrices, distributions).")
    p.add_argument("--in", dest="inputs", type=Path, nargs="+", required=True,
                   help="strips or directories of strips (<dir>/<campaign>/<strip>.laz) with hist_* or label")
    p.add_argument("--truth", type=Path, default=None,
                   help="directory of strips with gt_label laid out like --in (default: gt_label of --in)")
    p.add_argument("--out", type=Path, required=True, help="report directory")
    p.add_argument("--classes", nargs="+", default=None,
                   help="classes of the mean IoU, names (use _ for spaces) or trainIds (default: the paper's 14)")
    p.add_argument("--unlabelled", choices=("exclude", "wrong"), default="exclude",
                   help="points without any class vote: left out (reported) or counted as misses")
    p.add_argument("--no-figures", action="store_true", help="JSON and Markdown only")
    p.add_argument("--calibration", action="store_true", help="also print our figures next to the paper's")
    p.add_argument("--chunk-size", type=int, default=1_000_000, help="points per chunk")
    g = p.add_argument_group("scorecard against 3-D boxes (--boxes)")
    g.add_argument("--boxes", nargs="?", const="", default=None, metavar="FILE",
                   help="score against 3-D boxes: the campaigns' boxes key of --dataset, or this lt-boxes-1 file")
    g.add_argument("--dataset", type=Path, default=None, help="the dataset --in was transferred from (cameras, images)")
    g.add_argument("--margin", type=float, default=MARGIN, help="[m] shell around every box that is ignored")
    g.add_argument("--min-depth", type=float, default=None,
                   help="[m] in-image points nearer than this are not scored (default: the transfer's, from "
                        "<in>/transfer.json, else 0.5)")
    g.add_argument("--max-range", type=float, default=None, help="[m] likewise the farthest (default: the transfer's, else 80)")
    g.add_argument("--time-window", type=float, default=None,
                   help="[s] a point is a candidate of images within this time (default: the transfer's, else 10; 0: all)")
    add_execution_options(p)
    return p


def main(args) -> int:
    if args.boxes is not None:
        return main_boxes(args)
    strips = []
    for item in args.inputs:
        strips += find_strips(item)
    items = []
    for rel, path in strips:
        truth = None
        if args.truth is not None:
            truth = args.truth / rel if args.truth.is_dir() else args.truth
            if not truth.is_file():
                raise InputError(truth, "no ground-truth strip for " + str(path),
                                 "lay --truth out like --in (<dir>/<campaign>/<strip>.laz)")
            truth = str(truth)
        items.append((str(path), truth))
    with executor_from_args(args) as ex:
        parts = ex.map(_evaluate_item, items, desc="evaluating", unit="strip", chunk_size=args.chunk_size)
    evaluations = {"original": Evaluation.from_counts(sum_counts(p["original"] for p in parts), args.classes,
                                                      args.unlabelled)}
    cleaned = sum_counts(p["cleaned"] for p in parts)
    if cleaned is not None:
        evaluations["cleaned"] = Evaluation.from_counts(cleaned, args.classes, args.unlabelled)
    written = write_report(args.out, evaluations, overwrite=args.overwrite, figures=not args.no_figures)
    for key, ev in evaluations.items():
        best = f", best case {100 * ev.best_mean_iou:.2f} %" if ev.best_mean_iou is not None and key == "original" else ""
        print(f"{key}: mean IoU {100 * ev.mean_iou:.2f} % over {len(ev.classes)} classes{best}; "
              f"{ev.evaluated:,} points evaluated, {ev.removed:,} removed ({100 * ev.removed_share:.2f} %)")
    if args.calibration:
        from toolkit.cleaning.calibration import calibration_report
        print(calibration_report(evaluations["original"]))
    print(f"report: {written['markdown']}")
    return 0


def _transfer_options(inputs) -> dict:
    """The options of the transfer that wrote ``inputs`` (its transfer.json), or {}."""
    for item in inputs:
        path = Path(item) / "transfer.json"
        if path.is_file():
            try:
                return json.loads(path.read_text(encoding="utf-8")).get("options", {}) or {}
            except (OSError, ValueError):
                return {}
    return {}


def main_boxes(args) -> int:
    from toolkit.dataset import open_dataset
    from toolkit.transfer.strip import strip_output_path

    if args.dataset is None:
        raise InputError("--boxes", "needs --dataset (the cameras and images the points were transferred from)",
                         "add --dataset DIR")
    if not args.margin >= 0:
        raise InputError("--margin", f"must be >= 0, got {args.margin}", "give metres")
    ds = open_dataset(args.dataset)
    boxes = read_boxes(args.boxes) if args.boxes else None
    if boxes is None and not has_boxes(ds):
        raise InputError(ds.path, "no campaign has a boxes key", "import the dataset with lt-import (it carries "
                         "KITTI / nuScenes boxes) or pass --boxes FILE")
    topts = _transfer_options(args.inputs)
    min_depth = args.min_depth if args.min_depth is not None else float(topts.get("min_depth", 0.5))
    max_range = args.max_range if args.max_range is not None else float(topts.get("max_range", 80.0))
    window = args.time_window if args.time_window is not None else topts.get("time_window", 10.0)
    window = float(window) if window else None
    # lt-transfer writes <out>/<campaign>/<strip stem>.laz: match the inputs to the dataset's strips so.
    available = {p.resolve() for item in args.inputs for _, p in find_strips(item)}
    items, names = [], []
    for c in ds.campaigns:
        by_strip = boxes_for_campaign(ds, c, boxes, ds.root)
        for j, strip in enumerate(c.strips):
            for item in args.inputs:
                out = strip_output_path(item, c, strip) if Path(item).is_dir() else Path(item)
                if out.resolve() in available and out.parent.name == c.name and out.stem == strip.stem:
                    items.append((str(out), str(ds.path), c.index, j, [b.to_dict() for b in by_strip[j]]))
                    names.append(f"{c.name}/{strip.stem}")
                    break
    if not items:
        raise InputError(", ".join(str(i) for i in args.inputs), f"holds none of the strips of {ds.path}",
                         "point --in at the lt-transfer output of --dataset (<in>/<campaign>/<strip>.laz)")
    if not any(it[4] for it in items):
        raise InputError(args.boxes or ds.path, "no box names a strip of --in",
                         "a box's strip must be the strip path as the campaign lists it")
    with executor_from_args(args) as ex:
        parts = ex.map(_score_item, items, desc="scoring", unit="strip", margin=args.margin, min_depth=min_depth,
                       max_range=max_range, time_window=window, chunk_size=args.chunk_size)
    scores = {"original": BoxScore.from_counts(sum_box_counts(p["original"] for p in parts), args.classes,
                                               args.unlabelled)}
    cleaned = sum_box_counts(p["cleaned"] for p in parts)
    if cleaned is not None:
        scores["cleaned"] = BoxScore.from_counts(cleaned, args.classes, args.unlabelled)
    per_strip = {n: BoxScore.from_counts(BoxCounts.from_dict(p["original"]), args.classes, args.unlabelled)
                 for n, p in zip(names, parts)}
    meta = {"dataset": str(ds.path), "boxes": str(args.boxes) if args.boxes else "the campaigns' boxes key",
            "in": ", ".join(str(i) for i in args.inputs), "margin_m": args.margin, "min_depth_m": min_depth,
            "max_range_m": max_range, "time_window_s": window, "unlabelled": args.unlabelled}
    if topts:
        meta["transfer"] = ", ".join(f"{k}={topts[k]}" for k in ("occlusion", "tracer", "voxel_size", "far_level",
                                                                   "near", "margin", "margin_rel", "camera_margin")
                                     if k in topts)
    written = write_scorecard(args.out, scores, per_strip, meta, overwrite=args.overwrite)
    for key, s in scores.items():
        figs = ", ".join(f"{n} IoU {_pct(f['iou'])} % (precision {_pct(f['precision'])} %, recall "
                         f"{_pct(f['recall'])} %)" for n, f in s.classes.items() if f["truth_points"])
        print(f"{key}: coverage {_pct(s.coverage)} % of {s.in_view:,} in-image points; {figs or 'no box points'}")
    print(f"report: {written['markdown']}")
    return 0


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _score_item(item, **kw):
    return score_strip(*item, **kw)


def _evaluate_item(item, chunk_size):
    return evaluate_strip(item[0], item[1], chunk_size)


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "evaluate")


if __name__ == "__main__":
    raise SystemExit(run())
