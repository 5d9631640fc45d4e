"""lt-clean: learn the label noise from a ground-truth subset and clean every point.

    lt-clean train --in gt_strips/ --method remove --model models/remove     # + models/remove.remove.txt
    lt-clean train --in gt_strips/ --method flip --neighbourhood --model models/flip_nb
    lt-clean train --in strips/ --method confident --model models/cl          # needs no ground truth
    lt-clean train --in gt_strips/ --method entropy --per-class --model models/entropy
    lt-clean train --in gt_strips/ --method remove --dask --workers 16 --max-points 0 --model models/remove
    lt-clean apply --model models/flip.json --in occ/ --out cleaned/ --workers 2
    lt-clean table --in occ/ --out table/                                   # the paper's Table 1 layout
    lt-clean calibrate --in occ/                                            # our start vs the paper's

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
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.io.lock import output_lock
from toolkit.io.strips import find_strips, output_path
from toolkit.parallel import executor_from_args

from ._options import add_execution_options, make_parser, nonneg_int, positive_int, run_tool

COMMANDS = ("train", "apply", "table", "calibrate")
METHODS = ("entropy", "remove", "flip", "remove-or-flip", "confident", "smooth", "relabel")
GT_FREE = ("confident", "smooth", "relabel")


def build_parser():
    p = make_parser("lt-clean", "Train label-noise cleaners on ground truth, apply them to strips, or produce the "
                                "paper's Table 1 layout.")
    p.add_argument("command", choices=COMMANDS, help="train a model, apply one, make Table 1, or print the calibration")
    p.add_argument("--in", dest="inputs", type=Path, nargs="+", required=True, help="strips or directories of strips")
    p.add_argument("--out", type=Path, default=None, help="apply: output strip directory; table: report directory")
    p.add_argument("--model", type=Path, default=None, help="model prefix (train writes PREFIX.json + PREFIX.<role>.txt)")
    p.add_argument("--method", choices=METHODS, default="remove", help="train: the cleaning method")
    p.add_argument("--no-v", action="store_true", help="train: leave v_norm out of the features")
    p.add_argument("--neighbourhood", action="store_true", help="train: add neighbourhood features")
    p.add_argument("--geometry", action="store_true",
                   help="train: add local shape features (normal, linearity, planarity, height above the local "
                        "ground; no labels involved). With --method confident it can remove many good labels "
                        "where the noise is mild: compare on a labelled sample first (lt-clean table)")
    p.add_argument("--cell", type=float, default=0.5, help="neighbourhood voxel edge [m] (3x3x3 voxels)")
    p.add_argument("--threshold", type=float, default=None,
                   help="entropy: max entropy [bits] kept (default 0); remove: min probability kept (default 0.5)")
    p.add_argument("--per-class", action="store_true", help="entropy: filter only classes where it raises the IoU")
    p.add_argument("--tuned", action="store_true",
                   help="remove / flip / remove-or-flip: derived histogram features and decision rules chosen on "
                        "the training split for the best mean IoU (per-class thresholds, class-weighted flips) "
                        "instead of the paper's p = 0.5 / argmax")
    p.add_argument("--action", choices=("remove", "flip"), default="remove", help="confident: what to do with issues")
    p.add_argument("--max-points", type=nonneg_int, default=200_000, help="train/table: sampled points at most")
    p.add_argument("--test-size", type=float, default=0.15, help="train/table: share held out for testing")
    p.add_argument("--protocol", choices=("spatial", "random", "both"), default=None,
                   help="train/table: test split of whole tiles along the street (spatial; train's default) or the "
                        "paper's random points (random); table: both (the default) or one")
    p.add_argument("--tile", type=float, default=None, help="spatial protocol: tile length along the street [m] (25)")
    p.add_argument("--buffer", type=float, default=None,
                   help="spatial protocol: metres either side of a test tile left out of training (4)")
    p.add_argument("--test-points", type=nonneg_int, default=None,
                   help="spatial protocol: sampled test-tile points at most (default --max-points)")
    p.add_argument("--min-support", type=nonneg_int, default=2000,
                   help="table: classes with fewer test points are marked and left out of the mean")
    p.add_argument("--n-iter", type=nonneg_int, default=10, help="random-search candidates (3-fold CV each; 0: defaults)")
    p.add_argument("--seed", type=int, default=0, help="seed of sampling, split, search and LightGBM")
    p.add_argument("--classes", nargs="+", default=None, help="classes of the mean IoU (default: the paper's 14)")
    p.add_argument("--unknown", choices=("error", "keep", "remove"), default="error",
                   help="apply: points whose majority class the model never saw")
    p.add_argument("--no-neighbourhood", action="store_true", help="table: skip the neighbourhood columns")
    p.add_argument("--no-gt-free", action="store_true", help="table: skip the GT-free column")
    p.add_argument("--no-geometry", action="store_true", help="table: skip the local-shape (+geo) columns")
    p.add_argument("--no-tuned", action="store_true", help="table: skip the tuned columns (a third of the fits)")
    p.add_argument("--chunk-size", type=positive_int, default=1_000_000, help="points per chunk")
    p.add_argument("--dask", action="store_true",
                   help="train (remove / flip): fit with lightgbm's Dask estimator on the cluster of --workers / "
                        "--scheduler, each strip's sample staying on its worker (--max-points 0: every ground-truth "
                        "point); hyper-parameters from a random search on at most --search-points in-process "
                        "(--n-iter 0: fixed defaults)")
    p.add_argument("--search-points", type=positive_int, default=200_000, help="train --dask: sample of the random search")
    add_execution_options(p)
    return p


def _strips(inputs):
    found = []
    for item in inputs:
        found += find_strips(item)
    return found


def _train(args, ex) -> int:
    from toolkit.cleaning.training import collect, fit_cleaner, strip_fields
    from toolkit.features import FeatureSpec
    if args.model is None:
        raise InputError("--model", "no model prefix given", "pass --model models/NAME")
    json_path = args.model.with_name(args.model.name + ".json") if args.model.suffix != ".json" else args.model
    check_writable(json_path, args.overwrite)
    paths = [p for _, p in _strips(args.inputs)]
    need_truth = args.method not in GT_FREE
    has_v = all("v_norm" in strip_fields(p) for p in paths)
    if not args.no_v and not has_v and args.method != "entropy":
        raise InputError(paths[0], "no v_norm field (campaign occupancy)",
                         "run lt-occupancy first, or pass --no-v to train on the histogram only")
    use_v = not args.no_v and args.method != "entropy"
    if args.method in ("confident", "relabel"):
        spec = FeatureSpec(histogram=False, v_norm=use_v, neighbourhood=True, cell=args.cell, exclude_self=True,
                           geometry=args.geometry)
    elif args.method == "smooth":
        spec = FeatureSpec(histogram=False, n_views=False, entropy=False, v_norm=False, neighbourhood=True,
                           cell=args.cell, exclude_self=True)
    else:
        spec = FeatureSpec(v_norm=use_v, neighbourhood=args.neighbourhood, cell=args.cell, geometry=args.geometry,
                           derived=args.tuned and args.method in ("remove", "flip", "remove-or-flip"))
    if args.dask:
        return _train_dask(args, ex, paths, spec)
    protocol = args.protocol or "spatial"
    if protocol == "both":
        raise InputError("--protocol", "train fits one model on one split", "use spatial or random")
    sample = collect(paths, [spec], args.max_points, args.seed, ex, args.chunk_size, need_truth=need_truth,
                     protocol=protocol, test_size=args.test_size, test_points=args.test_points, tile=args.tile,
                     buffer=args.buffer)
    kwargs = {}
    if args.method == "entropy":
        kwargs = {"threshold": args.threshold, "per_class": args.per_class}
    elif args.method == "remove" and args.threshold is not None:
        kwargs = {"threshold": args.threshold}
    elif args.method == "confident":
        kwargs = {"action": args.action}
    if args.tuned and args.method in ("remove", "flip", "remove-or-flip"):
        kwargs["tuned"] = True
    model, report = fit_cleaner(args.method, sample, spec, 0, args.test_size, args.seed, args.n_iter,
                                args.classes, **kwargs)
    model.info["strips"] = [str(p) for p in paths]
    path = model.save(args.model, overwrite=args.overwrite)
    for split_name, r in report.items():
        extra = "".join(f", {k} {r[k]:.4f}" for k in ("roc_auc", "f1_weighted") if k in r)
        print(f"{split_name}: mean IoU {100 * r['original_mean_iou']:.2f} % -> {100 * r['mean_iou']:.2f} %, "
              f"removed {100 * r['removed_share']:.2f} %, flipped {100 * r['flipped_share']:.2f} %{extra} "
              f"({protocol} split)")
    if not report:
        print(f"trained on {len(sample):,} points without ground truth (no scores)")
    print(f"model: {path}")
    return 0


def _train_dask(args, ex, paths, spec) -> int:
    """lt-clean train --dask: toolkit.scale.dask_fit_cleaner on the executor's cluster."""
    import numpy as np

    from toolkit.cleaning.learned import search_booster
    from toolkit.cleaning.training import collect
    from toolkit.cleaning.dask_fit import DEFAULT_PARAMS, VOID, dask_fit_cleaner
    if args.method not in ("remove", "flip"):
        raise InputError("--dask", f"covers --method remove and flip, not {args.method}", "drop --dask for this method")
    if ex.client is None:
        raise InputError("--dask", "needs a Dask cluster", "add --workers N (N >= 2) or --scheduler ADDRESS")
    params, searched = dict(DEFAULT_PARAMS), None
    if args.n_iter > 0:   # the search is cheap on a bounded sample; the fit then sees every point
        sample = collect(paths, [spec], args.search_points, args.seed, ex, args.chunk_size, need_truth=True)
        known = sample.truth != VOID
        X, label, truth = sample.X[0][known], sample.label[known], sample.truth[known]
        if args.method == "remove":
            y, objective, scoring = (label == truth).astype(int), "binary", "roc_auc"
        else:
            y, objective, scoring = np.searchsorted(np.unique(truth), truth), "multiclass", "f1_weighted"
        _, best, score = search_booster(X, y, objective, scoring, args.n_iter, 3, args.seed)
        params, searched = {**params, **best}, {"points": int(len(X)), "cv_score": score, "best": best}
    threshold = 0.5 if args.threshold is None else args.threshold
    model, report = dask_fit_cleaner(args.method, paths, spec, ex, max_points=args.max_points or None, seed=args.seed,
                                     test_size=args.test_size, params=params, threshold=threshold,
                                     chunk_size=args.chunk_size)
    model.info["strips"] = [str(p) for p in paths]
    if searched is not None:
        model.info["search"] = searched
    path = model.save(args.model, overwrite=args.overwrite)
    test = report["test"]
    extra = "".join(f", {k.replace('_', ' ')} {test[k]:.4f}" for k in ("kept_share", "precision_of_kept") if k in test)
    print(f"test: accuracy {test['accuracy']:.4f} on {test['points']:,} held-out points{extra} "
          f"(trained on {report['train_points']:,} points, {report['partitions']} partitions, "
          f"{report['workers']} Dask workers)")
    print(f"model: {path}")
    return 0


def _apply(args, ex) -> int:
    from toolkit.cleaning.model_io import apply_strip, load_model
    if args.model is None or args.out is None:
        raise InputError("--model/--out", "apply needs --model and --out", "pass both")
    model_path = args.model if args.model.suffix == ".json" else args.model.with_name(args.model.name + ".json")
    model = load_model(model_path)  # validate before any work
    items = []
    for rel, path in _strips(args.inputs):
        out = output_path(args.out, rel)
        check_writable(out, args.overwrite)
        items.append((str(path), str(out)))
    if args.unknown == "error":      # every strip's classes before the first output is written
        for path, _ in items:
            check_known_classes(model, path, args.chunk_size)
    results = ex.map(apply_strip, items, desc="cleaning", unit="strip", model_path=str(model_path),
                     chunk_size=args.chunk_size, overwrite=args.overwrite, unknown=args.unknown)
    total = {k: sum(r[k] for r in results) for k in ("points", "unchanged", "flipped", "removed")}
    n = max(total["points"], 1)
    print(f"{total['points']:,} points in {len(results)} strips: {100 * total['flipped'] / n:.2f} % flipped, "
          f"{100 * total['removed'] / n:.2f} % removed; written under {args.out}")
    return 0


def check_known_classes(model, path, chunk_size: int) -> None:
    """Refuse (exit 2) a strip holding majority classes the model never saw, before anything is written."""
    import numpy as np

    from toolkit.cleaning.model_io import VOID
    from toolkit.histogram import majority_label
    from toolkit.io.las import LasSource
    from toolkit.labels import CITYSCAPES
    known = np.asarray(model.input_classes, np.uint8)
    src = LasSource(path)
    if not all(f in src.header.point_format.dimension_names for f in CITYSCAPES.field_names):
        raise InputError(path, "no label histogram (hist_* fields)", "run lt-transfer first")
    for pc in src.chunks(chunk_size):
        label = majority_label(pc.histogram())
        bad = ~(np.isin(label, known) | (label == VOID))
        if bad.any():
            ids = np.unique(label[bad])[:8].tolist()
            raise InputError(path, f"class ids {ids} ({', '.join(CITYSCAPES.names[i] for i in ids)}) are unknown to "
                             f"the model (it was trained on {list(model.input_classes)}); nothing was written",
                             "retrain on ground truth that has those classes, or pass --unknown keep/remove")


def _table(args, ex) -> int:
    from toolkit.cleaning.table1 import make_table
    if args.out is None:
        raise InputError("--out", "table needs --out", "pass a report directory")
    paths = [p for _, p in _strips(args.inputs)]
    protocols = ("spatial", "random") if args.protocol in (None, "both") else (args.protocol,)
    result = make_table(paths, args.out, args.max_points, args.test_size, args.seed, args.n_iter, args.cell,
                        args.classes, ex, args.overwrite, args.chunk_size, not args.no_neighbourhood,
                        not args.no_gt_free, not args.no_geometry, protocols=protocols, test_points=args.test_points,
                        tile=args.tile, buffer=args.buffer, min_support=args.min_support, tuned=not args.no_tuned)
    for protocol, res in result["protocols"].items():
        print(f"-- {protocol} protocol: {res['test_points']:,} test points")
        for name, col in res["columns"].items():
            print(f"{name:<36} mIoU {100 * col['mean_iou']:6.2f} %  (train {100 * col['train_mean_iou']:6.2f} %)  "
                  f"removed {100 * col['removed_share']:5.2f} %  flipped {100 * col['flipped_share']:5.2f} %")
    print(f"table: {result['written'][0]}")
    return 0


def _calibrate(args, ex) -> int:
    from toolkit.cleaning.calibration import calibration_report
    from toolkit.evaluation import Evaluation, evaluate_strip, sum_counts
    paths = [str(p) for _, p in _strips(args.inputs)]
    parts = ex.map(evaluate_strip, paths, desc="evaluating", unit="strip", chunk_size=args.chunk_size)
    ev = Evaluation.from_counts(sum_counts(p["original"] for p in parts), args.classes)
    print(calibration_report(ev))
    if args.out is not None:
        from toolkit.io.atomic import write_text_atomic
        out = args.out / "calibration.json"
        check_writable(out, args.overwrite)
        write_text_atomic(out, json.dumps(ev.to_dict(), indent=1), overwrite=True)
    return 0


def main(args) -> int:
    out = args.out if args.command in ("apply", "table") else None
    with contextlib.ExitStack() as stack:
        if out is not None:
            stack.enter_context(output_lock(out, f"lt-clean {args.command}"))
        ex = stack.enter_context(executor_from_args(args))
        return {"train": _train, "apply": _apply, "table": _table, "calibrate": _calibrate}[args.command](args, ex)


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "clean")


if __name__ == "__main__":
    raise SystemExit(run())
