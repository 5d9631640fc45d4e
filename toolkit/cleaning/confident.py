"""A cleaner that needs no manual ground truth: confident learning (Northcutt et al.).

A LightGBM multiclass model learns the *given* (majority) labels from features that do not
contain the point's own votes (its neighbourhood without itself, v_norm, n_views, entropy);
out-of-fold predicted probabilities then show where a label disagrees with what the model
confidently expects. On the training points cleanlab's ``find_label_issues`` (confident-joint
off-diagonals) marks the issues and ``get_label_quality_scores`` ranks every point; for any other
points the same rule is applied with the per-class confident thresholds t_c (the mean
predicted probability of class c over points labelled c): a point is an issue when, among the
classes whose probability reaches their threshold, the most probable is not its label.

Issues are removed (``action="remove"``) or relabelled to that class (``action="flip"``).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError, MissingDependencyError
from .base import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .base import GIVEN_LABEL_PARAMS as DEFAULT_PARAMS  # noqa: F401  (the name callers know)
from .base import VOID, GivenLabelModel, given_labels, probability_of
from .learned import _fast

# cleanlab's constants (cleanlab.internal.constants): fuzzy comparison, and the floor of a confident threshold.
FLOAT_TOLERANCE = 1e-6
CONFIDENT_THRESHOLD_FLOOR = 2e-6


def _cleanlab():
    try:
        import cleanlab.filter
        import cleanlab.rank
        return cleanlab
    except ImportError:  # pragma: no cover - a dependency
        raise MissingDependencyError("cleanlab", "the ground-truth-free cleaner") from None


def confident_issues(label_index: np.ndarray, proba: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(issue mask, suggested class index) by cleanlab's confident-learning rule (see module docstring).

    As ``cleanlab.filter.find_label_issues(filter_by="confident_learning")``: the classes whose
    probability reaches their threshold (thresholds clipped below at cleanlab's 2e-6) are the
    confident ones; the guess is the only confident class, or the most probable class when two or
    more are confident; an issue is a guess other than the label — except where the label is the
    most probable class anyway (cleanlab's ``_reduce_issues``). Without that last step a class the
    model never learnt (its threshold, the mean probability of its own points, near 0) is
    "confident" on almost every point and would be suggested wherever a label falls short of its
    own threshold.
    """
    proba = np.asarray(proba, np.float64)
    label_index = np.asarray(label_index, np.int64)
    t = np.maximum(np.asarray(thresholds, np.float64), CONFIDENT_THRESHOLD_FLOOR)
    above = proba >= t[None, :] - FLOAT_TOLERANCE
    n_above = above.sum(axis=1)
    top = np.argmax(proba, axis=1)
    best = np.where(n_above > 1, top, np.argmax(above, axis=1))
    rows = np.arange(len(label_index))
    own = proba[rows, np.minimum(label_index, proba.shape[1] - 1)] + FLOAT_TOLERANCE
    label_is_top = own >= proba.max(axis=1)
    issue = (n_above > 0) & (best != label_index) & ~label_is_top
    return issue, best


class ConfidentCleaner(GivenLabelModel):
    """Confident learning on out-of-fold LightGBM probabilities of the majority labels.

    ``label_quality`` is cleanlab's self-confidence: the model's probability of the point's own
    label (1 for a label the model does not cover, which it keeps as it is).
    """

    def __init__(self, n_splits: int = 3, action: str = "remove", params: dict | None = None,
                 min_class_points: int = 30, n_jobs: int = 1, random_state: int | None = 0):
        self.n_splits = n_splits
        self.action = action
        self.params = params
        self.min_class_points = min_class_points
        self.n_jobs = n_jobs
        self.random_state = random_state

    def fit(self, X, label, groups=None) -> "ConfidentCleaner":
        """``groups`` (spatial tiles): out-of-fold probabilities from folds of whole tiles."""
        from lightgbm import LGBMClassifier

        from .split import cv_splitter
        if self.action not in ("remove", "flip"):
            raise InputError("action", f"unknown action {self.action!r}", "use 'remove' or 'flip'")
        cl = _cleanlab()
        X = np.asarray(X, np.float32)
        label = np.asarray(label, np.uint8)
        use = self._given_classes(label)
        Xu, yu = X[use], np.searchsorted(self.classes_, label[use])
        params = _fast(self._lightgbm_params())
        seed = self._seed()
        proba = np.zeros((len(yu), len(self.classes_)))
        gu = None if groups is None else np.asarray(groups)[use]
        folds = cv_splitter(self.n_splits, seed, gu)
        for k, (tr, te) in enumerate(folds.split(Xu, yu, gu)):
            seen = np.unique(yu[tr])
            if len(seen) < 2:
                # A fold of whole tiles may hold one class only (LightGBM cannot fit it): the
                # fold's model is that class, certain.
                proba[te, seen] = 1.0
                continue
            # LightGBM's multiclass objective needs three or more classes; a fold of whole tiles may hold two.
            objective = "multiclass" if len(seen) > 2 else "binary"
            m = LGBMClassifier(objective=objective, verbose=-1, n_jobs=self.n_jobs, random_state=seed + k, **params)
            m.fit(Xu[tr], yu[tr])
            p = np.zeros((len(te), len(self.classes_)))
            p[:, m.classes_] = m.predict_proba(Xu[te])
            proba[te] = p
        self.oof_proba_ = proba
        self.thresholds_ = np.array([proba[yu == c, c].mean() for c in range(len(self.classes_))])
        self.issues_ = np.zeros(len(label), bool)
        self.issues_[use] = cl.filter.find_label_issues(yu, proba, filter_by="confident_learning")
        self.quality_ = np.ones(len(label))
        self.quality_[use] = cl.rank.get_label_quality_scores(yu, proba)
        self.used_ = use
        final = LGBMClassifier(objective="multiclass", verbose=-1, n_jobs=self.n_jobs, random_state=seed, **params)
        final.fit(Xu, yu)
        self._set_booster(final.booster_)
        self.n_features_in_ = X.shape[1]
        return self

    @classmethod
    def from_booster(cls, booster, classes, thresholds, action: str = "remove") -> "ConfidentCleaner":
        self = cls(action=action)
        self._set_booster(booster, classes)
        self.thresholds_ = np.asarray(thresholds, np.float64)
        return self

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:
        label = given_labels(label, hist, "confident")
        return np.where(np.isin(label, self.classes_), probability_of(self.classes_, self.predict_proba(X), label), 1.0)

    def decide(self, X, label=None, hist=None):
        """Points whose label is not among the model's classes are kept as they are."""
        label = given_labels(label, hist, "confident")
        p = self.predict_proba(X)
        known = np.isin(label, self.classes_)
        idx = np.searchsorted(self.classes_, label)
        idx = np.minimum(idx, len(self.classes_) - 1)
        issue, best = confident_issues(idx, p, self.thresholds_)
        issue &= known
        if self.action == "flip":
            clean = np.where(issue, self.classes_[best], label).astype(np.uint8)
            return clean, np.ones(len(label), bool), np.where(issue, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)
        clean = np.where(issue, VOID, label).astype(np.uint8)
        return clean, ~issue, np.where(issue, ACTION_REMOVE, ACTION_KEEP).astype(np.uint8)
