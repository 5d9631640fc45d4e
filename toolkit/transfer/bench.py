"""Benchmark cases of the label transfer (run by ``lt-bench``; ratios within one run, not timed tests).

* :func:`bench_projection_histogram` — projection (lens distortion) + in-image test + vote, one
  core, against the same steps in plain numpy (``project_numpy`` + ``np.add.at``). Goal: >= 20 M
  point-views/s per core.
* :func:`bench_transfer_vs_naive` — the whole transfer (time window, block culling, per-view
  grids, pyramid tracer) against projecting every point into every image with the same tracer
  over one grid of the whole strip. Goal: >= 10x.
* :func:`bench_tracer_vs_open3d` — our pyramid DDA against Open3D's RaycastingScene over the
  exposed faces of the same grid, same queries (their agreement too). Goal: >= 2x.
* :func:`bench_zbuffer_vs_raytrace` — speed and accuracy of the z-buffer against ray tracing.
* :func:`bench_transfer_memory` — peak RSS of one strip's transfer for a strip and one twice as
  long (memory bounded by the time window, not the strip).

All run on the analytic street of :mod:`toolkit.transfer.synthetic` (exact labels).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time

import numpy as np

from ..bench import Measurement, timed
from ..geometry import Camera, Pose
from ..histogram import add_votes, majority_label
from ..labels import NUM_BINS
from .core import TransferOptions, View, add_pixel_votes, add_projected_votes, transfer_labels
from .occlusion import Open3DTracer, occluded_pyramid
from .synthetic import camera_rig, render_labels, scan, street_scene, van_trajectory
from .voxels import VoxelGrid


def _street(length: float, points_per_line: int = 600, trigger: float = 4.0, seed: int = 0, scan_range: float = 60.0):
    """Points (time order), their times and truth, and the views of a drive along the street."""
    scene = street_scene(seed, length)
    traj = van_trajectory(length)
    t0, t1 = traj.start + 0.5, traj.end - 0.5
    parts = [scan(scene, traj, t0, t1, 50.0, points_per_line, max_range=scan_range, tilt_deg=tilt)
             for tilt in (30.0, -30.0)]
    xyz, t, gt = (np.concatenate(a) for a in zip(*parts))
    order = np.argsort(t, kind="stable")
    xyz, t, gt = xyz[order], t[order], gt[order]
    views = []
    cams = camera_rig()
    from ..labels import CITYSCAPES
    for k in range(int((t1 - t0) * 8.0 / trigger) + 1):
        te = t0 + k * trigger / 8.0
        for cam in cams.values():
            pose = cam.pose_at(traj, te)
            views.append(View(cam, pose, CITYSCAPES.bins_from_train_ids(render_labels(scene, cam, pose)), time=te))
    return xyz, t, gt, views


def bench_projection_histogram(scale: float = 1.0) -> Measurement:
    """Project + in-image/depth test + vote into a preallocated histogram, one core."""
    n = max(100_000, int(2_000_000 * scale))
    rng = np.random.default_rng(0)
    cam = Camera("b", 1024, 768, 800.0, 800.0, 511.5, 383.5, (-0.1, 0.02, 0.0005, -0.0003, 0.0))
    pts = np.column_stack([rng.uniform(-12, 12, n), rng.uniform(-9, 9, n), rng.uniform(2, 40, n)])
    labels = rng.integers(0, NUM_BINS, (768, 1024)).astype(np.uint8)
    pose = Pose.identity()
    h1 = np.zeros((n, NUM_BINS), np.uint16)
    h2 = np.zeros((n, NUM_BINS), np.uint16)

    def ours(hist):
        add_projected_votes(hist, cam.project(pts, pose), labels, 0.5)

    def numpy_baseline(hist):
        p = cam.project_numpy(pts, pose)
        idx = np.flatnonzero(p.valid & (p.depth >= 0.5))
        r, c = np.floor(p.v[idx] + 0.5).astype(np.intp), np.floor(p.u[idx] + 0.5).astype(np.intp)
        add_votes(hist, idx, labels[r, c])

    ours(h1)                                 # compile and touch the pages outside the timing
    h1[:] = 0
    h2[:] = 1
    h2[:] = 0
    # Per core = per second of this process's CPU time (single-threaded kernels), which a busy
    # shared machine does not distort the way wall time is; wall-time rates are in extra.
    c0 = time.process_time()
    t_ours, _ = timed(ours, h1)
    c1 = time.process_time()
    t_base, _ = timed(numpy_baseline, h2)
    c2 = time.process_time()
    return Measurement("projection_histogram", "point-views/s", n / (c1 - c0), n / (c2 - c1),
                       "numpy projection + np.add.at votes", goal=">= 20 M point-views/s per core",
                       extra={"points": n, "identical_histograms": bool((h1 == h2).all()),
                              "wall_rate_ours": n / t_ours, "wall_rate_numpy": n / t_base})


def _naive(xyz, views, opts: TransferOptions):
    """Every point into every image; occlusion by the same tracer over one grid of the whole strip."""
    hist = np.zeros((len(xyz), NUM_BINS), np.uint16)
    grid = VoxelGrid.from_points(xyz, opts.voxel_size, levels=opts.levels) if opts.occlusion == "raytrace" else None
    for v in views:
        p = v.camera.project(xyz, v.pose)
        idx = np.flatnonzero(p.valid & (p.depth >= opts.min_depth))
        if grid is not None:
            blocked = occluded_pyramid(grid, xyz[idx], v.pose.t, opts.margin_m, opts.margin_rel, opts.far_level,
                                       opts.near)
            idx = idx[~blocked]
        add_pixel_votes(hist, idx, p.u, p.v, v.labels)
    return hist


def bench_transfer_vs_naive(scale: float = 1.0) -> Measurement:
    """Whole transfer vs every point into every image, raytrace (and, in extra, without occlusion).

    The scanner reaches 150 m (mobile-mapping scanners reach 100-400 m), the transfer's votes stop
    at its ``max_range`` (80 m); the naive baseline has no such cut.
    """
    length = max(60.0, 400.0 * scale)
    xyz, t, gt, views = _street(length, scan_range=150.0)
    m = len(views)
    out = {"points": len(xyz), "images": m}
    for mode in ("none", "raytrace"):
        opts = TransferOptions(occlusion=mode)
        transfer_labels(xyz[:1000], views[:1], times=t[:1000], options=opts)      # compile
        t_ours, (h_ours, st) = timed(transfer_labels, xyz, views, times=t, options=opts, return_stats=True)
        t_naive, h_naive = timed(_naive, xyz, views, opts)
        seen_o, seen_n = h_ours.sum(1) > 0, h_naive.sum(1) > 0
        out[mode] = {"seconds_ours": t_ours, "seconds_naive": t_naive, "ratio": t_naive / t_ours,
                     "votes": st.votes, "window_points_per_view": st.window / m,
                     "projected_per_view": st.candidates / m,
                     "accuracy_seen_ours": float((majority_label(h_ours)[seen_o] == gt[seen_o]).mean()),
                     "accuracy_seen_naive": float((majority_label(h_naive)[seen_n] == gt[seen_n]).mean()),
                     "seen_share_ours": float(seen_o.mean()), "seen_share_naive": float(seen_n.mean())}
    r = out["raytrace"]
    return Measurement("transfer_end_to_end", "point-views/s", r["votes"] / r["seconds_ours"],
                       r["votes"] / r["seconds_naive"],
                       "every point into every image (same tracer, one grid of the strip)", goal=">= 10x", extra=out)


def bench_tracer_vs_open3d(scale: float = 1.0) -> Measurement:
    xyz, t, gt, views = _street(max(60.0, 120.0 * scale), points_per_line=900)
    opts = TransferOptions()
    v = views[len(views) // 2]
    near = np.abs(t - v.time) <= opts.time_window
    pts = xyz[near]
    p = v.camera.project(pts, v.pose)
    q = pts[p.valid & (p.depth >= opts.min_depth) & (p.depth <= opts.max_range)]
    reps = max(1, int(400_000 / max(len(q), 1)))
    q = np.tile(q, (reps, 1))
    t_grid, grid = timed(VoxelGrid.from_points, pts, opts.voxel_size, None, opts.levels)
    occluded_pyramid(grid, q[:100], v.pose.t, opts.margin_m, opts.margin_rel, opts.far_level, opts.near)
    args = (opts.margin_m, opts.margin_rel)
    t_ours, a = timed(occluded_pyramid, grid, q, v.pose.t, *args, opts.far_level, opts.near)
    t_build, tracer = timed(Open3DTracer, grid, v.pose.t, opts.far_level)
    t_o3d, b = timed(tracer.occluded, q, v.pose.t, *args, opts.near)
    return Measurement("tracer_pyramid_vs_open3d", "rays/s", len(q) / t_ours, len(q) / t_o3d,
                       "Open3D RaycastingScene over exposed voxel faces (queries only)", goal=">= 2x",
                       extra={"rays": len(q), "agreement": float((a == b).mean()), "occluded_share": float(a.mean()),
                              "grid_points": len(pts), "grid_build_s": t_grid, "open3d_build_s": t_build,
                              "ratio_including_builds": (t_o3d + t_build) / (t_ours + t_grid),
                              "triangles": tracer.n_triangles + tracer.n_far_triangles})


def bench_zbuffer_vs_raytrace(scale: float = 1.0) -> Measurement:
    xyz, t, gt, views = _street(max(60.0, 160.0 * scale))
    res = {}
    for mode in ("raytrace", "zbuffer", "none"):
        opts = TransferOptions(occlusion=mode)
        transfer_labels(xyz[:1000], views[:1], times=t[:1000], options=opts)
        sec, (h, st) = timed(transfer_labels, xyz, views, times=t, options=opts, return_stats=True)
        seen = h.sum(1) > 0
        res[mode] = {"seconds": sec, "in_image_per_s": st.in_image / sec, "seen_share": float(seen.mean()),
                     "accuracy_seen": float((majority_label(h)[seen] == gt[seen]).mean())}
    return Measurement("zbuffer_vs_raytrace", "point-views/s", res["zbuffer"]["in_image_per_s"],
                       res["raytrace"]["in_image_per_s"], "raytrace (pyramid)", extra=res)


_WRITE_SCRIPT = """
import sys
from toolkit.transfer.synthetic import write_dataset
write_dataset(sys.argv[1], length=float(sys.argv[2]), points_per_line=600)
"""

# Peak RSS from /proc (VmHWM starts afresh at exec; getrusage's ru_maxrss is inherited from the
# parent across fork + exec on Linux and would report the benchmark process's own peak).
_MEMORY_SCRIPT = """
import resource, sys
def peak_kb():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    except OSError:
        pass
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
from toolkit.transfer.strip import StripTask, transfer_strip
from toolkit.transfer.core import TransferOptions
import toolkit.transfer.occlusion, toolkit.io.las
base = peak_kb()
s = transfer_strip(StripTask(sys.argv[1] + "/dataset.toml", 0, 0, sys.argv[1] + "/out.laz",
                             TransferOptions(time_window=1.5, chunk_size=50_000)))
print(peak_kb(), base, s["points"], s["window_peak_points"])
"""


def bench_transfer_memory(scale: float = 1.0) -> Measurement:
    """Peak RSS growth of a strip's transfer, for a strip and one twice as long (fresh processes)."""
    length = max(40.0, 150.0 * scale)
    out = {}
    for name, ln in (("short", length), ("long", 2 * length)):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-c", _WRITE_SCRIPT, tmp, str(ln)], check=True, capture_output=True)
            r = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, tmp], capture_output=True, text=True,
                               check=True).stdout.split()
        peak, base, points, window = float(r[0]) / 1024, float(r[1]) / 1024, int(r[2]), int(r[3])
        out[name] = {"points": points, "window_peak_points": window, "growth_mb": peak - base, "peak_mb": peak}
    return Measurement("transfer_peak_rss", "MB", out["long"]["growth_mb"], out["short"]["growth_mb"],
                       "the same transfer on a strip half as long", goal="ratio ~1 (bounded by the window)",
                       extra=out)


def error_breakdown(points_gt: np.ndarray, label: np.ndarray, seen: np.ndarray, top: int = 8) -> list:
    """The most frequent (truth, transferred) confusions among seen points, as (names, count, share)."""
    from ..labels import CITYSCAPES

    ok = seen & (points_gt != 255)
    err = ok & (points_gt != label)
    pairs, counts = np.unique(np.stack([points_gt[err], label[err]], 1), axis=0, return_counts=True)
    order = np.argsort(-counts)[:top]
    name = lambda i: CITYSCAPES.names[i] if i < 19 else "void"   # noqa: E731
    return [(name(int(a)), name(int(b)), int(c), float(c / max(ok.sum(), 1))) for (a, b), c in
            zip(pairs[order], counts[order])]


def _main() -> None:  # pragma: no cover - manual use: python -m toolkit.transfer.bench
    import json
    for case in (bench_projection_histogram, bench_tracer_vs_open3d, bench_transfer_vs_naive, bench_zbuffer_vs_raytrace,
                 bench_transfer_memory):
        t0 = time.perf_counter()
        m = case(float(sys.argv[1]) if len(sys.argv) > 1 else 1.0)
        print(json.dumps({"case": m.name, "ours": m.ours, "baseline": m.baseline, "ratio": m.ratio, "unit": m.unit,
                          "extra": m.extra, "wall_s": time.perf_counter() - t0}, default=float), flush=True)


if __name__ == "__main__":  # pragma: no cover
    _main()
