"""Progress without a terminal: counting stand-ins for tqdm and the heartbeat lines."""

from __future__ import annotations

import io
import re
import time

from toolkit import progress as P


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_bars_count_when_hidden(monkeypatch):
    monkeypatch.setitem(P._state, "verbosity", 0)
    monkeypatch.setattr(P.sys, "stderr", io.StringIO())   # not a terminal
    bar = P.progress(total=10, desc="tiles")
    assert isinstance(bar, P.Counter) and bar in P._open
    bar.update(3)
    assert bar.n == 3
    bar.close()
    assert bar not in P._open
    assert list(P.progress(range(5), desc="x")) == [0, 1, 2, 3, 4]


def test_heartbeat_reports_stage_share_and_time_left(monkeypatch):
    monkeypatch.setitem(P._state, "verbosity", 0)
    out = io.StringIO()
    with P.heartbeat("clean (8/12)", interval=0.05, stream=out):
        bar = P.Counter(total=4, desc="Table 1 columns")
        for _ in range(4):
            time.sleep(0.06)
            bar.update(1)
            time.sleep(0.06)
        bar.close()
    lines = out.getvalue().splitlines()
    assert lines, "no heartbeat line"
    pattern = re.compile(r"stage clean \(8/12\): \d+ s, Table 1 columns (\d)/4 \((\d+) %\), about \d+ s left")
    shares = [m.groups() for m in map(pattern.match, lines) if m]
    assert shares, lines
    assert all(int(pct) == 25 * int(n) for n, pct in shares)
    # the counts only go up
    assert [int(n) for n, _ in shares] == sorted(int(n) for n, _ in shares)


def test_heartbeat_silent_on_a_terminal_or_when_quiet(monkeypatch):
    for verbosity, stream in ((0, _Tty()), (-1, io.StringIO())):
        monkeypatch.setitem(P._state, "verbosity", verbosity)
        with P.heartbeat("x", interval=0.01, stream=stream):
            time.sleep(0.05)
        assert stream.getvalue() == ""


def test_heartbeat_interval_bounds_the_rate(monkeypatch):
    monkeypatch.setitem(P._state, "verbosity", 0)
    out = io.StringIO()
    t0 = time.monotonic()
    with P.heartbeat("x", interval=0.1, stream=out):
        time.sleep(0.35)
    elapsed = time.monotonic() - t0
    # one line per full interval at most
    assert len(out.getvalue().splitlines()) <= int(elapsed / 0.1)
