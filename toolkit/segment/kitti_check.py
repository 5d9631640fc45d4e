"""How well a segmenter's labels land on real LiDAR objects: the KITTI box check (a report, not a gate);
:func:`nuscenes_box_check` does the same on the nuScenes keyframe's six cameras.

For every KITTI object frame: segment ``image_2`` at each input scale, project the Velodyne scan
with the frame's calibration (:mod:`toolkit.io.kitti`), look up each point's pixel label, and for
every Car / Pedestrian / Cyclist 3D box report the share of its in-image points that got the
object's class (car; person; rider or bicycle). The ESPNet weights saw only Cityscapes, so this
measures domain shift as much as the network; comparing input scales shows whether keeping the
aspect ratio at Cityscapes' pixel scale helps.

    python -m toolkit.segment.kitti_check --weights ../shared/data/espnet_cityscapes/decoder/espnet_p_2_q_8.pth \\
        --kitti ../shared/data/kitti_object/training --out kitti_check.json
    python -m toolkit.segment.kitti_check --weights ... --nuscenes ../shared/data/nuscenes_sample

Input choices (``--scales``) are input scale names or network sizes as ``lt-segment --scales`` takes
them (``train``, ``focal``, ``native``, ``1024x512``) and fusions of several joined by ``+``
(``1024x512+native``: class probabilities averaged, as ``lt-segment --scales 1024x512,native``);
each size runs once per image and the fusions reuse its probabilities.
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
from ..geometry import kitti
from ..labels import CITYSCAPES
from .models import Frame, ModelSpec, NetworkSegmenter, Segmenter, detect_model_kind, parse_scales

# KITTI object type -> the Cityscapes classes that count as right for its points.
EXPECTED = {"Car": ("car",), "Pedestrian": ("person",), "Cyclist": ("rider", "bicycle")}


def label_points(labels: np.ndarray, xyz: np.ndarray, camera, pose) -> tuple[np.ndarray, np.ndarray]:
    """(trainId per point, in-image mask): each LiDAR point's pixel label in a trainId map.

    ``camera`` is a :class:`~toolkit.geometry.Camera`, ``pose`` its camera -> LiDAR pose.
    """
    proj = camera.project(xyz, pose)
    ok = proj.valid
    # The camera's pixel convention (pixel centres at integers), only for points in the image.
    rows = np.floor(proj.v[ok] + 0.5).astype(np.intp)
    cols = np.floor(proj.u[ok] + 0.5).astype(np.intp)
    ids = np.full(len(xyz), 255, dtype=np.uint8)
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
    maps = segmenters.labels(Frame(bgr, float(calib.camera.fx), str(frame.image))) \
        if isinstance(segmenters, Choices) else {s: seg.segment([Frame(bgr, float(calib.camera.fx), str(frame.image))])[0].labels
                                                 for s, seg in segmenters.items()}
    for scale, labels in maps.items():
        ids, in_image = label_points(labels, xyz, calib.camera, calib.pose)
        for row, o, m in zip(rows, objects, masks):
            row["scales"][scale] = box_shares(ids, in_image, m, EXPECTED[o.type])
    return rows


def summarise(rows: Sequence[dict], scales: Sequence[str], types: Sequence[str] = tuple(EXPECTED)) -> dict:
    """Per input scale and object type (and "all"): boxes, points, the hit share pooled over points
    (big near boxes dominate it) and the mean of the boxes' shares (every object counts once)."""
    summary = {}
    for scale in scales:
        per_type = {}
        for t in types:
            sel = [r["scales"][scale] for r in rows if r["type"] == t and r["scales"][scale]["points"]]
            pts = sum(s["points"] for s in sel)
            per_type[t] = {"boxes": len(sel), "points": pts,
                           "share": sum(s["hits"] for s in sel) / pts if pts else None,
                           "mean_box_share": float(np.mean([s["share"] for s in sel])) if sel else None}
        every = [r["scales"][scale] for r in rows if r["scales"][scale]["points"]]
        all_pts = sum(s["points"] for s in every)
        per_type["all"] = {"boxes": len(every), "points": all_pts,
                           "share": sum(s["hits"] for s in every) / all_pts if all_pts else None,
                           "mean_box_share": float(np.mean([s["share"] for s in every])) if every else None}
        summary[scale] = per_type
    return summary


class Choices:
    """The input choices of one network: each size runs once per image, fusions ``a+b`` average the
    probabilities of their sizes at the photo's size (labels = argmax bin, bin 19 -> 255)."""

    def __init__(self, base: NetworkSegmenter, choices: Sequence[str]):
        self.choices = list(choices)
        self.parts = {c: parse_scales(c.split("+"), "--scales") for c in self.choices}
        needed = sorted({e for entries in self.parts.values() for e in entries})
        self.single = {e: base.with_input(e) for e in needed}
        self.label_set = base.label_set

    def labels(self, frame: Frame) -> dict[str, np.ndarray]:
        fused_needed = any(len(p) > 1 for p in self.parts.values())
        results = {e: seg.segment([frame], probabilities=fused_needed)[0] for e, seg in self.single.items()}
        out = {}
        for choice, entries in self.parts.items():
            if len(entries) == 1:
                out[choice] = results[entries[0]].labels
            else:
                mean = sum(results[e].probabilities for e in entries) / np.float32(len(entries))
                out[choice] = self.label_set.train_ids[mean.argmax(axis=-1)].astype(np.uint8)
        return out


def _base_segmenter(spec: ModelSpec) -> NetworkSegmenter:
    """One network at one input scale (the choices are made from it)."""
    from dataclasses import replace

    base = replace(spec, scales=(), input_scale=spec.input_scale or "train").build()
    if not isinstance(base, NetworkSegmenter):
        raise InputError("--model", "the box check compares input scales of a network model",
                         "use espnetv2/espnet/torchscript/onnx")
    return base


def kitti_box_check(kitti_root, spec: ModelSpec, scales: Sequence[str] = ("train", "focal")) -> dict:
    """The report for every frame under ``kitti_root`` (a KITTI ``training`` directory)."""
    frames = kitti.frames(kitti_root)
    if not frames:
        raise InputError(kitti_root, "holds no velodyne/*.bin frames", "pass a KITTI object training directory")
    base = _base_segmenter(spec)
    segmenters = Choices(base, scales)
    rows = [row for f in frames for row in check_frame(f, segmenters)]
    summary = summarise(rows, scales)
    return {"model": base.describe(), "kitti": str(kitti_root), "frames": [f.frame for f in frames],
            "expected": {k: list(v) for k, v in EXPECTED.items()}, "objects": rows, "summary": summary}


# nuScenes box label -> the Cityscapes classes that count as right (barriers and cones have none).
NUSCENES_EXPECTED = {"car": ("car",), "truck": ("truck",), "bus": ("bus",), "pedestrian": ("person",),
                     "bicycle": ("bicycle", "rider"), "motorcycle": ("motorcycle", "rider")}


def nuscenes_box_check(sample_dir, spec: ModelSpec, scales: Sequence[str] = ("train", "focal")) -> dict:
    """The same check on a nuScenes keyframe (six cameras, ``calib.json``, ``boxes.json``): one row
    per (camera, box) with in-image points; a point seen by two cameras counts in both views."""
    from ..geometry import nuscenes

    sample_dir = Path(sample_dir)
    calib_path = sample_dir / "calib.json"
    cams = nuscenes.read_calib(calib_path)
    xyz = nuscenes.read_sweep(nuscenes.sweep_path(calib_path)).xyz
    boxes = [b for b in nuscenes.read_boxes(sample_dir / "boxes.json") if b.label in NUSCENES_EXPECTED]
    masks = [b.contains(xyz) for b in boxes]
    base = _base_segmenter(spec)
    segmenters = Choices(base, scales)
    rows = []
    for name, cam in sorted(cams.items()):
        bgr = cv2.imread(str(cam.image), cv2.IMREAD_COLOR) if cam.image else None
        if bgr is None:
            raise InputError(cam.image or calib_path, f"cannot read the {name} image", "")
        in_view = cam.camera.project(xyz, cam.pose).valid
        cam_rows = [{"frame": name, "type": b.label, "box_points": int(m.sum()), "scales": {}}
                    for b, m in zip(boxes, masks) if (m & in_view).any()]
        cam_masks = [(b, m) for b, m in zip(boxes, masks) if (m & in_view).any()]
        for scale, labels in segmenters.labels(Frame(bgr, float(cam.camera.fx), str(cam.image))).items():
            ids, in_image = label_points(labels, xyz, cam.camera, cam.pose)
            for row, (b, m) in zip(cam_rows, cam_masks):
                row["scales"][scale] = box_shares(ids, in_image, m, NUSCENES_EXPECTED[b.label])
        rows += cam_rows
    return {"model": base.describe(), "nuscenes": str(sample_dir), "frames": sorted(cams),
            "expected": {k: list(v) for k, v in NUSCENES_EXPECTED.items()}, "objects": rows,
            "summary": summarise(rows, scales, tuple(NUSCENES_EXPECTED))}


def to_markdown(report: dict) -> str:
    """A small table: share of box points with the right class, per object type and input scale."""
    scales = list(report["summary"])
    lines = ["| object | " + " | ".join(scales) + " |", "|---|" + "---|" * len(scales)]
    for t in report["summary"][scales[0]]:
        cells = []
        for s in scales:
            v = report["summary"][s][t]
            cells.append("–" if v["share"] is None else f"{v['share']:.1%} of {v['points']} pts; "
                         f"box mean {v['mean_box_share']:.1%} of {v['boxes']}")
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    for r in report["objects"]:
        cells = []
        for s in scales:
            v = r["scales"][s]
            cells.append("–" if v["share"] is None else f"{v['share']:.1%} of {v['points']}: "
                         + ", ".join(f"{k} {c}" for k, c in v["labels"].items()))
        lines.append(f"| {r['frame']} {r['type']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# Rows of the car / person summary: (data set, its object type, the row's name).
SUMMARY_ROWS = (("KITTI", "Car", "car"), ("nuScenes", "car", "car"), ("KITTI", "Pedestrian", "person"),
                ("nuScenes", "pedestrian", "person"))


def summary_markdown(reports: dict, command: str) -> str:
    """Car and person hit shares per input choice, per data set and pooled over both."""
    scales = list(next(iter(reports.values()))["summary"])
    head = ["| class | data | boxes | " + " | ".join(f"{s}: points / box mean" for s in scales) + " |",
            "|---|---|---:|" + "---|" * len(scales)]
    lines = []
    for cls in ("car", "person"):
        pooled = {s: [0, 0, []] for s in scales}
        n_boxes = 0
        for data, typ, name in SUMMARY_ROWS:
            if name != cls or data not in reports:
                continue
            rows = [r for r in reports[data]["objects"] if r["type"] == typ]
            cells = []
            for s in scales:
                sel = [r["scales"][s] for r in rows if r["scales"][s]["points"]]
                pts, hits = sum(v["points"] for v in sel), sum(v["hits"] for v in sel)
                pooled[s][0] += pts
                pooled[s][1] += hits
                pooled[s][2] += [v["share"] for v in sel]
                cells.append(f"{hits / pts:.1%} / {np.mean([v['share'] for v in sel]):.1%}" if pts else "–")
            n = len([r for r in rows if r["scales"][scales[0]]["points"]])
            n_boxes += n
            lines.append(f"| {cls} | {data} | {n} | " + " | ".join(cells) + " |")
        if len(reports) > 1:
            cells = [f"**{v[1] / v[0]:.1%} / {np.mean(v[2]):.1%}**" if v[0] else "–" for v in pooled.values()]
            lines.append(f"| {cls} | both | {n_boxes} | " + " | ".join(cells) + " |")
    model = next(iter(reports.values()))["model"]
    what = f"{model.get('kind')} (width {model.get('width')})" if model.get("width") else str(model.get("kind"))
    return ("Share of the 3-D box points (in the image) that get the box's class, pooled over points / mean "
            f"over boxes; model {what}.\n\n" + "\n".join(head + lines) + f"\n\nCommand: `{command}`\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m toolkit.segment.kitti_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", required=True, type=Path, help="ESPNet checkpoint (or a model file with --model)")
    p.add_argument("--model", default="auto", choices=("auto", "espnetv2", "espnet", "torchscript", "onnx"))
    p.add_argument("--kitti", type=Path, help="KITTI object training directory")
    p.add_argument("--nuscenes", type=Path, help="a nuScenes keyframe directory (calib.json, boxes.json)")
    p.add_argument("--scales", default="train,focal",
                   help="comma-separated input choices: scale names, WxH sizes, fusions joined by + (1024x512+native)")
    p.add_argument("--out", type=Path, default=None, help="write the JSON report here")
    p.add_argument("--markdown", type=Path, default=None,
                   help="write the car / person summary table (both data sets when both are given) here")
    args = p.parse_args(argv)
    try:
        kind = detect_model_kind(args.weights) if args.model == "auto" else args.model
        spec, scales = ModelSpec(kind, str(args.weights)), [c.strip() for c in args.scales.split(",") if c.strip()]
        if args.kitti is None and args.nuscenes is None:
            raise InputError("--kitti/--nuscenes", "give at least one of them", "")
        reports = {}
        if args.kitti is not None:
            reports["KITTI"] = kitti_box_check(args.kitti, spec, scales)
        if args.nuscenes is not None:
            reports["nuScenes"] = nuscenes_box_check(args.nuscenes, spec, scales)
    except ToolkitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report = reports["KITTI"] if len(reports) == 1 and "KITTI" in reports else \
        reports["nuScenes"] if len(reports) == 1 else reports
    if args.out:
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    for r in reports.values():
        print(to_markdown(r))
    if args.markdown:
        args.markdown.write_text(summary_markdown(reports, " ".join(["python -m toolkit.segment.kitti_check"]
                                                                  + [str(a) for a in (argv or sys.argv[1:])])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
