"""``make real``: the real-data scorecard on every real frame in ../shared/data.

    python -m tools.real_frames                       # what `make real` runs
    python -m tools.real_frames --segment-args "--model espnet --weights W.pth" --md /tmp/x.md

Runs, each step as the library call its lt-* command makes (so with its checks):
``toolkit.importers.run`` (KITTI object training 000000–000002, the nuScenes keyframe) →
``toolkit.segment.run`` → ``toolkit.transfer.run`` → ``toolkit.evaluation.run(boxes=True)``, into ``--out`` (git-ignored ``real_out/``), then writes ``--md``
(``docs/results/real_frames.md``): car IoU, car precision / recall, person IoU and coverage per
frame and pooled over all frames, the coverage by distance band, and exactly what made it (model,
input size, transfer options, the equivalent lt-* commands, the commit). ``--segment-args`` and
``--transfer-args`` are the lt-segment / lt-transfer options, read by those commands' own parsers
into the options objects. Not a console script: a reproducible
lab run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import subprocess
import sys
from pathlib import Path

from toolkit.io.textfiles import load_json

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
GOALS = {"car IoU": ("car", "iou", 0.85), "person IoU": ("person", "iou", 0.55)}
COVERAGE_GOAL = 0.85


def default_segment_args(shared: Path) -> str:
    return f"--model espnetv2 --weights {shared / 'espnetv2_cityscapes' / 'espnetv2_s_2.0_city_1024x512.pth'}"


def _command(name: str, argv: list, commands: list[str]) -> None:
    """Record (and print) the lt-* command line that does what the next library call does."""
    line = f"lt-{name} " + " ".join(shlex.quote(_shown(a)) for a in argv)
    print(f"$ {line}", flush=True)
    commands.append(line)


def _options(tool: str, cls, argv: list):
    """``cls`` from lt-<tool> options: parsed by that command's own parser (its checks, its defaults)."""
    from tools._options import options_from_args

    module = __import__(f"tools.{tool}", fromlist=["build_parser"])
    args = module.build_parser().parse_args([str(a) for a in argv])
    return options_from_args(cls, args)


def _shown(arg) -> str:
    """An argument as the page shows it: paths relative to the checkout (../shared/data, real_out/)."""
    text = str(arg)
    return text.replace(str(ROOT) + "/", "").replace(str(ROOT.parent) + "/", "../")


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
        return head + (" with uncommitted changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_sources(args) -> tuple[dict, list[str], dict]:
    """Import, segment, transfer and score every source; returns (scorecards, commands, transfer options)."""
    from toolkit import evaluation, importers, segment, transfer

    shared, out = Path(args.shared), Path(args.out)
    sources = {"kitti": ("kitti-object", shared / "kitti_object" / "training", args.transfer_args),
               "nuscenes": ("nuscenes", shared / "nuscenes_sample",
                            " ".join(a for a in (args.transfer_args, args.nuscenes_transfer_args) if a))}
    commands: list[str] = []
    cards, topts = {}, {}
    for name, (fmt, src, transfer_args) in sources.items():
        if not src.is_dir():
            raise SystemExit(f"error: {src}: not found; real frames live in ../shared/data beside the checkout")
        ds = out / name
        _command("import", [fmt, src, "--out", ds, "--name", name, "--overwrite", "-q"], commands)
        importers.run(fmt, src, ds, importers.ImportOptions(name=name), overwrite=True)
        seg_args = shlex.split(args.segment_args)
        _command("segment", ["--dataset", ds, *seg_args, "--report", out / f"{name}_segment.json", "--overwrite", "-q"],
                 commands)
        report = segment.run(ds, _options("segment", segment.SegmentOptions, ["--dataset", ds, *seg_args]),
                             overwrite=True, report=out / f"{name}_segment.json")
        if report.failed:
            raise SystemExit(f"error: segment: {len(report.failed)} image(s) failed, e.g. {report.failed[0][1]}")
        tr_args = shlex.split(transfer_args)
        _command("transfer", ["--dataset", ds, "--out", out / f"{name}_transfer", *tr_args, "--overwrite", "-q"],
                 commands)
        transfer.run(ds, out / f"{name}_transfer",
                     _options("transfer", transfer.TransferOptions, ["--dataset", ds, "--out", out, *tr_args]),
                     overwrite=True)
        _command("evaluate", ["--in", out / f"{name}_transfer", "--dataset", ds, "--boxes", "--out",
                              out / f"{name}_score", "--overwrite", "-q"], commands)
        score = evaluation.run(out / f"{name}_transfer", out / f"{name}_score", dataset=ds, boxes=True,
                               overwrite=True)
        cards[name] = json.loads(json.dumps(score.to_dict()))
        cards[name]["segment"] = load_json(out / f"{name}_segment.json", "segment report")
        treport = load_json(out / f"{name}_transfer" / "transfer.json", "transfer report")
        topts[name] = treport["options"]
        cards[name]["vote_filters"] = {k: sum(int(s.get(k, 0)) for s in treport["strips"])
                                       for k in ("votes", "votes_unsure", "votes_bled")}
        cards[name]["objects"] = object_counts(treport)
    return cards, commands, topts


OBJECT_KEYS = ("objects", "thing_objects", "objects_promoted", "objects_filled", "objects_stray", "object_votes")


def object_counts(treport: dict) -> dict | None:
    """The object pass's counts summed over a transfer report's strips (None: the pass was off)."""
    rows = [s["objects"] for s in treport.get("strips", []) if isinstance(s.get("objects"), dict)]
    return {k: sum(int(r.get(k, 0)) for r in rows) for k in OBJECT_KEYS} if rows else None


def _object_line(counts: dict | None, opts: dict) -> str:
    if not opts.get("objects"):
        return "off"
    if not counts:
        return "not recorded"
    return (f"{counts['thing_objects']:,} of {counts['objects']:,} off-ground objects decided as a thing class "
            f"(evidence: {opts.get('objects_evidence')} votes); {counts['objects_promoted']:,} points took their "
            f"object's class ({counts['objects_filled']:,} of them without a vote of their own), "
            f"{counts['objects_stray']:,} stray thing labels on the ground dropped (docs/results/objects_real.md)")


def _filter_line(counts: dict | None, opts: dict) -> str:
    """What the transfer's vote filters (min_confidence, bleed_px) dropped, in votes."""
    if not opts.get("min_confidence") and not opts.get("bleed_px"):
        return "off"
    if not counts:
        return "not recorded"
    kept = counts["votes"]
    total = kept + counts["votes_unsure"] + counts["votes_bled"]
    return (f"{counts['votes_unsure']:,} votes below min_confidence {opts.get('min_confidence')} and "
            f"{counts['votes_bled']:,} bled votes (bleed_px {opts.get('bleed_px')}) of {opts.get('filter_classes')} "
            f"classes dropped, {kept:,} of {total:,} votes kept (docs/results/precision_real.md)")


def markdown(cards: dict, commands: list[str], topts: dict, args) -> str:
    from toolkit.evaluation_boxes import BoxCounts, BoxScore, short_name, summary_table

    per_frame, pooled = {}, None
    for name, card in cards.items():
        for strip, s in card["strips"].items():
            counts = BoxCounts.from_dict(s["counts"])
            per_frame[f"{name} {short_name(strip.split('/', 1)[1])}"] = BoxScore.from_counts(counts)
            pooled = counts if pooled is None else pooled + counts
    total = BoxScore.from_counts(pooled)
    skip = ("chunk_size",) + (() if any(o.get("occlusion") == "zbuffer" for o in topts.values())
                              else ("zbuffer_footprint", "zbuffer_radius", "zbuffer_tol", "zbuffer_tol_rel"))
    transfer = {n: ", ".join(f"{k}={v}" for k, v in o.items() if k not in skip) for n, o in topts.items()}
    models = {}
    for name, card in cards.items():
        m = card.get("segment", {}).get("model", {})
        size = m.get("config", {}).get("input_size")
        text = (f"{m.get('kind', '?')}" + (f" s = {m['width']}" if "width" in m else "")
                + (f" ({m['parameters']:,} parameters)" if "parameters" in m else "")
                + f", input scale {m.get('input_scale', '?')}"
                + (f", input size {size[0]}×{size[1]}" if isinstance(size, list) and len(size) == 2 else "")
                + "".join(f", {k} {m[k]}" for k in ("scales", "input_sizes") if m.get(k))
                + (", left-right flip averaged" if m.get("flip") else "")
                + (", confidence/ PNGs written" if card.get("segment", {}).get("outputs", {}).get("confidence") else ""))
        models.setdefault(text, []).append(name)
    goals = []
    for label, (cls, key, goal) in GOALS.items():
        v = total.classes.get(cls, {}).get(key)
        goals.append(f"{label} ≥ {goal:.2f}: {'–' if v is None else f'{v:.3f}'} "
                     f"({'met' if v is not None and v >= goal else 'not met'})")
    cov = total.coverage
    goals.append(f"coverage ≥ {COVERAGE_GOAL:.0%}: {'–' if cov is None else f'{cov:.1%}'} "
                 f"({'met' if cov is not None and cov >= COVERAGE_GOAL else 'not met'})")
    lines = [
        "# Real frames: transferred labels against the 3-D boxes", "",
        f"Made by `make real` (`python -m tools.real_frames`) on {args.run_date} at commit {args.commit}.", "",
        "Data: the real frames in `../shared/data` — KITTI object training 000000–000002 (Velodyne HDL-64E, "
        "`image_2`, `label_2` boxes) and the nuScenes keyframe (32-beam sweep, six cameras, 69 boxes). Partial truth "
        "(`lt-evaluate --boxes`, toolkit/evaluation_boxes.py): points in a Car / car box are car, in a Pedestrian "
        "(Person_sitting) / pedestrian box person, nuScenes truck / bus boxes truck / bus; in-image points within "
        "range in no box are background; Van, Truck, Tram, Misc, Cyclist, KITTI DontCare rectangles, nuScenes "
        "bicycle, motorcycle, trailer, construction vehicle, cone and barrier boxes and a 0.3 m shell around every "
        "box are ignored. IoU / precision / recall over the scored points that got a vote; **coverage** = share of "
        "the in-image points within range that got a vote (n_views > 0).", "",
        f"- segmentation: `lt-segment {_shown(args.segment_args)}` — "
        + "; ".join(f"{t} ({', '.join(n)})" for t, n in models.items()),
        *[f"- transfer ({n}): {t}" for n, t in transfer.items()],
        *[f"- vote filters ({n}): " + _filter_line(cards[n].get("vote_filters"), topts[n]) for n in topts],
        *[f"- object consistency ({n}): " + _object_line(cards[n].get("objects"), topts[n]) for n in topts],
        f"- goals (issue 15, pooled): " + "; ".join(goals), "",
        summary_table(per_frame, pooled=total), "",
        "Points are counted once per frame (a nuScenes point seen by two cameras is one point); the last column "
        "says how many car / person truth points each row rests on. The truth is small — "
        f"{total.classes.get('car', {}).get('truth_points', 0):,} car and "
        f"{total.classes.get('person', {}).get('truth_points', 0):,} person points pooled — and boxes are partial: "
        "an object the label file does not box (KITTI boxes only what it annotates; unboxed cars count as "
        "background) makes its correct votes false positives, so precision here is a lower bound. The issue's goals "
        "were set on held-out frames that are not in `../shared`."
        + (" With object consistency on, a point that took its object's class holds that object's vote in its "
           "histogram and counts as voted (in n_views and the coverage)." if any(o.get("objects") for o in topts.values())
           else ""), "",
        total.markdown("Pooled over the four frames").replace("## ", "## ", 1), "",
        "## Commands", "", "```sh", *commands, "```", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.real_frames", description=__doc__.split("\n\n")[0])
    p.add_argument("--shared", type=Path, default=SHARED, help="the shared data directory")
    p.add_argument("--out", type=Path, default=ROOT / "real_out", help="working directory (git-ignored)")
    p.add_argument("--md", type=Path, default=ROOT / "docs" / "results" / "real_frames.md", help="the result page")
    p.add_argument("--segment-args", default=None, help="lt-segment options (default: ESPNetv2 s = 2.0 weights, "
                   "the tool's default input size)")
    p.add_argument("--transfer-args", default="", help="lt-transfer options for every source (default: none, "
                   "the tool's defaults)")
    p.add_argument("--nuscenes-transfer-args", default="",
                   help="added for the nuScenes keyframe (default: none; its sweep holds the ego vehicle around "
                        "the cameras, and the transfer's derived camera margin, --no-ego-margin to switch off, "
                        "stops the traced segments beyond it)")
    p.add_argument("--page-only", action="store_true", help="rewrite --md from the last run in --out (no rerun)")
    args = p.parse_args(argv)
    if args.segment_args is None:
        args.segment_args = default_segment_args(args.shared)
    args.out.mkdir(parents=True, exist_ok=True)
    record = args.out / "real_frames_run.json"
    if args.page_only:
        if not record.is_file():
            raise SystemExit(f"error: {record}: not found; run without --page-only first")
        run = load_json(record, "run record")
        args.segment_args, args.commit, args.run_date = run["segment_args"], run["commit"], run["date"]
        cards, commands, topts = run["cards"], run["commands"], run["transfer_options"]
        for name, card in cards.items():      # records written before the object pass existed
            report = args.out / f"{name}_transfer" / "transfer.json"
            if "objects" not in card and report.is_file():
                card["objects"] = object_counts(load_json(report, "transfer report"))
    else:
        args.commit = _commit()
        args.run_date = f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC"
        from toolkit.errors import ToolkitError
        try:
            cards, commands, topts = run_sources(args)
        except ToolkitError as exc:
            print(f"error: {exc.line() if hasattr(exc, 'line') else exc}", file=sys.stderr)
            return 2
        record.write_text(json.dumps({"segment_args": args.segment_args, "commit": args.commit, "date": args.run_date,
                                      "cards": cards, "commands": commands, "transfer_options": topts}) + "\n",
                          encoding="utf-8")
    from toolkit.io.atomic import write_text_atomic

    args.md.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(args.md, markdown(cards, commands, topts, args), overwrite=True)
    print(f"wrote {args.md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
