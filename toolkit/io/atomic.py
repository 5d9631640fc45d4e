"""Atomic writes: write to a temporary name beside the target, then rename.

A crash, a kill -9 or an error while writing leaves the previous file (or nothing) in place,
never a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

from ..errors import OutputExistsError

TMP_PREFIX = ".lt-tmp-"


def check_writable(path, overwrite: bool) -> Path:
    """Refuse to replace an existing output unless ``overwrite`` is set."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(str(path))
    return path


@contextlib.contextmanager
def atomic_path(path, overwrite: bool = True):
    """Yield a temporary path next to ``path``; on success rename it over ``path``.

    The temporary name keeps the suffix (``.laz`` stays ``.laz``) because some writers
    choose their format from it.
    """
    path = Path(path)
    check_writable(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{TMP_PREFIX}{uuid.uuid4().hex[:8]}-{path.name}")
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path, data: bytes, overwrite: bool = True) -> None:
    with atomic_path(path, overwrite) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path, text: str, overwrite: bool = True) -> None:
    write_bytes_atomic(path, text.encode("utf-8"), overwrite)
