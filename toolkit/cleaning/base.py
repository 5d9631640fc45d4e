"""What every cleaner shares: the scikit-learn estimator base and one way of being asked.

Every cleaner is a :class:`sklearn.base.BaseEstimator` (parameters only in ``__init__``, stored
as given; fitted state in attributes ending in ``_``), so ``sklearn.base.clone``,
``get_params`` and ``set_params`` work, and answers the same two questions with the same
arguments:

* ``label_quality(X, label=None, hist=None)`` — (n,) float64, **high = the point's label is
  likely right** (a probability where the cleaner has one; the entropy filter's is
  ``2 ** -entropy``);
* ``decide(X, label=None, hist=None)`` — ``(clean_label, keep, action)`` with action 0 keep,
  1 flip, 2 remove.

``X`` is the cleaner's feature matrix (the entropy filter's features are the vote histograms),
``label`` the given (majority) labels — taken from ``hist`` when left out — and ``hist`` the
points' vote histograms, which the cleaners that relabel from their own votes need
(``needs_hist``). The cleaners that learn the given labels (confident learning, the context
relabeller) share :class:`GivenLabelModel`.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator

from ..errors import InputError
from ..histogram import majority_label
from ..labels import VOID_TRAIN_ID as VOID
from .inference import CompiledForest

#: The decision a cleaner makes per point (the ``action`` field of a cleaned strip).
ACTION_KEEP, ACTION_FLIP, ACTION_REMOVE = 0, 1, 2

# LightGBM settings of the models of the given labels (confident learning, the context relabeller).
GIVEN_LABEL_PARAMS = {"n_estimators": 100, "num_leaves": 31, "max_depth": 8, "learning_rate": 0.1,
                      "min_child_samples": 20, "subsample": 0.8, "subsample_freq": 1, "colsample_bytree": 0.8}


class Cleaner(BaseEstimator):
    """Base of the cleaners (see the module docstring for the two methods every one has)."""

    needs_hist = False   # True: decide / label_quality need the points' histograms

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def decide(self, X, label=None, hist=None):  # pragma: no cover - interface
        raise NotImplementedError


def given_labels(label, hist, where: str = "points") -> np.ndarray:
    """The given labels: ``label`` as uint8, else the majority of ``hist``."""
    if label is not None:
        return np.asarray(label, np.uint8)
    if hist is None:
        raise InputError(where, "neither labels nor histograms given", "pass the points' labels or histograms")
    return majority_label(hist)


def probability_of(classes, proba, label) -> np.ndarray:
    """Each point's probability of its own label under a model over ``classes`` (0 for a label
    outside them)."""
    classes = np.asarray(classes, np.uint8)
    label = np.asarray(label, np.uint8)
    idx = np.minimum(np.searchsorted(classes, label), len(classes) - 1)
    known = classes[idx] == label
    return np.where(known, np.asarray(proba, np.float64)[np.arange(len(label)), idx], 0.0)


class GivenLabelModel(Cleaner):
    """A LightGBM multiclass model of the given labels, for cleaners that need no truth."""

    def _given_classes(self, y) -> np.ndarray:
        """Fit the classes with at least ``min_class_points`` points (``classes_``); the mask of their points."""
        classes, counts = np.unique(y[y != VOID], return_counts=True)
        self.classes_ = classes[counts >= self.min_class_points].astype(np.uint8)
        if len(self.classes_) < 2:
            raise InputError("training data", "fewer than two classes with enough points",
                             f"give at least {self.min_class_points} points of two classes")
        return np.isin(y, self.classes_)

    def _lightgbm_params(self) -> dict:
        return {**GIVEN_LABEL_PARAMS, **(self.params or {})}

    def _seed(self) -> int:
        return self.random_state if isinstance(self.random_state, int) else 0

    def _set_booster(self, booster, classes=None) -> None:
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        if classes is not None:
            self.classes_ = np.asarray(classes, np.uint8)
        self.n_features_in_ = self.forest_.num_features

    def predict_proba(self, X) -> np.ndarray:
        p = self.forest_.predict(X)
        return p[:, None] if p.ndim == 1 else p
