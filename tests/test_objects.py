"""Object consistency after the transfer (toolkit/transfer/objects.py, lt-transfer --objects).

Known answers from a constructed scene: a ground plane, one car-sized box of points with a mask
that covers only part of it, a long wall with a few car votes, a far stray car vote on the road.
The stage test runs the transfer on the analytic street (exact labels, gt_label) with and
without the pass and checks the pass does not lower the accuracy against that truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from toolkit.histogram import majority_label
from toolkit.io.las import read_points
from toolkit.transfer import TransferOptions
from toolkit.transfer.objects import ground_mask, link_components, object_labels, object_votes

CAR, PERSON, ROAD, BUILDING, FENCE = 13, 11, 0, 2, 4


def _scene(rng):
    """ground 40 x 20 m at z = 0 (0.2 m spacing), a 4.2 x 1.8 x 1.4 m car body at x 10..14.2, a
    12 m wall at y = 8; returns points and the index ranges of car, wall, ground."""
    gx, gy = np.meshgrid(np.arange(0.0, 40.0, 0.2), np.arange(-10.0, 10.0, 0.2))
    ground = np.column_stack([gx.ravel(), gy.ravel(), rng.normal(0, 0.01, gx.size)])
    # the car: its side and top facing the scanner, sampled like scan lines
    sx, sz = np.meshgrid(np.arange(10.0, 14.2, 0.1), np.arange(0.35, 1.4, 0.15))
    side = np.column_stack([sx.ravel(), np.full(sx.size, -0.9), sz.ravel()])
    tx, ty = np.meshgrid(np.arange(10.5, 13.5, 0.1), np.arange(-0.9, 0.9, 0.15))
    top = np.column_stack([tx.ravel(), ty.ravel(), np.full(tx.size, 1.4)])
    car = np.vstack([side, top])
    wx, wz = np.meshgrid(np.arange(14.0, 26.0, 0.1), np.arange(0.3, 3.0, 0.15))
    wall = np.column_stack([wx.ravel(), np.full(wx.size, 8.0), wz.ravel()])
    xyz = np.vstack([car, wall, ground])
    n_car, n_wall = len(car), len(wall)
    return xyz, slice(0, n_car), slice(n_car, n_car + n_wall), slice(n_car + n_wall, len(xyz))


def test_ground_and_objects_are_found(rng):
    xyz, car, wall, ground = _scene(rng)
    g = ground_mask(xyz)
    assert g[ground].mean() > 0.99 and not g[car].any() and not g[wall].any()
    comp = link_components(xyz[~g], np.full(int((~g).sum()), 0.3))
    off = np.flatnonzero(~g)
    car_ids = np.unique(comp[np.isin(off, np.arange(car.start, car.stop))])
    wall_ids = np.unique(comp[np.isin(off, np.arange(wall.start, wall.stop))])
    assert len(car_ids) == 1 and len(wall_ids) == 1 and car_ids[0] != wall_ids[0]


def test_a_half_masked_car_becomes_one_car_and_a_wall_keeps_its_label(rng):
    xyz, car, wall, ground = _scene(rng)
    hist = np.zeros((len(xyz), 20), np.uint16)
    idx = np.arange(car.start, car.stop)
    hist[idx[: int(0.6 * len(idx))], CAR] = 1                           # 60 % of the car seen as car
    hist[idx[int(0.6 * len(idx)): int(0.8 * len(idx))], FENCE] = 1       # 20 % as fence (the mask missed them)
    hist[wall, BUILDING] = 1                                             # (the last 20 % of the car: no vote)
    w = np.arange(wall.start, wall.stop)
    hist[w[:40], CAR] = 2                                                # a few car votes bled onto the wall
    hist[ground, ROAD] = 1
    far = ground.start + int(np.argmin(np.linalg.norm(xyz[ground] - [30.0, -5.0, 0.0], axis=1)))
    near = ground.start + int(np.argmin(np.linalg.norm(xyz[ground] - [12.0, -1.3, 0.0], axis=1)))
    hist[far] = 0
    hist[far, CAR] = 3                                                   # a stray car vote on the road
    hist[near] = 0
    hist[near, CAR] = 3                                                  # the car's own label just beside it
    res = object_labels(xyz, hist)
    assert (res.label[car] == CAR).all() and res.forced[car].all()
    assert res.promoted == len(idx) - int(0.6 * len(idx))
    assert res.filled == len(idx) - int(0.8 * len(idx))
    # the wall is larger than any car: its own votes stay, the bled car votes too (no object decides them)
    assert (res.label[w[40:]] == BUILDING).all() and (res.label[w[:40]] == CAR).all()
    assert res.label[far] == 255 and res.hist[far].sum() == 0            # stray: dropped
    assert res.label[near] == CAR                                        # under / beside its object: kept
    assert res.stray == 1
    # the votes the pass writes reproduce its labels through the ordinary majority rule
    new, added = object_votes(res.hist, res.label, res.forced)
    assert (majority_label(new) == res.label).all()
    assert added >= res.promoted


def test_an_object_mostly_unseen_is_not_decided_by_a_few_votes(rng):
    xyz, car, wall, ground = _scene(rng)
    hist = np.zeros((len(xyz), 20), np.uint16)
    idx = np.arange(car.start, car.stop)
    hist[idx[:10], PERSON] = 1            # 10 bled person votes, the rest hidden: no decision
    res = object_labels(xyz, hist)
    assert not res.forced[car].any() and (res.label[idx[10:]] == 255).all()


def test_evidence_decides_the_object_the_kept_votes_label(rng):
    xyz, car, wall, ground = _scene(rng)
    idx = np.arange(car.start, car.stop)
    kept = np.zeros((len(xyz), 20), np.uint16)
    kept[idx[:5], CAR] = 1                # the confidence filter kept only 5 car votes
    kept[idx[5:30], FENCE] = 1
    raw = kept.copy()
    raw[idx[30:], CAR] = 1                # before the filter: most of the car voted car
    assert not object_labels(xyz, kept).forced[car].any()
    res = object_labels(xyz, kept, evidence=raw)
    assert (res.label[car] == CAR).all()


def test_object_votes_break_ties_towards_the_object():
    hist = np.zeros((4, 20), np.uint16)
    hist[0, [0, CAR]] = 2                 # tie road / car: the majority rule picks road (lower bin)
    hist[1, 2] = 5                        # building 5
    hist[3, FENCE] = 1
    label = np.array([CAR, CAR, CAR, 255], np.uint8)
    new, added = object_votes(hist, label, np.array([True, True, True, True]))
    assert majority_label(new)[:3].tolist() == [CAR, CAR, CAR]
    assert new[2, CAR] == 1 and new[1, CAR] == 6 and (new[3] == hist[3]).all()
    assert added == 1 + 6 + 1


@pytest.mark.slow
@pytest.mark.parametrize("evidence", ["unfiltered", "votes"])
def test_the_stage_pass_keeps_the_street_accuracy(street, tmp_path, evidence):
    import toolkit.transfer

    base = toolkit.transfer.run(street, tmp_path / "base", TransferOptions(objects=False))
    obj = toolkit.transfer.run(street, tmp_path / "obj", TransferOptions(objects=True, objects_evidence=evidence))
    assert TransferOptions().objects == "frames"                # on by default for frame campaigns only
    assert obj.total["points"] == base.total["points"]
    assert obj.total["gt_accuracy_seen"] >= base.total["gt_accuracy_seen"] - 0.002
    assert obj.total["seen"] >= base.total["seen"]
    rep = json.loads((tmp_path / "obj" / "transfer.json").read_text())
    assert all("objects" in s for s in rep["strips"]) and rep["options"]["objects"] is True
    assert not list((tmp_path / "obj").glob(".lt-tmp-*"))        # the evidence pass leaves nothing behind
    for s in rep["strips"]:
        pc = read_points(s["output"])
        assert (majority_label(pc.histogram()) == pc["label"]).all()
        assert ((pc["n_views"] > 0).sum()) == s["seen"]


def test_bad_object_options_are_refused(tmp_path):
    import toolkit.transfer
    from toolkit.errors import InputError

    # refused before the dataset is opened
    with pytest.raises(InputError, match="objects-evidence"):
        toolkit.transfer.run(tmp_path / "none", tmp_path / "x", TransferOptions(objects_evidence="maybe"))


def test_make_real_page_sums_the_object_counts():
    from tools.real_frames import _object_line, object_counts

    rep = {"strips": [{"objects": {"objects": 10, "thing_objects": 2, "objects_promoted": 30, "objects_filled": 20,
                                   "objects_stray": 1, "object_votes": 35}},
                      {"objects": {"objects": 5, "thing_objects": 1, "objects_promoted": 4, "objects_filled": 0,
                                   "objects_stray": 2, "object_votes": 4}}]}
    counts = object_counts(rep)
    assert counts == {"objects": 15, "thing_objects": 3, "objects_promoted": 34, "objects_filled": 20,
                      "objects_stray": 3, "object_votes": 39}
    line = _object_line(counts, {"objects": True, "objects_evidence": "unfiltered"})
    assert "3 of 15" in line and "34 points" in line and "(20 of them" in line
    assert object_counts({"strips": [{}]}) is None and _object_line(None, {"objects": False}) == "off"


def test_lt_transfer_reads_the_object_flags():
    from tools import transfer as tool
    from tools._options import options_from_args

    args = tool.build_parser().parse_args(["--dataset", "d", "--out", "o", "--objects", "--objects-evidence", "votes"])
    opts = options_from_args(TransferOptions, args)
    assert opts.objects is True and opts.objects_evidence == "votes"
    def parsed(*extra):
        return options_from_args(TransferOptions, tool.build_parser().parse_args(["--dataset", "d", "--out", "o",
                                                                                   *extra])).objects
    assert parsed() == "frames"                                  # the default: single-scan frame campaigns only
    assert parsed("--objects", "off") is False and parsed("--no-objects") is False
    assert parsed("--objects", "frames") == "frames" and parsed("--objects", "on") is True


def test_the_default_runs_the_pass_on_frame_campaigns_only():
    from types import SimpleNamespace

    from toolkit.transfer.objects import applies_to

    frames, strip = SimpleNamespace(is_frames=True), SimpleNamespace(is_frames=False)
    default = TransferOptions()
    assert applies_to(default, frames) and not applies_to(default, strip)
    assert applies_to(TransferOptions(objects=True), strip)
    assert not applies_to(TransferOptions(objects=False), frames)
    from toolkit.errors import InputError
    from toolkit.transfer.objects import check_options

    check_options(default)
    with pytest.raises(InputError, match="--objects"):
        check_options(TransferOptions(objects="sometimes"))
