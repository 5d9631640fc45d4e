"""Cleaners that learn the noise from a ground-truth subset with LightGBM (paper sections 5.2, 5.3).

* :class:`NoiseRemover` — binary: is the majority label right (d = 1 if truth == argmax(h))?
  Hyper-parameters by random search with 3-fold cross-validation on ROC AUC; points scored
  below ``threshold`` are removed.
* :class:`LabelFlipper` — multiclass: the true class, tuned on the weighted F1 score; every
  point gets the predicted class (a flip where it differs from the majority).
* :class:`RemoveOrFlip` — one decision per point from both models: keep the majority when the
  remover trusts it, else flip when the flipper is confident of another class, else remove.

Each scores every point first (``score`` / ``predict_proba``) and decides afterwards
(``decide``), so thresholds can be changed without retraining. The search space keeps trees at
most 8 deep so the compiled inference (:mod:`.inference`) can use its fast complete-tree kernel.

>>> from toolkit.cleaning.synthetic import planted_noise
>>> d = planted_noise(3000, seed=1)
>>> r = NoiseRemover(n_iter=2, random_state=0).fit(d.X, d.label, d.truth)
>>> r.score(d.X).shape, 0.5 < r.cv_score_ <= 1.0
((3000,), True)
"""

from __future__ import annotations

import numpy as np
from scipy.stats import loguniform, uniform

from ..errors import InputError
from . import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .inference import DEDUP_MAX_SHARE, CompiledForest, unique_rows

VOID = 255

SEARCH_SPACE = {
    "n_estimators": [50, 100, 150],
    "num_leaves": [15, 31, 63],
    "max_depth": [5, 6, 8],
    "learning_rate": loguniform(0.03, 0.3),
    "min_child_samples": [10, 20, 50, 100],
    "subsample": uniform(0.7, 0.3),
    "subsample_freq": [1],
    "colsample_bytree": uniform(0.6, 0.4),
    "reg_lambda": loguniform(1e-3, 10.0),
}


# Used for the multiclass (flip) task when the search is skipped (n_iter = 0): a point inside
# SEARCH_SPACE. The binary task keeps LightGBM's defaults (depth-limited), which do well there.
DEFAULT_MULTICLASS_PARAMS = {"n_estimators": 100, "num_leaves": 31, "max_depth": 6, "learning_rate": 0.05,
                  "min_child_samples": 50, "subsample": 0.8, "subsample_freq": 1, "colsample_bytree": 0.8,
                  "reg_lambda": 1.0}


def _check_xy(X, *arrays, where="training data"):
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 2:
        raise InputError(where, f"features must be a 2-D array, got shape {X.shape}", "")
    for a in arrays:
        if len(a) != len(X):
            raise InputError(where, f"{len(a)} labels for {len(X)} feature rows", "give one label per point")
    if len(X) < 30:
        raise InputError(where, f"only {len(X)} points with ground truth", "label more points (at least a few hundred)")
    return X


def search_booster(X, y, objective: str, scoring: str, n_iter: int, cv: int, random_state,
                   n_jobs: int = 1, params: dict | None = None, search_space: dict | None = None):
    """Random search with stratified ``cv``-fold CV; returns (booster, best_params, cv_score).

    ``n_iter = 0`` skips the search and fits ``params`` (or LightGBM's defaults within our depth limit).
    """
    from lightgbm import LGBMClassifier
    from sklearn.model_selection import RandomizedSearchCV, StratifiedKFold
    seed = int(np.random.RandomState(random_state).randint(0, 2**31 - 1)) if not isinstance(random_state, int) \
        else random_state
    base = LGBMClassifier(objective=objective, verbose=-1, n_jobs=n_jobs, random_state=seed,
                          **({"max_depth": 8} if not params else {}))
    if params:
        base.set_params(**params)
    if n_iter <= 0:
        # Without a search, LightGBM's plain defaults can diverge on the multiclass (flip) task
        # with rare classes (measured: 3 % mean IoU); a damped, regularised setting inside the
        # search space does not.
        fixed = dict(params or (DEFAULT_MULTICLASS_PARAMS if objective == "multiclass" else {"max_depth": 8}))
        base.set_params(**fixed)
        base.fit(X, y)
        return base.booster_, fixed, float("nan")
    _, counts = np.unique(y, return_counts=True)
    folds = int(min(cv, counts.min())) if len(counts) > 1 else cv
    if folds < 2:
        raise InputError("training data", "a class has a single point, cross-validation needs two per class",
                         "label more points of each class")
    search = RandomizedSearchCV(base, search_space or SEARCH_SPACE, n_iter=n_iter, scoring=scoring,
                                cv=StratifiedKFold(folds, shuffle=True, random_state=seed),
                                random_state=seed, refit=True, error_score="raise")
    search.fit(X, y)
    best = {k: (v.item() if hasattr(v, "item") else v) for k, v in search.best_params_.items()}
    return search.best_estimator_.booster_, best, float(search.best_score_)


class NoiseRemover:
    """Learns whether a point's majority label is right; removes the points it doubts."""

    def __init__(self, n_iter: int = 10, cv: int = 3, threshold: float = 0.5, params: dict | None = None,
                 n_jobs: int = 1, random_state: int | None = 0):
        self.n_iter = n_iter
        self.cv = cv
        self.threshold = threshold
        self.params = params
        self.n_jobs = n_jobs
        self.random_state = random_state

    def fit(self, X, label, truth) -> "NoiseRemover":
        label, truth = np.asarray(label), np.asarray(truth)
        X = _check_xy(X, label, truth)
        d = (label == truth).astype(np.int32)
        if d.min() == d.max():
            raise InputError("training data", "every majority label is " + ("right" if d[0] else "wrong"),
                             "there is nothing to learn; label a more varied subset")
        self.booster_, self.best_params_, self.cv_score_ = search_booster(
            X, d, "binary", "roc_auc", self.n_iter, self.cv, self.random_state, self.n_jobs, self.params)
        self.forest_ = CompiledForest.from_booster(self.booster_)
        self.n_features_in_ = X.shape[1]
        return self

    @classmethod
    def from_booster(cls, booster, threshold: float = 0.5) -> "NoiseRemover":
        self = cls(threshold=threshold)
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        self.n_features_in_ = self.forest_.num_features
        return self

    def score(self, X) -> np.ndarray:
        """Probability that each point's majority label is right."""
        return self.forest_.predict(X)

    def decide(self, X, label, scores=None):
        label = np.asarray(label, np.uint8)
        p = self.score(X) if scores is None else scores
        keep = p >= self.threshold
        clean = np.where(keep, label, VOID).astype(np.uint8)
        action = np.where(keep, ACTION_KEEP, ACTION_REMOVE).astype(np.uint8)
        return clean, keep, action


class LabelFlipper:
    """Learns the true class of each point; every point gets the predicted class."""

    def __init__(self, n_iter: int = 10, cv: int = 3, params: dict | None = None, n_jobs: int = 1,
                 random_state: int | None = 0):
        self.n_iter = n_iter
        self.cv = cv
        self.params = params
        self.n_jobs = n_jobs
        self.random_state = random_state

    def fit(self, X, truth) -> "LabelFlipper":
        truth = np.asarray(truth)
        X = _check_xy(X, truth)
        if (truth == VOID).any():
            raise InputError("training data", "void ground truth among the training points", "leave them out")
        self.classes_ = np.unique(truth).astype(np.uint8)
        if len(self.classes_) < 2:
            raise InputError("training data", "the ground truth has a single class", "label more classes")
        y = np.searchsorted(self.classes_, truth)
        self.booster_, self.best_params_, self.cv_score_ = search_booster(
            X, y, "multiclass", "f1_weighted", self.n_iter, self.cv, self.random_state, self.n_jobs, self.params)
        self.forest_ = CompiledForest.from_booster(self.booster_)
        self.n_features_in_ = X.shape[1]
        return self

    @classmethod
    def from_booster(cls, booster, classes) -> "LabelFlipper":
        self = cls()
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        self.classes_ = np.asarray(classes, np.uint8)
        if self.forest_.num_class != len(self.classes_):
            raise InputError("model", f"booster has {self.forest_.num_class} classes, sidecar lists {len(self.classes_)}",
                             "the model files do not belong together; retrain")
        self.n_features_in_ = self.forest_.num_features
        return self

    def predict_proba(self, X) -> np.ndarray:
        p = self.forest_.predict(X)
        return p[:, None] if p.ndim == 1 else p

    def predict(self, X, proba=None) -> np.ndarray:
        p = self.predict_proba(X) if proba is None else proba
        return self.classes_[np.argmax(p, axis=1)]

    def decide(self, X, label, proba=None):
        label = np.asarray(label, np.uint8)
        new = self.predict(X, proba).astype(np.uint8)
        keep = np.ones(len(label), bool)
        action = np.where(new != label, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)
        return new, keep, action


class RemoveOrFlip:
    """One decision per point: keep, flip or remove (the paper's proposed combination).

    Keep the majority label where the remover's probability that it is right is at least
    ``keep_threshold``; otherwise flip to the flipper's class where that differs from the majority
    and its probability is at least ``flip_threshold``; remove the rest.
    """

    def __init__(self, n_iter: int = 10, cv: int = 3, keep_threshold: float = 0.5, flip_threshold: float = 0.5,
                 n_jobs: int = 1, random_state: int | None = 0):
        self.n_iter = n_iter
        self.cv = cv
        self.keep_threshold = keep_threshold
        self.flip_threshold = flip_threshold
        self.n_jobs = n_jobs
        self.random_state = random_state

    def fit(self, X, label, truth) -> "RemoveOrFlip":
        self.remover_ = NoiseRemover(self.n_iter, self.cv, self.keep_threshold, n_jobs=self.n_jobs,
                                     random_state=self.random_state).fit(X, label, truth)
        self.flipper_ = LabelFlipper(self.n_iter, self.cv, n_jobs=self.n_jobs,
                                     random_state=self.random_state).fit(X, truth)
        self.n_features_in_ = self.remover_.n_features_in_
        return self

    @classmethod
    def from_models(cls, remover: NoiseRemover, flipper: LabelFlipper, keep_threshold=0.5, flip_threshold=0.5):
        self = cls(keep_threshold=keep_threshold, flip_threshold=flip_threshold)
        self.remover_, self.flipper_ = remover, flipper
        self.n_features_in_ = remover.n_features_in_
        return self

    def decide(self, X, label):
        label = np.asarray(label, np.uint8)
        # Both models see the same rows: find the distinct rows once and score only those.
        X = np.ascontiguousarray(X, dtype=np.float32)
        first, inverse = unique_rows(X)
        rows = X[first] if len(first) <= DEDUP_MAX_SHARE * len(X) else X
        p_ok = self.remover_.forest_.predict(rows, dedup=False)
        proba = self.flipper_.forest_.predict(rows, dedup=False)
        proba = proba[:, None] if proba.ndim == 1 else proba
        best = self.flipper_.classes_[np.argmax(proba, axis=1)]
        p_best = proba.max(axis=1)
        if rows is not X:
            p_ok, best, p_best = p_ok[inverse], best[inverse], p_best[inverse]
        keep_label = p_ok >= self.keep_threshold
        flip = ~keep_label & (best != label) & (p_best >= self.flip_threshold)
        remove = ~keep_label & ~flip
        clean = np.where(keep_label, label, np.where(flip, best, VOID)).astype(np.uint8)
        action = np.where(flip, ACTION_FLIP, np.where(remove, ACTION_REMOVE, ACTION_KEEP)).astype(np.uint8)
        return clean, ~remove, action
