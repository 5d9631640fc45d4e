"""Benchmark case of the occupancy counting kernel (``toolkit.occupancy.kernel``) against ``np.unique``."""

from __future__ import annotations

import time
import tracemalloc
from dataclasses import asdict, dataclass

import numpy as np

from ..occupancy.kernel import count_distinct_campaigns, count_distinct_reference, synthetic_scan_keys
from .harness import Measurement


@dataclass(frozen=True)
class CountingBenchmark:
    """Counting throughput on one core, against np.unique in the same run (points per second)."""

    points: int
    campaigns: int
    voxels: int
    kernel_points_per_s: float                # scan-ordered keys (as strips deliver them)
    np_unique_keys_points_per_s: float        # np.unique(keys) alone: the least a unique-based count needs
    np_unique_count_points_per_s: float       # the full per-point answer through np.unique
    np_sort_keys_points_per_s: float          # np.sort(keys) alone: how fast this core sorts right now
    speedup_vs_np_unique_keys: float
    peak_bytes_per_tile: int                  # kernel call, measured with tracemalloc
    peak_bytes_per_point: float
    results_identical: bool
    kernel_shuffled_points_per_s: float = 0.0  # the same keys in random order (no locality)
    method: str = "dense"

    def as_dict(self) -> dict:
        return asdict(self)


def _best_time(func, repeats: int) -> float:
    # CPU time of this (single-threaded) process: points/s per core even on a shared, busy machine.
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        func()
        best = min(best, time.process_time() - t0)
    return best


def benchmark_counting(n_points: int = 10_000_000, n_campaigns: int = 14, repeats: int = 3,
                       seed: int = 0) -> CountingBenchmark:
    """Time :func:`count_distinct_campaigns` against ``np.unique`` on one synthetic tile.

    Single-threaded (numba kernel, numpy sort) and timed in process CPU time, so points/s is per
    core. Best of ``repeats``. The kernel is timed on the keys in scan order and shuffled.
    """
    keys, camps = synthetic_scan_keys(n_points, n_campaigns, seed=seed)
    count_distinct_campaigns(keys[:1000], camps[:1000], n_campaigns)  # compile outside the timing
    t_kernel = _best_time(lambda: count_distinct_campaigns(keys, camps, n_campaigns), repeats)
    perm = np.random.default_rng(seed + 1).permutation(len(keys))
    keys_shuffled, camps_shuffled = keys[perm], camps[perm]
    del perm
    t_shuffled = _best_time(lambda: count_distinct_campaigns(keys_shuffled, camps_shuffled, n_campaigns), repeats)
    same = bool(np.array_equal(count_distinct_campaigns(keys_shuffled, camps_shuffled, n_campaigns),
                               count_distinct_reference(keys_shuffled, camps_shuffled, n_campaigns)))
    del keys_shuffled, camps_shuffled
    t_unique = _best_time(lambda: np.unique(keys), repeats)
    t_sort = _best_time(lambda: np.sort(keys), repeats)
    t_ref = _best_time(lambda: count_distinct_reference(keys, camps, n_campaigns), 1)
    ours, stats = count_distinct_campaigns(keys, camps, n_campaigns, return_stats=True)
    same = same and bool(np.array_equal(ours, count_distinct_reference(keys, camps, n_campaigns)))
    # tracemalloc sees numpy's allocations; the kernel's table is allocated inside numba, so add
    # its size (from the stats) to what tracemalloc saw around the call.
    tracemalloc.start()
    tracemalloc.reset_peak()
    count_distinct_campaigns(keys, camps, n_campaigns)
    _, traced = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    peak = keys.nbytes + camps.nbytes + traced + stats.peak_bytes - keys.nbytes - camps.nbytes - len(keys) * 2
    n = len(keys)
    return CountingBenchmark(n, n_campaigns, stats.voxels, n / t_kernel, n / t_unique, n / t_ref, n / t_sort,
                             t_unique / t_kernel, int(peak), peak / n, same, n / t_shuffled, stats.method)


def bench_counting(scale: float = 1.0) -> Measurement:
    """lt-bench case ``occupancy_counting``: kernel vs np.unique on packed voxel keys, points/s per core."""
    b = benchmark_counting(n_points=max(100_000, int(10_000_000 * scale)), n_campaigns=14, repeats=1)
    return Measurement("occupancy_counting", "points/s", b.kernel_points_per_s, b.np_unique_keys_points_per_s,
                       "np.unique on the packed voxel keys", "≥ 40 M points/s per core",
                       extra={"kernel_shuffled_points_per_s": b.kernel_shuffled_points_per_s,
                              "method": b.method, "timing": "process CPU time (per core)",
                              "np_unique_full_count_points_per_s": b.np_unique_count_points_per_s,
                              "np_sort_keys_points_per_s": b.np_sort_keys_points_per_s,
                              "voxels": b.voxels, "campaigns": b.campaigns,
                              "peak_bytes_per_tile": b.peak_bytes_per_tile,
                              "peak_bytes_per_point": b.peak_bytes_per_point,
                              "identical_results": b.results_identical})
