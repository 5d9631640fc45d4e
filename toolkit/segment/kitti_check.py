"""How well a segmenter's labels land on real LiDAR objects: the KITTI box check (a report, not a gate).

For every KITTI object frame: segment ``image_2`` at each input scale, project the Velodyne scan
with the frame's calibration (:mod:`toolkit.io.kitti`), look up each point's pixel label, and for
every Car / Pedestrian / Cyclist 3D box report the share of its in-image points that got the
object's class (car; person; rider or bicycle). The ESPNet weights saw only Cityscapes, so this
measures domain shift as much as the network; comparing input scales shows whether keeping the
aspect ratio at Cityscapes' pixel scale helps.

    python -m toolkit.segment.kitti_check --weights ../shared/data/espnet_cityscapes/decoder/espnet_p_2_q_8.pth \\
        --kitti ../shared/data/kitti_object/training --out kitti_check.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import InputError, ToolkitError
from ..io import kitti
from ..labels import CITYSCAPES
from .models import Frame, ModelSpec, NetworkSegmenter, Segmenter

# KITTI object type -> the Cityscapes classes that count as right for its points.
EXPECTED = {"Car": ("car",), "Pedestrian": ("person",), "Cyclist": ("rider", "bicycle")}


def label_points(labels: np.ndarray, velodyne_xyz: np.ndarray, calib: kitti.KittiCalib) -> tuple[np.ndarray, np.ndarray]:
    """(trainId per point, in-image mask): each Velodyne point's pixel label in a trainId map."""
    proj = calib.camera.project(velodyne_xyz, calib.pose)
    ok = proj.valid
    # The camera's pixel convention (pixel centres at integers), only for points in the image.
    rows = np.floor(proj.v[ok] + 0.5).astype(np.intp)
    cols = np.floor(proj.u[ok] + 0.5).astype(np.intp)
    ids = np.full(len(velodyne_xyz), 255, dtype=np.uint8)
    ids[ok] = labels[rows, cols]
    return ids, ok


def box_shares(ids: np.ndarray, in_image: np.ndarray, inside: np.ndarray, expected: Sequence[str]) -> dict:
    """Share of a box's in-image points labelled with one of ``expected``, and its label histogram."""
    sel = inside & in_image
    n = int(sel.sum())
    wanted = [CITYSCAPES.index(name) for name in expected]
    hits = int(np.isin(ids[sel], wanted).sum())
    bins = CITYSCAPES.bins_from_train_ids(ids[sel]) if n else np.zeros(0, np.uint8)
    counts = np.bincount(bins, minlength=CITYSCAPES.num_bins)
    top = {CITYSCAPES.names[b]: int(counts[b]) for b in np.argsort(-counts)[:4] if counts[b]}
    return {"points": n, "hits": hits, "share": hits / n if n else None, "labels": top}


def check_frame(frame: kitti.KittiFrame, segmenters: dict[str, Segmenter]) -> list[dict]:
    """One frame: a row per Car / Pedestrian / Cyclist box with the hit share at every input scale."""
    bgr = cv2.imread(str(frame.image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(frame.image, "cannot decode image", "")
    calib = kitti.read_calib(frame.calib, image_size=(bgr.shape[1], bgr.shape[0]))
    xyz = kitti.read_velodyne(frame.velodyne).xyz
    objects = [o for o in kitti.read_labels(frame.labels) if o.type in EXPECTED]
    masks = [kitti.points_in_box(xyz, o, calib) for o in objects]
    rows = [{"frame": frame.frame, "type": o.type, "box_points": int(m.sum()), "scales": {}} for o, m in zip(objects, masks)]
    for scale, seg in segmenters.items():
        labels = seg.segment([Frame(bgr, float(calib.camera.fx), str(frame.image))])[0].labels
        ids, in_image = label_points(labels, xyz, calib)
        for row, o, m in zip(rows, objects, masks):
            row["scales"][scale] = box_shares(ids, in_image, m, EXPECTED[o.type])
    return rows


def summarise(rows: Sequence[dict], scales: Sequence[str]) -> dict:
    """Per input scale and object type (and "all"): boxes, points and the pooled hit share."""
    summary = {}
    for scale in scales:
        per_type = {}
        for t in EXPECTED:
            sel = [r["scales"][scale] for r in rows if r["type"] == t and r["scales"][scale]["points"]]
            pts = sum(s["points"] for s in sel)
            per_type[t] = {"boxes": len(sel), "points": pts,
                           "share": sum(s["hits"] for s in sel) / pts if pts else None}
        all_pts = sum(v["points"] for v in per_type.values())
        hits = sum(r["scales"][scale]["hits"] for r in rows)
        per_type["all"] = {"boxes": sum(v["boxes"] for v in per_type.values()), "points": all_pts,
                           "share": hits / all_pts if all_pts else None}
        summary[scale] = per_type
    return summary


def kitti_box_check(kitti_root, spec: ModelSpec, scales: Sequence[str] = ("train", "focal")) -> dict:
    """The report for every frame under ``kitti_root`` (a KITTI ``training`` directory)."""
    frames = kitti.frames(kitti_root)
    if not frames:
        raise InputError(kitti_root, "holds no velodyne/*.bin frames", "pass a KITTI object training directory")
    base = spec.build()
    if not isinstance(base, NetworkSegmenter):
        raise InputError("--model", "the KITTI check compares input scales of a network model", "use espnet/torchscript/onnx")
    segmenters = {s: base.with_input_scale(s) for s in scales}
    rows = [row for f in frames for row in check_frame(f, segmenters)]
    summary = summarise(rows, scales)
    return {"model": base.describe(), "kitti": str(kitti_root), "frames": [f.frame for f in frames],
            "expected": {k: list(v) for k, v in EXPECTED.items()}, "objects": rows, "summary": summary}


def to_markdown(report: dict) -> str:
    """A small table: share of box points with the right class, per object type and input scale."""
    scales = list(report["summary"])
    lines = ["| object | " + " | ".join(scales) + " |", "|---|" + "---|" * len(scales)]
    for t in list(EXPECTED) + ["all"]:
        cells = []
        for s in scales:
            v = report["summary"][s][t]
            cells.append("–" if v["share"] is None else f"{v['share']:.1%} ({v['points']} pts, {v['boxes']} boxes)")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    for r in report["objects"]:
        cells = []
        for s in scales:
            v = r["scales"][s]
            cells.append("–" if v["share"] is None else f"{v['share']:.1%} of {v['points']}: "
                         + ", ".join(f"{k} {c}" for k, c in v["labels"].items()))
        lines.append(f"| {r['frame']} {r['type']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m toolkit.segment.kitti_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, type=Path, help="ESPNet checkpoint (or a model file with --model)")
    p.add_argument("--model", default="espnet", choices=("espnet", "torchscript", "onnx"))
    p.add_argument("--kitti", required=True, type=Path, help="KITTI object training directory")
    p.add_argument("--scales", default="train,focal", help="comma-separated input scales")
    p.add_argument("--out", type=Path, default=None, help="write the JSON report here")
    args = p.parse_args(argv)
    try:
        report = kitti_box_check(args.kitti, ModelSpec(args.model, str(args.weights)), args.scales.split(","))
    except ToolkitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(to_markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
