"""Benchmark case of the Dask execution: one embedded worker against two on a real transfer job."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from .harness import Measurement, timed


def _same_strips(a: Path, b: Path) -> bool:
    """Whether two stage outputs hold the same strips with the same fields, bit for bit."""
    from ..io.las import LasSource
    from ..io.strips import find_strips

    sa, sb = find_strips(a), find_strips(b)
    if [r for r, _ in sa] != [r for r, _ in sb]:
        return False
    for (_, pa), (_, pb) in zip(sa, sb):
        ca, cb = LasSource(pa).read(), LasSource(pb).read()
        if ca.field_names != cb.field_names:
            return False
        if any(np.ascontiguousarray(ca[f]).tobytes() != np.ascontiguousarray(cb[f]).tobytes() for f in ca.field_names):
            return False
    return True


def _transfer_job(dataset: Path, out: Path, executor, strips: int | None = None) -> dict:
    """lt-transfer's execution (run_strips: one task per strip, or time blocks of a strip when
    there are few strips for the workers) of ``dataset`` (its first ``strips``) into ``out``."""
    from ..dataset import open_dataset
    from ..transfer.core import TransferOptions
    from ..transfer.strip import run_strips, strip_tasks

    tasks = strip_tasks(open_dataset(dataset), out, TransferOptions(chunk_size=50_000), True)[:strips]
    results = run_strips(executor, tasks)
    return {"strips": len(results), "points": sum(r["points"] for r in results),
            "votes": sum(r["votes"] for r in results), "blocks": sum(r.get("blocks", 1) for r in results)}


def simulated_dataset(root: Path, preset: str = "tiny", campaigns: int | None = None, seed: int = 5) -> Path:
    """A simulator dataset for the benchmark jobs (exact truth, deterministic)."""
    from ..simulate import get_preset, parse_noise, simulate_dataset

    simulate_dataset(get_preset(preset, campaigns, parse_noise("all")), seed, root, overwrite=True, workers=1)
    return root


def bench_dask_workers(scale: float = 1.0) -> Measurement:
    """A real stage job — lt-transfer of a simulated dataset, one task per strip — on a LocalCluster
    of 1 and of 2 worker processes (identical strips required); also one strip alone, which two
    workers run as time blocks."""
    from ..parallel import Executor

    campaigns = max(2, int(round(4 * scale)))
    with tempfile.TemporaryDirectory() as tmp:
        root = simulated_dataset(Path(tmp) / "sim", "tiny", campaigns)
        seconds, stats, one_s, one = {}, {}, {}, {}
        for workers in (1, 2):
            with Executor("local", workers=workers) as ex:
                ex.map(_warm_worker, range(workers))          # imports and compiled kernels outside the timing
                out = Path(tmp) / f"w{workers}"
                seconds[workers], stats[workers] = timed(_transfer_job, root, out, ex)
                one_s[workers], one[workers] = timed(_transfer_job, root, Path(tmp) / f"one{workers}", ex, 1)
        identical = _same_strips(Path(tmp) / "w1", Path(tmp) / "w2") and stats[1] == stats[2]
        one_identical = _same_strips(Path(tmp) / "one1", Path(tmp) / "one2")
    pts = stats[1]["points"]
    return Measurement("dask_2_workers", "points/s", pts / seconds[2], pts / seconds[1],
                       "the same job on 1 Dask worker", goal="identical strips for 1 and 2 workers",
                       extra={"job": f"lt-transfer of the simulator's tiny preset, {campaigns} campaigns",
                              "strips": stats[1]["strips"], "points": pts, "votes": stats[1]["votes"],
                              "views_per_point": stats[1]["votes"] / max(pts, 1),
                              "seconds_1_worker": seconds[1], "seconds_2_workers": seconds[2],
                              "identical_results": identical and one_identical,
                              "single_strip": {"points": one[1]["points"], "blocks_2_workers": one[2]["blocks"],
                                               "seconds_1_worker": one_s[1], "seconds_2_workers": one_s[2],
                                               "speedup": one_s[1] / one_s[2], "identical_results": one_identical}})


def _warm_worker(_: int) -> bool:
    from ..transfer import strip  # noqa: F401  (imports numba kernels from their cache)
    return True
