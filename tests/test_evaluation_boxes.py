"""The box scorecard (toolkit.evaluation_boxes, lt-evaluate --boxes) on a synthetic frame with
known answers: points placed in a car box, a person box, an ignore box, margin shells, a DontCare
rectangle, a background wall, behind the camera and beyond range; labels chosen per point.
IoU / precision / recall are checked against scikit-learn on the points that must be scored,
coverage against a direct count."""

from __future__ import annotations

import json

import numpy as np
import pytest

from toolkit.evaluation_boxes import (BACKGROUND, Box, BoxCounts, BoxScore, BoxView, box_from_dict, count_boxes,
                                      read_boxes, truth_from_boxes, write_boxes)
from toolkit.errors import InputError
from toolkit.geometry import Camera, Pose
from toolkit.io.images import write_label_image
from toolkit.io.las import write_points
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud
from toolkit.transfer.frames import write_frame_dataset
from tools import evaluate as tool

CAR, PERSON, ROAD, BUILDING = (CITYSCAPES.index(n) for n in ("car", "person", "road", "building"))
# camera looking along +x of the frame (x forward, y left, z up): camera x = -y, camera y = -z
R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAMERA = Camera("cam", 200, 100, 100.0, 100.0, 99.5, 49.5)
POSE = Pose(R, np.zeros(3))


def _inside(rng, box: Box, n: int, shrink: float = 0.05) -> np.ndarray:
    l, w, h = box.size
    local = rng.uniform(-0.5, 0.5, (n, 3)) * (np.array([l, w, h]) - 2 * shrink)
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    x = c * local[:, 0] - s * local[:, 1]
    y = s * local[:, 0] + c * local[:, 1]
    return np.stack([x, y, local[:, 2]], 1) + np.asarray(box.center)


def _shell(rng, box: Box, n: int, out: float = 0.15) -> np.ndarray:
    """Points ``out`` metres beyond the box's +length face (inside the 0.3 m margin)."""
    l, w, h = box.size
    local = np.stack([np.full(n, l / 2 + out), rng.uniform(-0.4, 0.4, n) * w, rng.uniform(-0.4, 0.4, n) * h], 1)
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    return np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1) \
        + np.asarray(box.center)


def scene(seed: int = 0):
    """Points, the kind of each point, and the boxes (one strip 'strip_000.laz', one image)."""
    rng = np.random.default_rng(seed)
    car = Box("strip_000.laz", "Car", CAR, (10.0, 0.0, 0.0), (4.0, 2.0, 1.5), 0.3)
    person = Box("strip_000.laz", "Pedestrian", PERSON, (6.0, 3.0, 0.0), (0.6, 0.6, 1.8), 0.0)
    van = Box("strip_000.laz", "Van", None, (15.0, -4.0, 0.0), (5.0, 2.0, 2.0), 0.0)
    # DontCare: pixels u 118..134 hold the wall's columns y <= -6 (u = 99.5 + 100 * -y / 30)
    dontcare = Box("strip_000.laz", "DontCare", None, None, None, 0.0, "images/cam.png", (118.0, 0.0, 134.0, 99.0))
    yy, zz = np.meshgrid(np.arange(-10.0, 10.01, 0.5), np.arange(-2.0, 2.01, 0.5))
    wall = np.stack([np.full(yy.size, 30.0), yy.ravel(), zz.ravel()], 1)
    parts = {
        "car": _inside(rng, car, 300), "person": _inside(rng, person, 80), "van": _inside(rng, van, 120),
        "shell": np.vstack([_shell(rng, car, 40), _shell(rng, person, 10)]),
        "wall": wall[wall[:, 1] > -5.9], "dontcare": wall[wall[:, 1] < -5.9],
        "behind": rng.uniform([-20, -5, -1], [-1, 5, 1], (100, 3)),
        "far": np.stack([np.full(30, 90.0), rng.uniform(-5, 5, 30), rng.uniform(-1, 1, 30)], 1),
    }
    kinds = np.concatenate([[k] * len(v) for k, v in parts.items()])
    xyz = np.vstack(list(parts.values()))
    # labels: each point gets one of car, person, road, building, a void majority or no vote
    choice = rng.choice([CAR, PERSON, ROAD, BUILDING, 255, -1], len(xyz), p=[0.35, 0.15, 0.15, 0.2, 0.05, 0.1])
    kind_bias = {"car": CAR, "person": PERSON}
    for k, cls in kind_bias.items():                  # most box points get their class
        sel = (kinds == k) & (rng.random(len(xyz)) < 0.6)
        choice[sel] = cls
    pred = np.where(choice < 0, 255, choice)
    voted = choice >= 0
    return xyz, kinds, pred, voted, [car, person, van, dontcare]


def expected(kinds, pred, voted, classes=(CAR, PERSON)):
    """Figures by construction, computed with scikit-learn on the points that must be scored."""
    from sklearn.metrics import confusion_matrix, jaccard_score, precision_score, recall_score

    scored = np.isin(kinds, ["car", "person", "wall"])
    truth = np.select([kinds == "car", kinds == "person"], [CAR, PERSON], BACKGROUND)
    keep = scored & voted
    t, p = truth[keep], pred[keep]
    labels = list(classes)
    out = {"iou": jaccard_score(t, p, labels=labels, average=None),
           "precision": precision_score(t, p, labels=labels, average=None),
           "recall": recall_score(t, p, labels=labels, average=None),
           "confusion": confusion_matrix(t, p, labels=labels)}
    in_view = np.isin(kinds, ["car", "person", "wall", "van", "shell", "dontcare"])
    out["coverage"] = voted[in_view].sum() / in_view.sum()
    out["class_coverage"] = [voted[scored & (truth == c)].mean() for c in classes]
    return out


def test_scorecard_matches_sklearn_and_direct_counts():
    xyz, kinds, pred, voted, boxes = scene()
    views = [BoxView(CAMERA, POSE, 0.0, "images/cam.png")]
    counts = count_boxes(xyz, pred, voted, views, boxes)
    score = BoxScore.from_counts(counts)
    want = expected(kinds, pred, voted)
    for k, name in enumerate(("car", "person")):
        f = score.classes[name]
        assert f["iou"] == pytest.approx(want["iou"][k], abs=1e-12)
        assert f["precision"] == pytest.approx(want["precision"][k], abs=1e-12)
        assert f["recall"] == pytest.approx(want["recall"][k], abs=1e-12)
        assert f["coverage"] == pytest.approx(want["class_coverage"][k], abs=1e-12)
        assert f["tp"] == want["confusion"][k, k]
    assert score.coverage == pytest.approx(want["coverage"], abs=1e-12)
    in_view = np.isin(kinds, ["car", "person", "wall", "van", "shell", "dontcare"])
    assert score.in_view == in_view.sum()
    assert score.ignored == np.isin(kinds, ["van", "shell", "dontcare"]).sum()
    assert score.scored == np.isin(kinds, ["car", "person", "wall"]).sum()
    # the bands: car (~10 m) and person (~6 m) points lie below 20 m, the wall at 30 m
    assert sum(b["in_view"] for b in score.bands) == score.in_view
    assert score.bands[3]["in_view"] == 0 and score.bands[2]["in_view"] == np.isin(kinds, ["wall", "dontcare"]).sum()
    rows = {r["category"]: r for r in score.boxes}
    assert rows["Car"]["points"] == (kinds == "car").sum()
    assert rows["Car"]["correct"] == ((kinds == "car") & voted & (pred == CAR)).sum()


def test_unlabelled_wrong_counts_unvoted_points_as_misses():
    from sklearn.metrics import jaccard_score, recall_score

    xyz, kinds, pred, voted, boxes = scene(1)
    counts = count_boxes(xyz, pred, voted, [BoxView(CAMERA, POSE, 0.0, "images/cam.png")], boxes)
    score = BoxScore.from_counts(counts, unlabelled="wrong")
    scored = np.isin(kinds, ["car", "person", "wall"])
    truth = np.select([kinds == "car", kinds == "person"], [CAR, PERSON], BACKGROUND)[scored]
    p = np.where(voted, pred, 254)[scored]               # 254: "no vote", never a class
    assert score.classes["car"]["iou"] == pytest.approx(jaccard_score(truth, p, labels=[CAR], average=None)[0])
    assert score.classes["car"]["recall"] == pytest.approx(recall_score(truth, p, labels=[CAR], average=None)[0])
    assert score.classes["car"]["recall"] < BoxScore.from_counts(counts).classes["car"]["recall"]


def test_counts_add_over_chunks():
    xyz, kinds, pred, voted, boxes = scene(2)
    views = [BoxView(CAMERA, POSE, 0.0, "images/cam.png")]
    whole = count_boxes(xyz, pred, voted, views, boxes)
    cut = len(xyz) // 3
    parts = count_boxes(xyz[:cut], pred[:cut], voted[:cut], views, boxes) + \
        count_boxes(xyz[cut:], pred[cut:], voted[cut:], views, boxes)
    np.testing.assert_array_equal(whole.confusion, parts.confusion)
    np.testing.assert_array_equal(whole.seen, parts.seen)
    a, b = BoxScore.from_counts(whole), BoxScore.from_counts(BoxCounts.from_dict(parts.to_dict()))
    assert a.classes == b.classes
    assert [(r["points"], r["voted"], r["correct"]) for r in a.boxes] == \
        [(r["points"], r["voted"], r["correct"]) for r in b.boxes]


def test_two_classes_in_one_point_and_margins_are_ignored():
    a = Box("s", "Car", CAR, (0.0, 0.0, 0.0), (2.0, 2.0, 2.0), 0.0)
    b = Box("s", "Pedestrian", PERSON, (1.0, 0.0, 0.0), (1.0, 1.0, 2.0), 0.0)
    pts = np.array([[0.9, 0.0, 0.0],      # in both boxes: ignored
                    [0.3, 0.0, 0.0],      # in the car only, but within 0.3 m of the person box: ignored
                    [-0.8, 0.0, 0.0],     # car, clear of the other box
                    [1.6, 0.0, 0.0],      # in no box, beyond the car's shell (1.3), in the person's
                    [3.0, 0.0, 0.0]])     # background
    truth, ignored = truth_from_boxes(pts, [a, b])
    assert ignored.tolist() == [True, True, False, True, False]
    assert truth[2] == CAR and truth[4] == BACKGROUND


def test_box_file_validation(tmp_path):
    good = Box("strip_000.laz", "Car", CAR, (1.0, 2.0, 3.0), (4.0, 2.0, 1.5), 0.2, "images/a.png", (1, 2, 3, 4))
    path = write_boxes(tmp_path / "boxes.json", [good])
    assert read_boxes(path) == [Box("strip_000.laz", "Car", CAR, (1.0, 2.0, 3.0), (4.0, 2.0, 1.5), 0.2,
                                    "images/a.png", (1.0, 2.0, 3.0, 4.0))]
    for row, words in [({"strip": "s", "train_id": 30, "center": [0, 0, 0], "size": [1, 1, 1]}, "trainId"),
                       ({"strip": "s", "train_id": 13, "center": [0, 0, 0], "size": [1, -1, 1]}, "positive"),
                       ({"strip": "s", "train_id": 13, "center": [0, 0, 0]}, "only one"),
                       ({"strip": "s", "train_id": 13, "image": "a.png", "bbox2d": [0, 0, 1, 1]}, "ignored"),
                       ({"strip": "s", "train_id": None}, "no 3-D extent")]:
        with pytest.raises(InputError, match=words):
            box_from_dict(row)
    (tmp_path / "bad.json").write_text(json.dumps({"format": "other", "boxes": []}))
    with pytest.raises(InputError, match="lt-boxes-1"):
        read_boxes(tmp_path / "bad.json")


@pytest.fixture
def frame_dataset(tmp_path):
    """The scene as a frame dataset and a hand-written 'transfer output' with the chosen labels."""
    xyz, kinds, pred, voted, boxes = scene(3)
    write_label_image(tmp_path / "label.png", np.zeros((100, 200), np.uint8))
    pc = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
    ds = write_frame_dataset(tmp_path / "ds", pc, [("cam", CAMERA, POSE, tmp_path / "label.png", None)], "frame")
    hist = np.zeros((len(xyz), 20), np.uint16)
    hist[voted & (pred < 19), np.where(pred < 19, pred, 0)[voted & (pred < 19)]] = 1
    hist[voted & (pred == 255), 19] = 1
    fields = {n: hist[:, i] for i, n in enumerate(CITYSCAPES.field_names)}
    out = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], n_views=voted.astype(np.uint16), **fields)
    (tmp_path / "tin" / "frame").mkdir(parents=True)
    write_points(tmp_path / "tin" / "frame" / "strip_000.laz", out)
    # the dataset stores the image as images/cam.png: the DontCare box names it so
    write_boxes(tmp_path / "ds" / "boxes.json", boxes)
    return tmp_path, ds, kinds, pred, voted


def test_lt_evaluate_boxes_file(frame_dataset, capsys):
    tmp, ds, kinds, pred, voted = frame_dataset
    argv = ["--in", str(tmp / "tin"), "--dataset", str(ds), "--boxes", str(tmp / "ds" / "boxes.json"),
            "--out", str(tmp / "score"), "-q"]
    assert tool.run(argv) == 0
    data = json.loads((tmp / "score" / "scorecard.json").read_text())
    want = expected(kinds, pred, voted)
    assert data["original"]["classes"]["car"]["iou"] == pytest.approx(want["iou"][0], abs=1e-12)
    assert data["original"]["classes"]["person"]["precision"] == pytest.approx(want["precision"][1], abs=1e-12)
    assert data["original"]["coverage"] == pytest.approx(want["coverage"], abs=1e-12)
    assert data["strips"]["frame/strip_000"]["coverage"] == data["original"]["coverage"]
    md = (tmp / "score" / "scorecard.md").read_text()
    assert "coverage" in md and "| car |" in md
    out = capsys.readouterr().out
    assert "coverage" in out
    assert tool.run(argv) == 2                               # refuses to overwrite
    assert "output exists already" in capsys.readouterr().err


def test_lt_evaluate_boxes_bad_input(frame_dataset, capsys):
    tmp, ds, *_ = frame_dataset
    base = ["--in", str(tmp / "tin"), "--out", str(tmp / "s2"), "-q"]
    assert tool.run(base + ["--boxes"]) == 2                # no --dataset
    assert "needs --dataset" in capsys.readouterr().err
    assert tool.run(base + ["--boxes", "--dataset", str(ds)]) == 2     # manifest has no boxes key
    assert "no campaign has a boxes key" in capsys.readouterr().err
    write_boxes(tmp / "other.json", [Box("elsewhere.laz", "Car", CAR, (1.0, 0.0, 0.0), (1.0, 1.0, 1.0))])
    assert tool.run(base + ["--boxes", str(tmp / "other.json"), "--dataset", str(ds)]) == 2
    assert "no box names a strip" in capsys.readouterr().err


def test_pipeline_report_shows_the_scorecard(frame_dataset):
    """lt-pipeline on a dataset with boxes and no per-point truth: the evaluate stage writes the
    scorecard (no gt_label needed) and the report has its section."""
    from tools import pipeline

    tmp, ds, *_ = frame_dataset
    manifest = (tmp / "ds" / "dataset.toml").read_text()
    (tmp / "ds" / "dataset.toml").write_text(manifest.replace('strips = [', 'boxes = "boxes.json"\nstrips = ['))
    config = tmp / "p.toml"
    config.write_text(f'out_dir = "{tmp / "pout"}"\ndataset = "{tmp / "ds"}"\n'
                      + "".join(f"[{s}]\nenabled = false\n" for s in ("align", "occupancy", "cluster", "clean",
                                                                     "evaluate_clean", "export", "render")))
    assert pipeline.run([str(config), "-q"]) == 0
    card = json.loads(next((tmp / "pout").glob("*_evaluate/scorecard.json")).read_text())
    assert card["original"]["in_view"] > 0
    assert card["original"]["classes"]["car"]["truth_points"] > 0
    report = next((tmp / "pout").glob("*_report/report.md")).read_text()
    assert "Label quality against 3-D boxes" in report and "coverage" in report
