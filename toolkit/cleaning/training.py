"""Training the cleaners on strips with ground truth: gather a sample, split, fit, score.

:func:`collect_strip` is a pure function over one strip (map it over strips): it streams the
strip with a neighbourhood halo, computes the features of one or more :class:`FeatureSpec` and
keeps a seeded random sample of the labelled points (by default only those with ground truth), so the
training set is bounded by ``max_points`` whatever the data set's size. :func:`fit_cleaner`
fits one method on the training split and scores it on both splits. Two protocols
(:mod:`.split`): ``spatial`` (the default) holds out whole tiles along the street, sampled with
their own budget ``test_points``, and groups the cross-validation by tile; ``random`` is the
paper's (15 % of the sampled ground truth at random as its test set).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..metrics import Evaluation, count_labels
from ..features import FeatureSpec, point_features
from ..histogram import majority_label
from ..io.las import LasSource
from ..labels import CITYSCAPES, VOID_TRAIN_ID as VOID
from ..records import PointCloud
from .confident import ConfidentCleaner
from .entropy import EntropyFilter
from .gtfree import ContextRelabeller, VoteSmoother
from .learned import LabelFlipper, NoiseRemover, RemoveOrFlip
from .model_io import CleaningModel
from .neighbourhood import chunks_with_context


@dataclass
class Sample:
    """Sampled training points: features per spec, histograms, majority labels, truth."""

    X: list            # one (n, k) float32 array per spec
    hist: np.ndarray   # (n, 20) uint16
    label: np.ndarray  # (n,) majority trainId
    truth: np.ndarray | None
    xy: np.ndarray | None = None      # (n, 2) float64 map coordinates
    test: np.ndarray | None = None    # (n,) bool: in a test tile (spatial protocol); None: random split
    group: np.ndarray | None = None   # (n,) int64 tile id (cross-validation groups)
    split: dict | None = None         # the TileSplit (as a dict) that made ``test`` and ``group``

    def __len__(self) -> int:
        return len(self.label)

    def take(self, idx) -> "Sample":
        pick = lambda a: None if a is None else a[idx]
        return Sample([x[idx] for x in self.X], self.hist[idx], self.label[idx], pick(self.truth), pick(self.xy),
                      pick(self.test), pick(self.group), self.split)

    @classmethod
    def concatenate(cls, parts: list["Sample"]) -> "Sample":
        parts = [p for p in parts if len(p)]
        if not parts:
            raise InputError("training data", "no points were sampled", "check that the strips have ground truth (gt_label)")
        cat = lambda name: (None if any(getattr(p, name) is None for p in parts)
                            else np.concatenate([getattr(p, name) for p in parts]))
        return cls([np.concatenate([p.X[i] for p in parts]) for i in range(len(parts[0].X))],
                   np.concatenate([p.hist for p in parts]), np.concatenate([p.label for p in parts]), cat("truth"),
                   cat("xy"), cat("test"), cat("group"), parts[0].split)

    def indices(self, test_size: float = 0.15, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(train, test) row indices: the test tiles where the sample has them, else the paper's
        random split."""
        if self.test is not None:
            return np.flatnonzero(~self.test), np.flatnonzero(self.test)
        return split(len(self), test_size, seed)


def strip_fields(path) -> set[str]:
    return set(LasSource(path).extra_names)


def check_training_fields(path, need_truth: bool) -> set[str]:
    names = strip_fields(path)
    missing = [n for n in CITYSCAPES.field_names if n not in names]
    if missing:
        raise InputError(path, f"no label histogram (missing {missing[0]} ...)", "run lt-transfer first")
    if need_truth and "gt_label" not in names:
        raise InputError(path, "no gt_label field: the learned cleaners need ground truth",
                         "use strips with ground truth, or the GT-free method (--method confident)")
    return names


def features_for_specs(pc: PointCloud, specs: list[FeatureSpec], context: PointCloud | None = None,
                       where: str = "point record") -> list[np.ndarray]:
    """``point_features(pc, s, context)`` for each spec, computing shared columns once.

    A column of a given name has the same values in every spec that has it, as long as the specs
    agree on the neighbourhood's cell and on ``exclude_self``; so each such group is computed
    once, as the union of its specs, and each spec takes its columns by name. The neighbourhood
    sums (the costly part) are then formed once per group instead of once per spec.
    """
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(specs):
        groups.setdefault((s.cell, s.exclude_self), []).append(i)
    out: list[np.ndarray | None] = [None] * len(specs)
    for members in groups.values():
        union = FeatureSpec.union([specs[i] for i in members])
        X = point_features(pc, union, context=context, where=where)
        col = {name: j for j, name in enumerate(union.names())}
        for i in members:
            cols = [col[name] for name in specs[i].names()]
            out[i] = X if len(cols) == X.shape[1] else np.ascontiguousarray(X[:, cols])
    return out


def collect_strip(item: tuple[int, str], specs: list[dict], fraction: float, seed: int,
                  chunk_size: int = 1_000_000, need_truth: bool = True, tiles: dict | None = None,
                  test_fraction: float | None = None) -> Sample:
    """A seeded random sample of one strip's points with their features for each spec.

    With ``tiles`` (a :class:`~.split.TileSplit` as a dict) training points are sampled at
    ``fraction`` and test-tile points at ``test_fraction``; the buffer around test tiles is skipped.
    """
    from .split import BUFFER, TEST, TileSplit
    grid = None if tiles is None else TileSplit.from_dict(tiles)
    index, path = item
    specs_ = [FeatureSpec.from_dict(s) for s in specs]
    rng = np.random.default_rng([int(seed), int(index)])
    src = LasSource(path)
    has_truth = "gt_label" in src.extra_names
    need_context = any(s.needs_context for s in specs_)
    parts = []
    for pc, ctx in chunks_with_context(src, chunk_size, context=need_context):
        hist = pc.histogram()
        draw = rng.random(len(pc))
        if grid is None:
            sel = draw < fraction
        else:
            role = grid.role(pc.xyz[:, :2])
            sel = np.where(role == TEST, draw < (fraction if test_fraction is None else test_fraction),
                           (draw < fraction) & (role != BUFFER))
        # Points without any class vote carry no label to clean (evaluation leaves them out too).
        sel &= majority_label(hist) != VOID
        truth = pc["gt_label"] if has_truth else None
        if need_truth:
            if truth is None:
                raise InputError(path, "no gt_label field", "use strips with ground truth")
            sel &= truth != VOID
        if not sel.any():
            continue
        sub = pc[sel]
        if need_context:  # the unsampled points still count as neighbours
            rest = [c.data for c in (pc[~sel], ctx) if c is not None and len(c)]
            context = PointCloud(np.concatenate(rest)) if rest else None
        else:
            context = None
        X = features_for_specs(sub, specs_, context, where=str(path))
        xy = np.asarray(sub.xyz[:, :2], np.float64)
        parts.append(Sample(X, hist[sel], majority_label(hist[sel]), None if truth is None else truth[sel].copy(),
                            xy, None if grid is None else grid.role(xy) == TEST,
                            None if grid is None else grid.tile_of(xy), tiles))
    if not parts:
        return Sample([np.zeros((0, len(s.names())), np.float32) for s in specs_], np.zeros((0, 20), np.uint16),
                      np.zeros(0, np.uint8), np.zeros(0, np.uint8) if has_truth else None, np.zeros((0, 2)),
                      None if grid is None else np.zeros(0, bool), None if grid is None else np.zeros(0, np.int64),
                      tiles)
    return Sample.concatenate(parts)


def collect(paths: list, specs: list[FeatureSpec], max_points: int, seed: int, executor=None,
            chunk_size: int = 1_000_000, need_truth: bool = True, protocol: str = "random",
            test_size: float = 0.15, test_points: int | None = None, tile: float | None = None,
            buffer: float | None = None) -> Sample:
    """Sample at most about ``max_points`` points over all strips (uniformly, seeded).

    ``protocol="spatial"``: test tiles chosen from the strips' headers (:mod:`.split`); about
    ``max_points`` training points and ``test_points`` (default ``max_points``) test-tile points.
    ``"random"``: one uniform sample, split later by :meth:`Sample.indices`.
    """
    from ..parallel import Executor
    from .split import DEFAULT_BUFFER, DEFAULT_TILE, PROTOCOLS, split_from_strips
    if protocol not in PROTOCOLS:
        raise InputError("--protocol", f"unknown protocol {protocol!r}", f"use one of {', '.join(PROTOCOLS)}")
    paths = [str(p) for p in paths]
    for p in paths:
        check_training_fields(p, need_truth)
    total = sum(LasSource(p).point_count for p in paths)
    fraction = min(1.0, max_points / max(total, 1))
    kw = {}
    if protocol == "spatial":
        grid = split_from_strips(paths, test_size, seed, DEFAULT_TILE if tile is None else tile,
                                 DEFAULT_BUFFER if buffer is None else buffer)
        share = _expected_test_share(paths, grid)
        fraction = min(1.0, max_points / max(total * (1 - share), 1))
        test_fraction = min(1.0, (max_points if test_points is None else test_points) / max(total * share, 1))
        kw = {"tiles": grid.to_dict(), "test_fraction": test_fraction}
    executor = executor or Executor("sync")
    parts = executor.map(collect_strip, list(enumerate(paths)), desc="sampling", unit="strip",
                         specs=[s.to_dict() for s in specs], fraction=fraction, seed=seed,
                         chunk_size=chunk_size, need_truth=need_truth, **kw)
    sample = Sample.concatenate(parts)
    if protocol == "spatial" and not (sample.test.any() and (~sample.test).any()):
        raise InputError("--protocol", "the spatial split left no " + ("test" if not sample.test.any() else "training")
                         + " points with ground truth", "use shorter tiles (--tile) or --protocol random")
    return sample


def _expected_test_share(paths, grid) -> float:
    """The share of all points expected in test tiles (each strip spread evenly along the axis)."""
    boxes, counts = [], []
    for p in paths:
        src = LasSource(p)
        boxes.append([list(src.header.mins[:2]), list(src.header.maxs[:2])])
        counts.append(src.point_count)
    boxes = np.asarray(boxes, np.float64)
    corners = np.stack([boxes[:, [0, 0, 1, 1], 0], boxes[:, [0, 1, 0, 1], 1]], axis=-1)
    s = np.stack([grid.along(c) for c in corners])
    lo, hi = s.min(axis=1), s.max(axis=1)
    span = np.maximum(hi - lo, 1e-9)
    inside = sum(np.clip(np.minimum(hi, (t + 1) * grid.tile) - np.maximum(lo, t * grid.tile), 0, None)
                 for t in grid.test_tiles)
    return float(np.clip((np.asarray(counts) * inside / span).sum() / max(sum(counts), 1), 1e-6, 1.0))


def split(n: int, test_size: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random train/test indices (the paper: 15 % of the ground truth as the test set)."""
    if not 0.0 < test_size < 1.0:
        raise InputError("--test-size", f"{test_size} is not in (0, 1)", "use e.g. 0.15")
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    n_test = max(1, int(round(test_size * n)))
    return np.sort(order[n_test:]), np.sort(order[:n_test])


def evaluate_decision(truth, label, hist, clean, keep, classes=None) -> dict:
    """Summary of one decision on points with ground truth (mIoU, per class, shares)."""
    ev = Evaluation.from_counts(count_labels(truth, clean, hist=hist, keep=keep, original=label), classes)
    orig = Evaluation.from_counts(count_labels(truth, label, hist=hist), classes)
    return {"mean_iou": ev.mean_iou, "iou": ev.iou, "original_mean_iou": orig.mean_iou,
            "removed_share": float(np.mean(~keep)) if len(keep) else 0.0,
            "flipped_share": float(np.mean(keep & (clean != label))) if len(keep) else 0.0,
            "evaluation": ev}


TUNED_CLASS_BALANCE = 0.5   # flip, tuned: sample weights n_c^-0.5 (half-way to fully balanced)


def make_estimator(method: str, n_iter: int, seed: int, threshold: float | None = None, per_class: bool = False,
                   classes=None, action: str = "remove", tuned: bool = False, gt_free: dict | None = None):
    """The estimator of ``method``. ``tuned``: decision rules chosen on the training split for the
    best mean IoU over ``classes`` (per-class removal thresholds; class-weighted flipper with
    per-class offsets) instead of the paper's p = 0.5 and plain argmax."""
    if method == "entropy":
        return EntropyFilter(0.0 if threshold is None else threshold, per_class=per_class, classes=classes)
    if method == "remove":
        return NoiseRemover(n_iter=n_iter, threshold=0.5 if threshold is None else threshold, random_state=seed,
                            tune="per_class" if tuned else None, classes=classes)
    if method == "flip":
        return LabelFlipper(n_iter=n_iter, random_state=seed, tune=tuned, classes=classes,
                            class_balance=TUNED_CLASS_BALANCE if tuned else 0.0)
    if method == "remove-or-flip":
        return RemoveOrFlip(n_iter=n_iter, random_state=seed, tune=tuned, classes=classes,
                            class_balance=TUNED_CLASS_BALANCE)
    if method == "confident":
        return ConfidentCleaner(action=action, random_state=seed)
    if method == "smooth":
        return VoteSmoother(**(gt_free or {}))
    if method == "relabel":
        return ContextRelabeller(random_state=seed, **(gt_free or {}))
    raise InputError("--method", f"unknown method {method!r}",
                     "use entropy, remove, flip, remove-or-flip, confident, smooth or relabel")


def fit_cleaner(method: str, sample: Sample, spec: FeatureSpec, spec_index: int = 0, test_size: float = 0.15,
                seed: int = 0, n_iter: int = 10, classes=None, estimator=None, **kwargs) -> tuple[CleaningModel, dict]:
    """Fit ``method`` on the training split of ``sample`` and score it on both splits.

    Returns (model, report) where report holds ``train`` and ``test`` summaries (see
    :func:`evaluate_decision`, without the Evaluation objects) and method-specific scores.
    The GT-free method uses no truth; it trains on the training split when there is truth to
    score it with (so the test split is out of sample, as confident learning needs), else on every point.
    """
    X = sample.X[spec_index] if method != "entropy" else None
    tr, te = sample.indices(test_size, seed)
    groups = None if sample.group is None else sample.group[tr]
    est = estimator or make_estimator(method, n_iter, seed, classes=classes, **kwargs)
    truth = sample.truth
    gt_free_method = method in ("confident", "smooth", "relabel")
    if not gt_free_method and truth is None:
        raise InputError("training data", "no ground truth", "the learned methods need gt_label")
    if method == "entropy":
        est.fit(sample.hist[tr], truth[tr])
    elif method == "remove":
        est.fit(X[tr], sample.label[tr], truth[tr], groups=groups)
    elif method == "flip":
        est.fit(X[tr], truth[tr], groups=groups)
    elif method == "remove-or-flip":
        if not hasattr(est, "remover_"):
            est.fit(X[tr], sample.label[tr], truth[tr], groups=groups)
        elif est.tune and getattr(est, "thresholds_", None) is None:
            est.tune_from_oof(sample.label[tr], truth[tr])
    elif method in ("smooth", "relabel"):
        # GT-free as well: fitted on the given labels of the training tiles only when there is
        # truth to score against (the test tiles stay out of sample), else on every point.
        fit_idx = tr if truth is not None else np.arange(len(sample))
        kw = {} if sample.group is None else {"groups": sample.group[fit_idx]}
        if method == "relabel":
            kw["hist"] = sample.hist[fit_idx]
        est.fit(X[fit_idx], sample.label[fit_idx], **kw)
    elif method == "confident":
        # Confident learning wants out-of-sample probabilities: when there is truth to score
        # against, the held-out points stay out of the fit (as its out-of-fold points would);
        # without truth every point trains the model.
        fit_idx = tr if truth is not None else np.arange(len(sample))
        est.fit(X[fit_idx], sample.label[fit_idx],
                **({} if sample.group is None else {"groups": sample.group[fit_idx]}))
    input_classes = tuple(int(c) for c in np.unique(sample.label[tr]) if c != VOID)
    out_classes = ()
    if method == "flip":
        out_classes = tuple(int(c) for c in est.classes_)
    elif method == "remove-or-flip":
        out_classes = tuple(int(c) for c in est.flipper_.classes_)
    elif gt_free_method:
        out_classes = tuple(int(c) for c in est.classes_)
        input_classes = tuple(sorted(set(input_classes) | set(out_classes)))
    model = CleaningModel(method, spec, est, input_classes, out_classes,
                          params=_params(est), info={"seed": seed, "test_size": test_size, "points": len(sample),
                                                     "train_points": len(tr), "test_points": len(te),
                                                     "protocol": "random" if sample.test is None else "spatial",
                                                     **({} if sample.split is None else {"tiles": sample.split})})
    report = {}
    if truth is not None:
        for name, idx in (("train", tr), ("test", te)):
            Xi = None if X is None else X[idx]
            clean, keep, action = model.decide(sample.hist[idx], Xi, unknown="keep")
            r = evaluate_decision(truth[idx], sample.label[idx], sample.hist[idx], clean, keep, classes)
            r.update(_method_scores(method, est, Xi, sample.label[idx], truth[idx]))
            report[name] = r
    model.scores = {k: {kk: vv for kk, vv in v.items() if kk != "evaluation"} for k, v in report.items()}
    if hasattr(est, "cv_score_"):
        model.scores["cv_score"] = est.cv_score_
    return model, report


def _params(est) -> dict:
    out = {}
    for name in ("best_params_",):
        if hasattr(est, name):
            out["best"] = getattr(est, name)
    if hasattr(est, "remover_"):
        out["remove"] = est.remover_.best_params_ if hasattr(est.remover_, "best_params_") else {}
        out["flip"] = est.flipper_.best_params_ if hasattr(est.flipper_, "best_params_") else {}
    return out


def _method_scores(method, est, X, label, truth) -> dict:
    from sklearn.metrics import f1_score, roc_auc_score
    out = {}
    if method == "remove" and len(np.unique(label == truth)) == 2:
        out["roc_auc"] = float(roc_auc_score(label == truth, est.label_quality(X)))
    if method == "flip":
        out["f1_weighted"] = float(f1_score(truth, est.predict(X), average="weighted"))
    return out
