"""Evaluation: IoU, best case, confusions and removed points, cross-checked against scikit-learn."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import confusion_matrix, jaccard_score, precision_score, recall_score

from toolkit.errors import InputError
from toolkit.evaluation import (Counts, Evaluation, class_ids, count_labels, evaluate_strip, normalise,
                                sum_counts)
from toolkit.io.las import write_points
from toolkit.labels import PAPER_EVAL_CLASSES
from toolkit.records import PointCloud

IDS = class_ids(None)


def _random_labels(rng, n=5000):
    truth = rng.choice(np.r_[np.arange(19), 255], size=n, p=np.r_[np.full(19, 0.9 / 19), 0.1]).astype(np.uint8)
    pred = np.where(rng.random(n) < 0.6, truth, rng.integers(0, 19, n)).astype(np.uint8)
    pred[truth == 255] = rng.integers(0, 19, (truth == 255).sum())
    return truth, pred


def test_iou_and_confusion_match_scikit_learn(rng):
    truth, pred = _random_labels(rng)
    ev = Evaluation.from_counts(count_labels(truth, pred))
    gt = truth != 255
    expect = jaccard_score(truth[gt], pred[gt], labels=IDS, average=None, zero_division=0)
    assert np.allclose([ev.iou[n] for n in PAPER_EVAL_CLASSES], expect)
    assert ev.mean_iou == pytest.approx(expect.mean())
    cm = confusion_matrix(truth[gt], pred[gt], labels=np.arange(19))
    assert np.array_equal(ev.confusion, cm)
    # per column: precision on the diagonal; per row: recall
    assert np.allclose(np.diag(normalise(cm, 0))[IDS],
                       precision_score(truth[gt], pred[gt], labels=IDS, average=None, zero_division=0))
    assert np.allclose(np.diag(normalise(cm, 1))[IDS],
                       recall_score(truth[gt], pred[gt], labels=IDS, average=None, zero_division=0))
    assert np.allclose(normalise(cm, 0).sum(0)[cm.sum(0) > 0], 1)


def test_removed_points_are_left_out_and_reported(rng):
    truth, pred = _random_labels(rng)
    keep = rng.random(len(truth)) < 0.7
    original = pred.copy()
    ev = Evaluation.from_counts(count_labels(truth, pred, keep=keep, original=original))
    sel = keep & (truth != 255)
    expect = jaccard_score(truth[sel], pred[sel], labels=IDS, average=None, zero_division=0)
    assert np.allclose([ev.iou[n] for n in PAPER_EVAL_CLASSES], expect)
    removed = ~keep & (truth != 255)
    assert ev.removed == removed.sum()
    assert ev.removed_share == pytest.approx(removed.sum() / (truth != 255).sum())
    assert ev.removed_by_truth["car"] == (removed & (truth == 13)).sum()
    assert ev.removed_by_original["road"] == (removed & (original == 0)).sum()
    assert ev.evaluated == sel.sum()


def test_unlabelled_points_excluded_or_counted_as_misses(rng):
    truth, pred = _random_labels(rng)
    pred[rng.random(len(pred)) < 0.1] = 255
    counts = count_labels(truth, pred)
    gt = truth != 255
    ex = Evaluation.from_counts(counts, unlabelled="exclude")
    sel = gt & (pred != 255)
    assert np.allclose([ex.iou[n] for n in PAPER_EVAL_CLASSES],
                       jaccard_score(truth[sel], pred[sel], labels=IDS, average=None, zero_division=0))
    assert ex.unlabelled == (gt & (pred == 255)).sum()
    wrong = Evaluation.from_counts(counts, unlabelled="wrong")
    # scikit-learn counts a prediction 255 as a miss (FN) of the true class
    assert np.allclose([wrong.iou[n] for n in PAPER_EVAL_CLASSES],
                       jaccard_score(truth[gt], pred[gt], labels=IDS, average=None, zero_division=0))


def test_best_case_counts_any_vote_for_the_truth():
    hist = np.zeros((4, 20), np.uint16)
    hist[0, [0, 13]] = [5, 1]   # truth car (13): majority road, but one car vote -> correct in best case
    hist[1, 0] = 4              # truth car, no car vote -> road in best case too
    hist[2, 0] = 3              # truth road, road -> correct
    hist[3, [1, 0]] = [3, 2]    # truth road, majority sidewalk, a road vote -> correct
    truth = np.array([13, 13, 0, 0], np.uint8)
    pred = np.array([0, 0, 0, 1], np.uint8)
    ev = Evaluation.from_counts(count_labels(truth, pred, hist=hist), classes=("road", "car", "sidewalk"))
    assert ev.iou["road"] == pytest.approx(1 / 4) and ev.iou["car"] == 0.0
    # best case: predictions (13, 0, 0, 0): road TP 2, FP 1 -> 2/3; car 1/2
    assert ev.best_iou["road"] == pytest.approx(2 / 3) and ev.best_iou["car"] == pytest.approx(1 / 2)


def test_counts_add_up_over_chunks(rng):
    truth, pred = _random_labels(rng)
    whole = count_labels(truth, pred)
    parts = [count_labels(truth[i:i + 700], pred[i:i + 700]) for i in range(0, len(truth), 700)]
    total = parts[0]
    for p in parts[1:]:
        total = total + p
    assert np.array_equal(total.confusion, whole.confusion) and np.array_equal(total.truth, whole.truth)
    again = Counts.from_dict(json.loads(json.dumps(whole.to_dict())))
    assert np.array_equal(again.dataset, whole.dataset)


def test_bad_ground_truth_and_class_names():
    with pytest.raises(InputError, match="not Cityscapes trainIds"):
        count_labels(np.array([0, 40]), np.array([0, 1]))
    with pytest.raises(InputError, match="predictions"):
        count_labels(np.array([0, 1]), np.array([0]))
    with pytest.raises(InputError, match="unknown class name"):
        class_ids(["road", "spaceship"])
    assert class_ids(["traffic_light", "13"]).tolist() == [6, 13]


def _strip(path, rng, n=3000, with_truth=True, hist=True):
    hist_ = rng.integers(0, 3, (n, 20)).astype(np.uint16)
    cols = dict(x=rng.uniform(0, 50, n), y=rng.uniform(0, 5, n), z=rng.uniform(0, 3, n))
    if with_truth:
        cols["gt_label"] = rng.integers(0, 19, n).astype(np.uint8)
    pc = PointCloud.from_fields(**cols)
    if hist:
        pc = pc.with_histogram(hist_)
    write_points(path, pc, overwrite=True)
    return pc


def test_streamed_strip_equals_in_memory(tmp_path, rng):
    from toolkit.histogram import majority_label
    pc = _strip(tmp_path / "c" / "s.las", rng)
    streamed = Counts.from_dict(evaluate_strip(str(tmp_path / "c" / "s.las"), chunk_size=777)["original"])
    direct = count_labels(pc["gt_label"], majority_label(pc.histogram()), hist=pc.histogram())
    assert np.array_equal(streamed.confusion, direct.confusion)
    assert np.array_equal(streamed.best_confusion, direct.best_confusion)


def test_truth_file_must_match_the_points(tmp_path, rng):
    _strip(tmp_path / "a.las", rng, n=500, with_truth=False)
    _strip(tmp_path / "t.las", rng, n=400)
    with pytest.raises(InputError, match="does not match the points"):
        evaluate_strip(str(tmp_path / "a.las"), str(tmp_path / "t.las"))
    _strip(tmp_path / "t2.las", rng, n=500)  # same count, other positions
    with pytest.raises(InputError, match="does not match the points"):
        evaluate_strip(str(tmp_path / "a.las"), str(tmp_path / "t2.las"))
    with pytest.raises(InputError, match="no gt_label"):
        evaluate_strip(str(tmp_path / "a.las"))


def test_tool_writes_report_and_refuses_bad_input(tmp_path, rng, capsys):
    from tools.evaluate import run
    _strip(tmp_path / "in" / "c0" / "s0.las", rng)
    _strip(tmp_path / "in" / "c0" / "s1.las", rng)
    assert run(["--in", str(tmp_path / "in"), "--out", str(tmp_path / "ev"), "-q", "--calibration"]) == 0
    rep = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert rep["original"]["points"] == 6000 and len(rep["original"]["iou"]) == 14
    assert (tmp_path / "ev" / "confusion_original_precision.png").stat().st_size > 1000
    assert "| **mean** |" in (tmp_path / "ev" / "evaluation.md").read_text()
    assert "car predictions that are road" in capsys.readouterr().out
    # again without --overwrite: refused, exit 2
    assert run(["--in", str(tmp_path / "in"), "--out", str(tmp_path / "ev"), "-q"]) == 2
    _strip(tmp_path / "nohist" / "s.las", rng, hist=False)
    assert run(["--in", str(tmp_path / "nohist"), "--out", str(tmp_path / "ev2"), "-q"]) == 2
    assert "run lt-transfer first" in capsys.readouterr().err


def test_sum_counts_skips_missing_parts(rng):
    truth, pred = _random_labels(rng, 100)
    c = count_labels(truth, pred).to_dict()
    assert sum_counts([None, c, c]).points == 200
    assert sum_counts([None]) is None


def test_a_class_whose_points_were_all_removed_scores_zero():
    truth = np.array([0, 0, 0, 1, 1, 2, 2], np.uint8)
    pred = np.array([0, 0, 1, 1, 1, 2, 0], np.uint8)
    keep = truth != 2                                   # every point of class 2 removed
    ev = Evaluation.from_counts(count_labels(truth, pred, keep=keep), classes=[0, 1, 2])
    assert ev.iou["building"] == 0.0                    # trainId 2, not "absent"
    assert ev.mean_iou == pytest.approx((2 / 3 + 2 / 3 + 0.0) / 3)
    assert ev.removed == 2 and ev.removed_by_truth == {"building": 2}
    # a class without ground truth and without predictions stays out of the mean
    ev2 = Evaluation.from_counts(count_labels(truth, pred), classes=[0, 1, 2, 5])
    assert ev2.iou["pole"] is None


def test_library_run_is_the_tool(tmp_path, rng):
    """toolkit.evaluation.run writes the bytes lt-evaluate writes, returns them as its report,
    refuses to replace them, writes nothing on bad input and takes its options from EvaluateOptions."""
    from toolkit import OutputExistsError, evaluation
    from tools.evaluate import run as tool
    _strip(tmp_path / "in" / "c0" / "s0.las", rng)
    _strip(tmp_path / "in" / "c0" / "s1.las", rng)
    assert tool(["--in", str(tmp_path / "in"), "--out", str(tmp_path / "cli"), "-q", "--no-figures",
                 "--classes", "road", "car"]) == 0
    options = evaluation.EvaluateOptions(classes=("road", "car"), figures=False)
    report = evaluation.run(tmp_path / "in", tmp_path / "lib", options)
    for name in ("evaluation.json", "evaluation.md"):
        assert (tmp_path / "lib" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes()
    assert report.to_dict() == json.loads((tmp_path / "lib" / "evaluation.json").read_text())
    assert report.markdown() == (tmp_path / "lib" / "evaluation.md").read_text()
    assert report.original.classes == ("road", "car") and report.kind == "points"
    assert report.summary_lines()[-1] == f"report: {tmp_path / 'lib' / 'evaluation.md'}"
    assert not list((tmp_path / "lib").glob("*.png"))
    before = (tmp_path / "lib" / "evaluation.json").stat().st_mtime_ns
    with pytest.raises(OutputExistsError):
        evaluation.run(tmp_path / "in", tmp_path / "lib", options)
    assert (tmp_path / "lib" / "evaluation.json").stat().st_mtime_ns == before
    with pytest.raises(InputError, match="no ground-truth strip"):
        evaluation.run(tmp_path / "in", tmp_path / "lib2", truth=tmp_path / "nowhere")
    assert not (tmp_path / "lib2").exists()
    with pytest.raises(InputError, match="needs --dataset"):
        evaluation.run(tmp_path / "in", tmp_path / "lib3", boxes=True)
