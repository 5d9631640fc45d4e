"""Our untouched transfer next to the paper's starting point (its section 4, figures 8 and 9).

The simulator's noise strengths are meant to put the raytraced transfer of its ``benchmark``
preset near the paper's figures: majority-label mean IoU about 35 % over the 14 classes, best
case about 57 %, car often taken for road (precision 44 %, 43 % of the car predictions are road),
person and bicycle often for sidewalk, static classes precise, fence and wall poor.
:func:`calibration_report` computes the same figures from an :class:`~toolkit.evaluation.Evaluation`
and prints them side by side; rerun it whenever the simulator changes (``lt-clean calibrate``).

Measured (December 2026, ``small`` preset, seed 7, raytraced transfer): the simulator's default
strengths give 63.2 % / 75.9 % (mean / best case), far cleaner than the paper;
``--noise "all,confusion=0.6,boundary=4,boresight=0.3,time_offset=0.02,small_objects=0.8"``
gives 37.5 % / 60.9 % (paper 34.9 % / ~57 %), with static classes precise (building 95 %,
traffic light 99 %, sign 97 %) and wall, sidewalk and pole poor as in the paper, but car
precision stays at 90 % (paper 44 %: the simulated traffic leaves few car votes on the road)
and bicycles and riders are taken for road rather than sidewalk.

Measured (13 December 2026, the ``benchmark`` preset as committed, 2 campaigns, seed 7,
``lt-simulate --preset benchmark --campaigns 2 --seed 7 --out D``, ``lt-transfer --dataset D
--occlusion raytrace --out T``, ``lt-clean calibrate --in T``), ours vs the paper's:
mean IoU 41.1 vs 34.9 (best case 62.4 vs ~57); car precision 88.0 vs 44, car predictions that
are road 10.3 vs 43; road 85.0 vs 84.3, sidewalk 29.6 vs 24.7, building 91.1 vs 85.6, wall
26.8 vs 16.2, fence 42.9 vs 4.1, pole 10.5 vs 20.6, traffic light 48.9 vs 17.4, traffic sign
44.5 vs 12.8, vegetation 47.2 vs 78.2, terrain 43.1 vs 57.0, person 9.9 vs 12.5, rider 5.9 vs
7.6, car 84.7 vs 37.9, bicycle 4.8 vs 29.9. The preset's cars following the van in the other
lane (``Traffic.followers``) brought car precision to 64-66 % (30-33 % of the car predictions
road) on 160-400 m streets of the same preset, but not on the full 900 m street (88 %); the
picket fences (``StreetLayout.fence_slat_pitch``) did not make fence poor (43 %). Both are
open: the untouched transfer starts ~6 points above the paper's mean.
"""

from __future__ import annotations

import numpy as np

from ..evaluation import PAPER_BEST_CASE_MIOU, PAPER_TABLE1, Evaluation, normalise
from ..labels import CITYSCAPES

# (predicted class, true class): the confusions figure 9(a) points out; the paper gives numbers for car only.
_PAIRS = [("person", "sidewalk"), ("bicycle", "sidewalk"), ("person", "road"), ("bicycle", "road"),
          ("rider", "road"), ("sidewalk", "road")]


def calibration_figures(ev: Evaluation) -> list[tuple[str, float | None, float | None]]:
    """(what, ours %, paper %) rows."""
    col = normalise(ev.confusion, 0)  # per column: share of predictions of class p that are truth t
    idx = CITYSCAPES.index
    rows = [("mean IoU, majority label", 100 * ev.mean_iou, PAPER_TABLE1_MEAN0),
            ("mean IoU, best case", 100 * ev.best_mean_iou if ev.best_mean_iou is not None else None,
             PAPER_BEST_CASE_MIOU),
            ("car precision", 100 * col[idx("car"), idx("car")], 44.0),
            ("car predictions that are road", 100 * col[idx("road"), idx("car")], 43.0)]
    for a, b in _PAIRS:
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
