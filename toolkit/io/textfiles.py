"""Reading small JSON and TOML files (manifests, configs, sidecars, calibrations) with the one
error line every reader owes the user: the file, what is wrong, and how to fix it."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from ..errors import InputError


def _read(path, what: str, missing_fix: str) -> tuple[Path, str]:
    path = Path(path)
    if not path.is_file():
        from .names import missing_reason
        reason = missing_reason(path)
        raise InputError(path, f"{what} {reason}", missing_fix if reason == "not found" else
                         "point at the real file (replace the link, or pass the file itself)")
    try:
        return path, path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"{what} is not UTF-8 text ({exc.reason})", "save it as UTF-8") from None
    except OSError as exc:
        raise InputError(path, f"cannot read {what} ({exc.strerror})", "check the file's permissions") from None


def load_json(path, what: str = "file", missing_fix: str = "check the path", invalid_fix: str = "fix its syntax"):
    """Parsed JSON of ``path``; a missing or malformed file is an :class:`InputError`."""
    path, text = _read(path, what, missing_fix)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"{what} is not valid JSON ({exc})", invalid_fix) from None


def read_json_or(path, default=None):
    """Parsed JSON of ``path``, or ``default`` when it is missing, unreadable or not JSON: for
    records that are optional by design (a stage marker, a lock's holder, a report an earlier stage
    may not have written). Anything a user gave us goes through :func:`load_json`, which says why."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return default


def load_toml(path, what: str = "file", missing_fix: str = "check the path", invalid_fix: str = "fix its syntax") -> dict:
    """Parsed TOML of ``path``; a missing or malformed file is an :class:`InputError`."""
    path, text = _read(path, what, missing_fix)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"{what} is not valid TOML ({exc})", invalid_fix) from None
