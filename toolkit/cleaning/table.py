"""The paper's Table 1 layout on any strips with ground truth, in one call.

Columns (IoU % per class on the 15 % test split, the mean, the train-split mean and the share of
points removed / flipped): Original (majority label), Entropy (zero-entropy filter), Entropy per
class, Removed without v, Removed, Flipped, Remove-or-flip (the paper's rules: remove below
p = 0.5, flip to the argmax), the same three *tuned*, both with neighbourhood features, and
the GT-free confident-learning cleaner (with and without local shape). With ``geometry`` the
neighbourhood columns are repeated with the local shape features added ("+geo": normal,
linearity, planarity, height above the local ground; see :mod:`toolkit.features`). "+v" methods use v_norm when the strips
have it (after ``lt-occupancy``); without it those columns use the histogram only and say so.

*Tuned* (``tuned=True`` in :func:`~toolkit.cleaning.train.make_estimator`): features plus the
histogram's top share, top-2 margin and runner-up class; the remover's thresholds per majority
class and the class-weighted flipper's per-class offsets chosen on out-of-fold probabilities of
the training split for the best mean IoU over the class list; remove-or-flip takes the tuned
flipper's class and removes where the probability that it is right is below a per-class
threshold chosen the same way. The test split is never used to choose anything.
Remove-or-flip reuses the Removed and Flipped models of the same features (one decision per
point from both). The trained models are saved next to the table so they can be applied.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..evaluation import PAPER_TABLE1, PAPER_TABLE1_COLUMNS, PAPER_TABLE1_MEAN, class_ids, plot_iou_bars
from ..features import FeatureSpec
from ..io.atomic import check_writable, write_text_atomic
from ..labels import CITYSCAPES
from ..progress import log, progress
from .learned import RemoveOrFlip
from .train import collect, evaluate_decision, fit_cleaner, split, strip_fields


def _specs(has_v: bool, cell: float) -> dict[str, FeatureSpec]:
    return {
        "h": FeatureSpec(v_norm=False),
        "hv": FeatureSpec(v_norm=has_v),
        "hv_nb": FeatureSpec(v_norm=has_v, neighbourhood=True, cell=cell),
        "hvd": FeatureSpec(v_norm=has_v, derived=True),
        "hvd_nb": FeatureSpec(v_norm=has_v, neighbourhood=True, cell=cell, derived=True),
        "hv_nb_geo": FeatureSpec(v_norm=has_v, neighbourhood=True, cell=cell, geometry=True),
        "hvd_nb_geo": FeatureSpec(v_norm=has_v, neighbourhood=True, cell=cell, derived=True, geometry=True),
        "gtfree": FeatureSpec(histogram=False, v_norm=has_v, neighbourhood=True, cell=cell, exclude_self=True),
        "gtfree_geo": FeatureSpec(histogram=False, v_norm=has_v, neighbourhood=True, cell=cell, exclude_self=True,
                                  geometry=True),
    }


def make_table(paths: list, out_dir, max_points: int = 60_000, test_size: float = 0.15, seed: int = 0,
               n_iter: int = 6, cell: float = 0.5, classes=None, executor=None, overwrite: bool = False,
               chunk_size: int = 1_000_000, neighbourhood: bool = True, gt_free: bool = True,
               geometry: bool = True) -> dict:
    """Run every method, write ``table1.md``, ``table1.json``, ``table1_iou.png`` and the models."""
    out_dir = Path(out_dir)
    md_path, json_path = out_dir / "table1.md", out_dir / "table1.json"
    for p in (md_path, json_path):
        check_writable(p, overwrite)
    if not paths:
        raise InputError("--in", "no strips", "pass strips with histograms and gt_label")
    has_v = all("v_norm" in strip_fields(p) for p in paths)
    specs = _specs(has_v, cell)
    geometry = geometry and neighbourhood
    # (column suffix, plain spec, tuned spec): each feature set gets Removed, Flipped, their tuned
    # versions and both remove-or-flip columns, named "<Method>[ tuned]<suffix>".
    variants = ([("", "hv", "hvd")] + [(" +nb", "hv_nb", "hvd_nb")] * neighbourhood
                + [(" +nb +geo", "hv_nb_geo", "hvd_nb_geo")] * geometry)
    used = (["h"] + [k for _, plain, tuned in variants for k in (plain, tuned)]
            + ["gtfree"] * gt_free + ["gtfree_geo"] * (gt_free and geometry))
    t0 = time.perf_counter()
    sample = collect(paths, [specs[k] for k in used], max_points, seed, executor, chunk_size)
    t_collect = time.perf_counter() - t0
    idx = {k: i for i, k in enumerate(used)}
    tr, te = split(len(sample), test_size, seed)
    v = "" if has_v else " (no v)"
    rows: dict[str, dict] = {}
    timings = {"sampling": t_collect}
    models_dir = out_dir / "models"

    n_fits = 3 + 6 * len(variants) + gt_free * (1 + geometry)
    bar = progress(total=n_fits, desc="Table 1 columns", unit="column")

    def record(name, model, report, elapsed):
        bar.update(1)
        rows[name] = {"test": report["test"], "train": report["train"]}
        timings[name] = elapsed
        if model is not None:
            slug = name.lower().replace(" ", "_").replace("+", "").replace("(", "").replace(")", "").replace("-", "_")
            model.save(models_dir / slug, overwrite=True)

    orig = {s: evaluate_decision(sample.truth[ix], sample.label[ix], sample.hist[ix], sample.label[ix],
                                 np.ones(len(ix), bool), classes) for s, ix in (("train", tr), ("test", te))}
    rows["Original"] = orig
    fitted = {}
    plan = [("Entropy", "entropy", "h", {}), ("Entropy per class", "entropy", "h", {"per_class": True}),
            ("Removed (h only)", "remove", "h", {})]
    for suffix, plain, tuned in variants:
        plan += [(f"Removed{v}{suffix}", "remove", plain, {}), (f"Flipped{v}{suffix}", "flip", plain, {}),
                 (f"Removed{v} tuned{suffix}", "remove", tuned, {"tuned": True}),
                 (f"Flipped{v} tuned{suffix}", "flip", tuned, {"tuned": True})]
    for name, method, key, kw in plan:
        log.info("table: fitting %s", name)
        t = time.perf_counter()
        model, report = fit_cleaner(method, sample, specs[key], idx[key], test_size, seed, n_iter, classes, **kw)
        fitted[name] = model
        record(name, model, report, time.perf_counter() - t)
    for suffix, key, tune in [(f" tuned{sfx}" if t else sfx, k, t)
                              for sfx, plain, tuned in variants for k, t in ((plain, False), (tuned, True))]:
        r, f = fitted[f"Removed{v}{suffix}"], fitted[f"Flipped{v}{suffix}"]
        est = RemoveOrFlip.from_models(r.estimator, f.estimator, classes=classes)
        est.tune = tune
        t = time.perf_counter()
        model, report = fit_cleaner("remove-or-flip", sample, specs[key], idx[key], test_size, seed, n_iter,
                                    classes, estimator=est)
        record(f"Remove-or-flip{v}{suffix}", model, report, time.perf_counter() - t)
    if gt_free:
        t = time.perf_counter()
        model, report = fit_cleaner("confident", sample, specs["gtfree"], idx["gtfree"], test_size, seed, n_iter, classes)
        record("GT-free (confident learning)", model, report, time.perf_counter() - t)
        if geometry:
            t = time.perf_counter()
            model, report = fit_cleaner("confident", sample, specs["gtfree_geo"], idx["gtfree_geo"], test_size, seed,
                                        n_iter, classes)
            record("GT-free +geo", model, report, time.perf_counter() - t)
    bar.close()
    result = _result(rows, classes, has_v, len(sample), len(tr), len(te), timings,
                     {"max_points": max_points, "seed": seed, "n_iter": n_iter, "cell": cell, "test_size": test_size,
                      "geometry": geometry,
                      "strips": [str(p) for p in paths]})
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(md_path, table_markdown(result), overwrite=True)
    write_text_atomic(json_path, json.dumps(result, indent=1), overwrite=True)
    plot_iou_bars({k: v["test"]["iou"] for k, v in rows.items() if k in ("Original", "Entropy", f"Removed{v}",
                                                                            f"Flipped{v}", f"Remove-or-flip{v}")},
                  out_dir / "table1_iou.png", "IoU per class (test split)")
    result["written"] = [str(md_path), str(json_path), str(out_dir / "table1_iou.png"), str(models_dir)]
    return result


def _result(rows, classes, has_v, n, n_train, n_test, timings, options) -> dict:
    ids = class_ids(classes)
    names = [CITYSCAPES.names[i] for i in ids]
    columns = {}
    for method, r in rows.items():
        columns[method] = {
            "iou": {c: r["test"]["iou"][c] for c in names}, "mean_iou": r["test"]["mean_iou"],
            "train_mean_iou": r["train"]["mean_iou"], "removed_share": r["test"]["removed_share"],
            "flipped_share": r["test"]["flipped_share"],
            "best_mean_iou": r["test"]["evaluation"].best_mean_iou if method == "Original" else None,
        }
        for extra in ("roc_auc", "f1_weighted"):
            if extra in r["test"]:
                columns[method][extra] = {"train": r["train"][extra], "test": r["test"][extra]}
    return {"classes": names, "columns": columns, "has_v_norm": has_v, "points": n, "train_points": n_train,
            "test_points": n_test, "timings_s": timings, "options": options}


def _p(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{100 * x:.2f}"


def table_markdown(result: dict) -> str:
    cols = list(result["columns"])
    head = "| IoU % | " + " | ".join(cols) + " |"
    lines = ["# Table 1: label-noise cleaning (test split)", "",
             f"{result['points']:,} sampled points with ground truth ({result['train_points']:,} train, "
             f"{result['test_points']:,} test); v_norm {'used' if result['has_v_norm'] else 'absent'}.", "",
             head, "|---|" + "---:|" * len(cols)]
    for c in result["classes"]:
        lines.append(f"| {c} | " + " | ".join(_p(result["columns"][m]["iou"][c]) for m in cols) + " |")
    lines.append("| **Avg. IoU** | " + " | ".join(f"**{_p(result['columns'][m]['mean_iou'])}**" for m in cols) + " |")
    lines.append("| Avg. IoU (train) | " + " | ".join(_p(result["columns"][m]["train_mean_iou"]) for m in cols) + " |")
    lines.append("| removed % | " + " | ".join(_p(result["columns"][m]["removed_share"]) for m in cols) + " |")
    lines.append("| flipped % | " + " | ".join(_p(result["columns"][m]["flipped_share"]) for m in cols) + " |")
    best = result["columns"]["Original"].get("best_mean_iou")
    lines += ["", f"Best case (a vote for the true class anywhere in the histogram): {_p(best)} % mean IoU.", "",
              "## The paper's Table 1 (real data, for comparison)", "",
              "| IoU % | " + " | ".join(PAPER_TABLE1_COLUMNS) + " |", "|---|" + "---:|" * len(PAPER_TABLE1_COLUMNS)]
    for c in result["classes"]:
        if c in PAPER_TABLE1:
            lines.append(f"| {c} | " + " | ".join(f"{v:.2f}" for v in PAPER_TABLE1[c]) + " |")
    lines.append("| **Avg. IoU** | " + " | ".join(f"**{v:.2f}**" for v in PAPER_TABLE1_MEAN) + " |")
    return "\n".join(lines) + "\n"
