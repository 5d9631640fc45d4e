"""Precision versus coverage of the occlusion options, on the simulator and on real frames.

    PYTHONPATH=. nice python docs/results/occlusion_sweep.py --sim /tmp/occl/sim_tiny --out docs/results/occlusion_sweep.json

Every setting goes through the transfer's own decision (``toolkit.transfer.core.occlusion_decisions``).

* Simulator (``lt-simulate --preset tiny --seed 0 --noise none,occlusion=1``: exact label images,
  only the scene's occlusions left): per point-view, a vote is right when the label image's
  pixel is the point's true class. precision = right votes / votes; coverage = votes / in-image
  point-views (in the image, 0.5..80 m).
* Real frames (KITTI object 000000 and 000002, the nuScenes keyframe's CAM_FRONT and CAM_BACK):
  segmentation = the independent ESPNetv2 s=2.0 1024x512 reference maps in
  ../shared/data/espnetv2_cityscapes/reference/; partial truth = the KITTI label_2 / nuScenes
  boxes (car: KITTI Car, nuScenes car; person: KITTI Pedestrian / Person_sitting, nuScenes
  pedestrian); points within 0.3 m outside any box, and inside boxes of every other type (Van,
  Truck, Cyclist, Misc, DontCare / truck, bus, barrier, bicycle, ...) are ignored for that class. A point that got no vote counts as not
  labelled (a miss where it is in a box). coverage = points with a vote / points in a labelled
  image within range. nuScenes runs with camera_margin 1.5 m (the sweep holds the ego car).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from toolkit.geometry import kitti, nuscenes  # noqa: E402
from toolkit.io.images import read_label_image  # noqa: E402
from toolkit.labels import CITYSCAPES  # noqa: E402
from toolkit.transfer.core import TransferOptions, occlusion_decisions, scanner_baseline  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
REF = SHARED / "espnetv2_cityscapes" / "reference"
CAR, PERSON = CITYSCAPES.index("car"), CITYSCAPES.index("person")
CLASSES = {"road": CITYSCAPES.index("road"), "sidewalk": CITYSCAPES.index("sidewalk"),
           "building": CITYSCAPES.index("building"), "vegetation": CITYSCAPES.index("vegetation"),
           "car": CAR}
BANDS = ((0, 10), (10, 20), (20, 40), (40, 80))
MARGIN = 0.3

_OLD = dict(parallax=False)
SETTINGS = {
    "none": dict(occlusion="none"),
    "zbuffer": dict(occlusion="zbuffer"),
    "old default (far 2, near 2, no parallax)": dict(_OLD),
    "far_level 0": dict(_OLD, far_level=0),
    "far_level 1": dict(_OLD, far_level=1),
    "far_level 3": dict(_OLD, far_level=3),
    "near 5": dict(_OLD, near=5.0),
    "near 10": dict(_OLD, near=10.0),
    "margin_rel 0": dict(_OLD, margin_rel=0.0),
    "margin_rel 0.06": dict(_OLD, margin_rel=0.06),
    "margin_rel 0.10": dict(_OLD, margin_rel=0.10),
    "margin 0.4": dict(_OLD, margin=0.4),
    "far 0, margin_rel 0.10": dict(_OLD, far_level=0, margin_rel=0.10),
    "voxel 0.05": dict(_OLD, voxel_size=0.05),
    "voxel 0.2": dict(_OLD, voxel_size=0.2),
    "parallax (exact tracer)": dict(),
    "parallax + probes per 40 cm cell (the default)": dict(trace_per_voxel=True),
    "parallax, far 3": dict(far_level=3),
    "parallax, voxel 0.2": dict(voxel_size=0.2),
    "parallax, voxel 0.05": dict(voxel_size=0.05),
    "parallax + edge 3 px": dict(edge_px=3),
    "parallax + edge 6 px": dict(edge_px=6),
    "parallax + edge 10 px": dict(edge_px=10),
    "parallax + edge 6 px, tol_rel 0.2": dict(edge_px=6, edge_tol_rel=0.2),
    "parallax + edge 6 px, tol_rel 0.05": dict(edge_px=6, edge_tol_rel=0.05),
    "old default + edge 6 px": dict(_OLD, edge_px=6),
}


def options(name: str, base: dict | None = None) -> TransferOptions:
    kw = dict(trace_per_voxel=False)          # the exact tracer, except where a setting says otherwise
    kw.update(base or {})
    kw.update(SETTINGS[name])
    return TransferOptions(**kw)


# -- real frames -----------------------------------------------------------------------------------
def _kitti_box(obj, grow: float):
    h, w, l = obj.dimensions
    x, y, z = obj.location
    return replace(obj, dimensions=(h + 2 * grow, w + 2 * grow, l + 2 * grow), location=(x, y + grow, z))


def kitti_frames():
    root = SHARED / "kitti_object" / "training"
    out = []
    for f in kitti.frames(root):
        png = REF / f"kitti_{f.frame}__s2.0_1024x512.png"
        if not png.is_file():
            continue
        cal = kitti.read_calib(f.calib)
        xyz = kitti.read_velodyne(f.velodyne).xyz
        labels = read_label_image(png, (cal.camera.width, cal.camera.height))
        objs = kitti.read_labels(f.labels)
        truth, ignore = {}, {}
        for cls, types in (("car", ("Car",)), ("person", ("Pedestrian", "Person_sitting"))):
            inside = np.zeros(len(xyz), bool)
            ign = np.zeros(len(xyz), bool)
            for o in objs:
                grown = kitti.points_in_box(xyz, _kitti_box(o, MARGIN), cal) if o.type != "DontCare" else \
                    kitti.points_in_box(xyz, o, cal)
                if o.type in types:
                    own = kitti.points_in_box(xyz, o, cal)
                    inside |= own
                    ign |= grown & ~own
                else:
                    ign |= grown
            truth[cls], ignore[cls] = inside, ign & ~inside
        out.append({"name": f"kitti_{f.frame}", "xyz": xyz, "views": [(cal.camera, cal.pose, labels)],
                    "truth": truth, "ignore": ignore, "base": {}})
    return out


def nuscenes_frame():
    calib = SHARED / "nuscenes_sample" / "calib.json"
    cams = nuscenes.read_calib(calib)
    xyz = nuscenes.read_sweep(nuscenes.sweep_path(calib)).xyz
    boxes = nuscenes.read_boxes(SHARED / "nuscenes_sample" / "boxes.json")
    views = []
    for name in ("CAM_FRONT", "CAM_BACK"):
        c = cams[name]
        views.append((c.camera, c.pose, read_label_image(REF / f"nuscenes_{name}__s2.0_1024x512.png",
                                                          (c.camera.width, c.camera.height))))
    truth, ignore = {}, {}
    for cls, types in (("car", ("car",)), ("person", ("pedestrian",))):
        inside = np.zeros(len(xyz), bool)
        ign = np.zeros(len(xyz), bool)
        for b in boxes:
            grown = replace(b, size=tuple(s + 2 * MARGIN for s in b.size)).contains(xyz)
            if b.label in types:
                own = b.contains(xyz)
                inside |= own
                ign |= grown & ~own
            else:
                ign |= grown
        truth[cls], ignore[cls] = inside, ign & ~inside
    return {"name": "nuscenes", "xyz": xyz, "views": views, "truth": truth, "ignore": ignore,
            "base": {"camera_margin": 1.5}}


def score_frame(fr: dict, opts: TransferOptions) -> dict:
    xyz = fr["xyz"]
    n = len(xyz)
    asked = np.zeros(n, bool)
    label = np.full(n, -1, np.int64)           # the vote's class (the last view's; overlaps are few)
    seg = np.full(n, -1, np.int64)             # the class the image shows at the point, voted or not
    t0 = time.process_time()
    for cam, pose, labels in fr["views"]:
        # One frame: the scanner sits at the origin of the points' frame (as in a frame dataset).
        d = occlusion_decisions(xyz, cam, pose, opts, baseline=scanner_baseline(pose.t))
        p = cam.project(xyz, pose)
        idx = np.flatnonzero(d.in_image)
        pix = labels[np.floor(p.v[idx] + 0.5).astype(int), np.floor(p.u[idx] + 0.5).astype(int)]
        seg[idx] = pix
        v = d.voted[idx]
        label[idx[v]] = pix[v]
        asked |= d.in_image
    cpu = time.process_time() - t0
    voted = label >= 0
    rng = np.linalg.norm(xyz, axis=1)
    row = {"in_image": int(asked.sum()), "coverage": float(voted[asked].mean()), "cpu_s": cpu}
    for cls, b in (("car", CAR), ("person", PERSON)):
        keep = asked & ~fr["ignore"][cls]
        t = fr["truth"][cls] & keep
        pred = (label == b) & keep
        tp, fp, fn = int((t & pred).sum()), int((~t & pred).sum()), int((t & ~pred).sum())
        row[cls] = {"truth": int(t.sum()), "iou": tp / max(tp + fp + fn, 1), "precision": tp / max(tp + fp, 1),
                    "recall": tp / max(tp + fn, 1)}
    row["hidden_by_class"] = {k: float(1 - voted[asked & (seg == b)].mean()) if (asked & (seg == b)).any() else None
                              for k, b in CLASSES.items()}
    row["hidden_by_range"] = {f"{a}-{b} m": float(1 - voted[asked & (rng >= a) & (rng < b)].mean())
                              if (asked & (rng >= a) & (rng < b)).any() else None for a, b in BANDS}
    return row


# -- simulator ---------------------------------------------------------------------------------------
def sim_views(sim: Path):
    """(strip cloud, grid origin, [views]) per strip of every campaign (exact label images)."""
    from toolkit.dataset import open_dataset
    from toolkit.io.las import LasSource
    from toolkit.transfer.strip import _load_view, check_campaign

    ds = open_dataset(sim)
    for camp in ds.campaigns:
        images = check_campaign(ds, camp)
        for strip in camp.strips:
            src = LasSource(strip)
            cloud = src.read()
            yield cloud, src.header.mins, [_load_view(ds, camp, im, False) for _, im in images], camp.trajectory


def score_sim(sim_data, opts: TransferOptions) -> dict:
    asked = votes = right = 0
    right_none = 0
    baselines = []
    t0 = time.process_time()
    for cloud, mins, views, traj in sim_data:
        xyz, t, gt = cloud.xyz, cloud["gps_time"], cloud["gt_label"].astype(np.int64)
        origin = opts.grid_origin(mins)
        for v in views:
            w = t[(t >= v.time - opts.time_window) & (t <= v.time + opts.time_window)]
            b = scanner_baseline(v.pose.t, w, traj)           # as the transfer's driver measures it
            baselines.append(b)
            d = occlusion_decisions(xyz, v.camera, v.pose, opts, grid_origin=origin, times=t, exposure_time=v.time,
                                    baseline=b)
            idx = np.flatnonzero(d.in_image)
            if not len(idx):
                continue
            p = v.camera.project(xyz[idx], v.pose)
            pix = v.labels[np.floor(p.v + 0.5).astype(int), np.floor(p.u + 0.5).astype(int)]
            ok = pix == gt[idx]
            vv = d.voted[idx]
            asked += len(idx)
            votes += int(vv.sum())
            right += int((ok & vv).sum())
            right_none += int(ok.sum())
    return {"point_views": asked, "coverage": votes / max(asked, 1), "precision": right / max(votes, 1),
            "precision_if_all": right_none / max(asked, 1),
            "recall_of_right": right / max(right_none, 1), "cpu_s": time.process_time() - t0,
            "baseline_m_min_median": [float(np.min(baselines)), float(np.median(baselines))]}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sim", type=Path, default=None, help="a simulated dataset (lt-simulate ... --noise none,occlusion=1)")
    ap.add_argument("--settings", nargs="*", default=list(SETTINGS))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--merge", action="store_true", help="add the settings to an existing --out JSON")
    a = ap.parse_args()
    frames = kitti_frames() + [nuscenes_frame()]
    sim_data = list(sim_views(a.sim)) if a.sim else []
    res = json.loads(a.out.read_text()) if a.merge and a.out.is_file() else {}
    for name in a.settings:
        row = {fr["name"]: score_frame(fr, options(name, fr["base"])) for fr in frames}
        if sim_data:
            row["sim"] = score_sim(sim_data, options(name))
        res[name] = row
        print(name, json.dumps({k: (round(v["coverage"], 3), round(v.get("precision", v.get("car", {}).get("precision", 0)), 3))
                                for k, v in row.items()}), flush=True)
    res = {k: res[k] for k in SETTINGS if k in res}                  # the table in SETTINGS order
    a.out.write_text(json.dumps(res, indent=1) + "\n")
    a.out.with_suffix(".md").write_text(markdown(res))


def _pct(x):
    return "–" if x is None else f"{100 * x:.1f}"


def markdown(res: dict) -> str:
    """The tables of docs/results/occlusion_real.md."""
    lines = ["| setting | sim precision | sim coverage | KITTI 000000 coverage | person P / IoU | KITTI 000002 coverage "
             "| car P / IoU | nuScenes coverage | car P / IoU | person P / IoU | real coverage (pooled) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in res.items():
        sim = r.get("sim")
        k0, k2, nu = r["kitti_000000"], r["kitti_000002"], r["nuscenes"]
        n_in = sum(x["in_image"] for x in (k0, k2, nu))
        pooled = sum(x["coverage"] * x["in_image"] for x in (k0, k2, nu)) / n_in
        lines.append(f"| {name} | {_pct(sim and sim['precision'])} | {_pct(sim and sim['coverage'])} | "
                     f"{_pct(k0['coverage'])} | {_pct(k0['person']['precision'])} / {_pct(k0['person']['iou'])} | "
                     f"{_pct(k2['coverage'])} | {_pct(k2['car']['precision'])} / {_pct(k2['car']['iou'])} | "
                     f"{_pct(nu['coverage'])} | {_pct(nu['car']['precision'])} / {_pct(nu['car']['iou'])} | "
                     f"{_pct(nu['person']['precision'])} / {_pct(nu['person']['iou'])} | {_pct(pooled)} |")
    lines += ["", "Hidden share of in-image points by the class the image shows and by range (KITTI 000000):", "",
              "| setting | " + " | ".join(CLASSES) + " | " + " | ".join(f"{a}-{b} m" for a, b in BANDS) + " |",
              "|---|" + "---:|" * (len(CLASSES) + len(BANDS))]
    for name, r in res.items():
        k0 = r["kitti_000000"]
        lines.append(f"| {name} | " + " | ".join(_pct(k0["hidden_by_class"][c]) for c in CLASSES) + " | "
                     + " | ".join(_pct(v) for v in k0["hidden_by_range"].values()) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
