"""The set-up script (tools/setup_env.py, run by `make setup`) keeps a CPU machine's venv CPU-only."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools import setup_env

ROOT = Path(__file__).resolve().parents[1]
TAG = f"cp{sys.version_info.major}{sys.version_info.minor}"


def _touch_wheel(d: Path, version: str, machine: str = "x86_64", tag: str = TAG) -> Path:
    p = d / f"torch-{version}-{tag}-{tag}-manylinux_2_28_{machine}.whl"
    p.write_bytes(b"")
    return p


def test_torch_requirement_is_the_segment_extra():
    req = setup_env.torch_requirement()
    assert req.startswith("torch")
    # the range the script checks local wheels against is the one pip resolves
    assert setup_env.satisfies("2.2.0", req) and not setup_env.satisfies("2.1.9", req)


def test_local_cpu_wheel_newest_within_the_range(tmp_path, monkeypatch):
    monkeypatch.setattr(setup_env.platform, "machine", lambda: "x86_64")
    _touch_wheel(tmp_path, "2.9.1+cpu")
    best = _touch_wheel(tmp_path, "2.13.0+cpu")
    _touch_wheel(tmp_path, "99.0.0+cpu")              # above the cap
    _touch_wheel(tmp_path, "2.14.1")                  # not a CPU build
    _touch_wheel(tmp_path, "2.14.0+cpu", tag="cp39")  # another Python
    _touch_wheel(tmp_path, "2.14.0+cpu", machine="aarch64")
    assert setup_env.local_cpu_wheel([tmp_path], "torch>=2.2,<=2.14.1") == best


def test_cpu_plan_never_leaves_torch_to_pypi_on_linux_x86(tmp_path, monkeypatch):
    monkeypatch.setattr(setup_env, "has_nvidia_gpu", lambda: False)
    monkeypatch.setattr(setup_env.platform, "system", lambda: "Linux")
    monkeypatch.setattr(setup_env.platform, "machine", lambda: "x86_64")
    wheel = _touch_wheel(tmp_path, "2.13.0+cpu")
    with_wheel = setup_env.plan("auto", [tmp_path])
    assert with_wheel["mode"] == "cpu" and with_wheel["steps"] == [["install", str(wheel), "-e", ".[all]"]]
    without = setup_env.plan("auto", [tmp_path / "none"])
    # torch comes from the CPU index first; if that fails, the project installs without torch
    assert without["steps"][0][-2:] == ["--index-url", setup_env.CPU_INDEX]
    assert "[all]" not in " ".join(without["fallback"]["steps"][0])
    monkeypatch.setattr(setup_env, "has_nvidia_gpu", lambda: True)
    assert setup_env.plan("auto", [tmp_path])["steps"] == [["install", "-e", ".[all,gpu]"]]


@pytest.mark.slow
def test_fresh_cpu_install_resolves_without_cuda(tmp_path):
    """What `make setup` would install into an empty venv here (pip's dry-run resolution against
    the registry; ~1-4 min): torch is a CPU build and no nvidia-* package comes with it."""
    chosen = setup_env.plan("cpu", setup_env.wheel_dirs([]))
    if "local CPU wheel" not in chosen["torch_source"]:
        pytest.skip(f"no local CPU torch wheel here ({chosen['torch_source']}); the resolution needs the index")
    report = tmp_path / "report.json"
    (step,) = chosen["steps"]
    r = subprocess.run([sys.executable, "-m", "pip", *step, "--dry-run", "--ignore-installed", "--quiet",
                        "--report", str(report)], cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0 and ("NewConnectionError" in r.stderr or "No matching distribution" in r.stderr):
        pytest.skip(f"the package index is unreachable: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr[-2000:]
    installs = {i["metadata"]["name"].lower(): i["metadata"]["version"] for i in json.loads(report.read_text())["install"]}
    assert installs["torch"].endswith("+cpu")
    assert not [n for n in installs if n.startswith("nvidia-")]
    assert {"open3d-cpu", "lightgbm", "laspy", "pytest"} <= set(installs)
