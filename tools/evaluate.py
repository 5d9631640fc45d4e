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

The command is a thin face of :func:`toolkit.evaluation.run` (options: ``EvaluateOptions``).
"""

from __future__ import annotations

from pathlib import Path

from toolkit import evaluation
from toolkit.evaluation import EvaluateOptions
from toolkit.options import default_of
from toolkit.parallel import executor_from_args

from ._options import (add_chunk_size, add_dataset, add_execution_options, add_inputs, add_out, make_parser,
                       options_from_args, run_tool)


def build_parser():
    p = make_parser("lt-evaluate", "Evaluate strips' labels against per-point ground truth (IoU, best case, "
                                   "confusion matrices, distributions).")
    add_inputs(p, help="strips or directories of strips (<dir>/<campaign>/<strip>.laz) with hist_* or label")
    p.add_argument("--truth", type=Path, default=None,
                   help="directory of strips with gt_label laid out like --in (none: gt_label of --in)")
    add_out(p, help="report directory")
    p.add_argument("--classes", nargs="+", default=default_of(EvaluateOptions, "classes"),
                   help="classes of the mean IoU, names (use _ for spaces) or trainIds (none: the paper's 14)")
    p.add_argument("--unlabelled", choices=("exclude", "wrong"), default=default_of(EvaluateOptions, "unlabelled"),
                   help="points without any class vote: left out (reported) or counted as misses")
    p.add_argument("--no-figures", action="store_true", help="JSON and Markdown only")
    p.add_argument("--calibration", action="store_true", help="also print our figures next to the paper's")
    add_chunk_size(p, default=default_of(EvaluateOptions, "chunk_size"))
    g = p.add_argument_group("scorecard against 3-D boxes (--boxes)")
    g.add_argument("--boxes", nargs="?", const="", default=None, metavar="FILE",
                   help="score against 3-D boxes: the campaigns' boxes key of --dataset, or this lt-boxes-1 file")
    add_dataset(g, required=False, help="the dataset --in was transferred from (cameras, images)")
    g.add_argument("--margin", type=float, default=default_of(EvaluateOptions, "margin"),
                   help="[m] shell around every box that is ignored")
    g.add_argument("--min-depth", type=float, default=default_of(EvaluateOptions, "min_depth"),
                   help="[m] in-image points nearer than this are not scored (none: the transfer's, from "
                        "<in>/transfer.json, else 0.5)")
    g.add_argument("--max-range", type=float, default=default_of(EvaluateOptions, "max_range"),
                   help="[m] likewise the farthest (none: the transfer's, else 80)")
    g.add_argument("--time-window", type=float, default=default_of(EvaluateOptions, "time_window"),
                   help="[s] a point is a candidate of images within this time (none: the transfer's, else 10; "
                        "0: all)")
    add_execution_options(p)
    return p


def main(args) -> int:
    options = options_from_args(EvaluateOptions, args, figures=not args.no_figures,
                                classes=tuple(args.classes) if args.classes is not None else None)
    boxes = None if args.boxes is None else (args.boxes or True)
    with executor_from_args(args) as ex:
        report = evaluation.run(args.inputs, args.out, options, truth=args.truth, dataset=args.dataset, boxes=boxes,
                                executor=ex, overwrite=args.overwrite)
    lines = report.summary_lines()
    for line in lines[:-1]:
        print(line)
    if args.calibration and report.kind == "points":
        from toolkit.cleaning.calibration import calibration_report
        print(calibration_report(report.original))
    print(lines[-1])
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "evaluate")


if __name__ == "__main__":
    raise SystemExit(run())
