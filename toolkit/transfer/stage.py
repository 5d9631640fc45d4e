"""The transfer stage: one call from a dataset to labelled strips and their report.

>>> import toolkit.transfer
>>> report = toolkit.transfer.run("sim/", "transfer/")           # doctest: +SKIP
>>> report.total["seen_share"]                                   # doctest: +SKIP

:func:`run` is what ``lt-transfer``, the pipeline's transfer stage and a notebook call: it checks
the options and the campaigns (images, labels, times, strip fields), builds one task per strip,
refuses existing outputs before writing anything (unless ``overwrite``), holds the output lock,
maps the strips over the executor (:func:`~toolkit.transfer.strip.run_strips`), sums the totals,
warns about strips that kept points unlabelled and writes ``transfer.json`` / ``transfer.md``.
:func:`load_options` reads the options a transfer ran with back from its ``transfer.json`` or from
an lt-transfer TOML config (what ``lt-render --color occlusion`` needs).

``images_per_task`` and ``min_coverage`` are keyword arguments, not :class:`TransferOptions`
fields: they say how the work is cut and when the run counts as failed, not what a point's
label is, and as fields they would add two keys to every strip's ``options`` in transfer.json.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from ..errors import InputError, OutputExistsError
from ..io.atomic import write_text_atomic
from ..io.lock import output_lock
from ..options import options_from_mapping
from ..progress import log, recorded_warnings, reset_warnings, warn
from .core import TransferOptions
from .objects import apply_to_strip
from .objects import check_options as check_object_options
from .strip import check_campaign, check_strip_fields, run_strips, strip_tasks

TOTAL_KEYS = ("points", "images_used", "votes", "seen", "occluded")


@dataclass(frozen=True)
class TransferReport:
    """What a transfer did: per strip and in total (the content of ``transfer.json``).

    ``strips`` are the strips' summaries (points, images used, votes, seen share, occlusion mode,
    options; accuracy on seen points where the dataset has ground truth), ``total`` their sums,
    ``warnings`` the run's warnings in order. Timings are not part of it (identical runs write
    identical bytes); they are logged at -v.
    """

    dataset: str
    options: dict
    strips: tuple = ()
    total: dict = field(default_factory=dict)
    warnings: tuple = ()
    out: str = ""

    @property
    def seen_share(self) -> float:
        return self.total.get("seen_share", 0.0)

    def to_dict(self) -> dict:
        """The JSON content of ``transfer.json``."""
        return {"dataset": self.dataset, "options": self.options, "strips": list(self.strips),
                "total": self.total, "warnings": list(self.warnings)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, default=str) + "\n"

    def markdown(self) -> str:
        """The content of ``transfer.md``."""
        return markdown(self.to_dict())

    def summary_line(self) -> str:
        """The one line lt-transfer prints."""
        t = self.total
        acc = f", accuracy on seen points {100 * t['gt_accuracy_seen']:.2f} %" if t.get("gt_points_seen") else ""
        return (f"lt-transfer: {len(self.strips)} strips, {t['points']} points, {100 * t['seen_share']:.1f} % "
                f"seen{acc} -> {self.out}")


def markdown(report: Mapping) -> str:
    """``transfer.md`` of a report dict (:meth:`TransferReport.to_dict`)."""
    o = report["options"]
    lines = [f"# lt-transfer: {report['dataset']}", "",
             f"occlusion `{o['occlusion']}`"
             + (f", tracer `{o['tracer']}`" if o['occlusion'] == "raytrace" else "")
             + f", voxel {o['voxel_size']} m", "",
             "| campaign | strip | points | images used | votes | seen | accuracy (seen, gt) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for s in report["strips"]:
        acc = f"{100 * s['gt_accuracy_seen']:.2f} %" if "gt_accuracy_seen" in s else "–"
        lines.append(f"| {s['campaign']} | {s['strip']} | {s['points']:,} | {s['images_used']} | {s['votes']:,} | "
                     f"{100 * s['seen_share']:.1f} % | {acc} |")
    t = report["total"]
    acc = f"{100 * t['gt_accuracy_seen']:.2f} %" if "gt_accuracy_seen" in t else "–"
    lines.append(f"| **all** | | {t['points']:,} | {t['images_used']} | {t['votes']:,} | "
                 f"{100 * t['seen_share']:.1f} % | {acc} |")
    if report.get("warnings"):
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in report["warnings"]]
    return "\n".join(lines) + "\n"


def check_run_options(images_per_task: int, min_coverage: float) -> None:
    """The range of :func:`run`'s keyword options (the options object checks its own fields)."""
    if not isinstance(images_per_task, int) or isinstance(images_per_task, bool) or images_per_task < 0:
        raise InputError("--images-per-task", f"must be >= 0, got {images_per_task}",
                         "give a number of images per task, or 0 for the automatic choice")
    if not 0.0 <= min_coverage <= 1.0:
        raise InputError("--min-coverage", f"must lie in 0..1, got {min_coverage}",
                         "give a share of the points, e.g. 0.01 for 1 %")


def coverage_warnings(results: list[dict]) -> None:
    """A warning (shown also with -q, recorded in transfer.json) for every strip that kept points unlabelled."""
    for r in results:
        name = f"{r['campaign']}/{r['strip']}"
        if r["points"] == 0:
            warn(f"{name}: the strip has no points")
        elif r["seen"] == 0:
            why = "; ".join(r.get("why_unseen", [])) or "no image saw any of its points"
            warn(f"{name}: no point got a label ({why})")
        if r.get("points_time_not_finite"):
            warn(f"{name}: {r['points_time_not_finite']:,} points have a non-finite gps_time and stay unlabelled")
        if 0 < r.get("views_without_confidence", 0) < r["images_used"]:   # some images have it, some not
            warn(f"{name}: {r['views_without_confidence']:,} of its {r['images_used']:,} images have no confidence "
                 "(confidence/<label>.png or <label>.npy), so min_confidence kept all their votes; rerun lt-segment "
                 "(it writes confidence/) or pass --min-confidence 0")


def totals(results: list[dict]) -> dict:
    """The sums over the strips' summaries (accuracy weighted by each strip's seen ground-truth points)."""
    total = {k: sum(r[k] for r in results) for k in TOTAL_KEYS}
    total["seen_share"] = total["seen"] / total["points"] if total["points"] else 0.0
    gt_n = sum(r.get("gt_points_seen", 0) for r in results)
    if gt_n:
        total["gt_points_seen"] = gt_n
        total["gt_accuracy_seen"] = sum(r["gt_accuracy_seen"] * r["gt_points_seen"] for r in results
                                        if "gt_points_seen" in r) / gt_n
    return total


def run(dataset, out, options: TransferOptions | None = None, *, executor=None, overwrite: bool = False,
        creation_date=None, campaigns=None, images_per_task: int = 0, min_coverage: float = 0.0) -> TransferReport:
    """Transfer the labels of a dataset's label images to its strips; writes
    ``<out>/<campaign>/<strip stem>.laz``, ``<out>/transfer.json`` and ``transfer.md``.

    dataset : a dataset directory / ``dataset.toml`` path, or an opened :class:`toolkit.dataset.Dataset`.
    options : :class:`TransferOptions` (None: the defaults).
    executor : a :class:`toolkit.parallel.Executor` (None: in-process).
    overwrite : replace existing outputs; without it an existing output is an
        :class:`~toolkit.errors.OutputExistsError` before anything is written.
    creation_date : ``datetime.date`` of every LAS header written (None: today).
    campaigns : only these campaigns (names); None: all.
    images_per_task : cut each strip into time blocks of at most this many images, one task each
        (0: only with more workers than strips).
    min_coverage : raise :class:`~toolkit.errors.InputError` when less than this share (0..1) of
        all points got a label; the outputs and the report are written first.
    """
    from ..dataset import Dataset, open_dataset
    from ..parallel import Executor

    opts = TransferOptions() if options is None else options
    if not isinstance(opts, TransferOptions):
        raise InputError("options", f"expected TransferOptions, got {type(opts).__name__}",
                         "build them with TransferOptions(...) or toolkit.transfer.load_options")
    check_run_options(images_per_task, min_coverage)
    check_object_options(opts)
    out = Path(out)
    with output_lock(out, "lt-transfer"):
        reset_warnings()
        ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
        chosen = ds.campaigns if campaigns is None else [ds.campaign(name) for name in campaigns]
        for c in chosen:                      # every problem with images, labels, times before any work
            if not check_campaign(ds, c, opts.soft, opts.time_window):
                warn(f"campaign {c.name}: no images listed ({c.images_path}), so its points get no label")
        check_strip_fields(ds, chosen, opts.time_window)
        keep = {c.index for c in chosen}
        tasks = [t for t in strip_tasks(ds, out, opts, overwrite, creation_date=creation_date) if t.campaign in keep]
        report_path = out / "transfer.json"
        if not overwrite:
            for path in [report_path] + [Path(t.out_path) for t in tasks]:
                if path.exists():
                    raise OutputExistsError(str(path))
        results = run_strips(executor if executor is not None else Executor("sync"), tasks,
                             images_per_task=images_per_task or None)
        if opts.objects:
            _object_pass(ds, out, opts, tasks, results, executor, images_per_task, creation_date)
        for r in results:     # timings stay out of the output (identical runs, identical bytes); -v logs them
            log.info("%s/%s: %s s", r["campaign"], r["strip"], r.pop("seconds", {}))
        coverage_warnings(results)
        report = TransferReport(str(ds.path), results[0]["options"] if results else vars(opts), tuple(results),
                                totals(results), tuple(recorded_warnings()), str(out))
        write_text_atomic(report_path, report.to_json(), overwrite=True)
        write_text_atomic(out / "transfer.md", report.markdown(), overwrite=True)
    if report.seen_share < min_coverage:
        raise CoverageError(report, min_coverage)
    return report


def _object_pass(ds, out: Path, opts: TransferOptions, tasks, results, executor, images_per_task, creation_date):
    """Object consistency on the written strips (``TransferOptions.objects``, :mod:`.objects`).

    With ``objects_evidence = "unfiltered"``, the strips where the confidence filter dropped votes
    are transferred once more without it (the bleed guard stays: a bled vote is the nearer
    object's label) into a temporary folder inside ``out``: the evidence the objects are decided
    by; it is removed afterwards. Each strip's summary gets the pass's counts, and its
    ``seen`` / accuracy follow the new labels."""
    import shutil
    from dataclasses import replace

    from ..io.atomic import TMP_PREFIX
    from ..parallel import Executor
    from .strip import strip_tasks

    from .objects import applies_to

    on = {c.index for c in ds.campaigns if applies_to(opts, c)}
    tasks = [t for t in tasks if t.campaign in on]
    if not tasks:
        return
    evidence = {}
    tmp = out / f"{TMP_PREFIX}objects-evidence"
    try:
        # Only the confidence filter's votes are evidence the kept votes lack: a bled vote is the
        # nearer object's label, not this object's. Strips where it dropped nothing need no pass.
        unsure = {str(r["output"]) for r in results if r.get("votes_unsure", 0) > 0}
        if opts.objects_evidence == "unfiltered" and unsure:
            raw = replace(opts, min_confidence=0.0, objects=False)
            keep = {(t.campaign, t.strip) for t in tasks if str(t.out_path) in unsure}
            raw_tasks = [t for t in strip_tasks(ds, tmp, raw, True, creation_date=creation_date)
                         if (t.campaign, t.strip) in keep]
            run_strips(executor if executor is not None else Executor("sync"), raw_tasks,
                       images_per_task=images_per_task or None)
            evidence = {(t.campaign, t.strip): t.out_path for t in raw_tasks}
        by_output = {str(t.out_path): t for t in tasks}
        for r in results:
            t = by_output.get(str(r["output"]))
            if t is None:
                continue
            counts = apply_to_strip(t.out_path, opts, evidence.get((t.campaign, t.strip)), creation_date)
            r["objects"] = {k: v for k, v in counts.items() if k not in ("seen", "seen_share", "gt_points_seen",
                                                                         "gt_accuracy_seen")}
            for k in ("seen", "seen_share", "gt_points_seen", "gt_accuracy_seen"):
                if k in counts:
                    r[k] = counts[k]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class CoverageError(InputError):
    """Too few points got a label (``min_coverage``); the outputs are written, ``report`` says what they hold."""

    def __init__(self, report: TransferReport, min_coverage: float):
        self.report = report
        super().__init__("--min-coverage", f"only {100 * report.seen_share:.2f} % of the points got a label, "
                         f"less than the {100 * min_coverage:.2f} % asked for (outputs are in {report.out})",
                         "check the warnings above (trajectory, cameras, times), or lower --min-coverage")


# -- the options a transfer ran with ---------------------------------------------------------------

#: lt-transfer's flags whose option name is not the field's (``--exact-trace`` sets
#: ``trace_per_voxel = false``): config key -> (field, value the flag stores).
FLAG_KEYS = {"exact_trace": ("trace_per_voxel", False), "no_parallax": ("parallax", False)}
#: lt-transfer's long option names that spell a field differently: option -> field.
RENAMED_KEYS = {"zbuffer_tolerance": "zbuffer_tol"}
#: lt-transfer options that are not TransferOptions (ignored when reading a config for the options).
RUN_KEYS = ("dataset", "out", "campaign", "images_per_task", "min_coverage", "scheduler", "workers", "overwrite",
            "verbose", "quiet")


def options_from_table(table: Mapping[str, Any] | None, where: str = "options") -> TransferOptions:
    """:class:`TransferOptions` from a mapping keyed by field names or lt-transfer's long option
    names (``exact-trace = true``, ``zbuffer-tolerance``, ``time-window = 0`` = the whole strip)."""
    values: dict[str, Any] = {}
    for key, value in dict(table or {}).items():
        name = str(key).replace("-", "_")
        if name in RUN_KEYS:
            continue
        if name in FLAG_KEYS:
            dest, stored = FLAG_KEYS[name]
            if not isinstance(value, bool):
                raise InputError(f"{where}: {key}", f"expected true or false, got {value!r}",
                                 "write true or false (no quotes)")
            if value:
                values[dest] = stored
            continue
        name = RENAMED_KEYS.get(name, name)
        if name == "time_window" and value == 0 and not isinstance(value, bool):
            value = None              # lt-transfer's --time-window 0: every image sees the whole strip
        values[name] = value
    return options_from_mapping(TransferOptions, values, where)


def load_options(path) -> TransferOptions:
    """The options a transfer used: a ``transfer.json`` (its ``options``) or an lt-transfer
    ``--config`` TOML (keys = lt-transfer's long option names, top level or under ``[transfer]``)."""
    from ..io.textfiles import load_json, load_toml

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "transfer options file not found", "pass the transfer.json lt-transfer wrote, "
                         "or the TOML config it ran with")
    if path.suffix.lower() == ".json":
        data = load_json(path, "transfer options", "pass the transfer.json lt-transfer wrote",
                         "pass the transfer.json lt-transfer wrote")
        opts = data.get("options") if isinstance(data, dict) else None
        if not isinstance(opts, dict):
            raise InputError(path, "has no 'options' table", "pass the transfer.json lt-transfer wrote")
        known = {f.name for f in fields(TransferOptions)}
        return TransferOptions(**{k: v for k, v in opts.items() if k in known})
    data = load_toml(path, "transfer options", "check the --transfer-options path")
    table = dict(data["transfer"]) if isinstance(data.get("transfer"), dict) else {}
    for key, value in data.items():
        if not isinstance(value, dict):
            table.setdefault(key, value)
    return options_from_table(table, str(path))
