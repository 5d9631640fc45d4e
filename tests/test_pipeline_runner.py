import json

import pytest

from toolkit.pipeline import Stage, run_stages
from toolkit.pipeline.runner import MARKER

CALLS = []


def _write(ctx):
    CALLS.append("write")
    (ctx.out_dir / "a.txt").write_text(f"value={ctx.options['value']}")
    return {"n": 1}


def _double(ctx):
    CALLS.append("double")
    src = (ctx.input_dir("write") / "a.txt").read_text()
    (ctx.out_dir / "b.txt").write_text(src * 2)
    return {}


def _boom(ctx):
    (ctx.out_dir / "half.txt").write_text("partial")
    raise RuntimeError("killed")


def stages(value=1, second=_double):
    return [Stage("write", _write, options={"value": value}), Stage("double", second, reads_stages=("write",))]


def test_rerun_skips_unchanged_and_reruns_changed(tmp_path):
    CALLS.clear()
    recs = run_stages(stages(), tmp_path, {})
    assert [r.status for r in recs] == ["ran", "ran"]
    recs = run_stages(stages(), tmp_path, {})
    assert [r.status for r in recs] == ["skipped", "skipped"]
    assert CALLS == ["write", "double"]
    # A changed option reruns that stage and everything downstream of its changed output.
    recs = run_stages(stages(value=2), tmp_path, {})
    assert [r.status for r in recs] == ["ran", "ran"]
    assert (tmp_path / "02_double" / "b.txt").read_text() == "value=2value=2"
    # An edited output is detected by its hash, not by a timestamp.
    (tmp_path / "02_double" / "b.txt").write_text("tampered")
    recs = run_stages(stages(value=2), tmp_path, {})
    assert [r.status for r in recs] == ["skipped", "ran"]


def test_a_crashed_stage_leaves_no_finished_marker(tmp_path):
    run_stages(stages(), tmp_path, {})
    with pytest.raises(RuntimeError):
        run_stages(stages(value=3, second=_boom), tmp_path, {})
    # The crashed stage's directory holds its partial output but no marker, so it is not
    # taken for finished: the rerun empties it and runs the stage again.
    assert (tmp_path / "02_double" / "half.txt").exists()
    assert not (tmp_path / "02_double" / MARKER).exists()
    recs = run_stages(stages(value=3), tmp_path, {})
    assert not (tmp_path / "02_double" / "half.txt").exists()
    assert [r.status for r in recs] == ["skipped", "ran"]
    marker = json.loads((tmp_path / "02_double" / MARKER).read_text())
    assert marker["stage"] == "double" and len(marker["outputs_hash"]) == 40


def _burn(_) -> float:
    """About 0.4 s of CPU in the calling process; returns the CPU seconds it used."""
    import time
    c0 = time.process_time()
    x = 0
    while time.process_time() - c0 < 0.4:
        x += 1
    return time.process_time() - c0


def test_stage_cpu_seconds_count_the_workers_of_a_cluster_that_outlives_the_stage(tmp_path):
    """lt-pipeline keeps one Dask cluster for all stages: its workers never end with a stage, yet
    each stage's cpu_seconds holds what they spent on it (and not what they spent on other stages)."""
    from toolkit.parallel import Executor

    burned = {}

    def work(name):
        def func(ctx):
            burned[name] = sum(ctx.executor.map(_burn, range(4)))
            return {}
        return func

    with Executor("local", workers=2, lazy=True) as ex:
        recs = run_stages([Stage("a", work("a")), Stage("b", work("b"))], tmp_path, {}, executor=ex)
        assert ex.client is not None            # still alive after both stages
    for r in recs:
        assert r.cpu_seconds >= 0.9 * burned[r.name] >= 1.4
    # the second stage ran on warm workers: it is not charged with the first one's work
    assert recs[1].cpu_seconds < burned["a"] + burned["b"]
