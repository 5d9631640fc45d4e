"""Label-noise cleaning: score every point, then turn the scores into a decision per point.

Cleaners are shaped like scikit-learn estimators (parameters in ``__init__``, ``fit`` returns
self, fitted attributes end in ``_``, ``random_state`` for repeatable runs), and keep ranking apart
from filtering like cleanlab: each scores every point first (``score`` / ``predict_proba``), and
:meth:`decide` turns scores into ``(clean_label, keep, action)`` with action 0 keep, 1 flip,
2 remove.

* :mod:`.entropy` — drop points whose histogram entropy exceeds a threshold (paper 5.1);
* :mod:`.learned` — LightGBM: remove (5.2), flip (5.3), remove-or-flip (the paper's next step);
* :mod:`.confident` — no ground truth needed: confident learning on out-of-fold probabilities;
* :mod:`.inference` — compiled tree inference (numba), identical to ``Booster.predict``;
* :mod:`.model_io` — models as LightGBM text plus a JSON sidecar; applying them to strips;
* :mod:`.neighbourhood` — chunks with a spatial halo for neighbourhood features;
* :mod:`.table` — the paper's Table 1 layout in one call; :mod:`.calibrate` — our start vs the paper's.
"""

ACTION_KEEP, ACTION_FLIP, ACTION_REMOVE = 0, 1, 2
