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
from .base import ACTION_FLIP, ACTION_KEEP
from .base import GIVEN_LABEL_PARAMS as DEFAULT_PARAMS  # noqa: F401  (the name callers know)
from .base import VOID, Cleaner, GivenLabelModel, given_labels, probability_of



def _decision(new, label):
    new = np.asarray(new, np.uint8)
    label = np.asarray(label, np.uint8)
    keep = np.ones(len(label), bool)
    return new, keep, np.where(new != label, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)


class VoteSmoother(Cleaner):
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

    def _scores(self, X, hist):
        if hist is None:
            raise InputError("smooth", "no histograms given", "pass the points' label histograms")
        return self.self_weight * normalize(hist)[:, :K] + np.asarray(X, np.float64)[:, :K]

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:
        """The given label's share of the smoothed votes (1 where there are none)."""
        label = given_labels(label, hist, "smooth")
        score = self._scores(X, hist)
        total = score.sum(axis=1)
        own = np.where(label < K, score[np.arange(len(label)), np.minimum(label, K - 1)], 0.0)
        return np.divide(own, total, out=np.ones(len(label)), where=total > 0)

    def decide(self, X, label=None, hist=None):
        label = given_labels(label, hist, "smooth")
        score = self._scores(X, hist)
        new = np.argmax(score, axis=1).astype(np.uint8)
        none = score.max(axis=1) <= 0
        return _decision(np.where(none, label, new), label)


class ContextRelabeller(GivenLabelModel):
    """Own votes x a context model of the given labels (see the module docstring).

    ``label_quality``: the given label's share of ``(h + eps) * p ** beta`` over the model's
    classes (0 for a label outside them).
    """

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
        seed = self._seed()
        for r in range(max(1, self.rounds)):
            use = self._given_classes(y)
            m = LGBMClassifier(objective="multiclass", verbose=-1, n_jobs=self.n_jobs, random_state=seed + r,
                               **self._lightgbm_params())
            m.fit(X[use], np.searchsorted(self.classes_, y[use]))
            self._set_booster(m.booster_)
            if r + 1 < self.rounds and hist is not None:
                y, _, _ = self.decide(X, label, hist)
        self.n_features_in_ = X.shape[1]
        return self

    @classmethod
    def from_booster(cls, booster, classes, beta: float = 1.0, eps: float = 0.05,
                     rounds: int = 1) -> "ContextRelabeller":
        self = cls(beta=beta, eps=eps, rounds=rounds)
        self._set_booster(booster, classes)
        return self

    def _scores(self, X, hist):
        if hist is None:
            raise InputError("relabel", "no histograms given", "pass the points' label histograms")
        p = self.predict_proba(X)
        h = normalize(hist)[:, self.classes_.astype(np.intp)]
        return np.log(h + self.eps) + self.beta * np.log(np.clip(p, 1e-4, 1.0))

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:
        label = given_labels(label, hist, "relabel")
        score = self._scores(X, hist)
        post = np.exp(score - score.max(axis=1, keepdims=True))
        return probability_of(self.classes_, post / post.sum(axis=1, keepdims=True), label)

    def decide(self, X, label=None, hist=None):
        label = given_labels(label, hist, "relabel")
        score = self._scores(X, hist)
        new = self.classes_[np.argmax(score, axis=1)]
        return _decision(new, label)
