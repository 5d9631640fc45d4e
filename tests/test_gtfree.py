"""Ground-truth-free cleaners: they read no truth field (removing or scrambling it changes nothing)."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.cleaning.gtfree import ContextRelabeller, VoteSmoother
from toolkit.cleaning.model_io import load_model
from toolkit.cleaning.synthetic import planted_noise
from toolkit.cleaning.table1 import _specs
from toolkit.cleaning.training import collect, fit_cleaner
from toolkit.io.las import LasSource, write_points

METHODS = [("smooth", "gtsmooth", {"gt_free": {"self_weight": 0.5}}), ("relabel", "gtfree_geo", {}),
           ("relabel", "gtfree", {"gt_free": {"rounds": 2}}), ("confident", "gtfree_geo", {"action": "flip"})]
# Each model-fitting case samples and fits three times (over 20 s on a loaded 2-core machine): slow.
CASES = [METHODS[0]] + [pytest.param(*m, marks=pytest.mark.slow) for m in METHODS[1:]]


def _write(root, truth: str):
    paths = []
    for s in (0, 1):
        cloud = planted_noise(3000, seed=s).cloud
        if truth == "scrambled":
            g = cloud["gt_label"]
            cloud = cloud.with_fields(gt_label=np.random.default_rng(s).permutation(g),
                                      gt_instance=np.zeros(len(g), np.uint32))
        elif truth == "none":
            cloud = cloud.drop_fields("gt_label", "gt_instance")
        p = root / truth / f"c{s}" / "s.las"
        write_points(p, cloud, overwrite=True)
        paths.append(p)
    return paths


@pytest.mark.parametrize("method,key,kw", CASES)
def test_gt_free_output_is_the_same_without_or_with_scrambled_truth(tmp_path, method, key, kw):
    specs = _specs(True, 0.5)
    outs = []
    for truth in ("kept", "scrambled", "none"):
        paths = _write(tmp_path, truth)
        sample = collect(paths, [specs[key]], 3000, 0, need_truth=False, protocol="spatial", tile=20.0)
        sample.truth = None      # what a run without ground truth sees (the "none" strips have none)
        model, _ = fit_cleaner(method, sample, specs[key], 0, seed=0, **kw)
        clean, keep, action = model.decide(sample.hist, sample.X[0], unknown="keep")
        outs.append((sample.X[0], clean, keep, action))
    for other in outs[1:]:
        for a, b in zip(outs[0], other):
            assert np.array_equal(a, b)


def _spill(seed, n=4000):
    rng = np.random.default_rng(seed)
    hist = np.zeros((n, 20), np.uint16)
    hist[:, 0] = 5
    spilled = rng.random(n) < 0.1
    hist[spilled, 0], hist[spilled, 13] = 2, 3
    X = np.column_stack([np.full(n, 0.9) + rng.normal(0, 0.01, n), np.full(n, 0.1) + rng.normal(0, 0.01, n)])
    other = rng.random(n) < 0.3                  # a second class elsewhere, so the model has two contexts
    hist[other] = 0
    hist[other, 2] = 5
    X[other] = np.column_stack([np.full(other.sum(), 0.1), np.full(other.sum(), 0.9)])
    return X, hist, np.argmax(hist, axis=1).astype(np.uint8), spilled & ~other, other


def test_relabel_corrects_context_minority_noise():
    # Known answer: flat ground whose votes are 60 % car on a tenth of its points; the context
    # model (fitted on other points of the same kind) sees road there, so they return to road.
    X, hist, label, _, _ = _spill(0)
    est = ContextRelabeller(beta=1.0, params={"min_child_samples": 200}).fit(X, label)
    X, hist, label, spilled, other = _spill(1)
    new, keep, _ = est.decide(X, label, hist)
    assert keep.all() and (new[spilled] == 0).mean() > 0.95 and (new[other] == 2).all()
    # label_quality: high = the given label is likely right; the spilled car labels are the doubtful ones
    q = est.label_quality(X, label, hist)
    assert q[spilled].max() < 0.5 < q[~spilled].min()
    smooth = VoteSmoother(0.5).fit(np.zeros((1, 22)), label[:1])
    nb = np.zeros((len(X), 22))
    nb[:, 0], nb[:, 13] = 0.9, 0.1
    assert (smooth.decide(nb, label, hist)[0][spilled] == 0).all()


@pytest.mark.slow
def test_gt_free_models_roundtrip(tmp_path):
    specs = _specs(True, 0.5)
    paths = _write(tmp_path, "kept")
    for method, key, kw in METHODS[:2]:
        sample = collect(paths, [specs[key]], 3000, 0, protocol="spatial", tile=20.0)
        model, report = fit_cleaner(method, sample, specs[key], 0, seed=0, **kw)
        assert report["test"]["mean_iou"] > 0
        back = load_model(model.save(tmp_path / "m" / method))
        X = sample.X[0]
        assert all(np.array_equal(a, b) for a, b in zip(model.decide(sample.hist, X, unknown="keep"),
                                                         back.decide(sample.hist, X, unknown="keep")))
        assert LasSource(paths[0]).point_count == 3000
