"""Scale-out helpers: LightGBM cleaners trained with lightgbm's own Dask estimators.

The in-process trainers (:mod:`toolkit.cleaning.learned`) search hyper-parameters on a bounded
sample. For ground-truth sets too large for one process, :func:`dask_fit_cleaner` keeps the
training rows where they were read — each strip's sample is computed by
:func:`toolkit.cleaning.training.collect_strip` on a worker and stays there as one partition —
and fits ``lightgbm.DaskLGBMClassifier`` over the partitions (LightGBM's data-parallel
training: each worker builds histograms of its rows, the workers exchange them). Only the
partition sizes, class lists and counts come back to the client; the result is an ordinary
:class:`~toolkit.cleaning.model_io.CleaningModel` (LightGBM text model + JSON sidecar) whose
inference runs per chunk like any other (``apply_strip``).

Distributed LightGBM is not bit-identical to a single-machine fit (bin boundaries are found
per worker), so models trained this way are compared by their scores, not their trees.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..features import FeatureSpec
from ..labels import VOID_TRAIN_ID as VOID

DEFAULT_PARAMS = {"n_estimators": 100, "num_leaves": 31, "max_depth": 8, "learning_rate": 0.1,
                  "min_child_samples": 20}


def _client_of(executor_or_client):
    client = getattr(executor_or_client, "client", executor_or_client)
    if client is None or not hasattr(client, "submit"):
        raise InputError("--scheduler", "Dask LightGBM training needs a Dask cluster",
                         "use --scheduler local (or an address) with --workers >= 1")
    return client


def _split_part(sample, index: int, seed: int, test_size: float, method: str, classes) -> dict:
    """One partition's training rows and its held-out rows' (label, truth) as plain arrays."""
    rng = np.random.default_rng([int(seed), int(index), 7])
    test = rng.random(len(sample)) < test_size
    X = sample.X[0]
    if method == "remove":
        y = (sample.label == sample.truth).astype(np.int32)
    else:
        y = np.searchsorted(np.asarray(classes, np.uint8), sample.truth).astype(np.int32)
    return {"X": np.ascontiguousarray(X[~test], np.float32), "y": y[~test],
            "X_test": np.ascontiguousarray(X[test], np.float32), "y_test": y[test],
            "label_test": sample.label[test], "truth_test": sample.truth[test]}


def _part_info(sample) -> dict:
    return {"n": len(sample), "labels": np.unique(sample.label).tolist(),
            "truth": np.unique(sample.truth).tolist() if sample.truth is not None else []}


def _take(part: dict, key: str):
    return part[key]


def _train_rows(part: dict) -> int:
    return len(part["y"])


def _targets(part: dict) -> list:
    return np.unique(part["y"]).tolist()


def _test_counts(part: dict, model_text: str, method: str, classes, threshold: float) -> dict:
    """Decisions on one partition's held-out rows; returns counts only."""
    import lightgbm as lgb

    from .inference import CompiledForest

    n = len(part["y_test"])
    if n == 0:
        return {"n": 0, "correct": 0, "kept": 0, "kept_right": 0}
    forest = CompiledForest.from_booster(lgb.Booster(model_str=model_text))
    p = forest.predict(part["X_test"])
    if method == "remove":
        keep = p >= threshold
        right = part["y_test"] == 1
        return {"n": n, "correct": int((keep == right).sum()), "kept": int(keep.sum()),
                "kept_right": int((keep & right).sum())}
    pred = np.asarray(classes, np.uint8)[np.argmax(p, axis=1)]
    return {"n": n, "correct": int((pred == part["truth_test"]).sum()), "kept": n, "kept_right": 0}


def dask_fit_cleaner(method: str, paths, spec: FeatureSpec, executor, max_points: int | None = None,
                     seed: int = 0, test_size: float = 0.15, params: dict | None = None,
                     threshold: float = 0.5, chunk_size: int = 1_000_000):
    """Fit the ``remove`` or ``flip`` cleaner with ``lightgbm.DaskLGBMClassifier`` on a cluster.

    ``paths``: strips with hist_*, gt_label (and v_norm if ``spec`` uses it). ``max_points``
    bounds the training set (None: every point with ground truth). ``params``: LightGBM
    hyper-parameters (e.g. the ``best_params_`` of an in-process search on a sample).
    Returns ``(CleaningModel, report)``; the report holds held-out accuracy (``test``) and
    what was trained where.
    """
    from lightgbm import DaskLGBMClassifier
    import dask.array as da

    from .learned import LabelFlipper, NoiseRemover
    from .model_io import CleaningModel
    from .training import check_training_fields, collect_strip
    from ..io.las import LasSource

    if method not in ("remove", "flip"):
        raise InputError("--method", f"Dask training covers 'remove' and 'flip', not {method!r}",
                         "train the combined method as its two parts, or in-process")
    client = _client_of(executor)
    paths = [str(p) for p in paths]
    for p in paths:
        check_training_fields(p, need_truth=True)
    total = sum(LasSource(p).point_count for p in paths)
    fraction = 1.0 if max_points is None else min(1.0, max_points / max(total, 1))
    samples = client.map(collect_strip, list(enumerate(paths)), specs=[spec.to_dict()], fraction=fraction,
                         seed=seed, chunk_size=chunk_size, need_truth=True, pure=False)
    infos = client.gather(client.map(_part_info, samples, pure=False))
    labels = sorted({c for i in infos for c in i["labels"]} - {VOID})
    truth_classes = sorted({c for i in infos for c in i["truth"]} - {VOID})
    if sum(i["n"] for i in infos) < 30:
        raise InputError(", ".join(paths), "fewer than 30 points with ground truth", "label more points")
    if method == "flip" and len(truth_classes) < 2:
        raise InputError("training data", "the ground truth has a single class", "label more classes")
    parts = client.map(_split_part, samples, range(len(samples)), seed=seed, test_size=test_size, method=method,
                       classes=truth_classes, pure=False)
    del samples
    sizes = client.gather(client.map(_train_rows, parts, pure=False))
    keep = [i for i, n in enumerate(sizes) if n > 0]
    width = len(spec.names())
    X = da.concatenate([da.from_delayed(client.submit(_take, parts[i], "X", pure=False), (sizes[i], width),
                                        dtype=np.float32) for i in keep])
    y = da.concatenate([da.from_delayed(client.submit(_take, parts[i], "y", pure=False), (sizes[i],),
                                        dtype=np.int32) for i in keep])
    targets = {t for ts in client.gather(client.map(_targets, parts, pure=False)) for t in ts}
    if method == "remove" and len(targets) < 2:
        raise InputError("training data", "every majority label is right (or every one wrong)",
                         "there is nothing to learn; label a more varied subset")
    chosen = dict(DEFAULT_PARAMS if params is None else params)
    est = DaskLGBMClassifier(client=client, objective="binary" if method == "remove" else "multiclass",
                             random_state=seed, verbose=-1, **chosen)
    est.fit(X, y)
    booster = est.booster_
    text = booster.model_to_string()
    if method == "remove":
        cleaner = NoiseRemover.from_booster(booster, threshold)
        out_classes: tuple = ()
    else:
        cleaner = LabelFlipper.from_booster(booster, truth_classes)
        out_classes = tuple(int(c) for c in truth_classes)
    cleaner.best_params_ = chosen
    model_text = client.scatter(text, broadcast=True)   # one copy per worker, not one per task
    counts = client.gather(client.map(_test_counts, parts, [model_text] * len(parts), method=method,
                                      classes=truth_classes, threshold=threshold, pure=False))
    n_test = sum(c["n"] for c in counts)
    test = {"points": n_test, "accuracy": sum(c["correct"] for c in counts) / n_test if n_test else float("nan")}
    if method == "remove" and n_test:
        kept = sum(c["kept"] for c in counts)
        test["kept_share"] = kept / n_test
        test["precision_of_kept"] = sum(c["kept_right"] for c in counts) / kept if kept else float("nan")
    workers = len(client.scheduler_info().get("workers", {}))
    info = {"seed": seed, "test_size": test_size, "points": int(sum(sizes) + n_test), "train_points": int(sum(sizes)),
            "test_points": int(n_test), "trained_with": "lightgbm.DaskLGBMClassifier", "workers": workers,
            "partitions": len(keep)}
    model = CleaningModel(method, spec, cleaner, tuple(int(c) for c in labels), out_classes,
                          params={"best": chosen}, scores={"test": test}, info=info)
    return model, {"test": test, **info}
