"""The transfer as time-block tasks (toolkit.transfer.strip: plan_strip / transfer_block /
merge_blocks / run_strips): the same strips, byte for byte, as one streamed task per strip."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from toolkit.dataset import open_dataset
from toolkit.io.atomic import TMP_PREFIX
from toolkit.io.images import read_label_image, write_label_image
from toolkit.io.las import LasSource, read_points, write_points
from toolkit.labels import CITYSCAPES, NUM_BINS
from toolkit.parallel import Executor
from toolkit.transfer.core import TransferOptions
from toolkit.transfer.strip import (_image_groups, parts_dir_for, plan_strip, run_strips,
                                    strip_tasks, transfer_strip)
from tools import transfer as tool

# Images every 0.5 s (front and rear at the same time); a 0.3 s window overlaps the next one's.
SHORT = dict(time_window=0.3, chunk_size=3000)


@pytest.fixture(scope="module")
def soft_street(street, tmp_path_factory) -> Path:
    """The street with per-class probabilities beside each label image (unequal, so sums are float)."""
    dest = tmp_path_factory.mktemp("soft") / "ds"
    shutil.copytree(street, dest)
    rng = np.random.default_rng(7)
    for png in sorted((dest / "c0" / "labels").glob("*.png")):
        bins = read_label_image(png)
        probs = rng.uniform(0.0, 0.05, bins.shape + (NUM_BINS,))
        np.put_along_axis(probs, bins[..., None].astype(np.intp), 0.7, axis=2)
        np.save(png.with_suffix(".npy"), (probs / probs.sum(axis=2, keepdims=True)).astype(np.float16))
    return dest


def _single(ds_dir: Path, out: Path, opts: TransferOptions) -> list[dict]:
    return [transfer_strip(t) for t in strip_tasks(open_dataset(ds_dir), out, opts, True)]


def _blocks(ds_dir: Path, out: Path, opts: TransferOptions, executor=None, **kw) -> list[dict]:
    with (executor or Executor("sync")) as ex:
        return run_strips(ex, strip_tasks(open_dataset(ds_dir), out, opts, True), **kw)


def assert_same_strip(a: Path, b: Path) -> None:
    pa, pb = read_points(a), read_points(b)
    assert pa.field_names == pb.field_names
    for name in pa.field_names:
        assert pa[name].dtype == pb[name].dtype
        assert pa[name].tobytes() == pb[name].tobytes(), name
    assert Path(a).read_bytes() == Path(b).read_bytes()      # the very same LAZ file


def assert_no_leftovers(out: Path) -> None:
    assert not [p for p in out.rglob("*") if p.name.startswith(TMP_PREFIX)]


@pytest.mark.parametrize("occlusion", ["raytrace", "zbuffer", "none"])
@pytest.mark.parametrize("window", ["default", "short"])
def test_blocks_give_the_single_task_strips_byte_for_byte(street, tmp_path, occlusion, window):
    opts = TransferOptions(occlusion=occlusion, **(SHORT if window == "short" else {}))
    ref = _single(street, tmp_path / "one", opts)
    got = _blocks(street, tmp_path / "blk", opts, images_per_task=4)
    for r, g in zip(ref, got):
        assert r["mode"] == "streamed" and g["mode"].startswith("blocks") and g["blocks"] >= 3
        assert_same_strip(r["output"], g["output"])
        # Every image traced once: the same projection / occlusion counts as one task.
        for key in ("points", "votes", "in_image", "occluded", "seen", "images_used", "gt_points_seen"):
            assert r[key] == g[key], key
        assert r["votes"] > 0
    assert_no_leftovers(tmp_path / "blk")


def test_block_boundaries_between_images_with_overlapping_windows(street, tmp_path):
    """One image per block: every boundary falls between images whose windows overlap (and
    between the front and rear images taken at the same time)."""
    opts = TransferOptions(**SHORT)
    ds = open_dataset(street)
    task = strip_tasks(ds, tmp_path / "p", opts, True)[0]
    plan = plan_strip(task, images_per_task=1)
    assert len(plan.blocks) >= 6 and all(len(b.images) == 1 for b in plan.blocks)
    times = [ds.campaigns[0].images[b.images[0]].time for b in plan.blocks]
    assert times == sorted(times) and len(set(times)) < len(times)          # same-time pairs split
    overlaps = [a.read[1] > b.read[0] for a, b in zip(plan.blocks, plan.blocks[1:])]
    assert sum(overlaps) >= 4                # windows of neighbouring images share points
    assert all(a.read[0] <= b.read[0] for a, b in zip(plan.blocks, plan.blocks[1:]))
    shutil.rmtree(plan.parts_dir)
    ref = _single(street, tmp_path / "one", opts)
    got = _blocks(street, tmp_path / "blk", opts, images_per_task=1)
    for r, g in zip(ref, got):
        assert_same_strip(r["output"], g["output"])
    # Odd block sizes put boundaries inside the same-time pairs too.
    got3 = _blocks(street, tmp_path / "blk3", opts, images_per_task=3)
    for r, g in zip(ref, got3):
        assert_same_strip(r["output"], g["output"])


def test_a_block_reads_only_the_points_its_windows_reach(street, tmp_path):
    opts = TransferOptions(**SHORT)
    task = strip_tasks(open_dataset(street), tmp_path / "p", opts, True)[0]
    n = LasSource(open_dataset(street).campaigns[0].strips[0]).point_count
    plan = plan_strip(task, images_per_task=2)
    shutil.rmtree(plan.parts_dir)
    assert plan.points == n
    sizes = [b.read[1] - b.read[0] for b in plan.blocks]
    assert max(sizes) < 0.6 * n              # memory per task bounded by its windows, not the strip
    got = _blocks(street, tmp_path / "blk", opts, images_per_task=2)
    assert got[0]["window_peak_points"] == max(sizes)


def test_soft_blocks_own_disjoint_points_and_sum_probabilities_in_the_same_order(soft_street, tmp_path):
    opts = TransferOptions(soft=True, **SHORT)
    task = strip_tasks(open_dataset(soft_street), tmp_path / "p", opts, True)[1]
    plan = plan_strip(task, images_per_task=2)
    shutil.rmtree(plan.parts_dir)
    writes = [b.write for b in plan.blocks]
    assert all(a[1] == b[0] for a, b in zip(writes, writes[1:]))           # disjoint, contiguous
    assert sum(len(b.images) for b in plan.blocks) > len({i for b in plan.blocks for i in b.images})
    ref = _single(soft_street, tmp_path / "one", opts)
    got = _blocks(soft_street, tmp_path / "blk", opts, images_per_task=2)
    for r, g in zip(ref, got):
        assert g["mode"].startswith("blocks")
        assert_same_strip(r["output"], g["output"])
    pc = read_points(got[1]["output"])
    phist = np.stack([pc["p" + n] for n in CITYSCAPES.field_names], 1)
    seen = pc["n_views"] > 0
    np.testing.assert_allclose(phist[seen].sum(axis=1), pc["n_views"][seen], rtol=2e-3)


def test_unsorted_strip_and_no_time_window_keep_one_task(street, tmp_path):
    shuffled = tmp_path / "shuffled"
    shutil.copytree(street, shuffled)
    src = read_points(shuffled / "c0" / "strip_000.laz")
    perm = np.random.default_rng(0).permutation(len(src))
    write_points(shuffled / "c0" / "strip_000.laz", src[perm], overwrite=True, offset=[-20.0, -20.0, 0.0])
    opts = TransferOptions(**SHORT)
    plan = plan_strip(strip_tasks(open_dataset(shuffled), tmp_path / "p", opts, True)[0], images_per_task=2)
    assert not plan.blocks and "unsorted" in plan.reason
    ref = _single(shuffled, tmp_path / "one", opts)
    got = _blocks(shuffled, tmp_path / "blk", opts, images_per_task=2)
    assert got[0]["mode"].startswith("whole") and got[1]["mode"].startswith("blocks")
    for r, g in zip(ref, got):
        assert_same_strip(r["output"], g["output"])
    nowin = TransferOptions(time_window=None)
    assert not plan_strip(strip_tasks(open_dataset(street), tmp_path / "q", nowin, True)[0], images_per_task=2).blocks


def test_one_and_two_workers_give_identical_strips(street, tmp_path):
    out1, out2 = tmp_path / "w1", tmp_path / "w2"
    args = ["--dataset", str(street), "--time-window", "0.3", "--chunk-size", "3000", "-q"]
    assert tool.run(args + ["--out", str(out1), "--workers", "1"]) == 0
    assert tool.run(args + ["--out", str(out2), "--workers", "2", "--images-per-task", "3"]) == 0
    r1 = json.loads((out1 / "transfer.json").read_text())
    r2 = json.loads((out2 / "transfer.json").read_text())
    assert [s["mode"] for s in r1["strips"]] == ["streamed"] * 2
    assert all(s["mode"].startswith("blocks") for s in r2["strips"])
    for name in ("strip_000.laz", "strip_001.laz"):
        assert_same_strip(out1 / "c0" / name, out2 / "c0" / name)
    assert r1["total"]["votes"] == r2["total"]["votes"] and r1["total"]["gt_accuracy_seen"] == r2["total"]["gt_accuracy_seen"]
    assert_no_leftovers(out2)


def test_two_workers_cut_a_single_strip_by_themselves(street, tmp_path):
    """Automatic choice: fewer strips than two per worker -> blocks without --images-per-task."""
    one = tmp_path / "one"
    shutil.copytree(street, one)
    manifest = tomllib.loads((one / "dataset.toml").read_text())
    manifest["campaigns"][0]["strips"] = manifest["campaigns"][0]["strips"][1:]
    (one / "dataset.toml").write_text(tomli_w.dumps(manifest))
    assert len(open_dataset(one).campaigns[0].strips) == 1
    opts = TransferOptions(**SHORT)
    ref = _single(one, tmp_path / "ref", opts)
    got = _blocks(one, tmp_path / "blk", opts, executor=Executor("local", workers=2))
    assert got[0]["blocks"] == 4
    assert_same_strip(ref[0]["output"], got[0]["output"])


def test_failed_block_keeps_the_previous_output_and_leaves_no_parts(street, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(street, ds)
    out = tmp_path / "out"
    args = ["--dataset", str(ds), "--out", str(out), "--time-window", "0.3", "--images-per-task", "2", "-q"]
    assert tool.run(args) == 0
    before = (out / "c0" / "strip_001.laz").read_bytes()
    # No silent overwrite: the second run refuses before any work.
    assert tool.run(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--overwrite" in err[0]
    # A label image of the wrong size is found inside a block task: one line, nothing lost.
    write_label_image(ds / "c0" / "labels" / "rear_0006.png", np.zeros((50, 60), np.uint8))
    stale = parts_dir_for(out / "c0" / "strip_000.laz")
    stale.mkdir()
    (stale / "junk.npy").write_bytes(b"left by an interrupted run")
    assert tool.run(args + ["--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "60x50" in err[0]
    assert (out / "c0" / "strip_001.laz").read_bytes() == before
    assert_no_leftovers(out)


def test_bad_images_per_task_is_one_line(street, tmp_path, capsys):
    assert tool.run(["--dataset", str(street), "--out", str(tmp_path / "o"), "--images-per-task", "-2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--images-per-task" in err[0]


def test_image_groups_split_to_the_point_budget():
    lo = np.arange(0, 1000, 10)
    hi = lo + 120                                  # every window 120 points, windows overlap
    groups = _image_groups(lo, hi, None, 2, 300)
    assert [i for g in groups for i in g] == list(range(100))                 # consecutive, complete
    assert all(hi[g].max() - lo[g].min() <= 300 or len(g) == 1 for g in groups)
    assert len(_image_groups(lo, hi, 30, 1, 10**9)) == 4
    assert len(_image_groups(lo[:3], hi[:3], 1, 8, 10**9)) == 3               # never more than the images
    assert [len(g) for g in _image_groups(lo[:1], hi[:1], None, 4, 10)] == [1]


@pytest.mark.parametrize("suffix", [".laz", ".las"])
def test_ranged_reads_give_the_same_points(tmp_path, suffix):
    rng = np.random.default_rng(1)
    n = 120_500                                    # LASzip chunks of 50 000: ranges cross them
    from toolkit.records import PointCloud
    pc = PointCloud.from_fields(x=rng.uniform(0, 100, n), y=rng.uniform(0, 100, n), z=rng.uniform(0, 10, n),
                                gps_time=np.sort(rng.uniform(0, 50, n)), intensity=rng.integers(0, 999, n).astype(np.uint16))
    path = write_points(tmp_path / f"s{suffix}", pc)
    src = LasSource(path)
    full = src.read()
    for start, stop in [(0, 7), (49_999, 50_002), (50_000, 110_000), (77_777, None), (n - 3, n + 10), (9, 9)]:
        parts = list(src.chunks(6_000, start, stop))
        assert all(len(c) <= 6_000 for c in parts)
        for f in ("gps_time", "x", "intensity"):
            got = np.concatenate([c[f] for c in parts]) if parts else np.zeros(0, full[f].dtype)
            assert np.array_equal(got, full[f][start:stop]), (f, start, stop)
        # The lean reader of the time blocks: the same coordinates and times.
        coords = list(src.coordinates(6_000, start, stop))
        xyz = np.concatenate([c[0] for c in coords]) if coords else np.zeros((0, 3))
        t = np.concatenate([c[1] for c in coords]) if coords else np.zeros(0)
        assert np.array_equal(xyz, full.xyz[start:stop]) and np.array_equal(t, full["gps_time"][start:stop])
        assert all(c[0] is None for c in src.coordinates(6_000, start, stop, xyz=False))


def test_overlapping_parts_add_votes_with_saturation():
    from toolkit.transfer.strip import _add_saturating
    target = np.array([[65000, 3, 0]], dtype=np.uint16)
    _add_saturating(target, np.array([[1000, 4, 65535]], dtype=np.uint16))
    assert target.tolist() == [[65535, 7, 65535]] and target.dtype == np.uint16
