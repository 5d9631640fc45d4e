"""Resumable stage runner.

Each stage writes into ``<out>/<NN_name>/``. Before it runs, its marker is removed and the
directory emptied; when the stage function has returned, a marker ``<out>/<NN_name>/.stage.json``
is written atomically — the only sign that the directory is complete. (Stages run in their final
directory rather than a scratch one so the paths their own reports record stay true.) The marker
holds the
stage's *key* — a content hash of its options and of everything it reads (files given by path
and the outputs of earlier stages) — and a hash of what it wrote.

On a rerun a stage is skipped when its marker exists, its key is unchanged and its outputs still
hash to what the marker says. Anything else — no marker (the run was killed, even with
``kill -9``), a changed option, a changed upstream output, a deleted or edited output file —
makes it run again from an empty scratch directory. Hence a half-written file is never taken for
a finished one, and a rerun after a crash gives the same outputs as an uninterrupted run
(stages are deterministic for a fixed seed).

Timings are kept in the marker and the provenance record, never in the hashed outputs.

A stage with a ``points_format`` gets that format declared in its directory before it runs
(:func:`toolkit.io.strips.declare_points_format`): the strips it writes there are ``.las`` or
``.laz`` whatever its inputs were. The pipeline uses it to keep LAZ compression out of the stages
between import and export; the format is part of the stage's key.

A stage that cannot apply to the input (alignment with one campaign, evaluation without ground
truth, ...) says so through its ``check`` (a function of the context returning the reason, or
None), or by raising :class:`StageNotApplicable` from its function: its directory is removed,
its record says ``n/a`` with the reason (one log line; ``config["_skipped"]`` collects them for the
report), and later stages read from the stages before it as if it were switched off.
"""

from __future__ import annotations

import hashlib
import json
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from ..errors import InputError, ToolkitError
from ..io.atomic import TMP_PREFIX, write_text_atomic
from ..io.strips import declare_points_format
from ..io.textfiles import read_json_or
from ..progress import heartbeat, log

MARKER = ".stage.json"
_BLOCK = 1 << 20


def hash_file(path: Path, h=None) -> str:
    h = h or hashlib.blake2b(digest_size=20)
    with open(path, "rb") as fh:
        while True:
            block = fh.read(_BLOCK)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def hash_tree(path: Path, exclude: Sequence[str] = (MARKER,)) -> str:
    """Content hash of a file or directory tree (relative names + bytes; no timestamps)."""
    path = Path(path)
    h = hashlib.blake2b(digest_size=20)
    if path.is_file():
        h.update(b"F")
        hash_file(path, h)
        return h.hexdigest()
    if not path.is_dir():
        return "missing"
    for p in sorted(path.rglob("*")):
        if not p.is_file() or p.name in exclude or p.name.startswith(TMP_PREFIX) or p.name == ".lt-lock":
            continue
        rel = p.relative_to(path).as_posix()
        h.update(rel.encode() + b"\0")
        h.update(hash_file(p).encode())
    return h.hexdigest()


def _json_default(obj):
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class StageNotApplicable(ToolkitError):
    """Raised by a stage function (before it writes anything) when the stage cannot apply: the reason."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


@dataclass
class StageContext:
    """What a stage function gets: its scratch output dir, its options, earlier stages' dirs."""

    out_dir: Path
    options: dict
    stage_dirs: dict[str, Path]
    config: dict
    executor: Any = None

    @property
    def creation_date(self):
        """The LAS header date of every file this run writes (``datetime.date``): the date of the
        output directory's first run, so a run resumed on another day writes the same bytes. Stage
        functions take it as ``creation_date=``; nothing reads it from the environment."""
        return self.config.get("_creation_date")

    def input_dir(self, stage: str) -> Path:
        if stage not in self.stage_dirs:
            raise InputError(f"pipeline stage {stage!r}", "is switched off or has not run",
                             "enable it in the config, or point the stage that needs it at a directory")
        return self.stage_dirs[stage]


@dataclass
class Stage:
    """A pipeline stage: ``func(ctx) -> dict`` (a small JSON-able summary)."""

    name: str
    func: Callable[[StageContext], dict]
    reads_stages: tuple[str, ...] = ()
    reads_paths: tuple[Path, ...] = ()
    options: dict = field(default_factory=dict)
    enabled: bool = True
    check: Callable[[StageContext], str | None] | None = None   # -> why the stage cannot apply, or None
    # The format (".las" / ".laz") of the strips the stage writes, declared in each of
    # ``points_dirs`` (relative to its directory) before it runs; None: its inputs' format.
    points_format: str | None = None
    points_dirs: tuple[str, ...] = (".",)


@dataclass
class StageRecord:
    name: str
    status: str              # "ran", "skipped" (up to date), "off", "n/a" (cannot apply; summary["reason"])
    seconds: float
    key: str = ""
    outputs_hash: str = ""
    summary: dict = field(default_factory=dict)
    cpu_seconds: float = 0.0  # user + system time of this process and its finished children (Dask workers)


def cpu_seconds() -> float:
    """CPU time so far of this process, its terminated, waited-for children and its live
    descendants (the worker processes of the run's Dask cluster, which now lives across stages,
    are read through psutil; a stage's share is the difference of two readings)."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    try:
        import psutil       # a dependency of dask.distributed
    except ImportError:     # pragma: no cover
        return total
    try:
        children = psutil.Process().children(recursive=True)
    except psutil.Error:    # pragma: no cover
        return total
    for child in children:
        try:
            t = child.cpu_times()
        except psutil.Error:            # ended between the listing and the reading
            continue
        # its own time and that of its own children it waited for (a live grandchild is listed itself)
        total += t.user + t.system + t.children_user + t.children_system
    return total


def _stage_key(stage: Stage, upstream: dict[str, str]) -> str:
    h = hashlib.blake2b(digest_size=20)
    h.update(stage.name.encode())
    h.update(json.dumps(stage.options, sort_keys=True, default=_json_default).encode())
    for name in stage.reads_stages:
        h.update(f"{name}={upstream.get(name, 'off')}".encode())
    for p in stage.reads_paths:
        h.update(f"{Path(p).name}={hash_tree(Path(p))}".encode())
    if stage.points_format is not None:
        h.update(f"points_format={stage.points_format}".encode())
    return h.hexdigest()


def _read_marker(path: Path) -> dict | None:
    return read_json_or(path, None)


def _not_applicable(stage: Stage, final: Path, reason: str, config: dict, upstream: dict, records: list,
                    key: str) -> None:
    if final.exists():
        shutil.rmtree(final, ignore_errors=True)
    log.warning("stage %s: skipped, %s", stage.name, reason)
    config.setdefault("_skipped", {})[stage.name] = reason
    upstream[stage.name] = "n/a"
    records.append(StageRecord(stage.name, "n/a", 0.0, key, "", {"reason": reason}))


def _drop_unused_declarations(final: Path, stage: Stage) -> None:
    """A declared subdirectory the stage wrote nothing into (clean with ``apply = "none"`` writes no
    ``points/``) goes again, so later stages see no empty strip directory."""
    from ..io.strips import POINTS_FORMAT_FILE

    for sub in stage.points_dirs if stage.points_format is not None else ():
        folder = final / sub
        if sub not in (".", "") and folder.is_dir() and [p.name for p in folder.iterdir()] == [POINTS_FORMAT_FILE]:
            shutil.rmtree(folder)


def run_stages(stages: Sequence[Stage], out_dir: Path, config: dict, executor=None,
               force: Sequence[str] = ()) -> list[StageRecord]:
    """Run (or skip) each stage in order; returns one record per stage."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    upstream: dict[str, str] = {}
    dirs: dict[str, Path] = {}
    records = []
    for number, stage in enumerate(stages, start=1):
        folder = f"{number:02d}_{stage.name}"
        final = out_dir / folder
        if not stage.enabled:
            records.append(StageRecord(stage.name, "off", 0.0))
            continue
        key = _stage_key(stage, upstream)
        ctx = StageContext(final, dict(stage.options), dict(dirs), config, executor)
        reason = stage.check(ctx) if stage.check is not None else None
        if reason:
            _not_applicable(stage, final, reason, config, upstream, records, key)
            continue
        marker = _read_marker(final / MARKER)
        if (stage.name not in force and marker and marker.get("key") == key
                and marker.get("outputs_hash") == hash_tree(final)):
            log.info("stage %s: up to date, skipped", stage.name)
            upstream[stage.name] = marker["outputs_hash"]
            dirs[stage.name] = final
            records.append(StageRecord(stage.name, "skipped", 0.0, key, marker["outputs_hash"],
                                       marker.get("summary", {})))
            continue
        # The marker goes first: from here until the new one is written, the directory is
        # "not finished" whatever else it holds.
        if (final / MARKER).exists():
            (final / MARKER).unlink()
        if final.exists():
            shutil.rmtree(final)
        final.mkdir(parents=True)
        if stage.points_format is not None:
            for sub in stage.points_dirs:
                declare_points_format(final / sub, stage.points_format)
        log.warning("stage %s: running", stage.name)
        t0, c0 = time.perf_counter(), cpu_seconds()
        try:
            with heartbeat(f"{stage.name} ({number}/{len(stages)})"):
                summary = stage.func(ctx) or {}
        except StageNotApplicable as exc:
            _not_applicable(stage, final, exc.reason, config, upstream, records, key)
            continue
        seconds, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        _drop_unused_declarations(final, stage)
        outputs_hash = hash_tree(final)
        write_text_atomic(final / MARKER, json.dumps(
            {"stage": stage.name, "key": key, "outputs_hash": outputs_hash, "seconds": round(seconds, 3),
             "cpu_seconds": round(cpu, 3), "summary": summary}, indent=2, sort_keys=True, default=_json_default))
        upstream[stage.name] = outputs_hash
        dirs[stage.name] = final
        records.append(StageRecord(stage.name, "ran", seconds, key, outputs_hash, summary, cpu))
    return records
