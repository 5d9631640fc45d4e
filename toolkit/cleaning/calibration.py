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
mean IoU 35.4 vs 34.9 (best case 59.7 vs ~57); car precision 68.6 vs 44, car predictions that
are road 29.2 vs 43; road 72.6 vs 84.3, sidewalk 19.4 vs 24.7, building 90.8 vs 85.6, wall
17.3 vs 16.1, fence 11.8 vs 4.1, pole 10.1 vs 20.6, traffic light 47.4 vs 17.4, traffic sign
44.8 vs 12.8, vegetation 52.0 vs 78.2, terrain 38.3 vs 57.0, person 9.3 vs 12.5, rider 3.9 vs
7.5, car 64.3 vs 37.9, bicycle 12.9 vs 29.9.

History on the same command (mean / best case, car precision, share of car predictions on road):
- cars *following* the van at 0.88-1.0 of its speed, 4 per 100 m, confusion 0.5: 41.1 / 62.4,
  88.0, 10.3 %. Over 900 m the followers piled up in the other lane (17 within 30 m behind the
  van on average) and hid that lane from the laser, so its road was barely measured.
- overtaking cars (faster than the van, from 15-30 m behind), 1.5 per 100 m, confusion 0.5:
  38.9 / 61.9, 74.4, 22.7 %.
- 3 overtaking and 3 oncoming per 100 m, confusion 0.55: 37.3 / 60.6, 79.6, 18.2 %; fence 39.7
  (the picket fences, ``StreetLayout.fence_slat_pitch``, did not make it poor).
- the segmenter's fence confusions raised (fence -> vegetation / building / wall at relative
  rates 1.0 / 0.6 / 0.5 instead of 0.6 / 0.4 / 0.3) and car masks spilling 8 px over the ground
  (``spill``): 34.8 / 59.1, 74.5, 23.3 %; fence 11.2. Spill 20 px: 33.9 / 58.1, 65.8, 32.0 %,
  but road falls to 70.4 (paper 84.3): a spill wide enough for the paper's 44 % takes too much
  road, so car precision stays above the paper's.
- as committed (spill 16 px, crowns passing 40 % of laser rays instead of 60 %, racks of parked
  bicycles on the sidewalk): the figures above. Bicycle IoU rose from 4.4 to 12.9, vegetation
  from 42.7 to 52.0.
On all 14 campaigns (``make table1``, 13 December 2026; 95.5 M points with a vote, raytraced,
after alignment): mean IoU 35.50 vs 34.9, best case 59.88 vs ~57, car precision 68.1 (29.3 % of
the car predictions are road), road 73.4, sidewalk 18.2, building 90.9, wall 14.7, fence 10.7,
pole 11.3, traffic light 48.5, traffic sign 44.3, vegetation 52.0, terrain 39.0, person 8.7,
rider 5.7, car 64.1, bicycle 15.6; precision of the static classes: building 94.7, pole 83.1,
traffic light 98.5, traffic sign 95.1. Person predictions are mostly road (37 %; riders taken
for persons), not sidewalk as in the paper.
Still open: car precision (68 vs 44), person predictions on road rather than sidewalk, vegetation and terrain too low (crowns over buildings and
terrain taken for vegetation), traffic light and sign too high (few false votes on them),
bicycles still taken for road more than for sidewalk (67 % vs 4 %: the cyclists ride on it).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..histogram import majority_label
from ..io.las import LasSource
from ..labels import CITYSCAPES
from ..metrics import PAPER_BEST_CASE_MIOU, PAPER_TABLE1, Counts, Evaluation, count_labels, normalise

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


def original_counts(path: str, chunk_size: int = 1_000_000) -> dict:
    """Counts (as a dict) of one strip's untouched labels against its ``gt_label``: the histogram's
    majority, or the ``label`` field of a strip without histograms. Map it over strips and sum
    (:func:`toolkit.metrics.sum_counts`); the same figures as lt-evaluate's "original"."""
    src = LasSource(path)
    names = set(src.extra_names)
    if "gt_label" not in names:
        raise InputError(path, "no gt_label field", "pass --truth with strips that carry gt_label, "
                         "or evaluate a dataset that has ground truth")
    has_hist = all(n in names for n in CITYSCAPES.field_names)
    if not has_hist and "label" not in names:
        raise InputError(path, "no label histogram and no label field", "run lt-transfer first")
    total = Counts()
    for pc in src.chunks(chunk_size):
        hist = pc.histogram() if has_hist else None
        total += count_labels(pc["gt_label"], majority_label(hist) if has_hist else pc["label"], hist=hist,
                              where=f"{path}: gt_label")
    return total.to_dict()
