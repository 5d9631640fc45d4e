"""The import stage as one library call: :func:`run` with :class:`ImportOptions`.

    >>> from toolkit.importers import FORMATS, ImportOptions
    >>> FORMATS, ImportOptions().scans_per_strip
    (('kitti-object', 'kitti-odometry', 'nuscenes'), 100)

``run("kitti-object", "kitti/training", "ds_kitti")`` writes the dataset directory and returns an
:class:`ImportReport` (the content of its ``import.json``); ``lt-import`` is a thin face of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputError
from ..io.lock import output_file_lock
from ..io.textfiles import load_json
from .kitti import import_kitti_object
from .nuscenes import import_nuscenes
from .odometry import import_kitti_odometry

__all__ = ["FORMATS", "ImportOptions", "ImportReport", "run"]

FORMATS = ("kitti-object", "kitti-odometry", "nuscenes")


@dataclass(frozen=True)
class ImportOptions:
    """``name`` — dataset and campaign name ("": the source directory's name); ``frames`` —
    kitti-object: only these frames (e.g. ``("000000", "000007")``; empty: all); ``calib`` —
    kitti-odometry: the calibration file ("": ``SOURCE/calib.txt``); ``scans_per_strip`` —
    kitti-odometry with poses: scans written into one strip."""

    name: str = ""
    frames: tuple[str, ...] = ()
    calib: str = ""
    scans_per_strip: int = 100

    def __post_init__(self):
        for key, default in (("name", ""), ("frames", ()), ("calib", "")):
            value = getattr(self, key)
            if value is None:
                object.__setattr__(self, key, default)
            elif isinstance(value, Path):
                object.__setattr__(self, key, str(value))
            elif isinstance(value, list):
                object.__setattr__(self, key, tuple(value))


@dataclass(frozen=True)
class ImportReport:
    """What an import wrote: the manifest's path and the content of ``import.json`` (source, name,
    kind, strips, points, images, cameras, boxes, notes)."""

    manifest: str
    content: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dict(self.content)

    def summary_line(self) -> str:
        return (f"wrote {self.manifest}; next: lt-segment --dataset {Path(self.manifest).parent} (label images), "
                "then lt-transfer")

    def markdown(self) -> str:
        c = self.content
        return "\n".join(["# Import", "", f"{c.get('source', '?')} → {self.manifest}: {c.get('strips')} strips, "
                          f"{c.get('points', 0):,} points, {c.get('images')} images", ""])


def run(kind: str, source, out, options: ImportOptions | None = None, *, overwrite: bool = False,
        creation_date=None) -> ImportReport:
    """Import ``source`` (a KITTI object split, a KITTI odometry / SemanticKITTI sequence or a
    nuScenes keyframe, by ``kind``) as the dataset directory ``out``.

    The dataset is written into a temporary directory beside ``out`` and renamed at the end (an
    existing ``out`` needs ``overwrite``). ``creation_date``: the LAS header date of every strip
    (None: LasWriter's default).
    """
    options = ImportOptions() if options is None else options
    if kind not in FORMATS:
        raise InputError("format", f"unknown source format {kind!r}", f"use one of {', '.join(FORMATS)}")
    # The sibling lock .lt-lock.<name>: ``out`` must not exist before the rename (toolkit.io.lock).
    with output_file_lock(out, "lt-import"):
        manifest = _import(kind, source, out, options, overwrite, creation_date)
    content = load_json(Path(manifest).parent / "import.json", "import report")
    return ImportReport(str(manifest), content)


def _import(kind, source, out, options: ImportOptions, overwrite: bool, creation_date):
    name = options.name or None
    if kind == "kitti-object":
        manifest = import_kitti_object(source, out, overwrite, name, list(options.frames) or None,
                                       creation_date=creation_date)
    elif kind == "kitti-odometry":
        manifest = import_kitti_odometry(source, out, overwrite, name, Path(options.calib) if options.calib else None,
                                         options.scans_per_strip, creation_date=creation_date)
    elif kind == "nuscenes":
        manifest = import_nuscenes(source, out, overwrite, name, creation_date=creation_date)
    else:
        raise InputError("format", f"unknown source format {kind!r}", f"use one of {', '.join(FORMATS)}")
    return manifest
