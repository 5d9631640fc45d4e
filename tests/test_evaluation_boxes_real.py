"""The box scorecard on a real KITTI frame (skipped without ../shared/data).

Known answer: with one view and no occlusion test every in-image point in range gets a vote, so
the coverage is exactly 1, and the car figures of the boxes lt-import wrote equal an independent computation — KITTI's own
projection formula (P2 · R0_rect · Tr_velo_to_cam), the pixel's label in the reference map, the
box test in the rectified camera frame (``kitti.points_in_box``) and scikit-learn's scores.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from conftest import shared_path
from toolkit.geometry import kitti
from toolkit.io.images import read_label_image
from toolkit.labels import CITYSCAPES
from tools import evaluate as evaluate_tool
from tools import import_ as import_tool
from tools import transfer as transfer_tool

pytestmark = pytest.mark.shared_data
CLASSES = {"Car": CITYSCAPES.index("car"), "Pedestrian": CITYSCAPES.index("person")}


def grown(obj: kitti.KittiObject, m: float) -> kitti.KittiObject:
    h, w, l = obj.dimensions
    x, y, z = obj.location
    return dataclasses.replace(obj, dimensions=(h + 2 * m, w + 2 * m, l + 2 * m), location=(x, y + m, z))


def test_kitti_frame_scorecard_equals_an_independent_count(tmp_path):
    from sklearn.metrics import jaccard_score, precision_score, recall_score

    root = shared_path("kitti_object", "training")
    frame = [f for f in kitti.frames(root) if f.frame == "000002"][0]
    cal = kitti.read_calib(frame.calib)
    png = shared_path("espnetv2_cityscapes", "reference", "kitti_000002__s2.0_1024x512.png")
    labels = read_label_image(png, (cal.camera.width, cal.camera.height))
    xyz = kitti.read_velodyne(frame.velodyne).xyz
    objects = kitti.read_labels(frame.labels)
    ds = tmp_path / "ds"
    assert import_tool.run(["kitti-object", str(root), "--frames", "000002", "--out", str(ds), "-q"]) == 0
    shutil.copyfile(png, ds / "labels" / "000002.png")       # the label map lt-segment would write
    # No occlusion, no filters, no object pass: every in-image point votes (coverage 1).
    assert transfer_tool.run(["--dataset", str(ds), "--out", str(tmp_path / "t"), "--occlusion", "none", "--bleed-px", "0",
                              "--objects", "off", "-q"]) == 0
    assert evaluate_tool.run(["--in", str(tmp_path / "t"), "--dataset", str(ds), "--boxes",
                              "--out", str(tmp_path / "s"), "-q"]) == 0
    got = json.loads((tmp_path / "s" / "scorecard.json").read_text())["original"]

    # independent: KITTI's matrix formula, the label map, boxes tested in the rect frame
    u, v, depth = cal.project_matrix(xyz)
    w, h = cal.camera.width, cal.camera.height
    in_view = (depth >= 0.5) & (depth <= 80) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    pred = np.full(len(xyz), 255)
    pred[in_view] = labels[np.floor(v[in_view] + 0.5).astype(int), np.floor(u[in_view] + 0.5).astype(int)]
    truth = np.full(len(xyz), 19)
    ignored = np.zeros(len(xyz), bool)
    for o in objects:
        if o.is_dontcare:
            continue
        inside = kitti.points_in_box(xyz, o, cal)
        ignored |= kitti.points_in_box(xyz, grown(o, 0.3), cal) & ~inside
        if o.type in CLASSES:
            truth[inside] = CLASSES[o.type]
        else:
            ignored |= inside
    keep = in_view & ~ignored
    assert got["coverage"] == 1.0
    assert got["in_view"] == in_view.sum()
    car = CLASSES["Car"]
    assert got["classes"]["car"]["truth_points"] == pytest.approx((truth[keep] == car).sum(), abs=2)
    assert got["classes"]["car"]["truth_points"] > 50          # one car at 34 m
    t, p = truth[keep], pred[keep]
    assert got["classes"]["car"]["iou"] == pytest.approx(jaccard_score(t, p, labels=[car], average=None)[0], abs=0.005)
    assert got["classes"]["car"]["precision"] == pytest.approx(precision_score(t, p, labels=[car], average=None)[0],
                                                               abs=0.005)
    assert got["classes"]["car"]["recall"] == pytest.approx(recall_score(t, p, labels=[car], average=None)[0], abs=0.005)


@pytest.mark.slow
def test_make_real_page(tmp_path):
    """tools.real_frames (make real) on the shared frames: four frame rows and a pooled row whose
    counts are the sum of the two sources' scorecards."""
    from tools import real_frames

    shared = shared_path("kitti_object").parent
    shared_path("nuscenes_sample")
    weights = shared_path("espnetv2_cityscapes", "espnetv2_s_1.5_city_1024x512.pth")
    md = tmp_path / "real.md"
    assert real_frames.main(["--shared", str(shared), "--out", str(tmp_path / "out"), "--md", str(md),
                             "--segment-args", f"--model espnetv2 --weights {weights}"]) == 0
    page = md.read_text()
    rows = [line for line in page.splitlines() if line.startswith("| kitti ") or line.startswith("| nuscenes ")]
    assert len(rows) == 4 and "| **pooled** |" in page and "lt-evaluate --in" in page
    cards = [json.loads((tmp_path / "out" / f"{n}_score" / "scorecard.json").read_text()) for n in ("kitti", "nuscenes")]
    in_view = sum(c["original"]["in_view"] for c in cards)
    assert f"{in_view:,} project into an image" in page
    assert real_frames.main(["--out", str(tmp_path / "out"), "--md", str(tmp_path / "again.md"), "--page-only"]) == 0
    assert (tmp_path / "again.md").read_text() == page
