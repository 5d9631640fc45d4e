"""Histogram k-means: planted mixtures are found; the tool writes a cluster per point and a summary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from toolkit.cluster import NO_CLUSTER, HistogramKMeans, nearest_center, summarize, cluster_strip
from toolkit.errors import InputError
from toolkit.histogram import normalize
from toolkit.io.las import LasSource, write_points
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud

BUILDING, VEG, ROAD, CAR = (CITYSCAPES.index(n) for n in ("building", "vegetation", "road", "car"))


def planted_histograms(rng, n_per=400):
    """Three populations: pure building, pure vegetation, façade behind a crown (building + vegetation)."""
    def block(weights, n):
        views = rng.integers(10, 20, size=n)
        h = np.zeros((n, 20), np.uint16)
        for i, v in enumerate(views):
            h[i] = np.bincount(rng.choice(20, size=v, p=weights), minlength=20)
        return h

    w_b = np.zeros(20); w_b[BUILDING] = 0.95; w_b[ROAD] = 0.05
    w_v = np.zeros(20); w_v[VEG] = 0.95; w_v[ROAD] = 0.05
    w_m = np.zeros(20); w_m[BUILDING] = 0.5; w_m[VEG] = 0.5
    hist = np.vstack([block(w_b, n_per), block(w_v, n_per), block(w_m, n_per)])
    truth = np.repeat([0, 1, 2], n_per)
    return hist, truth


def test_planted_mixture_gets_its_own_cluster(rng):
    hist, truth = planted_histograms(rng)
    km = HistogramKMeans(n_clusters=3, random_state=0).fit(hist)
    ids = km.predict(hist)
    # Each planted population maps to one cluster, and the three clusters differ.
    majority = [np.bincount(ids[truth == t]).argmax() for t in range(3)]
    assert len(set(majority)) == 3
    purity = np.mean([np.mean(ids[truth == t] == majority[t]) for t in range(3)])
    assert purity > 0.95
    mixed_center = km.cluster_centers_[majority[2]]
    assert 0.3 < mixed_center[BUILDING] < 0.7 and 0.3 < mixed_center[VEG] < 0.7


def test_matches_scikit_learn_assignment(rng):
    hist, _ = planted_histograms(rng, 300)
    km = HistogramKMeans(n_clusters=4, random_state=1).fit(hist)
    from sklearn.metrics import pairwise_distances_argmin
    expect = pairwise_distances_argmin(normalize(hist).astype(np.float64), km.cluster_centers_)
    assert np.array_equal(km.predict(hist).astype(np.intp), expect)
    # chunked assignment gives the same answer as one block
    assert np.array_equal(nearest_center(normalize(hist), km.cluster_centers_, chunk_size=7), expect)


def test_minibatch_on_large_sample_and_canonical_order(rng, monkeypatch):
    import toolkit.cluster

    hist, truth = planted_histograms(rng, 400)
    big = np.repeat(hist, 50, axis=0)
    monkeypatch.setattr(toolkit.cluster, "EXACT_LIMIT", 20)      # more distinct rows: mini-batch path
    km = HistogramKMeans(n_clusters=3, max_sample=60_000, random_state=0).fit(big)
    assert km.algorithm_ == "minibatch"
    dominant = np.argmax(km.cluster_centers_, axis=1)
    assert list(dominant) == sorted(dominant)
    ids = km.predict(hist)
    assert len({np.bincount(ids[truth == t]).argmax() for t in range(3)}) == 3


def test_weighted_distinct_rows_fit_as_well_as_plain_kmeans(rng):
    from sklearn.cluster import KMeans

    hist, _ = planted_histograms(rng, 300)
    hist = np.vstack([hist, hist[:200]])               # duplicates, as real vote histograms have
    x = normalize(hist).astype(np.float64)
    km = HistogramKMeans(3, random_state=0, n_init=5).fit(hist)
    assert km.n_distinct_fit_ < len(hist)
    ref = KMeans(3, n_init=5, random_state=0).fit(x)
    ours = ((x - km.cluster_centers_[km.predict(hist)]) ** 2).sum()
    assert ours <= ref.inertia_ * (1 + 1e-6)           # same optimum as plain k-means on every row
    assert np.isclose(ours, km.inertia_, rtol=1e-6)     # the weighted inertia is the plain one
    assert (np.bincount(km.predict(hist), minlength=3) > 0).all()   # no empty cluster


def test_same_seed_same_model(rng):
    hist, _ = planted_histograms(rng, 200)
    a = HistogramKMeans(5, random_state=3).fit(hist).cluster_centers_
    b = HistogramKMeans(5, random_state=3).fit(hist).cluster_centers_
    assert np.array_equal(a, b)


def test_voteless_points_and_errors():
    h = np.zeros((4, 20), np.uint16)
    h[0, ROAD] = 3
    h[1, CAR] = 2
    km = HistogramKMeans(2, random_state=0).fit(h)
    ids = km.predict(h)
    assert ids[2] == NO_CLUSTER and ids[3] == NO_CLUSTER and ids[0] != ids[1]
    with pytest.raises(InputError, match="distinct"):
        HistogramKMeans(3, random_state=0).fit(h)
    with pytest.raises(InputError, match="shape"):
        km.predict(np.zeros((3, 5)))
    with pytest.raises(InputError, match="not fitted"):
        HistogramKMeans(2).predict(h)
    rt = HistogramKMeans.from_dict(json.loads(json.dumps(km.to_dict())))
    assert np.array_equal(rt.predict(h), ids)


def _write_strip(path, hist, rng, gt=None):
    n = len(hist)
    cols = dict(x=rng.uniform(0, 50, n), y=rng.uniform(0, 10, n), z=rng.uniform(0, 5, n),
                gps_time=np.arange(n, dtype=np.float64))
    if gt is not None:
        cols["gt_label"] = gt.astype(np.uint8)
    pc = PointCloud.from_fields(**cols).with_histogram(hist)
    write_points(path, pc)


def test_cluster_strip_sums_and_summary(tmp_path, rng):
    hist, truth = planted_histograms(rng, 200)
    hist[:10] = 0                                        # ten points no image saw
    gt = np.where(truth == 1, VEG, BUILDING)            # the mixed façade is really building
    _write_strip(tmp_path / "a.laz", hist, rng, gt)
    km = HistogramKMeans(3, random_state=0).fit(hist)
    res = cluster_strip((str(tmp_path / "a.laz"), str(tmp_path / "out" / "a.laz")), km.to_dict(), chunk_size=150)
    assert res["points"] == len(hist)
    out = LasSource(tmp_path / "out" / "a.laz").read()
    assert np.array_equal(out["cluster"], km.predict(hist))
    assert np.array_equal(out.histogram(), hist)
    summaries = summarize([res])
    none = [s for s in summaries if s.cluster == NO_CLUSTER]
    assert len(none) == 1 and none[0].points == 10 and none[0].wrong_share is None
    summaries = [s for s in summaries if s.cluster != NO_CLUSTER]
    mixed = [s for s in summaries if len(s.mixes) > 1 and s.mixes[1][1] > 0.3]
    assert len(mixed) == 1 and {c for c, _ in mixed[0].mixes[:2]} == {"building", "vegetation"}
    # the mixed cluster holds the wrongly labelled points (about half vote vegetation first)
    pure = [s for s in summaries if s not in mixed]
    assert mixed[0].wrong_share > 0.25 and all(s.wrong_share < 0.05 for s in pure)


def test_lt_cluster_tool(tmp_path, rng):
    from tools.cluster import run

    hist, truth = planted_histograms(rng, 150)
    (tmp_path / "in" / "c0").mkdir(parents=True)
    _write_strip(tmp_path / "in" / "c0" / "s0.laz", hist[::2], rng)
    _write_strip(tmp_path / "in" / "c0" / "s1.laz", hist[1::2], rng)
    out = tmp_path / "out"
    assert run(["--in", str(tmp_path / "in"), "--out", str(out), "--k", "3", "-q"]) == 0
    rep = json.loads((out / "clusters.json").read_text())
    assert rep["points"] == len(hist) and len(rep["model"]["centers"]) == 3
    ids = np.concatenate([LasSource(out / "c0" / f"s{i}.laz").read()["cluster"] for i in range(2)])
    assert set(np.unique(ids)) == {0, 1, 2}
    assert "| cluster |" in (out / "clusters.md").read_text()
    # refuses to overwrite without --overwrite, exit 2
    assert run(["--in", str(tmp_path / "in"), "--out", str(out), "--k", "3", "-q"]) == 2
    assert run(["--in", str(tmp_path / "in"), "--out", str(out), "--k", "3", "-q", "--overwrite"]) == 0


def test_lt_cluster_without_histograms(tmp_path, rng, capsys):
    from tools.cluster import run

    pc = PointCloud.from_fields(x=rng.uniform(0, 1, 10), y=rng.uniform(0, 1, 10), z=rng.uniform(0, 1, 10))
    write_points(tmp_path / "plain.laz", pc)
    assert run(["--in", str(tmp_path / "plain.laz"), "--out", str(tmp_path / "o"), "-q"]) == 2
    assert "lt-transfer" in capsys.readouterr().err


def test_library_run_writes_the_cli_bytes(tmp_path, rng):
    import datetime
    import shutil

    from toolkit import cluster
    from toolkit.options import options_from_mapping
    from tools.cluster import run

    hist, _ = planted_histograms(rng, 150)
    (tmp_path / "in" / "c0").mkdir(parents=True)
    _write_strip(tmp_path / "in" / "c0" / "s0.laz", hist[::2], rng)
    _write_strip(tmp_path / "in" / "c0" / "s1.laz", hist[1::2], rng)
    out = tmp_path / "out"
    assert run(["--in", str(tmp_path / "in"), "--out", str(out), "--k", "3", "--seed", "2", "-q"]) == 0
    files = ("clusters.json", "clusters.md", "c0/s0.laz", "c0/s1.laz")
    by_cli = {f: (out / f).read_bytes() for f in files}
    shutil.rmtree(out)
    options = options_from_mapping(cluster.ClusterOptions, {"k": 3, "seed": 2}, "[cluster]")
    report = cluster.run(tmp_path / "in", out, options)
    assert {f: (out / f).read_bytes() for f in files} == by_cli
    assert report.points == len(hist) and report.outputs["markdown"] == out / "clusters.md"
    with pytest.raises(InputError, match=r"\[cluster\]: k.*expected int"):
        options_from_mapping(cluster.ClusterOptions, {"k": 3.5}, "[cluster]")
    day = datetime.date(2013, 7, 8)
    cluster.run([tmp_path / "in"], tmp_path / "dated", options, creation_date=day)
    assert LasSource(tmp_path / "dated" / "c0" / "s0.laz").header.creation_date == day
