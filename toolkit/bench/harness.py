"""The harness behind ``lt-bench``: each stage's throughput next to a baseline in the same run.

The machines are shared and noisy, so every figure is a ratio against a baseline measured in the
same process a moment before or after, and each case is repeated (medians reported). A case is a
function ``case(scale) -> Measurement`` in one module per case family (``toolkit.bench.transfer``,
``.segment``, ``.geometry``, ``.occupancy``, ``.cleaning``, ``.features``, ``.storage``,
``.workers``) and :data:`CASES` lists them in pipeline order. Cases whose module is missing
report why. This package sits on top of the toolkit: it imports the stages, no stage imports it.
"""

from __future__ import annotations

import gc
import importlib
import resource
import statistics
import time
from dataclasses import dataclass, field

from ..progress import progress


@dataclass
class Measurement:
    """One benchmark case: our rate, the baseline's rate (same units), and context."""

    name: str
    unit: str
    ours: float
    baseline: float | None = None
    baseline_name: str = ""
    goal: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        return self.ours / self.baseline if self.baseline else None


def timed(func, *args, **kwargs) -> tuple[float, object]:
    gc.collect()
    t0 = time.perf_counter()
    out = func(*args, **kwargs)
    return time.perf_counter() - t0, out


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# -- goals, cases, the run, the campaign projection ----------------------------------------------

# case name -> (quantity, comparison, value): what the issue asks of each figure.
GOALS = {
    "projection_histogram": ("ours", ">=", 20e6),
    "segmentation_espnetv2": ("ours", ">=", 3.0),
    "tracer_pyramid_vs_open3d": ("ratio", ">=", 2.0),
    "transfer_end_to_end": ("ratio", ">=", 10.0),
    "occupancy_counting": ("ours", ">=", 40e6),
    "cleaning_inference": ("extra.slowest_points_per_s", ">=", 1e6),
    "cleaning_training": ("ratio", ">=", 4.0),
    "streamed_strip_peak_rss": ("extra.projected_peak_mb_1e8_points", "<=", 4096.0),
    "dask_2_workers": ("extra.identical_results", "==", True),
}

# (module, function) in pipeline order; each returns a Measurement.
CASES = [
    ("toolkit.bench.geometry", "bench_projection"),
    ("toolkit.bench.segment", "bench_segmentation"),
    ("toolkit.bench.segment", "bench_segmentation_espnetv2"),
    ("toolkit.bench.transfer", "bench_projection_histogram"),
    ("toolkit.bench.transfer", "bench_transfer_vs_naive"),
    ("toolkit.bench.transfer", "bench_tracer_vs_open3d"),
    ("toolkit.bench.transfer", "bench_zbuffer_vs_raytrace"),
    ("toolkit.bench.occupancy", "bench_counting"),
    ("toolkit.bench.features", "bench_geometry_features"),
    ("toolkit.bench.cleaning", "bench_inference"),
    ("toolkit.bench.cleaning", "bench_training"),
    ("toolkit.bench.align", "bench_icp_tile"),
    ("toolkit.bench.storage", "bench_laz_io"),
    ("toolkit.bench.storage", "bench_storage_passes"),
    ("toolkit.bench.workers", "bench_dask_workers"),
    ("toolkit.bench.storage", "bench_streamed_strip_memory"),
    ("toolkit.bench.transfer", "bench_transfer_memory"),
]


def case_key(func_name: str) -> str:
    return func_name.removeprefix("bench_")


def _value(result: dict, quantity: str):
    if quantity.startswith("extra."):
        return result.get("extra", {}).get(quantity[len("extra."):])
    return result.get(quantity)


def goal_met(result: dict, goal=None) -> bool | None:
    """Whether a summarised case meets its goal from :data:`GOALS` (None: no goal or no value).

    >>> goal_met({"case": "occupancy_counting", "ours": 5e7})
    True
    >>> goal_met({"case": "tracer_pyramid_vs_open3d", "ratio": 1.5})
    False
    """
    goal = goal or GOALS.get(result.get("case"))
    if goal is None:
        return None
    quantity, op, target = goal
    value = _value(result, quantity)
    if value is None:
        return None
    return {">=": value >= target, "<=": value <= target, "==": value == target}[op]


class threads_per_core:
    """Run the enclosed block with ``n`` numba and torch threads, so that rates are per core."""

    def __init__(self, n: int = 1):
        self.n = n

    def __enter__(self):
        import numba
        self._numba = numba.get_num_threads()
        numba.set_num_threads(max(1, min(self.n, numba.config.NUMBA_NUM_THREADS)))
        try:
            import torch
            self._torch = torch.get_num_threads()
            torch.set_num_threads(self.n)
        except ImportError:  # pragma: no cover - torch is an optional extra
            self._torch = None
        return self

    def __exit__(self, *exc):
        import numba
        numba.set_num_threads(self._numba)
        if self._torch is not None:
            import torch
            torch.set_num_threads(self._torch)


def summarize_runs(runs: list[Measurement]) -> dict:
    """Medians over repeats of one case (``extra`` from the run whose ``ours`` is the median).

    >>> r = summarize_runs([Measurement("c", "x/s", v, 2.0 * v) for v in (1.0, 3.0, 2.0)])
    >>> r["ours"], r["baseline"], r["ratio"], r["ours_runs"]
    (2.0, 4.0, 0.5, [1.0, 3.0, 2.0])
    """
    first = runs[0]
    ours = [float(r.ours) for r in runs]
    bases = [float(r.baseline) for r in runs if r.baseline is not None]
    ratios = [r.ratio for r in runs if r.ratio is not None]
    mid = sorted(range(len(runs)), key=lambda i: ours[i])[(len(runs) - 1) // 2]
    return {"case": first.name, "unit": first.unit, "ours": statistics.median(ours),
            "baseline": statistics.median(bases) if bases else None, "baseline_name": first.baseline_name,
            "ratio": statistics.median(ratios) if ratios else None, "goal": first.goal,
            "repeats": len(runs), "ours_runs": ours, "baseline_runs": bases, "extra": runs[mid].extra,
            "status": "ok"}


def run_cases(names=None, repeats: int = 3, scale: float = 1.0, cases=None, threads: int = 1,
              on_result=None) -> list[dict]:
    """Run the selected cases ``repeats`` times each with ``threads`` threads; one summary per case.

    A case whose module is missing or that fails is reported with its reason, not raised: one
    stage's problem leaves the rest of the table. ``on_result(results so far)`` is called after
    each case (the tool saves partial tables with it, so an interrupted run keeps what it measured).
    """
    results = []
    selected = [(m, f) for m, f in (cases or CASES)
                if not names or f in names or case_key(f) in names]
    for module_name, func_name in progress(selected, desc="bench", unit="case"):
        try:
            func = getattr(importlib.import_module(module_name), func_name)
        except (ImportError, AttributeError) as exc:
            results.append({"case": case_key(func_name), "status": f"unavailable ({exc})"})
            if on_result:
                on_result(results)
            continue
        t0 = time.perf_counter()
        try:
            with threads_per_core(threads):
                runs = [func(scale) for _ in range(repeats)]
        except Exception as exc:  # noqa: BLE001 - reported in the table
            results.append({"case": case_key(func_name), "status": f"failed ({type(exc).__name__}: {exc})"})
            if on_result:
                on_result(results)
            continue
        summary = summarize_runs(runs)
        summary["function"] = f"{module_name}:{func_name}"
        summary["seconds"] = time.perf_counter() - t0
        summary["threads"] = threads
        met = goal_met(summary)
        if met is not None:
            summary["goal_met"] = met
        results.append(summary)
        if on_result:
            on_result(results)
    return results


# Point-file passes over the whole campaign per pipeline stage, as lt-pipeline runs with its default
# ``intermediate = "las"``: (LAZ reads, LAZ writes, LAS reads, LAS writes). The evaluations and the
# training sample touch only the ground-truth subset and are left out. The campaign's raw strips
# are LAZ (one compressed read, by the transfer); the transfer writes its strips in the declared
# intermediate format like the later stages (being switched to it, issue 20 item 4: counted as
# LAS here), so align and occupancy read LAS; the export reads LAS and writes the LAZ tiles:
# one compressed read and one compressed write in all.
POINT_PASSES = {
    "transfer": (1, 0, 0, 1),   # raw LAZ strips in, strips with hist_* out
    "align": (0, 0, 1, 0),      # sample_strip: one voxel sample per strip (ICP runs on the samples)
    "occupancy": (0, 0, 2, 1),  # bucket_strip reads; write_strip replays and writes v_count / v_norm
    "cluster": (0, 0, 2, 1),    # a bounded sample per strip, then the assignment pass
    "clean": (0, 0, 1, 1),      # apply_strip
    "export": (0, 1, 1, 0),     # the training tiles
}
#: The passes while the transfer still wrote LAZ (storage_passes.md, 18 Dec: 4 + 2 LAZ, 4 + 3 LAS).
TRANSFER_LAZ_PASSES = {**POINT_PASSES, "transfer": (1, 1, 0, 0), "align": (1, 0, 0, 0), "occupancy": (2, 0, 0, 1)}
#: (LAZ reads, LAZ writes) per stage: the compressed passes of :data:`POINT_PASSES`.
LAZ_PASSES = {k: (v[0], v[1]) for k, v in POINT_PASSES.items()}
#: Every pass compressed: the chain before intermediate strips were LAS (8 reads + 5 writes).
ALL_LAZ_PASSES = {"transfer": (1, 1), "align": (1, 0), "occupancy": (2, 1), "cluster": (2, 1), "clean": (1, 1),
                  "export": (1, 1)}
#: Points in one (campaign, tile) unit of lt-align: a 50 m tile of the 1 km lt-bench street holds
#: 18.5 M / 20 = 0.93 M points of one campaign; ICP cost per tile is bounded by max_source_samples.
ICP_TILE_POINTS = 1e6


def _views_per_point(rate: dict, given: float | None) -> tuple[float, str, dict]:
    """Votes per point for the projection, where it came from, and every measured alternative."""
    measured = {}
    t = rate.get("transfer_end_to_end", {}).get("extra", {})
    if t.get("raytrace", {}).get("votes") and t.get("points"):
        measured["transfer_street"] = t["raytrace"]["votes"] / t["points"]
    sim = rate.get("dask_2_workers", {}).get("extra", {}).get("views_per_point")
    if sim:
        measured["simulator_tiny"] = sim
    if given is not None:
        return float(given), "given", measured
    if "transfer_street" in measured:
        return measured["transfer_street"], ("measured on the transfer case's street (the workload its rate is "
                                             "measured on: a forward and a rear camera, an exposure pair every 4 m, votes to "
                                             "80 m, ray tracing)"), measured
    if "simulator_tiny" in measured:
        return measured["simulator_tiny"], "measured (simulator tiny preset, votes per point)", measured
    return 4.0, "assumed (nothing measured)", measured


def _transfer_default_path(result: dict | None) -> dict:
    """Which transfer path the projection's rate is (the case's headline: ray tracing with
    per-voxel probes) and whether that is lt-transfer's default (``TransferOptions()``): a faster
    default path the case does not time would make the projection pessimistic, a slower one optimistic."""
    from ..transfer.core import TransferOptions
    d = TransferOptions()
    measured = {"occlusion": "raytrace", "trace_per_voxel": True}
    if result and isinstance(result.get("extra", {}).get("default_path"), dict):
        measured = result["extra"]["default_path"]        # a case that records its own path
    default = {k: getattr(d, k) for k in measured if hasattr(d, k)}
    return {"measured": measured, "default": default, "is_default": measured == default}


def projected_campaign_hours(results: list[dict], points: float = 1e9, images: float = 1e4,
                             views_per_point: float | None = None, cores: int = 16,
                             laz_reads: int | None = None, laz_writes: int | None = None,
                             las_reads: int | None = None, las_writes: int | None = None,
                             tile_points: float = ICP_TILE_POINTS) -> dict:
    """Projected wall time of one campaign on ``cores`` cores from the measured per-core rates.

    Core-seconds per stage a campaign runs: segmentation ``images / images_per_s`` with lt-bench's
    own ESPNetv2 case (the pipeline's model, end to end in lt-segment's path; never ESPNet's rate:
    without ``segmentation_espnetv2`` segmentation is reported missing); transfer
    ``points * views_per_point / point_views_per_s`` with the end-to-end rate (time windows,
    culling, projection, ray tracing, votes; never the projection kernel alone: without
    ``transfer_end_to_end`` the transfer is reported missing); occupancy counting ``points / rate``;
    cleaning ``points / rate`` of the pipeline's method (remove-or-flip, features included, when
    measured); ICP ``points / tile_points`` tiles at the ``icp_tile`` case's CPU seconds per tile;
    point I/O over :data:`POINT_PASSES`: LAZ ``points * (reads / read_rate + writes / write_rate)``
    and the same for the uncompressed LAS passes (CPU-time rates when measured).
    The transfer's rate must be lt-transfer's default path (``assumptions.transfer_path``; a case
    timing another path is listed under ``missing``, so no goal is claimed on it); the cleaning's is
    remove-or-flip with the pipeline's default features (neighbourhood and local shape) where the
    inference case measures it. ``views_per_point``: measured on the transfer case's street unless given. Linear in cores:
    every stage is a map over independent strips / tiles / chunks / image blocks.

    >>> r = [{"case": "segmentation_espnetv2", "status": "ok", "ours": 10.0},
    ...      {"case": "occupancy_counting", "status": "ok", "ours": 1e8}]
    >>> p = projected_campaign_hours(r, points=1e9, images=1e4, views_per_point=4, cores=10)
    >>> p["core_seconds"], round(p["hours_on_cores"] * 3600, 6), p["goal_met"]
    ({'segment': 1000.0, 'occupancy': 10.0}, 101.0, None)
    >>> p["missing"][0].split(":")[0]
    'transfer'
    """
    rate = {r["case"]: r for r in results if r.get("status") == "ok"}
    views, views_source, views_measured = _views_per_point(rate, views_per_point)
    given = {"laz_reads": laz_reads, "laz_writes": laz_writes, "las_reads": las_reads, "las_writes": las_writes}
    counts = {key: sum(v[i] for v in POINT_PASSES.values()) if given[key] is None else given[key]
              for i, key in enumerate(given)}
    reads, writes = counts["laz_reads"], counts["laz_writes"]
    parts, rates, missing = {}, {}, []

    def use(part, case, quantity, value=None, what=""):
        r = rate.get(case)
        v = value if value is not None else (r.get("ours") if r else None)
        if r and v:
            parts[part] = quantity / v
            rates[part] = f"{case}{what}: {v:.4g} {r.get('unit', '')}".strip()
        else:
            missing.append(f"{part}: case {case} not measured")

    seg = rate.get("segmentation_espnetv2", {})
    use("segment", "segmentation_espnetv2", images)
    default_path = _transfer_default_path(rate.get("transfer_end_to_end"))
    use("transfer", "transfer_end_to_end", points * views)
    use("occupancy", "occupancy_counting", points)
    ci = rate.get("cleaning_inference", {}).get("extra", {})
    rof = ci.get("remove_or_flip_pipeline") or ci.get("remove_or_flip", {})
    if rof.get("points_per_s"):
        what = (" (remove-or-flip, the pipeline's default features incl. neighbourhood and local shape)"
                if ci.get("remove_or_flip_pipeline") else " (remove-or-flip, histogram features included)")
        use("clean", "cleaning_inference", points, rof["points_per_s"], what)
    else:
        use("clean", "cleaning_inference", points)
    use("icp", "icp_tile", points / tile_points, what=f" ({points / tile_points:.4g} tiles of {tile_points:.3g} points)")
    laz = rate.get("laz_read")
    if laz and laz.get("ours"):
        e = laz.get("extra", {})
        read = e.get("laz_read_cpu_points_per_s") or laz["ours"]
        write = e.get("laz_write_cpu_points_per_s") or e.get("laz_write_points_per_s")
        if write:
            parts["laz_io"] = points * (reads / read + writes / write)
            rates["laz_io"] = f"laz_read: {read:.4g} points/s, write {write:.4g} points/s ({reads} + {writes} passes)"
        las_read = e.get("las_read_cpu_points_per_s") or laz.get("baseline")
        las_write = e.get("las_write_cpu_points_per_s") or e.get("las_write_points_per_s")
        n_las = counts["las_reads"] + counts["las_writes"]
        if n_las and las_read and las_write:
            parts["las_io"] = points * (counts["las_reads"] / las_read + counts["las_writes"] / las_write)
            rates["las_io"] = (f"laz_read (LAS): {las_read:.4g} points/s, write {las_write:.4g} points/s "
                               f"({counts['las_reads']} + {counts['las_writes']} passes)")
        elif n_las:
            missing.append("las_io: case laz_read without LAS rates")
    if "laz_io" not in parts:
        missing.append("laz_io: case laz_read not measured")
    if "transfer" in parts and not default_path["is_default"]:
        missing.append(f"transfer: the case times {default_path['measured']}, lt-transfer's default is "
                       f"{default_path['default']}")
    assumptions = {
        "points": points, "images": images, "views_per_point": views, "views_per_point_source": views_source,
        "views_per_point_measured": views_measured, "cores": cores,
        "segmentation": {k: seg.get("extra", {}).get(k) for k in ("model", "photo_size", "photo_format", "network_size",
                                                                  "weights") if seg.get("extra", {}).get(k)},
        "laz_passes": {k: {"reads": v[0], "writes": v[1]} for k, v in POINT_PASSES.items()},
        "las_passes": {k: {"reads": v[2], "writes": v[3]} for k, v in POINT_PASSES.items()},
        "laz_reads": reads, "laz_writes": writes, "las_reads": counts["las_reads"], "las_writes": counts["las_writes"],
        "laz_passes_before": {"reads": sum(r for r, _ in ALL_LAZ_PASSES.values()),
                              "writes": sum(w for _, w in ALL_LAZ_PASSES.values())},
        "icp_tile_points": tile_points,
        "transfer_path": default_path,
        "rates": "per core: CPU seconds of one single-threaded process where the case measures them",
        "scaling": "linear in cores (stages are maps over independent strips / tiles / chunks / image blocks)",
        "not_included": [
            "k-means fit and assignment (lt-cluster): a fit on at most `sample` histograms, the assignment "
            "a nearest-centre search per point; no lt-bench case measures it",
            "occupancy's key bucketing and tile files beyond its point passes (no case measures it)",
            "lt-align's voxel sampling beyond its LAZ read (no case measures it)",
            "the evaluations (ground-truth subset only)",
            "training the cleaners (a bounded sample, independent of the campaign's size)",
            "segmentation photo decoding beyond the ESPNetv2 case's KITTI-sized PNG (a 5 MP JPEG decodes "
            "and resizes ~10x more pixels)",
            "the export's tiling and .npy arrays beyond its point passes",
            "process start-up, imports, scheduling and disk latency (CPU time of the kernels only)"],
    }
    total = sum(parts.values())
    hours = total / cores / 3600.0
    dominant = max(parts, key=parts.get) if parts else None
    return {"assumptions": assumptions, "rates": rates, "core_seconds": parts, "missing": missing,
            "dominant": dominant, "core_hours": total / 3600.0, "hours_on_cores": hours,
            "goal": "< 0.25 h on 16 cores", "goal_met": (hours < 0.25) if parts and not missing else None}
