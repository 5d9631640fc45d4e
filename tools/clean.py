"""lt-clean: learn the label noise from a ground-truth subset and clean every point.

    lt-clean train --in gt_strips/ --method remove --model models/remove     # + models/remove.remove.txt
    lt-clean train --in gt_strips/ --method flip --neighbourhood --model models/flip_nb
    lt-clean train --in strips/ --method confident --model models/cl          # needs no ground truth
    lt-clean train --in gt_strips/ --method entropy --per-class --model models/entropy
    lt-clean train --in gt_strips/ --method remove --dask --workers 16 --max-points 0 --model models/remove
    lt-clean apply --model models/flip.json --in occ/ --out cleaned/ --workers 2
    lt-clean table --in occ/ --out table/                                   # the paper's Table 1 layout
    lt-clean calibrate --in occ/                                            # our start vs the paper's
    lt-clean smooth --in occ/ --out cleaned/                                # no ground truth, no model

Methods: entropy (threshold, 0 = single-peak histograms only; --per-class: only where it raises
the IoU on the training split), remove (LightGBM binary: is the majority right?), flip (LightGBM
multiclass: the true class), remove-or-flip (one decision per point), confident (no ground truth:
confident learning on out-of-fold probabilities), smooth (no ground truth: neighbourhood vote
smoothing), relabel (no ground truth: own votes x a context model of the given labels). Training holds out ``--test-size`` (15 %) and
reports train and test figures; ``--seed`` makes runs repeat. ``--protocol spatial`` (train's
default) holds out whole tiles of ``--tile`` metres along the street (every campaign) with a
``--buffer`` around them, sampled with ``--test-points``, and cross-validates by tile;
``--protocol random`` is the paper's random 15 % of the sampled points (optimistic: test points
lie beside training points). ``table`` runs both by default (``--protocol both``).
``apply`` writes the strips again (same layout) with clean_label, keep and clean_action.
``smooth`` does the same without a model or any truth: every point's votes are smoothed with its
neighbours' in 0.25 m voxels (``--smooth-cell``) across every campaign given, weighted by their
entropy (the measured GT-free choice, docs/results/gtfree.md; ``--smooth-mode crf`` for the
mean-field variant, ``--own-strip`` for neighbours from the point's own strip only), in
``--tile`` metre blocks.
"""

from __future__ import annotations

from pathlib import Path

from toolkit import cleaning
from toolkit.cleaning import ApplyOptions, CalibrateOptions, TableOptions, TrainOptions
from toolkit.cleaning.smoothing import MODES as SMOOTH_MODES
from toolkit.cleaning.smoothing import SmoothOptions
from toolkit.cleaning.stage import METHODS
from toolkit.options import default_of
from toolkit.parallel import executor_from_args

from ._options import (add_chunk_size, add_execution_options, add_inputs, add_out, add_seed, make_parser,
                       nonneg_int, options_from_args, positive_int, run_tool)

COMMANDS = ("train", "apply", "table", "calibrate", "smooth")


def _default(name: str, cls=TrainOptions):
    return default_of(cls, name)


def build_parser():
    p = make_parser("lt-clean", "Train label-noise cleaners on ground truth, apply them to strips, or produce the "
                                "paper's Table 1 layout.")
    p.add_argument("command", choices=COMMANDS, help="train a model, apply one, make Table 1, print the calibration, "
                                                     "or smooth the labels without ground truth")
    add_inputs(p, help="strips or directories of strips")
    add_out(p, required=False, help="apply: output strip directory; table: report directory; calibrate: where "
                                    "calibration.json goes")
    p.add_argument("--model", type=Path, default=None, help="model prefix (train writes PREFIX.json + PREFIX.<role>.txt)")
    p.add_argument("--method", choices=METHODS, default=_default("method"), help="train: the cleaning method")
    p.add_argument("--no-v", action="store_true", help="train: leave v_norm out of the features")
    p.add_argument("--neighbourhood", action="store_true", help="train: add neighbourhood features")
    p.add_argument("--geometry", action="store_true",
                   help="train: add local shape features (normal, linearity, planarity, height above the local "
                        "ground; no labels involved). With --method confident it can remove many good labels "
                        "where the noise is mild: compare on a labelled sample first (lt-clean table)")
    p.add_argument("--cell", type=float, default=_default("cell"), help="neighbourhood voxel edge [m] (3x3x3 voxels)")
    p.add_argument("--threshold", type=float, default=_default("threshold"),
                   help="entropy: max entropy [bits] kept (None: 0); remove: min probability kept (None: 0.5)")
    p.add_argument("--per-class", action="store_true", help="entropy: filter only classes where it raises the IoU")
    p.add_argument("--tuned", action="store_true",
                   help="remove / flip / remove-or-flip: derived histogram features and decision rules chosen on "
                        "the training split for the best mean IoU (per-class thresholds, class-weighted flips) "
                        "instead of the paper's p = 0.5 / argmax")
    p.add_argument("--action", choices=("remove", "flip"), default=_default("action"),
                   help="confident: what to do with issues")
    p.add_argument("--max-points", type=nonneg_int, default=_default("max_points"),
                   help="train/table: sampled points at most")
    p.add_argument("--test-size", type=float, default=_default("test_size"), help="train/table: share held out for testing")
    p.add_argument("--protocol", choices=("spatial", "random", "both"), default=None,
                   help="train/table: test split of whole tiles along the street (spatial; train's default) or the "
                        "paper's random points (random); table: both (its default) or one")
    p.add_argument("--tile", type=float, default=_default("tile"),
                   help="spatial protocol: tile length along the street [m] (None: 25)")
    p.add_argument("--buffer", type=float, default=_default("buffer"),
                   help="spatial protocol: metres either side of a test tile left out of training (None: 4)")
    p.add_argument("--test-points", type=nonneg_int, default=_default("test_points"),
                   help="spatial protocol: sampled test-tile points at most (None: --max-points)")
    p.add_argument("--min-support", type=nonneg_int, default=_default("min_support", TableOptions),
                   help="table: classes with fewer test points are marked and left out of the mean")
    p.add_argument("--n-iter", type=nonneg_int, default=_default("n_iter"),
                   help="random-search candidates (3-fold CV each; 0: defaults)")
    add_seed(p, default=_default("seed"), help="seed of sampling, split, search and LightGBM")
    p.add_argument("--classes", nargs="+", default=None, help="classes of the mean IoU (None: the paper's 14)")
    p.add_argument("--unknown", choices=("error", "keep", "remove"), default=_default("unknown", ApplyOptions),
                   help="apply: points whose majority class the model never saw")
    p.add_argument("--guard", choices=("auto", "strict", "things", "none"), default=_default("guard", ApplyOptions),
                   help="apply: things = never flip or remove a point whose votes are unanimous for a thing class "
                        "(person, car, ...); strict = also never flip a point to a thing class it got no vote for; "
                        "auto = strict on points far from the model's training data, else none "
                        "(measured on real frames: docs/results/cleaning_real.md)")
    p.add_argument("--no-neighbourhood", action="store_true", help="table: skip the neighbourhood columns")
    p.add_argument("--no-gt-free", action="store_true", help="table: skip the GT-free column")
    p.add_argument("--no-geometry", action="store_true", help="table: skip the local-shape (+geo) columns")
    p.add_argument("--no-tuned", action="store_true", help="table: skip the tuned columns (a third of the fits)")
    p.add_argument("--smooth-mode", choices=SMOOTH_MODES, default=default_of(SmoothOptions, "mode"),
                   help="smooth: weighted neighbour mean or mean-field CRF")
    p.add_argument("--smooth-cell", type=float, default=default_of(SmoothOptions, "cell"),
                   help="smooth: neighbourhood voxel edge [m] (3x3x3 voxels)")
    p.add_argument("--own-strip", action="store_true",
                   help="smooth: neighbours from the point's own strip only (default: every campaign given)")
    add_chunk_size(p, default=_default("chunk_size"))
    p.add_argument("--dask", action="store_true",
                   help="train (remove / flip): fit with lightgbm's Dask estimator on the cluster of --workers / "
                        "--scheduler, each strip's sample staying on its worker (--max-points 0: every ground-truth "
                        "point); hyper-parameters from a random search on at most --search-points in-process "
                        "(--n-iter 0: fixed defaults)")
    p.add_argument("--search-points", type=positive_int, default=_default("search_points"),
                   help="train --dask: sample of the random search")
    add_execution_options(p)
    return p


def options(args):
    """The options object of ``args.command`` (the flags that differ by command mapped onto its fields)."""
    classes = None if args.classes is None else tuple(args.classes)
    if args.command == "train":
        return options_from_args(TrainOptions, args, v_norm=not args.no_v, classes=classes,
                                 protocol=args.protocol or _default("protocol"))
    if args.command == "apply":
        return options_from_args(ApplyOptions, args)
    if args.command == "table":
        return options_from_args(TableOptions, args, classes=classes,
                                 protocol=args.protocol or _default("protocol", TableOptions),
                                 neighbourhood=not args.no_neighbourhood, gt_free=not args.no_gt_free,
                                 geometry=not args.no_geometry, tuned=not args.no_tuned)
    if args.command == "smooth":
        return SmoothOptions(mode=args.smooth_mode, cell=args.smooth_cell, campaigns=not args.own_strip).check()
    return options_from_args(CalibrateOptions, args, classes=classes)


def main(args) -> int:
    opts, ex = options(args), executor_from_args(args)
    if args.command == "train":
        report = cleaning.train(args.inputs, args.model, opts, executor=ex, overwrite=args.overwrite)
    elif args.command == "apply":
        report = cleaning.apply(args.inputs, args.model, args.out, opts, executor=ex, overwrite=args.overwrite)
    elif args.command == "table":
        report = cleaning.table(args.inputs, args.out, opts, executor=ex, overwrite=args.overwrite)
    elif args.command == "smooth":
        report = cleaning.smooth(args.inputs, args.out, opts, tile=args.tile or 25.0, chunk_size=args.chunk_size,
                                 overwrite=args.overwrite)
    else:
        report = cleaning.calibrate(args.inputs, args.out, opts, executor=ex, overwrite=args.overwrite)
    for line in report.lines():
        print(line)
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "clean")


if __name__ == "__main__":
    raise SystemExit(run())
