"""Issue 19 part 4: GT-free cleaners against Original and the supervised Flipped, same run, spatial split.

    PYTHONPATH=. python docs/results/gtfree_runs.py OCC_DIR OUT.json [--seed 7] [--max-points 30000]

OCC_DIR: lt-occupancy output of a simulated preset (strips with hist_*, v_count, v_norm and the
simulator's gt_label). The spatial split is Table 1's (``split_from_strips``: 25 m tiles, 15 %,
4 m buffer, the seed); the supervised Flipped (h + v) and Flipped +nb are fitted as Table 1 fits
them (``fit_cleaner``-equivalent LabelFlipper, ``--n-iter 0``) on a sample of the training tiles
(``collect``, ``--max-points``); every method is then scored on **every** ground-truth point of
the test tiles (not a sample), so all columns rest on the same points. Truth is read for the
supervised fits and for scoring only; the GT-free cleaners get the arrays of
:func:`toolkit.cleaning.smoothing.cloud_arrays` (no truth field).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pickle
import time

import numpy as np

from toolkit.cleaning.confident import ConfidentCleaner
from toolkit.cleaning.gtfree import ContextRelabeller
from toolkit.cleaning.learned import LabelFlipper
from toolkit.cleaning.smoothing import SmoothOptions, cloud_arrays, smooth_scores
from toolkit.cleaning.split import TEST, split_from_strips
from toolkit.cleaning.table1 import _specs
from toolkit.cleaning.training import collect, evaluate_decision
from toolkit.features import FeatureSpec, point_features
from toolkit.histogram import majority_label
from toolkit.io.las import LasSource
from toolkit.labels import CITYSCAPES
from toolkit.labels import VOID_TRAIN_ID as VOID
from toolkit.records import PointCloud

def S1(**kw) -> SmoothOptions:
    """Run 1's candidates: the options as they were measured (0.5 m cells, unweighted, unless set)."""
    return SmoothOptions(**{"cell": 0.5, "confidence": "none", **kw})


GEO_ONLY = FeatureSpec(histogram=False, n_views=False, entropy=False, v_norm=True, geometry=True, cell=0.5)


def load_region(paths, grid, margin=3.0):
    """Every point within ``margin`` of a test tile, per strip (PointClouds) and its role."""
    out = []
    lo = np.array([t * grid.tile - margin for t in grid.test_tiles])
    hi = np.array([(t + 1) * grid.tile + margin for t in grid.test_tiles])
    for k, p in enumerate(paths):
        parts = []
        for pc in LasSource(p).chunks(1_000_000):
            s = grid.along(pc.xyz[:, :2])
            sel = ((s[:, None] >= lo[None]) & (s[:, None] < hi[None])).any(axis=1)
            if sel.any():
                parts.append(pc[sel].data)
        out.append(PointCloud(np.concatenate(parts)) if parts else None)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("occ")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--max-points", type=int, default=30_000)
    ap.add_argument("--quick", action="store_true", help="only the chosen candidates")
    ap.add_argument("--cache", default=None, help="directory for the training sample (reused when there)")
    a = ap.parse_args(argv)
    paths = sorted(glob.glob(f"{a.occ}/campaign_*/strip_*.laz"))
    grid = split_from_strips(paths, 0.15, a.seed, 25.0, 4.0)
    t0 = time.time()
    region = [r for r in load_region(paths, grid) if r is not None]
    pcs = region
    strip_of = np.concatenate([np.full(len(r), i) for i, r in enumerate(pcs)])
    allpc = PointCloud(np.concatenate([r.data for r in pcs]))
    truth = np.asarray(allpc["gt_label"])
    hist = allpc.histogram()
    label = majority_label(hist)
    role = grid.role(allpc.xyz[:, :2])
    score_mask = (role == TEST) & (truth != VOID) & (label != VOID)
    print(f"region {len(allpc):,} points, {score_mask.sum():,} scored test points ({time.time() - t0:.0f} s)", flush=True)
    # GT-free inputs: no truth field in them.
    gtfree_pc = PointCloud(allpc.data[[n for n in allpc.field_names if not n.startswith("gt_")]])
    arrays = cloud_arrays(gtfree_pc)
    results = {}
    sup = {}

    def score(name, clean, keep=None, note=""):
        keep = np.ones(len(clean), bool) if keep is None else keep
        m = score_mask
        r = evaluate_decision(truth[m], label[m], hist[m], clean[m], keep[m])
        support = np.bincount(truth[m][truth[m] < 19], minlength=19)
        results[name] = {"mean_iou": r["mean_iou"], "iou": r["iou"], "flipped_share": r["flipped_share"],
                         "removed_share": r["removed_share"], "note": note}
        print(f"{name:58s} {100 * r['mean_iou']:6.2f}  flipped {100 * r['flipped_share']:5.2f} "
              f"removed {100 * r['removed_share']:5.2f}", flush=True)
        results["_support"] = {CITYSCAPES.names[i]: int(support[i]) for i in range(19)}
        return r["mean_iou"]

    score("Original", label)
    # Supervised baselines, as Table 1 fits them (n_iter 0), on the training tiles' sample.
    specs = _specs(True, 0.5)
    t = time.time()
    cache = None if a.cache is None else f"{a.cache}/gtfree_sample_{a.seed}_{a.max_points}.pkl"
    if cache and os.path.isfile(cache):
        with open(cache, "rb") as f:
            S = pickle.load(f)
    else:
        S = collect(paths, [specs["hv"], specs["hv_nb"], GEO_ONLY, specs["gtfree_geo"]], a.max_points, a.seed,
                    protocol="spatial", test_points=2000)
        if cache:
            with open(cache, "wb") as f:
                pickle.dump(S, f)
    tr, _ = S.indices()
    print(f"training sample {len(tr):,} points ({time.time() - t:.0f} s)", flush=True)

    def feats(spec):
        return np.concatenate([point_features(r, spec) for r in pcs])

    for name, k, spec in (("Flipped (h + v) [supervised]", 0, specs["hv"]),
                          ("Flipped +nb (h + v + nb) [supervised]", 1, specs["hv_nb"])):
        f = LabelFlipper(n_iter=0, random_state=a.seed).fit(S.X[k][tr], S.truth[tr])
        sup[name] = f.predict(feats(spec)).astype(np.uint8)
        score(name, sup[name])
    base = results["Original"]["mean_iou"]
    # GT-free candidates.
    cands = []
    if not a.quick:
        cands += [("smooth, own strip, 3^3 @0.5 m, self 0.5 (= today's GT-free smoothing)",
                   S1(campaigns=False))]
        for cell in (0.25, 0.5, 1.0):
            cands.append((f"smooth, own strip, 3^3 @{cell} m", S1(cell=cell, campaigns=False)))
        cands += [("smooth, own strip, 5^5 @0.5 m, sigma 1", S1(reach=2, sigma=1.0, campaigns=False)),
                  ("smooth, own strip, entropy-weighted", S1(confidence="entropy", campaigns=False)),
                  ("smooth, own strip, views-weighted", S1(confidence="views", campaigns=False)),
                  ("smooth, own strip, 3 iterations", S1(iterations=3, campaigns=False)),
                  ("smooth, own strip, self 0", S1(self_weight=0.0, campaigns=False)),
                  ("smooth, own strip, self 1", S1(self_weight=1.0, campaigns=False)),
                  ("CRF mean-field, own strip, strength 4, 5 it", S1(mode="crf", iterations=5,
                                                                                 campaigns=False)),
                  ("smooth, all campaigns, 3^3 @0.5 m", S1()),
                  ("smooth, all campaigns, static only", S1(static_only=True)),
                  ("smooth, all campaigns, entropy-weighted", S1(confidence="entropy")),
                  ("smooth, all campaigns, views-weighted", S1(confidence="views")),
                  ("smooth, all campaigns, 3 iterations", S1(iterations=3)),
                  ("smooth, all campaigns, 3^3 @0.25 m", S1(cell=0.25)),
                  ("smooth, all campaigns, 5^5 @0.5 m sigma 1", S1(reach=2, sigma=1.0)),
                  ("CRF mean-field, all campaigns, strength 4, 5 it", S1(mode="crf", iterations=5)),
                  ("CRF mean-field, all campaigns, strength 8, 5 it", S1(mode="crf", iterations=5,
                                                                                     strength=8.0)),
                  ]
    q_by = {}
    for name, o in cands:
        t = time.time()
        q = smooth_scores(options=o, **arrays)
        new = np.where(label == VOID, label, np.argmax(q, axis=1)).astype(np.uint8)
        q_by[name] = q
        score(name, new, note=f"{o.to_dict()} ({time.time() - t:.0f} s)")
    if a.quick:
        cands = [("smooth, all campaigns, 3^3 @0.25 m, entropy-weighted", SmoothOptions(cell=0.25, confidence="entropy")),
                 ("smooth, all campaigns, 5^5 @0.25 m sigma 1, entropy-weighted",
                  SmoothOptions(cell=0.25, reach=2, sigma=1.0, confidence="entropy")),
                 ("CRF mean-field, all campaigns, @0.25 m, strength 4, 5 it, entropy-weighted",
                  SmoothOptions(mode="crf", cell=0.25, iterations=5, confidence="entropy")),
                 ("CRF mean-field, all campaigns, @0.25 m, strength 2, 5 it, entropy-weighted",
                  SmoothOptions(mode="crf", cell=0.25, iterations=5, strength=2.0, confidence="entropy")),
                 ("smooth, all campaigns (static only), 3^3 @0.25 m, entropy-weighted",
                  SmoothOptions(cell=0.25, confidence="entropy", static_only=True))]
        for name, o in cands:
            t = time.time()
            q = smooth_scores(options=o, **arrays)
            q_by[name] = q
            score(name, np.where(label == VOID, label, np.argmax(q, axis=1)).astype(np.uint8),
                  note=f"{o.to_dict()} ({time.time() - t:.0f} s)")
    # Confident learning with a geometry-only model (shape + v, no votes) of the majority labels.
    for key, k in (("geometry only", 2),) + ((("nb votes + geometry", 3),) if not a.quick else ()):
        spec = GEO_ONLY if k == 2 else specs["gtfree_geo"]
        cl = ConfidentCleaner(action="flip", random_state=a.seed).fit(S.X[k][tr], S.label[tr], groups=S.group[tr])
        X = feats(spec)
        c, kp, _ = cl.decide(X, label)
        score(f"CL flip, {key} model (out-of-fold)", c, kp)
        P = np.zeros((len(X), 19))
        P[:, cl.classes_] = cl.predict_proba(X)
        q_by[f"P {key}"] = P
        if k == 2:
            Xg = X
    # Own votes x the geometry model's prior, and self-training (the model refitted on the labels
    # the first round gave the training points): ContextRelabeller on shape + v only.
    for rounds in (1, 2):
        rl = ContextRelabeller(rounds=rounds, random_state=a.seed).fit(S.X[2][tr], S.label[tr], hist=S.hist[tr])
        c, kp, _ = rl.decide(Xg, label, hist)
        score(f"own votes x geometry prior{' (self-trained, 2 rounds)' if rounds == 2 else ''}", c, kp)
    # Combinations: the smoothed votes times the geometry model's prior (no truth either).
    P = q_by["P geometry only"]
    for sm in [n for n in q_by if not n.startswith("P ")]:
        if not a.quick and not sm.startswith(("smooth, all campaigns, 3^3 @0.25", "CRF mean-field, all campaigns, strength 4")):
            continue
        for beta in (0.3, 1.0):
            sc = np.log(q_by[sm] + 0.05) + beta * np.log(np.clip(P, 1e-4, 1))
            new = np.where(label == VOID, label, np.argmax(sc, axis=1)).astype(np.uint8)
            score(f"{sm} x geometry prior^{beta}", new)
    with open(a.out, "w") as f:
        json.dump({"base": base, "results": results, "split": grid.to_dict(), "seed": a.seed,
                   "max_points": a.max_points}, f, indent=1)


def table_md(paths) -> str:
    """The page's table from one or more runs' JSON (the same split and test points in each):
    mean IoU over Table 1's scored classes (>= 2,000 test points), over the classes with test
    points, Table 1's "all" figure (classes with truth or prediction), the gain over Original of
    the first, and the IoU of every class with test points."""
    rows, sup = {}, None
    for p in paths:
        with open(p) as f:
            d = json.load(f)
        r = dict(d["results"])
        sup = r.pop("_support")
        for k, v in r.items():
            rows.setdefault(k, v)
    present = [c for c, n in sup.items() if n > 0]
    scored = [c for c in present if sup[c] >= 2000]
    mean = lambda iou, cs: 100 * float(np.mean([iou[c] or 0.0 for c in cs]))
    base = mean(rows["Original"]["iou"], scored)
    base_p = mean(rows["Original"]["iou"], present)
    lines = ["| method | Avg. IoU (≥ 2,000 test pts) | gain | Avg. IoU (classes with test pts) | gain | "
             "Avg. IoU (all, Table 1's) | flipped % | " + " | ".join(present) + " |",
             "|---|---:|---:|---:|---:|---:|---:|" + "---:|" * len(present),
             "| test points | | | | | | | " + " | ".join(f"{sup[c]:,}" + ("" if c in scored else " †") for c in present)
             + " |"]
    for k, v in rows.items():
        iou = v["iou"]
        a, b = mean(iou, scored), mean(iou, present)
        lines.append(f"| {k} | {a:.2f} | {a - base:+.2f} | {b:.2f} | {b - base_p:+.2f} | {100 * v['mean_iou']:.2f} | "
                     f"{100 * v['flipped_share']:.2f} | "
                     + " | ".join("–" if iou[c] is None else f"{100 * iou[c]:.1f}" for c in present) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys
    if sys.argv[1:2] == ["--table"]:
        print(table_md(sys.argv[2:]))
    else:
        main()
