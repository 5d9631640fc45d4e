"""Export the cleaned training set the way ML engineers load it.

Two forms, both cut into fixed-origin square tiles of ``tile_size`` metres (a point belongs to
tile ``floor((x, y) / tile_size)``, so tiles line up across runs and campaigns):

* ``laz/tile_<ix>_<iy>.laz`` — every point with all its fields, ``train_label`` (the final
  trainId, 255 = removed / void) and ``keep`` (1 = usable for training); for GIS tools also the
  strips' CRS (OGC WKT VLR), ``classification`` from ``train_label`` through the Cityscapes ->
  ASPRS table (``toolkit/asprs_classes.csv``: road 11, building 6, vegetation 5, terrain 2, the
  rest 64 + trainId, void / removed 1) and, with ``rgb="label"``, the Cityscapes colour of
  ``train_label`` as 16-bit RGB (point format 7; 8 when the points carry NIR);
* ``npy/tile_<ix>_<iy>/`` — ``points.npy`` (n, 3) float32 relative to the tile's ``origin`` (in
  ``meta.json``; float64 world coordinates would waste precision and memory in a network),
  ``features.npy`` (n, F) float32, ``labels.npy`` (n,) uint8 (255 = ignore), plus one
  ``class_map.json`` at the top (trainId -> name, colour; ignore index; feature names).
  Plain ``.npy`` files load with ``np.load(..., mmap_mode="r")`` and are byte-identical between
  runs (``.npz`` archives carry timestamps).

With ``per_strip`` (single-frame datasets from ``lt-import``, each frame in its own sensor
coordinates, overlapping the others) every strip is one tile ``frame_<strip stem>`` instead, its
``origin`` (0, 0, floor of its lowest z): a frame is a training sample as it was scanned.

Streaming: points are bucketed by tile into scratch pieces chunk by chunk, then each tile is
assembled on its own, so memory is bounded by one tile.

The stage: :func:`run` ``(inputs, out, ExportOptions(...))`` checks the options and the output
directory before writing anything and returns an :class:`ExportReport` (the pipeline's export
stage and notebooks call it; :func:`export_training_set` is the work itself).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InputError, OutputExistsError
from .io.atomic import atomic_path, write_text_atomic
from .io.las import LasSource, LasWriter
from .labels import ASPRS, CITYSCAPES, VOID_TRAIN_ID
from .progress import progress
from .records import PointCloud

DEFAULT_FEATURES = ("intensity",)


def final_labels(cloud: PointCloud) -> tuple[np.ndarray, np.ndarray]:
    """(train_label, keep) of each point from the cleaning fields, else the majority label."""
    if "clean_label" in cloud:
        label = cloud["clean_label"].astype(np.uint8)
        keep = cloud["keep"].astype(bool) if "keep" in cloud else label != VOID_TRAIN_ID
    elif "label" in cloud:
        label = cloud["label"].astype(np.uint8)
        keep = label != VOID_TRAIN_ID
    else:
        raise InputError("export", "points have neither clean_label nor label", "run lt-transfer (and lt-clean) first")
    label = np.where(keep, label, VOID_TRAIN_ID).astype(np.uint8)
    return label, keep & (label != VOID_TRAIN_ID)


def _feature_matrix(cloud: PointCloud, names: Sequence[str]) -> np.ndarray:
    cols = []
    for name in names:
        if name not in cloud:
            raise InputError("export.features", f"points have no field {name!r}",
                             f"choose from {', '.join(cloud.field_names)}")
        col = cloud[name].astype(np.float32)
        if name == "intensity":
            col = col / 65535.0
        cols.append(col)
    return np.stack(cols, axis=1) if cols else np.zeros((len(cloud), 0), np.float32)


def strips_crs(strips: Sequence[Path]):
    """The one CRS of all ``strips`` (pyproj.CRS), None when none has one; refuses a mix."""
    found = {}
    for strip in strips:
        crs = LasSource(strip).crs
        if crs is not None:
            found.setdefault(crs.to_wkt(), (crs, strip))
    if len(found) > 1:
        (a, pa), (b, pb) = list(found.values())[:2]
        raise InputError("export", f"strips in different CRS: {pa} ({a.name}) and {pb} ({b.name})",
                         "reproject the campaigns into one CRS first")
    return next(iter(found.values()))[0] if found else None


def label_rgb(train_label: np.ndarray) -> dict[str, np.ndarray]:
    """16-bit LAS red/green/blue of each trainId's Cityscapes colour (void black)."""
    rgb = CITYSCAPES.palette()[train_label].astype(np.uint16) * 257
    return {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}


def check_values(tile_size: float, formats: Sequence[str], rgb: str) -> None:
    """The export options' values: one line per problem, before anything is written."""
    if rgb not in ("label", "none", "keep"):
        raise InputError("export.rgb", f"unknown value {rgb!r}",
                         "use label (Cityscapes colours), keep (the points' own RGB) or none")
    if not tile_size > 0:
        raise InputError("export.tile_size", f"must be > 0 metres, got {tile_size}", "")
    unknown = set(formats) - {"laz", "las", "npy"}
    if unknown:
        raise InputError("export.formats", f"unknown formats {sorted(unknown)}", "use laz, las and/or npy")


def export_training_set(strips: Sequence[Path], out_dir: Path, tile_size: float = 50.0,
                        formats: Sequence[str] = ("laz", "npy"), features: Sequence[str] = DEFAULT_FEATURES,
                        chunk_size: int = 1_000_000, per_strip: bool = False, rgb: str = "label",
                        creation_date=None) -> dict:
    """Cut ``strips`` into tiles under ``out_dir`` (see the module docstring); the summary as a dict.
    ``creation_date`` (a ``datetime.date``) goes into every LAS header (None: LasWriter's default)."""
    out_dir = Path(out_dir)
    check_values(tile_size, formats, rgb)
    crs = strips_crs(strips)
    scratch = out_dir / ".tiles.scratch"
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir(parents=True)
    piece = 0
    tiles: dict[tuple[int, int], list[Path]] = {}
    names: dict[tuple[int, int], str] = {}
    for j, strip in enumerate(progress(list(strips), desc="export: bucket", unit="strip")):
        if per_strip:
            names[(j, 0)] = f"frame_{Path(strip).stem}"
        for chunk in LasSource(strip).chunks(chunk_size):
            label, keep = final_labels(chunk)
            added = {"train_label": label, "keep": keep.astype(np.uint8)}
            if rgb == "label":
                added.update(label_rgb(label))
            elif rgb == "none":
                chunk = chunk.drop_fields(*[c for c in ("red", "green", "blue") if c in chunk])
            chunk = chunk.with_fields(**added)
            if per_strip:
                ix, iy = np.full(len(chunk), j, dtype=np.int64), np.zeros(len(chunk), dtype=np.int64)
            else:
                ix = np.floor(chunk["x"] / tile_size).astype(np.int64)
                iy = np.floor(chunk["y"] / tile_size).astype(np.int64)
            order = np.lexsort((iy, ix))
            keys = np.stack([ix[order], iy[order]], axis=1)
            starts = np.flatnonzero(np.r_[True, (np.diff(keys, axis=0) != 0).any(axis=1)])
            ends = np.r_[starts[1:], len(order)]
            for s, e in zip(starts, ends):
                key = (int(keys[s, 0]), int(keys[s, 1]))
                path = scratch / f"{piece:08d}.npy"
                np.save(path, chunk.data[order[s:e]], allow_pickle=False)
                tiles.setdefault(key, []).append(path)
                piece += 1
    summary = {"tile_size": tile_size, "tiles": len(tiles), "per_frame": per_strip, "points": 0, "kept": 0,
               "features": list(features),
               "crs": (f"EPSG:{crs.to_epsg()}" if crs.to_epsg() else crs.name) if crs is not None else None,
               "rgb": rgb, "class_counts": {}}
    counts = np.zeros(256, dtype=np.int64)
    for key in progress(sorted(tiles), desc="export: tiles", unit="tile"):
        data = np.concatenate([np.load(p, allow_pickle=False) for p in tiles[key]])
        cloud = PointCloud(data)
        name = names.get(key, f"tile_{key[0]}_{key[1]}") if per_strip else f"tile_{key[0]}_{key[1]}"
        summary["points"] += len(cloud)
        summary["kept"] += int(cloud["keep"].sum())
        counts += np.bincount(cloud["train_label"], minlength=256)
        for fmt in formats:
            if fmt in ("laz", "las"):
                with LasWriter(out_dir / fmt / f"{name}.{fmt}", overwrite=True, crs=crs,
                               classification_from="train_label", creation_date=creation_date) as w:
                    w.write(cloud)
        if "npy" in formats:
            tile_dir = out_dir / "npy" / name
            corner = (0.0, 0.0) if per_strip else (key[0] * tile_size, key[1] * tile_size)
            origin = np.array([corner[0], corner[1], float(np.floor(cloud["z"].min()))])
            arrays = {
                "points": (cloud.xyz - origin).astype(np.float32),
                "features": _feature_matrix(cloud, features),
                "labels": cloud["train_label"].astype(np.uint8),
            }
            for arr_name, arr in arrays.items():
                with atomic_path(tile_dir / f"{arr_name}.npy") as tmp:
                    with open(tmp, "wb") as fh:
                        np.save(fh, arr, allow_pickle=False)
            write_text_atomic(tile_dir / "meta.json", json.dumps(
                {"origin": origin.tolist(), "tile": name if per_strip else list(key), "tile_size": tile_size,
                 "points": len(cloud), "crs": summary["crs"], "crs_wkt": crs.to_wkt() if crs is not None else None},
                indent=2))
    shutil.rmtree(scratch)
    summary["class_counts"] = {CITYSCAPES.names[CITYSCAPES.bins_from_train_ids(np.array([t]))[0]]: int(counts[t])
                               for t in range(256) if counts[t] and (t < 19 or t == VOID_TRAIN_ID)}
    if "npy" in formats:
        class_map = {
            "ignore_index": VOID_TRAIN_ID,
            "classes": [{"train_id": int(t), "name": n, "color": [int(c) for c in col]}
                        for t, n, col in zip(CITYSCAPES.train_ids[:19], CITYSCAPES.names[:19], CITYSCAPES.colors[:19])],
            "features": list(features),
            "points": "float32 metres relative to meta.json origin (world CRS)",
            "crs": summary["crs"],
            "asprs_classification": {CITYSCAPES.names[i]: int(ASPRS.code[t]) for i, t in enumerate(CITYSCAPES.train_ids)},
        }
        write_text_atomic(out_dir / "npy" / "class_map.json", json.dumps(class_map, indent=2))
    return summary


# -- the stage -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ExportOptions:
    """Options of the training-set export (the pipeline's ``[export]`` table).

    tile_size: tile edge in metres (tiles start at multiples of it).
    formats: any of ``laz``, ``las``, ``npy``.
    features: point fields stacked into ``features.npy`` (intensity scaled to 0..1).
    rgb: LAS colour: ``label`` (Cityscapes colour of the training label), ``keep`` (the points' own) or ``none``.
    per_strip: one tile per strip (``frame_<stem>``), for single-frame datasets.
    chunk_size: points per read block.
    """

    tile_size: float = 50.0
    formats: tuple[str, ...] = ("laz", "npy")
    features: tuple[str, ...] = DEFAULT_FEATURES
    rgb: str = "label"
    per_strip: bool = False
    chunk_size: int = 1_000_000


@dataclass(frozen=True)
class ExportReport:
    """What :func:`run` exported: ``to_dict()`` is the summary the pipeline's marker records."""

    summary: dict

    @property
    def tiles(self) -> int:
        return int(self.summary["tiles"])

    @property
    def points(self) -> int:
        return int(self.summary["points"])

    @property
    def kept(self) -> int:
        return int(self.summary["kept"])

    def to_dict(self) -> dict:
        return dict(self.summary)

    def summary_line(self) -> str:
        return f"{self.points:,} points in {self.tiles} tiles, {self.kept:,} kept for training"

    def markdown(self) -> str:
        rows = "\n".join(f"| {k} | {v:,} |" for k, v in self.summary.get("class_counts", {}).items())
        return (f"# Training set\n\n{self.summary_line()} (tile size {self.summary['tile_size']} m).\n\n"
                f"| class | points |\n|---|---:|\n{rows}\n")


def run(inputs, out, options: ExportOptions | None = None, *, overwrite: bool = False,
        creation_date=None) -> ExportReport:
    """Export the strips ``inputs`` (files or directories of strips) as the training set in ``out``.

    Every option is checked and every collision found before anything is written (an existing
    ``laz/``, ``las/`` or ``npy/`` tree needs ``overwrite=True``); the output directory is locked
    while it is written. ``creation_date`` goes into every LAS header.
    """
    from .io.lock import output_lock
    from .io.strips import find_strips

    options = ExportOptions() if options is None else options
    check_values(options.tile_size, options.formats, options.rgb)
    strips = [p for _, p in find_strips(inputs, "export")]
    out = Path(out)
    if not overwrite:
        for sub in set(options.formats):
            if (out / sub).exists():
                raise OutputExistsError(str(out / sub))
    with output_lock(out, "export"):
        summary = export_training_set(strips, out, tile_size=options.tile_size, formats=options.formats,
                                      features=options.features, chunk_size=options.chunk_size,
                                      per_strip=options.per_strip, rgb=options.rgb, creation_date=creation_date)
    return ExportReport(summary)
