"""Progress bars and log verbosity shared by every stage.

Library code calls :func:`progress` around long loops; command tools set the verbosity once
(``-q`` hides bars, ``-v`` adds debug logging). Bars go to stderr so stdout stays parseable.

Without a terminal (``make demo``, CI, a log file) tqdm's bars are off; the bars still count,
and :func:`heartbeat` (the pipeline runs each stage inside one) prints one plain line at most
every ``interval`` seconds: the stage, how long it has run, the innermost open bar's share done
and an estimate of the time left from that bar's rate.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time

from tqdm.auto import tqdm

_state = {"verbosity": 0}
log = logging.getLogger("toolkit")
_open: list = []                  # counting bars of this process, innermost last
_lock = threading.Lock()


class _Formatter(logging.Formatter):
    """Stage messages (warning level: shown by default) read as plain lines; debug is marked."""

    def format(self, record):
        text = super().format(record)
        if record.levelno >= logging.ERROR:
            return "error: " + text
        return ("debug: " + text) if record.levelno < logging.INFO else text


class _CurrentStderr(logging.StreamHandler):
    """A handler that writes to whatever ``sys.stderr`` is when a record is emitted: a stream
    bound once goes stale when a caller (a notebook, pytest's capture) swaps stderr and closes it."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def set_verbosity(level: int) -> None:
    """-1 quiet, 0 normal, 1 verbose, 2 debug."""
    _state["verbosity"] = level
    if not log.handlers:
        handler = _CurrentStderr()
        handler.setFormatter(_Formatter("%(message)s"))
        log.addHandler(handler)
        log.propagate = False
    log.setLevel({-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(level, logging.DEBUG))


def verbosity() -> int:
    return _state["verbosity"]


def progress(iterable=None, total=None, desc: str = "", unit: str = "it", **kwargs):
    """A tqdm bar on stderr, hidden in quiet mode (and when stderr is not a terminal, unless verbose).

    Where tqdm's bar is hidden, a :class:`Counter` stands in: it counts the same way (iteration,
    ``update``) so :func:`heartbeat` can report the share done.
    """
    disable = _state["verbosity"] < 0 or (not sys.stderr.isatty() and _state["verbosity"] < 1)
    if disable:
        return Counter(iterable, total, desc, unit)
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
class Counter:
    """The silent stand-in for a tqdm bar: counts, prints nothing (see :func:`heartbeat`).

    >>> c = Counter(range(4), desc="tiles")
    >>> sum(1 for _ in c), c.n, c in _open
    (4, 4, False)
    """

    def __init__(self, iterable=None, total=None, desc: str = "", unit: str = "it"):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.unit, self.n = total, desc, unit, 0
        self.started = time.monotonic()
        with _lock:
            _open.append(self)

    def __iter__(self):
        try:
            for item in self.iterable:
                yield item
                self.n += 1
        finally:
            self.close()

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        with _lock:
            if self in _open:
                _open.remove(self)

    def set_description(self, desc: str = "", refresh: bool = True) -> None:
        self.desc = desc

    def set_postfix(self, *args, **kwargs) -> None:
        pass

    def refresh(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    return f"{seconds // 60} min {seconds % 60:02d} s"


def status_line(stage: str, elapsed: float, now: float | None = None) -> str:
    """``stage clean: 1 min 40 s, Table 1 fits 12/25 (48 %), about 1 min 50 s left``.

    >>> c = Counter(total=4, desc="tiles"); c.started -= 30; c.update(1)
    >>> status_line("export", 40.0, c.started + 30)
    'stage export: 40 s, tiles 1/4 (25 %), about 1 min 30 s left'
    >>> c.close()
    """
    now = time.monotonic() if now is None else now
    line = f"stage {stage}: {_duration(elapsed)}"
    with _lock:
        bars = [b for b in _open if b.total]
    if not bars:
        return line + ", running"
    bar = next((b for b in reversed(bars) if b.n), bars[-1])
    share = min(1.0, bar.n / bar.total)
    line += f", {bar.desc or 'working'} {bar.n}/{bar.total} ({100 * share:.0f} %)"
    if bar.n:
        left = (now - bar.started) / bar.n * (bar.total - bar.n)
        line += f", about {_duration(left)} left"
    return line


@contextlib.contextmanager
def heartbeat(stage: str, interval: float = 10.0, stream=None):
    """While the block runs, print :func:`status_line` every ``interval`` seconds (not before the
    first interval has passed) — only where stderr is not a terminal (where it is, tqdm's bars
    show) and not in quiet mode."""
    stream = stream or sys.stderr
    if _state["verbosity"] < 0 or stream.isatty():
        yield
        return
    started = time.monotonic()
    done = threading.Event()

    def beat():
        while not done.wait(interval):
            print(status_line(stage, time.monotonic() - started), file=stream, flush=True)

    thread = threading.Thread(target=beat, name=f"heartbeat-{stage}", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
