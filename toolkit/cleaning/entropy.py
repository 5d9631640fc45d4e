"""Entropy filter (paper section 5.1): drop points whose histogram entropy exceeds a threshold.

``threshold = 0`` keeps only single-peak histograms, as in the paper. With ``per_class`` the
filter is fitted on a training split and applied only to the majority classes for which it
raised the IoU there (the paper's 38.98 % variant).

>>> h = np.zeros((3, 20), np.uint16); h[0, 0] = 4; h[1, [0, 13]] = [3, 1]; h[2, 13] = 2
>>> EntropyFilter().decide(h)[1].tolist()
[True, False, True]
>>> EntropyFilter().label_quality(h).round(3).tolist()     # 2 ** -entropy: 1 for a single peak
[1.0, 0.57, 1.0]
"""

from __future__ import annotations

import numpy as np

from ..metrics import class_ids, count_labels, iou_from_confusion
from ..errors import InputError
from ..histogram import entropy, majority_label
from ..labels import VOID_TRAIN_ID as VOID
from .base import ACTION_KEEP, ACTION_REMOVE
from .base import Cleaner

_TOLERANCE = 1e-6  # entropies are float32: "zero" means below this


class EntropyFilter(Cleaner):
    """Remove points whose histogram entropy is above ``threshold`` [bits].

    Its features are the histograms themselves: ``X`` in :meth:`label_quality` and :meth:`decide`
    is the (n, 20) vote histogram (``hist`` is accepted in its place).
    """

    def __init__(self, threshold: float = 0.0, per_class: bool = False, classes=None):
        self.threshold = threshold
        self.per_class = per_class
        self.classes = classes

    def fit(self, hist, truth) -> "EntropyFilter":
        hist = np.asarray(hist)
        label = majority_label(hist)
        if not self.per_class:
            self.filtered_classes_ = np.arange(19, dtype=np.uint8)
            return self
        high = entropy(hist) > self.threshold + _TOLERANCE
        before = iou_from_confusion(count_labels(truth, label).confusion)
        after = iou_from_confusion(count_labels(truth, label, keep=~high).confusion)
        ids = class_ids(self.classes)
        gain = np.nan_to_num(after) - np.nan_to_num(before)
        self.gain_ = {int(i): float(gain[i]) for i in ids}
        self.filtered_classes_ = np.array([i for i in ids if gain[i] > 0], np.uint8)
        return self

    def label_quality(self, X=None, label=None, hist=None) -> np.ndarray:
        """``2 ** -entropy`` of each histogram, in (0, 1]: 1 for a single peak, lower the more the
        votes disagree (high = the label is likely right, as for every cleaner)."""
        return np.exp2(-entropy(_histograms(X, hist)).astype(np.float64))

    def decide(self, X=None, label=None, hist=None):
        hist = _histograms(X, hist)
        label = majority_label(hist) if label is None else np.asarray(label, np.uint8)
        ent = entropy(hist)
        classes = getattr(self, "filtered_classes_", np.arange(19, dtype=np.uint8))
        remove = (ent > self.threshold + _TOLERANCE) & np.isin(label, classes)
        keep = ~remove
        clean = np.where(keep, label, VOID).astype(np.uint8)
        action = np.where(keep, ACTION_KEEP, ACTION_REMOVE).astype(np.uint8)
        return clean, keep, action


def _histograms(X, hist) -> np.ndarray:
    if X is None and hist is None:
        raise InputError("entropy", "no histograms given", "pass the points' label histograms")
    return np.asarray(hist if X is None else X)
