"""Vote filters on the real frames: precision / IoU of car and person beside coverage.

    PYTHONPATH=. nice python docs/results/precision_real.py --seg fused=real_out --out /tmp/precision.json
    PYTHONPATH=. nice python docs/results/precision_real.py --seg fused=A fused_flip=B --md table.md

Each ``--seg NAME=DIR`` is a directory holding the ``kitti`` and ``nuscenes`` datasets that
``make real`` imports (``real_out/``), segmented one way (labels, ``confidence/``). For every
image the transfer's own occlusion decision (:func:`toolkit.transfer.core.occlusion_decisions`,
the default options, or with ``edge_px``) is made once; every filter setting then runs the
transfer's own vote filter (:func:`toolkit.transfer.core.vote_filter`, what ``accumulate_view``
applies after the decision) on that view's visible points, votes as the transfer votes (the label
bin at the rounded pixel) and is scored as ``lt-evaluate --boxes`` scores
(:func:`toolkit.evaluation_boxes.count_boxes`). The default row equals ``make real``'s numbers.
A lab script, not a command.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from toolkit.dataset import open_dataset
from toolkit.evaluation_boxes import BoxScore, boxes_for_campaign, campaign_views, count_boxes, short_name
from toolkit.io.las import LasSource
from toolkit.labels import CITYSCAPES, NUM_BINS
from toolkit.transfer.core import TransferOptions, occlusion_decisions, scanner_baseline, vote_filter
from toolkit.transfer.strip import _load_view, check_campaign

SOURCES = ("kitti", "nuscenes")

# (row name, decision options, filter options): decisions differ only in edge_px.
FILTERS = [("none", {}, {})]
FILTERS += [(f"things conf >= {t}", {}, {"min_confidence": t}) for t in (0.5, 0.6, 0.7, 0.8, 0.9)]
FILTERS += [(f"all conf >= {t}", {}, {"min_confidence": t, "filter_classes": "all"}) for t in (0.4, 0.5)]
FILTERS += [(f"things bleed {px} px", {}, {"bleed_px": px}) for px in (4, 8, 12)]
FILTERS += [(f"all bleed {px} px", {}, {"bleed_px": px, "filter_classes": "all"}) for px in (4, 8)]
FILTERS += [(f"edge {px} px", {"edge_px": px}, {}) for px in (3, 6)]
FILTERS += [(f"things bleed {px} px + conf >= {t}", {}, {"bleed_px": px, "min_confidence": t})
            for px in (4, 8) for t in (0.6, 0.7, 0.8, 0.9)]
FILTERS += [(f"edge 3 px + things conf >= {t}", {"edge_px": 3}, {"min_confidence": t}) for t in (0.7, 0.8)]


def frames(root: Path, decision: TransferOptions):
    """Per strip: (name, xyz, times, box views, boxes, [(view, visible point indices, their projection)])."""
    for src in SOURCES:
        ds = open_dataset(root / src)
        for camp in ds.campaigns:
            views = campaign_views(ds, camp)
            boxes = boxes_for_campaign(ds, camp)
            images = check_campaign(ds, camp, False, decision.time_window)
            for j, strip in enumerate(camp.strips):
                source = LasSource(strip)
                pc = source.read()
                xyz, t = pc.xyz, pc["gps_time"]
                origin = decision.grid_origin(source.header.mins)
                seen = []
                for ti, im in images:
                    if not np.any(np.abs(t - ti) <= decision.time_window):
                        continue
                    view = _load_view(ds, camp, im, False, confidence=True)
                    sel = np.abs(t - ti) <= decision.time_window
                    b = scanner_baseline(view.pose.t, t[sel], camp.trajectory)
                    dec = occlusion_decisions(xyz, view.camera, view.pose, decision, grid_origin=origin, times=t,
                                              exposure_time=ti, baseline=b)
                    idx = np.flatnonzero(dec.voted)
                    seen.append((view, idx, view.camera.project(xyz[idx], view.pose)))
                yield f"{src} {short_name(Path(strip).name)}", xyz, t, views, boxes[j], seen


def score_filter(strips, opts: TransferOptions) -> dict:
    per, total = {}, None
    for name, xyz, t, views, boxes, seen in strips:
        hist = np.zeros((len(xyz), NUM_BINS), np.int64)
        for view, idx, proj in seen:
            keep = vote_filter(np.arange(len(idx)), proj, view, opts)
            k = np.flatnonzero(keep)
            r = np.floor(proj.v[k] + 0.5).astype(np.intp)
            c = np.floor(proj.u[k] + 0.5).astype(np.intp)
            np.add.at(hist, (idx[k], view.labels[r, c].astype(np.intp)), 1)
        cls = hist[:, :NUM_BINS - 1]
        pred = np.where(cls.max(axis=1) > 0, cls.argmax(axis=1), 255)
        counts = count_boxes(xyz, pred, hist.sum(axis=1) > 0, views, boxes, times=t, time_window=opts.time_window,
                             box_rows=False)
        per[name] = counts
        total = counts if total is None else total + counts
    out = {"pooled": _figures(BoxScore.from_counts(total))}
    out.update({n: _figures(BoxScore.from_counts(c)) for n, c in per.items()})
    return out


def _figures(s: BoxScore) -> dict:
    d = {"coverage": s.coverage}
    for cls in ("car", "person"):
        f = s.classes.get(cls, {})
        d[cls] = {k: f.get(k) for k in ("iou", "precision", "recall", "coverage", "truth_points")}
    return d


def _p(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def markdown(results: dict) -> str:
    lines = ["| segmentation | filter | coverage % | car IoU % | car P / R % | car coverage % | person IoU % | "
             "person P / R % | person coverage % |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for seg, rows in results.items():
        for name, r in rows.items():
            p, c, h = r["pooled"], r["pooled"]["car"], r["pooled"]["person"]
            lines.append(f"| {seg} | {name} | {_p(p['coverage'])} | {_p(c['iou'])} | {_p(c['precision'])} / "
                         f"{_p(c['recall'])} | {_p(c['coverage'])} | {_p(h['iou'])} | {_p(h['precision'])} / "
                         f"{_p(h['recall'])} | {_p(h['coverage'])} |")
    return "\n".join(lines) + "\n"


def per_frame_markdown(results: dict, seg: str, names) -> str:
    frames = [k for k in next(iter(results[seg].values())) if k != "pooled"]
    lines = ["| filter | " + " | ".join(f"{f}: coverage / car IoU / person IoU %" for f in frames) + " |",
             "|---|" + "---:|" * len(frames)]
    for name in names:
        r = results[seg][name]
        lines.append(f"| {name} | " + " | ".join(
            f"{_p(r[f]['coverage'])} / {_p(r[f]['car']['iou'])} / {_p(r[f]['person']['iou'])}" for f in frames) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seg", nargs="+", required=True, help="NAME=DIR: a directory with the kitti / nuscenes datasets")
    p.add_argument("--out", type=Path, required=True, help="results JSON")
    p.add_argument("--md", type=Path, default=None, help="also the table as Markdown")
    args = p.parse_args(argv)
    base = TransferOptions()
    results = {}
    for item in args.seg:
        seg, _, root = item.partition("=")
        rows = {}
        for edge in sorted({d.get("edge_px", 0) for _, d, _ in FILTERS}):
            strips = list(frames(Path(root), replace(base, edge_px=edge)))
            for name, dec, filt in FILTERS:
                if dec.get("edge_px", 0) == edge:
                    rows[name] = score_filter(strips, replace(base, **filt))
                    print(seg, name, json.dumps(rows[name]["pooled"]), flush=True)
        results[seg] = {name: rows[name] for name, _, _ in FILTERS}
    args.out.write_text(json.dumps(results, indent=1) + "\n", encoding="utf-8")
    if args.md:
        args.md.write_text(markdown(results), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
