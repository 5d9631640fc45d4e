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

from conftest import strips_by_both_tracers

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
    (a, b), (ha, hb) = strips_by_both_tracers(tiny, 0, tmp_path)
    assert abs(a["occluded"] - b["occluded"]) <= 0.001 * a["in_image"]
    assert (ha == hb).all(axis=1).mean() >= 0.999
