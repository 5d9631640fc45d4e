"""Label-noise cleaners on planted noise with exact truth; compiled inference; models on disk; lt-clean."""

from __future__ import annotations

import json

import lightgbm as lgb
import numpy as np
import pytest

from toolkit.arrays import unique_rows
from toolkit.bench.cleaning import benchmark
from toolkit.cleaning import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from toolkit.cleaning.confident import ConfidentCleaner, confident_issues
from toolkit.cleaning.entropy import EntropyFilter
from toolkit.cleaning.inference import CompiledForest
from toolkit.cleaning.learned import LabelFlipper, NoiseRemover, RemoveOrFlip
from toolkit.cleaning.model_io import CleaningModel, apply_strip, load_model
from toolkit.cleaning.neighbourhood import strip_features
from toolkit.cleaning.synthetic import planted_noise
from toolkit.errors import InputError
from toolkit.evaluation import Evaluation, count_labels, iou_from_confusion
from toolkit.features import FeatureSpec, neighbourhood_features, neighbourhood_sums, point_features
from toolkit.histogram import entropy, normalize
from toolkit.io.las import LasSource, write_points
from toolkit.labels import CITYSCAPES

FAST = {"n_estimators": 40, "num_leaves": 15, "max_depth": 6, "learning_rate": 0.15}
DYNAMIC = ("person", "rider", "bicycle")


@pytest.fixture(scope="module")
def planted():
    d = planted_noise(8000, seed=3)
    order = np.random.default_rng(0).permutation(len(d.label))
    return d, order[:6800], order[6800:]


def _miou(truth, clean, keep=None):
    return Evaluation.from_counts(count_labels(truth, clean, keep=keep))


# -- compiled inference ----------------------------------------------------------------------

@pytest.mark.parametrize("objective,params", [("binary", {"max_depth": 6}), ("multiclass", {"max_depth": 5}),
                                              ("binary", {"num_leaves": 63}),  # deeper than complete trees allow
                                              ("binary", {"max_depth": 4, "zero_as_missing": True})])
def test_compiled_forest_equals_booster_predict(rng, objective, params):
    X = rng.random((3000, 12)).astype(np.float32)
    X[::13, 2] = 0.0
    y = (X[:, 0] * 4).astype(int) if objective == "multiclass" else (X[:, 0] + X[:, 1] > 1).astype(int)
    extra = {"num_class": 4} if objective == "multiclass" else {}
    b = lgb.train({"objective": objective, "verbose": -1, "num_threads": 1, **extra, **params},
                  lgb.Dataset(X, y), num_boost_round=30)
    forest = CompiledForest.from_booster(b)
    for data in (X, np.where(np.arange(12) == 3, np.nan, X).astype(np.float32)):
        ours, theirs = forest.predict(data), b.predict(data)
        assert np.allclose(ours, theirs, rtol=0, atol=1e-12)
        general = forest.predict(data, kernel="general")
        assert np.allclose(general, theirs, rtol=0, atol=1e-12)
        if ours.ndim == 2:
            assert np.array_equal(ours.argmax(1), theirs.argmax(1))
    # raw scores are the very same sums
    assert np.allclose(forest.raw_score(X)[:, 0], b.predict(X, raw_score=True).reshape(len(X), -1)[:, 0],
                       rtol=0, atol=1e-12)


def test_benchmark_reports_agreement(rng):
    X = rng.random((2000, 8)).astype(np.float32)
    b = lgb.train({"objective": "binary", "verbose": -1, "max_depth": 5, "num_threads": 1},
                  lgb.Dataset(X, (X[:, 0] > 0.4).astype(int)), 20)
    r = benchmark(b, X, repeats=1)
    assert r["same_decisions"] and r["max_abs_difference"] < 1e-12 and r["compiled_points_per_s"] > 0


def test_unique_rows_groups_bitwise_equal_rows(rng):
    X = rng.integers(0, 4, (5000, 3)).astype(np.float32)
    X[7] = [-0.0, 1, 2]  # -0.0 is another bit pattern than 0.0: its own group, never a wrong merge
    first, inverse = unique_rows(X)
    assert np.array_equal(X[first][inverse], X)
    expected = np.unique(X.view(np.dtype((np.void, 12))).ravel())
    assert len(first) == len(expected) and first.tolist() == sorted(first.tolist())


def test_dedup_path_equals_direct_path(rng):
    """Predicting once per distinct row and scattering back gives the very same numbers."""
    votes = rng.integers(0, 4, (6000, 4)).astype(np.float32)  # few distinct rows, like vote histograms
    X = np.concatenate([votes / np.maximum(votes.sum(1, keepdims=True), 1), votes.sum(1, keepdims=True)], 1)
    X = X.astype(np.float32)
    y = (votes[:, 0] > votes[:, 1]).astype(int)
    for objective, extra in (("binary", {}), ("multiclass", {"num_class": 3})):
        target = y if objective == "binary" else np.argmax(votes[:, :3], 1)
        b = lgb.train({"objective": objective, "verbose": -1, "num_threads": 1, "max_depth": 5, **extra},
                      lgb.Dataset(X, target), 20)
        forest = CompiledForest.from_booster(b)
        assert len(unique_rows(X)[0]) < len(X) // 10
        deduped, direct = forest.predict(X), forest.predict(X, dedup=False)
        assert np.array_equal(deduped, direct)
        assert np.array_equal(forest.raw_score(X), forest.raw_score(X, dedup=False))
        assert np.allclose(deduped, b.predict(X), rtol=0, atol=1e-12)
        unique = rng.random((3000, X.shape[1])).astype(np.float32)  # all distinct: the direct path
        assert np.array_equal(forest.predict(unique), forest.predict(unique, dedup=False))


def test_remove_or_flip_dedup_equals_per_model_scores(planted, fitted):
    d, tr, te = planted
    rem, flip = fitted
    X = np.repeat(d.X[te], 3, axis=0)  # duplicated rows take the deduplicating path
    label = np.repeat(d.label[te], 3)
    rof = RemoveOrFlip.from_models(rem, flip)
    clean, keep, action = rof.decide(X, label)
    p_ok = rem.booster_.predict(X)
    proba = flip.booster_.predict(X)
    best = flip.classes_[np.argmax(proba, 1)]
    flip_it = (p_ok < 0.5) & (best != label) & (proba.max(1) >= 0.5)
    expected = np.where(p_ok >= 0.5, label, np.where(flip_it, best, 255))
    assert np.array_equal(clean, expected) and np.array_equal(keep, (p_ok >= 0.5) | flip_it)
    # and the same decisions as on the distinct rows alone
    c1, k1, a1 = rof.decide(d.X[te], d.label[te])
    assert np.array_equal(np.repeat(c1, 3), clean) and np.array_equal(np.repeat(a1, 3), action)


def test_compiled_forest_refuses_wrong_width(rng):
    X = rng.random((200, 5)).astype(np.float32)
    b = lgb.train({"objective": "binary", "verbose": -1}, lgb.Dataset(X, (X[:, 0] > 0.5).astype(int)), 3)
    with pytest.raises(InputError, match="feature columns"):
        CompiledForest.from_booster(b).predict(X[:, :4])


# -- features --------------------------------------------------------------------------------

def test_neighbourhood_sums_equal_brute_force(rng):
    xyz = rng.uniform(0, 4, (600, 3))
    vals = rng.random((600, 2))
    sums, counts = neighbourhood_sums(xyz, vals, cell=0.5)
    vox = np.floor(xyz / 0.5).astype(int)
    near = (np.abs(vox[:, None, :] - vox[None, :, :]) <= 1).all(axis=2)
    assert np.array_equal(counts, near.sum(1))
    assert np.allclose(sums, near.astype(float) @ vals)


def test_features_by_chunk_equal_whole_strip(tmp_path):
    d = planted_noise(3000, seed=5)
    path = tmp_path / "s.las"
    write_points(path, d.cloud)
    spec = FeatureSpec(neighbourhood=True)
    whole = point_features(LasSource(path).read(), spec)
    chunked = np.concatenate([X for _, X in strip_features(path, spec, chunk_size=700)])
    assert np.allclose(whole, chunked, atol=1e-5)
    assert whole.shape[1] == len(spec.names())
    gt_free = FeatureSpec(histogram=False, neighbourhood=True, exclude_self=True)
    assert "nb_agree" not in gt_free.names() and not any(n.startswith("h_") for n in gt_free.names())


def test_geometry_features_equal_brute_force(rng):
    from toolkit.features import GEOMETRY_NAMES, geometry_features
    # A ground plane, a box standing on it and a pole, in map coordinates (large offsets).
    ground = np.c_[rng.uniform(0, 12, 3000), rng.uniform(0, 6, 3000), rng.normal(0, 0.01, 3000)]
    box = np.c_[rng.uniform(4, 8, 800), rng.uniform(2, 4, 800), np.full(800, 1.4)]
    pole = np.c_[rng.normal(10, 0.02, 300), rng.normal(3, 0.02, 300), rng.uniform(0, 4, 300)]
    xyz = np.concatenate([ground, box, pole]) + [690_000.0, 5_330_000.0, 512.0]
    cell = 0.5
    F = geometry_features(xyz, cell)
    assert F.shape == (len(xyz), len(GEOMETRY_NAMES)) and np.isfinite(F).all()
    vox = np.floor(xyz / cell).astype(np.int64)
    col = np.floor(xyz[:, :2] / (4 * cell)).astype(np.int64)
    for i in rng.choice(len(xyz), 60, replace=False):
        nb = xyz[(np.abs(vox - vox[i]) <= 1).all(axis=1)]
        if len(nb) < 3:
            continue
        w, v = np.linalg.eigh(np.cov(nb.T, bias=True))
        assert F[i, 0] == pytest.approx(abs(v[2, 0]), abs=1e-3)
        assert F[i, 1] == pytest.approx((w[2] - w[1]) / w[2], abs=1e-3)
        assert F[i, 2] == pytest.approx((w[1] - w[0]) / w[2], abs=1e-3)
        assert F[i, 3] == pytest.approx(nb[:, 2].std(), abs=1e-4)
        assert F[i, 4] == pytest.approx(xyz[i, 2] - nb[:, 2].mean(), abs=1e-4)
        near = (np.abs(col - col[i]) <= 1).all(axis=1)
        assert F[i, 5] == pytest.approx(xyz[i, 2] - xyz[near, 2].min(), abs=1e-4)
    g, b, p = F[:3000], F[3000:3800], F[3800:]
    assert np.median(g[:, 0]) > 0.99 and np.median(g[:, 2]) > 0.5 and np.median(g[:, 5]) < 0.05
    assert np.median(b[:, 5]) == pytest.approx(1.4, abs=0.05)
    assert np.median(p[:, 1]) > 0.8


def test_features_for_many_specs_equal_each_computed_alone():
    from toolkit.cleaning.training import features_for_specs
    d = planted_noise(3000, seed=3)
    pc, ctx = d.cloud[:2000], d.cloud[2000:]
    specs = [FeatureSpec(v_norm=False), FeatureSpec(), FeatureSpec(derived=True),
             FeatureSpec(neighbourhood=True), FeatureSpec(neighbourhood=True, derived=True, geometry=True),
             FeatureSpec(neighbourhood=True, cell=1.0), FeatureSpec(geometry=True, v_norm=False),
             FeatureSpec(histogram=False, neighbourhood=True, exclude_self=True),
             FeatureSpec(histogram=False, neighbourhood=True, exclude_self=True, geometry=True)]
    together = features_for_specs(pc, specs, ctx)
    for s, X in zip(specs, together):
        assert np.array_equal(X, point_features(pc, s, context=ctx)), s


def test_geometry_bench_case_agrees_with_open3d():
    from toolkit.bench.features import bench_geometry_features
    m = bench_geometry_features(scale=0.025)
    assert m.extra["points"] == 50_000 and m.ours > 0 and m.baseline > 0
    # Cube vs ball neighbourhoods: the normals still agree on a street of planes and boxes.
    assert m.extra["normal_z_median_abs_difference"] < 0.05


def test_geometry_features_by_chunk_equal_whole_strip(tmp_path):
    d = planted_noise(3000, seed=5)
    path = tmp_path / "s.las"
    write_points(path, d.cloud)
    spec = FeatureSpec(neighbourhood=True, geometry=True)
    assert spec.names()[-6:] == ("geo_normal_z", "geo_linearity", "geo_planarity", "geo_sz", "geo_dz", "geo_height")
    whole = point_features(LasSource(path).read(), spec)
    chunked = np.concatenate([X for _, X in strip_features(path, spec, chunk_size=700)])
    assert whole.shape == chunked.shape == (3000, len(spec.names()))
    assert np.allclose(whole, chunked, atol=1e-4)


def test_histogram_columns_per_distinct_histogram_equal_direct():
    """point_features computes the histogram columns once per distinct vote histogram: same values."""
    d = planted_noise(4000, seed=5)
    h = d.cloud.histogram()
    assert len(np.unique(h, axis=0)) < len(h) // 2  # the deduplicating path is taken
    direct = np.concatenate([normalize(h), h.sum(1, dtype=np.int64).astype(np.float32)[:, None],
                             entropy(h)[:, None], np.asarray(d.cloud["v_norm"], np.float32)[:, None]], 1)
    assert np.array_equal(point_features(d.cloud, FeatureSpec()), direct)
    nb = point_features(d.cloud, FeatureSpec(neighbourhood=True))
    assert np.array_equal(nb[:, :direct.shape[1]], direct)
    assert np.array_equal(nb[:, direct.shape[1]:], neighbourhood_features(d.cloud, FeatureSpec(neighbourhood=True),
                                                                          None, normalize(h)))


def test_missing_fields_give_clear_errors():
    d = planted_noise(200, seed=0)
    with pytest.raises(InputError, match="run lt-occupancy first"):
        point_features(d.cloud.drop_fields("v_norm"), FeatureSpec())
    with pytest.raises(InputError, match="run lt-transfer first"):
        point_features(d.cloud.drop_fields("hist_road"), FeatureSpec(v_norm=False))


# -- entropy -----------------------------------------------------------------------------------

def test_entropy_filter_keeps_single_peak_histograms(planted):
    d, tr, te = planted
    hist = d.cloud.histogram()
    clean, keep, action = EntropyFilter().decide(hist)
    assert np.array_equal(keep, entropy(hist) == 0)
    assert np.array_equal(action == ACTION_REMOVE, ~keep) and (clean[~keep] == 255).all()


def test_entropy_per_class_picks_the_classes_it_helps(planted):
    d, tr, te = planted
    hist = d.cloud.histogram()[tr]
    f = EntropyFilter(per_class=True).fit(hist, d.truth[tr])
    high = entropy(hist) > 0
    before = iou_from_confusion(count_labels(d.truth[tr], d.label[tr]).confusion)
    after = iou_from_confusion(count_labels(d.truth[tr], d.label[tr], keep=~high).confusion)
    from toolkit.evaluation import class_ids
    expect = [int(c) for c in class_ids(None) if np.nan_to_num(after[c]) > np.nan_to_num(before[c])]
    assert 0 < len(expect) < 14
    assert sorted(int(c) for c in f.filtered_classes_) == sorted(expect)
    # filtering only those classes is at least as good on the training split as filtering all
    _, keep, _ = f.decide(hist)
    assert _miou(d.truth[tr], d.label[tr], keep).mean_iou >= _miou(d.truth[tr], d.label[tr], ~high).mean_iou


# -- learned cleaners ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fitted(planted):
    d, tr, te = planted
    rem = NoiseRemover(n_iter=0, params=FAST, random_state=0).fit(d.X[tr], d.label[tr], d.truth[tr])
    flip = LabelFlipper(n_iter=0, params=FAST, random_state=0).fit(d.X[tr], d.truth[tr])
    return rem, flip


def test_learned_cleaners_beat_original_and_entropy(planted, fitted):
    d, tr, te = planted
    rem, flip = fitted
    truth, label, hist = d.truth[te], d.label[te], d.cloud.histogram()[te]
    original = _miou(truth, label).mean_iou
    _, ekeep, _ = EntropyFilter().decide(hist)
    ent = _miou(truth, label, ekeep).mean_iou
    clean, keep, action = rem.decide(d.X[te], label)
    removed = _miou(truth, clean, keep).mean_iou
    assert set(np.unique(action)) <= {ACTION_KEEP, ACTION_REMOVE}
    fclean, fkeep, faction = flip.decide(d.X[te], label)
    flipped = _miou(truth, fclean, fkeep).mean_iou
    assert fkeep.all() and np.array_equal(faction == ACTION_FLIP, fclean != label)
    rof = RemoveOrFlip.from_models(rem, flip)
    rclean, rkeep, raction = rof.decide(d.X[te], label)
    both = _miou(truth, rclean, rkeep).mean_iou
    assert removed > max(original, ent) + 0.1
    assert flipped > max(original, ent) + 0.1
    assert both > max(original, ent) + 0.1
    assert set(np.unique(raction)) == {ACTION_KEEP, ACTION_FLIP, ACTION_REMOVE}
    # the removed points are mostly the planted wrong labels
    wrong = label != truth
    assert wrong[~keep].mean() > 0.7 and (~keep)[wrong].mean() > 0.6


def test_v_norm_helps_with_moving_objects(planted, fitted):
    d, tr, te = planted
    _, flip = fitted
    spec = FeatureSpec(v_norm=False)
    Xh = point_features(d.cloud, spec)
    flip_h = LabelFlipper(n_iter=0, params=FAST, random_state=0).fit(Xh[tr], d.truth[tr])
    with_v = _miou(d.truth[te], flip.decide(d.X[te], d.label[te])[0])
    without = _miou(d.truth[te], flip_h.decide(Xh[te], d.label[te])[0])
    assert np.mean([with_v.iou[c] for c in DYNAMIC]) > np.mean([without.iou[c] for c in DYNAMIC]) + 0.05


def test_random_search_is_repeatable_and_tunes_on_roc_auc(planted):
    d, tr, _ = planted
    sub = tr[:2500]
    a = NoiseRemover(n_iter=2, random_state=7).fit(d.X[sub], d.label[sub], d.truth[sub])
    b = NoiseRemover(n_iter=2, random_state=7).fit(d.X[sub], d.label[sub], d.truth[sub])
    assert a.best_params_ == b.best_params_ and a.cv_score_ == b.cv_score_
    assert np.array_equal(a.label_quality(d.X[:500]), b.label_quality(d.X[:500]))
    assert 0.5 < a.cv_score_ <= 1.0
    assert a.best_params_["max_depth"] <= 8  # the compiled kernel's fast path stays available


def test_training_errors(planted):
    d, tr, _ = planted
    with pytest.raises(InputError, match="labels for"):
        NoiseRemover(n_iter=0).fit(d.X[:100], d.label[:50], d.truth[:100])
    with pytest.raises(InputError, match="nothing to learn"):
        NoiseRemover(n_iter=0).fit(d.X[:100], d.truth[:100], d.truth[:100])


# -- confident learning ----------------------------------------------------------------------

def test_confident_rule_equals_cleanlab(rng):
    import cleanlab.filter
    n, k = 4000, 5
    y = rng.integers(0, k, n)
    logits = rng.normal(0, 1, (n, k))
    logits[np.arange(n), y] += 2
    noisy = np.where(rng.random(n) < 0.15, rng.integers(0, k, n), y)
    p = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    t = np.array([p[noisy == c, c].mean() for c in range(k)])
    mine, _ = confident_issues(noisy, p, t)
    assert np.array_equal(mine, cleanlab.filter.find_label_issues(noisy, p, filter_by="confident_learning"))


def test_confident_cleaner_finds_isolated_wrong_labels(rng):
    # spatially coherent objects; 10 % of points carry a random wrong single-peak histogram
    d = planted_noise(6000, seed=11)
    hist = np.zeros((len(d.truth), 20), np.uint16)
    hist[np.arange(len(d.truth)), d.truth] = 4
    wrong = rng.random(len(d.truth)) < 0.1
    other = (d.truth.astype(int) + rng.integers(1, 18, len(d.truth))) % 19
    hist[wrong] = 0
    hist[np.flatnonzero(wrong), other[wrong]] = 4
    cloud = d.cloud.with_histogram(hist)
    spec = FeatureSpec(histogram=False, neighbourhood=True, exclude_self=True)
    X = point_features(cloud, spec)
    label = hist[:, :19].argmax(1).astype(np.uint8)
    cl = ConfidentCleaner(params={"n_estimators": 40}, random_state=0).fit(X, label)
    assert (cl.issues_ & wrong).sum() / wrong.sum() > 0.5          # recall
    assert wrong[cl.issues_].mean() > 0.5                             # precision
    clean, keep, action = cl.decide(X, label)
    assert wrong[~keep].mean() > 0.5
    assert _miou(d.truth, clean, keep).mean_iou > _miou(d.truth, label).mean_iou


# -- models on disk and lt-clean -------------------------------------------------------------

def test_model_roundtrip_and_unknown_classes(tmp_path, planted, fitted):
    d, tr, te = planted
    rem, flip = fitted
    model = CleaningModel("remove-or-flip", d.spec, RemoveOrFlip.from_models(rem, flip),
                          tuple(int(c) for c in np.unique(d.label[tr]) if c != 255),
                          tuple(int(c) for c in flip.classes_), scores={"x": 1.0})
    path = model.save(tmp_path / "m")
    side = json.loads(path.read_text())
    assert side["features"] == list(d.spec.names()) and side["boosters"] == {"remove": "m.remove.txt", "flip": "m.flip.txt"}
    assert (tmp_path / "m.flip.txt").read_text().startswith("tree")
    back = load_model(path)
    hist = d.cloud.histogram()[te]
    a, b = model.decide(hist, d.X[te]), back.decide(hist, d.X[te])
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    with pytest.raises(InputError, match="output exists"):
        model.save(tmp_path / "m")
    # points without any class vote are left as they are
    blank = hist.copy()
    blank[:10] = 0
    clean, keep, action = back.decide(blank, d.X[te])
    assert (clean[:10] == 255).all() and keep[:10].all() and (action[:10] == ACTION_KEEP).all()
    # a class the model never saw
    narrow = CleaningModel("remove", d.spec, rem, (0, 1, 2), ())
    with pytest.raises(InputError, match="unknown to the model"):
        narrow.decide(hist, d.X[te])
    clean, keep, action = narrow.decide(hist, d.X[te], unknown="remove")
    assert not keep[~np.isin(d.label[te], [0, 1, 2, 255])].any()
    # a sidecar whose booster is gone, or whose features do not match
    (tmp_path / "m.flip.txt").unlink()
    with pytest.raises(InputError, match="not found"):
        load_model(path)
    side["features"] = side["features"][:-1]
    (tmp_path / "bad.json").write_text(json.dumps(side))
    with pytest.raises(InputError, match="feature list"):
        load_model(tmp_path / "bad.json")


def _write_planted(root, n=4000, seeds=(0, 1)):
    for s in seeds:
        write_points(root / "c0" / f"s{s}.las", planted_noise(n, seed=s).cloud, overwrite=True)


def test_lt_clean_train_apply_evaluate(tmp_path, capsys):
    from tools.clean import run as clean
    from tools.evaluate import run as evaluate
    _write_planted(tmp_path / "in")
    assert clean(["train", "--in", str(tmp_path / "in"), "--method", "remove", "--n-iter", "0",
                  "--model", str(tmp_path / "m" / "flip"), "-q"]) == 0
    out = capsys.readouterr().out
    assert "train: mean IoU" in out and "test: mean IoU" in out
    side = json.loads((tmp_path / "m" / "flip.json").read_text())
    assert side["scores"]["test"]["mean_iou"] > side["scores"]["test"]["original_mean_iou"]
    assert clean(["apply", "--model", str(tmp_path / "m" / "flip.json"), "--in", str(tmp_path / "in"),
                  "--out", str(tmp_path / "clean"), "-q"]) == 0
    cleaned = LasSource(tmp_path / "clean" / "c0" / "s1.las").read()
    assert {"clean_label", "keep", "clean_action"} <= set(cleaned.field_names)
    assert len(cleaned) == 4000 and np.array_equal(cleaned["keep"] == 0, cleaned["clean_action"] == ACTION_REMOVE)
    assert 0 < (cleaned["keep"] == 0).mean() < 0.6
    assert evaluate(["--in", str(tmp_path / "clean"), "--out", str(tmp_path / "ev"), "-q", "--no-figures"]) == 0
    rep = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert rep["cleaned"]["mean_iou"] > rep["original"]["mean_iou"] + 0.1
    # bad input: strips without v_norm for a model that uses it; no ground truth for training
    nov = tmp_path / "nov" / "c0" / "s.las"
    write_points(nov, planted_noise(500, seed=4).cloud.drop_fields("v_norm"))
    assert clean(["apply", "--model", str(tmp_path / "m" / "flip.json"), "--in", str(nov.parent.parent),
                  "--out", str(tmp_path / "c2"), "-q"]) == 2
    assert "run lt-occupancy first" in capsys.readouterr().err
    nogt = tmp_path / "nogt" / "c0" / "s.las"
    write_points(nogt, planted_noise(500, seed=4).cloud.drop_fields("gt_label"))
    assert clean(["train", "--in", str(nogt.parent.parent), "--model", str(tmp_path / "m" / "x"), "-q"]) == 2
    assert "no gt_label" in capsys.readouterr().err


def test_apply_strip_entropy_model_and_missing_histogram(tmp_path):
    d = planted_noise(1000, seed=2)
    model = CleaningModel("entropy", FeatureSpec(), EntropyFilter().fit(d.cloud.histogram(), d.truth),
                          tuple(range(19)))
    path = model.save(tmp_path / "ent")
    write_points(tmp_path / "s.las", d.cloud)
    r = apply_strip((str(tmp_path / "s.las"), str(tmp_path / "o.las")), str(path))
    assert r["removed"] == int((entropy(d.cloud.histogram()) > 0).sum())
    write_points(tmp_path / "nh.las", d.cloud.drop_fields(*CITYSCAPES.field_names))
    with pytest.raises(InputError, match="run lt-transfer first"):
        apply_strip((str(tmp_path / "nh.las"), str(tmp_path / "o2.las")), str(path))


@pytest.mark.slow
def test_lt_clean_table(tmp_path, capsys):
    from tools.clean import run as clean
    _write_planted(tmp_path / "in", n=5000)
    # 5,000 planted points leave every class under the default 2,000 test points of --min-support
    # (no class scored, Avg. IoU undefined): score them all here.
    assert clean(["table", "--in", str(tmp_path / "in"), "--out", str(tmp_path / "t"), "--n-iter", "1",
                  "--max-points", "8000", "--min-support", "0", "-q"]) == 0
    res = json.loads((tmp_path / "t" / "table1.json").read_text())
    cols = res["columns"]
    for learned in ("Removed", "Flipped", "Remove-or-flip"):
        assert cols[learned]["mean_iou"] > max(cols["Original"]["mean_iou"], cols["Entropy"]["mean_iou"])
    assert "| **Avg. IoU** |" in (tmp_path / "t" / "table1.md").read_text()
    # Per-class support: the test split's ground-truth points of each class, beside the IoUs.
    support = res["support"]
    assert list(support) == res["classes"] and 0 < sum(support.values()) <= res["test_points"]
    assert "| IoU % | test points |" in (tmp_path / "t" / "table1.md").read_text()
    assert (tmp_path / "t" / "models" / "flipped.json").is_file()
    for geo in ("Removed +nb +geo", "Flipped tuned +nb +geo", "Remove-or-flip tuned +nb +geo", "GT-free +geo"):
        assert geo in cols
    assert (tmp_path / "t" / "models" / "flipped_nb_geo.json").is_file()


# -- tuned decision rules (issue 7: beat per-class entropy) ------------------------------------

def test_derived_features_equal_a_full_sort(rng):
    from toolkit.features import DERIVED_NAMES, derived_features
    hist = rng.integers(0, 4, (500, 20)).astype(np.uint16)
    hist[rng.random((500, 20)) < 0.8] = 0
    hist[:5] = 0
    hist[5:10] = 0
    hist[5:10, 3] = 2                      # a single voted class: no runner-up
    hn = normalize(hist)
    out = derived_features(hn)
    srt = np.sort(hn, axis=1)[:, ::-1]
    assert np.allclose(out[:, 0], srt[:, 0]) and np.allclose(out[:, 1], srt[:, 0] - srt[:, 1])
    has_second = srt[:, 1] > 0
    # the runner-up's share equals the second largest share (ties may pick either bin)
    assert np.allclose(hn[np.arange(500)[has_second], out[has_second, 2].astype(int)], srt[has_second, 1])
    assert (out[~has_second, 2] == -1).all() and (out[5:10, 0] == 1).all()
    spec = FeatureSpec(v_norm=False, derived=True)
    X = point_features(planted_noise(300, seed=1).cloud, spec)
    assert X.shape[1] == len(spec.names()) and set(DERIVED_NAMES) <= set(spec.names())
    assert len(FeatureSpec(v_norm=False).names()) == 22        # the paper's features unchanged


def test_mean_iou_of_equals_scikit_learn_jaccard(rng):
    from sklearn.metrics import jaccard_score
    from toolkit.cleaning.learned import _confusion19, mean_iou_of
    truth = rng.integers(0, 19, 4000)
    pred = np.where(rng.random(4000) < 0.6, truth, rng.integers(0, 19, 4000))
    ids = [0, 1, 2, 5, 8, 13]
    theirs = jaccard_score(truth, pred, labels=ids, average=None, zero_division=0)
    assert mean_iou_of(_confusion19(truth, pred), ids) == pytest.approx(theirs.mean(), abs=1e-12)
    # a class whose every point was removed scores 0 when it had ground truth
    keep = truth != 5
    cm = _confusion19(truth, np.where(pred == 5, 0, pred), keep)
    assert mean_iou_of(cm, ids, present=ids) < mean_iou_of(cm, ids)


def test_tuned_thresholds_never_worse_than_the_fixed_rule_on_the_data_they_see(rng):
    from toolkit.cleaning.learned import THRESHOLD_GRID, _confusion19, mean_iou_of, tune_thresholds
    truth = rng.integers(0, 6, 5000)
    label = np.where(rng.random(5000) < 0.7, truth, rng.integers(0, 6, 5000))
    # a probability that knows something, more for some classes than others
    p = np.clip((label == truth) * 0.5 + rng.random(5000) * np.where(label < 3, 0.6, 1.0), 0, 1)
    ids = list(range(6))
    present = np.unique(truth)
    thr = tune_thresholds(p, label, truth, ids)
    tuned = mean_iou_of(_confusion19(truth, label, p >= thr[label]), ids, present)
    for t in (0.5, *THRESHOLD_GRID):
        assert tuned >= mean_iou_of(_confusion19(truth, label, p >= t), ids, present) - 1e-12
    assert len(np.unique(thr[:6])) > 1                          # per class, not one global value


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_rule_searches_choose_what_the_plain_loops_choose(seed):
    from toolkit.cleaning.learned import lightgbm_setting, tune_bias, tune_thresholds

    def both(func, *args):          # the earlier setting runs the plain loops of before issue 20
        with lightgbm_setting(True):
            fast = func(*args)
        with lightgbm_setting(False):
            return fast, func(*args)
    rng = np.random.default_rng(seed)
    n = 3000
    truth = rng.integers(0, 8, n)
    label = np.where(rng.random(n) < 0.7, truth, rng.integers(0, 9, n))
    label[:20] = 255                                              # points without a label
    # probabilities on a coarse grid, so ties with the thresholds and between classes occur
    p = np.round(np.clip((label == truth) * 0.5 + rng.random(n) * np.where(label < 3, 0.6, 1.0), 0, 1) * 20) / 20
    ids = [0, 1, 2, 3, 5, 7]
    thr, loop = both(tune_thresholds, p, label, truth, ids)
    assert np.array_equal(thr, loop)
    assert len(np.unique(thr[:8])) > 1
    classes = np.array([0, 1, 2, 3, 5, 6, 7])
    t = np.where(np.isin(truth, classes), truth, 0)
    raw = rng.random((n, len(classes))) + 2.0 * (classes[None, :] == t[:, None]) * (rng.random(n) < 0.6)[:, None]
    proba = np.round(raw / raw.sum(1, keepdims=True), 2)          # rounded: ties between classes
    bias, loop = both(tune_bias, proba, classes, t, ids)
    assert np.array_equal(bias, loop)
    assert np.any(bias != 0)


@pytest.fixture(scope="module")
def tuned(planted):
    d, tr, te = planted
    tuned_rem = NoiseRemover(n_iter=0, params=FAST, random_state=0, tune="per_class").fit(d.X[tr], d.label[tr], d.truth[tr])
    tuned_flip = LabelFlipper(n_iter=0, params=FAST, random_state=0, tune=True, class_balance=0.5).fit(d.X[tr], d.truth[tr])
    rof = RemoveOrFlip.from_models(tuned_rem, tuned_flip)
    rof.tune = True
    rof.tune_from_oof(d.label[tr], d.truth[tr])
    return tuned_rem, tuned_flip, rof


def test_tuned_cleaners_beat_the_paper_rules_on_the_test_split(planted, fitted, tuned):
    d, tr, te = planted
    rem, flip = fitted
    truth, label = d.truth[te], d.label[te]
    tuned_rem, tuned_flip, rof = tuned
    assert tuned_rem.oof_.shape == (len(tr),) and tuned_rem.thresholds_.shape == (19,)
    paper = _miou(truth, *rem.decide(d.X[te], label)[:2]).mean_iou
    ours = _miou(truth, *tuned_rem.decide(d.X[te], label)[:2]).mean_iou
    assert ours > paper
    assert tuned_flip.bias_.shape == (len(tuned_flip.classes_),)
    clean, keep, action = rof.decide(d.X[te], label)
    assert set(np.unique(action)) == {ACTION_KEEP, ACTION_FLIP, ACTION_REMOVE}
    assert np.array_equal(action == ACTION_REMOVE, ~keep) and (clean[~keep] == 255).all()
    assert _miou(truth, clean, keep).mean_iou > max(paper, _miou(truth, *flip.decide(d.X[te], label)[:2]).mean_iou)
    # without out-of-fold probabilities there is nothing to tune on
    with pytest.raises(InputError, match="out-of-fold"):
        RemoveOrFlip.from_models(rem, flip).tune_from_oof(d.label[tr], d.truth[tr])


def test_tuned_models_roundtrip_with_their_rules(tmp_path, planted, tuned):
    d, tr, te = planted
    tuned_rem, tuned_flip, rof = tuned
    hist = d.cloud.histogram()[te]
    classes = tuple(int(c) for c in np.unique(d.label[tr]) if c != 255)
    for method, est, out in (("remove", tuned_rem, ()), ("flip", tuned_flip, tuple(int(c) for c in tuned_flip.classes_)),
                             ("remove-or-flip", rof, tuple(int(c) for c in tuned_flip.classes_))):
        model = CleaningModel(method, d.spec, est, classes, out)
        path = model.save(tmp_path / method)
        side = json.loads(path.read_text())["decision"]
        assert ("thresholds" in side) == (method != "flip") and ("bias" in side) == (method != "remove")
        back = load_model(path)
        a, b = model.decide(hist, d.X[te]), back.decide(hist, d.X[te])
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    side = json.loads((tmp_path / "flip.json").read_text())
    side["decision"]["bias"] = side["decision"]["bias"][:-1]
    (tmp_path / "bad.json").write_text(json.dumps(side))
    with pytest.raises(InputError, match="class offsets"):
        load_model(tmp_path / "bad.json")


# -- cleaners as scikit-learn estimators (issue 17) -------------------------------------------

def _estimators():
    from toolkit.cleaning.gtfree import ContextRelabeller, VoteSmoother
    small = {"n_estimators": 20, "num_leaves": 15, "max_depth": 5}
    return {
        "entropy": EntropyFilter(threshold=0.2, per_class=True, classes=("road", "car", "building")),
        "remove": NoiseRemover(n_iter=0, params=FAST, random_state=3),
        "flip": LabelFlipper(n_iter=0, params=FAST, random_state=3),
        "remove-or-flip": RemoveOrFlip(n_iter=0, random_state=3),
        "confident": ConfidentCleaner(params=small, action="flip", random_state=3),
        "smooth": VoteSmoother(self_weight=0.7),
        "relabel": ContextRelabeller(rounds=2, params=small, random_state=3),
    }


def _fit(name, est, d, rows):
    X, label, truth, hist = d.X[rows], d.label[rows], d.truth[rows], d.cloud.histogram()[rows]
    if name == "entropy":
        return est.fit(hist, truth)
    if name in ("remove", "remove-or-flip"):
        return est.fit(X, label, truth)
    if name == "flip":
        return est.fit(X, truth)
    if name == "relabel":
        return est.fit(X, label, hist=hist)
    return est.fit(X, label)


@pytest.mark.parametrize("name", list(_estimators()))
def test_cleaners_clone_and_decide_the_same(planted, name):
    """sklearn.base.clone / get_params / set_params work on every cleaner, a clone fitted on the
    same rows decides every point the same, and label_quality has one polarity (high = right)."""
    from sklearn.base import BaseEstimator, clone
    d, tr, te = planted
    tr = tr[:3000]
    est = _estimators()[name]
    params = est.get_params()
    twin = clone(est)
    assert isinstance(est, BaseEstimator) and twin is not est and twin.get_params() == params
    assert not any(k.endswith("_") for k in vars(twin))           # nothing fitted travels with a clone
    _fit(name, est, d, tr)
    assert est.get_params() == params                             # fit leaves the parameters as given
    _fit(name, clone(twin), d, tr)                                # a clone of a clone is fine too
    _fit(name, twin, d, tr)
    hist, label = d.cloud.histogram()[te], d.label[te]
    X = hist if name == "entropy" else d.X[te]
    for a, b in zip(est.decide(X, label, hist=hist), twin.decide(X, label, hist=hist)):
        assert np.array_equal(a, b)
    # label left out: the majority label of the histograms
    for a, b in zip(est.decide(X, label, hist=hist), est.decide(X, hist=hist)):
        assert np.array_equal(a, b)
    q = est.label_quality(X, label, hist=hist)
    assert q.shape == (len(te),) and np.all((q >= 0) & (q <= 1))
    right = label == d.truth[te]
    if name != "relabel":   # its context model sees the own votes here (no neighbourhood): see test_gtfree
        assert q[right].mean() > q[~right].mean()                 # high = the label is likely right
    key = sorted(params)[0]
    changed = clone(est).set_params(**{key: params[key]})
    assert changed.get_params() == params and not hasattr(changed, "n_features_in_")


def test_cleaning_model_decides_through_the_one_signature(planted, fitted):
    """CleaningModel.decide calls every cleaner as decide(X, label, hist=hist): a learned model gives
    what its estimator gives directly."""
    d, tr, te = planted
    rof = RemoveOrFlip.from_models(*fitted)
    model = CleaningModel("remove-or-flip", d.spec, rof, tuple(range(19)))
    hist = d.cloud.histogram()[te]
    voted = d.label[te] != 255
    assert voted.any()
    for a, b in zip(model.decide(hist, d.X[te], unknown="keep"), rof.decide(d.X[te], hist=hist)):
        assert np.array_equal(a[voted], b[voted])


def test_stage_calls_take_one_options_object_and_the_creation_date(tmp_path):
    """toolkit.cleaning.train / apply as a notebook calls them: options objects (also from a mapping, as
    the pipeline builds them), no silent overwrite, and the LAS header date passed explicitly."""
    import datetime
    import os

    from toolkit import cleaning
    from toolkit.errors import OutputExistsError
    from toolkit.options import options_from_mapping
    _write_planted(tmp_path / "in", n=2000)
    env = os.environ.get("SOURCE_DATE_EPOCH")
    opts = options_from_mapping(cleaning.TrainOptions, {"n_iter": 0, "protocol": "random", "max_points": 3000}, "t")
    report = cleaning.train([tmp_path / "in"], tmp_path / "m" / "rem", opts)
    assert report.model == str(tmp_path / "m" / "rem.json") and set(report.splits) == {"train", "test"}
    assert report.lines()[-1] == f"model: {report.model}" and "(random split)" in report.lines()[0]
    with pytest.raises(OutputExistsError):
        cleaning.train([tmp_path / "in"], tmp_path / "m" / "rem", opts)
    day = datetime.date(2021, 3, 4)
    applied = cleaning.apply([tmp_path / "in"], tmp_path / "m" / "rem", tmp_path / "out",
                             cleaning.ApplyOptions(unknown="keep"), creation_date=day)
    assert applied.strips == 2 and applied.points == 4000
    assert applied.unchanged + applied.flipped + applied.removed == applied.points and applied.removed > 0
    for s in (0, 1):
        assert LasSource(tmp_path / "out" / "c0" / f"s{s}.las").header.creation_date == day
    assert os.environ.get("SOURCE_DATE_EPOCH") == env           # nothing process-wide was set


def test_lightgbm_setting_switches_and_restores():
    import toolkit.cleaning.learned as learned
    before = learned.FAST
    with learned.lightgbm_setting(not before):
        assert learned.FAST is (not before)
        assert ("max_bin" in learned._fast({})) is (not before)
    assert learned.FAST is before
    with pytest.raises(RuntimeError), learned.lightgbm_setting(False):
        raise RuntimeError("restored after an error too")
    assert learned.FAST is before
