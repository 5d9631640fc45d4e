"""The benchmark behind ``lt-bench``: each stage's throughput next to a baseline in the same run.

The machines are shared and noisy, so every figure is a ratio against a baseline measured in the
same process a moment before or after, and each case is repeated (medians reported). A case is a
function ``case(scale) -> Measurement``; stage modules contribute theirs (``toolkit.*.bench``)
and :data:`CASES` lists them in pipeline order. Cases whose module is missing report why.
"""

from __future__ import annotations

import gc
import importlib
import resource
import statistics
import tempfile
import time
from dataclasses import dataclass, field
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


def _same_strips(a: Path, b: Path) -> bool:
    """Whether two stage outputs hold the same strips with the same fields, bit for bit."""
    from .io.las import LasSource
    from .io.strips import find_strips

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
    from .dataset import open_dataset
    from .transfer.core import TransferOptions
    from .transfer.strip import run_strips, strip_tasks

    tasks = strip_tasks(open_dataset(dataset), out, TransferOptions(chunk_size=50_000), True)[:strips]
    results = run_strips(executor, tasks)
    return {"strips": len(results), "points": sum(r["points"] for r in results),
            "votes": sum(r["votes"] for r in results), "blocks": sum(r.get("blocks", 1) for r in results)}


def simulated_dataset(root: Path, preset: str = "tiny", campaigns: int | None = None, seed: int = 5) -> Path:
    """A simulator dataset for the benchmark jobs (exact truth, deterministic)."""
    from .simulate import get_preset, parse_noise, simulate_dataset

    simulate_dataset(get_preset(preset, campaigns, parse_noise("all")), seed, root, overwrite=True, workers=1)
    return root


def bench_dask_workers(scale: float = 1.0) -> Measurement:
    """A real stage job — lt-transfer of a simulated dataset, one task per strip — on a LocalCluster
    of 1 and of 2 worker processes (identical strips required); also one strip alone, which two
    workers run as time blocks."""
    from .parallel import Executor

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
    from .transfer import strip  # noqa: F401  (imports numba kernels from their cache)
    return True


# -- adapters: stage modules' own benchmark functions as Measurements ----------------------------

def bench_projection(scale: float = 1.0) -> Measurement:
    """Camera projection with Brown distortion: the compiled kernel vs numpy (cv2 in extra)."""
    from .geometry.bench import projection_throughput

    r = projection_throughput(n=max(100_000, int(10_000_000 * scale)), repeats=1)
    rate = {name.split(" ")[0]: v["mpoints_per_s"] * 1e6 for name, v in r["paths"].items()}
    return Measurement("projection", "points/s", rate["numba"], rate["numpy"], "numpy (Camera.project_numpy)",
                       extra={"points": r["points"], "cv2_points_per_s": rate["cv2.projectPoints"],
                              "max_px_vs_cv2": r["max_px_vs_cv2"], "camera": r["camera"]})


# A paper-like photo: the VMX-250's cameras take 5-megapixel images (2452 x 2056 is an assumption
# of this benchmark; the cost beyond the network grows with the photo's pixels).
PHOTO_SIZE = (2452, 2056)


def bench_segmentation(scale: float = 1.0) -> Measurement:
    """What lt-segment does per image with the pipeline's model — ESPNet (decoder, p = 2, q = 8) at its
    default input scale ``train`` (the network runs at 1024 x 512) — on a paper-sized JPEG photo
    (:data:`PHOTO_SIZE`): decode, resize, network, argmax, labels back at the photo's size, label PNG.
    Images per CPU-second of one thread; baseline: the bare network forward in the same run.

    The authors' Cityscapes weights when they lie beside the checkout, else random ones (a forward
    pass costs the same whatever the weights: the benchmark runs where the checkpoints are absent).
    """
    import cv2
    import torch

    from .io.images import write_label_image
    from .segment.bench import _photo, _random_weights, default_weights
    from .segment.espnet import TRAIN_SIZE
    from .segment.models import ESPNetSegmenter, Frame

    repeats = max(1, int(round(3 * scale)))
    with tempfile.TemporaryDirectory() as tmp:
        found = default_weights("decoder")
        weights = found or _random_weights("decoder", Path(tmp))
        seg = ESPNetSegmenter(weights, "decoder", "cpu", "train")
        ok, jpeg = cv2.imencode(".jpg", _photo(PHOTO_SIZE), [cv2.IMWRITE_JPEG_QUALITY, 90])
        photo_path = Path(tmp) / "photo.jpg"
        photo_path.write_bytes(jpeg.tobytes())

        def one_image(i: int) -> None:
            img = cv2.imread(str(photo_path), cv2.IMREAD_COLOR)
            result = seg.segment([Frame(img, 2262.0, "photo")])[0]
            write_label_image(Path(tmp) / f"label_{i}.png", result.labels)

        x = torch.zeros(1, 3, TRAIN_SIZE[1], TRAIN_SIZE[0])

        def forward() -> None:
            with torch.inference_mode():
                seg.module(x)

        one_image(-1)                       # warm-up: allocations, first-call costs
        forward()
        c0 = time.process_time()
        t_e2e, _ = timed(lambda: [one_image(i) for i in range(repeats)])
        c1 = time.process_time()
        t_net, _ = timed(lambda: [forward() for _ in range(repeats)])
        c2 = time.process_time()
    return Measurement("segmentation", "images/s", repeats / (c1 - c0), repeats / (c2 - c1),
                       "ESPNet network forward alone at 1024 x 512",
                       extra={"model": "ESPNet p=2 q=8 (decoder)",
                              "weights": "authors' Cityscapes" if found else "random (same cost)",
                              "photo_size": list(PHOTO_SIZE), "photo_format": "JPEG (quality 90)",
                              "input_scale": "train", "network_size": list(TRAIN_SIZE),
                              "cpu_seconds_per_image": (c1 - c0) / repeats,
                              "wall_images_per_s": repeats / t_e2e, "wall_network_images_per_s": repeats / t_net,
                              "torch_threads": torch.get_num_threads(), "images": repeats})


def _street_cloud(n: int, seed: int = 0) -> np.ndarray:
    """A mobile-mapping-like cloud in map coordinates: road, curbs, two facades, poles, car boxes."""
    rng = np.random.default_rng(seed)
    parts = []
    k = n // 8
    length = max(20.0, n / 20_000.0)                 # about 20 k points per metre of street
    parts.append(np.c_[rng.uniform(0, length, 4 * k), rng.uniform(-8, 8, 4 * k), rng.normal(0, 0.01, 4 * k)])
    for y in (-11.5, 11.5):                          # facades
        parts.append(np.c_[rng.uniform(0, length, k), rng.normal(y, 0.01, k), rng.uniform(0, 12, k)])
    cars = rng.uniform(0, length, (max(1, int(length / 8)), 1))
    m = n - sum(len(p) for p in parts)
    c = cars[rng.integers(0, len(cars), m)][:, 0]
    parts.append(np.c_[c + rng.uniform(0, 4.5, m), rng.uniform(3.6, 5.4, m), rng.uniform(0.3, 1.5, m)])
    return np.concatenate(parts) + [690_000.0, 5_330_000.0, 512.0]


def bench_geometry_features(scale: float = 1.0) -> Measurement:
    """Local shape features (features.geometry_features) vs Open3D's covariance estimation.

    Both find every point's neighbourhood and its covariance: ours over the 3 x 3 x 3 cube of
    0.5 m voxels from per-voxel sums (then eigenvalues and the column floor), Open3D with its KD
    tree (radius 0.75 m, at most 30 neighbours, ``estimate_point_covariances``) followed by the
    same eigen-decomposition. CPU seconds, so Open3D's threads count as what they cost.
    """
    import open3d as o3d

    from .features import geometry_features

    xyz = _street_cloud(max(50_000, int(2_000_000 * scale)))
    c0 = time.process_time()
    ours = geometry_features(xyz, 0.5)
    c1 = time.process_time()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz - xyz.mean(axis=0)))
    cov = np.asarray(o3d.geometry.PointCloud.estimate_point_covariances(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=0.75, max_nn=30)))
    _, vec = np.linalg.eigh(cov)
    c2 = time.process_time()
    normal_z = np.abs(vec[:, 2, 0])
    return Measurement("geometry_features", "points/s", len(xyz) / (c1 - c0), len(xyz) / (c2 - c1),
                       "Open3D estimate_point_covariances (KD tree, r 0.75 m, 30 nn) + eigh, CPU s",
                       extra={"points": len(xyz),
                              "normal_z_median_abs_difference": float(np.median(np.abs(ours[:, 0] - normal_z)))})


# -- goals, cases, the run, the campaign projection ----------------------------------------------

# case name -> (quantity, comparison, value): what the issue asks of each figure.
GOALS = {
    "projection_histogram": ("ours", ">=", 20e6),
    "segmentation_espnetv2": ("ours", ">=", 3.0),
    "tracer_pyramid_vs_open3d": ("ratio", ">=", 2.0),
    "transfer_end_to_end": ("ratio", ">=", 10.0),
    "occupancy_counting": ("ours", ">=", 40e6),
    "cleaning_inference": ("extra.slowest_points_per_s", ">=", 1e6),
    "streamed_strip_peak_rss": ("extra.projected_peak_mb_1e8_points", "<=", 4096.0),
    "dask_2_workers": ("extra.identical_results", "==", True),
}

# (module, function) in pipeline order; each returns a Measurement.
CASES = [
    ("toolkit.bench", "bench_projection"),
    ("toolkit.bench", "bench_segmentation"),
    ("toolkit.segment.bench", "bench_segmentation_espnetv2"),
    ("toolkit.transfer.bench", "bench_projection_histogram"),
    ("toolkit.transfer.bench", "bench_transfer_vs_naive"),
    ("toolkit.transfer.bench", "bench_tracer_vs_open3d"),
    ("toolkit.transfer.bench", "bench_zbuffer_vs_raytrace"),
    ("toolkit.occupancy", "bench_counting"),
    ("toolkit.bench", "bench_geometry_features"),
    ("toolkit.cleaning.inference", "bench_inference"),
    ("toolkit.bench", "bench_laz_io"),
    ("toolkit.bench", "bench_dask_workers"),
    ("toolkit.bench", "bench_streamed_strip_memory"),
    ("toolkit.transfer.bench", "bench_transfer_memory"),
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


# LAZ passes (reads, writes) over the whole campaign per pipeline stage (lt-pipeline's chain; the
# evaluations and the training sample touch only the ground-truth subset and are left out).
LAZ_PASSES = {
    "transfer": (1, 1),     # raw strips in, strips with hist_* out
    "align": (1, 0),        # sample_strip: one voxel sample per strip (ICP runs on the samples)
    "occupancy": (2, 1),    # bucket_strip reads; write_strip replays and writes v_count / v_norm
    "cluster": (2, 1),      # a bounded sample per strip, then the assignment pass
    "clean": (1, 1),        # apply_strip
    "export": (1, 1),       # the training tiles
}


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


def projected_campaign_hours(results: list[dict], points: float = 1e9, images: float = 1e4,
                             views_per_point: float | None = None, cores: int = 16,
                             laz_reads: int | None = None, laz_writes: int | None = None) -> dict:
    """Projected wall time of one campaign on ``cores`` cores from the measured per-core rates.

    Core-seconds per stage a campaign runs: segmentation ``images / images_per_s`` (the pipeline's
    model end to end on a paper-sized photo); transfer ``points * views_per_point / point_views_per_s``
    with the end-to-end rate (time windows, culling, projection, ray tracing, votes; never the
    projection kernel alone: without ``transfer_end_to_end`` the transfer is reported missing);
    occupancy counting ``points / rate``; cleaning ``points / rate`` of the pipeline's method
    (remove-or-flip, features included, when measured); LAZ ``points * (reads / read_rate + writes /
    write_rate)`` over :data:`LAZ_PASSES` (CPU-time rates when measured). ``views_per_point``:
    measured on the transfer case's street unless given. Linear in cores: every stage is a map
    over independent strips / tiles / chunks / image blocks.

    >>> r = [{"case": "segmentation", "status": "ok", "ours": 10.0},
    ...      {"case": "occupancy_counting", "status": "ok", "ours": 1e8}]
    >>> p = projected_campaign_hours(r, points=1e9, images=1e4, views_per_point=4, cores=10)
    >>> p["core_seconds"], round(p["hours_on_cores"] * 3600, 6), p["goal_met"]
    ({'segment': 1000.0, 'occupancy': 10.0}, 101.0, None)
    >>> p["missing"][0].split(":")[0]
    'transfer'
    """
    rate = {r["case"]: r for r in results if r.get("status") == "ok"}
    views, views_source, views_measured = _views_per_point(rate, views_per_point)
    reads = sum(r for r, _ in LAZ_PASSES.values()) if laz_reads is None else laz_reads
    writes = sum(w for _, w in LAZ_PASSES.values()) if laz_writes is None else laz_writes
    parts, rates, missing = {}, {}, []

    def use(part, case, quantity, value=None, what=""):
        r = rate.get(case)
        v = value if value is not None else (r.get("ours") if r else None)
        if r and v:
            parts[part] = quantity / v
            rates[part] = f"{case}{what}: {v:.4g} {r.get('unit', '')}".strip()
        else:
            missing.append(f"{part}: case {case} not measured")

    seg = rate.get("segmentation", {})
    use("segment", "segmentation", images)
    use("transfer", "transfer_end_to_end", points * views)
    use("occupancy", "occupancy_counting", points)
    rof = rate.get("cleaning_inference", {}).get("extra", {}).get("remove_or_flip", {})
    if rof.get("points_per_s"):
        use("clean", "cleaning_inference", points, rof["points_per_s"], " (remove-or-flip, features included)")
    else:
        use("clean", "cleaning_inference", points)
    laz = rate.get("laz_read")
    if laz and laz.get("ours"):
        e = laz.get("extra", {})
        read = e.get("laz_read_cpu_points_per_s") or laz["ours"]
        write = e.get("laz_write_cpu_points_per_s") or e.get("laz_write_points_per_s")
        if write:
            parts["laz_io"] = points * (reads / read + writes / write)
            rates["laz_io"] = f"laz_read: {read:.4g} points/s, write {write:.4g} points/s"
    if "laz_io" not in parts:
        missing.append("laz_io: case laz_read not measured")
    assumptions = {
        "points": points, "images": images, "views_per_point": views, "views_per_point_source": views_source,
        "views_per_point_measured": views_measured, "cores": cores,
        "segmentation": {k: seg.get("extra", {}).get(k) for k in ("model", "photo_size", "network_size", "input_scale",
                                                                  "weights") if seg.get("extra", {}).get(k)},
        "laz_passes": {k: {"reads": r, "writes": w} for k, (r, w) in LAZ_PASSES.items()},
        "laz_reads": reads, "laz_writes": writes,
        "rates": "per core: CPU seconds of one single-threaded process where the case measures them",
        "scaling": "linear in cores (stages are maps over independent strips / tiles / chunks / image blocks)",
        "not_included": ["lt-align's ICP (on at most 50 k samples per tile)", "k-means assignment (lt-cluster)",
                         "occupancy's key bucketing beyond its LAZ passes", "the evaluations (ground-truth subset)",
                         "training the cleaners (a bounded sample)"],
    }
    total = sum(parts.values())
    hours = total / cores / 3600.0
    dominant = max(parts, key=parts.get) if parts else None
    return {"assumptions": assumptions, "rates": rates, "core_seconds": parts, "missing": missing,
            "dominant": dominant, "core_hours": total / 3600.0, "hours_on_cores": hours,
            "goal": "< 1 hour on 16 cores", "goal_met": (hours < 1.0) if parts and not missing else None}
