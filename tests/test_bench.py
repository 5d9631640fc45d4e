"""lt-bench's harness: medians, ratios, goals, the campaign projection and the JSON it prints.

Timings are never asserted (the machine is shared); fake cases return fixed numbers so the
arithmetic can be checked exactly.
"""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from toolkit.bench import (CASES, GOALS, Measurement, goal_met, projected_campaign_hours, run_cases,
                           summarize_runs, threads_per_core)


@pytest.fixture
def fake_cases(monkeypatch):
    """A module with cases whose numbers are known: each call returns the next of a sequence."""
    mod = types.ModuleType("fake_bench_cases")
    seq = iter([(10.0, 5.0), (30.0, 5.0), (20.0, 10.0)])

    def bench_steady(scale=1.0):
        ours, base = next(seq)
        return Measurement("steady", "things/s", ours * scale, base * scale, "the old way", extra={"ours": ours})

    def bench_broken(scale=1.0):
        raise RuntimeError("kaput")

    def bench_counting(scale=1.0):   # named like a real case so its goal applies
        return Measurement("occupancy_counting", "points/s", 39e6, 1e6, "np.unique")

    mod.bench_steady, mod.bench_broken, mod.bench_counting = bench_steady, bench_broken, bench_counting
    monkeypatch.setitem(sys.modules, "fake_bench_cases", mod)
    return [("fake_bench_cases", "bench_steady"), ("fake_bench_cases", "bench_broken"),
            ("fake_bench_cases", "bench_counting"), ("no_such_module_here", "bench_x")]


def test_medians_of_repeats_and_ratio_of_each_run(fake_cases):
    res = {r["case"]: r for r in run_cases(repeats=3, cases=fake_cases)}
    s = res["steady"]
    assert s["status"] == "ok" and s["repeats"] == 3
    assert s["ours"] == 20.0 and s["baseline"] == 5.0
    # The ratio is the median of the per-run ratios (2, 6, 2), not ours / baseline of the medians (4).
    assert s["ratio"] == 2.0
    assert s["ours_runs"] == [10.0, 30.0, 20.0] and s["baseline_runs"] == [5.0, 5.0, 10.0]
    assert s["extra"] == {"ours": 20.0}          # extra of the median run
    assert s["threads"] == 1 and s["function"] == "fake_bench_cases:bench_steady"


def test_failing_and_missing_cases_are_reported_not_raised(fake_cases):
    res = {r["case"]: r for r in run_cases(repeats=1, cases=fake_cases)}
    assert res["broken"]["status"].startswith("failed (RuntimeError: kaput")
    assert res["x"]["status"].startswith("unavailable")
    assert res["occupancy_counting"]["goal_met"] is False     # 39 M < 40 M points/s


def test_each_case_is_reported_as_it_finishes(fake_cases):
    seen = []
    results = run_cases(repeats=1, cases=fake_cases, on_result=lambda r: seen.append([c["case"] for c in r]))
    assert seen == [["steady"], ["steady", "broken"], ["steady", "broken", "occupancy_counting"],
                    ["steady", "broken", "occupancy_counting", "x"]]
    assert len(results) == 4


def test_selection_by_short_or_full_name(fake_cases):
    assert [r["case"] for r in run_cases(["steady"], repeats=1, cases=fake_cases)] == ["steady"]
    assert [r["case"] for r in run_cases(["bench_counting"], repeats=1, cases=fake_cases)] == ["occupancy_counting"]


def test_scale_reaches_the_case(fake_cases):
    r = run_cases(["steady"], repeats=1, scale=0.5, cases=fake_cases)[0]
    assert r["ours"] == 5.0 and r["baseline"] == 2.5


def test_summarize_without_baseline():
    r = summarize_runs([Measurement("seg", "images/s", v) for v in (3.0, 1.0)])
    assert r["ours"] == 2.0 and r["baseline"] is None and r["ratio"] is None


def test_goals():
    assert goal_met({"case": "tracer_pyramid_vs_open3d", "ratio": 2.0}) is True
    assert goal_met({"case": "transfer_end_to_end", "ratio": 9.9}) is False
    assert goal_met({"case": "transfer_end_to_end", "ratio": 10.0}) is True
    assert goal_met({"case": "cleaning_inference", "extra": {"slowest_points_per_s": 0.9e6}}) is False
    assert goal_met({"case": "cleaning_inference", "ours": 7e6, "extra": {"slowest_points_per_s": 1.2e6}}) is True
    assert goal_met({"case": "dask_2_workers", "extra": {"identical_results": True}}) is True
    assert goal_met({"case": "streamed_strip_peak_rss", "extra": {"projected_peak_mb_1e8_points": 5000.0}}) is False
    assert goal_met({"case": "laz_read", "ours": 1.0}) is None
    assert goal_met({"case": "occupancy_counting"}) is None     # no value: unknown, not failed


def test_every_goal_names_a_case_that_exists():
    from tools.bench import TOOL_CASES
    import importlib
    for module, func in TOOL_CASES:
        assert hasattr(importlib.import_module(module), func), (module, func)
    # Goal keys are the Measurement names the cases return; check the ones we can name statically.
    names = {"projection_histogram", "tracer_pyramid_vs_open3d", "occupancy_counting", "cleaning_inference",
             "streamed_strip_peak_rss", "dask_2_workers", "transfer_end_to_end", "segmentation_espnetv2",
             "cleaning_training"}
    assert set(GOALS) == names
    assert len(CASES) == len(set(CASES))


def test_projection_arithmetic():
    from toolkit.bench.harness import ALL_LAZ_PASSES, POINT_PASSES, TRANSFER_LAZ_PASSES
    results = [
        {"case": "segmentation", "status": "ok", "ours": 2.0, "unit": "images/s",     # ESPNet: never used
         "extra": {"model": "ESPNet", "photo_size": [2452, 2056]}},
        {"case": "segmentation_espnetv2", "status": "ok", "ours": 4.0, "unit": "images/s",
         "extra": {"model": "ESPNetv2 s=2.0", "photo_size": [1242, 375]}},
        {"case": "transfer_end_to_end", "status": "ok", "ours": 1e7, "unit": "point-views/s",
         "extra": {"points": 1000, "raytrace": {"votes": 6000}}},
        {"case": "projection_histogram", "status": "ok", "ours": 1e9, "unit": "point-views/s"},  # never used
        {"case": "occupancy_counting", "status": "ok", "ours": 5e7, "unit": "points/s"},
        {"case": "cleaning_inference", "status": "ok", "ours": 2e6, "unit": "points/s",
         "extra": {"remove_or_flip": {"points_per_s": 1e6}, "remove_or_flip_pipeline": {"points_per_s": 5e5}}},
        {"case": "icp_tile", "status": "ok", "ours": 0.5, "unit": "tiles/s"},
        {"case": "laz_read", "status": "ok", "ours": 2e6, "unit": "points/s", "baseline": 2e7,
         "extra": {"laz_write_points_per_s": 1e6, "laz_read_cpu_points_per_s": 4e6, "laz_write_cpu_points_per_s": 2e6,
                   "las_read_cpu_points_per_s": 4e7, "las_write_cpu_points_per_s": 2e7}},
        {"case": "dask_2_workers", "status": "ok", "ours": 1.0, "unit": "points/s",
         "extra": {"views_per_point": 3.0}},
        {"case": "render", "status": "failed (x)"},
    ]
    p = projected_campaign_hours(results, points=1e9, images=1e4, cores=16)
    cs = p["core_seconds"]
    # Every stage's passes: 13 before, now only the raw strips' read and the export's tiles
    # compressed, the rest LAS (the transfer's strips included); 4 + 2 while the transfer wrote LAZ.
    assert [sum(v[i] for v in POINT_PASSES.values()) for i in range(4)] == [1, 1, 7, 4]
    assert [sum(v[i] for v in TRANSFER_LAZ_PASSES.values()) for i in range(4)] == [4, 2, 4, 3]
    assert sum(map(sum, ALL_LAZ_PASSES.values())) == 13 == sum(map(sum, POINT_PASSES.values()))
    a = p["assumptions"]
    assert (a["laz_reads"], a["laz_writes"], a["las_reads"], a["las_writes"]) == (1, 1, 7, 4)
    assert a["laz_passes"]["occupancy"] == {"reads": 0, "writes": 0} and a["las_passes"]["cluster"] == {"reads": 2, "writes": 1}
    assert a["laz_passes_before"] == {"reads": 8, "writes": 5}
    assert cs["segment"] == pytest.approx(1e4 / 4.0)             # lt-bench's own ESPNetv2, not ESPNet
    assert cs["transfer"] == pytest.approx(1e9 * 6.0 / 1e7)   # views of the transfer case's own street
    assert cs["occupancy"] == pytest.approx(1e9 / 5e7)
    assert cs["clean"] == pytest.approx(1e9 / 5e5)    # the pipeline's method with its default features
    assert cs["icp"] == pytest.approx(1e9 / 1e6 / 0.5)          # 1000 tiles of 1e6 points, 2 CPU-s each
    assert cs["laz_io"] == pytest.approx(1e9 * (1 / 4e6 + 1 / 2e6))   # CPU-time rates
    assert cs["las_io"] == pytest.approx(1e9 * (7 / 4e7 + 4 / 2e7))
    total = 2500 + 600 + 20 + 2000 + 2000 + 750 + 375
    assert p["core_hours"] == pytest.approx(total / 3600) and p["dominant"] == "segment"
    assert p["hours_on_cores"] == pytest.approx(total / 16 / 3600)
    assert p["goal_met"] is (total / 16 / 3600 < 0.25) and p["missing"] == []
    assert a["views_per_point"] == 6.0 and a["views_per_point_source"].startswith("measured on the transfer case")
    assert a["views_per_point_measured"] == {"transfer_street": 6.0, "simulator_tiny": 3.0}
    assert a["segmentation"]["photo_size"] == [1242, 375] and a["segmentation"]["model"] == "ESPNetv2 s=2.0"
    # the transfer rate is lt-transfer's default path (a case timing another one leaves a missing entry)
    assert a["transfer_path"]["is_default"], a["transfer_path"]
    other = [dict(r, extra={**r["extra"], "default_path": {"occlusion": "zbuffer"}}) if r["case"] == "transfer_end_to_end"
             else r for r in results]
    o = projected_campaign_hours(other)
    assert o["goal_met"] is None and o["missing"][0].startswith("transfer: the case times")
    assert any("k-means" in x for x in a["not_included"])
    # Given views per point win; without the end-to-end transfer the transfer is missing (never the
    # projection kernel's rate), and no goal is claimed; without ESPNetv2, ESPNet does not stand in.
    q = projected_campaign_hours([r for r in results if r["case"] not in ("transfer_end_to_end", "segmentation_espnetv2")],
                                 views_per_point=4.0)
    assert "transfer" not in q["core_seconds"] and "segment" not in q["core_seconds"]
    assert q["missing"] == ["segment: case segmentation_espnetv2 not measured",
                            "transfer: case transfer_end_to_end not measured"]
    assert q["assumptions"]["views_per_point_source"] == "given" and q["goal_met"] is None
    # Without the pipeline-feature figure the histogram-feature one; without both the plain inference
    # rate; wall LAZ rates without CPU
    # ones, and the LAS read rate is the case's baseline.
    plain = [dict(r, extra={}) if r["case"] in ("cleaning_inference",) else r for r in results]
    plain = [dict(r, extra={"laz_write_points_per_s": 1e6, "las_write_points_per_s": 1e7}) if r["case"] == "laz_read"
             else r for r in plain]
    r = projected_campaign_hours(plain)
    assert r["core_seconds"]["clean"] == pytest.approx(1e9 / 2e6)
    assert r["core_seconds"]["laz_io"] == pytest.approx(1e9 * (1 / 2e6 + 1 / 1e6))
    assert r["core_seconds"]["las_io"] == pytest.approx(1e9 * (7 / 2e7 + 4 / 1e7))
    hist_only = [dict(r, extra={"remove_or_flip": {"points_per_s": 1e6}}) if r["case"] == "cleaning_inference" else r
                 for r in results]
    assert projected_campaign_hours(hist_only)["core_seconds"]["clean"] == pytest.approx(1e9 / 1e6)
    # Pass counts can be given (e.g. every pass compressed, as before).
    before = projected_campaign_hours(results, laz_reads=8, laz_writes=5, las_reads=0, las_writes=0)
    assert before["core_seconds"]["laz_io"] == pytest.approx(1e9 * (8 / 4e6 + 5 / 2e6))
    assert "las_io" not in before["core_seconds"]


def test_projection_with_nothing_measured():
    p = projected_campaign_hours([{"case": "laz_read", "status": "failed (x)"}])
    assert p["core_seconds"] == {} and p["goal_met"] is None


def test_threads_per_core_restores_the_setting():
    import numba
    before = numba.get_num_threads()
    with threads_per_core(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before


def test_lt_bench_prints_json_and_writes_markdown(tmp_path, capsys):
    from tools import bench
    out = tmp_path / "bench.json"
    assert bench.run(["--cases", "laz_io", "--scale", "0.01", "--repeats", "2", "--out", str(out), "-q"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    assert printed["repeats"] == 2 and printed["threads"] == 1 and printed["complete"] is True
    (case,) = printed["cases"]
    assert case["case"] == "laz_read" and case["status"] == "ok" and len(case["ours_runs"]) == 2
    assert case["extra"]["points"] == 20_000 and case["ours"] > 0 and case["baseline"] > 0
    assert case["ratio"] == pytest.approx(float(np.median([a / b for a, b in zip(case["ours_runs"],
                                                                                   case["baseline_runs"])])))
    proj = printed["projection"]
    assert set(proj["core_seconds"]) == {"laz_io", "las_io"} and proj["assumptions"]["cores"] == 16
    md = out.with_suffix(".md").read_text()
    assert "| laz_read | points/s |" in md and "Projected campaign" in md
    # Refuses to overwrite without --overwrite.
    assert bench.run(["--cases", "laz_io", "--scale", "0.01", "--out", str(out), "-q"]) == 2


def test_unknown_case_is_one_line_error(capsys):
    from tools import bench
    assert bench.run(["--cases", "no_such_case"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown case" in err[0]


def test_combine_saved_runs_into_one_report(tmp_path, capsys):
    from tools import bench
    a, b, out = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "all.json"
    assert bench.run(["--cases", "laz_io", "--scale", "0.01", "--repeats", "1", "--out", str(a), "-q"]) == 0
    assert bench.run(["--cases", "counting", "--scale", "0.01", "--repeats", "1", "--out", str(b), "-q"]) == 0
    capsys.readouterr()
    saved = {c["case"]: c for f in (a, b) for c in json.loads(f.read_text())["cases"]}
    # Nothing new runs without --cases: the report holds both files' cases, unchanged, and one projection.
    assert bench.run(["--combine", str(a), str(b), "--out", str(out), "-q"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [c["case"] for c in rep["cases"]] == ["laz_read", "occupancy_counting"]
    for c in rep["cases"]:
        assert c["ours_runs"] == saved[c["case"]]["ours_runs"] and c["source"]
    assert set(rep["projection"]["core_seconds"]) == {"laz_io", "las_io", "occupancy"}
    assert "Cases combined from" in out.with_suffix(".md").read_text()
    # A case measured now replaces the saved one in place.
    assert bench.run(["--combine", str(a), str(b), "--cases", "laz_io", "--scale", "0.01", "--repeats", "2", "-q"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [c["case"] for c in rep["cases"]] == ["laz_read", "occupancy_counting"]
    assert len(rep["cases"][0]["ours_runs"]) == 2 and "source" not in rep["cases"][0]
    # Something that is not an lt-bench output: one line, exit 2.
    bad = tmp_path / "bad.json"
    bad.write_text('{"x": 1}')
    assert bench.run(["--combine", str(bad), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.json" in err[0] and "lt-bench output" in err[0]


def test_lt_bench_without_arguments_prints_help_and_runs_nothing(capsys, monkeypatch):
    from tools import bench

    ran = []
    monkeypatch.setattr(bench, "run_cases", lambda *a, **k: ran.append(a) or [])
    assert bench.run([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: lt-bench") and "--all" in out and ran == []
    # --all is the explicit full run (every case, through run_cases with no selection).
    assert bench.run(["--all", "-q"]) == 0
    assert len(ran) == 1 and ran[0][0] is None
    assert json.loads(capsys.readouterr().out)["cases"] == []
    assert bench.run(["--all", "--cases", "laz_io"]) == 2          # one or the other


def test_no_stage_module_imports_the_bench_package():
    # The harness and the cases live in toolkit/bench/; the case modules named in CASES are there.
    assert all(module.startswith("toolkit.bench.") for module, _ in CASES)
