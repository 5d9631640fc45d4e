"""Cleaning models on disk: LightGBM text files plus one JSON sidecar, and applying them to strips.

``<prefix>.json`` names the method, the feature columns (and the :class:`FeatureSpec` that makes
them), the classes, the decision parameters, the hyper-parameters, the train/test scores, seeds
and versions; each LightGBM model is ``<prefix>.<role>.txt`` (``Booster.model_to_string``).
Nothing is pickled. :func:`apply_strip` is a pure function over one strip (map it over strips):
it streams the strip in chunks and writes it again with ``clean_label``, ``keep`` and
``clean_action`` (0 keep, 1 flip, 2 remove).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import InputError
from ..io.textfiles import load_json
from ..features import FeatureSpec
from ..histogram import majority_label
from ..io.atomic import check_writable, write_text_atomic
from ..io.las import LasSource, LasWriter
from ..io.names import name_problem
from ..labels import CITYSCAPES, VOID_TRAIN_ID as VOID
from .base import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .confident import ConfidentCleaner
from .entropy import EntropyFilter
from .gtfree import ContextRelabeller, VoteSmoother
from .learned import LabelFlipper, NoiseRemover, RemoveOrFlip
from .neighbourhood import strip_features

FORMAT = "lt-clean-model"
FORMAT_VERSION = 1
METHODS = ("entropy", "remove", "flip", "remove-or-flip", "confident", "smooth", "relabel")
ROLES = {"entropy": (), "remove": ("remove",), "flip": ("flip",), "remove-or-flip": ("remove", "flip"),
         "confident": ("confident",), "smooth": (), "relabel": ("context",)}
GT_FREE = ("confident", "smooth", "relabel")   # methods that never read a truth field


@dataclass
class CleaningModel:
    """A fitted cleaner with everything needed to apply it (see module docstring)."""

    method: str
    spec: FeatureSpec
    estimator: object
    input_classes: tuple[int, ...]             # majority labels seen in training
    classes: tuple[int, ...] = ()              # output classes (flip / confident)
    params: dict = field(default_factory=dict)
    scores: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)   # seeds, data, anything worth recording

    @property
    def features(self) -> tuple[str, ...]:
        return self.spec.names() if self.method != "entropy" else ()

    # -- deciding -------------------------------------------------------------------------------
    def decide(self, hist: np.ndarray, X: np.ndarray | None, unknown: str = "error", where: str = "points",
               guard: str = "none"):
        """(clean_label, keep, action) for points with histograms ``hist`` and features ``X``.

        ``unknown``: what to do with points whose majority label the model never saw in
        training: "error" (default), "keep" them as they are, or "remove" them.
        ``guard``: "things" never flips or removes a unanimous thing-class vote
        (:func:`guarded_points`: a point whose every vote is person, rider, car, ... keeps that
        label); "strict" also never flips a point to a thing class it got no vote for; "auto":
        "strict" where these points' features are far from the training data (:meth:`auto_guard`),
        else none; "none" (default): the model decides every point (:func:`guard_decisions`).
        """
        if guard not in GUARDS:
            raise InputError("--guard", f"unknown guard {guard!r}", f"use one of {', '.join(GUARDS)}")
        if guard == "auto":
            guard = self.auto_guard(hist, X)
        label = majority_label(hist)
        known = np.isin(label, np.asarray(self.input_classes, np.uint8)) | (label == VOID)
        if not known.all():
            ids = np.unique(label[~known])[:8].tolist()
            names = [CITYSCAPES.names[i] for i in ids]
            if unknown == "error":
                raise InputError(where, f"class ids {ids} ({', '.join(names)}) are unknown to the model "
                                 f"(it was trained on {list(self.input_classes)})",
                                 "retrain on ground truth that has those classes, or pass --unknown keep/remove")
            if unknown not in ("keep", "remove"):
                raise InputError("--unknown", f"unknown policy {unknown!r}", "use error, keep or remove")
        if self.method == "entropy":
            X = None    # its features are the histograms
        elif X is None or X.shape[1] != len(self.features):
            raise InputError(where, "feature matrix does not match the model", "compute the model's features")
        clean, keep, action = self.estimator.decide(X, label, hist=hist)
        # Points without any class vote have no label to clean: they stay as they are.
        none = label == VOID
        if none.any():
            clean = np.where(none, VOID, clean)
            keep = keep | none
            action = np.where(none, ACTION_KEEP, action)
        if guard != "none":
            clean, keep, action = guard_decisions(hist, label, clean, keep, action, guard)
        if not known.all():
            if unknown == "keep":
                clean = np.where(known, clean, label)
                keep = keep | ~known
                action = np.where(known, action, ACTION_KEEP)
            else:
                clean = np.where(known, clean, VOID)
                keep = keep & known
                action = np.where(known, action, ACTION_REMOVE)
        return clean.astype(np.uint8), keep.astype(bool), action.astype(np.uint8)

    def auto_guard(self, hist: np.ndarray, X: np.ndarray | None) -> str:
        """``AUTO_GUARD`` when the voted points' features lie far from the training profile (a
        feature's total-variation distance above ``DOMAIN_WARN``), else "none" (also for a model
        without a profile: nothing to compare with)."""
        profile = self.info.get("feature_profile") if isinstance(self.info, dict) else None
        if not profile or X is None or not len(X):
            return "none"
        voted = majority_label(hist) != VOID
        far = domain_warning(profile, domain_counts(profile, X[voted], self.features), "")
        return AUTO_GUARD if far else "none"

    # -- saving ---------------------------------------------------------------------------------
    def boosters(self) -> dict:
        e = self.estimator
        if self.method == "remove":
            return {"remove": e.booster_}
        if self.method == "flip":
            return {"flip": e.booster_}
        if self.method == "remove-or-flip":
            return {"remove": e.remover_.booster_, "flip": e.flipper_.booster_}
        if self.method == "confident":
            return {"confident": e.booster_}
        if self.method == "relabel":
            return {"context": e.booster_}
        return {}

    def decision(self) -> dict:
        e = self.estimator
        if self.method == "entropy":
            return {"threshold": float(e.threshold), "per_class": bool(e.per_class),
                    "filtered_classes": [int(c) for c in getattr(e, "filtered_classes_", range(19))]}
        if self.method == "remove":
            out = {"threshold": float(e.threshold)}
            if getattr(e, "thresholds_", None) is not None:   # tuned: one per majority class (trainId)
                out["thresholds"] = [float(t) for t in e.thresholds_]
            return out
        if self.method == "flip":
            b = getattr(e, "bias_", None)
            return {} if b is None else {"bias": [float(v) for v in b]}
        if self.method == "remove-or-flip":
            out = {"keep_threshold": float(e.keep_threshold), "flip_threshold": float(e.flip_threshold)}
            if getattr(e, "thresholds_", None) is not None:
                out["thresholds"] = [float(t) for t in e.thresholds_]
            b = getattr(e.flipper_, "bias_", None)
            if b is not None:
                out["bias"] = [float(v) for v in b]
            return out
        if self.method == "confident":
            return {"action": e.action, "thresholds": [float(t) for t in e.thresholds_]}
        if self.method == "smooth":
            return {"self_weight": float(e.self_weight)}
        if self.method == "relabel":
            return {"beta": float(e.beta), "eps": float(e.eps), "rounds": int(e.rounds)}
        return {}

    def save(self, prefix, overwrite: bool = False) -> Path:
        """Write ``<prefix>.json`` and ``<prefix>.<role>.txt``; returns the JSON path."""
        prefix = Path(prefix)
        if prefix.suffix == ".json":
            prefix = prefix.with_suffix("")
        json_path = prefix.with_name(prefix.name + ".json")
        boosters = self.boosters()
        paths = {role: prefix.with_name(f"{prefix.name}.{role}.txt") for role in boosters}
        for p in [json_path, *paths.values()]:
            check_writable(p, overwrite)
        import lightgbm
        for role, b in boosters.items():
            write_text_atomic(paths[role], b.model_to_string(), overwrite=True)
        side = {
            "format": FORMAT, "format_version": FORMAT_VERSION, "method": self.method,
            "label_set": CITYSCAPES.name, "features": list(self.features), "feature_spec": self.spec.to_dict(),
            "input_classes": [int(c) for c in self.input_classes], "classes": [int(c) for c in self.classes],
            "boosters": {role: p.name for role, p in paths.items()}, "decision": self.decision(),
            "params": _jsonable(self.params), "scores": _jsonable(self.scores), "info": _jsonable(self.info),
            "versions": {"toolkit": __version__, "lightgbm": lightgbm.__version__},
        }
        write_text_atomic(json_path, json.dumps(side, indent=1), overwrite=True)
        return json_path


GUARDS = ("none", "things", "strict", "auto")
#: The guard "auto" takes on input far from the training data (docs/results/cleaning_real.md).
AUTO_GUARD = "strict"


def guard_decisions(hist, label, clean, keep, action, guard: str):
    """``(clean, keep, action)`` with the decisions ``guard`` forbids undone (the majority label
    kept): "things" — any flip or removal of a unanimous thing-class vote (:func:`guarded_points`);
    "strict" — also a flip to a thing class the point got no vote for."""
    from ..transfer.core import THING_CLASSES
    held = guarded_points(hist) & (action != ACTION_KEEP)
    if guard == "strict":
        things = np.array([CITYSCAPES.index(n) for n in THING_CLASSES], np.int64)
        target = np.minimum(clean.astype(np.int64), hist.shape[1] - 1)
        unvoted = hist[np.arange(len(hist)), target] == 0
        held |= (action == ACTION_FLIP) & np.isin(clean, things) & unvoted
    if not held.any():
        return clean, keep, action
    return (np.where(held, label, clean).astype(np.uint8), keep | held,
            np.where(held, ACTION_KEEP, action).astype(np.uint8))


def guarded_points(hist: np.ndarray) -> np.ndarray:
    """Points whose votes are unanimous for a thing class (Cityscapes' person, rider, car, truck,
    bus, train, motorcycle, bicycle): the votes the guard never lets a cleaner flip.

    After the transfer's vote filters a thing-class vote on a real frame is one the segmentation
    was confident of (``--min-confidence``) away from an object edge (``--bleed-px``); a model
    trained on simulated streets, where such votes come from many views, cannot judge one that
    comes from a single camera (docs/results/cleaning_real.md).

    >>> h = np.zeros((3, 20), np.uint16); h[0, 13] = 2; h[1, 13] = 1; h[1, 0] = 1; h[2, 0] = 3
    >>> guarded_points(h).tolist()
    [True, False, False]
    """
    from ..transfer.core import THING_CLASSES
    hist = np.asarray(hist)
    things = np.array([CITYSCAPES.index(n) for n in THING_CLASSES], np.int64)
    total = hist[:, :19].sum(axis=1)
    return (total > 0) & (hist[:, things].max(axis=1) == total)


# -- the training feature profile and the domain check ------------------------------------------

PROFILE_LEVELS = 21          # quantile levels 0, 5, ..., 100 % whose distinct values are the bin edges
#: A feature is out of domain when the total-variation distance between the input's and the
#: training's binned distributions exceeds this (0: the same distribution, 1: disjoint).
DOMAIN_WARN = 0.5


def feature_profile(X: np.ndarray, names) -> dict:
    """Per feature column the training distribution as a histogram over its own quantiles
    (``edges``: the distinct values of the 0, 5, ..., 100 % quantiles; ``share``: the training
    rows per bin of :func:`_bins`), saved in a model's ``info["feature_profile"]`` for the
    domain check (:func:`domain_counts`, :func:`domain_distances`)."""
    X = np.asarray(X, np.float64)
    feats = {}
    for j, n in enumerate(names):
        col = X[:, j]
        edges = np.unique(np.quantile(col, np.linspace(0, 1, PROFILE_LEVELS))) if len(col) else np.zeros(1)
        counts = np.bincount(_bins(edges, col), minlength=len(edges) + 1)
        feats[str(n)] = {"edges": [float(e) for e in edges],
                         "share": [float(c) / max(len(col), 1) for c in counts]}
    return {"rows": int(len(X)), "features": feats}


def _bins(edges, values) -> np.ndarray:
    """Bin of each value: 0 below the first edge, k for [edge k-1, edge k), the last from the
    last edge on (a value equal to an edge starts that edge's bin, so a discrete value that
    holds many training rows keeps its own bin)."""
    return np.searchsorted(np.asarray(edges, np.float64), np.asarray(values, np.float64), side="right")


def domain_counts(profile: dict | None, X: np.ndarray | None, names) -> dict:
    """{feature: input rows per training bin} of a block of rows (additive over blocks)."""
    if not profile or X is None:
        return {}
    out = {}
    for j, n in enumerate(names):
        f = profile.get("features", {}).get(n)
        if not f or "edges" not in f:
            continue
        out[n] = np.bincount(_bins(f["edges"], X[:, j]), minlength=len(f["edges"]) + 1).tolist()
    return out


def domain_distances(profile: dict | None, counts: dict) -> dict:
    """{feature: total-variation distance between the input's counts and the training shares}."""
    out = {}
    for n, c in counts.items():
        f = (profile or {}).get("features", {}).get(n)
        c = np.asarray(c, np.float64)
        if not f or c.sum() == 0 or len(f["share"]) != len(c):
            continue
        out[n] = float(0.5 * np.abs(c / c.sum() - np.asarray(f["share"])).sum())
    return out


def domain_warning(profile: dict | None, counts: dict, where: str) -> str | None:
    """One line naming the features whose input distribution is farther than ``DOMAIN_WARN``
    (total variation) from the training one (None: in domain, or a model without a profile)."""
    far = sorted(((d, k) for k, d in domain_distances(profile, counts).items() if d > DOMAIN_WARN), reverse=True)
    if not far:
        return None
    text = ", ".join(f"{k} {d:.2f}" for d, k in far[:4]) + (f" and {len(far) - 4} more" if len(far) > 4 else "")
    return (f"{where}: the input's features are far from the model's training data (total-variation distance "
            f"{text}; 0 = same distribution, 1 = disjoint): its decisions here are extrapolation; check them "
            f"against truth, keep --guard on, or use a GT-free cleaner (lt-clean smooth)")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def load_model(path) -> CleaningModel:
    """Read a model from its JSON sidecar (``<prefix>.json``; the prefix alone works too)."""
    import lightgbm
    path = Path(path)
    if path.suffix != ".json":
        path = path.with_name(path.name + ".json")
    side = load_json(path, "model sidecar", "pass the .json written by `lt-clean train`",
                     "pass the .json written by `lt-clean train`")
    check_sidecar_types(side, path)
    if side.get("format") != FORMAT:
        raise InputError(path, "not a cleaning model sidecar", "pass the .json written by `lt-clean train`")
    if int(side.get("format_version", 0)) > FORMAT_VERSION:
        raise InputError(path, f"format version {side['format_version']} is newer than this toolkit's",
                         "upgrade the toolkit")
    method = side.get("method")
    if method not in METHODS:
        raise InputError(path, f"unknown method {method!r}", f"use one of {', '.join(METHODS)}")
    if side.get("label_set") != CITYSCAPES.name:
        raise InputError(path, f"label set {side.get('label_set')!r} is not {CITYSCAPES.name!r}", "retrain the model")
    try:
        spec = FeatureSpec.from_dict(side.get("feature_spec", {}))
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(path, f"feature_spec is not valid ({type(exc).__name__})", "the sidecar was edited; retrain") from None
    if method != "entropy" and list(spec.names()) != list(side.get("features", [])):
        raise InputError(path, "feature list does not match the feature spec", "the sidecar was edited; retrain")
    for key in ("input_classes", "classes"):
        bad = [c for c in side.get(key, []) if not (isinstance(c, int) and 0 <= c < 19)]
        if bad:
            raise InputError(path, f"{key} {bad} are not trainIds 0..18", "the sidecar is corrupt; retrain")
    boosters = {}
    for role in ROLES[method]:
        name = side.get("boosters", {}).get(role)
        if name is not None:
            problem = name_problem(name)
            if problem:
                raise InputError(f"{path}: boosters.{role}", f"booster file name {problem}",
                                 "name the LightGBM file relative to the sidecar (a plain file name beside it)")
        bpath = path.with_name(name) if name else None
        if bpath is None or not bpath.is_file():
            raise InputError(path, f"LightGBM model for {role!r} not found ({bpath})", "copy it next to the sidecar")
        try:
            text = bpath.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise InputError(bpath, "not a LightGBM text model (not UTF-8 text)", "retrain or copy it again") from None
        # LightGBM's own parser aborts the process (segfault, exit 139) on some damaged files:
        # the text format is checked here first.
        trees = check_lightgbm_text(text, str(bpath))
        try:
            boosters[role] = lightgbm.Booster(model_str=trees)
        except Exception as exc:
            raise InputError(bpath, f"not a LightGBM text model ({str(exc)[:120]})", "retrain or copy it again") from None
        if boosters[role].num_feature() != len(spec.names()):
            raise InputError(bpath, f"model has {boosters[role].num_feature()} features, the sidecar lists "
                             f"{len(spec.names())}", "the files do not belong together; retrain")
    d = side.get("decision", {})
    classes = tuple(side.get("classes", []))
    if method == "entropy":
        est = EntropyFilter(d.get("threshold", 0.0), d.get("per_class", False))
        est.filtered_classes_ = np.asarray(d.get("filtered_classes", list(range(19))), np.uint8)
    elif method == "remove":
        est = NoiseRemover.from_booster(boosters["remove"], d.get("threshold", 0.5), d.get("thresholds"))
    elif method == "flip":
        est = LabelFlipper.from_booster(boosters["flip"], classes, d.get("bias"))
    elif method == "remove-or-flip":
        est = RemoveOrFlip.from_models(NoiseRemover.from_booster(boosters["remove"]),
                                       LabelFlipper.from_booster(boosters["flip"], classes, d.get("bias")),
                                       d.get("keep_threshold", 0.5), d.get("flip_threshold", 0.5),
                                       thresholds=d.get("thresholds"))
    elif method == "smooth":
        est = VoteSmoother(d.get("self_weight", 0.5))
        est.classes_ = np.arange(19, dtype=np.uint8)
    elif method == "relabel":
        est = ContextRelabeller.from_booster(boosters["context"], classes, d.get("beta", 1.0), d.get("eps", 0.05),
                                             int(d.get("rounds", 1)))
    else:
        est = ConfidentCleaner.from_booster(boosters["confident"], classes, d.get("thresholds", []),
                                            d.get("action", "remove"))
        if len(est.thresholds_) != len(est.classes_):
            raise InputError(path, "confident thresholds do not match the classes", "retrain")
    return CleaningModel(method, spec, est, tuple(side.get("input_classes", [])), classes,
                         side.get("params", {}), side.get("scores", {}), side.get("info", {}))


def check_sidecar_types(side, path) -> None:
    """The sidecar's shape: a JSON object whose tables are tables and lists lists (else exit 2, not a crash)."""
    if not isinstance(side, dict):
        raise InputError(path, f"the sidecar is a JSON {type(side).__name__}, not an object",
                         "pass the .json written by `lt-clean train`")
    kinds = {"boosters": dict, "decision": dict, "feature_spec": dict, "params": dict, "scores": dict, "info": dict,
             "input_classes": list, "classes": list, "features": list}
    for key, kind in kinds.items():
        if key in side and not isinstance(side[key], kind):
            raise InputError(f"{path}: {key}", f"expected a JSON {'object' if kind is dict else 'array'}, "
                             f"got {type(side[key]).__name__}", "the sidecar was edited; retrain or restore it")
    for key in ("format_version",):
        if key in side and (not isinstance(side[key], int) or isinstance(side[key], bool)):
            raise InputError(f"{path}: {key}", f"expected an integer, got {side[key]!r}", "restore the sidecar")
    d = side.get("decision", {})
    for key, value in d.items():
        vals = value if isinstance(value, list) else [value]
        if key != "action" and not all(isinstance(v, (int, float)) and not isinstance(v, bool) or
                                       (key == "per_class" and isinstance(v, bool)) for v in vals):
            raise InputError(f"{path}: decision.{key}", f"expected numbers, got {value!r}", "restore the sidecar; retrain")
        if key != "action" and key != "per_class" and not all(np.isfinite(float(v)) for v in vals):
            raise InputError(f"{path}: decision.{key}", "holds a non-finite number", "restore the sidecar; retrain")


_TREE_ARRAYS = ("split_feature", "threshold", "decision_type", "left_child", "right_child")


def check_lightgbm_text(text: str, where: str) -> str:
    """Structure of a LightGBM text model before LightGBM parses it: header keys, tree count and
    sizes, each tree's arrays complete and in range, the end marker. Raises :class:`InputError`.

    Returns the part LightGBM needs to predict — the header and the trees up to ``end of trees`` —
    without the trailing feature importances and training parameters: LightGBM 4 aborts the
    process on a parameters section that is cut short, and prediction does not read it."""
    fix = "the model file is truncated or damaged; copy it again or retrain (lt-clean train)"

    def bad(what):
        raise InputError(where, f"not a complete LightGBM text model: {what}", fix)

    if not text.startswith("tree\n"):
        bad("it does not start with the line 'tree'")
    end = text.find("\nend of trees")
    if end < 0:
        bad("no 'end of trees' line (the file is cut short)")
    first = text.find("\nTree=")
    head_end = first if 0 <= first < end else end
    header = dict(line.split("=", 1) for line in text[:head_end].splitlines()[1:] if "=" in line)
    for key in ("version", "num_class", "num_tree_per_iteration", "max_feature_idx", "feature_names"):
        if key not in header:
            bad(f"header key {key!r} missing")
    try:
        max_feature = int(header["max_feature_idx"])
        per_iter = int(header["num_tree_per_iteration"])
        sizes = [int(v) for v in header["tree_sizes"].split()] if "tree_sizes" in header else None
    except ValueError:
        bad("a header number is not an integer")
    if max_feature < 0 or per_iter < 1 or len(header["feature_names"].split()) != max_feature + 1:
        bad("header feature count does not match feature_names")
    body = text[head_end + 1:end + 1] if first >= 0 and first < end else ""
    blocks = body.split("Tree=")[1:] if body else []
    if sizes is not None:
        if len(sizes) != len(blocks):
            bad(f"tree_sizes lists {len(sizes)} trees, the file holds {len(blocks)}")
        for i, (size, block) in enumerate(zip(sizes, blocks)):
            if len(("Tree=" + block).encode("utf-8")) != size:
                bad(f"tree {i} has {len(('Tree=' + block).encode('utf-8'))} bytes, tree_sizes says {size}")
    if len(blocks) % per_iter:
        bad(f"{len(blocks)} trees are not a multiple of num_tree_per_iteration={per_iter}")
    for i, block in enumerate(blocks):
        lines = block.splitlines()
        if not lines or lines[0].strip() != str(i):
            bad(f"tree {i} is out of order or unnamed")
        t = dict(line.split("=", 1) for line in lines[1:] if "=" in line)
        # LightGBM parses the trees in parallel threads, where any format error aborts the whole
        # process: every key and array length its Tree parser demands is checked here.
        for key in ("num_leaves", "num_cat", "leaf_value"):
            if key not in t:
                bad(f"tree {i}: {key} missing")
        if t.get("is_linear", "0").strip() not in ("0", ""):
            bad(f"tree {i}: linear trees (is_linear) are not used by lt-clean models")
        try:
            leaves = int(t.get("num_leaves", ""))
            n_cat = int(t.get("num_cat", "0"))
            arrays = {k: t.get(k, "").split() for k in _TREE_ARRAYS + ("leaf_value",)}
            leaf_value = [float(v) for v in arrays["leaf_value"]]
        except ValueError:
            bad(f"tree {i}: num_leaves, num_cat or leaf_value is not a number")
        if leaves < 1 or len(leaf_value) != leaves or n_cat < 0:
            bad(f"tree {i}: {len(leaf_value)} leaf values for num_leaves={leaves}")
        for key, n in (("leaf_weight", leaves), ("leaf_count", leaves), ("split_gain", leaves - 1),
                       ("internal_value", leaves - 1), ("internal_weight", leaves - 1),
                       ("internal_count", leaves - 1)):
            if key in t and leaves > 1 and len(t[key].split()) != n:
                bad(f"tree {i}: {key} has {len(t[key].split())} entries, need {n}")
            if key in t:
                try:
                    [float(v) for v in t[key].split()]
                except ValueError:
                    bad(f"tree {i}: {key} holds a non-number")
        if "shrinkage" in t:
            try:
                float(t["shrinkage"])
            except ValueError:
                bad(f"tree {i}: shrinkage is not a number")
        if any(line.strip() and "=" not in line for line in lines[1:]):
            bad(f"tree {i}: a line is not key=value")
        if leaves == 1:
            continue
        for key in _TREE_ARRAYS + ("split_gain", "internal_value", "internal_weight", "internal_count",
                                   "leaf_weight", "leaf_count", "shrinkage"):
            if key not in t:
                bad(f"tree {i}: {key} missing")
        for key in _TREE_ARRAYS:
            if len(arrays[key]) != leaves - 1:
                bad(f"tree {i}: {key} has {len(arrays[key])} entries, need {leaves - 1}")
        try:
            feats = [int(v) for v in arrays["split_feature"]]
            kids = [int(v) for v in arrays["left_child"] + arrays["right_child"]]
            [float(v) for v in arrays["threshold"]]
            [int(v) for v in arrays["decision_type"]]
        except ValueError:
            bad(f"tree {i}: a split array holds a non-number")
        if any(f < 0 or f > max_feature for f in feats):
            bad(f"tree {i}: a split feature lies outside 0..{max_feature}")
        if any(k >= leaves - 1 or k < -leaves for k in kids):
            bad(f"tree {i}: a child index lies outside the tree")
        if n_cat:
            try:
                bounds = [int(v) for v in t.get("cat_boundaries", "").split()]
                cats = t.get("cat_threshold", "").split()
            except ValueError:
                bad(f"tree {i}: cat_boundaries is not a list of integers")
            if len(bounds) != n_cat + 1 or not bounds or bounds[-1] != len(cats):
                bad(f"tree {i}: categorical split tables are incomplete")
    return text[:end + len("\nend of trees\n")]


def _stamp(model_path) -> tuple:
    """(mtime, size) of the sidecar and its boosters: a changed file is read again."""
    p = Path(model_path)
    p = p if p.suffix == ".json" else p.with_name(p.name + ".json")
    files = [p] + sorted(p.parent.glob(p.stem + ".*.txt"))
    return tuple((f.stat().st_mtime_ns, f.stat().st_size) for f in files if f.is_file())


@functools.lru_cache(maxsize=4)
def _load_model_cached(model_path: str, *stamp) -> CleaningModel:
    # A worker applies one model to many strips: parse the trees (dump_model) once per process.
    return load_model(model_path)


def apply_strip(item: tuple[str, str], model_path: str, chunk_size: int = 1_000_000, overwrite: bool = False,
                unknown: str = "error", creation_date=None, guard: str = "none") -> dict:
    """Clean one strip: ``item = (input path, output path)``; returns a small summary (with
    ``domain``: per feature the decided points per bin of the training profile, :func:`domain_counts`).
    ``creation_date`` (a ``datetime.date``) goes into the LAS header (None: the writer's default);
    ``guard``: see :meth:`CleaningModel.decide`."""
    src_path, out_path = Path(item[0]), Path(item[1])
    check_writable(out_path, overwrite)
    model = _load_model_cached(str(Path(model_path).resolve()), *_stamp(model_path))
    spec = model.spec
    counts = np.zeros(3, np.int64)
    n = 0
    profile = model.info.get("feature_profile") if isinstance(model.info, dict) else None
    rows: dict = {}       # per feature: decided points per bin of the training profile
    decided = 0
    src = LasSource(src_path)
    if model.method == "entropy":
        blocks = ((pc, None) for pc in src.chunks(chunk_size))
    else:
        blocks = strip_features(src_path, spec, chunk_size)
    with LasWriter(out_path, overwrite=overwrite, crs=src.crs, classification_from="clean_label",
                   creation_date=creation_date) as writer:
        for pc, X in blocks:
            if model.method == "entropy" and not all(f in pc for f in CITYSCAPES.field_names):
                raise InputError(src_path, "no label histogram (hist_* fields)", "run lt-transfer first")
            hist = pc.histogram()
            clean, keep, action = model.decide(hist, X, unknown=unknown, where=str(src_path), guard=guard)
            writer.write(pc.with_fields(clean_label=clean, keep=keep.astype(np.uint8), clean_action=action))
            counts += np.bincount(action, minlength=3)[:3]
            n += len(pc)
            voted = majority_label(hist) != VOID     # the points a cleaner decides on
            for k, v in domain_counts(profile, None if X is None else X[voted], model.features).items():
                rows[k] = (np.asarray(rows[k]) + v).tolist() if k in rows else v
            decided += int(voted.sum())
    return {"strip": str(src_path), "out": str(out_path), "points": n, "unchanged": int(counts[ACTION_KEEP]),
            "flipped": int(counts[ACTION_FLIP]), "removed": int(counts[ACTION_REMOVE]), "domain": rows,
            "decided": decided}
