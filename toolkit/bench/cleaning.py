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


def bench_remove_or_flip(n: int, models: dict, campaigns: int = 3) -> dict:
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
    spec = models["train"].spec
    rof.decide(models["train"].X[:2000], models["train"].label[:2000])   # compiled kernels loaded
    c0 = time.process_time()
    X = point_features(cloud, spec)
    c1 = time.process_time()
    clean, keep, action = rof.decide(X, d.label)
    c2 = time.process_time()
    trees = {"remove": rof.remover_.forest_.num_trees, "flip": rof.flipper_.forest_.num_trees}
    return {"points": n, "points_per_s": n / (c2 - c0), "features_points_per_s": n / (c1 - c0),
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
                          "remove_or_flip": rof})
