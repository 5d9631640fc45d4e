"""Label transfer on the simulator's tiny preset: exact label images, only the scene's occlusions left.

``--noise none,occlusion=1`` switches off the segmenter, label policy, capture time and calibration
noise but keeps the real geometry, so every wrong label is an occlusion the transfer missed (or a
silhouette pixel). Ground truth comes from the simulator (``gt_label`` in the strips).
Slow (a simulation and four transfers); the fast variants of the same checks run on the analytic
street in test_transfer.py.
"""

from __future__ import annotations

import json

import pytest

from toolkit.dataset import open_dataset
from toolkit.io.las import read_points
from toolkit.transfer.core import TransferOptions
from toolkit.transfer.strip import StripTask, transfer_strip
from tools import simulate, transfer


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tiny"
    assert simulate.run(["--preset", "tiny", "--seed", "0", "--out", str(out), "--noise", "none,occlusion=1", "-q"]) == 0
    return out


@pytest.fixture(scope="module")
def modes(tiny, tmp_path_factory):
    res = {}
    for mode in ("none", "zbuffer", "raytrace"):
        dest = tmp_path_factory.mktemp(mode)
        assert transfer.run(["--dataset", str(tiny), "--out", str(dest), "--occlusion", mode, "-q"]) == 0
        res[mode] = json.loads((dest / "transfer.json").read_text())["total"]
    return res


@pytest.mark.slow
def test_raytrace_reaches_97_percent_and_both_occlusion_modes_beat_none(modes):
    acc = {m: t["gt_accuracy_seen"] for m, t in modes.items()}
    assert acc["raytrace"] >= 0.97
    assert acc["raytrace"] > acc["none"] + 0.03
    assert acc["zbuffer"] > acc["none"] + 0.02
    assert modes["raytrace"]["seen_share"] > 0.5


@pytest.mark.slow
def test_tracers_agree_on_the_simulator(tiny, tmp_path):
    pytest.importorskip("open3d")
    ds = open_dataset(tiny)
    a = transfer_strip(StripTask(str(ds.path), 0, 0, str(tmp_path / "p.laz"), TransferOptions(tracer="pyramid")))
    b = transfer_strip(StripTask(str(ds.path), 0, 0, str(tmp_path / "o.laz"), TransferOptions(tracer="open3d")))
    assert abs(a["occluded"] - b["occluded"]) <= 0.001 * a["in_image"]
    same = (read_points(tmp_path / "p.laz").histogram() == read_points(tmp_path / "o.laz").histogram()).all(axis=1)
    assert same.mean() >= 0.999
