"""Entropy filter (paper section 5.1): drop points whose histogram entropy exceeds a threshold.

``threshold = 0`` keeps only single-peak histograms, as in the paper. With ``per_class`` the
filter is fitted on a training split and applied only to the majority classes for which it
raised the IoU there (the paper's 38.98 % variant).

>>> h = np.zeros((3, 20), np.uint16); h[0, 0] = 4; h[1, [0, 13]] = [3, 1]; h[2, 13] = 2
>>> EntropyFilter().decide(h)[1].tolist()
[True, False, True]
"""

from __future__ import annotations

import numpy as np

from ..metrics import class_ids, count_labels, iou_from_confusion
from ..histogram import entropy, majority_label
from . import ACTION_KEEP, ACTION_REMOVE

VOID = 255
_TOLERANCE = 1e-6  # entropies are float32: "zero" means below this


class EntropyFilter:
    """Remove points whose histogram entropy is above ``threshold`` [bits]."""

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

    def score(self, hist) -> np.ndarray:
        """The entropy of each histogram (low = trustworthy)."""
        return entropy(hist)

    def decide(self, hist, label=None, scores=None):
        hist = np.asarray(hist)
        label = majority_label(hist) if label is None else np.asarray(label, np.uint8)
        ent = self.score(hist) if scores is None else scores
        classes = getattr(self, "filtered_classes_", np.arange(19, dtype=np.uint8))
        remove = (ent > self.threshold + _TOLERANCE) & np.isin(label, classes)
        keep = ~remove
        clean = np.where(keep, label, VOID).astype(np.uint8)
        action = np.where(keep, ACTION_KEEP, ACTION_REMOVE).astype(np.uint8)
        return clean, keep, action
