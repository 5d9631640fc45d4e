"""Per-point label histograms: majority label, entropy, normalisation.

A histogram has :data:`~toolkit.labels.NUM_BINS` = 20 bins (19 trainIds + void) of uint16 votes
that saturate at 65535 instead of wrapping. These functions are used by the transfer, the
clustering and the cleaning alike, so every stage agrees on what "the label" of a point is.

Tie rule: the majority is taken over the 19 class bins; among equal counts the lowest trainId
wins (deterministic, like ``np.argmax``). Void votes never win against a class vote; a point
with only void votes, or none at all, gets label 255.

>>> h = np.array([[0, 3, 3] + [0] * 17, [0] * 19 + [4], [0] * 20], dtype=np.uint16)
>>> majority_label(h).tolist()
[1, 255, 255]
>>> np.round(entropy(h), 3).tolist()
[1.0, 0.0, 0.0]
"""

from __future__ import annotations

import numpy as np

from .labels import NUM_BINS, VOID_BIN, VOID_TRAIN_ID

HIST_MAX = np.iinfo(np.uint16).max


def majority_label(hist: np.ndarray) -> np.ndarray:
    """(n,) uint8 trainId of the most-voted class bin (255 where no class vote)."""
    hist = np.asarray(hist)
    classes = hist[:, :VOID_BIN]
    label = np.argmax(classes, axis=1).astype(np.uint8)
    label[classes.max(axis=1) == 0] = VOID_TRAIN_ID
    return label


def normalize(hist: np.ndarray) -> np.ndarray:
    """(n, 20) float32 histogram scaled to sum 1 (all zeros where no votes)."""
    hist = np.asarray(hist, dtype=np.float32)
    total = hist.sum(axis=1, keepdims=True)
    return np.divide(hist, total, out=np.zeros_like(hist), where=total > 0)


def entropy(hist: np.ndarray) -> np.ndarray:
    """(n,) float32 Shannon entropy [bits] of the normalised histogram (0 = one peak only)."""
    p = normalize(hist)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, -p * np.log2(np.where(p > 0, p, 1.0)), 0.0)
    return terms.sum(axis=1).astype(np.float32)


def add_votes(hist: np.ndarray, point_index: np.ndarray, bins: np.ndarray) -> None:
    """Add one vote per (point, bin) pair into a uint16 histogram in place, saturating."""
    counts = np.zeros(hist.shape, dtype=np.int64)
    np.add.at(counts, (point_index, bins), 1)
    np.minimum(hist.astype(np.int64) + counts, HIST_MAX, out=counts)
    hist[...] = counts


def summary_fields(hist: np.ndarray) -> dict[str, np.ndarray]:
    """The per-point result fields derived from a histogram (label, n_views, entropy, never_seen)."""
    hist = np.asarray(hist)
    n_views = np.minimum(hist.sum(axis=1, dtype=np.int64), HIST_MAX).astype(np.uint16)
    return {"label": majority_label(hist), "n_views": n_views, "entropy": entropy(hist),
            "never_seen": (n_views == 0).astype(np.uint8)}


assert NUM_BINS == 20
