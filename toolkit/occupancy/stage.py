"""lt-occupancy as three maps over independent units, streaming, memory bounded by one tile.

1. :func:`bucket_strip` (per strip): streams the strip in chunks, moves the points by their
   campaign's alignment (when transforms are given), and writes every point's packed voxel key to
   ``<work>/<tile>/s<strip>.keys`` — one raw int64 file per (tile, strip), in point order, replaced
   as a whole when the task runs again (every task is idempotent: a retried task counts nothing twice);
2. :func:`count_tile` (per tile): reads the tile's key files, counts distinct campaigns per voxel
   (:func:`~toolkit.occupancy.kernel.count_distinct_campaigns`) and writes the counts back per
   strip as ``<work>/<tile>/s<strip>.v`` (uint16, the same order);
3. :func:`write_strip` (per strip): streams the strip again, recomputes each point's tile the same
   way and takes the next counts of that tile's file, then writes the strip with ``v_count`` and
   ``v_norm = v_count / N`` added (every input field kept, coordinates as they were).

A voxel lies in exactly one tile, so every point gets the same counts whatever the tile size or
the number of workers.

:func:`run` is the stage (what ``lt-occupancy`` and the pipeline call): strips from a dataset
and/or strip directories, one :class:`OccupancyOptions`, optional lt-align transforms, the strips
and ``occupancy_report.json`` / ``.md`` written, an :class:`OccupancyReport` returned.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.grid import Grid
from ..geometry.transforms import load_transforms
from ..io.atomic import TMP_PREFIX, check_writable, write_text_atomic
from ..io.las import LasSource, LasWriter
from ..io.lock import output_lock
from ..io.strips import FAR_APART_M, campaign_extents, check_common_frame, output_path
from ..parallel import Executor
from ..progress import log
from ..strips import collect_strips, dataset_and_inputs
from .kernel import count_distinct_campaigns

REPORT_FILES = ("occupancy_report.json", "occupancy_report.md")


@dataclass(frozen=True)
class OccupancyOptions:
    """The occupancy stage's options, the one place their defaults live (lt-occupancy's
    ``--help``, the pipeline's ``[occupancy]`` table, :func:`run`).

    ``voxel_size``: voxel edge [m]; ``tile_size``: tile edge [m], a whole number of voxels (memory
    is bounded by one tile's points; the counts do not depend on it); ``grid_origin``: x, y, z of a
    voxel corner [m]; ``chunk_size``: points per read / write block.
    """

    voxel_size: float = 0.05
    tile_size: float = 25.0
    grid_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    chunk_size: int = 1_000_000

    def __post_init__(self):
        origin = tuple(self.grid_origin)
        if len(origin) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin) \
                or not np.isfinite(origin).all():
            raise InputError("--grid-origin", f"expected 'X,Y,Z' in metres, got {self.grid_origin!r}",
                             "e.g. --grid-origin 0,0,0")
        object.__setattr__(self, "grid_origin", tuple(float(v) for v in origin))

    @property
    def grid(self) -> Grid:
        return Grid(self.voxel_size, self.tile_size, tuple(self.grid_origin))

    def reported(self) -> dict:
        """The options as ``occupancy_report.json`` records them (its key names since version 1)."""
        return {"voxel": self.voxel_size, "tile": self.tile_size, "grid_origin": self.grid_origin,
                "chunk_size": self.chunk_size}


def _tile_codes(xyz: np.ndarray, grid: Grid):
    ix, iy, iz = grid.voxel_indices(xyz)
    tx, ty = grid.tile_of(ix, iy)
    return tx, ty, grid.pack_local(ix, iy, iz)


def _moved(chunk, transforms):
    xyz = chunk.xyz
    return xyz if transforms is None else transforms.apply(xyz)


def _tile_runs(tx: np.ndarray, ty: np.ndarray):
    """Stable grouping of a chunk's points by tile: (order, [(tile, start, stop), ...])."""
    if not len(tx):
        return np.zeros(0, dtype=np.int64), []
    bx, by = tx.min(), ty.min()
    code = (tx - bx) * (int(ty.max() - by) + 1) + (ty - by)
    order = np.argsort(code, kind="stable")
    sc = code[order]
    cuts = np.flatnonzero(np.r_[True, sc[1:] != sc[:-1], True])
    runs = [((int(tx[order[a]]), int(ty[order[a]])), int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]
    return order, runs


def _tile_dir(work: str, tile) -> Path:
    return Path(work) / f"{tile[0]}_{tile[1]}"


@dataclass(frozen=True)
class BucketSummary:
    strip: int
    points: int
    tiles: tuple


def bucket_strip(strip, work_dir: str, opt: OccupancyOptions, transforms=None) -> BucketSummary:
    """Pass 1: every point's voxel key into its tile's file for this strip.

    Idempotent, so a retried task (a worker died) counts nothing twice: the strip's file of a tile
    is started afresh the first time this call touches it (``.partial``) and only renamed to
    ``.keys`` when the whole strip is bucketed, replacing whatever an earlier try left.
    """
    grid = opt.grid
    touched = set()
    points = 0
    for chunk in LasSource(strip.path).chunks(opt.chunk_size):
        chunk.check_finite(strip.path)
        points += len(chunk)
        tx, ty, keys = _tile_codes(_moved(chunk, transforms), grid)
        order, runs = _tile_runs(tx, ty)
        keys = keys[order]
        for tile, a, b in runs:
            d = _tile_dir(work_dir, tile)
            d.mkdir(parents=True, exist_ok=True)
            with open(d / f"s{strip.index}.keys.partial", "ab" if tile in touched else "wb") as fh:
                keys[a:b].tofile(fh)
            touched.add(tile)
    for tile in touched:
        d = _tile_dir(work_dir, tile)
        os.replace(d / f"s{strip.index}.keys.partial", d / f"s{strip.index}.keys")
    return BucketSummary(strip.index, points, tuple(sorted(touched)))


@dataclass(frozen=True)
class TileSummary:
    tile: tuple
    points: int
    voxels: int
    campaigns_seen: int
    peak_bytes: int
    count_histogram: tuple        # points with v_count = 0, 1, ..., N


def count_tile(tile: tuple, work_dir: str, strip_campaigns: dict, n_campaigns: int) -> TileSummary:
    """Pass 2: distinct campaigns per voxel for one tile; counts written per strip."""
    d = _tile_dir(work_dir, tile)
    files = sorted(d.glob("s*.keys"), key=lambda p: int(p.stem[1:]))
    keys_parts, camp_parts, sizes = [], [], []
    dtype = np.uint8 if n_campaigns <= 255 else np.uint16
    for f in files:
        k = np.fromfile(f, dtype=np.int64)
        keys_parts.append(k)
        camp_parts.append(np.full(len(k), strip_campaigns[int(f.stem[1:])], dtype=dtype))
        sizes.append(len(k))
    keys = np.concatenate(keys_parts) if keys_parts else np.zeros(0, np.int64)
    camps = np.concatenate(camp_parts) if camp_parts else np.zeros(0, dtype)
    del keys_parts, camp_parts
    counts, stats = count_distinct_campaigns(keys, camps, n_campaigns, return_stats=True)
    start = 0
    for f, n in zip(files, sizes):
        # The keys stay (the work directory goes at the end): a retried task finds them all again.
        counts[start:start + n].tofile(f.with_suffix(".v"))
        start += n
    hist = np.bincount(counts, minlength=n_campaigns + 1)
    return TileSummary(tuple(tile), len(keys), stats.voxels, int(np.count_nonzero(np.bincount(camps, minlength=n_campaigns))), stats.peak_bytes,
                       tuple(int(v) for v in hist))


@dataclass(frozen=True)
class StripResult:
    strip: int
    path: str
    points: int
    mean_v_norm: float


def write_strip(strip, work_dir: str, out_dir: str, opt: OccupancyOptions, n_campaigns: int, transforms=None,
                overwrite: bool = False, epsg: int | None = None, creation_date=None) -> StripResult:
    """Pass 3: the strip with ``v_count`` / ``v_norm`` added, every field kept."""
    grid = opt.grid
    dst = output_path(out_dir, Path(strip.relative))
    offsets: dict = {}
    total = 0
    vsum = 0.0
    src = LasSource(strip.path)
    if epsg is None:
        crs = src.summary().crs
        epsg = int(crs.split(":")[1]) if crs and crs.startswith("EPSG:") else None
    with LasWriter(dst, overwrite=overwrite, epsg=epsg, creation_date=creation_date) as w:
        for chunk in src.chunks(opt.chunk_size):
            tx, ty, _ = _tile_codes(_moved(chunk, transforms), grid)
            order, runs = _tile_runs(tx, ty)
            v = np.empty(len(chunk), dtype=np.uint16)
            for tile, a, b in runs:
                f = _tile_dir(work_dir, tile) / f"s{strip.index}.v"
                at = offsets.get(tile, 0)
                got = np.fromfile(f, dtype=np.uint16, count=b - a, offset=2 * at)
                if len(got) != b - a:
                    raise InputError(strip.path, "the strip changed while occupancy was computed", "run again")
                v[order[a:b]] = got
                offsets[tile] = at + (b - a)
            v_norm = (v / np.float32(n_campaigns)).astype(np.float32)
            w.write(chunk.with_fields(v_count=v, v_norm=v_norm))
            total += len(chunk)
            vsum += float(v_norm.sum(dtype=np.float64))
    return StripResult(strip.index, str(dst), total, vsum / total if total else float("nan"))


@dataclass(frozen=True)
class OccupancyReport:
    """Counts over the run: :meth:`to_dict` is ``occupancy_report.json``, :meth:`markdown` its
    ``.md``; ``outputs`` names the report files :func:`run` wrote."""

    campaigns: tuple
    n_campaigns: int
    options: dict
    aligned_with: str | None
    strips: tuple
    tiles: tuple
    points: int
    count_histogram: tuple
    max_tile_points: int
    max_tile_peak_bytes: int
    outputs: dict = field(default_factory=dict, compare=False)   # name -> path written by run()

    def to_dict(self) -> dict:
        out = asdict(self)
        del out["outputs"]
        return out

    def summary_line(self) -> str:
        """What lt-occupancy prints: points, tiles, campaigns and the largest tile."""
        return (f"{self.points} points in {len(self.tiles)} tiles over {self.n_campaigns} campaigns; largest tile "
                f"{self.max_tile_points} points ({self.max_tile_peak_bytes / 2**20:.0f} MiB)")

    def markdown(self) -> str:
        n = self.n_campaigns
        hist = np.asarray(self.count_histogram, dtype=float)
        share = hist / max(hist.sum(), 1)
        lines = [f"# Voxel occupancy over {n} campaigns", "",
                 f"{self.points:,} points, voxels of {self.options['voxel']} m, tiles of {self.options['tile']} m "
                 f"({len(self.tiles)} tiles; largest {self.max_tile_points:,} points, "
                 f"{self.max_tile_peak_bytes / 2**20:.0f} MiB peak).",
                 f"Alignment: {self.aligned_with or 'none (coordinates as given)'}.", "",
                 "| v_count | points | share |", "|---|---|---|"]
        lines += [f"| {k} | {int(hist[k]):,} | {share[k]:.3f} |" for k in range(1, n + 1)]
        return "\n".join(lines) + "\n"


def compute_occupancy(strips, campaigns: list[str], out_dir, opt: OccupancyOptions, executor=None,
                      transforms: dict | None = None, aligned_with: str | None = None, overwrite: bool = False,
                      epsg: int | None = None, work_root=None, creation_date=None) -> OccupancyReport:
    """Run the three passes; strips are :class:`toolkit.io.strips.StripRef`; returns the report."""
    opt.grid  # validates voxel / tile sizes before any work
    n = len(campaigns)
    ex = executor or Executor("sync")
    work = Path(work_root or out_dir) / f"{TMP_PREFIX}occupancy-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    tf = [None if transforms is None else transforms.get(s.campaign) for s in strips]
    try:
        buckets = ex.map(_bucket_task, list(zip(strips, tf)), desc="bucket strips", unit="strip",
                         work_dir=str(work), opt=opt)
        tiles = sorted({t for b in buckets for t in b.tiles})
        strip_campaigns = {s.index: s.campaign_index for s in strips}
        tile_results = ex.map(count_tile, tiles, desc="count tiles", unit="tile", work_dir=str(work),
                              strip_campaigns=strip_campaigns, n_campaigns=n)
        results = ex.map(_write_task, list(zip(strips, tf)), desc="write strips", unit="strip", work_dir=str(work),
                         out_dir=str(out_dir), opt=opt, n_campaigns=n, overwrite=overwrite, epsg=epsg,
                         creation_date=creation_date)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    hist = np.zeros(n + 1, dtype=np.int64)
    for t in tile_results:
        hist += np.asarray(t.count_histogram)
    return OccupancyReport(tuple(campaigns), n, opt.reported(), aligned_with, tuple(results), tuple(tile_results),
                           int(hist.sum()), tuple(int(v) for v in hist),
                           max((t.points for t in tile_results), default=0),
                           max((t.peak_bytes for t in tile_results), default=0))


def _bucket_task(item, work_dir: str, opt: OccupancyOptions) -> BucketSummary:
    strip, transforms = item
    return bucket_strip(strip, work_dir, opt, transforms)


def _write_task(item, work_dir: str, out_dir: str, opt: OccupancyOptions, n_campaigns: int, overwrite: bool,
                epsg, creation_date=None) -> StripResult:
    strip, transforms = item
    return write_strip(strip, work_dir, out_dir, opt, n_campaigns, transforms, overwrite, epsg, creation_date)


def write_occupancy_report(report: OccupancyReport, out_dir, overwrite: bool = True) -> dict[str, Path]:
    out_dir = Path(out_dir)
    paths = {"report": out_dir / "occupancy_report.json", "markdown": out_dir / "occupancy_report.md"}
    write_text_atomic(paths["report"], json.dumps(report.to_dict(), indent=1), overwrite=overwrite)
    write_text_atomic(paths["markdown"], report.markdown(), overwrite=overwrite)
    return paths


def run(inputs=None, out=None, options: OccupancyOptions | None = None, *, dataset=None, transforms=None,
        executor=None, overwrite: bool = False, creation_date=None) -> OccupancyReport:
    """v_count / v_norm for every point of every strip: ``<out>/<campaign>/<strip>.laz`` plus
    ``occupancy_report.json`` / ``.md``.

    ``inputs``: strip directories laid out ``<dir>/<campaign>/<strip>.laz`` (a path or a list), or a
    dataset (an opened :class:`~toolkit.dataset.Dataset`, its directory or its ``dataset.toml``);
    ``dataset=`` adds a manifest to strip directories. ``transforms``: lt-align's
    ``transforms.json`` (a path), or a mapping campaign -> :class:`~toolkit.geometry.transforms.TileTransforms`
    (e.g. ``toolkit.align.run(...).transforms()``), applied before voxelising; None: coordinates as
    given. ``executor``: a :class:`~toolkit.parallel.Executor` (None: in-process);
    ``creation_date``: the LAS header date (None: today). Every output is checked for collisions
    before anything is written (:class:`~toolkit.errors.OutputExistsError` unless ``overwrite``).
    """
    opt = OccupancyOptions() if options is None else options
    dataset, inputs = dataset_and_inputs(inputs, dataset)
    if out is None:
        raise InputError("--out", "no output directory given", "pass --out DIR")
    out = Path(out)
    with output_lock(out, "lt-occupancy"):
        opt.grid   # the voxel and tile sizes before anything is read
        strips, campaigns, epsg = collect_strips(dataset, inputs)
        for name in REPORT_FILES:
            check_writable(out / name, overwrite)
        for s in strips:
            check_writable(output_path(out, Path(s.relative)), overwrite)
        extents = campaign_extents(strips, campaigns)
        check_common_frame(extents, campaigns[0], FAR_APART_M)
        tiles, aligned_with = _transforms(transforms, campaigns)
        out.mkdir(parents=True, exist_ok=True)
        ex = executor or Executor("sync")
        with ex if ex.client is None else contextlib.nullcontext():
            report = compute_occupancy(strips, campaigns, out, opt, ex, tiles, aligned_with, overwrite=overwrite,
                                       epsg=epsg, creation_date=creation_date)
        paths = write_occupancy_report(report, out, overwrite=True)
        log.warning("%s", report.summary_line())
    return replace(report, outputs=paths)


def _transforms(transforms, campaigns: list[str]):
    """(campaign -> TileTransforms or None, the report's ``aligned_with``) of :func:`run`'s argument."""
    if transforms is None:
        return None, None
    if isinstance(transforms, (str, Path)):
        reference, tiles = load_transforms(transforms)
        where, aligned_with = transforms, f"{transforms} (onto {reference})"
    else:
        tiles, where, aligned_with = dict(transforms), "transforms", "transforms given by the caller"
    missing = [c for c in campaigns if c not in tiles]
    if missing:
        raise InputError(where, f"no transforms for campaign(s) {missing}", "run lt-align over the same campaigns")
    return tiles, aligned_with
