"""The paper's Table 1 layout on any strips with ground truth, in one call.

Each protocol (:mod:`.split`) gets its own table: ``spatial`` (the default headline: whole tiles
along the street held out, cross-validation by tile) and ``random`` (the paper's 15 % of the
sampled points). Rows: IoU % per class on the test split with its test support (points; a class
below ``min_support`` is marked † and left out of the mean), the mean, the train-split mean and
the share of points removed / flipped. Columns: Original (majority label), Entropy (zero-entropy filter), Entropy per
class, Removed without v, Removed, Flipped, Remove-or-flip (the paper's rules: remove below
p = 0.5, flip to the argmax), the same three *tuned*, both with neighbourhood features, and
the GT-free confident-learning cleaner (with and without local shape). With ``geometry`` the
neighbourhood columns are repeated with the local shape features added ("+geo": normal,
linearity, planarity, height above the local ground; see :mod:`toolkit.features`). "+v" methods use v_norm when the strips
have it (after ``lt-occupancy``); without it those columns use the histogram only and say so.

*Tuned* (``tuned=True`` in :func:`~toolkit.cleaning.training.make_estimator`): features plus the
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
from ..metrics import PAPER_TABLE1, PAPER_TABLE1_COLUMNS, PAPER_TABLE1_MEAN, class_ids, plot_iou_bars
from ..features import FeatureSpec
from ..io.atomic import check_writable, write_text_atomic
from ..labels import CITYSCAPES
from ..progress import log, progress
from .learned import RemoveOrFlip
from .training import collect, evaluate_decision, fit_cleaner, strip_fields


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
        "gtsmooth": FeatureSpec(histogram=False, n_views=False, entropy=False, v_norm=False, neighbourhood=True,
                                cell=cell, exclude_self=True),
    }


PROTOCOL_TEXT = {
    "spatial": "spatial hold-out: whole tiles of {tile:g} m along the street are the test set (all campaigns), "
               "a {buffer:g} m buffer around them is in neither set, the cross-validation folds are whole tiles",
    "random": "the paper's protocol: {pct:g} % of the sampled ground-truth points at random are the test set "
              "(test points lie beside training points of the same objects: optimistic)",
}
MIN_SUPPORT = 2000       # test points of a class below which its IoU is shown but not averaged


def make_table(paths: list, out_dir, max_points: int = 60_000, test_size: float = 0.15, seed: int = 0,
               n_iter: int = 6, cell: float = 0.5, classes=None, executor=None, overwrite: bool = False,
               chunk_size: int = 1_000_000, neighbourhood: bool = True, gt_free: bool = True,
               geometry: bool = True, protocols=("spatial", "random"), test_points: int | None = None,
               tile: float | None = None, buffer: float | None = None, min_support: int = MIN_SUPPORT,
               tuned: bool = True) -> dict:
    """Run every method under each protocol, write ``table1.md``, ``table1.json``,
    ``table1_iou.png`` and the models of the first protocol.

    ``table1.json`` holds the first protocol's table at its top level (``columns`` ...) and every
    protocol's under ``protocols``. A class with fewer than ``min_support`` test points is marked
    and left out of the mean (``mean_iou``; ``mean_iou_all`` keeps it).
    """
    from .split import DEFAULT_BUFFER, DEFAULT_TILE, PROTOCOLS
    out_dir = Path(out_dir)
    md_path, json_path = out_dir / "table1.md", out_dir / "table1.json"
    for p in (md_path, json_path):
        check_writable(p, overwrite)
    if not paths:
        raise InputError("--in", "no strips", "pass strips with histograms and gt_label")
    protocols = tuple(protocols)
    bad = [p for p in protocols if p not in PROTOCOLS] or ([] if protocols else ["(none)"])
    if bad:
        raise InputError("--protocol", f"unknown protocol {bad[0]!r}", f"use {' and/or '.join(PROTOCOLS)}")
    tile = DEFAULT_TILE if tile is None else tile
    buffer = DEFAULT_BUFFER if buffer is None else buffer
    has_v = all("v_norm" in strip_fields(p) for p in paths)
    results = {}
    for k, protocol in enumerate(protocols):
        log.info("table: protocol %s", protocol)
        results[protocol] = _table_one(paths, out_dir / "models" if k == 0 else None, protocol, has_v, max_points,
                                       test_size, seed, n_iter, cell, classes, executor, chunk_size, neighbourhood,
                                       gt_free, geometry, test_points, tile, buffer, min_support, tuned)
    head = results[protocols[0]]
    result = {**head, "protocols": results}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(md_path, "".join(table_markdown(results[p]) + "\n" for p in protocols) + paper_markdown(head),
                      overwrite=True)
    write_text_atomic(json_path, json.dumps(result, indent=1), overwrite=True)
    v = "" if has_v else " (no v)"
    plot_iou_bars({k: c["iou"] for k, c in head["columns"].items() if k in ("Original", "Entropy", f"Removed{v}",
                                                                           f"Flipped{v}", f"Remove-or-flip{v}")},
                  out_dir / "table1_iou.png", f"IoU per class (test split, {protocols[0]} protocol)")
    result["written"] = [str(md_path), str(json_path), str(out_dir / "table1_iou.png"), str(out_dir / "models")]
    return result


def _table_one(paths, models_dir, protocol, has_v, max_points, test_size, seed, n_iter, cell, classes, executor,
               chunk_size, neighbourhood, gt_free, geometry, test_points, tile, buffer, min_support,
               tuned=True) -> dict:
    specs = _specs(has_v, cell)
    geometry = geometry and neighbourhood
    # (column suffix, plain spec, tuned spec): each feature set gets Removed, Flipped, their tuned
    # versions and both remove-or-flip columns, named "<Method>[ tuned]<suffix>".
    variants = ([("", "hv", "hvd")] + [(" +nb", "hv_nb", "hvd_nb")] * neighbourhood
                + [(" +nb +geo", "hv_nb_geo", "hvd_nb_geo")] * geometry)
    gt_free_methods = [m for m in GT_FREE_METHODS if gt_free and (geometry or not m[3])]
    with_tuned = tuned
    used = (["h"] + [k for _, plain, tuned in variants for k in ((plain, tuned) if with_tuned else (plain,))]
            + list(dict.fromkeys(m[2] for m in gt_free_methods)))
    used = list(dict.fromkeys(used))
    t0 = time.perf_counter()
    sample = collect(paths, [specs[k] for k in used], max_points, seed, executor, chunk_size, protocol=protocol,
                     test_size=test_size, test_points=test_points, tile=tile, buffer=buffer)
    t_collect = time.perf_counter() - t0
    idx = {k: i for i, k in enumerate(used)}
    tr, te = sample.indices(test_size, seed)
    v = "" if has_v else " (no v)"
    rows: dict[str, dict] = {}
    timings = {"sampling": t_collect}

    # Columns: Entropy x2, Removed (h only), then per variant Removed / Flipped / Remove-or-flip (x2 tuned).
    n_fits = 3 + len(variants) * (3 + 3 * with_tuned) + len(gt_free_methods)
    bar = progress(total=n_fits, desc="Table 1 columns", unit="column")

    def record(name, model, report, elapsed):
        bar.update(1)
        rows[name] = {"test": report["test"], "train": report["train"]}
        timings[name] = elapsed
        if model is not None and models_dir is not None:
            slug = name.lower().replace(" ", "_").replace("+", "").replace("(", "").replace(")", "").replace("-", "_")
            model.save(models_dir / slug, overwrite=True)

    orig = {s: evaluate_decision(sample.truth[ix], sample.label[ix], sample.hist[ix], sample.label[ix],
                                 np.ones(len(ix), bool), classes) for s, ix in (("train", tr), ("test", te))}
    rows["Original"] = orig
    fitted = {}
    plan = [("Entropy", "entropy", "h", {}), ("Entropy per class", "entropy", "h", {"per_class": True}),
            ("Removed (h only)", "remove", "h", {})]
    for suffix, plain, tuned in variants:
        plan += [(f"Removed{v}{suffix}", "remove", plain, {}), (f"Flipped{v}{suffix}", "flip", plain, {})]
        if with_tuned:
            plan += [(f"Removed{v} tuned{suffix}", "remove", tuned, {"tuned": True}),
                     (f"Flipped{v} tuned{suffix}", "flip", tuned, {"tuned": True})]
    for name, method, key, kw in plan:
        log.info("table: fitting %s", name)
        t = time.perf_counter()
        model, report = fit_cleaner(method, sample, specs[key], idx[key], test_size, seed, n_iter, classes, **kw)
        fitted[name] = model
        record(name, model, report, time.perf_counter() - t)
    for suffix, key, tune in [(f" tuned{sfx}" if t else sfx, k, t)
                              for sfx, plain, tuned in variants
                              for k, t in ((plain, False), (tuned, True))[:2 if with_tuned else 1]]:
        r, f = fitted[f"Removed{v}{suffix}"], fitted[f"Flipped{v}{suffix}"]
        est = RemoveOrFlip.from_models(r.estimator, f.estimator, classes=classes, tune=tune)
        t = time.perf_counter()
        model, report = fit_cleaner("remove-or-flip", sample, specs[key], idx[key], test_size, seed, n_iter,
                                    classes, estimator=est)
        record(f"Remove-or-flip{v}{suffix}", model, report, time.perf_counter() - t)
    for name, method, key, _geo, kw in gt_free_methods:
        log.info("table: fitting %s", name)
        t = time.perf_counter()
        model, report = fit_cleaner(method, sample, specs[key], idx[key], test_size, seed, n_iter, classes, **kw)
        record(name, model, report, time.perf_counter() - t)
    options = {"protocol": protocol, "max_points": max_points, "test_points": test_points, "seed": seed,
               "n_iter": n_iter, "cell": cell, "test_size": test_size, "geometry": geometry,
               "min_support": min_support, "tuned": with_tuned, "strips": [str(p) for p in paths]}
    if sample.split is not None:
        options["tiles"] = sample.split
    bar.close()
    # Timings go to the log (-v), not into table1.json: identical runs give identical bytes.
    log.info("table timings [s]: %s", {k: round(v, 2) for k, v in timings.items()})
    return _result(rows, classes, has_v, len(sample), len(tr), len(te), timings, options,
                   sample.truth[te], min_support)


# The ground-truth-free columns: (name, method, spec key, needs geometry, fit_cleaner keywords).
GT_FREE_METHODS = [
    ("GT-free (confident learning)", "confident", "gtfree", False, {}),
    ("GT-free +geo", "confident", "gtfree_geo", True, {}),
    ("GT-free CL flip +geo", "confident", "gtfree_geo", True, {"action": "flip"}),
    ("GT-free smoothing", "smooth", "gtsmooth", False, {"gt_free": {"self_weight": 0.5}}),
    ("GT-free relabel", "relabel", "gtfree", False, {}),
    ("GT-free relabel +geo", "relabel", "gtfree_geo", True, {}),
    ("GT-free self-training +geo", "relabel", "gtfree_geo", True, {"gt_free": {"rounds": 2}}),
]


def _support(truth, ids) -> dict:
    t = np.asarray(truth, np.int64)
    counts = np.bincount(t[t < 19], minlength=19)
    return {CITYSCAPES.names[i]: int(counts[i]) for i in ids}


def _result(rows, classes, has_v, n, n_train, n_test, timings, options, test_truth=None,
            min_support: int = 0) -> dict:
    ids = class_ids(classes)
    names = [CITYSCAPES.names[i] for i in ids]
    support = _support(test_truth if test_truth is not None else [], ids)
    scored = [c for c in names if support[c] >= min_support]
    columns = {}
    for method, r in rows.items():
        iou = {c: r["test"]["iou"][c] for c in names}
        vals = [iou[c] for c in scored if iou[c] is not None]
        columns[method] = {
            "iou": iou, "mean_iou": float(np.mean(vals)) if vals else float("nan"),
            "mean_iou_all": r["test"]["mean_iou"],
            "train_mean_iou": r["train"]["mean_iou"], "removed_share": r["test"]["removed_share"],
            "flipped_share": r["test"]["flipped_share"],
            "best_mean_iou": r["test"]["evaluation"].best_mean_iou if method == "Original" else None,
        }
        for extra in ("roc_auc", "f1_weighted"):
            if extra in r["test"]:
                columns[method][extra] = {"train": r["train"][extra], "test": r["test"][extra]}
    return {"classes": names, "columns": columns, "has_v_norm": has_v, "points": n, "train_points": n_train,
            "test_points": n_test, "support": support, "scored_classes": scored,
            "options": options}


def _p(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{100 * x:.2f}"


def protocol_text(options: dict) -> str:
    o = options
    tiles = o.get("tiles") or {}
    return PROTOCOL_TEXT[o.get("protocol", "random")].format(
        tile=tiles.get("tile", 0), buffer=tiles.get("buffer", 0), pct=100 * o.get("test_size", 0.15))


def table_markdown(result: dict) -> str:
    cols = list(result["columns"])
    o = result["options"]
    protocol = o.get("protocol", "random")
    support = result.get("support") or {}
    scored = set(result.get("scored_classes", result["classes"]))
    min_support = o.get("min_support", 0)
    head = "| IoU % | test points | " + " | ".join(cols) + " |"
    lines = [f"# Table 1: label-noise cleaning — {protocol} protocol (test split)", "",
             f"Protocol: {protocol_text(o)}.", "",
             f"{result['points']:,} sampled points with ground truth ({result['train_points']:,} train, "
             f"{result['test_points']:,} test); v_norm {'used' if result['has_v_norm'] else 'absent'}."]
    if protocol == "spatial" and o.get("tiles"):
        t = o["tiles"]
        lines += ["", f"Test tiles {list(t['test_tiles'])} of {t['tile']:g} m along the street "
                  f"(axis {t['axis'][0]:.3f}, {t['axis'][1]:.3f}; {t['length']:.0f} m long)."]
    small = [c for c in result["classes"] if c not in scored]
    if small:
        lines += ["", f"† fewer than {min_support:,} test points: too small to score; shown, not in **Avg. IoU** "
                  f"({', '.join(small)}). *Avg. IoU (all)* includes them."]
    lines += ["", head, "|---|---:|" + "---:|" * len(cols)]
    for c in result["classes"]:
        mark = "" if c in scored else " †"
        lines.append(f"| {c}{mark} | {support.get(c, 0):,} | "
                     + " | ".join(_p(result["columns"][m]["iou"][c]) + ("" if c in scored else "†") for m in cols)
                     + " |")
    lines.append("| **Avg. IoU** | | " + " | ".join(f"**{_p(result['columns'][m]['mean_iou'])}**" for m in cols) + " |")
    if small:
        lines.append("| Avg. IoU (all) | | " + " | ".join(_p(result["columns"][m].get("mean_iou_all"))
                                                       for m in cols) + " |")
    lines.append("| Avg. IoU (train) | | " + " | ".join(_p(result["columns"][m]["train_mean_iou"]) for m in cols) + " |")
    lines.append("| removed % | | " + " | ".join(_p(result["columns"][m]["removed_share"]) for m in cols) + " |")
    lines.append("| flipped % | | " + " | ".join(_p(result["columns"][m]["flipped_share"]) for m in cols) + " |")
    best = result["columns"]["Original"].get("best_mean_iou")
    lines += ["", f"Best case (a vote for the true class anywhere in the histogram): {_p(best)} % mean IoU "
              "(all classes with test points)."]
    return "\n".join(lines) + "\n"


def paper_markdown(result: dict) -> str:
    lines = ["## The paper's Table 1 (real data, its random 15 % split, for comparison)", "",
             "| IoU % | " + " | ".join(PAPER_TABLE1_COLUMNS) + " |", "|---|" + "---:|" * len(PAPER_TABLE1_COLUMNS)]
    for c in result["classes"]:
        if c in PAPER_TABLE1:
            lines.append(f"| {c} | " + " | ".join(f"{v:.2f}" for v in PAPER_TABLE1[c]) + " |")
    lines.append("| **Avg. IoU** | " + " | ".join(f"**{v:.2f}**" for v in PAPER_TABLE1_MEAN) + " |")
    return "\n".join(lines) + "\n"
