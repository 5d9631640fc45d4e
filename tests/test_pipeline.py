"""lt-pipeline end to end: the example config, resuming after kill -9 with identical outputs."""

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from toolkit.errors import InputError
from toolkit.pipeline.config import EXAMPLE, load_config
from toolkit.pipeline.runner import hash_file
from tools import pipeline as lt_pipeline

# Files whose content carries timings by design; every other output must be byte-identical,
# except that stage reports (JSON) are compared without their timing entries and with the run's
# own directory in paths, and their Markdown renderings (same stem) follow from the JSON.
TIMING_FILES = {"provenance.json", ".stage.json", ".run_epoch"}
TIMING_KEYS = {"seconds", "wall_seconds"}


def _normalised_json(path: Path, root: Path):
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in TIMING_KEYS}
        if isinstance(x, list):
            return [strip(v) for v in x]
        if isinstance(x, str):
            return x.replace(str(root), "<out>")
        return x
    return strip(json.loads(path.read_text()))


def _config(tmp_path: Path, name: str, full: bool) -> Path:
    text = f"""
out_dir = "{name}"
seed = 3
[simulate]
enabled = true
preset = "tiny"
campaigns = 2
[align]
enabled = {str(full).lower()}
[cluster]
enabled = {str(full).lower()}
k = 8
[evaluate]
enabled = {str(full).lower()}
[clean]
enabled = {str(full).lower()}
table = false
n_iter = 2
max_points = 20000
[evaluate_clean]
enabled = {str(full).lower()}
[render]
enabled = {str(full).lower()}
width = 320
height = 200
[report]
enabled = {str(full).lower()}
"""
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _close(x, y, tol: float) -> bool:
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(_close(x[k], y[k], tol) for k in x)
    if isinstance(x, list):
        return isinstance(y, list) and len(x) == len(y) and all(_close(u, v, tol) for u, v in zip(x, y))
    if isinstance(x, float) and isinstance(y, float):
        return abs(x - y) <= tol * max(1.0, abs(x), abs(y))
    return x == y


def _outputs(root: Path) -> dict[str, object]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if (not p.is_file() or p.name in TIMING_FILES or rel.parts[0] == "logs"
                or rel.parts[0].endswith("_report")):
            continue
        if p.suffix == ".json" and p.parent.name != "npy":
            out[rel.as_posix()] = _normalised_json(p, root)
        elif p.suffix == ".md" and p.with_suffix(".json").exists():
            out[rel.as_posix()] = "rendering of its JSON"
        else:
            out[rel.as_posix()] = hash_file(p)
    return out


def _run(config: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools.pipeline", str(config), "-q"], env=env,
                            cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _kill_then_resume(tmp_path: Path, full: bool, after_marker: str) -> None:
    env = dict(os.environ, SOURCE_DATE_EPOCH="1700000000", PYTHONUNBUFFERED="1")
    ref = _config(tmp_path, "ref", full)
    assert _run(ref, env).wait() == 0
    victim = _config(tmp_path, "victim", full)
    proc = _run(victim, env)
    marker = tmp_path / "victim" / after_marker / ".stage.json"
    while not marker.exists() and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the pipeline finished before it could be killed"
    time.sleep(0.3)                      # into the next stage
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    resumed = _run(victim, env)
    stdout, _ = resumed.communicate()
    assert resumed.returncode == 0
    lines = stdout.decode().splitlines()
    assert any(line.startswith("simulate") and "skipped" in line for line in lines), lines
    a, b = _outputs(tmp_path / "ref"), _outputs(tmp_path / "victim")
    assert a.keys() == b.keys()
    differ = [k for k in a if a[k] != b[k]]
    # Open3D's ICP sums in threads, so any two runs of lt-align (interrupted or not) differ in the
    # last bits of the transforms (<= 1e-9 m); those files are compared to 1e-8 instead, and
    # everything computed from them (occupancy onward) must still be byte-identical.
    for key in [k for k in differ if k.startswith("04_align/") and k.endswith(".json")]:
        assert _close(a[key], b[key], 1e-8), key
        differ.remove(key)
    assert differ == []


def test_kill_minus_nine_then_rerun_gives_identical_outputs(tmp_path):
    _kill_then_resume(tmp_path, full=False, after_marker="03_transfer")


@pytest.mark.slow
def test_kill_minus_nine_in_the_full_chain(tmp_path):
    _kill_then_resume(tmp_path, full=True, after_marker="05_occupancy")


def test_example_config_is_valid_and_complete(tmp_path, capsys):
    assert lt_pipeline.run(["--example"]) == 0
    text = capsys.readouterr().out
    assert text == EXAMPLE
    parsed = tomllib.loads(text)
    assert parsed["transfer"]["occlusion"] == "raytrace"
    cfg_path = tmp_path / "p.toml"
    cfg_path.write_text(text.replace('dataset = ""', 'dataset = "somewhere"'))
    cfg = load_config(cfg_path)
    assert cfg["out_dir"] == str((tmp_path / "pipeline_out").resolve())


def test_bad_configs_name_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('dataset = "x"\n[transfer]\noclusion = "raytrace"\n')
    with pytest.raises(InputError, match="transfer.oclusion: unknown key"):
        load_config(bad)
    bad.write_text('[simulate]\nenabled = false\n')
    assert lt_pipeline.run([str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "dataset" in err[0]
