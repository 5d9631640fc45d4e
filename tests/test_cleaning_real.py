"""Sim-trained cleaners applied to real frames (issue 19, part 3).

Fast cases: the thing-vote guard, the campaign-count refusal and the domain check on small
strips with known answers. Slow cases (skipped without ../shared/data): a flipper trained on the
simulator's tiny preset is applied to the real KITTI frames 000000 (a pedestrian) and 000002 (a
car), transferred from the ESPNetv2 reference label maps in ../shared — it must not lower car or
person box IoU on either frame with the default options, a flipper trained with v must refuse
the frames (they have no campaign count), and the domain check must say that the frames lie
outside the simulated training data.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from conftest import shared_path
from toolkit import cleaning, evaluation, simulate, transfer
from toolkit.cleaning import ApplyOptions, TrainOptions
from toolkit.cleaning.base import ACTION_FLIP, ACTION_KEEP
from toolkit.cleaning.model_io import (DOMAIN_WARN, domain_counts, domain_distances, domain_warning,
                                       feature_profile, guarded_points)
from toolkit.dataset import open_dataset
from toolkit.errors import InputError
from toolkit.io.las import LasWriter
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud

CAR, PERSON, ROAD = (CITYSCAPES.index(n) for n in ("car", "person", "road"))


# -- fast: known answers -----------------------------------------------------------------------

class _AlwaysRoad:
    """An estimator that flips every point to road (the failure the guard is for)."""

    def decide(self, X, label, hist=None):
        n = len(label)
        new = np.full(n, ROAD, np.uint8)
        return new, np.ones(n, bool), np.where(new != label, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)


def _model():
    from toolkit.cleaning.model_io import CleaningModel
    from toolkit.features import FeatureSpec
    return CleaningModel("flip", FeatureSpec(v_norm=False), _AlwaysRoad(), tuple(range(19)), tuple(range(19)))


def test_the_guard_keeps_unanimous_thing_votes_and_nothing_else():
    hist = np.zeros((5, 20), np.uint16)
    hist[0, PERSON] = 1                    # one view, person: held
    hist[1, CAR] = 3                       # three views, car: held
    hist[2, CAR], hist[2, ROAD] = 2, 1     # car, not unanimous: flipped
    hist[3, CITYSCAPES.index("building")] = 4   # stuff class: flipped
    hist[4, CAR], hist[4, 19] = 1, 2       # car and void votes: the class votes are unanimous, held
    model = _model()
    X = np.zeros((5, len(model.features)), np.float32)
    clean, keep, action = model.decide(hist, X, guard="things")
    assert clean.tolist() == [PERSON, CAR, ROAD, ROAD, CAR]
    assert action.tolist() == [ACTION_KEEP, ACTION_KEEP, ACTION_FLIP, ACTION_FLIP, ACTION_KEEP]
    assert keep.all()
    clean, _, _ = model.decide(hist, X, guard="none")
    assert (clean == ROAD).all()
    assert guarded_points(hist).tolist() == [True, True, False, False, True]
    with pytest.raises(InputError, match="guard"):
        model.decide(hist, X, guard="cars")


class _ToCar(_AlwaysRoad):
    """Flips every point to car, or removes it (odd rows)."""

    def decide(self, X, label, hist=None):
        n = len(label)
        new = np.full(n, CAR, np.uint8)
        keep = np.arange(n) % 2 == 0
        action = np.where(~keep, 2, np.where(new != label, ACTION_FLIP, ACTION_KEEP)).astype(np.uint8)
        return np.where(keep, new, 255).astype(np.uint8), keep, action


def test_the_strict_guard_also_holds_flips_to_an_unvoted_thing_class_and_removals():
    model = _model()
    model.estimator = _ToCar()
    hist = np.zeros((4, 20), np.uint16)
    hist[0, ROAD] = 2                      # road, no car vote: flip to car held by strict only
    hist[1, PERSON] = 1                    # unanimous person: removal held by both guards
    hist[2, ROAD], hist[2, CAR] = 2, 1     # a car vote among road votes: the flip to car stays
    hist[3, ROAD] = 1                      # removal of a stuff point: stays
    X = np.zeros((4, len(model.features)), np.float32)
    clean, keep, _ = model.decide(hist, X, guard="things")
    assert clean.tolist() == [CAR, PERSON, CAR, 255] and keep.tolist() == [True, True, True, False]
    clean, keep, action = model.decide(hist, X, guard="strict")
    assert clean.tolist() == [ROAD, PERSON, CAR, 255] and keep.tolist() == [True, True, True, False]
    assert action.tolist() == [ACTION_KEEP, ACTION_KEEP, ACTION_FLIP, 2]


def test_the_domain_check_measures_how_far_the_input_lies_from_the_training():
    rng = np.random.default_rng(0)
    # a continuous feature and a discrete one (a view count: most training rows see many views)
    train = np.column_stack([rng.uniform(0, 1, 20_000), rng.integers(1, 13, 20_000)]).astype(np.float32)
    prof = feature_profile(train, ["a", "n"])
    same = np.column_stack([rng.uniform(0, 1, 5000), rng.integers(1, 13, 5000)]).astype(np.float32)
    d = domain_distances(prof, domain_counts(prof, same, ["a", "n"]))
    assert d["a"] < 0.05 and d["n"] < 0.05                       # the same distribution: sampling noise only
    assert domain_warning(prof, domain_counts(prof, same, ["a", "n"]), "x") is None
    # every input row at the smallest training value (one view), the continuous one shifted out
    shifted = np.column_stack([rng.uniform(5, 6, 5000), np.ones(5000)]).astype(np.float32)
    counts = domain_counts(prof, shifted, ["a", "n"])
    d = domain_distances(prof, counts)
    assert d["a"] == pytest.approx(1.0, abs=1e-3)                 # disjoint (but for the training maximum)
    share_one = float((train[:, 1] == 1).mean())                 # about 1/12 of the training rows
    assert d["n"] == pytest.approx(1 - share_one, abs=1e-6)
    line = domain_warning(prof, counts, "where")
    assert line.startswith("where: ") and "a 1.00" in line and "n 0.9" in line and "\n" not in line
    # counts of two blocks add up to the counts of both
    both = domain_counts(prof, np.vstack([same, shifted]), ["a", "n"])
    assert both["n"] == (np.asarray(domain_counts(prof, same, ["a", "n"])["n"]) + counts["n"]).tolist()
    assert domain_warning(None, counts, "x") is None              # a model without a profile
    assert 0 < DOMAIN_WARN < 1


def _strip(path, n=200, v_count=None, v_norm=None):
    rng = np.random.default_rng(1)
    cols = {"x": rng.uniform(0, 10, n), "y": rng.uniform(0, 10, n), "z": rng.uniform(0, 2, n),
            **{f: np.zeros(n, np.uint16) for f in CITYSCAPES.field_names}, "n_views": np.ones(n, np.uint16)}
    cols[CITYSCAPES.field_names[ROAD]] = np.ones(n, np.uint16)
    if v_count is not None:
        cols.update(v_count=v_count, v_norm=v_norm)
    path.parent.mkdir(parents=True, exist_ok=True)
    with LasWriter(path) as w:
        w.write(PointCloud.from_fields(**cols))
    return path


def test_a_model_trained_with_v_refuses_strips_without_a_campaign_count(tmp_path):
    from toolkit.cleaning.stage import check_campaign_count
    no_v = _strip(tmp_path / "a" / "c" / "s.laz")
    one = _strip(tmp_path / "b" / "c" / "s.laz", v_count=np.ones(200, np.uint8), v_norm=np.ones(200, np.float32))
    three = _strip(tmp_path / "d" / "c" / "s.laz", v_count=np.full(200, 1, np.uint8),
                   v_norm=np.full(200, 1 / 3, np.float32))
    with pytest.raises(InputError, match="has none") as e:
        check_campaign_count(no_v, 1000)
    assert "--no-v" in e.value.fix
    with pytest.raises(InputError, match="single campaign"):
        check_campaign_count(one, 1000)
    check_campaign_count(three, 1000)        # one of three campaigns saw these voxels: a measured v


# -- slow: a simulator-trained cleaner on the shared real frames ---------------------------------

FRAMES = ("000000", "000002")     # a pedestrian at 8 m; a car at 33 m (the frames with reference label maps)


@pytest.fixture(scope="module")
def sim_models(tmp_path_factory):
    """Flippers trained on the tiny simulated preset (2 campaigns): histogram only, and with v."""
    from toolkit.occupancy import OccupancyOptions
    from toolkit import occupancy
    work = tmp_path_factory.mktemp("sim")
    simulate.run(work / "sim", simulate.SimulateOptions(preset="tiny"))
    transfer.run(open_dataset(work / "sim"), work / "t", transfer.TransferOptions())
    occupancy.run(work / "t", work / "occ", OccupancyOptions())
    models = {}
    for name, v in (("flip_h", False), ("flip_hv", True)):
        cleaning.train(work / "occ", work / name, TrainOptions(method="flip", v_norm=v, n_iter=0, seed=7,
                                                               max_points=20_000))
        models[name] = work / f"{name}.json"
    return models


@pytest.fixture(scope="module")
def kitti_frames(tmp_path_factory):
    """KITTI frames 000000 and 000002 imported and transferred from the ESPNetv2 reference label maps."""
    from tools import import_ as import_tool
    root = shared_path("kitti_object", "training")
    refs = {f: shared_path("espnetv2_cityscapes", "reference", f"kitti_{f}__s2.0_1024x512.png") for f in FRAMES}
    work = tmp_path_factory.mktemp("kitti")
    assert import_tool.run(["kitti-object", str(root), "--frames", *FRAMES, "--out", str(work / "ds"), "-q"]) == 0
    ds = open_dataset(work / "ds")
    from toolkit.io.images import read_label_image
    from PIL import Image
    for im in ds.campaigns[0].images:
        frame = next(f for f in FRAMES if f in str(im.path))
        cam = ds.cameras[im.camera]
        labels = read_label_image(refs[frame], (cam.width, cam.height))
        Image.fromarray(labels.astype(np.uint8)).save(ds.campaigns[0].label_path_for(im))
    transfer.run(ds, work / "t", transfer.TransferOptions())
    return work


def _scores(frames_dir, cleaned_dir, out):
    evaluation.run(cleaned_dir, out, dataset=frames_dir / "ds", boxes=True, overwrite=True)
    return json.loads((out / "scorecard.json").read_text())


@pytest.mark.slow
@pytest.mark.shared_data
def test_a_sim_trained_flipper_does_not_lower_car_or_person_iou_on_real_frames(sim_models, kitti_frames, tmp_path):
    out = tmp_path / "clean"
    cleaning.apply(kitti_frames / "t", sim_models["flip_h"], out, ApplyOptions(unknown="keep"))
    shutil.copy(kitti_frames / "t" / "transfer.json", out / "transfer.json")
    for f, cls in zip(FRAMES, ("person", "car")):        # each frame on its own: one truth object each
        strip = next(out.rglob(f"{f}.laz"))
        evaluation.run(strip, tmp_path / f, dataset=kitti_frames / "ds", boxes=True)
        card = json.loads((tmp_path / f / "scorecard.json").read_text())
        before, after = card["original"]["classes"][cls], card["cleaned"]["classes"][cls]
        assert before["truth_points"] > 50 and before["iou"] > 0.3, (f, cls, before)
        assert after["iou"] >= before["iou"] - 1e-9, (f, cls, before["iou"], after["iou"])


@pytest.mark.slow
@pytest.mark.shared_data
def test_a_flipper_trained_with_v_refuses_real_frames_and_writes_nothing(sim_models, kitti_frames, tmp_path, capsys):
    from tools import clean as clean_tool
    with pytest.raises(InputError, match="v_norm") as e:
        cleaning.apply(kitti_frames / "t", sim_models["flip_hv"], tmp_path / "out", ApplyOptions(unknown="keep"))
    assert "--no-v" in e.value.fix
    assert not list((tmp_path / "out").rglob("*.laz"))
    rc = clean_tool.run(["apply", "--model", str(sim_models["flip_hv"]), "--in", str(kitti_frames / "t"),
                         "--out", str(tmp_path / "cli"), "--unknown", "keep", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and "v_norm" in err[0]


@pytest.mark.slow
@pytest.mark.shared_data
def test_the_domain_check_warns_that_real_frames_lie_outside_the_simulated_training(sim_models, kitti_frames,
                                                                                   tmp_path, capsys):
    report = cleaning.apply(kitti_frames / "t", sim_models["flip_h"], tmp_path / "out", ApplyOptions(unknown="keep"))
    assert report.domain_warning is not None and "n_views" in report.domain_warning
    assert report.domain["n_views"] > DOMAIN_WARN
    assert f"warning: {report.domain_warning}" in capsys.readouterr().err


def test_the_auto_guard_guards_only_input_far_from_the_training():
    model = _model()
    rng = np.random.default_rng(2)
    names = model.features
    train = rng.uniform(0, 1, (5000, len(names))).astype(np.float32)
    model.info["feature_profile"] = feature_profile(train, names)
    hist = np.zeros((200, 20), np.uint16)
    hist[:, PERSON] = 1                                       # unanimous person votes: the guard holds them
    near = rng.uniform(0, 1, (200, len(names))).astype(np.float32)
    far = near + np.float32(3.0)
    assert model.auto_guard(hist, near) == "none" and model.auto_guard(hist, far) == "strict"
    assert (model.decide(hist, near, guard="auto")[0] == ROAD).all()          # in domain: the model decides
    assert (model.decide(hist, far, guard="auto")[0] == PERSON).all()         # far: guarded
    model.info = {}
    assert model.auto_guard(hist, far) == "none"                              # no profile: nothing to compare
    assert ApplyOptions().guard == "auto"
