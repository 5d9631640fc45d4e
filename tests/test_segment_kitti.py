"""The KITTI box check on the real frames in ../shared/data/kitti_object (skips without it), with
segmenters whose answer is known: one that paints each object's 2D box with its class (the points
of a 3D box project inside its 2D box, so nearly every box point must count as a hit) and one that
paints everything road (no hits)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import shared_path
from toolkit.geometry import kitti
from toolkit.labels import CITYSCAPES
from toolkit.segment.kitti_check import EXPECTED, box_shares, check_frame, label_points, summarise, to_markdown
from toolkit.segment.models import Segmentation, Segmenter

pytestmark = pytest.mark.shared_data


class BoxPainter(Segmenter):
    """Paints the 2D rectangles of the frame's Car / Pedestrian / Cyclist objects with their first class."""

    kind = "box-painter"

    def __init__(self, objects):
        self.objects = objects

    def segment(self, frames, probabilities=False):
        out = []
        for f in frames:
            labels = np.full(f.bgr.shape[:2], CITYSCAPES.index("building"), dtype=np.uint8)
            for o in self.objects:
                if o.type in EXPECTED:
                    x1, y1, x2, y2 = (int(round(v)) for v in o.box2d)
                    labels[y1:y2 + 1, x1:x2 + 1] = CITYSCAPES.index(EXPECTED[o.type][0])
            out.append(Segmentation(labels))
        return out


class Constant(Segmenter):
    def __init__(self, train_id):
        self.train_id = train_id

    def segment(self, frames, probabilities=False):
        return [Segmentation(np.full(f.bgr.shape[:2], self.train_id, dtype=np.uint8)) for f in frames]


def test_box_check_with_known_answers():
    root = shared_path("kitti_object", "training")
    rows = []
    for frame in kitti.frames(root):
        objects = kitti.read_labels(frame.labels)
        rows += check_frame(frame, {"painted": BoxPainter(objects), "road": Constant(0)})
    assert [r["type"] for r in rows] == ["Pedestrian", "Car", "Cyclist", "Car"]    # frames 000000-000002
    for r in rows:
        painted, road = r["scales"]["painted"], r["scales"]["road"]
        assert painted["points"] > 0 and painted["points"] <= r["box_points"]
        assert painted["share"] >= 0.95, r
        assert road["hits"] == 0 and road["labels"] == {"road": road["points"]}
    summary = summarise(rows, ["painted", "road"])
    assert summary["painted"]["all"]["share"] >= 0.95 and summary["road"]["all"]["share"] == 0.0
    assert summary["painted"]["Car"]["boxes"] == 2 and summary["painted"]["all"]["mean_box_share"] >= 0.95
    assert summary["road"]["Pedestrian"]["mean_box_share"] == 0.0
    table = to_markdown({"summary": summary, "objects": rows})
    assert table.count("\n") == 2 + 4 + len(rows) and "| Cyclist | " in table


def test_label_points_uses_the_cameras_pixel_convention():
    root = shared_path("kitti_object", "training")
    frame = kitti.frames(root)[0]
    calib = kitti.read_calib(frame.calib)
    xyz = kitti.read_velodyne(frame.velodyne).xyz
    w, h = calib.camera.width, calib.camera.height
    # A map whose label is the pixel column modulo 19: each point must get its own column's label.
    labels = np.tile((np.arange(w) % 19).astype(np.uint8), (h, 1))
    ids, ok = label_points(labels, xyz, calib.camera, calib.pose)
    u, _, depth = calib.project_matrix(xyz)      # KITTI's own formula
    assert ok.sum() > 10_000
    assert np.array_equal(ids[ok], (np.floor(u[ok] + 0.5).astype(int) % 19).astype(np.uint8))
    assert (ids[~ok] == 255).all() and (depth[ok] > 0).all()
    shares = box_shares(ids, ok, ok & (ids == 13), ("car",))
    assert shares["share"] == 1.0 and shares["labels"] == {"car": shares["points"]}
