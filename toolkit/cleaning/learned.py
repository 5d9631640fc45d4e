"""Cleaners that learn the noise from a ground-truth subset with LightGBM (paper sections 5.2, 5.3).

* :class:`NoiseRemover` — binary: is the majority label right (d = 1 if truth == argmax(h))?
  Hyper-parameters by random search with 3-fold cross-validation on ROC AUC; points scored
  below ``threshold`` are removed.
* :class:`LabelFlipper` — multiclass: the true class, tuned on the weighted F1 score; every
  point gets the predicted class (a flip where it differs from the majority).
* :class:`RemoveOrFlip` — one decision per point from both models: keep the majority when the
  remover trusts it, else flip when the flipper is confident of another class, else remove.

Each rates every point first (``label_quality`` / ``predict_proba``) and decides afterwards
(``decide``), so thresholds can be changed without retraining. The search space keeps trees at
most 8 deep so the compiled inference (:mod:`.inference`) can use its fast complete-tree kernel.

>>> from toolkit.cleaning.synthetic import planted_noise
>>> d = planted_noise(3000, seed=1)
>>> r = NoiseRemover(n_iter=2, random_state=0).fit(d.X, d.label, d.truth)
>>> r.label_quality(d.X).shape, 0.5 < r.cv_score_ <= 1.0
((3000,), True)
"""

from __future__ import annotations

import contextlib

import numpy as np
from scipy.stats import loguniform, uniform

from ..errors import InputError
from ..arrays import unique_rows
from ..labels import NUM_CLASSES as K_CLASSES
from ..labels import VOID_TRAIN_ID as VOID
from ..metrics import class_ids, iou_from_confusion
from .base import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .base import Cleaner, given_labels, probability_of
from .inference import DEDUP_MAX_SHARE, CompiledForest
from .split import cv_splitter

SEARCH_SPACE = {
    "n_estimators": [50, 100, 150],
    "num_leaves": [15, 31, 63],
    "max_depth": [5, 6, 8],
    "learning_rate": loguniform(0.03, 0.3),
    "min_child_samples": [10, 20, 50, 100],
    "subsample": uniform(0.7, 0.3),
    "subsample_freq": [1],
    "colsample_bytree": uniform(0.6, 0.4),
    "reg_lambda": loguniform(1e-3, 10.0),
}


# Used for the multiclass (flip) task when the search is skipped (n_iter = 0): a point inside
# SEARCH_SPACE. The binary task keeps LightGBM's defaults (depth-limited), which do well there.
DEFAULT_MULTICLASS_PARAMS = {"n_estimators": 100, "num_leaves": 31, "max_depth": 6, "learning_rate": 0.05,
                  "min_child_samples": 50, "subsample": 0.8, "subsample_freq": 1, "colsample_bytree": 0.8,
                  "reg_lambda": 1.0}


# Cheaper LightGBM (issue 20, part 5), the same columns and methods: 63 histogram bins instead
# of 255 and column-wise histograms fixed (no layout test per fit) for every fit; without a search
# (n_iter = 0), early stopping on a stratified 10 % of the training points (patience 10 rounds)
# of at most 40 rounds of 15-leaf trees at most 4 deep at learning rate 0.3 (instead of 100 rounds
# of 31 leaves at 0.1 (binary) / 0.05 (multiclass)), each round on half the rows; the round count
# it found is what the out-of-fold fits of the tuned variants use, on 2 folds instead of 3; the
# tuned rules' searches score all candidates of a step at once. With a search, the
# cross-validated candidates see at most SEARCH_SAMPLE points and only the best is refitted on
# all. It was off once because confident learning then missed its planted labels: that was the
# confident cleaner's rule for new points, which lacked cleanlab's last step (see
# confident.confident_issues), not the LightGBM setting. ``lightgbm_setting(False)`` restores the
# earlier setting and code (lt-bench's cleaning_training case measures both in one run;
# docs/results/clean_cost.md).
FAST = True
FAST_PARAMS = {"max_bin": 63, "force_col_wise": True}
# Without a search: fewer, smaller trees at a larger step (measured, lt-bench cleaning_training: with
# 100 rounds of 31 leaves the early stopping hardly stopped, and boosting plus the trees' own
# inference on both splits was the cost).
# Trees at most 4 deep (15 leaves fit): the compiled forest walks complete trees, so a 15-leaf tree
# grown leaf-wise to depth 8 costs the inference 256 slots where depth 4 costs 16; the binary task
# also on half the rows and 80 % of the columns per round, as the multiclass one.
FAST_BINARY = {"learning_rate": 0.3, "n_estimators": 40, "num_leaves": 15, "max_depth": 4, "subsample": 0.5,
               "subsample_freq": 1, "colsample_bytree": 0.8}
FAST_MULTICLASS = {"learning_rate": 0.3, "n_estimators": 40, "num_leaves": 15, "max_depth": 4, "subsample": 0.5}
EARLY_STOPPING = {"validation": 0.1, "patience": 10}
# The tuned rules' out-of-fold probabilities on 2 folds of whole tiles instead of ``cv`` (3): each
# point's probability from a model of the other half (measured, lt-bench cleaning_training, 7 500
# points: with 3 folds the out-of-fold fits were the largest cost left, 3.68x in all).
OOF_FOLDS = 2
SEARCH_SAMPLE = 20_000


@contextlib.contextmanager
def lightgbm_setting(fast: bool):
    """Within the block, the cheaper LightGBM setting (``fast``) or the earlier one."""
    global FAST
    before, FAST = FAST, bool(fast)
    try:
        yield
    finally:
        FAST = before


def _fast(params: dict) -> dict:
    return {**FAST_PARAMS, **params} if FAST else dict(params)


def _fit_early_stopped(base, X, y, sample_weight, seed: int):
    """Fit ``base`` with early stopping on a stratified validation share; returns (booster, rounds)."""
    import lightgbm
    from sklearn.model_selection import train_test_split

    idx = np.arange(len(y))
    try:
        tr, va = train_test_split(idx, test_size=EARLY_STOPPING["validation"], random_state=seed, stratify=y)
    except ValueError:  # a class with a single point: an unstratified split
        tr, va = train_test_split(idx, test_size=EARLY_STOPPING["validation"], random_state=seed)
    import inspect
    # lightgbm >= 4.7 takes eval_X / eval_y (eval_set is deprecated there); older ones eval_set
    evals = ({"eval_X": (X[va],), "eval_y": (y[va],)} if "eval_X" in inspect.signature(base.fit).parameters
             else {"eval_set": [(X[va], y[va])]})
    base.fit(X[tr], y[tr], sample_weight=None if sample_weight is None else sample_weight[tr],
             callbacks=[lightgbm.early_stopping(EARLY_STOPPING["patience"], verbose=False)], **evals)
    rounds = int(base.best_iteration_ or base.n_estimators)
    # Keep only the rounds up to the best one, so the compiled forest and predict agree.
    booster = lightgbm.Booster(model_str=base.booster_.model_to_string(num_iteration=rounds))
    return booster, rounds


def _check_xy(X, *arrays, where="training data"):
    X = np.asarray(X, dtype=np.float32)
    if X.ndim != 2:
        raise InputError(where, f"features must be a 2-D array, got shape {X.shape}", "")
    for a in arrays:
        if len(a) != len(X):
            raise InputError(where, f"{len(a)} labels for {len(X)} feature rows", "give one label per point")
    if len(X) < 30:
        raise InputError(where, f"only {len(X)} points with ground truth", "label more points (at least a few hundred)")
    return X


def search_booster(X, y, objective: str, scoring: str, n_iter: int, cv: int, random_state,
                   n_jobs: int = 1, params: dict | None = None, search_space: dict | None = None,
                   sample_weight=None, groups=None):
    """Random search with stratified ``cv``-fold CV; returns (booster, best_params, cv_score).

    ``n_iter = 0`` skips the search and fits ``params`` (or LightGBM's defaults within our depth limit).
    ``groups`` (spatial tiles, see :mod:`.split`): folds of whole groups, so no fold validates on
    points beside its own training points.
    """
    from lightgbm import LGBMClassifier
    from sklearn.model_selection import RandomizedSearchCV
    seed = int(np.random.RandomState(random_state).randint(0, 2**31 - 1)) if not isinstance(random_state, int) \
        else random_state
    base = LGBMClassifier(objective=objective, verbose=-1, n_jobs=n_jobs, random_state=seed,
                          **({"max_depth": 8} if not params else {}))
    if params:
        base.set_params(**params)
    if n_iter <= 0:
        # Without a search, LightGBM's plain defaults can diverge on the multiclass (flip) task
        # with rare classes (measured: 3 % mean IoU); a damped, regularised setting inside the
        # search space does not.
        fixed = dict(params or (DEFAULT_MULTICLASS_PARAMS if objective == "multiclass" else {"max_depth": 8}))
        # Parameters given by the caller are used as they are; the cheaper setting replaces defaults only.
        fast = FAST and not params
        if fast:
            fixed.update(FAST_MULTICLASS if objective == "multiclass" else FAST_BINARY)
        if fast:
            fixed = _fast(fixed)
        base.set_params(**fixed)
        if fast and len(y) >= 200:
            booster, rounds = _fit_early_stopped(base, X, y, sample_weight, seed)
            return booster, {**fixed, "n_estimators": rounds}, float("nan")
        base.fit(X, y, sample_weight=sample_weight)
        return base.booster_, fixed, float("nan")
    _, counts = np.unique(y, return_counts=True)
    folds = int(min(cv, counts.min())) if len(counts) > 1 else cv
    if folds < 2:
        raise InputError("training data", "a class has a single point, cross-validation needs two per class",
                         "label more points of each class")
    if FAST:
        base.set_params(**FAST_PARAMS)
    Xs, ys, ws, gs = X, y, sample_weight, groups
    if FAST and len(y) > SEARCH_SAMPLE:
        # The search compares candidates on a stratified sample; the winner is refitted on all points.
        from sklearn.model_selection import train_test_split
        keep, _ = train_test_split(np.arange(len(y)), train_size=SEARCH_SAMPLE, random_state=seed,
                                   stratify=y if counts.min() >= 2 else None)
        Xs, ys = X[keep], y[keep]
        ws = None if sample_weight is None else sample_weight[keep]
        gs = None if groups is None else np.asarray(groups)[keep]
    search = RandomizedSearchCV(base, search_space or SEARCH_SPACE, n_iter=n_iter, scoring=scoring,
                                cv=cv_splitter(folds, seed, gs), random_state=seed, refit=Xs is X,
                                error_score="raise")
    search.fit(Xs, ys, **({} if ws is None else {"sample_weight": ws}), **({} if gs is None else {"groups": gs}))
    best = {k: (v.item() if hasattr(v, "item") else v) for k, v in search.best_params_.items()}
    if Xs is X:
        return search.best_estimator_.booster_, _fast(best) if FAST else best, float(search.best_score_)
    final = base.set_params(**best)
    final.fit(X, y, sample_weight=sample_weight)
    return final.booster_, _fast(best), float(search.best_score_)


# -- decision rules chosen on the training split -----------------------------------------------
#
# The paper removes a point when the remover's probability is below 0.5 and flips to the most
# probable class. Neither rule looks at the figure the table reports (mean IoU over a class
# list), and for rare classes both are far from its best. The tuned variants choose their rule
# on out-of-fold probabilities of the training split (never on the test split): per-class
# removal thresholds, and per-class offsets added to the flipper's log-probabilities, each by
# coordinate ascent on the mean IoU.

THRESHOLD_GRID = np.concatenate([[0.0], np.linspace(0.05, 0.95, 19)])
BIAS_GRID = np.arange(-2.0, 2.01, 0.25)


def _confusion19(truth, label, mask=None) -> np.ndarray:
    t, l = np.asarray(truth, np.int64), np.asarray(label, np.int64)
    ok = (t < K_CLASSES) & (l < K_CLASSES)
    if mask is not None:
        ok &= mask
    return np.bincount(t[ok] * K_CLASSES + l[ok], minlength=K_CLASSES * K_CLASSES).reshape(K_CLASSES, K_CLASSES)


def mean_iou_of(cm: np.ndarray, ids, present=None) -> float:
    """Mean IoU over the class ids ``ids`` of a 19 x 19 (truth x prediction) confusion matrix of
    the kept points, as :class:`toolkit.evaluation.Evaluation` computes it: classes without truth
    and prediction left out, except those in ``present`` (classes with ground truth before any
    removal), which score 0 when all their points were removed.

    >>> mean_iou_of(np.diag([2, 0] + [0] * 17), [0, 1]), mean_iou_of(np.diag([2, 0] + [0] * 17), [0, 1], [0, 1])
    (1.0, 0.5)
    """
    ids = np.asarray(ids, np.int64)
    iou = iou_from_confusion(cm)[ids]
    use = ~np.isnan(iou)
    if present is not None:
        use |= np.isin(ids, np.asarray(present, np.int64))
    if not use.any():
        return 0.0
    return float(np.nan_to_num(iou, nan=0.0)[use].mean())


def _mean_iou_many(cms: np.ndarray, ids, present=None) -> np.ndarray:
    """:func:`mean_iou_of` of each of ``m`` confusion matrices (m, 19, 19) at once (m,)."""
    ids = np.asarray(ids, np.int64)
    cm = np.asarray(cms, dtype=np.float64)
    tp = np.diagonal(cm, axis1=1, axis2=2)
    denom = cm.sum(axis=1) + cm.sum(axis=2) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(denom > 0, tp / np.where(denom > 0, denom, 1), np.nan)[:, ids]
    use = ~np.isnan(iou)
    if present is not None:
        use |= np.isin(ids, np.asarray(present, np.int64))[None, :]
    n = use.sum(axis=1)
    total = np.where(use, np.nan_to_num(iou, nan=0.0), 0.0).sum(axis=1)
    return np.where(n > 0, total / np.maximum(n, 1), 0.0)


def _first_improvement(scores, best: float, skip=None) -> tuple[int | None, float]:
    """The sequential scan of a coordinate-ascent step over precomputed ``scores``: the index of
    the last candidate that beat the running best by more than 1e-12, and that best."""
    pick = None
    for i, s in enumerate(scores):
        if skip is not None and skip(i):
            continue
        if s > best + 1e-12:
            best, pick = float(s), i
    return pick, best


def tune_thresholds(p_ok, label, truth, ids, per_class: bool = True, passes: int = 2) -> np.ndarray:
    """Per-majority-class removal thresholds (19,) that maximise the mean IoU over ``ids`` of the
    kept points (a point is kept when ``p_ok >= thresholds[label]``); one global threshold first,
    then, with ``per_class``, coordinate ascent over the classes (0 = that class is never filtered).

    Every candidate threshold of a step is scored at once: a point with ``p_ok`` is kept by the
    first ``searchsorted(THRESHOLD_GRID, p_ok, "right")`` grid values, so the confusion matrices
    of all candidates are reverse cumulative sums of one count per (grid step, truth, label).

    >>> p = np.array([0.9, 0.2, 0.8, 0.3]); label = np.array([0, 0, 1, 1]); truth = np.array([0, 1, 1, 0])
    >>> bool(tune_thresholds(p, label, truth, [0, 1])[0] > 0.2)
    True
    """
    p_ok = np.asarray(p_ok, np.float64)
    label, truth = np.asarray(label, np.int64), np.asarray(truth, np.int64)
    if not FAST:
        return _tune_thresholds_loop(p_ok, label, truth, ids, per_class, passes)
    g = len(THRESHOLD_GRID)
    present = np.unique(truth[truth < K_CLASSES])
    ok = (truth < K_CLASSES) & (label < K_CLASSES)
    # kept_by[i]: how many grid thresholds keep point i (those t with t <= p_ok[i])
    kept_by = np.searchsorted(THRESHOLD_GRID, p_ok, side="right")
    kk = K_CLASSES * K_CLASSES
    counts = np.bincount(kept_by[ok] * kk + truth[ok] * K_CLASSES + label[ok], minlength=(g + 1) * kk)
    counts = counts.reshape(g + 1, K_CLASSES, K_CLASSES)
    cms = np.cumsum(counts[::-1], axis=0)[::-1][1:]          # cms[k]: points with kept_by > k
    scores = _mean_iou_many(cms, ids, present)
    thr = np.full(K_CLASSES, THRESHOLD_GRID[int(np.argmax(scores))])
    if not per_class:
        return thr
    keep = p_ok >= thr[np.minimum(label, K_CLASSES - 1)]
    cm = _confusion19(truth, label, keep)
    best = mean_iou_of(cm, ids, present)
    present = [c for c in np.unique(label) if c < K_CLASSES]
    # per class: its points' truth counts kept at each grid threshold, (g, 19)
    column = {}
    for c in present:
        sel = (label == c) & (truth < K_CLASSES)
        h = np.bincount(kept_by[sel] * K_CLASSES + truth[sel], minlength=(g + 1) * K_CLASSES)
        column[c] = np.cumsum(h.reshape(g + 1, K_CLASSES)[::-1], axis=0)[::-1][1:]
    for _ in range(passes):
        changed = False
        for c in present:
            trials = np.repeat(cm[None], g, axis=0)
            trials[:, :, c] = column[c]
            pick, best = _first_improvement(_mean_iou_many(trials, ids, present), best)
            if pick is not None:
                thr[c], cm, changed = THRESHOLD_GRID[pick], trials[pick], True
        if not changed:
            break
    return thr


def tune_bias(proba, classes, truth, ids, passes: int = 2) -> np.ndarray:
    """Per-class offsets (len(classes),) added to log-probabilities before the argmax, chosen by
    coordinate ascent on the mean IoU over ``ids`` (0 everywhere = the plain argmax).

    The candidates of one class are scored at once: with the other offsets fixed, a row goes to
    class j at offset v exactly when ``logp[j] + v`` beats the best other class (ties to the
    lower index, as ``argmax``), so one maximum over the other classes serves every v."""
    logp = np.log(np.clip(np.asarray(proba, np.float64), 1e-9, 1.0))
    classes = np.asarray(classes, np.int64)
    truth = np.asarray(truth, np.int64)
    if not FAST:
        return _tune_bias_loop(logp, classes, truth, ids, passes)
    bias = np.zeros(len(classes))
    n, k = logp.shape
    ok = truth < K_CLASSES
    t_ok = truth[ok]

    def confusion(pred_index):          # (m, n) class indices -> (m, 19, 19)
        pred = classes[pred_index]
        m = len(pred_index)
        valid = ok[None, :] & (pred < K_CLASSES)
        key = (np.arange(m)[:, None] * (K_CLASSES * K_CLASSES) + truth[None, :] * K_CLASSES + pred)[valid]
        return np.bincount(key, minlength=m * K_CLASSES * K_CLASSES).reshape(m, K_CLASSES, K_CLASSES)

    best = float(_mean_iou_many(confusion(np.argmax(logp + bias, axis=1)[None]), ids)[0])
    for _ in range(passes):
        changed = False
        for j in range(k):
            others = logp + bias
            others[:, j] = -np.inf
            a = np.argmax(others, axis=1)
            top = others[np.arange(n), a]
            lj = logp[:, j][None, :] + BIAS_GRID[:, None]                  # (v, n)
            wins = (lj > top[None, :]) | ((lj == top[None, :]) & (j < a)[None, :])
            if k == 1:
                wins[:] = True
            scores = _mean_iou_many(confusion(np.where(wins, j, a[None, :])), ids)
            pick, best = _first_improvement(scores, best, skip=lambda i, j=j: BIAS_GRID[i] == bias[j])
            if pick is not None:
                bias = bias.copy()
                bias[j] = BIAS_GRID[pick]
                changed = True
        if not changed:
            break
    return bias


def _tune_thresholds_loop(p_ok, label, truth, ids, per_class: bool = True, passes: int = 2) -> np.ndarray:
    """:func:`tune_thresholds` as it was before issue 20: one confusion matrix per candidate (the
    earlier setting, ``lightgbm_setting(False)``, runs it; the same choices)."""
    present = np.unique(truth[truth < K_CLASSES])
    scores = [mean_iou_of(_confusion19(truth, label, p_ok >= t), ids, present) for t in THRESHOLD_GRID]
    thr = np.full(K_CLASSES, THRESHOLD_GRID[int(np.argmax(scores))])
    if not per_class:
        return thr
    cm = _confusion19(truth, label, p_ok >= thr[np.minimum(label, K_CLASSES - 1)])
    best = mean_iou_of(cm, ids, present)
    present = [c for c in np.unique(label) if c < K_CLASSES]
    for _ in range(passes):
        changed = False
        for c in present:
            sel = label == c
            tc, pc = truth[sel], p_ok[sel]
            base = cm.copy()
            base[:, c] = 0
            for t in THRESHOLD_GRID:
                trial = base.copy()
                trial[:, c] = np.bincount(tc[(pc >= t) & (tc < K_CLASSES)], minlength=K_CLASSES)
                score = mean_iou_of(trial, ids, present)
                if score > best + 1e-12:
                    best, thr[c], cm, changed = score, t, trial, True
        if not changed:
            break
    return thr


def _tune_bias_loop(logp, classes, truth, ids, passes: int = 2) -> np.ndarray:
    """:func:`tune_bias` as it was before issue 20: one argmax and confusion per candidate."""
    bias = np.zeros(len(classes))

    def score(b):
        return mean_iou_of(_confusion19(truth, classes[np.argmax(logp + b, axis=1)]), ids)

    best = score(bias)
    for _ in range(passes):
        changed = False
        for j in range(len(classes)):
            for v in BIAS_GRID:
                if v == bias[j]:
                    continue
                trial = bias.copy()
                trial[j] = v
                s = score(trial)
                if s > best + 1e-12:
                    best, bias, changed = s, trial, True
        if not changed:
            break
    return bias


def class_weights(y, power: float) -> np.ndarray | None:
    """Sample weights n_c^-power normalised to mean 1 (0: none; 1: sklearn's "balanced")."""
    if power <= 0:
        return None
    _, inv, counts = np.unique(y, return_inverse=True, return_counts=True)
    w = (counts.astype(np.float64) ** -power)[inv]
    return w / w.mean()


def out_of_fold(X, y, objective: str, params: dict, cv: int, random_state, n_jobs: int = 1,
                sample_weight=None, groups=None) -> np.ndarray:
    """Out-of-fold predicted probabilities (binary: of class 1; multiclass: (n, k)) with ``params``
    (folds of whole ``groups`` where given)."""
    from lightgbm import LGBMClassifier
    seed = random_state if isinstance(random_state, int) else 0
    k = int(np.max(y)) + 1
    out = np.zeros(len(y)) if objective == "binary" else np.zeros((len(y), k))
    _, counts = np.unique(y, return_counts=True)
    if FAST:
        cv = min(cv, OOF_FOLDS)
    folds = cv_splitter(int(max(2, min(cv, counts.min()))), seed, groups)
    for tr, te in folds.split(X, y, groups):
        m = LGBMClassifier(objective=objective, verbose=-1, n_jobs=n_jobs, random_state=seed, **(params or {}))
        m.fit(X[tr], y[tr], sample_weight=None if sample_weight is None else sample_weight[tr])
        p = m.predict_proba(X[te])
        if objective == "binary":
            out[te] = p[:, list(m.classes_).index(1)] if 1 in m.classes_ else 0.0
        else:
            out[np.ix_(te, m.classes_)] = p
    return out


class NoiseRemover(Cleaner):
    """Learns whether a point's majority label is right; removes the points it doubts.

    ``tune`` (None, "global" or "per_class") replaces the fixed ``threshold`` by thresholds chosen
    on out-of-fold probabilities of the training points for the best mean IoU over ``classes``.
    """

    def __init__(self, n_iter: int = 10, cv: int = 3, threshold: float = 0.5, params: dict | None = None,
                 n_jobs: int = 1, random_state: int | None = 0, tune: str | None = None, classes=None):
        self.n_iter = n_iter
        self.cv = cv
        self.threshold = threshold
        self.params = params
        self.n_jobs = n_jobs
        self.random_state = random_state
        self.tune = tune
        self.classes = classes

    def fit(self, X, label, truth, groups=None) -> "NoiseRemover":
        label, truth = np.asarray(label), np.asarray(truth)
        X = _check_xy(X, label, truth)
        d = (label == truth).astype(np.int32)
        if d.min() == d.max():
            raise InputError("training data", "every majority label is " + ("right" if d[0] else "wrong"),
                             "there is nothing to learn; label a more varied subset")
        if self.tune not in (None, "global", "per_class"):
            raise InputError("tune", f"unknown threshold tuning {self.tune!r}", "use None, 'global' or 'per_class'")
        self.booster_, self.best_params_, self.cv_score_ = search_booster(
            X, d, "binary", "roc_auc", self.n_iter, self.cv, self.random_state, self.n_jobs, self.params,
            groups=groups)
        self.forest_ = CompiledForest.from_booster(self.booster_)
        self.n_features_in_ = X.shape[1]
        if self.tune:
            self.oof_ = out_of_fold(X, d, "binary", self.best_params_, self.cv, self.random_state, self.n_jobs,
                                    groups=groups)
            self.thresholds_ = tune_thresholds(self.oof_, label, truth, class_ids(self.classes),
                                               per_class=self.tune == "per_class")
        return self

    @classmethod
    def from_booster(cls, booster, threshold: float = 0.5, thresholds=None) -> "NoiseRemover":
        self = cls(threshold=threshold)
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        self.n_features_in_ = self.forest_.num_features
        if thresholds is not None:
            t = np.asarray(thresholds, np.float64)
            if t.shape != (K_CLASSES,):
                raise InputError("model", f"{t.size} removal thresholds, need {K_CLASSES}", "retrain")
            self.thresholds_ = t
        return self

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:
        """Probability that each point's majority label is right (needs neither label nor hist)."""
        return self.forest_.predict(X)

    def point_thresholds(self, label) -> np.ndarray | float:
        """The threshold each point is held to: per majority class when tuned, else ``threshold``."""
        t = getattr(self, "thresholds_", None)
        if t is None:
            return self.threshold
        return t[np.minimum(np.asarray(label, np.int64), K_CLASSES - 1)]

    def decide(self, X, label=None, hist=None):
        label = given_labels(label, hist, "remove")
        p = self.label_quality(X)
        keep = p >= self.point_thresholds(label)
        clean = np.where(keep, label, VOID).astype(np.uint8)
        action = np.where(keep, ACTION_KEEP, ACTION_REMOVE).astype(np.uint8)
        return clean, keep, action


class LabelFlipper(Cleaner):
    """Learns the true class of each point; every point gets the predicted class."""

    def __init__(self, n_iter: int = 10, cv: int = 3, params: dict | None = None, n_jobs: int = 1,
                 random_state: int | None = 0, class_balance: float = 0.0, tune: bool = False, classes=None):
        self.n_iter = n_iter
        self.cv = cv
        self.params = params
        self.n_jobs = n_jobs
        self.random_state = random_state
        self.class_balance = class_balance   # sample weights n_c^-class_balance (0: unweighted, the paper)
        self.tune = tune                     # per-class log-probability offsets for the best mean IoU
        self.classes = classes

    def fit(self, X, truth, groups=None) -> "LabelFlipper":
        truth = np.asarray(truth)
        X = _check_xy(X, truth)
        if (truth == VOID).any():
            raise InputError("training data", "void ground truth among the training points", "leave them out")
        self.classes_ = np.unique(truth).astype(np.uint8)
        if len(self.classes_) < 2:
            raise InputError("training data", "the ground truth has a single class", "label more classes")
        y = np.searchsorted(self.classes_, truth)
        weights = class_weights(y, self.class_balance)
        self.booster_, self.best_params_, self.cv_score_ = search_booster(
            X, y, "multiclass", "f1_weighted", self.n_iter, self.cv, self.random_state, self.n_jobs, self.params,
            sample_weight=weights, groups=groups)
        self.forest_ = CompiledForest.from_booster(self.booster_)
        self.n_features_in_ = X.shape[1]
        if self.tune:
            self.oof_ = out_of_fold(X, y, "multiclass", self.best_params_, self.cv, self.random_state, self.n_jobs,
                                    sample_weight=weights, groups=groups)
            self.bias_ = tune_bias(self.oof_, self.classes_, truth, class_ids(self.classes))
        return self

    @classmethod
    def from_booster(cls, booster, classes, bias=None) -> "LabelFlipper":
        self = cls()
        self.booster_, self.forest_ = booster, CompiledForest.from_booster(booster)
        self.classes_ = np.asarray(classes, np.uint8)
        if self.forest_.num_class != len(self.classes_):
            raise InputError("model", f"booster has {self.forest_.num_class} classes, sidecar lists {len(self.classes_)}",
                             "the model files do not belong together; retrain")
        if bias is not None:
            b = np.asarray(bias, np.float64)
            if b.shape != (len(self.classes_),):
                raise InputError("model", f"{b.size} class offsets for {len(self.classes_)} classes", "retrain")
            self.bias_ = b
        self.n_features_in_ = self.forest_.num_features
        return self

    def predict_proba(self, X) -> np.ndarray:
        p = self.forest_.predict(X)
        return p[:, None] if p.ndim == 1 else p

    def predict_index(self, proba) -> np.ndarray:
        """Index into ``classes_`` of each point's class (the argmax, after the tuned offsets)."""
        b = getattr(self, "bias_", None)
        if b is None or not np.any(b):
            return np.argmax(proba, axis=1)
        return np.argmax(np.log(np.clip(proba, 1e-9, 1.0)) + b, axis=1)

    def predict(self, X, proba=None) -> np.ndarray:
        p = self.predict_proba(X) if proba is None else proba
        return self.classes_[self.predict_index(p)]

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:
        """The flipper's probability of each point's given label (0 for a class it never saw)."""
        return probability_of(self.classes_, self.predict_proba(X), given_labels(label, hist, "flip"))

    def decide(self, X, label=None, hist=None):
        label = given_labels(label, hist, "flip")
        new = self.predict(X).astype(np.uint8)
        keep = np.ones(len(label), bool)
        action = np.where(new != label, ACTION_FLIP, ACTION_KEEP).astype(np.uint8)
        return new, keep, action


class RemoveOrFlip(Cleaner):
    """One decision per point: keep, flip or remove (the paper's proposed combination).

    Keep the majority label where the remover's probability that it is right is at least
    ``keep_threshold``; otherwise flip to the flipper's class where that differs from the majority
    and its probability is at least ``flip_threshold``; remove the rest.
    """

    def __init__(self, n_iter: int = 10, cv: int = 3, keep_threshold: float = 0.5, flip_threshold: float = 0.5,
                 n_jobs: int = 1, random_state: int | None = 0, tune: bool = False, classes=None,
                 class_balance: float = 0.5):
        self.n_iter = n_iter
        self.cv = cv
        self.keep_threshold = keep_threshold
        self.flip_threshold = flip_threshold
        self.n_jobs = n_jobs
        self.random_state = random_state
        self.tune = tune
        self.classes = classes
        self.class_balance = class_balance

    def fit(self, X, label, truth, groups=None) -> "RemoveOrFlip":
        tuned = {"tune": "per_class", "classes": self.classes} if self.tune else {}
        self.remover_ = NoiseRemover(self.n_iter, self.cv, self.keep_threshold, n_jobs=self.n_jobs,
                                     random_state=self.random_state, **tuned).fit(X, label, truth, groups)
        flip_kw = {"tune": True, "classes": self.classes, "class_balance": self.class_balance} if self.tune else {}
        self.flipper_ = LabelFlipper(self.n_iter, self.cv, n_jobs=self.n_jobs,
                                     random_state=self.random_state, **flip_kw).fit(X, truth, groups)
        self.n_features_in_ = self.remover_.n_features_in_
        if self.tune:
            self.tune_from_oof(label, truth)
        return self

    @classmethod
    def from_models(cls, remover: NoiseRemover, flipper: LabelFlipper, keep_threshold=0.5, flip_threshold=0.5,
                    thresholds=None, classes=None, tune: bool | None = None):
        """A remove-or-flip over two fitted models; ``tune`` (default: whether ``thresholds`` are
        given) asks :func:`~toolkit.cleaning.training.fit_cleaner` to choose the tuned rule."""
        self = cls(keep_threshold=keep_threshold, flip_threshold=flip_threshold, classes=classes,
                   tune=thresholds is not None if tune is None else tune)
        self.remover_, self.flipper_ = remover, flipper
        self.n_features_in_ = remover.n_features_in_
        if thresholds is not None:
            t = np.asarray(thresholds, np.float64)
            if t.shape != (K_CLASSES,):
                raise InputError("model", f"{t.size} remove-or-flip thresholds, need {K_CLASSES}", "retrain")
            self.thresholds_ = t
        return self

    def _choice(self, proba):
        """Index of the flipper's (tuned) class and its probability, per row."""
        j = self.flipper_.predict_index(proba)
        return j, proba[np.arange(len(j)), j]

    def _final(self, label, p_ok, j, p_new):
        """Tuned rule: the flipper's class and the probability that it is right (the remover's
        where it is the majority label, else the flipper's own)."""
        new = self.flipper_.classes_[j]
        return new, np.where(new == label, p_ok, p_new)

    def tune_from_oof(self, label, truth) -> "RemoveOrFlip":
        """Choose the per-class thresholds of the tuned rule on the two models' out-of-fold
        probabilities of the training points (both fitted on the same rows)."""
        r, f = self.remover_, self.flipper_
        if not (hasattr(r, "oof_") and hasattr(f, "oof_")):
            raise InputError("remove-or-flip", "the models carry no out-of-fold probabilities",
                             "fit the remover with tune and the flipper with tune=True on the same points")
        label = np.asarray(label, np.uint8)
        new, p_right = self._final(label, r.oof_, *self._choice(f.oof_))
        self.thresholds_ = tune_thresholds(p_right, new, np.asarray(truth), class_ids(self.classes))
        return self

    def label_quality(self, X, label=None, hist=None) -> np.ndarray:
        """The remover's probability that each point's given label is right."""
        return self.remover_.label_quality(X)

    def decide(self, X, label=None, hist=None):
        label = given_labels(label, hist, "remove-or-flip")
        # Both models see the same rows: find the distinct rows once and score only those.
        X = np.ascontiguousarray(X, dtype=np.float32)
        first, inverse = unique_rows(X)
        rows = X[first] if len(first) <= DEDUP_MAX_SHARE * len(X) else X
        p_ok = self.remover_.forest_.predict(rows, dedup=False)
        proba = self.flipper_.forest_.predict(rows, dedup=False)
        proba = proba[:, None] if proba.ndim == 1 else proba
        if getattr(self, "thresholds_", None) is not None:
            j, p_new = self._choice(proba)
            if rows is not X:
                j, p_new, p_ok = j[inverse], p_new[inverse], p_ok[inverse]
            new, p_right = self._final(label, p_ok, j, p_new)
            keep = p_right >= self.thresholds_[np.minimum(new.astype(np.int64), K_CLASSES - 1)]
            clean = np.where(keep, new, VOID).astype(np.uint8)
            action = np.where(~keep, ACTION_REMOVE, np.where(new != label, ACTION_FLIP, ACTION_KEEP)).astype(np.uint8)
            return clean, keep, action
        best = self.flipper_.classes_[np.argmax(proba, axis=1)]
        p_best = proba.max(axis=1)
        if rows is not X:
            p_ok, best, p_best = p_ok[inverse], best[inverse], p_best[inverse]
        keep_label = p_ok >= self.keep_threshold
        flip = ~keep_label & (best != label) & (p_best >= self.flip_threshold)
        remove = ~keep_label & ~flip
        clean = np.where(keep_label, label, np.where(flip, best, VOID)).astype(np.uint8)
        action = np.where(flip, ACTION_FLIP, np.where(remove, ACTION_REMOVE, ACTION_KEEP)).astype(np.uint8)
        return clean, ~remove, action
