"""The heavy stages give the same per-point outputs on one worker and on a Dask cluster.

Each stage tool runs in-process (``tools.X.run([...])``) on the simulator's tiny preset, once
with ``--scheduler sync`` and once on a cluster, and every field of every output strip is
compared exactly (bit patterns, so NaN == NaN). The default run uses an existing
LocalCluster of two worker processes started here (``--scheduler tcp://127.0.0.1:PORT``);
the slow case runs every stage (with lt-align) on both and on the embedded cluster (``--workers 2``).
lt-clean trains (sampling mapped over the strips) and applies (``apply_strip`` per strip).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from toolkit.io.las import LasSource
from toolkit.io.strips import find_strips
from toolkit.parallel import Executor

FAST_STAGES = ("transfer", "occupancy")
ALL_STAGES = ("transfer", "align", "occupancy", "cluster", "clean")


# -- fixtures ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    from tools import simulate
    root = tmp_path_factory.mktemp("scale") / "tiny"
    assert simulate.run(["--preset", "tiny", "--seed", "3", "--out", str(root), "-q", "--workers", "1"]) == 0
    return root


@pytest.fixture(scope="module")
def cluster_address():
    """An existing Dask cluster (what ``--scheduler ADDRESS`` is for): two single-threaded processes."""
    from distributed import LocalCluster
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=50)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


@pytest.fixture(scope="module")
def sync_outputs(tiny, tmp_path_factory) -> dict:
    """Every stage once with --scheduler sync (the reference the cluster runs are compared with)."""
    return run_stages(tiny, tmp_path_factory.mktemp("sync"), ["--scheduler", "sync"])


# -- helpers ----------------------------------------------------------------------------------

def run_tool(name: str, argv: list[str]) -> None:
    import importlib
    tool = importlib.import_module(f"tools.{name}")
    assert tool.run(argv + ["-q"]) == 0, f"lt-{name} {' '.join(argv)} failed"


def run_clean(strips_dir: Path, out: Path, scheduler: list[str]) -> Path:
    """lt-clean train (a LightGBM remover with neighbourhood features) and lt-clean apply."""
    prefix = out / "model" / "remover"
    run_tool("clean", ["train", "--in", str(strips_dir), "--method", "remove", "--model", str(prefix),
                       "--n-iter", "0", "--neighbourhood", "--max-points", "20000", "--chunk-size", "20000"]
             + scheduler)
    # Small chunks: the neighbourhood halo (previous and next chunk) is exercised on every strip.
    run_tool("clean", ["apply", "--model", f"{prefix}.json", "--in", str(strips_dir), "--out", str(out / "clean"),
                       "--chunk-size", "20000", "--unknown", "keep"] + scheduler)
    return out / "clean"


def run_stages(dataset: Path, out: Path, scheduler: list[str], stages=FAST_STAGES) -> dict:
    """transfer -> align -> occupancy -> cluster, clean; returns each stage's output directory."""
    d = {s: out / s for s in stages}
    if "clean" in d:
        assert "occupancy" in d, "the cleaner's features include v_norm"
    run_tool("transfer", ["--dataset", str(dataset), "--out", str(d["transfer"]), "--chunk-size", "30000"]
             + scheduler)
    transforms = []
    if "align" in d:
        run_tool("align", ["--in", str(d["transfer"]), "--out", str(d["align"])] + scheduler)
        transforms = ["--transforms", str(d["align"] / "transforms.json")]
    if "occupancy" in d:
        run_tool("occupancy", ["--in", str(d["transfer"]), "--out", str(d["occupancy"]), "--tile-size", "10"]
                 + transforms + scheduler)
    if "cluster" in d:
        run_tool("cluster", ["--in", str(d["transfer"]), "--out", str(d["cluster"]), "--k", "6",
                             "--chunk-size", "30000"] + scheduler)
    if "clean" in d:
        run_clean(d["occupancy"], out, scheduler)
    return d


def strip_fields(path: Path) -> dict[str, np.ndarray]:
    """Every field of a strip, whole, as raw bytes-comparable arrays."""
    pc = LasSource(path).read()
    return {name: np.ascontiguousarray(pc[name]) for name in pc.field_names}


def assert_same_strips(a: Path, b: Path) -> int:
    """Every strip under ``a`` has a twin under ``b`` with the same fields, bit for bit; returns the count."""
    sa, sb = find_strips(a), find_strips(b)
    assert [r for r, _ in sa] == [r for r, _ in sb]
    for (rel, pa), (_, pb) in zip(sa, sb):
        fa, fb = strip_fields(pa), strip_fields(pb)
        assert list(fa) == list(fb), rel
        for name in fa:
            assert fa[name].dtype == fb[name].dtype, (rel, name)
            # Bit patterns: NaN == NaN, -0.0 != 0.0.
            assert fa[name].tobytes() == fb[name].tobytes(), f"{rel}: field {name} differs"
    return len(sa)


def assert_same_transforms(a: Path, b: Path) -> None:
    """The same tiles, statuses and transforms.

    Open3D's tensor ICP is not bit-reproducible even between two runs in one process (its
    parallel reductions sum in varying order): matrices agree to ~1e-10 m, the last bits of a
    world coordinate. Everything else must be equal.
    """
    ta = json.loads((a / "transforms.json").read_text())
    tb = json.loads((b / "transforms.json").read_text())
    assert ta.keys() == tb.keys() and ta["campaigns"].keys() == tb["campaigns"].keys()
    n = 0
    for c in ta["campaigns"]:
        tiles_a, tiles_b = ta["campaigns"][c]["tiles"], tb["campaigns"][c]["tiles"]
        assert [t["tile"] for t in tiles_a] == [t["tile"] for t in tiles_b], c
        for x, y in zip(tiles_a, tiles_b):
            ma, mb = np.asarray(x["matrix"]), np.asarray(y["matrix"])
            np.testing.assert_allclose(ma[:3, :3], mb[:3, :3], rtol=0, atol=1e-12)
            np.testing.assert_allclose(ma[:3, 3], mb[:3, 3], rtol=0, atol=1e-8)
            n += 1
    assert n > 0, "no aligned tile to compare"
    ra = json.loads((a / "align_report.json").read_text())
    rb = json.loads((b / "align_report.json").read_text())
    status = lambda r: sorted((t["campaign"], tuple(t["tile"]), t["status"]) for t in r["tiles"])  # noqa: E731
    assert status(ra) == status(rb)


# -- tests ------------------------------------------------------------------------------------

def test_transfer_and_occupancy_are_identical_on_an_existing_cluster(tiny, sync_outputs, cluster_address, tmp_path):
    """--scheduler tcp://... (an existing cluster) gives the same strips as --scheduler sync."""
    remote = run_stages(tiny, tmp_path, ["--scheduler", cluster_address])
    for stage in FAST_STAGES:
        assert assert_same_strips(sync_outputs[stage], remote[stage]) == 4, stage
    fields = set(LasSource(next(remote["occupancy"].rglob("*.laz"))).extra_names)
    assert {"hist_road", "label", "n_views", "v_count", "v_norm"} <= fields


def test_outputs_are_not_trivially_equal(sync_outputs):
    """The strips compared carry real results: votes, and voxels seen by one and by both campaigns."""
    pc = LasSource(next((sync_outputs["occupancy"] / "campaign_00").glob("*.laz"))).read()
    assert (pc["n_views"] > 0).mean() > 0.3
    assert set(np.unique(pc["v_count"])) >= {1, 2}


@pytest.mark.slow
def test_all_stages_are_identical_on_the_embedded_and_an_existing_cluster(tiny, cluster_address, tmp_path):
    """transfer, align, occupancy (aligned), cluster, clean: sync vs --workers 2 vs tcp://."""
    runs = {name: run_stages(tiny, tmp_path / name, sched, ALL_STAGES) for name, sched in
            (("sync", ["--scheduler", "sync"]), ("local", ["--scheduler", "local", "--workers", "2"]),
             ("remote", ["--scheduler", cluster_address]))}
    for other in ("local", "remote"):
        assert_same_transforms(runs["sync"]["align"], runs[other]["align"])
        for stage in ("transfer", "occupancy", "cluster", "clean"):
            assert assert_same_strips(runs["sync"][stage], runs[other][stage]) == 4, (other, stage)
    # The comparison covered each stage's own fields, and they carry real results.
    fields = set()
    for stage in ("transfer", "occupancy", "cluster", "clean"):
        fields |= set(LasSource(next(runs["sync"][stage].rglob("*.laz"))).extra_names)
    assert {"hist_road", "label", "n_views", "v_count", "v_norm", "cluster", "clean_label", "keep"} <= fields
    cl = LasSource(next((runs["sync"]["cluster"] / "campaign_00").glob("*.laz"))).read()
    assert len(np.unique(cl["cluster"][cl["cluster"] != 65535])) >= 3
    cleaned = LasSource(next((runs["sync"]["clean"] / "campaign_00").glob("*.laz"))).read()
    assert 0 < cleaned["keep"].mean() < 1


def _numba_threads(_) -> int:
    import numba
    return numba.get_num_threads()


def test_local_cluster_prints_its_dashboard_and_shares_the_cores(capsys):
    from toolkit.parallel import default_workers
    from toolkit.progress import set_verbosity
    set_verbosity(1)          # the dashboard link is printed with -v only (it dies with the stage)
    try:
        with Executor("local", workers=2) as ex:
            threads = ex.map(_numba_threads, [0, 1])
            link = ex.dashboard_link
    finally:
        set_verbosity(0)
    err = capsys.readouterr().err
    assert link and link.startswith("http://") and f"Dask dashboard: {link}" in err
    # numba kernels in each worker use its share of the cores, not all of them (no oversubscription).
    assert threads == [max(1, default_workers() // 2)] * 2


@pytest.mark.slow   # waits for the connection timeout (10 s)
def test_unreachable_scheduler_is_one_line_error(tiny, tmp_path, capsys):
    from tools import transfer
    code = transfer.run(["--dataset", str(tiny), "--out", str(tmp_path / "t"), "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "cannot reach the Dask scheduler" in err[0]


# -- LightGBM's own Dask estimators for the learned cleaners -----------------------------------

@pytest.fixture(scope="module")
def planted_strips(tmp_path_factory) -> list[Path]:
    """Three strips with planted label noise and exact truth (toolkit.cleaning.synthetic)."""
    from toolkit.cleaning.synthetic import planted_noise
    from toolkit.io.las import write_points
    d = tmp_path_factory.mktemp("planted")
    return [write_points(d / f"strip_{i}.laz", planted_noise(6000, seed=20 + i).cloud) for i in range(3)]


def _local_reference_accuracy(paths, method: str, params: dict, classes) -> float:
    """The same training rows (same per-strip split) fitted by single-machine LightGBM."""
    from lightgbm import LGBMClassifier
    from toolkit.cleaning.training import collect_strip
    from toolkit.features import FeatureSpec
    from toolkit.cleaning.dask_fit import _split_part
    parts = [_split_part(collect_strip((i, str(p)), [FeatureSpec().to_dict()], 1.0, 0), i, 0, 0.15, method, classes)
             for i, p in enumerate(paths)]
    cat = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    clf = LGBMClassifier(verbose=-1, random_state=0, n_jobs=1, **params).fit(cat("X"), cat("y"))
    return float((clf.predict(cat("X_test")) == cat("y_test")).mean())


@pytest.mark.parametrize("method", ["remove", pytest.param("flip", marks=pytest.mark.slow)])
def test_dask_lightgbm_cleaner_trains_and_predicts(method, planted_strips, cluster_address, tmp_path):
    from distributed import Client
    from toolkit.cleaning.model_io import apply_strip, load_model
    from toolkit.features import FeatureSpec
    from toolkit.cleaning.dask_fit import dask_fit_cleaner
    params = {"n_estimators": 30, "num_leaves": 15, "max_depth": 6}
    with Client(cluster_address) as client:
        model, report = dask_fit_cleaner(method, planted_strips, FeatureSpec(), client, params=params)
    assert report["trained_with"] == "lightgbm.DaskLGBMClassifier" and report["workers"] == 2
    assert report["partitions"] == 3 and report["train_points"] + report["test_points"] == 18_000
    # As good as single-machine LightGBM on the same rows, and better than not cleaning at all.
    classes = list(model.classes) if method == "flip" else None
    reference = _local_reference_accuracy(planted_strips, method, params, classes)
    acc = report["test"]["accuracy"]
    assert abs(acc - reference) < 0.03, (acc, reference)
    pc = LasSource(planted_strips[0]).read()
    untouched = float((pc["label"] == pc["gt_label"]).mean())
    assert acc > untouched + 0.05 if method == "flip" else acc > max(untouched, 1 - untouched) + 0.02
    # The model is an ordinary cleaning model: saved as text + JSON, applied per chunk.
    path = model.save(tmp_path / "dask_model")
    assert load_model(path).info["trained_with"] == "lightgbm.DaskLGBMClassifier"
    summary = apply_strip((str(planted_strips[0]), str(tmp_path / "clean.laz")), str(path), chunk_size=2000)
    assert summary["points"] == 6000
    out = LasSource(tmp_path / "clean.laz").read()
    if method == "remove":
        assert 0.3 < out["keep"].mean() < 1.0
    else:
        assert (out["clean_label"] == out["gt_label"]).mean() > untouched


# -- compiled inference per chunk: the vector kernel ------------------------------------------

@pytest.mark.parametrize("objective,params,rows", [
    ("binary", {"max_depth": 8, "num_leaves": 63}, 1000),      # blocks of 256 + a short one
    ("binary", {"max_depth": 1}, 37),                           # depth 1: only the root step
    ("binary", {"max_depth": 3, "min_data_in_leaf": 400}, 300),  # leaves above the bottom (padding)
    ("multiclass", {"max_depth": 5, "num_class": 3}, 513),
    ("binary", {"max_depth": 10, "num_leaves": 200}, 129),
])
def test_vector_kernel_equals_scalar_kernel_and_booster(objective, params, rows):
    """The 16-lane gather kernel gives bitwise the scalar lockstep kernel's sums and LightGBM's scores."""
    import lightgbm as lgb
    from toolkit.cleaning.inference import CompiledForest
    rng = np.random.default_rng(4)
    X = rng.random((4000, 9)).astype(np.float32)
    y = (X[:, 0] * 3).astype(int) if objective == "multiclass" else (X[:, 0] + X[:, 1] ** 2 > 0.8).astype(int)
    b = lgb.train({"objective": objective, "verbose": -1, "num_threads": 1, **params}, lgb.Dataset(X, y), 25)
    forest = CompiledForest.from_booster(b)
    assert 0 < forest.depth <= params["max_depth"]   # complete trees exist: the vector kernel runs
    Q = rng.random((rows, 9)).astype(np.float32)
    Q[::7, 3] = 0.0
    vector = forest.raw_score(Q, kernel="complete", dedup=False)
    scalar = forest.raw_score(Q, kernel="complete_scalar", dedup=False)
    general = forest.raw_score(Q, kernel="general", dedup=False)
    assert np.array_equal(vector, scalar) and np.array_equal(vector, general)
    raw = b.predict(Q, raw_score=True).reshape(rows, -1)
    assert np.max(np.abs(vector - raw)) < 1e-12
    assert np.allclose(forest.predict(Q, dedup=False), b.predict(Q), rtol=0, atol=1e-12)
    # A value exactly at a threshold goes left, as in LightGBM (x <= t): rows with one feature on a
    # node's (float32) threshold.
    nodes = np.flatnonzero(np.isfinite(forest.threshold))[:200]
    on = np.repeat(Q[:1], len(nodes), axis=0)
    on[np.arange(len(nodes)), forest.feature[nodes]] = forest.threshold[nodes]
    assert np.array_equal(forest.raw_score(on, kernel="complete", dedup=False),
                          forest.raw_score(on, kernel="general", dedup=False))
    assert np.max(np.abs(forest.raw_score(on, dedup=False) - b.predict(on, raw_score=True).reshape(len(on), -1))) < 1e-12


def _lt_clean_train_dask(planted_strips, tmp_path, capsys, execution: list, search: list, apply_execution: list):
    """lt-clean train --dask: lightgbm's Dask estimator trains, the model is saved as LightGBM text +
    JSON sidecar and lt-clean apply uses it; returns the sidecar."""
    from tools import clean
    prefix = tmp_path / "models" / "remove"
    assert clean.run(["train", "--in", *map(str, planted_strips), "--method", "remove", "--dask", *execution,
                      "--max-points", "0", *search, "--model", str(prefix)]) == 0
    out = capsys.readouterr().out
    assert "2 Dask workers" in out and "3 partitions" in out
    sidecar = json.loads((tmp_path / "models" / "remove.json").read_text())
    assert sidecar["info"]["trained_with"] == "lightgbm.DaskLGBMClassifier" and sidecar["info"]["workers"] == 2
    assert sidecar["info"]["train_points"] > 14_000          # every point but the held-out 15 %
    texts = list((tmp_path / "models").glob("remove.*.txt"))
    assert len(texts) == 1 and texts[0].read_text().startswith("tree")
    assert clean.run(["apply", "--model", str(prefix), "--in", str(planted_strips[0].parent), "--out",
                      str(tmp_path / "cleaned"), *apply_execution, "-q"]) == 0
    cleaned = LasSource(next((tmp_path / "cleaned").rglob("strip_0.laz"))).read()
    right = cleaned["label"] == cleaned["gt_label"]
    keep = cleaned["keep"].astype(bool)
    assert 0.3 < keep.mean() < 1.0 and right[keep].mean() > right.mean() + 0.05   # kept points are better labelled
    return sidecar


def test_lt_clean_train_dask_on_an_existing_cluster(planted_strips, cluster_address, tmp_path, capsys):
    sidecar = _lt_clean_train_dask(planted_strips, tmp_path, capsys, ["--scheduler", cluster_address],
                                   ["--n-iter", "0"], ["--scheduler", "sync"])
    assert "search" not in sidecar["info"]


@pytest.mark.slow   # ~25 s: a random search, and two embedded clusters started
def test_lt_clean_train_dask_on_an_embedded_two_worker_cluster(planted_strips, tmp_path, capsys):
    sidecar = _lt_clean_train_dask(planted_strips, tmp_path, capsys, ["--workers", "2"],
                                   ["--n-iter", "2", "--search-points", "4000"], ["--workers", "2"])
    assert 3000 < sidecar["info"]["search"]["points"] <= 4500


def test_lt_clean_train_dask_needs_a_cluster_and_a_learned_method(planted_strips, tmp_path, capsys):
    from tools import clean
    base = ["train", "--in", str(planted_strips[0]), "--dask", "--model", str(tmp_path / "m")]
    assert clean.run(base + ["--method", "remove"]) == 2
    assert "needs a Dask cluster" in capsys.readouterr().err
    assert clean.run(base + ["--method", "entropy", "--workers", "2"]) == 2
    assert "--dask: covers --method remove and flip" in capsys.readouterr().err
