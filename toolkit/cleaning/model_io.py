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

from .. import __version__
from ..errors import InputError
from ..io.textfiles import load_json
from ..features import FeatureSpec
from ..histogram import majority_label
from ..io.atomic import check_writable, write_text_atomic
from ..io.las import LasSource, LasWriter
from ..labels import CITYSCAPES
from . import ACTION_FLIP, ACTION_KEEP, ACTION_REMOVE
from .confident import ConfidentCleaner
from .entropy import EntropyFilter
from .learned import LabelFlipper, NoiseRemover, RemoveOrFlip
from .neighbourhood import strip_features

FORMAT = "lt-clean-model"
FORMAT_VERSION = 1
METHODS = ("entropy", "remove", "flip", "remove-or-flip", "confident")
ROLES = {"entropy": (), "remove": ("remove",), "flip": ("flip",), "remove-or-flip": ("remove", "flip"),
         "confident": ("confident",)}
VOID = 255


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
    def decide(self, hist: np.ndarray, X: np.ndarray | None, unknown: str = "error", where: str = "points"):
        """(clean_label, keep, action) for points with histograms ``hist`` and features ``X``.

        ``unknown``: what to do with points whose majority label the model never saw in
        training: "error" (default), "keep" them as they are, or "remove" them.
        """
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
            clean, keep, action = self.estimator.decide(hist, label)
        else:
            if X is None or X.shape[1] != len(self.features):
                raise InputError(where, "feature matrix does not match the model", "compute the model's features")
            clean, keep, action = self.estimator.decide(X, label)
        # Points without any class vote have no label to clean: they stay as they are.
        none = label == VOID
        if none.any():
            clean = np.where(none, VOID, clean)
            keep = keep | none
            action = np.where(none, ACTION_KEEP, action)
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
    spec = FeatureSpec.from_dict(side.get("feature_spec", {}))
    if method != "entropy" and list(spec.names()) != list(side.get("features", [])):
        raise InputError(path, "feature list does not match the feature spec", "the sidecar was edited; retrain")
    for key in ("input_classes", "classes"):
        bad = [c for c in side.get(key, []) if not (isinstance(c, int) and 0 <= c < 19)]
        if bad:
            raise InputError(path, f"{key} {bad} are not trainIds 0..18", "the sidecar is corrupt; retrain")
    boosters = {}
    for role in ROLES[method]:
        name = side.get("boosters", {}).get(role)
        bpath = path.with_name(name) if name else None
        if bpath is None or not bpath.is_file():
            raise InputError(path, f"LightGBM model for {role!r} not found ({bpath})", "copy it next to the sidecar")
        try:
            boosters[role] = lightgbm.Booster(model_str=bpath.read_text(encoding="utf-8"))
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
    else:
        est = ConfidentCleaner.from_booster(boosters["confident"], classes, d.get("thresholds", []),
                                            d.get("action", "remove"))
        if len(est.thresholds_) != len(est.classes_):
            raise InputError(path, "confident thresholds do not match the classes", "retrain")
    return CleaningModel(method, spec, est, tuple(side.get("input_classes", [])), classes,
                         side.get("params", {}), side.get("scores", {}), side.get("info", {}))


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
                unknown: str = "error") -> dict:
    """Clean one strip: ``item = (input path, output path)``; returns a small summary."""
    src_path, out_path = Path(item[0]), Path(item[1])
    check_writable(out_path, overwrite)
    model = _load_model_cached(str(Path(model_path).resolve()), *_stamp(model_path))
    spec = model.spec
    counts = np.zeros(3, np.int64)
    n = 0
    src = LasSource(src_path)
    if model.method == "entropy":
        blocks = ((pc, None) for pc in src.chunks(chunk_size))
    else:
        blocks = strip_features(src_path, spec, chunk_size)
    with LasWriter(out_path, overwrite=overwrite, crs=src.crs, classification_from="clean_label") as writer:
        for pc, X in blocks:
            if model.method == "entropy" and not all(f in pc for f in CITYSCAPES.field_names):
                raise InputError(src_path, "no label histogram (hist_* fields)", "run lt-transfer first")
            clean, keep, action = model.decide(pc.histogram(), X, unknown=unknown, where=str(src_path))
            writer.write(pc.with_fields(clean_label=clean, keep=keep.astype(np.uint8), clean_action=action))
            counts += np.bincount(action, minlength=3)[:3]
            n += len(pc)
    return {"strip": str(src_path), "out": str(out_path), "points": n, "unchanged": int(counts[ACTION_KEEP]),
            "flipped": int(counts[ACTION_FLIP]), "removed": int(counts[ACTION_REMOVE])}
