"""Ground-truth-free cleaners that relabel from context (no truth field is read, ever).

* :class:`VoteSmoother` (``smooth``) — neighbourhood vote smoothing: each point takes the class
  of its own normalised votes (weight ``self_weight``) plus the mean normalised votes of the
  other points in its 3 x 3 x 3-voxel neighbourhood. No model.
* :class:`ContextRelabeller` (``relabel``) — a LightGBM model learns the *given* (majority)
  labels from features that leave the point's own votes out (the neighbours' votes, v_norm,
  n_views, entropy and, with ``geometry``, the local shape). Where the noise of a label is a
  minority in its context (car votes spilled over a flat, low, road-like patch) the model's
  probability favours the true class; each point then takes
  ``argmax_c log(h_c + eps) + beta * log p_c`` — its own votes (smoothed by ``eps``) times the
  context's prior. ``rounds > 1`` is self-training: the model is fitted again on the labels the
  previous round gave the training points.

Both see the point's own histogram at decision time (``needs_hist``), which
:meth:`toolkit.cleaning.model_io.CleaningModel.decide` passes to them.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..histogram import normalize
from ..labels import NUM_CLASSES as K
from ..labels import VOID_TRAIN_ID as VOID
from . import ACTION_FLIP, ACTION_KEEP
from .inference import CompiledForest

DEFAULT_PARAMS = {"n_estimators": 100, "num_leaves": 31, "max_depth": 8, "learning_rate": 0.1,
                  "min_child_samples": 20, "subsample": 0.8, "subsample_freq": 1, "colsample_bytree": 0.8}


def _decision(new, label):
    new = np.asarray(new, np.uint8)
    label = np.asarray(label, np.uint8)
    keep = np.ones(len(label), bool)
    return new, keep, np.where(new != label, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)


class VoteSmoother:
    """argmax of ``self_weight`` x own normalised votes + the neighbours' mean normalised votes.

    Its features are the neighbourhood means without the point itself (``nb_h_*`` first, as
    :class:`~toolkit.features.FeatureSpec` orders them with ``exclude_self``).
    """

    needs_hist = True

    def __init__(self, self_weight: float = 0.5):
        self.self_weight = self_weight

    def fit(self, X, label, groups=None) -> "VoteSmoother":
        X = np.asarray(X)
        if X.ndim != 2 or X.shape[1] < 20:
            raise InputError("training data", "vote smoothing needs the 20 nb_h_* columns", "use its feature spec")
        self.classes_ = np.arange(K, dtype=np.uint8)
        self.n_features_in_ = X.shape[1]
        return self

    def decide(self, X, label, hist=None):
        if hist is None:
            raise InputError("smooth", "no histograms given", "pass the points' label histograms")
        score = self.self_weight * normalize(hist)[:, :K] + np.asarray(X, np.float64)[:, :K]
        new = np.argmax(score, axis=1).astype(np.uint8)
        none = score.max(axis=1) <= 0
        return _decision(np.where(none, label, new), label)


class ContextRelabeller:
    """Own votes x a context model of the given labels (see the module docstring)."""

    needs_hist = True

    def __init__(self, beta: float = 1.0, eps: float = 0.05, rounds: int = 1, params: dict | None = None,
                 min_class_points: int = 30, n_jobs: int = 1, random_state: int | None = 0):
        self.beta = beta
        self.eps = eps
        self.rounds = rounds
        self.params = params
        self.min_class_points = min_class_points
        self.n_jobs = n_jobs
        self.random_state = random_state

    def fit(self, X, label, groups=None, hist=None) -> "ContextRelabeller":
        """Fit on the given labels; with ``rounds > 1`` and ``hist``, refit on the relabelled ones."""
        from lightgbm import LGBMClassifier
        X = np.asarray(X, np.float32)
        y = np.asarray(label, np.uint8)
        seed = self.random_state if isinstance(self.random_state, int) else 0
        for r in range(max(1, self.rounds)):
            classes, counts = np.unique(y[y != VOID], return_counts=True)
            self.classes_ = classes[counts >= self.min_class_points].astype(np.uint8)
            if len(self.classes_) < 2:
                raise InputError("training data", "fewer than two classes with enough points",
                                 f"give at least {self.min_class_points} points of two classes")
            use = np.isin(y, self.classes_)
            m = LGBMClassifier(objective="multiclass", verbose=-1, n_jobs=self.n_jobs, random_state=seed + r,
                               **{**DEFAULT_PARAMS, **(self.params or {})})
            m.fit(X[use], np.searchsorted(self.classes_, y[use]))
            self.booster_ = m.booster_
            self.forest_ = CompiledForest.from_booster(self.booster_)
            if r + 1 < self.rounds and hist is not None:
                y, _, _ = self.decide(X, label, hist)
        self.n_features_in_ = X.shape[1]
        return self

    @classmethod
    def from_booster(cls, booster, classes, beta: float = 1.0, eps: float = 0.05) -> "ContextRelabeller":
        self = cls(beta=beta, eps=eps)
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        self.classes_ = np.asarray(classes, np.uint8)
        self.n_features_in_ = self.forest_.num_features
        return self

    def predict_proba(self, X) -> np.ndarray:
        p = self.forest_.predict(np.ascontiguousarray(X, dtype=np.float32))
        return p[:, None] if p.ndim == 1 else p

    def decide(self, X, label, hist=None):
        if hist is None:
            raise InputError("relabel", "no histograms given", "pass the points' label histograms")
        label = np.asarray(label, np.uint8)
        p = self.predict_proba(X)
        h = normalize(hist)[:, self.classes_.astype(np.intp)]
        score = np.log(h + self.eps) + self.beta * np.log(np.clip(p, 1e-4, 1.0))
        new = self.classes_[np.argmax(score, axis=1)]
        return _decision(new, label)
