"""Intermediate strips as uncompressed LAS: an output directory's declared format, the pipeline's
``intermediate`` option, and the export's bytes unchanged by it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from toolkit.bench.storage import CHAIN_CONFIG
from toolkit.errors import InputError
from toolkit.io.las import LasSource, write_points
from toolkit.io.strips import (POINTS_FORMAT_FILE, declare_points_format, declared_points_format, find_strips,
                               output_path)
from toolkit.pipeline.runner import MARKER, Stage, hash_tree, run_stages
from toolkit.records import PointCloud


def test_output_path_takes_the_declared_format_else_the_inputs(tmp_path):
    rel = Path("c0") / "s.laz"
    assert output_path(tmp_path, rel) == tmp_path / "c0" / "s.laz"          # no declaration: mirrored
    assert declared_points_format(tmp_path) is None
    declare_points_format(tmp_path, ".LAS")
    assert declared_points_format(tmp_path) == ".las"
    assert output_path(tmp_path, rel) == tmp_path / "c0" / "s.las"
    assert output_path(tmp_path, rel, ".laz") == tmp_path / "c0" / "s.laz"   # an explicit suffix wins
    assert output_path(tmp_path / "c0", rel) == tmp_path / "c0" / "c0" / "s.laz"   # only the directory itself
    with pytest.raises(InputError, match="neither .las nor .laz"):
        declare_points_format(tmp_path, ".ply")
    (tmp_path / POINTS_FORMAT_FILE).write_text("{not json")
    with pytest.raises(InputError, match="neither .las nor .laz"):
        output_path(tmp_path, rel)
    # find_strips never takes the declaration for a strip
    declare_points_format(tmp_path, ".las")
    write_points(tmp_path / "c0" / "s.las", PointCloud.from_fields(x=np.zeros(3), y=np.zeros(3), z=np.arange(3.0)))
    assert [r.as_posix() for r, _ in find_strips(tmp_path)] == ["c0/s.las"]


def _strip(rng, n=4000):
    xyz = rng.uniform([5e5, 5.8e6, 30], [5e5 + 80, 5.8e6 + 30, 40], (n, 3))
    hist = np.zeros((n, 20), np.uint16)
    hist[np.arange(n), rng.integers(0, 19, n)] = rng.integers(1, 5, n)
    return PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], gps_time=np.sort(rng.uniform(0, 9, n)),
                                  intensity=rng.integers(0, 4000, n).astype(np.uint16)).with_histogram(hist) \
        .with_fields(label=hist.argmax(1).astype(np.uint8))


def test_a_stage_writes_las_where_declared_with_the_same_points_and_the_export_is_byte_identical(tmp_path):
    """lt-cluster into a declared directory writes .las with every field, header and CRS of the .laz
    it writes without; the export of either is byte for byte the same."""
    from toolkit import cluster, export
    from toolkit.export import ExportOptions

    rng = np.random.default_rng(4)
    for s in range(2):
        write_points(tmp_path / "in" / "c0" / f"s{s}.laz", _strip(rng), offset=[5e5, 5.8e6, 0], crs=25832)
    opts = cluster.ClusterOptions(k=4, sample=2000, n_init=1)
    cluster.run([tmp_path / "in"], tmp_path / "laz", opts)
    declare_points_format(tmp_path / "las", ".las")
    cluster.run([tmp_path / "in"], tmp_path / "las", opts)
    laz = [p for _, p in find_strips(tmp_path / "laz")]
    las = [p for _, p in find_strips(tmp_path / "las")]
    assert [p.suffix for p in laz] == [".laz"] * 2 and [p.suffix for p in las] == [".las"] * 2
    for a, b in zip(laz, las):
        sa, sb = LasSource(a), LasSource(b)
        assert sa.compressed and not sb.compressed
        assert sa.header.point_format.id == sb.header.point_format.id
        assert list(sa.header.point_format.dimension_names) == list(sb.header.point_format.dimension_names)
        assert np.array_equal(sa.header.scales, sb.header.scales) and np.array_equal(sa.header.offsets, sb.header.offsets)
        assert sa.crs == sb.crs and sa.crs.to_epsg() == 25832
        da, db = sa.read().data, sb.read().data
        assert da.dtype == db.dtype and all(np.array_equal(da[f], db[f], equal_nan=True) for f in da.dtype.names)
        assert os.path.getsize(b) > 2 * os.path.getsize(a)       # the price: bytes on disk
    day = __import__("datetime").date(2021, 3, 1)
    export.run(tmp_path / "laz", tmp_path / "ex_laz", ExportOptions(tile_size=30.0), creation_date=day)
    export.run(tmp_path / "las", tmp_path / "ex_las", ExportOptions(tile_size=30.0), creation_date=day)
    assert hash_tree(tmp_path / "ex_laz") == hash_tree(tmp_path / "ex_las")
    assert sorted(p.name for p in (tmp_path / "ex_las" / "laz").iterdir())[0].endswith(".laz")


def test_runner_declares_the_format_before_the_stage_and_keys_on_it(tmp_path):
    seen = []

    def func(ctx):
        seen.append((declared_points_format(ctx.out_dir), declared_points_format(ctx.out_dir / "points")))
        return {}

    def stage(fmt, dirs=(".",)):
        return Stage("s", func, points_format=fmt, points_dirs=dirs)

    records = run_stages([stage(".las")], tmp_path, {})
    assert seen == [(".las", None)] and records[0].status == "ran"
    assert run_stages([stage(".las")], tmp_path, {})[0].status == "skipped"
    assert run_stages([stage(".laz", ("points",))], tmp_path, {})[0].status == "ran"   # a new key
    assert seen[-1] == (None, ".laz") and (tmp_path / "01_s" / MARKER).exists()
    assert not (tmp_path / "01_s" / "points").exists()      # declared, nothing written: removed again
    assert run_stages([Stage("s", func)], tmp_path, {})[0].status == "ran"
    assert seen[-1] == (None, None)


def test_config_takes_intermediate_las_or_laz(tmp_path):
    from toolkit.pipeline.config import DEFAULTS, EXAMPLE, load_config

    assert DEFAULTS["intermediate"] == "las" and 'intermediate = "las"' in EXAMPLE
    cfg = tmp_path / "p.toml"
    cfg.write_text('intermediate = "zip"\n[simulate]\nenabled = true\n')
    with pytest.raises(InputError, match="intermediate"):
        load_config(cfg)
    cfg.write_text('intermediate = "laz"\n[simulate]\nenabled = true\n')
    assert load_config(cfg)["intermediate"] == "laz"


@pytest.mark.slow
def test_pipeline_with_las_intermediates_exports_the_same_bytes(tmp_path):
    """The whole tiny chain twice, intermediate LAZ vs LAS: every file of the export identical, the
    intermediate strips .las from the transfer on, the same points in every stage."""
    env = dict(os.environ, SOURCE_DATE_EPOCH="1700000000")
    repo = Path(__file__).resolve().parents[1]
    for fmt in ("laz", "las"):
        # the chain lt-bench's storage_passes case measures, on the tiny preset
        (tmp_path / f"{fmt}.toml").write_text(CHAIN_CONFIG.format(out=f"out_{fmt}", fmt=fmt, preset="tiny"))
        done = subprocess.run([sys.executable, "-m", "tools.pipeline", str(tmp_path / f"{fmt}.toml"), "-q"],
                              cwd=repo, env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
    a, b = tmp_path / "out_laz", tmp_path / "out_las"
    assert hash_tree(a / "10_export") == hash_tree(b / "10_export")
    for stage in ("03_transfer", "05_occupancy", "06_cluster", "08_clean/points"):
        la, lb = [p for _, p in find_strips(a / stage)], [p for _, p in find_strips(b / stage)]
        assert {p.suffix for p in la} == {".laz"} and {p.suffix for p in lb} == {".las"}
        for x, y in zip(la, lb):
            dx, dy = LasSource(x).read().data, LasSource(y).read().data
            assert all(np.array_equal(dx[f], dy[f], equal_nan=True) for f in dx.dtype.names)
    # the transfer's strips follow the declaration too (strip_output_path): one LAZ read (the
    # simulator's strips) and one LAZ write (the export's tiles) in the whole LAS chain
    assert {p.suffix for _, p in find_strips(b / "03_transfer")} == {".las"}
    ev_a = json.loads((a / "09_evaluate_clean" / "evaluation.json").read_text())
    ev_b = json.loads((b / "09_evaluate_clean" / "evaluation.json").read_text())
    assert ev_a["original"]["mean_iou"] == ev_b["original"]["mean_iou"]


def test_transfer_names_its_strips_in_the_declared_format(tmp_path):
    """strip_output_path (the transfer's outputs, and the box scorecard's look-up of them) takes the
    output directory's declared format, else .laz as before."""
    from types import SimpleNamespace

    from toolkit.transfer.strip import strip_output_path

    campaign = SimpleNamespace(index=0, name="campaign_00")
    assert strip_output_path(tmp_path, campaign, Path("strips/strip_000.laz")) == tmp_path / "campaign_00" / "strip_000.laz"
    declare_points_format(tmp_path, ".las")
    assert strip_output_path(tmp_path, campaign, Path("strips/strip_000.laz")) == tmp_path / "campaign_00" / "strip_000.las"
    declare_points_format(tmp_path, ".laz")
    assert strip_output_path(tmp_path, campaign, Path("a/strip_001.las")) == tmp_path / "campaign_00" / "strip_001.laz"
