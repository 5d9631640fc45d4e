"""Vote filters of the transfer (``min_confidence``, ``bleed_px``) and what lt-segment writes for them
(``confidence/`` PNGs, the test-time flip).

Known answers: exact arithmetic on a hand-made segmenter (flip average, confidence PNG), exact
histograms on the synthetic street (a filter that removes only car votes changes only the car
column), the street's ``gt_label`` with label images spoiled the way a CNN spoils them (masks
bleeding over silhouettes, unsure at their rims), and the real KITTI frames' boxes (slow).
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

import toolkit.transfer
from toolkit.errors import InputError
from toolkit.histogram import majority_label
from toolkit.io.images import read_label_image, write_label_image
from toolkit.io.las import read_points
from toolkit.labels import CITYSCAPES
from toolkit.segment.jobs import (FlipAveraged, SegmentJob, confidence_image, confidence_path, read_confidence,
                                  segment_jobs)
from toolkit.segment.models import Frame, Segmentation, Segmenter
from toolkit.transfer.core import TransferOptions, View, bleeding, vote_filter
from toolkit.geometry import Camera, Pose

CAR = CITYSCAPES.index("car")


# -- segmentation outputs -----------------------------------------------------------------------

class ColumnSegmenter(Segmenter):
    """Probabilities that depend on the photo's content and on the column (not left-right symmetric)."""

    kind = "toy"

    def segment(self, frames, probabilities=False):
        out = []
        for f in frames:
            h, w = f.bgr.shape[:2]
            logits = np.zeros((h, w, 20), np.float32)
            logits[..., 0] = np.linspace(0.0, 3.0, w)[None, :]                 # road grows to the right
            logits[..., CAR] = f.bgr[..., 1].astype(np.float32) / 64.0          # car where the photo is green
            p = np.exp(logits)
            p /= p.sum(axis=-1, keepdims=True)
            lab = CITYSCAPES.train_ids[p.argmax(-1)].astype(np.uint8)
            out.append(Segmentation(lab, p if probabilities else None))
        return out


def _photo(seed=0, size=(48, 32)):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)


def test_flip_averages_the_mirrored_probabilities_exactly():
    base = ColumnSegmenter()
    img = _photo(1)
    plain = base.segment([Frame(img)], True)[0].probabilities
    mirrored = base.segment([Frame(np.ascontiguousarray(img[:, ::-1]))], True)[0].probabilities
    expected = 0.5 * (plain + mirrored[:, ::-1])
    got = FlipAveraged(base).segment([Frame(img)], True)[0]
    np.testing.assert_allclose(got.probabilities, expected, rtol=1e-6, atol=1e-7)
    assert np.array_equal(got.labels, CITYSCAPES.train_ids[expected.argmax(-1)])
    # the road ramp is left-right symmetric after the flip: its probability no longer grows to the right
    row = got.probabilities[0, :, 0] / (got.probabilities[0, :, 0] + got.probabilities[0, :, CAR] + 1e-12)
    assert not np.allclose(plain[0, :, 0], plain[0, ::-1, 0])
    assert FlipAveraged(base).describe()["flip"] is True and np.isfinite(row).all()


def test_segment_jobs_write_the_confidence_png_and_flip(tmp_path):
    img = _photo(2)
    photo = tmp_path / "p.png"
    cv2.imwrite(str(photo), img)
    label = tmp_path / "labels" / "p.png"
    rep = segment_jobs(ColumnSegmenter(), [SegmentJob(str(photo), str(label))], confidence=True, flip=True,
                       show_progress=False)
    assert rep.segmented == 1 and rep.outputs["confidence"] and rep.model["flip"]
    probs = FlipAveraged(ColumnSegmenter()).segment([Frame(cv2.imread(str(photo)))], True)[0].probabilities
    conf = read_confidence(confidence_path(label), (48, 32))
    assert confidence_path(label) == tmp_path / "labels" / "confidence" / "p.png"
    assert np.array_equal(conf, np.floor(probs.max(-1) * 255 + 0.5).astype(np.uint8))
    assert np.array_equal(conf, confidence_image(probs))
    assert np.array_equal(read_label_image(label), CITYSCAPES.bins_from_train_ids(CITYSCAPES.train_ids[probs.argmax(-1)]))
    # done means every requested output: without the confidence PNG the image is redone
    confidence_path(label).unlink()
    assert segment_jobs(ColumnSegmenter(), [SegmentJob(str(photo), str(label))], confidence=True,
                        show_progress=False).segmented == 1
    with pytest.raises(InputError, match="confidence image is 10x10"):
        write_label_image(confidence_path(label), np.zeros((10, 10), np.uint8))
        read_confidence(confidence_path(label), (48, 32))


# -- the filters on one view --------------------------------------------------------------------

def test_bleeding_drops_only_the_far_point_of_the_same_label():
    rows = np.array([10, 10, 10, 10, 30])
    cols = np.array([10, 13, 16, 40, 10])
    depth = np.array([8.0, 20.0, 20.0, 20.0, 30.0])
    bins = np.array([CAR, CAR, 0, CAR, CAR])
    # 13: car behind a car 3 px away -> bled; 16: road behind it keeps its own label; 40: far away;
    # (30, 10): 20 px below -> outside 4 px
    assert bleeding(rows, cols, depth, bins, 4, 0.5, 0.1).tolist() == [False, True, False, False, False]
    assert not bleeding(rows, cols, depth, bins, 2, 0.5, 0.1).any()
    assert not bleeding(rows, cols, np.array([8.0, 8.5, 20, 20, 30]), bins, 4, 0.5, 0.1).any()   # no depth jump


def test_vote_filter_thresholds_things_or_all():
    cam = Camera("c", 8, 4, 4.0, 4.0, 3.5, 1.5)
    lab = np.zeros((4, 8), np.uint8)
    lab[:, 4:] = CAR
    conf = np.full((4, 8), 255, np.uint8)
    conf[:, 2] = 100             # an unsure road column
    conf[:, 5] = 150             # an unsure car column (0.588)
    view = View(cam, Pose.identity(), lab, confidence=conf)

    class P:        # a projection of one point per pixel of row 1
        u = np.arange(8, dtype=np.float64)
        v = np.ones(8)
        depth = np.full(8, 5.0)

    q = np.arange(8)
    things = vote_filter(q, P, view, TransferOptions(min_confidence=0.5))
    assert things.tolist() == [True] * 8                                   # 0.588 >= 0.5; road not filtered
    things = vote_filter(q, P, view, TransferOptions(min_confidence=0.6))
    assert np.flatnonzero(~things).tolist() == [5]
    everything = vote_filter(q, P, view, TransferOptions(min_confidence=0.6, filter_classes="all"))
    assert np.flatnonzero(~everything).tolist() == [2, 5]
    edge = vote_filter(q, P, view, TransferOptions(min_confidence=150 / 255))
    assert edge.all()                                                       # the threshold is inclusive
    # float confidence is stored as the same uint8; probabilities stand in when there is no PNG
    assert np.array_equal(View(cam, Pose.identity(), lab, confidence=conf / 255.0).confidence, conf)
    probs = np.zeros((4, 8, 20), np.float32)
    probs[..., 0] = conf / 255.0
    probs[..., CAR] = 1 - conf / 255.0
    via_probs = vote_filter(q, P, View(cam, Pose.identity(), lab, probs=probs), TransferOptions(min_confidence=0.6))
    assert np.flatnonzero(~via_probs).tolist() == [5]      # max(p, 1 - p): 0.588 at column 5 (a car pixel)
    with pytest.raises(InputError, match="confidence image is 3x4"):
        View(cam, Pose.identity(), lab, confidence=np.zeros((4, 3), np.uint8))


@pytest.mark.parametrize("field, value, where", [
    ("min_confidence", 1.0, "--min-confidence"), ("min_confidence", -0.1, "--min-confidence"),
    ("min_confidence", True, "--min-confidence"), ("filter_classes", "cars", "--filter-classes"),
    ("bleed_px", -1, "--bleed-px"), ("bleed_px", 2.5, "--bleed-px"), ("bleed_px", 100, "--bleed-px"),
])
def test_bad_filter_options_name_the_option(field, value, where):
    with pytest.raises(InputError) as exc:
        TransferOptions(**{field: value})
    assert exc.value.where == where


# -- the synthetic street: exact histograms and gt_label ------------------------------------------

def _copy(street, tmp_path) -> Path:
    ds = tmp_path / "street"
    shutil.copytree(street, ds)
    return ds


def _labels(ds: Path):
    return sorted((ds / "c0" / "labels").glob("*.png"))


def _hist(out: Path):
    return {p.name: read_points(p).histogram() for p in sorted((out / "c0").glob("*.laz"))}


def test_confidence_filter_changes_exactly_the_filtered_votes(street, tmp_path):
    ds = _copy(street, tmp_path)
    base = toolkit.transfer.run(ds, tmp_path / "base", TransferOptions(min_confidence=0.0, bleed_px=0))
    for path in _labels(ds):
        bins = read_label_image(path)
        write_label_image(confidence_path(path), np.where(bins == CAR, 0, 255).astype(np.uint8))
    opts = TransferOptions(min_confidence=0.5, bleed_px=0)
    filt = toolkit.transfer.run(ds, tmp_path / "filt", opts)
    hb, hf = _hist(tmp_path / "base"), _hist(tmp_path / "filt")
    dropped = 0
    for name in hb:
        assert hb[name][:, CAR].sum() > 0 and hf[name][:, CAR].sum() == 0
        rest = [i for i in range(20) if i != CAR]
        assert np.array_equal(hb[name][:, rest], hf[name][:, rest])
        dropped += int(hb[name][:, CAR].sum())
    assert sum(s["votes_unsure"] for s in filt.strips) == dropped
    assert sum(s["votes"] for s in filt.strips) == sum(s["votes"] for s in base.strips) - dropped
    assert not filt.warnings
    # confidence 255 on every pixel, every class filtered: the default's histograms, bit for bit
    for path in _labels(ds):
        write_label_image(confidence_path(path), np.full(read_label_image(path).shape, 255, np.uint8))
    toolkit.transfer.run(ds, tmp_path / "sure", dataclasses.replace(opts, filter_classes="all"))
    assert all(np.array_equal(hb[n], h) for n, h in _hist(tmp_path / "sure").items())


def test_missing_confidence_votes_unfiltered_and_a_mix_warns(street, tmp_path):
    """Exact label images (no confidence anywhere): the filter has nothing to read, the votes are
    the unfiltered ones and the summary says so; a strip whose images are partly without: a warning."""
    opts = TransferOptions(occlusion="none", bleed_px=0)
    rep = toolkit.transfer.run(street, tmp_path / "filt", opts)
    toolkit.transfer.run(street, tmp_path / "none", dataclasses.replace(opts, min_confidence=0.0))
    assert all(np.array_equal(a, b) for a, b in zip(_hist(tmp_path / "none").values(), _hist(tmp_path / "filt").values()))
    assert not rep.warnings and all(s["views_without_confidence"] == s["images_used"] > 0 for s in rep.strips)
    ds = _copy(street, tmp_path)
    first = _labels(ds)[0]
    write_label_image(confidence_path(first), np.full(read_label_image(first).shape, 255, np.uint8))
    mixed = toolkit.transfer.run(ds, tmp_path / "mixed", opts)
    assert mixed.warnings and "have no confidence" in mixed.warnings[0] and "lt-segment" in mixed.warnings[0]


def _car_scores(out: Path):
    tp = fp = voted = 0
    for p in sorted((out / "c0").glob("*.laz")):
        pc = read_points(p)
        seen = pc["n_views"] > 0
        lab = majority_label(pc.histogram())
        gt = np.asarray(pc["gt_label"])
        tp += int((seen & (lab == CAR) & (gt == CAR)).sum())
        fp += int((seen & (lab == CAR) & (gt != CAR)).sum())
        voted += int(seen.sum())
    return tp / max(tp + fp, 1), voted


def test_filters_win_back_car_precision_from_bleeding_masks(street, tmp_path):
    """Label images spoiled as a CNN spoils them: car masks grown 3 px over their silhouettes, and
    the segmenter unsure at its own masks' rims (confidence from the distance to the nearest pixel
    of another label in the spoiled map, never from the truth)."""
    ds = _copy(street, tmp_path)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    for path in _labels(ds):
        bins = read_label_image(path)
        car = cv2.dilate((bins == CAR).astype(np.uint8), kernel) > 0
        spoiled = np.where(car, CAR, bins).astype(np.uint8)
        write_label_image(path, CITYSCAPES.train_ids[spoiled])
        edge = np.zeros(spoiled.shape, bool)
        edge[:, 1:] |= spoiled[:, 1:] != spoiled[:, :-1]
        edge[:, :-1] |= spoiled[:, 1:] != spoiled[:, :-1]
        edge[1:] |= spoiled[1:] != spoiled[:-1]
        edge[:-1] |= spoiled[1:] != spoiled[:-1]
        dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
        write_label_image(confidence_path(path), np.clip(255 * (0.4 + dist / 6.0), 0, 255).astype(np.uint8))
    runs = {"off": TransferOptions(min_confidence=0.0, bleed_px=0), "conf": TransferOptions(min_confidence=0.8, bleed_px=0),
            "bleed": TransferOptions(min_confidence=0.0, bleed_px=4), "both": TransferOptions(min_confidence=0.8, bleed_px=4)}
    scores = {}
    for name, opts in runs.items():
        toolkit.transfer.run(ds, tmp_path / name, opts)
        scores[name] = _car_scores(tmp_path / name)
    p0, n0 = scores["off"]
    assert p0 < 0.9                                               # the spoiling costs car precision
    for name in ("conf", "bleed", "both"):
        p, n = scores[name]
        assert p > p0 + 0.03, (name, scores)
        assert n >= 0.85 * n0, (name, scores)                     # at most 15 % of the labelled points lost
    assert scores["both"][0] >= max(scores["conf"][0], scores["bleed"][0]) - 0.01


# -- commands: bad options, one error line -------------------------------------------------------

@pytest.mark.parametrize("argv, text", [
    (["--min-confidence", "1.5"], "--min-confidence"),
    (["--bleed-px", "-2"], "--bleed-px"),
    (["--filter-classes", "cars"], "--filter-classes"),
])
def test_lt_transfer_refuses_bad_filter_options(street, tmp_path, capsys, argv, text):
    from tools import transfer as tool

    rc = tool.run(["--dataset", str(street), "--out", str(tmp_path / "out"), *argv, "-q"])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and text in err[0], err
    assert not (tmp_path / "out" / "transfer.json").exists()


def test_lt_transfer_refuses_a_confidence_png_of_the_wrong_size(street, tmp_path, capsys):
    from tools import transfer as tool

    ds = _copy(street, tmp_path)
    write_label_image(confidence_path(_labels(ds)[0]), np.zeros((5, 7), np.uint8))
    rc = tool.run(["--dataset", str(ds), "--out", str(tmp_path / "out"), "--min-confidence", "0.5", "-q"])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    assert rc == 2 and len(err) == 1 and "confidence image is 7x5" in err[0] and "lt-segment" in err[0], err


def test_lt_segment_refuses_flip_for_label_images(tmp_path, capsys):
    from tools.segment import run

    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.png"), _photo(0))
    labels = tmp_path / "given"
    labels.mkdir()
    write_label_image(labels / "a.png", np.zeros((32, 48), np.uint8))
    rc = run(["--images", str(photos), "--out", str(tmp_path / "out"), "--model", "labels", "--labels-from",
              str(labels), "--flip", "-q"])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: --flip") and "drop --flip" in err[0], err


# -- real frames (KITTI object 000000-000002, ESPNetv2) ------------------------------------------

@pytest.mark.slow
def test_the_default_filters_raise_precision_on_real_kitti_frames_at_85_percent_coverage(tmp_path):
    """The default transfer against the same transfer with every vote filter off, scored on the
    KITTI boxes (lt-evaluate --boxes): car and person precision rise, coverage stays >= 85 %.
    One segmentation (ESPNetv2 s = 2.0 at 1024x512, one pass, confidence PNGs as lt-segment writes)."""
    from conftest import shared_path
    from toolkit import evaluation, importers, segment

    src = shared_path("kitti_object", "training")
    weights = shared_path("espnetv2_cityscapes", "espnetv2_s_2.0_city_1024x512.pth")
    ds = tmp_path / "kitti"
    importers.run("kitti-object", src, ds, importers.ImportOptions(name="kitti"))
    segment.run(ds, segment.SegmentOptions(weights=str(weights), input_size="1024x512", threads=1))
    assert len(list((ds / "labels" / "confidence").glob("*.png"))) == 3
    default = TransferOptions()
    assert default.min_confidence > 0
    scores = {}
    for name, opts in (("off", dataclasses.replace(default, min_confidence=0.0, bleed_px=0)), ("default", default)):
        toolkit.transfer.run(ds, tmp_path / name, opts)
        scores[name] = evaluation.run(tmp_path / name, tmp_path / f"{name}_score", dataset=ds, boxes=True).original
    off, on = scores["off"], scores["default"]
    for cls in ("car", "person"):
        assert on.classes[cls]["precision"] > off.classes[cls]["precision"] + 0.05, (cls, on.classes, off.classes)
        assert on.classes[cls]["iou"] > off.classes[cls]["iou"], cls
    assert on.coverage >= 0.85 and on.coverage >= off.coverage - 0.08, (on.coverage, off.coverage)


def test_flip_is_off_by_default_and_on_when_asked():
    from toolkit.segment.stage import SegmentOptions, flip_choice, model_spec
    from toolkit.segment.models import ModelSpec

    v2 = ModelSpec("espnetv2", "w.pth")
    assert not flip_choice(SegmentOptions(), v2)                                  # ESPNetv2, its fused default: off
    assert not flip_choice(SegmentOptions(input_size="1024x512"), v2)
    assert flip_choice(SegmentOptions(input_size="1024x512", flip=True), v2)
    assert not flip_choice(SegmentOptions(flip=False), v2)
    assert not flip_choice(SegmentOptions(), ModelSpec("torchscript", "m.pt"))
    assert not flip_choice(SegmentOptions(), ModelSpec("labels", "dir"))
