"""Directories of strips: how stages find their inputs and lay out their outputs.

Every stage reads LAS/LAZ strips and writes the same strips with more fields. A stage's output
directory mirrors its input's layout — ``<out>/<campaign>/<strip>.laz`` — so the next stage can
take it as input, and files are matched across stages by that relative path. A strip keeps its
input's suffix unless the output directory declares a format (``.lt-points.json``, see
:func:`declare_points_format`): the pipeline writes its intermediate strips as uncompressed LAS
that way, and every reader takes ``.las`` and ``.laz`` alike.

Stages that compare campaigns (lt-align, lt-occupancy) see each strip as a :class:`StripRef` (its
campaign from the directory layout, or from the strip's ``campaign_id`` field) and check from the
LAS headers alone that the campaigns share one coordinate system (:func:`campaign_extents`,
:func:`check_common_frame`). With a dataset manifest, :func:`toolkit.strips.collect_strips` builds
the same references from the manifest's campaigns.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import TMP_PREFIX
from .las import LasSource

POINT_SUFFIXES = (".las", ".laz")
# Campaign bounding boxes farther apart than this are taken for different coordinate systems.
FAR_APART_M = 1000.0


def find_strips(inputs, where: str = "--in") -> list[tuple[Path, Path]]:
    """(relative path, absolute path) of every LAS/LAZ file under the given files/directories.

    Temporary files of interrupted writes are skipped. Sorted, so every run sees one order.
    """
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    found = []
    for item in inputs:
        item = Path(item)
        if item.is_dir():
            for p in sorted(item.rglob("*")):
                if p.suffix.lower() in POINT_SUFFIXES and not p.name.startswith(TMP_PREFIX) and p.is_file():
                    found.append((p.relative_to(item), p))
        elif item.is_file() and item.suffix.lower() in POINT_SUFFIXES:
            found.append((Path(item.name), item))
        elif not item.exists():
            raise InputError(item, "not found", f"pass LAS/LAZ files or directories of them to {where}")
        else:
            raise InputError(item, "not a LAS/LAZ file", f"pass .las/.laz files or directories to {where}")
    if not found:
        raise InputError(", ".join(str(i) for i in inputs), "no LAS/LAZ strips found",
                         f"point {where} at a stage output directory or at strip files")
    return found


#: The file in an output directory that fixes the format of the strips written into it
#: (:func:`declare_points_format`); without it an output strip keeps its input's suffix.
POINTS_FORMAT_FILE = ".lt-points.json"


def declare_points_format(out_dir, suffix: str) -> Path:
    """Say that strips written into ``out_dir`` are ``.las`` (uncompressed) or ``.laz`` files,
    whatever their inputs were: what the pipeline does for its intermediate stages, so only the
    export pays LAZ compression. Written atomically; returns the declaration's path."""
    import json

    from .atomic import write_text_atomic

    suffix = _checked_suffix(suffix, f"{out_dir}: points format")
    path = Path(out_dir) / POINTS_FORMAT_FILE
    write_text_atomic(path, json.dumps({"suffix": suffix}) + "\n", overwrite=True)
    return path


def declared_points_format(out_dir) -> str | None:
    """The suffix ``out_dir`` declares for its strips (``.las`` / ``.laz``), or None."""
    import json

    path = Path(out_dir) / POINTS_FORMAT_FILE
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text(encoding="utf-8")).get("suffix")
    except (OSError, ValueError, AttributeError):
        value = None
    return _checked_suffix(value, str(path))


def _checked_suffix(suffix, where: str) -> str:
    if not isinstance(suffix, str) or suffix.lower() not in POINT_SUFFIXES:
        raise InputError(where, f"points format {suffix!r} is neither .las nor .laz",
                         f'write {{"suffix": ".las"}} or {{"suffix": ".laz"}} there, or remove the file')
    return suffix.lower()


def output_path(out_dir, relative: Path, suffix: str | None = None) -> Path:
    """Where a stage writes the strip that has ``relative`` path in its input: the same relative
    path under ``out_dir``, with ``suffix`` if given, else the suffix ``out_dir`` declares
    (:func:`declare_points_format`), else the input's own."""
    rel = Path(relative)
    if suffix is None:
        suffix = declared_points_format(out_dir)
    if suffix is not None:
        rel = rel.with_suffix(suffix)
    return Path(out_dir) / rel


# -- strips of several campaigns ------------------------------------------------------------------

@dataclass(frozen=True)
class StripRef:
    """One input strip: its index in the run, its campaign, its file and its path relative to the input."""

    index: int
    campaign: str
    campaign_index: int
    path: str
    relative: str


def campaign_of(relative: Path, path: Path) -> str:
    """The campaign of a strip found under an input directory: its first directory
    (``<dir>/<campaign>/<strip>.laz``), else its ``campaign_id`` field."""
    relative = Path(relative)
    return relative.parts[0] if len(relative.parts) >= 2 else _campaign_from_field(Path(path))


def _campaign_from_field(path: Path) -> str:
    src = LasSource(path)
    if "campaign_id" not in src.extra_names:
        raise InputError(path, "strip lies directly in the input directory and has no campaign_id field",
                         "lay strips out as <dir>/<campaign>/<strip>.laz")
    first = next(src.chunks(1), None)
    return f"campaign_{int(first['campaign_id'][0]) if first is not None and len(first) else 0}"


@dataclass(frozen=True)
class CampaignExtent:
    campaign: str
    points: int
    bounds_min: tuple
    bounds_max: tuple
    crs: str | None


def campaign_extents(strips: list[StripRef], names: list[str]) -> list[CampaignExtent]:
    """Bounding box, point count and CRS of every campaign from the strip headers (no points read)."""
    lo = {n: np.full(3, np.inf) for n in names}
    hi = {n: np.full(3, -np.inf) for n in names}
    count = {n: 0 for n in names}
    crs: dict[str, set] = {n: set() for n in names}
    for s in strips:
        src = LasSource(s.path)
        if src.point_count:
            lo[s.campaign] = np.minimum(lo[s.campaign], np.asarray(src.header.mins, dtype=float))
            hi[s.campaign] = np.maximum(hi[s.campaign], np.asarray(src.header.maxs, dtype=float))
        count[s.campaign] += src.point_count
        crs[s.campaign].add(src.summary().crs)
    out = []
    for n in names:
        known = sorted(c for c in crs[n] if c)
        if len(known) > 1:
            raise InputError(n, f"strips of campaign {n!r} are in different coordinate systems ({', '.join(known)})",
                             "reproject them to one CRS first (e.g. pdal translate with filters.reprojection)")
        out.append(CampaignExtent(n, count[n], tuple(lo[n]), tuple(hi[n]), known[0] if known else None))
    return out


def check_common_frame(extents: list[CampaignExtent], reference: str, margin: float) -> None:
    """Refuse campaigns in another CRS or without any overlap with the reference (one clear line)."""
    ref = next(e for e in extents if e.campaign == reference)
    for e in extents:
        if e.points == 0:
            raise InputError(e.campaign, "campaign has no points", "leave it out or check its strips")
        if e.crs and ref.crs and e.crs != ref.crs:
            raise InputError(e.campaign, f"campaign is in {e.crs} but the reference {reference!r} is in {ref.crs}",
                             "reproject the campaigns into one coordinate system first")
        if e is ref:
            continue
        gap = np.maximum(0.0, np.maximum(np.subtract(e.bounds_min[:2], ref.bounds_max[:2]),
                                         np.subtract(ref.bounds_min[:2], e.bounds_max[:2])))
        dist = float(np.hypot(*gap))
        if dist > FAR_APART_M:
            raise InputError(e.campaign, f"campaign lies {dist / 1000:.1f} km from the reference {reference!r} "
                             "(bounding boxes): different coordinate systems?",
                             "check the campaigns' CRS / EPSG and reproject them into one")
        if dist > margin:
            raise InputError(e.campaign, f"campaign does not overlap the reference {reference!r} "
                             f"(bounding boxes {dist:.1f} m apart)",
                             "align only campaigns that cover the same route, or choose another --reference")
