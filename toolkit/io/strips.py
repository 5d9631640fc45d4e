"""Directories of strips: how stages find their inputs and lay out their outputs.

Every stage reads LAS/LAZ strips and writes the same strips with more fields. A stage's output
directory mirrors its input's layout — ``<out>/<campaign>/<strip>.laz`` — so the next stage can
take it as input, and files are matched across stages by that relative path.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .atomic import TMP_PREFIX

POINT_SUFFIXES = (".las", ".laz")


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


def output_path(out_dir, relative: Path, suffix: str | None = None) -> Path:
    """Where a stage writes the strip that has ``relative`` path in its input."""
    rel = Path(relative)
    if suffix is not None:
        rel = rel.with_suffix(suffix)
    return Path(out_dir) / rel
