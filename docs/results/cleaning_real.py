"""Issue 19 part 3: cleaners trained on a simulated preset, applied to the real frames, scored on the boxes.

    PYTHONPATH=. python docs/results/cleaning_real.py --sim OCC_DIR --real REAL_OUT --work WORK \
        [--md docs/results/cleaning_real.md] [--seed 7] [--max-points 30000]

OCC_DIR: lt-occupancy output of a simulated preset (hist_*, v_norm, gt_label), e.g. the `small` preset.
REAL_OUT: the working directory of `make real` (`python -m tools.real_frames --out REAL_OUT`):
its `kitti/`, `nuscenes/` datasets and their `*_transfer/` outputs. For every cleaner: train it on
the simulated strips (`toolkit.cleaning.train`, the spatial protocol, `--n-iter 0`; models kept
in WORK/models and reused), apply it to each real transfer (`toolkit.cleaning.apply`,
`--unknown keep`), score with `toolkit.evaluation.run(boxes=True)` (what `lt-evaluate --boxes`
runs: original and cleaned against the boxes), and write one table of car / person IoU and
coverage, original against cleaned, per source and pooled.

v_norm: a single real frame is one campaign (lt-occupancy skips frames campaigns), so it has no
v_norm. The main rows use models trained **without** v (`--no-v`); one row applies a model
trained with v to the frames with v_norm set to 1 (every point "seen by every campaign there
is"), to show what that constant does.
"""

from __future__ import annotations

import argparse
import glob
import json
import shutil
import time
from pathlib import Path

import numpy as np

from toolkit import evaluation
from toolkit.cleaning import ApplyOptions, TrainOptions, apply
from toolkit.cleaning.training import collect, fit_cleaner
from toolkit.cleaning.smoothing import SmoothOptions, smooth_strip
from toolkit.evaluation_boxes import BoxCounts, BoxScore
from toolkit.io.las import LasSource, LasWriter

SOURCES = ("kitti", "nuscenes")
NO_V = dict(v_norm=False, n_iter=0, protocol="spatial")
CLEANERS = [
    # (name, slug, TrainOptions keywords or the block smoother's SmoothOptions, needs v_norm = 1 frames)
    ("Entropy (zero-entropy filter)", "entropy", dict(method="entropy", **NO_V), False),
    ("Removed (h)", "removed_h", dict(method="remove", **NO_V), False),
    ("Flipped (h)", "flipped_h", dict(method="flip", **NO_V), False),
    ("Remove-or-flip (h)", "rof_h", dict(method="remove-or-flip", **NO_V), False),
    ("Flipped +nb (h)", "flipped_nb", dict(method="flip", neighbourhood=True, **NO_V), False),
    ("Flipped +nb +geo (h)", "flipped_nb_geo", dict(method="flip", neighbourhood=True, geometry=True, **NO_V), False),
    ("Remove-or-flip +nb +geo (h)", "rof_nb_geo", dict(method="remove-or-flip", neighbourhood=True, geometry=True,
                                                       **NO_V), False),
    ("Flipped (h + v), frames with v_norm = 1", "flipped_hv", dict(method="flip", v_norm=True, n_iter=0,
                                                                    protocol="spatial"), True),
    ("GT-free confident learning (no v)", "gtfree_cl", dict(method="confident", **NO_V), False),
    ("GT-free confident learning +geo, flip (no v)", "gtfree_cl_geo_flip",
     dict(method="confident", geometry=True, action="flip", **NO_V), False),
    ("GT-free smoothing (VoteSmoother, self 0.5)", "gtfree_smooth", dict(method="smooth", **NO_V), False),
    ("GT-free block smoothing (own frame, 0.5 m, 3 iterations)", "block_smooth",
     SmoothOptions(cell=0.5, confidence="none", campaigns=False, iterations=3), False),
    ("GT-free block smoothing, SmoothOptions() (0.25 m, entropy-weighted)", "block_smooth_default", SmoothOptions(),
     False),
]


def with_v_norm(src_dir: Path, out_dir: Path) -> Path:
    """A copy of a transfer output with v_count = 1, v_norm = 1 on every point (and its transfer.json)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for p in sorted(src_dir.glob("*/*.laz")):
        target = out_dir / p.parent.name / p.name
        target.parent.mkdir(parents=True, exist_ok=True)
        src = LasSource(p)
        with LasWriter(target, overwrite=True, crs=src.crs) as w:
            for pc in src.chunks(1_000_000):
                w.write(pc.with_fields(v_count=np.ones(len(pc), np.uint8), v_norm=np.ones(len(pc), np.float32)))
    shutil.copy(src_dir / "transfer.json", out_dir / "transfer.json")
    return out_dir


def counts_of(score_dir: Path) -> dict:
    card = json.loads((score_dir / "scorecard.json").read_text())
    return card


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", type=Path, required=True)
    ap.add_argument("--real", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--max-points", type=int, default=30_000)
    ap.add_argument("--only", nargs="*", default=None, help="slugs of the cleaners to run")
    a = ap.parse_args(argv)
    sim = sorted(glob.glob(f"{a.sim}/campaign_*/strip_*.laz"))
    models = a.work / "models"
    models.mkdir(parents=True, exist_ok=True)
    rows = {}
    timings = {}
    todo = [c for c in CLEANERS if not a.only or c[1] in a.only]
    need = [(slug, TrainOptions(max_points=a.max_points, seed=a.seed, **kw)) for _, slug, kw, _ in todo
            if isinstance(kw, dict) and not (models / f"{slug}.json").is_file()]
    t = time.time()
    if need:
        # One sample of the simulated strips for every model (what `lt-clean train` samples, once).
        specs = list(dict.fromkeys(o.feature_spec(has_v=True) for _, o in need))
        sample = collect(sim, specs, a.max_points, a.seed, protocol="spatial", test_points=5000,
                         need_truth=True)
        for slug, o in need:
            spec = o.feature_spec(has_v=True)
            kwargs = {"action": o.action} if o.method == "confident" else {}
            model, _ = fit_cleaner(o.method, sample, spec, specs.index(spec), seed=a.seed, n_iter=0, **kwargs)
            model.info["strips"] = sim
            model.save(models / slug, overwrite=True)
            print(f"trained {slug} ({time.time() - t:.0f} s)", flush=True)
    timings["training (all models, one sample)"] = round(time.time() - t, 1)
    for name, slug, kw, needs_v in todo:
        model = models / slug
        t = time.time()
        per = {}
        for src in SOURCES:
            tr = a.real / f"{src}_transfer"
            if needs_v:
                tr = with_v_norm(tr, a.work / "v1" / src)
            out = a.work / "clean" / slug / src
            if isinstance(kw, SmoothOptions):       # the block smoother: a frame is one strip
                for p in sorted(tr.glob("*/*.laz")):
                    target = out / p.parent.name / p.name
                    target.parent.mkdir(parents=True, exist_ok=True)
                    smooth_strip((str(p), str(target)), kw.to_dict(), overwrite=True)
            else:
                apply(tr, model, out, ApplyOptions(unknown="keep"), overwrite=True)
            shutil.copy(a.real / f"{src}_transfer" / "transfer.json", out / "transfer.json")
            score = a.work / "score" / slug / src
            evaluation.run(out, score, dataset=a.real / src, boxes=True, overwrite=True)
            per[src] = counts_of(score)
        timings[slug] = round(time.time() - t, 1)
        rows[name] = per
        print(name, timings[slug], flush=True)
    (a.work / "cleaning_real.json").write_text(json.dumps({"rows": rows, "timings": timings}, indent=1))
    if a.md is not None:
        a.md.write_text(markdown(rows, timings, a))
        print(f"wrote {a.md}")


def _score(cards: list[dict], which: str) -> BoxScore:
    total = None
    for c in cards:
        counts = BoxCounts.from_dict(c[which]["counts"])
        total = counts if total is None else total + counts
    return BoxScore.from_counts(total)


def _cell(before: BoxScore, after: BoxScore, cls: str) -> str:
    b = before.classes.get(cls, {}).get("iou")
    c = after.classes.get(cls, {}).get("iou")
    if b is None or c is None:
        return "–"
    return f"{100 * b:.1f} → {100 * c:.1f} ({100 * (c - b):+.1f})"


def _cov(before: BoxScore, after: BoxScore) -> str:
    return f"{100 * before.coverage:.1f} → {100 * after.coverage:.1f}"


def markdown(rows: dict, timings: dict, a) -> str:
    head = ("| cleaner (trained on the simulated preset) | " + " | ".join(
        f"{src} car IoU % | {src} person IoU %" for src in SOURCES)
        + " | pooled car IoU % | pooled person IoU % | pooled coverage % |")
    lines = [head, "|---|" + "---:|" * (2 * len(SOURCES) + 3)]
    for name, per in rows.items():
        cells = []
        for src in SOURCES:
            card = per[src]
            o, c = _score([card], "original"), _score([card], "cleaned")
            cells += [_cell(o, c, "car"), _cell(o, c, "person")]
        o, c = _score(list(per.values()), "original"), _score(list(per.values()), "cleaned")
        cells += [_cell(o, c, "car"), _cell(o, c, "person"), _cov(o, c)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
