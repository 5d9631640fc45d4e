"""Label-noise cleaning: score every point, then turn the scores into a decision per point.

Cleaners are scikit-learn estimators (``BaseEstimator``: parameters in ``__init__``, so ``clone``,
``get_params`` and ``set_params`` work; ``fit`` returns self, fitted attributes end in ``_``,
``random_state`` for repeatable runs), and keep ranking apart from filtering like cleanlab: each rates every point first (``label_quality``: high = the label is likely right), and
``decide(X, label=None, hist=None)`` turns that into ``(clean_label, keep, action)`` with action
0 keep, 1 flip, 2 remove (:mod:`.base`).

* :mod:`.entropy` — drop points whose histogram entropy exceeds a threshold (paper 5.1);
* :mod:`.learned` — LightGBM: remove (5.2), flip (5.3), remove-or-flip (the paper's next step);
* :mod:`.confident` — no ground truth needed: confident learning on out-of-fold probabilities;
* :mod:`.inference` — compiled tree inference (numba), identical to ``Booster.predict``;
* :mod:`.model_io` — models as LightGBM text plus a JSON sidecar; applying them to strips;
* :mod:`.neighbourhood` — chunks with a spatial halo for neighbourhood features;
* :mod:`.table1` — the paper's Table 1 layout in one call; :mod:`.calibration` — our start vs the paper's;
* :mod:`.base` — the scikit-learn base every cleaner shares; :mod:`.training` — sampling strips,
  fitting and scoring one method; :mod:`.dask_fit` — LightGBM's Dask estimator over strips;
* :mod:`.smoothing` — no ground truth: votes smoothed over the voxel neighbourhood of every campaign;
* :mod:`.stage` — the stage as library calls: :func:`train`, :func:`apply`, :func:`table`,
  :func:`calibrate`, :func:`smooth`, each with its options object (what ``lt-clean`` and the pipeline run).
"""

from .base import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .stage import (ApplyOptions, ApplyReport, CalibrateOptions, CalibrationReport, TableOptions,
                    TableReport, TrainOptions, TrainReport, apply, calibrate, smooth, table, train)

__all__ = ["ACTION_KEEP", "ACTION_FLIP", "ACTION_REMOVE", "train", "apply", "table", "calibrate", "smooth", "TrainOptions",
           "ApplyOptions", "TableOptions", "CalibrateOptions", "TrainReport", "ApplyReport", "TableReport",
           "CalibrationReport"]
