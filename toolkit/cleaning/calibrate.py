"""Our untouched transfer next to the paper's starting point (its section 4, figures 8 and 9).

The simulator's noise strengths are meant to put the raytraced transfer of its ``benchmark``
preset near the paper's figures: majority-label mean IoU about 35 % over the 14 classes, best
case about 57 %, car often taken for road (precision 44 %, 43 % of the car predictions are road),
person and bicycle often for sidewalk, static classes precise, fence and wall poor.
:func:`calibration_report` computes the same figures from an :class:`~toolkit.evaluation.Evaluation`
and prints them side by side; rerun it whenever the simulator changes.
"""

from __future__ import annotations

import numpy as np

from ..evaluation import PAPER_BEST_CASE_MIOU, PAPER_TABLE1, Evaluation, normalise
from ..labels import CITYSCAPES

# (figure, paper value %, how to compute it from our evaluation)
_PAIRS = [("car", "road"), ("person", "sidewalk"), ("bicycle", "sidewalk")]


def calibration_figures(ev: Evaluation) -> list[tuple[str, float | None, float | None]]:
    """(what, ours %, paper %) rows."""
    col = normalise(ev.confusion, 0)  # per column: share of predictions of class p that are truth t
    idx = CITYSCAPES.index
    rows = [("mean IoU, majority label", 100 * ev.mean_iou, PAPER_TABLE1_MEAN0),
            ("mean IoU, best case", 100 * ev.best_mean_iou if ev.best_mean_iou is not None else None,
             PAPER_BEST_CASE_MIOU),
            ("car precision", 100 * col[idx("car"), idx("car")], 44.0),
            ("car predictions that are road", 100 * col[idx("road"), idx("car")], 43.0)]
    for a, b in _PAIRS[1:]:
        rows.append((f"{a} predictions that are {b}", 100 * col[idx(b), idx(a)], None))
    for c in ev.classes:
        rows.append((f"IoU {c}", 100 * ev.iou[c] if ev.iou[c] is not None else None, PAPER_TABLE1[c][0]))
    return rows


PAPER_TABLE1_MEAN0 = 34.91


def calibration_report(ev: Evaluation) -> str:
    lines = [f"{'figure':<40} {'ours %':>8} {'paper %':>8}"]
    for what, ours, paper in calibration_figures(ev):
        o = "–" if ours is None or not np.isfinite(ours) else f"{ours:.1f}"
        p = "–" if paper is None else f"{paper:.1f}"
        lines.append(f"{what:<40} {o:>8} {p:>8}")
    return "\n".join(lines)
