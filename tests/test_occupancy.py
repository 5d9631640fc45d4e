"""lt-occupancy: distinct-campaign counts per voxel, identical however the work is split."""

from __future__ import annotations

import json

import numpy as np
import pytest

from test_align import E0, N0, make_campaigns
from toolkit.strips import collect_strips
from toolkit.errors import InputError
from toolkit.io.las import read_points, write_points
from toolkit.geometry.grid import Grid
from toolkit.occupancy import count_distinct_campaigns, count_distinct_reference
from toolkit.bench.occupancy import benchmark_counting
from toolkit.occupancy.kernel import synthetic_scan_keys
from toolkit.occupancy.stage import OccupancyOptions, compute_occupancy
from toolkit.parallel import Executor
from toolkit.records import PointCloud


@pytest.mark.parametrize("n_campaigns", [1, 3, 14, 64, 65, 200])
def test_kernel_matches_np_unique(rng, n_campaigns):
    n = 50_000
    keys = rng.integers(0, 3000, n).astype(np.int64) * 7919      # many points per voxel
    keys[::7] = rng.integers(0, 2**62, len(keys[::7]))             # and many voxels seen once
    camps = rng.integers(0, n_campaigns, n).astype(np.uint16)
    ours = count_distinct_campaigns(keys, camps, n_campaigns)
    assert np.array_equal(ours, count_distinct_reference(keys, camps, n_campaigns))
    assert ours.max() <= n_campaigns


def test_kernel_is_independent_of_point_order(rng):
    keys, camps = synthetic_scan_keys(200_000, 5, seed=2)
    v = count_distinct_campaigns(keys, camps, 5)
    perm = rng.permutation(len(keys))
    assert np.array_equal(count_distinct_campaigns(keys[perm], camps[perm], 5), v[perm])
    # A brute-force check on a few voxels: the set of campaigns that share the key.
    for i in rng.integers(0, len(keys), 20):
        assert v[i] == len(set(camps[keys == keys[i]].tolist()))


def test_kernel_grows_its_table_and_reports_stats():
    keys = np.arange(100_000, dtype=np.int64) * 3      # every point its own voxel
    camps = np.zeros(len(keys), dtype=np.uint8)
    v, stats = count_distinct_campaigns(keys, camps, 1, return_stats=True)
    assert (v == 1).all() and stats.voxels == len(keys) and stats.table_slots >= 2 * len(keys) // 64
    assert stats.peak_bytes > keys.nbytes


@pytest.mark.parametrize("n_campaigns", [3, 70])
def test_dense_and_hash_paths_agree_with_np_unique(rng, n_campaigns):
    keys, camps = synthetic_scan_keys(100_000, n_campaigns, seed=4)
    dense, stats = count_distinct_campaigns(keys, camps, n_campaigns, return_stats=True)
    assert stats.method == "dense"
    assert np.array_equal(dense, count_distinct_reference(keys, camps, n_campaigns))
    # One far-away point per column stretches the z ranges beyond the dense budget: hash path.
    far = keys.copy()
    far[::50] |= np.int64((1 << 23) - 1)
    hashed, stats = count_distinct_campaigns(far, camps, n_campaigns, return_stats=True)
    assert stats.method == "hash"
    assert np.array_equal(hashed, count_distinct_reference(far, camps, n_campaigns))


def test_kernel_rejects_bad_campaign_indices():
    with pytest.raises(InputError, match="campaign indices"):
        count_distinct_campaigns(np.array([1, 2]), np.array([0, 3]), 2)


def test_grid_tiles_partition_voxels():
    g = Grid(0.05, 2.0, (0.0, 0.0, 0.0))
    xyz = np.array([[1.999, 0.0, 0.0], [2.0, 0.0, 0.0], [-0.001, 0, 0]])
    ix, iy, iz = g.voxel_indices(xyz)
    assert ix.tolist() == [39, 40, -1]
    tx, _ = g.tile_of(ix, iy)
    assert tx.tolist() == [0, 1, -1]
    with pytest.raises(InputError, match="whole number"):
        Grid(0.05, 2.01)


def test_benchmark_reports_identical_results():
    b = benchmark_counting(n_points=200_000, n_campaigns=14, repeats=1)
    assert b.results_identical and b.points == 200_000 and b.kernel_points_per_s > 0
    assert b.peak_bytes_per_tile > 200_000 * 8


@pytest.fixture(scope="module")
def campaigns4(tmp_path_factory):
    root = tmp_path_factory.mktemp("occ4")
    eye = [np.eye(4)] * 4        # already aligned: occupancy alone is under test
    _, cars = make_campaigns(root, 4, n_points=40_000, seed=7, offsets=eye, length=60.0)
    return root, cars


def _v(out_dir, rel):
    return read_points(out_dir / rel)


def _split_runs(campaigns4, tmp_path, splits):
    root, _ = campaigns4
    strips, names, _ = collect_strips(inputs=[root])
    runs = {}
    for label, tile, workers in splits:
        out = tmp_path / label
        ex = Executor("local" if workers == 2 else "sync", workers)
        with ex:
            rep = compute_occupancy(strips, names, out, OccupancyOptions(tile_size=tile), ex)
        runs[label] = [read_points(out / s.relative) for s in strips]
        assert rep.points == sum(len(p) for p in runs[label])
    first = runs[splits[0][0]]
    for label, _, _ in splits[1:]:
        for a, b in zip(first, runs[label]):
            assert np.array_equal(a["v_count"], b["v_count"]), label
    return strips, names, runs


def test_a_retried_bucket_task_counts_nothing_twice(campaigns4, tmp_path):
    from toolkit.occupancy.stage import bucket_strip, count_tile

    root, _ = campaigns4
    strips, names, _ = collect_strips(inputs=[root])
    opt = OccupancyOptions(tile_size=5.0, chunk_size=7_000)     # several chunks per strip
    counts = {}
    for label, tries in (("once", 1), ("twice", 2)):
        work = tmp_path / label
        tiles = set()
        for s in strips:
            for _ in range(tries if s.index == strips[0].index else 1):   # the first strip's task is retried
                tiles |= set(bucket_strip(s, str(work), opt).tiles)
        camp = {s.index: s.campaign_index for s in strips}
        counts[label] = [count_tile(t, str(work), camp, len(names)) for t in sorted(tiles)]
        # Recounting a tile (a retried count task) gives the same answer.
        assert count_tile(sorted(tiles)[0], str(work), camp, len(names)) == counts[label][0]
    assert counts["twice"] == counts["once"]
    assert sum(t.points for t in counts["once"]) == sum(len(read_points(s.path)) for s in strips)


@pytest.mark.slow
def test_counts_do_not_depend_on_workers(campaigns4, tmp_path):
    _split_runs(campaigns4, tmp_path, (("one", 5.0, 1), ("two", 5.0, 2)))


def test_counts_do_not_depend_on_tiles(campaigns4, tmp_path):
    strips, names, runs = _split_runs(campaigns4, tmp_path, (("big", 25.0, 1), ("small", 5.0, 1)))
    # The same counts computed directly from all points at once.
    allp = [read_points(s.path) for s in strips]
    xyz = np.concatenate([p.xyz for p in allp])
    camp = np.concatenate([np.full(len(p), s.campaign_index) for p, s in zip(allp, strips)]).astype(np.uint8)
    g = Grid(0.05, 25.0)
    ix, iy, iz = g.voxel_indices(xyz)
    tx, ty = g.tile_of(ix, iy)
    key = np.unique(np.stack([ix, iy, iz], axis=1), axis=0, return_inverse=True)[1].ravel()
    expect = count_distinct_reference(key, camp, len(names))
    got = np.concatenate([p["v_count"] for p in runs["big"]])
    assert np.array_equal(got, expect)
    v_norm = np.concatenate([p["v_norm"] for p in runs["big"]])
    assert np.allclose(v_norm, got / len(names))


def test_fields_are_kept_and_moving_cars_score_low(campaigns4, tmp_path):
    root, _ = campaigns4
    strips, names, _ = collect_strips(inputs=[root])
    # Voxels of 0.4 m: the synthetic street is sampled sparsely, so most campaigns hit most voxels.
    compute_occupancy(strips, names, tmp_path, OccupancyOptions(voxel_size=0.4, tile_size=20.0))
    for s in strips:
        src, out = read_points(s.path), read_points(tmp_path / s.relative)
        assert out.field_names == src.field_names + ("v_count", "v_norm")
        assert np.array_equal(out["gt_instance"], src["gt_instance"]) and np.array_equal(out.xyz, src.xyz)
    pts = PointCloud.concatenate([read_points(tmp_path / s.relative) for s in strips])
    car = pts["gt_instance"] > 0
    # Each campaign's car stands somewhere else: its voxels are seen once; the street by all four.
    assert pts["v_norm"][car].mean() < 0.4 < 0.7 < pts["v_norm"][~car].mean()


def test_transforms_are_applied_before_voxelising(tmp_path):
    from test_align import offset_matrix

    rng = np.random.default_rng(11)
    offsets = [np.eye(4)] + [offset_matrix(rng, shift=0.4) for _ in range(2)]
    root = tmp_path / "in"
    truth, _ = make_campaigns(root, 3, n_points=30_000, seed=8, offsets=offsets, length=40.0)
    strips, names, _ = collect_strips(inputs=[root])
    tf = {}
    from toolkit.geometry.transforms import TileTransforms

    for name, G in truth.items():
        # Exact truth as the alignment: every tile of a 100 m grid gets inv(G).
        tf[name] = TileTransforms(100.0, (0.0, 0.0), {(a, b): np.linalg.inv(G) for a in range(5499, 5502)
                                                      for b in range(57999, 58002)})
    compute_occupancy(strips, names, tmp_path / "al", OccupancyOptions(voxel_size=0.25, tile_size=20.0), transforms=tf)
    compute_occupancy(strips, names, tmp_path / "raw", OccupancyOptions(voxel_size=0.25, tile_size=20.0))
    static_al = np.concatenate([read_points(tmp_path / "al" / s.relative)["v_norm"] for s in strips])
    static_raw = np.concatenate([read_points(tmp_path / "raw" / s.relative)["v_norm"] for s in strips])
    assert static_al.mean() > static_raw.mean() + 0.1


def test_lt_occupancy_tool(campaigns4, tmp_path, capsys):
    from tools.occupancy import run

    root, _ = campaigns4
    out = tmp_path / "occ"
    assert run(["--in", str(root), "--out", str(out), "--voxel", "0.1", "--tile-size", "10", "-q"]) == 0
    rep = json.loads((out / "occupancy_report.json").read_text())
    assert rep["n_campaigns"] == 4 and sum(rep["count_histogram"]) == rep["points"]
    assert (out / "c0" / "strip_0.laz").is_file() and (out / "occupancy_report.md").is_file()
    # Again without --overwrite: refused with one line; a bad tile size likewise.
    assert run(["--in", str(root), "--out", str(out), "-q"]) == 2
    assert "exists" in capsys.readouterr().err
    assert run(["--in", str(root), "--out", str(tmp_path / "o2"), "--tile-size", "0.33", "-q"]) == 2
    assert "whole number" in capsys.readouterr().err


def test_campaigns_km_apart_are_refused(tmp_path):
    from tools.occupancy import run

    rng = np.random.default_rng(1)
    for name, dx in (("a", 0.0), ("b", 5000.0)):
        p = rng.uniform(0, 10, (1000, 3)) + [E0 + dx, N0, 0]
        (tmp_path / "in" / name).mkdir(parents=True)
        write_points(tmp_path / "in" / name / "s.laz", PointCloud.from_fields(x=p[:, 0], y=p[:, 1], z=p[:, 2]))
    assert run(["--in", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "-q"]) == 2


@pytest.mark.slow
def test_simulator_moving_objects_score_low_and_alignment_helps(tmp_path):
    from test_align import simulate
    from toolkit.align import AlignOptions, align_campaigns
    from toolkit.occupancy.measure import separation

    ds = tmp_path / "sim"
    simulate(ds, 5, seed=1)
    strips, names, _ = collect_strips(dataset=ds)
    report = align_campaigns(strips, names, None, AlignOptions(), tmp_path)
    compute_occupancy(strips, names, tmp_path / "al", OccupancyOptions(), transforms=report.transforms())
    compute_occupancy(strips, names, tmp_path / "raw", OccupancyOptions())
    aligned = separation(tmp_path / "al", ds / "truth.json")
    raw = separation(tmp_path / "raw", ds / "truth.json")
    assert aligned.points["moving"] > 500
    assert aligned.mean_v_norm["moving"] < aligned.mean_v_norm["static"] - 0.1
    # Offsets left in smear static structure over neighbouring voxels: the separation shrinks.
    assert aligned.static_minus_moving > raw.static_minus_moving + 0.05


def test_transfer_outputs_keep_their_histograms(tmp_path):
    from toolkit.labels import CITYSCAPES

    rng = np.random.default_rng(2)
    p = rng.uniform(0, 5, (2000, 3)) + [E0, N0, 0]
    hist = rng.integers(0, 9, (2000, CITYSCAPES.num_bins)).astype(np.uint16)
    for name in ("2017-03", "2017-04"):
        pc = PointCloud.from_fields(x=p[:, 0], y=p[:, 1], z=p[:, 2]).with_histogram(hist)
        write_points(tmp_path / "transfer" / name / "strip_000.laz", pc.with_fields(label=hist.argmax(1).astype(np.uint8)))
    strips, names, _ = collect_strips(inputs=[tmp_path / "transfer"])
    compute_occupancy(strips, names, tmp_path / "occ", OccupancyOptions())
    out = read_points(tmp_path / "occ" / "2017-04" / "strip_000.laz")
    assert np.array_equal(out.histogram(), hist) and "label" in out
    assert (out["v_count"] == 2).all() and np.allclose(out["v_norm"], 1.0)   # the same points twice


# --- the stage as a library call ----------------------------------------------------------------

def _tree_bytes(root) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != ".lt-lock"}


def test_library_run_writes_the_cli_bytes(campaigns4, tmp_path):
    import datetime
    import shutil

    from toolkit import occupancy
    from toolkit.io.las import LasSource
    from tools.occupancy import run

    root, _ = campaigns4
    out = tmp_path / "occ"
    # The old spelling --voxel still works (a hidden alias of --voxel-size).
    assert run(["--in", str(root), "--out", str(out), "--voxel", "0.1", "--tile-size", "10", "-q"]) == 0
    by_cli = _tree_bytes(out)
    shutil.rmtree(out)
    report = occupancy.run(root, out, OccupancyOptions(voxel_size=0.1, tile_size=10.0))
    assert _tree_bytes(out) == by_cli and "c3/strip_0.laz" in by_cli
    assert json.loads(by_cli["occupancy_report.json"]) == json.loads(json.dumps(report.to_dict()))
    assert json.loads(by_cli["occupancy_report.json"])["options"]["voxel"] == 0.1     # the file's own key names
    shutil.rmtree(out)
    assert run(["--in", str(root), "--out", str(out), "--voxel-size", "0.1", "--tile-size", "10", "-q"]) == 0
    assert _tree_bytes(out) == by_cli
    day = datetime.date(2012, 5, 6)
    occupancy.run([root], tmp_path / "dated", OccupancyOptions(voxel_size=0.1, tile_size=10.0), creation_date=day)
    assert LasSource(tmp_path / "dated" / "c0" / "strip_0.laz").header.creation_date == day


def test_options_from_a_mapping_name_the_bad_key(tmp_path):
    from toolkit.options import options_from_mapping
    from toolkit.pipeline.config import load_config

    opt = options_from_mapping(OccupancyOptions, {"voxel_size": 0.1, "grid_origin": [1, 2, 3]}, "[occupancy]")
    assert opt.voxel_size == 0.1 and opt.grid_origin == (1.0, 2.0, 3.0)
    with pytest.raises(InputError, match=r"\[occupancy\]: tile_size.*expected float"):
        options_from_mapping(OccupancyOptions, {"tile_size": "25"}, "[occupancy]")
    # In a pipeline config the key is named before any stage runs (align.support may be None or a number).
    cfg = tmp_path / "p.toml"
    cfg.write_text('dataset = "x"\n[align]\nsupport = "wide"\n')
    with pytest.raises(InputError, match=r"align\.support.*expected float"):
        load_config(cfg)
