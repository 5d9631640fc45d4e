"""lt-evaluate: label quality of strips against per-point ground truth.

    lt-evaluate --in transfer_out/ --out eval/                    # strips carry gt_label
    lt-evaluate --in cleaned/ --truth sim_strips/ --out eval/     # ground truth in other strips
    lt-evaluate --in occ/ --out eval/ --calibration               # our start next to the paper's

Per-class IoU = TP / (TP + FP + FN), the mean over ``--classes`` (default: the paper's 14), the
best case (a vote for the true class anywhere in the histogram), confusion matrices normalised
per column (precision) and per row (recall), class distributions; cleaned strips (clean_label,
keep) are evaluated next to their original labels, with the removed points reported. Writes
``evaluation.json``, ``evaluation.md`` and PNG figures into ``--out``. Streams strip by strip.
"""

from __future__ import annotations

from pathlib import Path

from toolkit.errors import InputError
from toolkit.evaluation import Evaluation, evaluate_strip, sum_counts, write_report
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
    add_execution_options(p)
    return p


def main(args) -> int:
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
        from toolkit.cleaning.calibrate import calibration_report
        print(calibration_report(evaluations["original"]))
    print(f"report: {written['markdown']}")
    return 0


def _evaluate_item(item, chunk_size):
    return evaluate_strip(item[0], item[1], chunk_size)


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "evaluate")


if __name__ == "__main__":
    raise SystemExit(run())
