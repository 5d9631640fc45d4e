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
from ..labels import VOID_TRAIN_ID as VOID
from . import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .inference import CompiledForest
from .learned import _fast

DEFAULT_PARAMS = {"n_estimators": 100, "num_leaves": 31, "max_depth": 8, "learning_rate": 0.1,
                  "min_child_samples": 20, "subsample": 0.8, "subsample_freq": 1, "colsample_bytree": 0.8}


def _cleanlab():
    try:
        import cleanlab.filter
        import cleanlab.rank
        return cleanlab
    except ImportError:  # pragma: no cover - a dependency
        raise MissingDependencyError("cleanlab", "the ground-truth-free cleaner") from None


def confident_issues(label_index: np.ndarray, proba: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(issue mask, suggested class index) by the confident-joint rule (see module docstring)."""
    above = proba >= thresholds[None, :]
    masked = np.where(above, proba, -1.0)
    best = np.argmax(masked, axis=1)
    any_above = above.any(axis=1)
    issue = any_above & (best != label_index)
    return issue, best


class ConfidentCleaner:
    """Confident learning on out-of-fold LightGBM probabilities of the majority labels."""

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
        classes, counts = np.unique(label[label != VOID], return_counts=True)
        self.classes_ = classes[counts >= self.min_class_points].astype(np.uint8)
        if len(self.classes_) < 2:
            raise InputError("training data", "fewer than two classes with enough points",
                             f"give at least {self.min_class_points} points of two classes")
        use = np.isin(label, self.classes_)
        Xu, yu = X[use], np.searchsorted(self.classes_, label[use])
        params = _fast({**DEFAULT_PARAMS, **(self.params or {})})
        seed = self.random_state if isinstance(self.random_state, int) else 0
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
        self.booster_ = final.booster_
        self.forest_ = CompiledForest.from_booster(self.booster_)
        self.n_features_in_ = X.shape[1]
        return self

    @classmethod
    def from_booster(cls, booster, classes, thresholds, action: str = "remove") -> "ConfidentCleaner":
        self = cls(action=action)
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        self.classes_ = np.asarray(classes, np.uint8)
        self.thresholds_ = np.asarray(thresholds, np.float64)
        self.n_features_in_ = self.forest_.num_features
        return self

    def predict_proba(self, X) -> np.ndarray:
        p = self.forest_.predict(X)
        return p[:, None] if p.ndim == 1 else p

    def decide(self, X, label, proba=None):
        """Points whose label is not among the model's classes are kept as they are."""
        label = np.asarray(label, np.uint8)
        p = self.predict_proba(X) if proba is None else proba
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
