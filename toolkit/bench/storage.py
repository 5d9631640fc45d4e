"""Benchmark cases of the LAS/LAZ layer: read / write throughput and one streamed stage pass's peak memory."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from .harness import Measurement, timed


def bench_laz_io(scale: float = 1.0) -> Measurement:
    """LAZ write and read throughput (lazrs), against uncompressed LAS in the same run."""
    from ..io.las import LasSource, write_points
    from ..records import PointCloud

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
            c0 = time.process_time()
            tw, _ = timed(write_points, path, pc, overwrite=True)
            c1 = time.process_time()
            tr, _ = timed(lambda: sum(len(c) for c in LasSource(path).chunks()))
            c2 = time.process_time()
            res[suffix] = (n / tw, n / tr, path.stat().st_size, n / (c1 - c0), n / (c2 - c1))
    # CPU-time rates are per core whatever the machine's load (and count lazrs' own threads, if any).
    return Measurement("laz_read", "points/s", res["laz"][1], res["las"][1], "LAS read (uncompressed)",
                       extra={"laz_write_points_per_s": res["laz"][0], "las_write_points_per_s": res["las"][0],
                              "laz_read_cpu_points_per_s": res["laz"][4], "laz_write_cpu_points_per_s": res["laz"][3],
                              "las_read_cpu_points_per_s": res["las"][4], "las_write_cpu_points_per_s": res["las"][3],
                              "laz_bytes_per_point": res["laz"][2] / n, "las_bytes_per_point": res["las"][2] / n,
                              "points": n})


_STREAM_WRITE = """
import sys, numpy as np, pathlib
from toolkit.io.las import LasWriter
from toolkit.records import PointCloud
path, n = pathlib.Path(sys.argv[1]), int(sys.argv[2])
rng = np.random.default_rng(1)
with LasWriter(path, overwrite=True, offset=[5e5, 5.8e6, 0]) as w:
    for i in range(0, n, 1_000_000):
        m = min(1_000_000, n - i)
        w.write(PointCloud.from_fields(x=rng.uniform(5e5, 5e5 + 1000, m), y=rng.uniform(5.8e6, 5.8e6 + 30, m),
                z=rng.uniform(0, 30, m), gps_time=np.arange(i, i + m, dtype=float),
                intensity=rng.integers(0, 4000, m).astype(np.uint16)))
"""

# A stage pass: stream the strip in chunks, add per-point fields, write it again. The peak is
# VmHWM of the process itself: ru_maxrss would start at the parent's peak (Linux carries it
# across exec), which is lt-bench's own.
_STREAM_PASS = """
import sys, numpy as np
from toolkit.io.las import LasSource, LasWriter
def hwm_kb():
    with open("/proc/self/status") as f:
        return int(next(line for line in f if line.startswith("VmHWM")).split()[1])
src = LasSource(sys.argv[1])
base = hwm_kb()
total = 0
with LasWriter(sys.argv[2], overwrite=True) as w:
    for c in src.chunks(int(sys.argv[3])):
        hist = np.zeros((len(c), 20), np.uint16)
        hist[np.arange(len(c)), c["intensity"] % 20] = 1
        w.write(c.with_histogram(hist).with_fields(label=(c["intensity"] % 19).astype(np.uint8)))
        total += len(c)
print(total, hwm_kb(), base)
"""


def _stream_peak(n: int, tmp: Path, chunk: int) -> dict:
    import subprocess
    import sys

    src, dst = tmp / f"in{n}.laz", tmp / f"out{n}.laz"
    subprocess.run([sys.executable, "-c", _STREAM_WRITE, str(src), str(n)], check=True)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _STREAM_PASS, str(src), str(dst), str(chunk)], capture_output=True,
                         text=True, check=True).stdout.split()
    seconds = time.perf_counter() - t0
    src.unlink()
    dst.unlink()
    total, peak, base = int(out[0]), float(out[1]) / 1024, float(out[2]) / 1024
    return {"points": total, "peak_mb": peak, "rss_after_imports_mb": base, "growth_mb": peak - base,
            "seconds": seconds}


def bench_streamed_strip_memory(scale: float = 1.0) -> Measurement:
    """Peak RSS of one stage pass over a LAZ strip (read in chunks, add hist_* and label, write),
    at two strip sizes of several chunks each; the peak is extrapolated linearly to 1e8 points.

    Chunks of 1 M points (the stages' default) at ``scale >= 1``; smaller scales shrink the chunk
    with the strip (n / 10) so both sizes still span several chunks.

    Writing the input and the pass run in separate processes so the pass's peak is its own.
    Baseline: the whole strip as an in-memory PointCloud with the same fields (62 bytes a point).
    """
    n = max(200_000, int(10_000_000 * scale))
    chunk = min(1_000_000, n // 10)
    with tempfile.TemporaryDirectory() as tmp:
        small = _stream_peak(n // 5, Path(tmp), chunk)
        large = _stream_peak(n, Path(tmp), chunk)
    slope = max(0.0, (large["peak_mb"] - small["peak_mb"]) / (large["points"] - small["points"]))
    projected = large["peak_mb"] + slope * (1e8 - large["points"])
    in_memory = large["points"] * 62 / 1e6
    return Measurement("streamed_strip_peak_rss", "MB", large["peak_mb"], in_memory,
                       "the whole strip as one PointCloud", goal="a 1e8-point strip streams in <= 4 GB RSS",
                       extra={"small": small, "large": large, "chunk_points": chunk,
                              "mb_per_million_points": slope * 1e6,
                              "projected_peak_mb_1e8_points": projected,
                              "pass_points_per_s": large["points"] / large["seconds"]})


# The chain the storage case runs: lt-pipeline's stages from the transfer to the export on the
# simulator's tiny preset (2 campaigns), the renders and the report left out (no point passes).
CHAIN_CONFIG = """
out_dir = "{out}"
seed = 3
intermediate = "{fmt}"
[execution]
scheduler = "sync"
workers = 1
[simulate]
enabled = true
preset = "{preset}"
campaigns = 2
[cluster]
k = 8
[clean]
table = false
n_iter = 2
max_points = 20000
[render]
enabled = false
[report]
enabled = false
"""

#: The stages between import and export, both included, whose CPU the chain's figure counts.
CHAIN_STAGES = ("transfer", "align", "occupancy", "cluster", "evaluate", "clean", "evaluate_clean", "export")


def _run_chain(root: Path, fmt: str, preset: str) -> dict:
    """One lt-pipeline run (a child process, one thread) with intermediate strips in ``fmt``."""
    import json
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    config = root / f"{fmt}.toml"
    config.write_text(CHAIN_CONFIG.format(out=f"out_{fmt}", fmt=fmt, preset=preset))
    env = dict(os.environ, SOURCE_DATE_EPOCH="1700000000", NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1",
               PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-m", "tools.pipeline", str(config), "-q"], cwd=repo, env=env,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"lt-pipeline ({fmt}) failed: {done.stderr.strip()[-300:]}")
    out = root / f"out_{fmt}"
    stages = {s["stage"]: s for s in json.loads((out / "provenance.json").read_text())["stages"]}
    points = json.loads(next(out.glob("*_transfer/transfer.json")).read_text())["total"]["points"]
    by_stage, suffixes = {}, set()
    for p in sorted(out.rglob("*")):
        rel = p.relative_to(out)
        if p.is_file() and p.suffix.lower() in (".las", ".laz") and not rel.parts[0].endswith(("_simulate", "_export")):
            stage = rel.parts[0].split("_", 1)[1]
            by_stage[stage] = by_stage.get(stage, 0) + p.stat().st_size
            suffixes.add(f"{stage}{p.suffix.lower()}")
    export = next(out.glob("*_export"))
    from ..pipeline.runner import hash_tree
    return {"points": points, "cpu_seconds": {s: stages[s]["cpu_seconds"] for s in CHAIN_STAGES if s in stages},
            "chain_cpu_seconds": sum(stages[s]["cpu_seconds"] for s in CHAIN_STAGES if s in stages),
            "intermediate_bytes": by_stage, "intermediate_bytes_total": sum(by_stage.values()),
            "intermediate_files": sorted(suffixes),
            "export_bytes": sum(p.stat().st_size for p in export.rglob("*") if p.is_file() and p.name != ".stage.json"),
            "export_hash": hash_tree(export)}


def bench_storage_passes(scale: float = 1.0) -> Measurement:
    """The whole chain (lt-pipeline, transfer .. export, simulator tiny preset; ``scale >= 1``: demo)
    with its intermediate strips as uncompressed LAS (``intermediate = "las"``, ours) against LAZ
    (the format before, baseline), in the same run: points per CPU-second of the chain's stages
    (their CPU time as provenance.json records it, one thread), bytes of the intermediate strips
    on disk per point, and whether the export (LAZ tiles, .npy) is byte-identical."""
    preset = "demo" if scale >= 1 else "tiny"
    with tempfile.TemporaryDirectory() as tmp:
        # LAS first: a run that compiles numba kernels into a cold cache is the slower one, so
        # the order can only understate the gain.
        runs = {fmt: _run_chain(Path(tmp), fmt, preset) for fmt in ("las", "laz")}
    las, laz = runs["las"], runs["laz"]
    n = las["points"]
    return Measurement(
        "storage_passes", "points/CPU-s", n / las["chain_cpu_seconds"], n / laz["chain_cpu_seconds"],
        "the same chain with LAZ intermediates",
        extra={"preset": preset, "points": n, "order": ["las", "laz"], "export_identical": las["export_hash"] == laz["export_hash"],
               "cpu_s_per_m_points": {k: 1e6 * v["chain_cpu_seconds"] / n for k, v in runs.items()},
               "bytes_per_point": {k: v["intermediate_bytes_total"] / n for k, v in runs.items()},
               "bytes_ratio_las_over_laz": las["intermediate_bytes_total"] / max(laz["intermediate_bytes_total"], 1),
               "stage_cpu_seconds": {k: v["cpu_seconds"] for k, v in runs.items()},
               "intermediate_bytes": {k: v["intermediate_bytes"] for k, v in runs.items()},
               "intermediate_files": {k: v["intermediate_files"] for k, v in runs.items()},
               "export_bytes": {k: v["export_bytes"] for k, v in runs.items()},
               # per point, the align stage as the pipeline runs it (voxel sampling, ICP per tile)
               "align_cpu_s_per_point": las["cpu_seconds"].get("align", 0.0) / n})
