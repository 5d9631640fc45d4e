"""Train/test protocols: spatial tiles along the street (known tiles, no leakage) and the random split."""

from __future__ import annotations

import numpy as np
import pytest

from toolkit.cleaning.split import BUFFER, TEST, TRAIN, TileSplit, cv_splitter, split_from_strips
from toolkit.cleaning.synthetic import planted_noise
from toolkit.cleaning.training import collect, fit_cleaner
from toolkit.errors import InputError
from toolkit.features import FeatureSpec
from toolkit.io.las import write_points


def test_tiles_of_a_street_along_x_are_known():
    # Two strips (campaigns) over the same 0..200 m of a street along x, 40 m wide.
    boxes = [[[0.0, -20.0], [200.0, 20.0]], [[0.0, -20.0], [200.0, 20.0]]]
    s = TileSplit.from_boxes(boxes, [1000, 1000], test_size=0.2, seed=3, tile=25.0, buffer=4.0)
    assert np.allclose(np.abs(s.axis), [1.0, 0.0]) and s.length == pytest.approx(200.0)
    assert len(s.test_tiles) == 2            # 8 tiles of equal expected share: 2 reach 20 %
    t = s.test_tiles[0]
    x0 = s.origin[0] + t * 25.0           # the axis points along +x
    probe = np.array([[x0 + 12.5, 0.0], [x0 + 24.9, 19.0], [x0 - 3.0, 0.0], [x0 + 28.0, 0.0], [x0 - 5.0, 0.0]])
    roles = s.role(probe)
    assert roles[:2].tolist() == [TEST, TEST] and roles[2] == BUFFER
    assert roles[3] in (BUFFER, TEST)        # 3 m past the tile: buffer, unless the next tile is a test tile too
    assert roles[4] in (TRAIN, TEST)         # 5 m before: beyond the 4 m buffer


def test_axis_follows_a_diagonal_street():
    # Strips laid one after another along the diagonal x = y.
    boxes = [[[10.0 * i, 10.0 * i], [10.0 * i + 12.0, 10.0 * i + 12.0]] for i in range(20)]
    s = TileSplit.from_boxes(boxes, [100] * 20, 0.15, 0, tile=20.0, buffer=2.0)
    assert np.allclose(s.axis, [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-6)


def test_a_street_of_one_tile_is_refused():
    with pytest.raises(InputError, match="one tile"):
        TileSplit.from_boxes([[[0, 0], [10, 5]]], [100], tile=25.0)


def _strips(root, seeds=(0, 1), n=6000):
    paths = []
    for s in seeds:
        p = root / f"c{s}" / "s.las"
        write_points(p, planted_noise(n, seed=s).cloud, overwrite=True)
        paths.append(p)
    return paths


def test_spatial_sample_has_no_training_point_in_or_beside_a_test_tile(tmp_path):
    paths = _strips(tmp_path)
    spec = FeatureSpec(v_norm=True, neighbourhood=True)
    sample = collect(paths, [spec], max_points=4000, seed=1, protocol="spatial", test_size=0.2,
                     test_points=3000, tile=20.0, buffer=3.0)
    grid = TileSplit.from_dict(sample.split)
    assert grid.test_tiles == split_from_strips(paths, 0.2, 1, 20.0, 3.0).test_tiles
    tr, te = sample.indices()
    s = grid.along(sample.xy)
    tiles = grid.tile_of(sample.xy)
    assert set(tiles[te]) <= set(grid.test_tiles)
    assert not set(tiles[tr]) & set(grid.test_tiles)
    # Every training point is more than the buffer from every test point along the street.
    lo = np.array([t * grid.tile for t in grid.test_tiles])
    dist = np.min(np.maximum(lo[None, :] - s[tr, None], s[tr, None] - (lo[None, :] + grid.tile)), axis=1)
    assert dist.min() >= 3.0
    # Both strips (campaigns) contribute test points: a test tile is held out in every campaign.
    assert len(te) > 1000 and len(tr) > 1000


def test_spatial_cv_folds_never_share_a_tile():
    rng = np.random.default_rng(0)
    groups = rng.integers(0, 9, 900)
    y = rng.integers(0, 3, 900)
    for fit, val in cv_splitter(3, 0, groups).split(np.zeros((900, 1)), y, groups):
        assert not set(groups[fit]) & set(groups[val])


def test_fit_cleaner_trains_only_on_training_tiles(tmp_path):
    paths = _strips(tmp_path)
    spec = FeatureSpec(v_norm=True)
    sample = collect(paths, [spec], max_points=4000, seed=2, protocol="spatial", test_size=0.2, tile=20.0)
    model, report = fit_cleaner("flip", sample, spec, 0, n_iter=0, seed=2)
    assert model.info["protocol"] == "spatial" and model.info["test_points"] == int(sample.test.sum())
    assert model.info["train_points"] == int((~sample.test).sum())
    # Changing the test points' truth leaves the fitted model unchanged (they are not trained on).
    sample2 = sample.take(np.arange(len(sample)))
    sample2.truth = sample.truth.copy()
    sample2.truth[sample.test] = (sample2.truth[sample.test] + 1) % 19
    model2, _ = fit_cleaner("flip", sample2, spec, 0, n_iter=0, seed=2)
    X = sample.X[0][:500]
    assert np.array_equal(model.estimator.predict_proba(X), model2.estimator.predict_proba(X))


def test_axis_follows_the_strips_tracks_when_their_boxes_coincide():
    # Every campaign's strip covers the whole diagonal street: same boxes, the tracks give the axis.
    boxes = [[[0.0, 0.0], [100.0, 100.0]]] * 3
    tracks = [[[5.0, 5.0], [95.0, 95.0]], [[96.0, 94.0], [4.0, 6.0]], [[5.0, 6.0], [94.0, 95.0]]]
    s = TileSplit.from_boxes(boxes, [100] * 3, 0.15, 0, tile=20.0, buffer=2.0, tracks=tracks)
    assert np.allclose(s.axis, [np.sqrt(0.5), np.sqrt(0.5)], atol=0.02)
    assert s.length == pytest.approx(100 * np.sqrt(2), rel=1e-3)     # the tracks give the axis to ~0.3 deg
