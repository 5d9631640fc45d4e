"""Command conventions, shown on lt-info: --help, one-line errors with exit 2, --config, -q."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, shared_path
from toolkit.io.las import write_points
from toolkit.records import PointCloud
from tools import info
from tools._options import EXIT_BAD_INPUT

from test_dataset import _make_dataset


def _run(capsys, argv):
    code = info.run([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    return lines[0]


@pytest.fixture
def strip(tmp_path):
    rng = np.random.default_rng(0)
    cloud = PointCloud.from_fields(x=rng.uniform(0, 10, 100), y=rng.uniform(0, 10, 100), z=rng.uniform(0, 1, 100),
                                   gps_time=np.linspace(5.0, 6.0, 100),
                                   label=rng.integers(0, 19, 100).astype(np.uint8))
    return write_points(tmp_path / "strip.laz", cloud)


def test_help_exits_0(capsys):
    with pytest.raises(SystemExit) as info_exit:
        info.build_parser().parse_args(["--help"])
    assert info_exit.value.code == 0
    code, out, err = _run(capsys, ["--help"])
    assert code == 0 and "--scan" in out and "--config" in out and err == ""


def test_las_summary(capsys, strip):
    code, out, err = _run(capsys, [strip, "--scan"])
    assert code == 0 and err == ""
    assert "points    100" in out and "LAS 1.4" in out and "label" in out
    assert "time      5.000000..6.000000 s" in out
    code, out, _ = _run(capsys, [strip, "--json"])
    rep = json.loads(out)
    assert rep["points"] == 100 and rep["extra_fields"] == ["campaign_id", "label"]


@pytest.mark.parametrize("kind", ["missing_las", "missing_dir", "malformed_las", "bad_manifest", "unknown_suffix",
                                  "bad_option"])
def test_bad_input_exits_2_with_one_line(capsys, tmp_path, strip, kind):
    if kind == "missing_las":
        argv = [tmp_path / "nope.laz"]
    elif kind == "missing_dir":
        argv = [tmp_path / "nowhere"]
    elif kind == "malformed_las":
        bad = tmp_path / "bad.laz"
        bad.write_bytes(strip.read_bytes()[:300])
        argv = [bad]
    elif kind == "bad_manifest":
        manifest = _make_dataset(tmp_path / "ds")
        text = (tmp_path / "ds" / "dataset.toml").read_text().replace("c1/trajectory.csv", "c1/missing.csv")
        (tmp_path / "ds" / "dataset.toml").write_text(text.replace("fx = 510.0", "fx = -1.0"))
        argv = [tmp_path / "ds"]
        assert manifest
    elif kind == "unknown_suffix":
        (tmp_path / "x.txt").write_text("hi")
        argv = [tmp_path / "x.txt"]
    else:
        argv = [strip, "--no-such-option"]
    code, out, err = _run(capsys, argv)
    assert code == EXIT_BAD_INPUT
    line = _one_error_line(err)
    if kind == "bad_manifest":
        # Every problem is listed on stdout; the error line names the first and counts the rest.
        problems = [l for l in out.splitlines() if l.startswith("problem")]
        assert len(problems) == 2 and "cameras.rear.fx" in out and "campaigns[0].trajectory" in out
        assert "(+1 more problem(s))" in line
    elif kind != "bad_option":
        assert str(argv[0]) in line


def test_valid_dataset_summary(capsys, tmp_path):
    _make_dataset(tmp_path)
    code, out, err = _run(capsys, [tmp_path / "dataset.toml", "--deep"])
    assert code == 0 and err == ""
    assert "dataset   tiny" in out and "camera    rear: 640x480" in out and "campaign  2017-03: 1 strips, 50 points" in out


def test_config_file(capsys, tmp_path, strip):
    cfg = tmp_path / "opts.toml"
    cfg.write_text("[info]\njson = true\nscan = true\n")
    code, out, _ = _run(capsys, [strip, "--config", cfg])
    assert code == 0 and json.loads(out)["time_span"] == [5.0, 6.0]
    cfg.write_text("scan = true\n")   # top-level keys work too
    code, out, _ = _run(capsys, [strip, "--config", cfg])
    assert code == 0 and "time      5.000000" in out
    cfg.write_text("[info]\nscna = true\n")
    code, out, err = _run(capsys, [strip, "--config", cfg])
    assert code == EXIT_BAD_INPUT and "scna" in _one_error_line(err) and "unknown option" in err
    cfg.write_text("[info\n")
    code, _, err = _run(capsys, [strip, "--config", cfg])
    assert code == EXIT_BAD_INPUT and "not valid TOML" in _one_error_line(err)
    code, _, err = _run(capsys, [strip, "--config", tmp_path / "none.toml"])
    assert code == EXIT_BAD_INPUT and "config file not found" in _one_error_line(err)


def test_quiet_silences(capsys, tmp_path, strip):
    code, out, err = _run(capsys, ["-q", strip, "--scan"])
    assert code == 0 and out == "" and err == ""
    _make_dataset(tmp_path / "ds")
    (tmp_path / "ds" / "c1" / "trajectory.csv").unlink()
    code, out, err = _run(capsys, ["-q", tmp_path / "ds"])
    assert code == EXIT_BAD_INPUT and out == "" and _one_error_line(err)


def test_real_subprocess(tmp_path, strip):
    exe = Path(sys.executable).with_name("lt-info")
    if not exe.exists():
        exe = ROOT / ".venv" / "bin" / "lt-info"
    if not exe.exists():
        pytest.skip("lt-info console script is not installed (pip install -e .)")
    ok = subprocess.run([str(exe), str(strip)], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and "points    100" in ok.stdout and ok.stderr == ""
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"LASF" + b"\1" * 400)
    fail = subprocess.run([str(exe), str(bad)], capture_output=True, text=True, timeout=120)
    assert fail.returncode == 2 and fail.stdout == ""
    _one_error_line(fail.stderr)


def test_real_file_summary(capsys):
    path = shared_path("las_samples", "pdal", "laz_autzen_trim.laz")
    code, out, _ = _run(capsys, [path])
    assert code == 0 and "points    110,000" in out and "LAS 1.2, point format 3" in out


def test_nan_gps_time_is_reported_not_fatal(capsys):
    path = shared_path("las_samples", "pdal", "las_gps-time-nan.las")
    code, out, err = _run(capsys, [path, "--scan"])
    assert code == 0 and err == ""
    assert "time      none  (1 non-finite)" in out
    code, out, _ = _run(capsys, [path, "--scan", "--json"])
    rep = json.loads(out)
    assert rep["time_span"] is None and rep["non_finite_times"] == 1


def test_help_shows_each_default_once_and_never_none(capsys):
    """Defaults come from the options dataclasses and appear once per option in --help: a default
    that says nothing (None, False, empty) is left out instead of printed as '(default: None)'."""
    import importlib

    for name in ("transfer", "evaluate", "segment", "clean", "align", "occupancy", "cluster", "render", "simulate"):
        parser = importlib.import_module(f"tools.{name}").build_parser()
        text = parser.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, name
        assert "(default: 0.1)" in text or name != "transfer"       # a real default is still shown
