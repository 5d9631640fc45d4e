"""Benchmark case of the compiled tree inference (``toolkit.cleaning.inference``) against LightGBM's
predict, and of the pipeline's remove-or-flip cleaning per chunk with its features."""

from __future__ import annotations

import time

import numpy as np

from ..arrays import unique_rows
from ..cleaning.inference import _MISSING_ZERO, CompiledForest
from .harness import Measurement


def benchmark(booster, X: np.ndarray, repeats: int = 3, threads: int = 1, rows: str = "given rows") -> dict:
    """Points/s of :class:`CompiledForest` vs ``Booster.predict`` on the same rows (medians).

    Ours runs on one core (serial kernels), both with the distinct-row pass (``compiled_points_per_s``,
    the rate ``lt-clean apply`` gets) and without (``compiled_direct_points_per_s``, the rate on
    rows that are all distinct; ``compiled_scalar_direct_points_per_s``: the same with the scalar
    complete-tree kernel, the vector kernel's predecessor); LightGBM runs with ``threads`` threads.
    With one thread the rates are per CPU-second of this process. ``rows`` labels where the
    rows come from. The result says whether the predictions agree (max absolute difference,
    identical argmax / 0.5-threshold decisions). ``lt-bench`` calls this via :func:`bench_inference`.
    """
    forest = CompiledForest.from_booster(booster)
    X = np.ascontiguousarray(X, dtype=np.float32)
    forest.predict(X[:64])  # compile / load from cache
    forest.predict(X[:64], dedup=False)
    scalar_ok = forest.depth > 0 and not np.isnan(X).any() and not (forest.missing == _MISSING_ZERO).any()
    if scalar_ok:
        forest.raw_score(X[:64], kernel="complete_scalar", dedup=False)
    ours, direct, scalar, theirs = [], [], [], []
    # CPU time of this process: the kernels are single-threaded, and a shared machine's load
    # does not stretch CPU time the way it stretches wall time (LightGBM gets 1 thread here too
    # when threads == 1).
    clock = time.process_time if threads == 1 else time.perf_counter
    for _ in range(repeats):
        t0 = clock()
        p_ours = forest.predict(X)
        ours.append(clock() - t0)
        t0 = clock()
        p_direct = forest.predict(X, dedup=False)
        direct.append(clock() - t0)
        if scalar_ok:
            t0 = clock()
            forest.raw_score(X, kernel="complete_scalar", dedup=False)
            scalar.append(clock() - t0)
        t0 = clock()
        p_lgb = booster.predict(X, num_threads=threads)
        theirs.append(clock() - t0)
    diff = float(np.max(np.abs(p_ours - p_lgb))) if len(X) else 0.0
    if p_ours.ndim == 2:
        same = bool((p_ours.argmax(1) == p_lgb.argmax(1)).all())
    else:
        same = bool(((p_ours >= 0.5) == (p_lgb >= 0.5)).all())
    n = len(X)
    t_ours, t_direct, t_lgb = float(np.median(ours)), float(np.median(direct)), float(np.median(theirs))

    def rate(t):
        return n / t if t else float("inf")
    return {"rows": rows, "points": n, "distinct_rows": int(len(unique_rows(X)[0])) if n else 0,
            "trees": forest.num_trees, "classes": forest.num_class, "threads": threads, "compiled_threads": 1,
            "compiled_points_per_s": rate(t_ours), "compiled_direct_points_per_s": rate(t_direct),
            "compiled_scalar_direct_points_per_s": rate(float(np.median(scalar))) if scalar else None,
            "lightgbm_points_per_s": rate(t_lgb), "speedup": t_lgb / t_ours if t_ours else float("inf"),
            "max_abs_difference": diff, "same_decisions": same and bool(np.array_equal(p_ours, p_direct))}


def realistic_rows(n: int, seed: int = 1, campaigns: int = 3) -> np.ndarray:
    """Feature rows like a transfer's: planted-noise vote histograms (integer votes, so normalised
    histograms, n_views and entropy repeat) with ``v_norm`` on the grid a ``campaigns``-campaign
    occupancy produces (k / campaigns)."""
    from ..cleaning.synthetic import planted_noise
    d = planted_noise(n, seed=seed)
    X = d.X.copy()
    col = list(d.spec.names()).index("v_norm")
    X[:, col] = np.round(X[:, col] * campaigns) / campaigns
    return X


_MODELS: dict = {}


def _bench_models():
    """The benchmark's models, trained once per process: the search space's largest binary model
    (150 trees, 63 leaves, depth 8) and the flip model the pipeline fits without a search
    (``DEFAULT_MULTICLASS_PARAMS``: 100 rounds x one tree per class, depth 6)."""
    if not _MODELS:
        import lightgbm as lgb

        from ..cleaning.learned import LabelFlipper, NoiseRemover, RemoveOrFlip
        from ..cleaning.synthetic import planted_noise

        train = planted_noise(40_000, seed=0)
        d = (train.label == train.truth).astype(int)
        binary = lgb.train({"objective": "binary", "num_leaves": 63, "max_depth": 8, "learning_rate": 0.1,
                            "verbose": -1, "num_threads": 1, "seed": 0}, lgb.Dataset(train.X, d), 150)
        flip = LabelFlipper(n_iter=0, random_state=0).fit(train.X, train.truth)
        _MODELS.update(train=train, binary=binary,
                       remove_or_flip=RemoveOrFlip.from_models(NoiseRemover.from_booster(binary), flip))
    return _MODELS


def pipeline_spec():
    """The features lt-pipeline's applied remove-or-flip model uses by default: the histogram,
    v_norm, the neighbourhood aggregates and the local shape (``[clean]`` neighbourhood and
    geometry on)."""
    from ..features import FeatureSpec
    from ..pipeline.config import DEFAULTS
    c = DEFAULTS["clean"]
    return FeatureSpec(neighbourhood=bool(c["neighbourhood"]), geometry=bool(c["geometry"] and c["neighbourhood"]))


def _pipeline_models():
    """Remove-or-flip on :func:`pipeline_spec`'s features (n_iter 0, as the pipeline trains without a
    search: LightGBM's defaults with the cheaper setting), trained once per process."""
    if "pipeline" not in _MODELS:
        from ..cleaning.learned import LabelFlipper, NoiseRemover, RemoveOrFlip
        from ..cleaning.synthetic import planted_noise
        from ..features import point_features
        spec = pipeline_spec()
        train = planted_noise(40_000, seed=0)
        X = point_features(train.cloud, spec)
        rem = NoiseRemover(n_iter=0, random_state=0).fit(X, train.label, train.truth)
        flip = LabelFlipper(n_iter=0, random_state=0).fit(X, train.truth)
        _MODELS["pipeline"] = {"spec": spec, "train": train, "X": X,
                               "remove_or_flip": RemoveOrFlip.from_models(rem, flip)}
    return _MODELS["pipeline"]


def bench_remove_or_flip(n: int, models: dict, campaigns: int = 3, spec=None) -> dict:
    """Points/s per core of what ``lt-clean apply`` does per chunk with the pipeline's method,
    remove-or-flip: features from the point record (``point_features``) and both models' decisions
    (one distinct-row pass for both), on transfer-like points (planted-noise vote histograms,
    ``v_norm`` on a ``campaigns``-campaign grid). CPU time of this process (serial kernels)."""
    from ..features import point_features
    from ..cleaning.synthetic import planted_noise

    d = planted_noise(n, seed=3)
    v = d.cloud["v_norm"]
    cloud = d.cloud.with_fields(v_norm=(np.round(v * campaigns) / campaigns).astype(v.dtype))
    rof = models["remove_or_flip"]
    spec = spec or models["train"].spec
    train_X = models.get("X", models["train"].X)
    rof.decide(train_X[:2000], models["train"].label[:2000])   # compiled kernels loaded
    point_features(cloud[:2000], spec)
    c0 = time.process_time()
    X = point_features(cloud, spec)
    c1 = time.process_time()
    clean, keep, action = rof.decide(X, d.label)
    c2 = time.process_time()
    trees = {"remove": rof.remover_.forest_.num_trees, "flip": rof.flipper_.forest_.num_trees}
    return {"points": n, "features": list(spec.names()), "points_per_s": n / (c2 - c0),
            "features_points_per_s": n / (c1 - c0),
            "decisions_points_per_s": n / (c2 - c1), "distinct_rows": int(len(unique_rows(X)[0])),
            "trees": trees, "flip_classes": int(rof.flipper_.forest_.num_class),
            "kept_share": float(np.mean(keep))}


def bench_inference(scale: float = 1.0) -> Measurement:
    """lt-bench case: points/s per core of the compiled forest vs ``Booster.predict`` (one thread each),
    on transfer-like rows (the headline: what ``lt-clean apply`` sees) and on all-distinct rows
    (``extra.unique_rows``; ``extra.slowest_points_per_s`` is the smaller of the two, which the goal
    is checked on); ``extra.remove_or_flip``: the pipeline's method per chunk, features included
    (what the campaign projection uses)."""
    models = _bench_models()
    train, booster = models["train"], models["binary"]
    n = max(20_000, int(1_000_000 * scale))
    real = benchmark(booster, realistic_rows(n), repeats=1, threads=1,
                     rows="planted-noise vote histograms, v_norm on a 3-campaign grid")
    rng = np.random.default_rng(2)
    unique = benchmark(booster, rng.random((max(20_000, n // 5), train.X.shape[1])).astype(np.float32),
                       repeats=1, threads=1, rows="uniform random rows, all distinct")
    rof = bench_remove_or_flip(n, models)
    pipe = _pipeline_models()
    rof_pipe = bench_remove_or_flip(n, pipe, spec=pipe["spec"])
    return Measurement("cleaning_inference", "points/s", real["compiled_points_per_s"], real["lightgbm_points_per_s"],
                       "LightGBM Booster.predict (1 thread)", goal=">= 1 M points/s per core (all-distinct rows too)",
                       extra={k: real[k] for k in ("rows", "points", "distinct_rows", "trees", "threads",
                                                   "compiled_direct_points_per_s", "max_abs_difference",
                                                   "same_decisions")}
                       | {"features": int(train.X.shape[1]),
                          "slowest_points_per_s": min(real["compiled_points_per_s"], unique["compiled_points_per_s"]),
                          "unique_rows": {k: unique[k] for k in ("rows", "points", "compiled_points_per_s",
                                                                 "compiled_scalar_direct_points_per_s",
                                                                 "lightgbm_points_per_s", "max_abs_difference",
                                                                 "same_decisions")},
                          "remove_or_flip": rof, "remove_or_flip_pipeline": rof_pipe})


def _table1_sample(n: int, seed: int = 5):
    """A Table 1 sample from planted noise: the demo's feature sets (histogram + v_norm, with the
    neighbourhood, with local shape; each also with the tuned variants' derived columns), test
    tiles of 25 m along the street (every 5th) and tile groups for the cross-validation."""
    from ..cleaning.synthetic import planted_noise
    from ..cleaning.table1 import _specs
    from ..cleaning.training import Sample, features_for_specs
    d = planted_noise(n, seed=seed)
    specs = _specs(True, 0.5)
    keys = ["hv", "hvd", "hv_nb", "hvd_nb", "hv_nb_geo", "hvd_nb_geo"]
    X = features_for_specs(d.cloud, [specs[k] for k in keys])
    tile = np.floor(d.cloud.xyz[:, 0] / 25.0).astype(np.int64)
    hist = d.cloud.histogram()
    return Sample(X, hist, d.label, d.truth, d.cloud.xyz[:, :2].astype(np.float64), tile % 5 == 2, tile), keys, specs


def _table1_fits(sample, keys, specs, seed: int = 0, only: str | None = None) -> dict:
    """Every learned Table 1 column of the demo (Removed, Flipped, both tuned, both remove-or-flip
    per feature set; LightGBM defaults, n_iter = 0): test mean IoU per column."""
    from ..cleaning.learned import RemoveOrFlip
    from ..cleaning.training import fit_cleaner
    idx = {k: i for i, k in enumerate(keys)}
    out = {}
    for plain, tuned, suffix in (("hv", "hvd", ""), ("hv_nb", "hvd_nb", " +nb"), ("hv_nb_geo", "hvd_nb_geo", " +nb +geo")):
        if only is not None and suffix != only:
            continue
        fitted = {}
        for name, method, key, kw in ((f"Removed{suffix}", "remove", plain, {}), (f"Flipped{suffix}", "flip", plain, {}),
                                      (f"Removed tuned{suffix}", "remove", tuned, {"tuned": True}),
                                      (f"Flipped tuned{suffix}", "flip", tuned, {"tuned": True})):
            model, report = fit_cleaner(method, sample, specs[key], idx[key], seed=seed, n_iter=0, **kw)
            fitted[name] = model.estimator
            out[name] = report["test"]["mean_iou"]
        for t, key in (("", plain), (" tuned", tuned)):
            est = RemoveOrFlip.from_models(fitted[f"Removed{t}{suffix}"], fitted[f"Flipped{t}{suffix}"], tune=bool(t))
            _, report = fit_cleaner("remove-or-flip", sample, specs[key], idx[key], seed=seed, n_iter=0, estimator=est)
            out[f"Remove-or-flip{t}{suffix}"] = report["test"]["mean_iou"]
    return out


def bench_training(scale: float = 1.0) -> Measurement:
    """lt-bench case: CPU seconds of the demo's learned Table 1 columns (18 columns: Removed,
    Flipped, their tuned variants and both remove-or-flip, on three feature sets; n_iter = 0) with
    the cheaper LightGBM setting (``learned.FAST``) against the earlier one, same sample, same run.
    The rate is tables per CPU-hour (ratio = earlier CPU-s / cheaper CPU-s); ``extra`` holds every
    column's test mean IoU under both settings and the largest loss. Imports and compiled kernels
    are loaded by a small fit before either setting is timed."""
    from ..cleaning.learned import lightgbm_setting
    n = max(6000, int(30_000 * scale))
    sample, keys, specs = _table1_sample(n)
    # Imports and compiled kernels loaded outside the timing (else the first setting pays them).
    small = sample.take(np.flatnonzero(np.isin(sample.group, np.unique(sample.group)[:8])))
    _table1_fits(small, keys[:2], specs, only="")
    cpu, miou = {}, {}
    for fast in (False, True):
        with lightgbm_setting(fast):
            c0 = time.process_time()
            miou[fast] = _table1_fits(sample, keys, specs)
            cpu[fast] = time.process_time() - c0
    loss = max(miou[False][k] - miou[True][k] for k in miou[False])
    return Measurement("cleaning_training", "tables/CPU-h", 3600.0 / cpu[True], 3600.0 / cpu[False],
                       "the earlier setting (255 bins, 100 rounds of 31 leaves, multiclass at learning rate 0.05, "
                       "3-fold out-of-fold fits, plain-loop rule searches)",
                       goal=">= 4x the earlier setting, same columns",
                       extra={"points": n, "cpu_s_cheaper": cpu[True], "cpu_s_earlier": cpu[False],
                              "test_mean_iou_cheaper": miou[True], "test_mean_iou_earlier": miou[False],
                              "largest_mean_iou_loss": loss, "threads": 1})
