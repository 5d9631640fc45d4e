"""The reliability promises of docs/reliability.md that are not one refused input each: names as
paths, collisions, warnings that survive -q, --min-coverage, empty strips, field types, the
output lock, kill -9 and rerun, a full disk, a read-only output, identical bytes of identical runs.
(The corpus of refused inputs is tests/test_bad_inputs.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from badinputs import ROOT, build_world, copy_dataset, edit_manifest, run_tool, snapshot, temporaries


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("world"))


def _error_line(res) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res
    return lines[0]


# -- 1, 2: names that become paths, collisions found before anything is written -----------------------

@pytest.mark.parametrize("name", ["../../X", "/abs/X", "a\nb", "", "..", "c0/.", "x\x1by"])
def test_safe_component_refuses_names_that_leave_their_directory(name):
    from toolkit.errors import InputError
    from toolkit.io.names import safe_component
    with pytest.raises(InputError) as exc:
        safe_component(name, "campaigns[0].name", "campaign name")
    assert exc.value.fix and "\n" not in exc.value.line().replace(repr(name), "")


@pytest.mark.parametrize("name", ["2017-03", "campaign_00", "strip.001", "Straße"])
def test_safe_component_keeps_plain_names(name):
    from toolkit.io.names import safe_component
    assert safe_component(name, "x") == name


def test_collisions_after_normalisation_are_refused():
    from toolkit.errors import InputError
    from toolkit.io.names import check_unique_outputs
    with pytest.raises(InputError, match="same output"):
        check_unique_outputs([("a", Path("out/C0/s.laz")), ("b", Path("out/c0/s.laz"))])
    with pytest.raises(InputError, match="same output"):
        check_unique_outputs([("a", Path("out/caf\u00e9/s.laz")), ("b", Path("out/cafe\u0301/s.laz"))])
    check_unique_outputs([("a", Path("out/c0/s.laz")), ("b", Path("out/c1/s.laz"))])


def test_colliding_strips_write_nothing(world, tmp_path):
    import shutil
    ds = copy_dataset(world, tmp_path / "ds")
    (ds / "c0" / "other").mkdir()
    shutil.copy(ds / "c0" / "strip_000.laz", ds / "c0" / "other" / "strip_000.laz")
    edit_manifest(ds, lambda m: m["campaigns"][0].update(strips=m["campaigns"][0]["strips"] + ["c0/other/strip_000.laz"]))
    for extra in ([], ["--overwrite"]):
        res = run_tool("transfer", ["--dataset", ds, "--out", tmp_path / "out", "-q", *extra], tmp_path)
        assert res.rc == 2 and "same file name" in _error_line(res), res
        assert not list((tmp_path / "out").rglob("*.laz"))


# -- 5: warnings that survive -q, recorded in the report; --min-coverage ------------------------------

def _shifted(world, tmp_path, offset):
    from badinputs import shift_strips
    ds = copy_dataset(world, tmp_path / "ds")
    shift_strips(ds, offset)
    return ds


@pytest.mark.slow
def test_nothing_labelled_warns_under_quiet_and_min_coverage_fails(world, tmp_path):
    ds = _shifted(world, tmp_path, [1e6, 1e6, 0.0])
    res = run_tool("transfer", ["--dataset", ds, "--out", tmp_path / "out", "-q"], tmp_path)
    assert res.rc == 0, res
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 2 and all("no point got a label" in w for w in warnings), res
    report = json.loads((tmp_path / "out" / "transfer.json").read_text())
    assert len(report["warnings"]) == 2 and report["total"]["seen"] == 0
    res = run_tool("transfer", ["--dataset", ds, "--out", tmp_path / "out2", "-q", "--min-coverage", "0.01"], tmp_path)
    assert res.rc == 2 and "--min-coverage" in _error_line(res), res


def test_header_only_image_list_warns(world, tmp_path):
    ds = copy_dataset(world, tmp_path / "ds")
    (ds / "c0" / "images.csv").write_text("image,camera,time\n")
    res = run_tool("transfer", ["--dataset", ds, "--out", tmp_path / "out", "-q"], tmp_path)
    assert res.rc == 0, res
    text = res.stderr
    assert "warning: campaign c0: no images listed" in text and "no point got a label" in text, res
    assert json.loads((tmp_path / "out" / "transfer.json").read_text())["warnings"]


def test_nan_times_are_warned(world, tmp_path):
    import laspy
    ds = copy_dataset(world, tmp_path / "ds")
    p = ds / "c0" / "strip_000.laz"
    las = laspy.read(str(p))
    las.header.point_format  # noqa: B018 (header read)
    t = np.asarray(las.gps_time).copy()
    t[::5] = np.nan
    las.gps_time = t
    las.write(str(p))
    res = run_tool("transfer", ["--dataset", ds, "--out", tmp_path / "out", "-q"], tmp_path)
    assert res.rc == 0, res
    n = int(np.isnan(t).sum())
    assert f"warning: c0/strip_000.laz: {n:,} points have a non-finite gps_time" in res.stderr, res


def test_warn_is_printed_in_quiet_mode_and_recorded(capsys):
    from toolkit.progress import recorded_warnings, reset_warnings, set_verbosity, warn
    set_verbosity(-1)
    reset_warnings()
    warn("something odd")
    warn("something odd")
    assert capsys.readouterr().err.count("warning: something odd") == 2
    assert recorded_warnings() == ["something odd"]
    reset_warnings()
    set_verbosity(0)


# -- 6, 13: empty strips keep the transfer fields; wrong-typed input fields get their own type ---------

def test_zero_point_strip_has_every_transfer_field(world, tmp_path):
    from toolkit.io.las import LasSource, read_points, write_points
    from toolkit.labels import CITYSCAPES
    ds = copy_dataset(world, tmp_path / "ds")
    cloud = read_points(ds / "c0" / "strip_001.laz")
    write_points(ds / "c0" / "strip_001.laz", cloud[:0], overwrite=True)
    res = run_tool("transfer", ["--dataset", ds, "--out", tmp_path / "out", "-q"], tmp_path)
    assert res.rc == 0, res
    assert "strip_001.laz: the strip has no points" in res.stderr
    names = set(LasSource(tmp_path / "out" / "c0" / "strip_001.laz").header.point_format.dimension_names)
    full = set(LasSource(tmp_path / "out" / "c0" / "strip_000.laz").header.point_format.dimension_names)
    assert names == full and set(CITYSCAPES.field_names) <= names and {"label", "n_views", "entropy"} <= names


def test_wrong_typed_known_fields_are_retyped():
    from toolkit.records import PointCloud, field_dtype
    pc = PointCloud.from_fields(x=np.zeros(3), y=np.zeros(3), z=np.zeros(3), gps_time=np.arange(3.0),
                                intensity=np.zeros(3, np.uint16), strip_id=np.zeros(3, np.uint16))
    bad = PointCloud(np.lib.recfunctions.append_fields(pc.data, ["hist_road", "label"],
                                                       [np.ones(3, np.float64), np.ones(3, np.int32)], usemask=False))
    out = bad.with_fields(hist_road=np.array([1, 2, 3], np.uint16), label=np.array([0, 1, 2], np.uint8))
    assert out.data.dtype["hist_road"] == field_dtype("hist_road")
    assert out.data.dtype["label"] == field_dtype("label")
    assert out["hist_road"].tolist() == [1, 2, 3] and out["label"].tolist() == [0, 1, 2]


# -- 3: LightGBM files cannot crash the process ----------------------------------------------------------

def test_every_truncation_of_a_model_is_refused_or_loads(world):
    """Every cut of a real booster file: refused by the structure check, or parsed by LightGBM to
    the same predictions (never an abort). Runs in a child so a crash shows as a signal."""
    booster = world.model.with_name(json.loads(world.model.read_text())["boosters"]["flip"])
    code = f"""
import sys, numpy as np, lightgbm
from toolkit.cleaning.model_io import check_lightgbm_text
from toolkit.errors import InputError
text = open({str(booster)!r}).read()
ref = lightgbm.Booster(model_str=text)
X = np.random.default_rng(0).random((20, ref.num_feature()))
want = ref.predict(X)
step = max(1, len(text) // 400)
refused = 0
for cut in range(0, len(text), step):
    try:
        trees = check_lightgbm_text(text[:cut], "m")
    except InputError:
        refused += 1
        continue
    assert np.array_equal(lightgbm.Booster(model_str=trees).predict(X), want), cut
print(refused)
"""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert int(proc.stdout.split()[-1]) > 300


# -- 10: the output lock --------------------------------------------------------------------------------

def test_second_writer_is_refused_with_the_holder(world, tmp_path):
    from toolkit.io.lock import LOCK_NAME, output_lock
    out = tmp_path / "out"
    with output_lock(out, "test-holder"):
        res = run_tool("transfer", ["--dataset", world.dataset, "--out", out, "-q"], tmp_path)
        line = _error_line(res)
        assert res.rc == 2 and "in use by test-holder" in line and f"pid {os.getpid()}" in line, res
        assert not list(out.rglob("*.laz"))
    assert not (out / LOCK_NAME).exists()


def test_stale_lock_of_a_killed_writer_is_taken_over(world, tmp_path):
    from toolkit.io.lock import LOCK_NAME
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text(json.dumps({"tool": "lt-transfer", "pid": 999999, "host": "gone", "started": 0}))
    (out / ".lt-tmp-1234abcd-strip_000.laz").write_bytes(b"half a file")
    res = run_tool("transfer", ["--dataset", world.dataset, "--out", out, "-q"], tmp_path)
    assert res.rc == 0, res
    assert not temporaries(out)
    assert sorted(p.name for p in (out / "c0").iterdir()) == ["strip_000.laz", "strip_001.laz"]


def test_pipeline_refuses_a_locked_output(world, tmp_path):
    from toolkit.io.lock import output_lock
    (tmp_path / "p.toml").write_text(f'out_dir = "{(tmp_path / "out").as_posix()}"\n'
                                     f'dataset = "{world.dataset.as_posix()}"\n')
    with output_lock(tmp_path / "out", "another lt-pipeline"):
        res = run_tool("pipeline", [tmp_path / "p.toml", "-q"], tmp_path)
    assert res.rc == 2 and "in use by another lt-pipeline" in _error_line(res), res
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == []


def _refused_while_held(lock, tool, argv, cwd):
    """Run ``tool`` while this process holds ``lock``: one error line naming the holder."""
    with lock:
        res = run_tool(tool, argv, cwd)
    line = _error_line(res)
    assert res.rc == 2 and "in use by test-holder" in line and f"pid {os.getpid()}" in line, res
    return res


def test_segment_into_a_folder_is_locked(world, tmp_path):
    from toolkit.io.lock import output_lock
    out = tmp_path / "labels"
    photos = world.dataset / "c0" / "images"
    _refused_while_held(output_lock(out, "test-holder"), "segment",
                        ["--images", photos, "--out", out, "--model", "labels",
                         "--labels-from", world.dataset / "c0" / "labels", "-q"], tmp_path)
    assert not list(out.rglob("*.png"))


def test_segment_into_a_dataset_locks_the_dataset(world, tmp_path):
    import shutil

    from toolkit.io.lock import output_lock
    ds = copy_dataset(world, tmp_path / "ds")
    given = tmp_path / "given"
    shutil.move(ds / "c0" / "labels", given)
    (ds / "c0" / "labels").mkdir()
    _refused_while_held(output_lock(ds, "test-holder", sweep=False), "segment",
                        ["--dataset", ds, "--model", "labels", "--labels-from", given, "-q"], tmp_path)
    assert not list((ds / "c0" / "labels").iterdir())


def test_simulate_is_locked(tmp_path):
    from toolkit.io.lock import LOCK_NAME, output_lock
    out = tmp_path / "sim"
    _refused_while_held(output_lock(out, "test-holder"), "simulate", ["--preset", "tiny", "--out", out, "-q"], tmp_path)
    assert sorted(p.name for p in out.iterdir()) == [] and not (out / LOCK_NAME).exists()


def test_render_locks_its_png_only(world, tmp_path):
    from toolkit.io.lock import output_file_lock
    png = tmp_path / "out" / "r.png"
    _refused_while_held(output_file_lock(png, "test-holder"), "render",
                        [world.transfer / "c0", "--out", png, "-q"], tmp_path)
    assert sorted(p.name for p in png.parent.iterdir()) == []


def test_render_figures_directory_is_locked(world, tmp_path):
    from toolkit.io.lock import output_lock
    ev = tmp_path / "ev"
    assert run_tool("evaluate", ["--in", world.transfer, "--out", ev, "-q"], tmp_path).rc == 0
    figs = tmp_path / "figs"
    _refused_while_held(output_lock(figs, "test-holder"), "render",
                        [ev / "evaluation.json", "--figures", "--out", figs, "-q"], tmp_path)
    assert sorted(p.name for p in figs.iterdir()) == []


def test_clean_calibrate_is_locked(world, tmp_path):
    from toolkit.io.lock import output_lock
    out = tmp_path / "cal"
    _refused_while_held(output_lock(out, "test-holder"), "clean",
                        ["calibrate", "--in", world.transfer, "--out", out, "-q"], tmp_path)
    assert not (out / "calibration.json").exists()


def test_import_locks_a_sibling_and_does_not_make_its_output(tmp_path):
    from toolkit.importers.synthetic import write_kitti_object
    from toolkit.io.lock import output_file_lock
    src = tmp_path / "training"
    write_kitti_object(src, frames=1, points=500)
    out = tmp_path / "ds"
    lock = output_file_lock(out, "test-holder")
    with lock:
        assert not out.exists() and (tmp_path / ".lt-lock.ds").is_file()
    _refused_while_held(output_file_lock(out, "test-holder"), "import_",
                        ["kitti-object", src, "--out", out, "-q"], tmp_path)
    assert not out.exists() and not temporaries(tmp_path)


def test_file_lock_sweeps_only_its_own_temporaries(tmp_path):
    from toolkit.io.lock import output_file_lock
    png = tmp_path / "r.png"
    mine = [tmp_path / ".lt-tmp-1234abcd-r.png", tmp_path / ".lt-tmp-1234abcd-old-r.png"]
    others = [tmp_path / ".lt-tmp-1234abcd-x-r.png", tmp_path / ".lt-tmp-1234abcd-s.png", tmp_path / "r.png.bak"]
    for p in mine + others:
        p.write_bytes(b"left by a killed writer")
    (tmp_path / ".lt-tmp-5678abcd-r.png.d").mkdir()
    with output_file_lock(png, "test-holder"):
        assert not png.exists()
    assert not any(p.exists() for p in mine) and all(p.exists() for p in others)
    assert (tmp_path / ".lt-tmp-5678abcd-r.png.d").is_dir()
    assert not (tmp_path / ".lt-lock.r.png").exists()


def test_file_lock_inside_a_held_directory_is_reentrant(tmp_path):
    from toolkit.io.lock import output_file_lock, output_lock
    with output_lock(tmp_path / "out", "pipeline"):
        with output_file_lock(tmp_path / "out" / "r.png", "render"):
            assert not (tmp_path / "out" / ".lt-lock.r.png").exists()


# -- 11: the whole pipeline config is checked before the first stage ------------------------------------

def test_pipeline_bad_cluster_k_fails_before_any_stage(world, tmp_path):
    (tmp_path / "p.toml").write_text(f'out_dir = "{(tmp_path / "out").as_posix()}"\n'
                                     f'dataset = "{world.dataset.as_posix()}"\n[cluster]\nk = -3\n')
    res = run_tool("pipeline", [tmp_path / "p.toml", "-q"], tmp_path)
    assert res.rc == 2 and "cluster.k" in _error_line(res), res
    assert not (tmp_path / "out").exists()


def test_sample_and_max_points_name_the_option(world, tmp_path):
    res = run_tool("cluster", ["--in", world.transfer, "--out", tmp_path / "o", "--sample", "0"], tmp_path)
    assert res.rc == 2 and "--sample" in _error_line(res) and ">= 1" in _error_line(res), res
    res = run_tool("clean", ["train", "--in", world.transfer, "--model", tmp_path / "m", "--max-points", "-5"], tmp_path)
    assert res.rc == 2 and "--max-points" in _error_line(res) and ">= 0" in _error_line(res), res


@pytest.mark.slow
def test_clean_apply_unknown_classes_writes_nothing(world, tmp_path):
    import shutil
    shutil.copytree(world.model.parent, tmp_path / "m")
    m = tmp_path / "m" / world.model.name
    side = json.loads(m.read_text())
    side["input_classes"] = [0]
    m.write_text(json.dumps(side))
    res = run_tool("clean", ["apply", "--model", m, "--in", world.transfer, "--out", tmp_path / "out"], tmp_path)
    assert res.rc == 2 and "unknown to the model" in _error_line(res), res
    assert not list((tmp_path / "out").rglob("*.la[sz]"))


# -- 12: messages -------------------------------------------------------------------------------------

def test_symlink_loop_is_not_called_missing(tmp_path):
    os.symlink("loop.laz", tmp_path / "loop.laz")
    res = run_tool("info", [tmp_path / "loop.laz"], tmp_path)
    line = _error_line(res)
    assert res.rc == 2 and "symbolic link loop" in line and "not found" not in line, res


def test_pointwise_laz_says_what_it_is(world, tmp_path):
    data = bytearray((world.transfer / "c0" / "strip_000.laz").read_bytes())
    i = data.index(b"laszip encoded") - 2 + 54
    data[i:i + 2] = (1).to_bytes(2, "little")
    (tmp_path / "old.laz").write_bytes(bytes(data))
    line = _error_line(run_tool("info", [tmp_path / "old.laz", "--scan"], tmp_path))
    assert "old unchunked LAZ" in line and "laszip" in line and "truncated" not in line


def test_error_lines_show_plain_numbers():
    from toolkit.errors import InputError
    line = InputError("t", f"{np.float64(1.5)!r} after {np.float64(2.0)!r}").line()
    assert line == "t: 1.5 after 2.0; correct t and run again"


def test_deep_check_fix_does_not_send_you_back_to_lt_info(world, tmp_path):
    ds = copy_dataset(world, tmp_path / "ds")
    label = sorted((ds / "c0" / "labels").glob("*.png"))[0]
    label.write_bytes(label.read_bytes()[:40])
    line = _error_line(run_tool("info", ["-q", ds, "--deep"], tmp_path))
    assert "truncated" in line and "run `lt-info` on the manifest" not in line


# -- 7, 9: kill -9 and rerun, identical bytes --------------------------------------------------------------

def _tree(out: Path) -> dict:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _kill_when(argv, cwd, ready, env) -> None:
    e = dict(os.environ, PYTHONPATH=str(ROOT), **env)
    proc = subprocess.Popen([sys.executable, "-m", *map(str, argv)], cwd=cwd, env=e,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while proc.poll() is None and not ready():
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
        proc.wait()


@pytest.mark.parametrize("moment", ["first_temporary", "first_strip", "report"])
def test_kill_9_of_lt_transfer_then_rerun_is_identical(world, tmp_path, moment):
    env = {"SOURCE_DATE_EPOCH": "1700000000"}
    clean = tmp_path / "clean"
    assert run_tool("transfer", ["--dataset", world.dataset, "--out", clean, "-q"], tmp_path, env=env).rc == 0
    out = tmp_path / "out"
    ready = {"first_temporary": lambda: bool(list(out.rglob(".lt-tmp-*"))),
             "first_strip": lambda: (out / "c0" / "strip_000.laz").exists(),
             "report": lambda: bool(list(out.glob(".lt-tmp-*transfer*")))}[moment]
    _kill_when(["tools.transfer", "--dataset", world.dataset, "--out", out, "-q", "--chunk-size", "2000"],
               tmp_path, ready, env)
    res = run_tool("transfer", ["--dataset", world.dataset, "--out", out, "-q", "--overwrite"], tmp_path, env=env)
    assert res.rc == 0, res
    assert not temporaries(out)
    a, b = _tree(clean), _tree(out)
    assert a.keys() == b.keys()
    # transfer.json names its own output paths; everything else is byte-identical.
    for k in a:
        if k == "transfer.json":
            assert a[k].replace(str(clean).encode(), b"") == b[k].replace(str(out).encode(), b"")
        else:
            assert a[k] == b[k], k


def test_identical_transfer_runs_write_identical_reports(world, tmp_path):
    env = {"SOURCE_DATE_EPOCH": "1700000000"}
    for name in ("a", "b"):
        assert run_tool("transfer", ["--dataset", world.dataset, "--out", tmp_path / name, "-q"], tmp_path, env=env).rc == 0
    for f in ("transfer.json", "transfer.md", "c0/strip_000.laz", "c0/strip_001.laz"):
        x, y = (tmp_path / "a" / f).read_bytes(), (tmp_path / "b" / f).read_bytes()
        if f.endswith((".json", ".md")):    # reports name their own output directory
            x, y = x.replace(str(tmp_path / "a").encode(), b""), y.replace(str(tmp_path / "b").encode(), b"")
        assert x == y, f
    assert b'"seconds"' not in (tmp_path / "a" / "transfer.json").read_bytes()


def test_icp_outputs_are_rounded_stably():
    from toolkit.align import stable_float, stable_matrix
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 1e-3).as_matrix()
    M[:3, 3] = [550123.4567, 5800456.789, 51.2345]
    jitter = M * (1 + rng.normal(size=(4, 4)) * 1e-16)
    jitter[3] = (0, 0, 0, 1)
    assert stable_matrix(M) == stable_matrix(jitter)
    assert np.allclose(np.asarray(stable_matrix(M)), M, atol=1e-7, rtol=0)
    assert stable_float(0.12345678912345) == stable_float(0.12345678912345 * (1 + 1e-15))


@pytest.mark.slow
def test_kill_9_of_lt_pipeline_then_rerun_is_identical(world, tmp_path):
    stages = "".join(f"[{s}]\nenabled = false\n" for s in ("align", "occupancy", "evaluate", "clean", "evaluate_clean",
                                                              "render", "report"))
    def config(out):
        p = tmp_path / f"{out}.toml"
        p.write_text(f'out_dir = "{(tmp_path / out).as_posix()}"\ndataset = "{world.dataset.as_posix()}"\n'
                     f"[cluster]\nk = 4\n" + stages)
        return p
    assert run_tool("pipeline", [config("clean"), "-q"], tmp_path).rc == 0
    out = tmp_path / "out"
    cfg = config("out")
    for ready in (lambda: bool(list(out.rglob(".lt-tmp-*"))), lambda: (out / "03_transfer" / ".stage.json").exists()):
        _kill_when(["tools.pipeline", cfg, "-q"], tmp_path, ready, {})
    res = run_tool("pipeline", [cfg, "-q"], tmp_path)
    assert res.rc == 0, res
    assert not temporaries(out)
    skip = {"provenance.json", ".stage.json", ".run_epoch"}
    a = {k: v for k, v in _tree(tmp_path / "clean").items() if Path(k).name not in skip and not k.startswith("logs")}
    b = {k: v for k, v in _tree(out).items() if Path(k).name not in skip and not k.startswith("logs")}
    assert a.keys() == b.keys()
    clean_s, out_s = str(tmp_path / "clean").encode(), str(out).encode()
    for k in a:
        assert a[k].replace(clean_s, b"") == b[k].replace(out_s, b""), k


# -- full disk, read-only output (need a mount: skipped where the test may not mount) ---------------------

def _mount_tmpfs(path: Path, options: str) -> None:
    path.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.strip() or 'not root'}): full-disk/read-only "
                    "cases need one")


def _umount(path: Path) -> None:
    subprocess.run(["umount", str(path)], capture_output=True)


def test_full_disk_is_exit_2_and_leaves_no_temporary(world, tmp_path):
    disk = tmp_path / "disk"
    _mount_tmpfs(disk, "size=96k")
    try:
        before = snapshot(world.root)
        res = run_tool("transfer", ["--dataset", world.dataset, "--out", disk / "out", "-q"], tmp_path)
        line = _error_line(res)
        assert res.rc == 2 and "no space left" in line, res
        assert not temporaries(disk)
        assert snapshot(world.root) == before
        for p in (disk / "out").rglob("*.laz"):       # whatever is under a final name is complete
            from toolkit.io.las import read_points
            assert len(read_points(p)) > 0
    finally:
        _umount(disk)


def test_read_only_output_is_exit_2(world, tmp_path):
    disk = tmp_path / "ro"
    _mount_tmpfs(disk, "size=1m,ro")
    try:
        res = run_tool("transfer", ["--dataset", world.dataset, "--out", disk / "out", "-q"], tmp_path)
        line = _error_line(res)
        assert res.rc == 2 and ("read-only" in line.lower() or "not writable" in line), res
    finally:
        _umount(disk)
