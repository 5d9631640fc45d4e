"""The cleaning stage as four library calls, each with one options object (what lt-clean runs).

* :func:`train` — sample strips with ground truth (or without, for the GT-free methods), fit one
  method, save it as ``<out>.json`` + ``<out>.<role>.txt`` (``TrainOptions``);
* :func:`apply` — clean every point of the strips with a saved model, strips written again under
  ``out`` with ``clean_label``, ``keep`` and ``clean_action`` (``ApplyOptions``);
* :func:`table` — the paper's Table 1 layout over every method (``TableOptions``);
* :func:`calibrate` — our untouched transfer next to the paper's starting point (``CalibrateOptions``).

Each returns a frozen report whose ``lines()`` are what ``lt-clean`` prints. The executor is the
caller's (None: in-process); an executor that is not open yet is opened for the call and closed
after it, so every map of one call shares one cluster.

>>> from toolkit.options import default_of
>>> default_of(TrainOptions, "method"), default_of(TableOptions, "protocol")
('remove', 'both')
>>> TrainOptions(method="smooth").feature_spec(has_v=True).names()[:2]
('nb_h_road', 'nb_h_sidewalk')
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..features import FeatureSpec
from ..histogram import majority_label
from ..io.atomic import check_writable, write_text_atomic
from ..io.las import LasSource
from ..io.lock import output_lock
from ..io.strips import find_strips, output_path
from ..labels import CITYSCAPES
from ..labels import VOID_TRAIN_ID as VOID
from ..metrics import Evaluation, sum_counts
from ..parallel import Executor

METHODS = ("entropy", "remove", "flip", "remove-or-flip", "confident", "smooth", "relabel")
GT_FREE = ("confident", "smooth", "relabel")   # methods that never read a truth field
LEARNED = ("remove", "flip", "remove-or-flip")


# -- options ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainOptions:
    """Options of :func:`train`.

    method: entropy | remove | flip | remove-or-flip | confident | smooth | relabel.
    v_norm: use the campaign occupancy v_norm as a feature (strips must have it; not for entropy).
    neighbourhood / geometry: add neighbourhood features / local shape features (normal,
    linearity, planarity, height above the local ground) to a learned method's columns.
    cell: the neighbourhood voxel edge [m] (3 x 3 x 3 voxels).
    threshold: entropy: the largest entropy [bits] kept (None: 0); remove: the smallest
    probability kept (None: 0.5). per_class: entropy only where it raised the training IoU.
    tuned: remove / flip / remove-or-flip with derived histogram features and decision rules
    chosen on the training split. action: confident: remove or flip the issues.
    max_points: sampled points at most. test_size: held-out share. protocol: spatial (whole
    tiles along the street; tile, buffer, test_points) or random (the paper's).
    n_iter: random-search candidates (0: fixed defaults). seed: sampling, split, search, LightGBM.
    classes: classes of the mean IoU (None: the paper's 14). chunk_size: points per block.
    dask: remove / flip with lightgbm's Dask estimator over the executor's cluster (max_points 0:
    every ground-truth point), its search on at most search_points in-process.
    """

    method: str = "remove"
    v_norm: bool = True
    neighbourhood: bool = False
    geometry: bool = False
    cell: float = 0.5
    threshold: float | None = None
    per_class: bool = False
    tuned: bool = False
    action: str = "remove"
    max_points: int = 200_000
    test_size: float = 0.15
    protocol: str = "spatial"
    tile: float | None = None
    buffer: float | None = None
    test_points: int | None = None
    n_iter: int = 10
    seed: int = 0
    classes: tuple[str, ...] | None = None
    chunk_size: int = 1_000_000
    dask: bool = False
    search_points: int = 200_000

    def feature_spec(self, has_v: bool) -> FeatureSpec:
        """The columns this method is trained on (``has_v``: the strips carry v_norm)."""
        use_v = self.v_norm and has_v and self.method != "entropy"
        if self.method in ("confident", "relabel"):
            return FeatureSpec(histogram=False, v_norm=use_v, neighbourhood=True, cell=self.cell, exclude_self=True,
                               geometry=self.geometry)
        if self.method == "smooth":
            return FeatureSpec(histogram=False, n_views=False, entropy=False, v_norm=False, neighbourhood=True,
                               cell=self.cell, exclude_self=True)
        return FeatureSpec(v_norm=use_v, neighbourhood=self.neighbourhood, cell=self.cell, geometry=self.geometry,
                           derived=self.tuned and self.method in LEARNED)


@dataclass(frozen=True)
class ApplyOptions:
    """Options of :func:`apply`. unknown: points whose majority class the model never saw —
    error (refused before anything is written), keep them, or remove them. guard: ``things``
    never flips or removes a point whose votes are unanimous for a thing class (person, rider,
    car, truck, bus, train, motorcycle, bicycle; :func:`~.model_io.guarded_points`), ``strict``
    also never flips a point to a thing class it got no vote for, ``auto`` (default) is ``strict``
    on a block of points whose features lie far from the model's training data (the domain
    check) and ``none`` elsewhere, ``none`` lets the model decide every point
    (docs/results/cleaning_real.md)."""

    unknown: str = "error"
    chunk_size: int = 1_000_000
    guard: str = "auto"


@dataclass(frozen=True)
class TableOptions:
    """Options of :func:`table` (see :mod:`.table1`). protocol: both | spatial | random;
    neighbourhood / gt_free / geometry / tuned: include those columns; min_support: classes with
    fewer test points are marked and left out of the mean; the rest as in :class:`TrainOptions`."""

    max_points: int = 200_000
    test_size: float = 0.15
    protocol: str = "both"
    tile: float | None = None
    buffer: float | None = None
    test_points: int | None = None
    min_support: int = 2000
    n_iter: int = 10
    seed: int = 0
    cell: float = 0.5
    classes: tuple[str, ...] | None = None
    neighbourhood: bool = True
    gt_free: bool = True
    geometry: bool = True
    tuned: bool = True
    chunk_size: int = 1_000_000


@dataclass(frozen=True)
class CalibrateOptions:
    """Options of :func:`calibrate`: the classes of the mean IoU (None: the paper's 14)."""

    classes: tuple[str, ...] | None = None
    chunk_size: int = 1_000_000


# -- reports ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainReport:
    """What :func:`train` fitted: the model's sidecar, and its scores per split (or the Dask test)."""

    model: str
    method: str
    protocol: str
    points: int
    splits: dict = field(default_factory=dict)     # {"train": {...}, "test": {...}}; {} without truth
    dask: dict | None = None                       # lightgbm.DaskLGBMClassifier's held-out test

    def to_dict(self) -> dict:
        return {"model": self.model, "method": self.method, "protocol": self.protocol, "points": self.points,
                "splits": self.splits, "dask": self.dask}

    def lines(self) -> list[str]:
        if self.dask is not None:
            test = self.dask["test"]
            extra = "".join(f", {k.replace('_', ' ')} {test[k]:.4f}" for k in ("kept_share", "precision_of_kept")
                            if k in test)
            return [f"test: accuracy {test['accuracy']:.4f} on {test['points']:,} held-out points{extra} "
                    f"(trained on {self.dask['train_points']:,} points, {self.dask['partitions']} partitions, "
                    f"{self.dask['workers']} Dask workers)", f"model: {self.model}"]
        out = []
        for split_name, r in self.splits.items():
            extra = "".join(f", {k} {r[k]:.4f}" for k in ("roc_auc", "f1_weighted") if k in r)
            out.append(f"{split_name}: mean IoU {100 * r['original_mean_iou']:.2f} % -> {100 * r['mean_iou']:.2f} %, "
                       f"removed {100 * r['removed_share']:.2f} %, flipped {100 * r['flipped_share']:.2f} %{extra} "
                       f"({self.protocol} split)")
        if not self.splits:
            out.append(f"trained on {self.points:,} points without ground truth (no scores)")
        return out + [f"model: {self.model}"]

    def markdown(self) -> str:
        return "\n".join(f"- {line}" for line in self.lines()) + "\n"


@dataclass(frozen=True)
class ApplyReport:
    """Points and decisions of :func:`apply` over every strip."""

    out: str
    strips: int
    points: int
    unchanged: int
    flipped: int
    removed: int
    domain: dict = field(default_factory=dict)    # per feature: total-variation distance input vs training
    decided: int = 0                              # points with a vote (the ones the model decides on)
    domain_warning: str | None = None             # the line warned when the input is far from the training

    def to_dict(self) -> dict:
        return {"out": self.out, "strips": self.strips, "points": self.points, "unchanged": self.unchanged,
                "flipped": self.flipped, "removed": self.removed, "domain": self.domain, "decided": self.decided,
                "domain_warning": self.domain_warning}

    def lines(self) -> list[str]:
        n = max(self.points, 1)
        return [f"{self.points:,} points in {self.strips} strips: {100 * self.flipped / n:.2f} % flipped, "
                f"{100 * self.removed / n:.2f} % removed; written under {self.out}"]

    def markdown(self) -> str:
        return self.lines()[0] + "\n"


@dataclass(frozen=True)
class TableReport:
    """Table 1 as :func:`table` wrote it: ``to_dict()`` is ``table1.json``."""

    result: dict
    written: tuple[str, ...]

    def to_dict(self) -> dict:
        return self.result

    def markdown(self) -> str:
        from .table1 import paper_markdown, table_markdown
        protocols = self.result["protocols"]
        return "".join(table_markdown(protocols[p]) + "\n" for p in protocols) + paper_markdown(self.result)

    def lines(self) -> list[str]:
        out = []
        for protocol, res in self.result["protocols"].items():
            out.append(f"-- {protocol} protocol: {res['test_points']:,} test points")
            for name, col in res["columns"].items():
                out.append(f"{name:<36} mIoU {100 * col['mean_iou']:6.2f} %  (train {100 * col['train_mean_iou']:6.2f} %)"
                           f"  removed {100 * col['removed_share']:5.2f} %  flipped {100 * col['flipped_share']:5.2f} %")
        return out + [f"table: {self.written[0]}"]


@dataclass(frozen=True)
class CalibrationReport:
    """The untouched labels' evaluation; ``text()`` puts it beside the paper's figures."""

    evaluation: Evaluation

    def to_dict(self) -> dict:
        return self.evaluation.to_dict()

    def text(self) -> str:
        from .calibration import calibration_report
        return calibration_report(self.evaluation)

    def markdown(self) -> str:
        return "```\n" + self.text() + "\n```\n"

    def lines(self) -> list[str]:
        return [self.text()]


# -- the stage functions -------------------------------------------------------------------------

@contextlib.contextmanager
def _opened(executor):
    """The caller's executor, opened for this call when it is not open yet (None: in-process)."""
    ex = executor if executor is not None else Executor("sync")
    if ex.client is not None or ex.mode == "sync":
        yield ex
    else:
        with ex:
            yield ex


def _strip_items(inputs) -> list[tuple[Path, Path]]:
    found = []
    for item in inputs if isinstance(inputs, (list, tuple)) else [inputs]:
        found += find_strips(item)
    return found


def _sidecar(prefix) -> Path:
    prefix = Path(prefix)
    return prefix if prefix.suffix == ".json" else prefix.with_name(prefix.name + ".json")


def train(inputs, out, options: TrainOptions | None = None, *, executor=None, overwrite: bool = False) -> TrainReport:
    """Fit ``options.method`` on strips and save it at the prefix ``out`` (``out.json`` + boosters)."""
    from .training import collect, fit_cleaner, strip_fields
    o = options or TrainOptions()
    if out is None:
        raise InputError("--model", "no model prefix given", "pass --model models/NAME")
    if o.method not in METHODS:
        raise InputError("--method", f"unknown method {o.method!r}", f"use one of {', '.join(METHODS)}")
    check_writable(_sidecar(out), overwrite)
    paths = [p for _, p in _strip_items(inputs)]
    has_v = all("v_norm" in strip_fields(p) for p in paths)
    if o.v_norm and not has_v and o.method != "entropy":
        raise InputError(paths[0], "no v_norm field (campaign occupancy)",
                         "run lt-occupancy first, or pass --no-v to train on the histogram only")
    spec = o.feature_spec(has_v)
    with _opened(executor) as ex:
        if o.dask:
            return _train_dask(o, out, overwrite, ex, paths, spec)
        if o.protocol == "both":
            raise InputError("--protocol", "train fits one model on one split", "use spatial or random")
        sample = collect(paths, [spec], o.max_points, o.seed, ex, o.chunk_size, need_truth=o.method not in GT_FREE,
                         protocol=o.protocol, test_size=o.test_size, test_points=o.test_points, tile=o.tile,
                         buffer=o.buffer)
    kwargs: dict = {}
    if o.method == "entropy":
        kwargs = {"threshold": o.threshold, "per_class": o.per_class}
    elif o.method == "remove" and o.threshold is not None:
        kwargs = {"threshold": o.threshold}
    elif o.method == "confident":
        kwargs = {"action": o.action}
    if o.tuned and o.method in LEARNED:
        kwargs["tuned"] = True
    model, report = fit_cleaner(o.method, sample, spec, 0, o.test_size, o.seed, o.n_iter,
                                None if o.classes is None else list(o.classes), **kwargs)
    model.info["strips"] = [str(p) for p in paths]
    if o.method != "entropy":      # what apply's domain check compares its input with
        from .model_io import feature_profile
        model.info["feature_profile"] = feature_profile(sample.X[0][sample.indices(o.test_size, o.seed)[0]],
                                                        model.features)
    path = model.save(out, overwrite=overwrite)
    splits = {name: {k: v for k, v in r.items() if k != "evaluation"} for name, r in report.items()}
    return TrainReport(str(path), o.method, o.protocol, len(sample), splits)


def _train_dask(o: TrainOptions, out, overwrite: bool, ex, paths, spec) -> TrainReport:
    """train with ``dask``: :func:`~.dask_fit.dask_fit_cleaner` on the executor's cluster."""
    from .dask_fit import DEFAULT_PARAMS, dask_fit_cleaner
    from .learned import search_booster
    from .training import collect
    if o.method not in ("remove", "flip"):
        raise InputError("--dask", f"covers --method remove and flip, not {o.method}", "drop --dask for this method")
    if ex.client is None:
        raise InputError("--dask", "needs a Dask cluster", "add --workers N (N >= 2) or --scheduler ADDRESS")
    params, searched = dict(DEFAULT_PARAMS), None
    if o.n_iter > 0:   # the search is cheap on a bounded sample; the fit then sees every point
        sample = collect(paths, [spec], o.search_points, o.seed, ex, o.chunk_size, need_truth=True)
        known = sample.truth != VOID
        X, label, truth = sample.X[0][known], sample.label[known], sample.truth[known]
        if o.method == "remove":
            y, objective, scoring = (label == truth).astype(int), "binary", "roc_auc"
        else:
            y, objective, scoring = np.searchsorted(np.unique(truth), truth), "multiclass", "f1_weighted"
        _, best, score = search_booster(X, y, objective, scoring, o.n_iter, 3, o.seed)
        params, searched = {**params, **best}, {"points": int(len(X)), "cv_score": score, "best": best}
    threshold = 0.5 if o.threshold is None else o.threshold
    model, report = dask_fit_cleaner(o.method, paths, spec, ex, max_points=o.max_points or None, seed=o.seed,
                                     test_size=o.test_size, params=params, threshold=threshold,
                                     chunk_size=o.chunk_size)
    model.info["strips"] = [str(p) for p in paths]
    if searched is not None:
        model.info["search"] = searched
    path = model.save(out, overwrite=overwrite)
    return TrainReport(str(path), o.method, "random", int(report["points"]), dask=report)


def apply(inputs, model, out, options: ApplyOptions | None = None, *, executor=None, overwrite: bool = False,
          creation_date=None) -> ApplyReport:
    """Clean every point of the strips ``inputs`` with the saved ``model``; strips under ``out``."""
    from .model_io import GUARDS, apply_strip, domain_distances, domain_warning, load_model
    from ..progress import warn
    o = options or ApplyOptions()
    if model is None or out is None:
        raise InputError("--model/--out", "apply needs --model and --out", "pass both")
    if o.guard not in GUARDS:
        raise InputError("--guard", f"unknown guard {o.guard!r}", f"use one of {', '.join(GUARDS)}")
    model_path = _sidecar(model)
    with output_lock(out, "lt-clean apply"):
        loaded = load_model(model_path)  # validate before any work
        items = []
        for rel, path in _strip_items(inputs):
            target = output_path(out, rel)
            check_writable(target, overwrite)
            items.append((str(path), str(target)))
        if loaded.method != "entropy" and loaded.spec.v_norm:   # v must be measured, never faked
            for path, _ in items:
                check_campaign_count(path, o.chunk_size)
        if o.unknown == "error":      # every strip's classes before the first output is written
            for path, _ in items:
                check_known_classes(loaded, path, o.chunk_size)
        with _opened(executor) as ex:
            results = ex.map(apply_strip, items, desc="cleaning", unit="strip", model_path=str(model_path),
                             chunk_size=o.chunk_size, overwrite=overwrite, unknown=o.unknown,
                             creation_date=creation_date, guard=o.guard)
    total = {k: sum(r[k] for r in results) for k in ("points", "unchanged", "flipped", "removed", "decided")}
    counts: dict = {}
    for r in results:
        for k, v in r.get("domain", {}).items():
            counts[k] = (np.asarray(counts[k]) + v).tolist() if k in counts else v
    profile = loaded.info.get("feature_profile") if isinstance(loaded.info, dict) else None
    line = domain_warning(profile, counts, f"lt-clean apply {model_path.name}")
    if line:
        warn(line)
    return ApplyReport(str(out), len(results), **total, domain=domain_distances(profile, counts),
                       domain_warning=line)


def smooth(inputs, out, options=None, *, tile: float = 25.0, chunk_size: int = 1_000_000,
           overwrite: bool = False, creation_date=None) -> ApplyReport:
    """Relabel every strip of ``inputs`` without ground truth from its voxel neighbourhood across
    all campaigns (:func:`.smoothing.smooth_campaigns`, ``options``: a
    :class:`~.smoothing.SmoothOptions`, None: the measured defaults of docs/results/gtfree.md);
    strips under ``out`` with clean_label, keep and clean_action, like :func:`apply`."""
    from .smoothing import SmoothOptions, smooth_campaigns
    o = (options or SmoothOptions()).check()
    if out is None:
        raise InputError("--out", "smooth needs an output directory", "pass --out DIR")
    if not (isinstance(chunk_size, int) and chunk_size > 0):
        raise InputError("--chunk-size", f"{chunk_size!r} is not a positive number of points", "use e.g. 1000000")
    with output_lock(out, "lt-clean smooth"):
        done = smooth_campaigns(inputs, out, o, tile=tile, overwrite=overwrite, creation_date=creation_date,
                                chunk_size=chunk_size)
    return ApplyReport(str(out), done["strips"], done["points"], done["points"] - done["flipped"],
                       done["flipped"], 0)


def check_campaign_count(path, chunk_size: int) -> None:
    """Refuse a strip without a measured campaign count for a model that uses v_norm.

    v_norm (the share of campaigns that saw a point's voxel, lt-occupancy) is what separates
    parked from moving objects; a strip of one campaign or a single frame has none, and one
    occupancy over a single campaign has v_norm = 1 everywhere. Either way the feature carries
    no information, and a value made up for it is outside what the model learnt (a flipper
    trained with v turned every car of the real frames into road with v_norm = 1:
    docs/results/cleaning_real.md)."""
    src = LasSource(path)
    fix = ("run lt-occupancy first (it needs two or more campaigns), or apply a model trained without v "
           "(lt-clean train --no-v) or a GT-free cleaner (lt-clean smooth)")
    if "v_norm" not in src.extra_names:
        raise InputError(path, "the model uses v_norm (in how many campaigns a voxel was seen) and this strip has "
                         "none (one campaign or single frames: lt-occupancy needs two or more)", fix)
    if "v_count" not in src.extra_names:
        return
    for pc in src.chunks(chunk_size):
        if (pc["v_count"] > 1).any() or (pc["v_norm"] < 1).any():
            return
    raise InputError(path, "the model uses v_norm and this strip's occupancy counted a single campaign "
                     "(v_count = 1, v_norm = 1 on every point): the campaign count means nothing here", fix)


def check_known_classes(model, path, chunk_size: int) -> None:
    """Refuse a strip holding majority classes the model never saw, before anything is written."""
    known = np.asarray(model.input_classes, np.uint8)
    src = LasSource(path)
    if not all(f in src.header.point_format.dimension_names for f in CITYSCAPES.field_names):
        raise InputError(path, "no label histogram (hist_* fields)", "run lt-transfer first")
    for pc in src.chunks(chunk_size):
        label = majority_label(pc.histogram())
        bad = ~(np.isin(label, known) | (label == VOID))
        if bad.any():
            ids = np.unique(label[bad])[:8].tolist()
            raise InputError(path, f"class ids {ids} ({', '.join(CITYSCAPES.names[i] for i in ids)}) are unknown to "
                             f"the model (it was trained on {list(model.input_classes)}); nothing was written",
                             "retrain on ground truth that has those classes, or pass --unknown keep/remove")


def table(inputs, out, options: TableOptions | None = None, *, executor=None, overwrite: bool = False) -> TableReport:
    """The paper's Table 1 layout over every method: ``table1.md`` / ``.json`` / ``_iou.png`` and the
    models under ``out``."""
    from .table1 import make_table
    o = options or TableOptions()
    if out is None:
        raise InputError("--out", "table needs --out", "pass a report directory")
    paths = [p for _, p in _strip_items(inputs)]
    protocols = ("spatial", "random") if o.protocol == "both" else (o.protocol,)
    with output_lock(out, "lt-clean table"), _opened(executor) as ex:
        result = make_table(paths, out, o.max_points, o.test_size, o.seed, o.n_iter, o.cell,
                            None if o.classes is None else list(o.classes), ex, overwrite, o.chunk_size,
                            o.neighbourhood, o.gt_free, o.geometry, protocols=protocols, test_points=o.test_points,
                            tile=o.tile, buffer=o.buffer, min_support=o.min_support, tuned=o.tuned)
    written = tuple(result.pop("written"))
    return TableReport(result, written)


def calibrate(inputs, out=None, options: CalibrateOptions | None = None, *, executor=None,
              overwrite: bool = False) -> CalibrationReport:
    """Evaluate the untouched majority labels of ``inputs`` beside the paper's figures; with ``out``,
    also ``out/calibration.json``."""
    from .calibration import original_counts
    o = options or CalibrateOptions()
    paths = [str(p) for _, p in _strip_items(inputs)]
    with (output_lock(out, "lt-clean calibrate") if out is not None else contextlib.nullcontext()):
        if out is not None:
            check_writable(Path(out) / "calibration.json", overwrite)
        with _opened(executor) as ex:
            parts = ex.map(original_counts, paths, desc="evaluating", unit="strip", chunk_size=o.chunk_size)
        ev = Evaluation.from_counts(sum_counts(parts), None if o.classes is None else list(o.classes))
        if out is not None:
            write_text_atomic(Path(out) / "calibration.json", json.dumps(ev.to_dict(), indent=1), overwrite=True)
    return CalibrationReport(ev)
