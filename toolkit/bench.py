"""The benchmark behind ``lt-bench``: each stage's throughput next to a baseline in the same run.

The machines are shared and noisy, so every figure is a ratio against a baseline measured in the
same process a moment before or after, and each case is repeated (medians reported). A case is a
function ``case(scale) -> Measurement``; stage modules contribute theirs (``toolkit.*.bench``)
and :data:`CASES` lists them in pipeline order. Cases whose module is missing report why.
"""

from __future__ import annotations

import gc
import importlib
import os
import resource
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .progress import progress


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


# -- cases that belong to no single stage -----------------------------------------------------

def bench_laz_io(scale: float = 1.0) -> Measurement:
    """LAZ write and read throughput (lazrs), against uncompressed LAS in the same run."""
    from .io.las import LasSource, write_points
    from .records import PointCloud

    n = int(2_000_000 * scale)
    rng = np.random.default_rng(0)
    pc = PointCloud.from_fields(x=rng.uniform(5e5, 5e5 + 200, n), y=rng.uniform(5.8e6, 5.8e6 + 50, n),
                                z=rng.uniform(30, 60, n), gps_time=np.sort(rng.uniform(0, 100, n)),
                                intensity=rng.integers(0, 4000, n).astype(np.uint16))
    pc = pc.with_fields(label=rng.integers(0, 19, n).astype(np.uint8))
    with tempfile.TemporaryDirectory() as tmp:
        res = {}
        for suffix in ("las", "laz"):
            path = Path(tmp) / f"b.{suffix}"
            tw, _ = timed(write_points, path, pc, overwrite=True)
            tr, _ = timed(lambda: sum(len(c) for c in LasSource(path).chunks()))
            res[suffix] = (n / tw, n / tr, path.stat().st_size)
    return Measurement("laz_read", "points/s", res["laz"][1], res["las"][1], "LAS read (uncompressed)",
                       extra={"laz_write_points_per_s": res["laz"][0], "las_write_points_per_s": res["las"][0],
                              "laz_bytes_per_point": res["laz"][2] / n, "las_bytes_per_point": res["las"][2] / n,
                              "points": n})


def bench_streamed_strip_memory(scale: float = 1.0) -> Measurement:
    """Peak RSS of a process that streams a strip chunk by chunk, vs the strip's in-memory size.

    Writing and reading run in separate processes so the reader's peak is its own.
    """
    import subprocess
    import sys

    n = int(10_000_000 * scale)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.laz"
        write = f"""
import numpy as np, pathlib
from toolkit.io.las import LasWriter
from toolkit.records import PointCloud
rng = np.random.default_rng(1)
with LasWriter(pathlib.Path({str(path)!r}), overwrite=True, offset=[5e5, 5.8e6, 0]) as w:
    for i in range(0, {n}, 1_000_000):
        m = min(1_000_000, {n} - i)
        w.write(PointCloud.from_fields(x=rng.uniform(5e5, 5e5 + 1000, m), y=rng.uniform(5.8e6, 5.8e6 + 30, m),
                z=rng.uniform(0, 30, m), gps_time=np.arange(i, i + m, dtype=float)))
"""
        read = f"""
import resource
from toolkit.io.las import LasSource
src = LasSource({str(path)!r})
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
total = sum(len(c) for c in src.chunks(1_000_000))
print(total, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, base)
"""
        subprocess.run([sys.executable, "-c", write], check=True)
        out = subprocess.run([sys.executable, "-c", read], capture_output=True, text=True, check=True).stdout.split()
    total, peak, base = int(out[0]), float(out[1]) / 1024, float(out[2]) / 1024
    in_memory = total * 44 / 1e6  # bytes of the core PointCloud fields per point
    return Measurement("streamed_strip_peak_rss", "MB", peak, in_memory, "the whole strip as a PointCloud",
                       goal="a 1e8-point strip streams in <= 4 GB RSS",
                       extra={"points": total, "rss_after_imports_mb": base, "growth_mb": peak - base})


def _dask_task(seed: int) -> float:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(4_000_000,))
    return float(np.sort(a)[::1000].sum())


def bench_dask_workers(scale: float = 1.0) -> Measurement:
    """The same job on 1 and 2 embedded Dask workers (identical results required)."""
    from .parallel import Executor

    items = list(range(max(2, int(16 * scale))))
    with Executor("sync") as ex:
        t1, r1 = timed(ex.map, _dask_task, items)
    with Executor("local", workers=2) as ex:
        ex.map(_dask_task, items[:2])  # warm the workers' imports
        t2, r2 = timed(ex.map, _dask_task, items)
    return Measurement("dask_2_workers", "tasks/s", len(items) / t2, len(items) / t1, "1 worker (in-process)",
                       extra={"identical_results": r1 == r2, "tasks": len(items)})


# (module, function) in pipeline order; stage modules add their own cases.
CASES = [
    ("toolkit.geometry.bench", "bench_projection"),
    ("toolkit.segment.bench", "bench_segmentation"),
    ("toolkit.transfer.bench", "bench_projection_histogram"),
    ("toolkit.transfer.bench", "bench_transfer_vs_naive"),
    ("toolkit.transfer.bench", "bench_tracer_vs_open3d"),
    ("toolkit.transfer.bench", "bench_zbuffer_vs_raytrace"),
    ("toolkit.occupancy", "bench_counting"),
    ("toolkit.cleaning.inference", "bench_inference"),
    ("toolkit.bench", "bench_laz_io"),
    ("toolkit.bench", "bench_dask_workers"),
    ("toolkit.bench", "bench_streamed_strip_memory"),
]


def run_cases(names=None, repeats: int = 3, scale: float = 1.0) -> list[dict]:
    """Run the selected cases ``repeats`` times; medians of ours/baseline/ratio per case."""
    results = []
    for module_name, func_name in progress(CASES, desc="bench", unit="case"):
        if names and func_name not in names and func_name.removeprefix("bench_") not in names:
            continue
        try:
            func = getattr(importlib.import_module(module_name), func_name)
        except (ImportError, AttributeError) as exc:
            results.append({"case": func_name, "status": f"unavailable ({exc})"})
            continue
        runs = [func(scale) for _ in range(repeats)]
        first = runs[0]
        ours = statistics.median(r.ours for r in runs)
        base = statistics.median(r.baseline for r in runs) if first.baseline else None
        ratios = [r.ratio for r in runs if r.ratio is not None]
        results.append({
            "case": first.name, "unit": first.unit, "ours": ours, "baseline": base,
            "baseline_name": first.baseline_name,
            "ratio": statistics.median(ratios) if ratios else None,
            "goal": first.goal, "repeats": repeats, "extra": first.extra, "status": "ok",
        })
    return results


def projected_campaign_hours(results: list[dict], points: float = 1e9, images: float = 1e4,
                             views_per_point: float = 4.0, cores: int = 16) -> dict:
    """Projected wall time of one campaign on ``cores`` cores from the measured per-core rates."""
    rate = {r["case"]: r for r in results if r.get("status") == "ok"}
    parts, assumptions = {}, {
        "points": points, "images": images, "views_per_point": views_per_point, "cores": cores,
        "scaling": "linear in cores (stages are independent per strip / tile / chunk)",
    }
    def per_core(case, key="ours"):
        r = rate.get(case)
        return r[key] if r else None
    seg = per_core("segmentation")
    if seg:
        parts["segment"] = images / seg
    tr = per_core("transfer_end_to_end") or per_core("projection_histogram")
    if tr:
        parts["transfer"] = points * views_per_point / tr
    occ = per_core("occupancy_counting")
    if occ:
        parts["occupancy"] = points / occ
    inf = per_core("cleaning_inference")
    if inf:
        parts["clean_inference"] = points / inf
    laz = per_core("laz_read")
    if laz:
        extra = rate["laz_read"]["extra"]
        # Each stage reads and writes the strips once (transfer, occupancy, clean).
        parts["laz_io"] = 3 * points * (1 / laz + 1 / extra["laz_write_points_per_s"])
    total_core_s = sum(parts.values())
    return {"assumptions": assumptions, "core_seconds": parts,
            "hours_on_cores": total_core_s / cores / 3600.0}
