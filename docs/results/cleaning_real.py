"""Issue 19 part 3: every sim-trained learned cleaner of Table 1 on the real frames, scored on the boxes.

    PYTHONPATH=. nice -n 10 python docs/results/cleaning_real.py --sim OCC_DIR --real REAL_OUT --work WORK \
        [--md OUT.md] [--seed 7] [--max-points 30000] [--test-points 20000] [--only SLUG ...] [--train-only]
        [--guards none auto] [--sim-guards] [--guard-after] [--md-only]

OCC_DIR: lt-occupancy output of a simulated preset (hist_*, v_norm, gt_label), e.g. the `small`
preset. REAL_OUT: the working directory of `make real` (`python -m tools.real_frames --out
REAL_OUT`): its `kitti/`, `nuscenes/` datasets and their `*_transfer/` outputs.

1. Training (once; models kept in WORK/models and reused): one spatial-split sample of the
   simulated strips (`toolkit.cleaning.training.collect`, `max_points` training points and
   `test_points` test-tile points, seed 7) with the columns of every model, then the Table 1
   methods as `lt-clean table` fits them (`fit_cleaner`, no hyper-parameter search, `--n-iter 0`):
   Removed, Flipped, Remove-or-flip, plain and tuned, on the histogram (+nb, +nb +geo) without v,
   and the plain three with v (h + v). Each model carries its simulated spatial-test scores and the
   training feature profile (`toolkit.cleaning.model_io.feature_profile`).
2. `--sim-guards`: the spatial test split's mean IoU (the paper's 14 classes) of every saved model
   under each guard of `ApplyOptions.guard` (none, things, strict, auto), the training feature
   profile refreshed from the same sample, and the domain table (total-variation distance of every
   feature, simulated test tiles and real frames against the training points).
3. Real frames: every model through `toolkit.cleaning.apply` (`--unknown keep`, `--guards`), each
   cleaned strip scored by `toolkit.evaluation_boxes.score_strip` (what `lt-evaluate --boxes` maps
   over strips): car / person IoU, precision, recall and coverage, per frame and pooled. A model
   trained with v is refused on the frames (no campaign count): its row says so. `--guard-after`
   adds the guard-auto rows from the guard-none decisions (:func:`guard_after`).

Writes WORK/cleaning_real.json (every count) and, with --md, the tables.
"""

from __future__ import annotations

import argparse
import glob
import json
import time
from pathlib import Path

import numpy as np

from toolkit.cleaning import ApplyOptions, apply
from toolkit.cleaning.learned import RemoveOrFlip
from toolkit.cleaning.model_io import domain_counts, domain_distances, feature_profile, load_model
from toolkit.cleaning.neighbourhood import strip_features
from toolkit.histogram import majority_label
from toolkit.labels import VOID_TRAIN_ID
from toolkit.cleaning.training import collect, evaluate_decision, fit_cleaner
from toolkit.errors import InputError
from toolkit.evaluation import EvaluateOptions, _boxes_plan
from toolkit.evaluation_boxes import BoxCounts, BoxScore, score_strip
from toolkit.features import FeatureSpec

SOURCES = ("kitti", "nuscenes")
SPECS = {
    "h": FeatureSpec(v_norm=False),
    "hd": FeatureSpec(v_norm=False, derived=True),
    "h_nb": FeatureSpec(v_norm=False, neighbourhood=True),
    "hd_nb": FeatureSpec(v_norm=False, neighbourhood=True, derived=True),
    "h_nb_geo": FeatureSpec(v_norm=False, neighbourhood=True, geometry=True),
    "hd_nb_geo": FeatureSpec(v_norm=False, neighbourhood=True, derived=True, geometry=True),
    "hv": FeatureSpec(v_norm=True),
    "hv_nb": FeatureSpec(v_norm=True, neighbourhood=True),
    "hv_nb_geo": FeatureSpec(v_norm=True, neighbourhood=True, geometry=True),
}
METHODS = (("Removed", "remove"), ("Flipped", "flip"), ("Remove-or-flip", "remove-or-flip"))


def cleaners() -> list[dict]:
    """Table 1's learned columns: (h) without v, plain and tuned, x (none, +nb, +nb +geo); (h + v) plain."""
    out = []
    groups = [("(h)", "", "h", "hd"), ("(h)", " +nb", "h_nb", "hd_nb"), ("(h)", " +nb +geo", "h_nb_geo", "hd_nb_geo")]
    for feat, suffix, plain, tuned in groups:
        for is_tuned, key in ((False, plain), (True, tuned)):
            for name, method in METHODS:
                t = " tuned" if is_tuned else ""
                out.append({"name": f"{name} {feat}{t}{suffix}", "method": method, "spec": key, "tuned": is_tuned,
                            "slug": f"{method.replace('-', '')}_{key}{'_t' if is_tuned else ''}"})
    for suffix, key in (("", "hv"), (" +nb", "hv_nb"), (" +nb +geo", "hv_nb_geo")):
        for name, method in METHODS:
            out.append({"name": f"{name} (h + v){suffix}", "method": method, "spec": key, "tuned": False,
                        "slug": f"{method.replace('-', '')}_{key}"})
    return out


def train_models(sim: list[str], models: Path, todo: list[dict], a) -> dict:
    """Fit every model of ``todo`` that is not in ``models`` yet on one sample; returns the
    simulated spatial-test scores per slug (guard off / on)."""
    keys = list(dict.fromkeys(c["spec"] for c in todo))
    t = time.time()
    sample = collect(sim, [SPECS[k] for k in keys], a.max_points, a.seed, protocol="spatial",
                     test_points=a.test_points, need_truth=True)
    print(f"sample: {len(sample):,} points, {int(sample.test.sum()):,} in test tiles ({time.time() - t:.0f} s)",
          flush=True)
    idx = {k: i for i, k in enumerate(keys)}
    tr, te = sample.indices(0.15, a.seed)
    fitted, sim_scores = {}, {}
    order = sorted(todo, key=lambda c: c["method"] == "remove-or-flip")     # the parts before their combination
    for c in order:
        kw = {"tuned": True} if c["tuned"] else {}
        t = time.time()
        if c["method"] == "remove-or-flip":
            parts = [fitted.get((m, c["spec"], c["tuned"])) for m in ("remove", "flip")]
            est = (RemoveOrFlip.from_models(parts[0].estimator, parts[1].estimator, tune=c["tuned"])
                   if all(parts) else None)
            model, report = fit_cleaner("remove-or-flip", sample, SPECS[c["spec"]], idx[c["spec"]], seed=a.seed,
                                        n_iter=0, estimator=est, **({} if est is not None else kw))
        else:
            model, report = fit_cleaner(c["method"], sample, SPECS[c["spec"]], idx[c["spec"]], seed=a.seed,
                                        n_iter=0, **kw)
            fitted[(c["method"], c["spec"], c["tuned"])] = model
        model.info["strips"] = sim
        model.info["feature_profile"] = feature_profile(sample.X[idx[c["spec"]]][tr], model.features)
        model.save(models / c["slug"], overwrite=True)
        X = sample.X[idx[c["spec"]]][te]
        scores = {}
        for guard in GUARDS:
            clean, keep, _ = model.decide(sample.hist[te], X, unknown="keep", guard=guard)
            r = evaluate_decision(sample.truth[te], sample.label[te], sample.hist[te], clean, keep)
            scores[guard] = {"original_mean_iou": r["original_mean_iou"], "mean_iou": r["mean_iou"],
                             "removed_share": r["removed_share"], "flipped_share": r["flipped_share"]}
        sim_scores[c["slug"]] = scores
        print(f"trained {c['slug']}: sim spatial test mIoU {100 * scores['none']['original_mean_iou']:.2f} -> "
              f"{100 * scores['none']['mean_iou']:.2f} (guard {100 * scores['things']['mean_iou']:.2f}) "
              f"({time.time() - t:.0f} s)", flush=True)
    return sim_scores


GUARDS = ("none", "things", "strict", "auto")


def sim_guard_scores(sim: list[str], models: Path, todo: list[dict], guards, a) -> dict:
    """The simulated spatial test split's mean IoU of every saved model under each guard (the
    same sample as the training: same strips, specs, seed and budgets)."""
    keys = list(dict.fromkeys(c["spec"] for c in cleaners()))
    sample = collect(sim, [SPECS[k] for k in keys], a.max_points, a.seed, protocol="spatial",
                     test_points=a.test_points, need_truth=True)
    idx = {k: i for i, k in enumerate(keys)}
    tr, te = sample.indices(0.15, a.seed)
    out = {}
    for c in todo:
        model = load_model(models / c["slug"])
        # the training profile again (the models trained before the binned profile carry quantiles)
        model.info["feature_profile"] = feature_profile(sample.X[idx[c["spec"]]][tr], model.features)
        model.save(models / c["slug"], overwrite=True)
        X = sample.X[idx[c["spec"]]][te]
        out[c["slug"]] = {"domain_test": domain_distances(model.info["feature_profile"], domain_counts(
            model.info["feature_profile"], X, model.features))}
        for guard in guards:
            clean, keep, _ = model.decide(sample.hist[te], X, unknown="keep", guard=guard)
            r = evaluate_decision(sample.truth[te], sample.label[te], sample.hist[te], clean, keep)
            out[c["slug"]][guard] = {k: r[k] for k in ("original_mean_iou", "mean_iou", "removed_share",
                                                       "flipped_share")}
        print(c["slug"], {g: round(100 * v["mean_iou"], 2) for g, v in out[c["slug"]].items() if g in GUARDS},
              flush=True)
    return out


def real_domain(real: Path, models: Path) -> dict:
    """Per no-v feature set and source: the total-variation distance of every feature between the
    frames' decided points and the training profile (the model of that feature set, Flipped)."""
    out = {}
    for key in ("h", "h_nb", "h_nb_geo"):
        model = load_model(models / f"flip_{key}")
        prof = model.info.get("feature_profile")
        for src in SOURCES:
            counts: dict = {}
            for p in sorted((real / f"{src}_transfer").glob("*/*.laz")):
                for pc, X in strip_features(p, model.spec):
                    voted = majority_label(pc.histogram()) != VOID_TRAIN_ID
                    for k, v in domain_counts(prof, X[voted], model.features).items():
                        counts[k] = (np.asarray(counts[k]) + v).tolist() if k in counts else v
            out.setdefault(key, {})[src] = domain_distances(prof, counts)
    return out


def score_source(real: Path, src: str, cleaned: Path | None) -> dict:
    """{frame: {"original": counts, "cleaned": counts}} of one source; ``cleaned``: the cleaned transfer."""
    tr = real / f"{src}_transfer"
    plan = _boxes_plan([tr], EvaluateOptions(), real / src, True)
    out = {}
    for item, name in zip(plan["items"], plan["names"]):
        path = item[0] if cleaned is None else str(cleaned / Path(item[0]).relative_to(tr))
        r = score_strip(path, *item[1:], min_depth=plan["min_depth"], max_range=plan["max_range"],
                        time_window=plan["window"])
        out[f"{src} {name.split('/')[-1]}"] = r
    return out


def run_real(real: Path, work: Path, models: Path, todo: list[dict], guards: tuple[str, ...],
             save=lambda rows: None) -> dict:
    rows = {}
    for c in todo:
        for guard in guards:
            t = time.time()
            key = c["slug"] + ("" if guard == "none" else f"+{guard}")
            per, refused = {}, None
            for src in SOURCES:
                out = work / "clean" / key / src
                try:
                    rep = apply(real / f"{src}_transfer", models / c["slug"], out,
                                ApplyOptions(unknown="keep", guard=guard), overwrite=True)
                except InputError as exc:
                    refused = str(exc)
                    break
                per.update({k: {**v, "apply": rep.to_dict()} for k, v in score_source(real, src, out).items()})
            rows[key] = {"name": c["name"] + ("" if guard == "none" else f", guard {guard}"), "slug": c["slug"],
                         "guard": guard, "frames": per if refused is None else {}, "refused": refused}
            print(f"{key}: {'refused: ' + refused if refused else 'scored'} ({time.time() - t:.0f} s)", flush=True)
            save(rows)
    return rows


def guard_after(real: Path, work: Path, todo: list[dict], guard: str, name: str, save) -> None:
    """Rows ``<slug>+<name>``: ``guard`` applied to each model's own decisions on the frames (the
    guard-none outputs in WORK/clean/<slug>: :func:`~toolkit.cleaning.model_io.guard_decisions` is a
    pure function of the histogram and the decisions, so this equals applying the model with that
    guard, without computing the features again). ``auto`` on the frames is ``strict``: every frame is
    one chunk and far from the training data (the domain table)."""
    from toolkit.cleaning.model_io import guard_decisions
    from toolkit.io.las import LasSource, LasWriter
    rows = {}
    for c in todo:
        t = time.time()
        src_dir = work / "clean" / c["slug"]
        if not src_dir.is_dir():
            continue
        per = {}
        for src in SOURCES:
            out = work / "clean" / f"{c['slug']}+{name}" / src
            for p in sorted((src_dir / src).glob("*/*.laz")):
                target = out / p.parent.name / p.name
                target.parent.mkdir(parents=True, exist_ok=True)
                s_ = LasSource(p)
                with LasWriter(target, overwrite=True, crs=s_.crs, classification_from="clean_label") as w:
                    for pc in s_.chunks(1_000_000):
                        hist = pc.histogram()
                        clean, keep, action = guard_decisions(hist, majority_label(hist), pc["clean_label"],
                                                              pc["keep"].astype(bool), pc["clean_action"], guard)
                        w.write(pc.with_fields(clean_label=clean, keep=keep.astype(np.uint8), clean_action=action))
            per.update(score_source(real, src, out))
        rows[f"{c['slug']}+{name}"] = {"name": f"{c['name']}, guard {name}", "slug": c["slug"], "guard": name,
                                       "frames": per, "refused": None, "from": f"guard-none decisions + {guard}"}
        print(f"{c['slug']}+{name}: scored ({time.time() - t:.0f} s)", flush=True)
        save(rows)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", type=Path, required=True)
    ap.add_argument("--real", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--max-points", type=int, default=30_000)
    ap.add_argument("--test-points", type=int, default=20_000)
    ap.add_argument("--only", nargs="*", default=None, help="slugs of the cleaners to run")
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--guards", nargs="+", choices=GUARDS, default=list(GUARDS), help="apply's guards to measure")
    ap.add_argument("--guard-after", action="store_true",
                    help="rows with guard auto from the guard-none outputs in WORK/clean (see guard_after)")
    ap.add_argument("--md-only", action="store_true", help="write --md from WORK/cleaning_real.json (no run)")
    ap.add_argument("--sim-guards", action="store_true",
                    help="score the saved models under every guard on the simulated spatial test split again")
    a = ap.parse_args(argv)
    sim = sorted(glob.glob(f"{a.sim}/campaign_*/strip_*.laz"))
    models = a.work / "models"
    models.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cleaners() if not a.only or c["slug"] in a.only]
    result_path = a.work / "cleaning_real.json"
    result = json.loads(result_path.read_text()) if result_path.is_file() else {"sim": {}, "rows": {}}
    need = [c for c in todo if not (models / f"{c['slug']}.json").is_file()]
    if need:
        # remove-or-flip is fitted from its remover and flipper: refit those with it
        slugs = {c["slug"] for c in need}
        parts = {(m, c["spec"], c["tuned"]) for c in need if c["method"] == "remove-or-flip" for m in ("remove", "flip")}
        need += [c for c in cleaners() if (c["method"], c["spec"], c["tuned"]) in parts and c["slug"] not in slugs]
        result["sim"].update(train_models(sim, models, need, a))
        result_path.write_text(json.dumps(result, indent=1))
    if a.md_only:
        a.md.write_text(markdown(result))
        return
    if a.sim_guards:
        for slug, scores in sim_guard_scores(sim, models, todo, GUARDS, a).items():
            result["sim"].setdefault(slug, {}).update(scores)
        result_path.write_text(json.dumps(result, indent=1))
    if a.sim_guards or "domain" not in result:
        result["domain"] = real_domain(a.real, models)
        result_path.write_text(json.dumps(result, indent=1))
    if a.train_only:
        return
    real_orig = {}
    for src in SOURCES:
        real_orig.update(score_source(a.real, src, None))
    result["original"] = {k: v["original"] for k, v in real_orig.items()}
    def save(rows):      # after every row: a long run that is stopped keeps what it measured
        result["rows"].update(rows)
        result_path.write_text(json.dumps(result, indent=1))
    if a.guard_after:
        guard_after(a.real, a.work, todo, "strict", "auto", save)
    else:
        run_real(a.real, a.work, models, todo, tuple(a.guards), save)
    result_path.write_text(json.dumps(result, indent=1))
    if a.md is not None:
        a.md.write_text(markdown(result))
        print(f"wrote {a.md}")


# -- tables ---------------------------------------------------------------------------------------

def _score(counts: list[dict]) -> BoxScore:
    total = None
    for c in counts:
        bc = BoxCounts.from_dict(c)
        total = bc if total is None else total + bc
    return BoxScore.from_counts(total)


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def _fig(s: BoxScore, cls: str, key: str):
    return s.classes.get(cls, {}).get(key)


def _change(b: BoxScore, c: BoxScore, cls: str) -> str:
    vb, vc = _fig(b, cls, "iou"), _fig(c, cls, "iou")
    if vb is None and vc is None:
        return "–"
    if vb is None or vc is None:
        return f"{_pct(vb)} → {_pct(vc)}"
    d = 100 * (vc - vb)
    return f"{_pct(vb)} → {_pct(vc)} ({'**' if d < -0.05 else ''}{d:+.1f}{'**' if d < -0.05 else ''})"


def _frame(name: str) -> str:
    return "nuScenes keyframe" if name.startswith("nuscenes") else name.replace("kitti", "KITTI")


def _after(result, slug, guard, cls, key="iou", frames=None):
    row = result["rows"].get(slug if guard == "none" else f"{slug}+{guard}")
    if row is None:
        return None, "(not run)"
    if row["refused"]:
        return None, "refused"
    frames = frames or list(result["original"])
    s = _score([row["frames"][f]["cleaned"] for f in frames])
    return s, (_pct(s.coverage) if cls == "coverage" else _pct(_fig(s, cls, key)))


def _bold_if_lower(before, text):
    try:
        return f"**{text}**" if before is not None and float(text) < 100 * before - 0.05 else text
    except ValueError:
        return text


def markdown(result: dict, default_guard: str = "auto") -> str:
    frames = list(result["original"])
    orig = _score(list(result["original"].values()))
    sim = result["sim"]
    guards = [g for g in GUARDS if any(k.endswith(f"+{g}") for k in result["rows"])]
    guards = ["none"] + guards
    md = []
    # A: pooled IoU under every guard
    gl = " / ".join(guards)
    md += [f"| cleaner (trained on the simulated small preset) | sim spatial test mIoU % ({gl}) "
           f"| pooled car IoU % ({gl}) | pooled person IoU % ({gl}) | pooled coverage % ({gl}) |",
           "|---|---:|---:|---:|---:|",
           f"| transferred labels (no cleaner) | {100 * next(iter(sim.values()))['none']['original_mean_iou']:.2f} "
           f"| {_pct(_fig(orig, 'car', 'iou'))} | {_pct(_fig(orig, 'person', 'iou'))} | {_pct(orig.coverage)} |"]
    for c in cleaners():
        slug = c["slug"]
        if slug not in sim and not any(r["slug"] == slug for r in result["rows"].values()):
            continue
        simc = " / ".join(f"{100 * sim[slug][g]['mean_iou']:.2f}" if g in sim.get(slug, {}) else "–" for g in guards)
        refused = result["rows"].get(slug, {}).get("refused")
        if refused:
            md.append(f"| {c['name']} | {simc} | refused (no v_norm on the frames) | refused | – |")
            continue
        cells = []
        for cls, before in (("car", _fig(orig, "car", "iou")), ("person", _fig(orig, "person", "iou")),
                            ("coverage", None)):
            cells.append(" / ".join(_bold_if_lower(before, _after(result, slug, g, cls)[1]) for g in guards))
        md.append(f"| {c['name']} | {simc} | " + " | ".join(cells) + " |")
    # B: precision / recall with the default guard and without
    md += ["", f"Precision and recall, pooled (guard none → {default_guard}):", "",
           "| cleaner | car P % | car R % | person P % | person R % |", "|---|---:|---:|---:|---:|",
           f"| transferred labels | {_pct(_fig(orig, 'car', 'precision'))} | {_pct(_fig(orig, 'car', 'recall'))} | "
           f"{_pct(_fig(orig, 'person', 'precision'))} | {_pct(_fig(orig, 'person', 'recall'))} |"]
    for c in cleaners():
        row = result["rows"].get(c["slug"])
        if row is None or row["refused"]:
            continue
        cells = []
        for cls in ("car", "person"):
            for key in ("precision", "recall"):
                cells.append(" → ".join(_after(result, c["slug"], g, cls, key)[1] for g in ("none", default_guard)))
        md.append(f"| {c['name']} | " + " | ".join(cells) + " |")
    # C: per frame, the default guard
    md += ["", f"Per frame, car / person IoU % after cleaning with guard none → {default_guard} (before: "
           + "; ".join(f"{_frame(f)} {_pct(_fig(_score([result['original'][f]]), 'car', 'iou'))} / "
                       f"{_pct(_fig(_score([result['original'][f]]), 'person', 'iou'))}" for f in frames)
           + "; – : no truth points of the class and none predicted):", "",
           "| cleaner | " + " | ".join(_frame(f) for f in frames) + " |", "|---|" + "---:|" * len(frames)]
    for c in cleaners():
        row = result["rows"].get(c["slug"])
        if row is None or row["refused"]:
            continue
        cells = []
        for f in frames:
            b = _score([result["original"][f]])
            parts = []
            for cls in ("car", "person"):
                parts.append(" → ".join(_bold_if_lower(_fig(b, cls, "iou"), _after(result, c["slug"], g, cls,
                                                                                    frames=[f])[1])
                                        for g in ("none", default_guard)))
            cells.append(" / ".join(parts))
        md.append(f"| {c['name']} | " + " | ".join(cells) + " |")
    # E: what each guard costs on the simulator's spatial split
    sg = [g for g in GUARDS if any(g in v for v in sim.values())]
    md += ["", "The guards on the simulator's spatial test split (mean IoU %, the paper's 14 classes; original "
           f"{100 * next(iter(sim.values()))['none']['original_mean_iou']:.2f}):", "",
           "| cleaner | " + " | ".join(f"guard {g}" for g in sg) + " |", "|---|" + "---:|" * len(sg)]
    for c in cleaners():
        if c["slug"] in sim:
            md.append(f"| {c['name']} | " + " | ".join(f"{100 * sim[c['slug']][g]['mean_iou']:.2f}"
                                                       if g in sim[c["slug"]] else "–" for g in sg) + " |")
    # D: the domain check
    dom = result.get("domain")
    if dom:
        feats = list(dict.fromkeys(k for key in dom.values() for src in key.values() for k in src))
        show = [f for f in feats if not f.startswith(("h_", "nb_h_"))]
        test = {k: sim.get(f"flip_{k}", {}).get("domain_test", {}) for k in dom}
        md += ["", "Domain check: total-variation distance of each feature between the points a model decides on "
               "and its simulated training points (0: the same distribution, 1: disjoint; warned above "
               "0.5), for the simulated test tiles and the real frames (the Flipped model of each feature set; "
               "the 19 h_* and nb_h_* histogram shares: their largest):", "",
               "| features | data | " + " | ".join(show) + " | largest h_* | largest nb_h_* |",
               "|---|---|" + "---:|" * (len(show) + 2)]
        for key, per in dom.items():
            for src, d in [("sim test tiles", test[key])] + list(per.items()):
                hs = [v for k, v in d.items() if k.startswith("h_")]
                nbs = [v for k, v in d.items() if k.startswith("nb_h_")]
                md.append(f"| {key} | {src} | " + " | ".join(f"{d[f]:.2f}" if f in d else "" for f in show)
                          + f" | {max(hs):.2f} | " + (f"{max(nbs):.2f}" if nbs else "") + " |")
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    main()
