"""Progress bars and log verbosity shared by every stage.

Library code calls :func:`progress` around long loops; command tools set the verbosity once
(``-q`` hides bars, ``-v`` adds debug logging). Bars go to stderr so stdout stays parseable.
"""

from __future__ import annotations

import logging
import sys

from tqdm.auto import tqdm

_state = {"verbosity": 0}
log = logging.getLogger("toolkit")


class _Formatter(logging.Formatter):
    """Stage messages (warning level: shown by default) read as plain lines; debug is marked."""

    def format(self, record):
        text = super().format(record)
        if record.levelno >= logging.ERROR:
            return "error: " + text
        return ("debug: " + text) if record.levelno < logging.INFO else text


def set_verbosity(level: int) -> None:
    """-1 quiet, 0 normal, 1 verbose, 2 debug."""
    _state["verbosity"] = level
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_Formatter("%(message)s"))
        log.addHandler(handler)
        log.propagate = False
    log.setLevel({-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(level, logging.DEBUG))


def verbosity() -> int:
    return _state["verbosity"]


def progress(iterable=None, total=None, desc: str = "", unit: str = "it", **kwargs):
    """A tqdm bar on stderr, hidden in quiet mode (and when stderr is not a terminal, unless verbose)."""
    disable = _state["verbosity"] < 0 or (not sys.stderr.isatty() and _state["verbosity"] < 1)
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=disable, leave=False,
                dynamic_ncols=True, file=sys.stderr, **kwargs)


# -- warnings that survive -q -------------------------------------------------------------------
# A run that is legitimate but suspicious (a strip nobody saw, points left unlabelled) must not
# pass silently: warn() prints "warning: ..." on stderr whatever the verbosity (-q hides progress
# and info, never these) and records the text, so stages put the list into their reports.

_warnings: list[str] = []


def warn(message: str) -> None:
    """Print ``warning: <message>`` on stderr (also with -q) and record it for the report."""
    _warnings.append(message)
    print(f"warning: {message}", file=sys.stderr, flush=True)


def recorded_warnings() -> list[str]:
    """Warnings of this process since the last :func:`reset_warnings`, in order, without repeats."""
    return list(dict.fromkeys(_warnings))


def reset_warnings() -> None:
    _warnings.clear()
