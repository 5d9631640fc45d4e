"""Names that become paths: one check for every manifest name used as a file or folder name.

A campaign name, a strip's file name, a camera name, an image stem or a tile name from a manifest
becomes one component of an output path (``<out>/<campaign>/<strip>.laz``). :func:`safe_component`
refuses anything that could leave its directory or confuse a file system — ``..``, an absolute
path, a path separator, a control character (newline, NUL, …), an empty or blank name, a name
ending in a dot or a space — with one line naming where the name came from and how to fix it.

:func:`check_unique_outputs` finds output paths that coincide — exactly, or after Unicode NFC
normalisation and case folding (the same file on macOS / Windows file systems) — *before*
anything is written, so two inputs can never silently share one output file.
"""

from __future__ import annotations

import os
import unicodedata
from pathlib import Path
from typing import Iterable

from ..errors import InputError

#: Longest component we write (bytes, UTF-8); most file systems stop at 255.
MAX_COMPONENT_BYTES = 200


def name_problem(name) -> str | None:
    """Why ``name`` cannot be one path component, or None when it can."""
    if not isinstance(name, str):
        return f"expected a text name, got {type(name).__name__} {name!r}"
    if not name.strip():
        return "is empty"
    if name in (".", ".."):
        return f"{name!r} names a directory, not a file"
    if os.path.isabs(name) or name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return f"{name!r} is an absolute path"
    for ch in name:
        if unicodedata.category(ch) in ("Cc", "Cf", "Cs", "Co", "Cn", "Zl", "Zp"):
            return f"{name!r} holds the control character U+{ord(ch):04X}"
    if "/" in name or "\\" in name:
        return f"{name!r} holds a path separator"
    if name != name.strip() or name.endswith("."):
        return f"{name!r} starts or ends with a space or ends with a dot"
    if len(name.encode("utf-8")) > MAX_COMPONENT_BYTES:
        return f"is longer than {MAX_COMPONENT_BYTES} bytes"
    return None


def safe_component(name, where: str, kind: str = "name") -> str:
    """``name`` unchanged when it is a safe single path component; else :class:`InputError`."""
    problem = name_problem(name)
    if problem:
        raise InputError(where, f"{kind} {problem}; it becomes a file or folder name",
                         "use a plain name of letters, digits, '-', '_' and '.' (no '/', '..' or control characters)")
    return name


def normalised(path) -> str:
    """The key under which two paths are the same file on some file system (NFC + case folding)."""
    return unicodedata.normalize("NFC", os.path.normpath(str(path))).casefold()


def check_unique_outputs(items: Iterable[tuple[str, Path]], fix: str = "rename one of them") -> None:
    """``items``: (where it comes from, output path). Refuse two items with one output path."""
    seen: dict[str, str] = {}
    for where, path in items:
        key = normalised(path)
        if key in seen:
            raise InputError(where, f"writes to {path}, the same output as {seen[key]}", fix)
        seen[key] = where


def missing_reason(path) -> str:
    """Why ``path`` is not a readable file: "not found", "is a directory", a symlink loop or a
    dangling link (``Path.is_file`` says False to all of them alike)."""
    path = Path(path)
    if path.is_symlink() or (os.path.lexists(path) and not path.exists()):
        try:
            path.resolve(strict=True)
        except RuntimeError:
            return "is a symbolic link loop"
        except OSError as exc:
            import errno
            if exc.errno == errno.ELOOP:
                return "is a symbolic link loop"
            return f"is a symbolic link to {os.readlink(path)!s}, which does not exist"
    if path.is_dir():
        return "is a directory, not a file"
    parent = path.parent
    while parent != parent.parent and not os.path.lexists(parent):
        parent = parent.parent
    if os.path.lexists(parent) and not parent.is_dir():
        return f"not found ({parent} is a file, not a directory)"
    return "not found"
