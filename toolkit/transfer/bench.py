"""Benchmark cases of the label transfer (run by ``lt-bench``; ratios within one run, not timed tests).

* :func:`bench_projection_histogram` — projection (lens distortion) + in-image test + vote, one
  core, against the same steps in plain numpy (``project_numpy`` + ``np.add.at``). Goal: >= 20 M
  point-views/s per core.
* :func:`bench_transfer_vs_naive` — the whole transfer (time window, block culling, per-view
  grids, pyramid tracer; also with per-voxel probes) against projecting every point into every
  image with the same tracer over one grid of the whole strip, on a 200 m drive scanned at
  200 k shots/s to 150 m (``BENCH_LENGTH_M``, ``BENCH_SCAN``). Goal: >= 10x. Measured 13 Dec 2026
  (load ~10 on 2 cores): 2.2x with ray tracing (2.9x with per-voxel probes), 2.4x without
  occlusion; ~94 % of our time is tracing the in-image rays of each view's window.
* :func:`bench_tracer_vs_open3d` — our pyramid DDA against Open3D's RaycastingScene over the
  exposed faces of the same grid, same queries (their agreement too). Goal: >= 2x.
* :func:`bench_zbuffer_vs_raytrace` — speed and accuracy of the z-buffer against ray tracing.
* :func:`bench_transfer_memory` — peak RSS of one strip's transfer for a strip and one twice as
  long (memory bounded by the time window, not the strip).

All run on the analytic street of :mod:`toolkit.transfer.synthetic` (exact labels).
"""

from __future__ import annotations

import gc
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
from .synthetic import Scene, camera_rig, render_labels, scan, street_scene, van_trajectory
from .voxels import VoxelGrid


def _boxes_within(scene: Scene, lo: np.ndarray, hi: np.ndarray) -> Scene:
    """The scene with only the boxes that meet the axis-aligned box [lo, hi] (the ground stays)."""
    sel = np.all(scene.boxes_hi >= lo, axis=1) & np.all(scene.boxes_lo <= hi, axis=1)
    return Scene(scene.boxes_lo[sel], scene.boxes_hi[sel], scene.boxes_cls[sel], scene.road_half_width,
                 scene.sidewalk_half_width)


def _boxes_in_front(scene: Scene, pose: Pose) -> Scene:
    """The scene without the boxes wholly behind a camera (no pixel ray can reach them)."""
    corners = np.stack([np.where(np.array(c)[None, :] == 1, scene.boxes_hi, scene.boxes_lo)
                        for c in np.ndindex(2, 2, 2)], axis=1)                      # (m, 8, 3)
    z = ((corners - pose.t) @ pose.R)[..., 2]
    sel = (z > 0).any(axis=1)
    return Scene(scene.boxes_lo[sel], scene.boxes_hi[sel], scene.boxes_cls[sel], scene.road_half_width,
                 scene.sidewalk_half_width)


def _scan_near(scene: Scene, traj, t0: float, t1: float, line_rate: float, points_per_line: int,
               scan_range: float, tilt: float, batch_lines: int = 50):
    """:func:`scan` in batches of whole scan lines, each cast against only the boxes within the
    scanner's range of that batch's positions (exact: a farther box cannot be hit within range);
    without it a long street costs (rays x boxes)."""
    parts = []
    n_lines = int((t1 - t0) * line_rate)
    for first in range(0, n_lines, batch_lines):
        a = t0 + first / line_rate
        b = t0 + min(first + batch_lines, n_lines) / line_rate
        pos = traj.pose_at(np.linspace(a, b, 8)).t
        reach = scan_range + 5.0
        near = _boxes_within(scene, pos.min(axis=0) - reach, pos.max(axis=0) + reach)
        parts.append(scan(near, traj, a, b, line_rate, points_per_line, max_range=scan_range, tilt_deg=tilt))
    return tuple(np.concatenate(a) for a in zip(*parts))


_STREETS: dict = {}


def _street(length: float, points_per_line: int = 600, trigger: float = 4.0, seed: int = 0, scan_range: float = 60.0,
            line_rate: float = 50.0):
    """Points (time order), their times and truth, and the views of a drive along the street.

    Built once per process and argument set (``lt-bench --repeats`` reuses it; building is not
    what is measured).
    """
    key = (length, points_per_line, trigger, seed, scan_range, line_rate)
    if key in _STREETS:
        return _STREETS[key]
    scene = street_scene(seed, length)
    traj = van_trajectory(length)
    t0, t1 = traj.start + 0.5, traj.end - 0.5
    parts = [_scan_near(scene, traj, t0, t1, line_rate, points_per_line, scan_range, tilt) for tilt in (30.0, -30.0)]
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
            labels = render_labels(_boxes_in_front(scene, pose), cam, pose)
            views.append(View(cam, pose, CITYSCAPES.bins_from_train_ids(labels), time=te))
    _STREETS.clear()                     # keep one street: they are large
    _STREETS[key] = (xyz, t, gt, views)
    return _STREETS[key]


def bench_projection_histogram(scale: float = 1.0) -> Measurement:
    """Project + in-image/depth test + vote into a preallocated histogram, one core.

    Ours is the fused kernel (:meth:`Camera.project_votes`: no u / v / depth arrays, one pass);
    the baseline the same steps in numpy (``project_numpy`` + ``np.add.at``); both must give the
    same histogram. The headline figure uses uniformly random points in random order, the worst
    case for the caches (every label lookup lands anywhere in the image); ``extra`` adds the same
    points in scan order (sorted by azimuth and elevation, as a scanner's time order delivers
    them) and the old two-pass path (``Camera.project`` then a vote pass) for comparison.
    """
    n = max(100_000, int(2_000_000 * scale))
    rng = np.random.default_rng(0)
    cam = Camera("b", 1024, 768, 800.0, 800.0, 511.5, 383.5, (-0.1, 0.02, 0.0005, -0.0003, 0.0))
    pts = np.column_stack([rng.uniform(-12, 12, n), rng.uniform(-9, 9, n), rng.uniform(2, 40, n)])
    labels = rng.integers(0, NUM_BINS, (768, 1024)).astype(np.uint8)
    pose = Pose.identity()
    hists = {k: np.zeros((n, NUM_BINS), np.uint16) for k in ("ours", "numpy", "scan", "two_pass")}
    # Scan order: profile lines of constant azimuth (x / z), each swept in elevation (y / z).
    scan_order = np.lexsort((pts[:, 1] / pts[:, 2], np.floor(pts[:, 0] / pts[:, 2] * 200.0)))
    pts_scan = np.ascontiguousarray(pts[scan_order])

    def ours(hist, points=pts):
        return cam.project_votes(points, pose, labels, hist, 0.5)

    def two_pass(hist):
        return add_projected_votes(hist, cam.project(pts, pose), labels, 0.5)

    def numpy_baseline(hist):
        p = cam.project_numpy(pts, pose)
        idx = np.flatnonzero(p.valid & (p.depth >= 0.5))
        r, c = np.floor(p.v[idx] + 0.5).astype(np.intp), np.floor(p.u[idx] + 0.5).astype(np.intp)
        add_votes(hist, idx, labels[r, c])

    ours(hists["ours"][:1000], pts[:1000])     # compile outside the timing
    two_pass(hists["two_pass"])
    for h in hists.values():                   # touch every page outside the timing
        h[:] = 1
        h[:] = 0
    # Per core = per second of this process's CPU time (single-threaded kernels), which a busy
    # shared machine does not distort the way wall time is; wall-time rates are in extra.
    # The compiled paths take ~50 ms a round: median of `rounds` rounds each (the histograms then
    # hold `rounds` times the votes), and gc runs before the clocks start, not inside them.
    rounds = 5
    cpu, wall = {}, {}
    for name, fn, args in (("ours", ours, (hists["ours"],)), ("numpy", numpy_baseline, (hists["numpy"],)),
                           ("scan", ours, (hists["scan"], pts_scan)), ("two_pass", two_pass, (hists["two_pass"],))):
        c, w = [], []
        for _ in range(1 if name == "numpy" else rounds):
            gc.collect()
            c0, w0 = time.process_time(), time.perf_counter()
            fn(*args)
            c.append(time.process_time() - c0)
            w.append(time.perf_counter() - w0)
        cpu[name], wall[name] = float(np.median(c)), float(np.median(w))
    once = hists["ours"] // rounds
    identical = bool((hists["ours"] == rounds * hists["numpy"]).all() and (hists["two_pass"] == hists["ours"]).all()
                     and (hists["scan"] == hists["ours"][scan_order]).all())
    return Measurement("projection_histogram", "point-views/s", n / cpu["ours"], n / cpu["numpy"],
                       "numpy projection + np.add.at votes", goal=">= 20 M point-views/s per core",
                       extra={"points": n, "votes": int(once.sum()), "identical_histograms": identical,
                              "order": "uniformly random points, random order (worst case for caches)",
                              "scan_order_rate": n / cpu["scan"], "two_pass_rate": n / cpu["two_pass"],
                              "wall_rate_ours": n / wall["ours"], "wall_rate_numpy": n / wall["numpy"],
                              "wall_rate_scan_order": n / wall["scan"]})


def _naive(xyz, views, opts: TransferOptions, hist: np.ndarray | None = None, grid: VoxelGrid | None = None):
    """Every point into every image; occlusion by the same tracer over one grid of the whole strip,
    every in-image point traced (no time window, no range cut, no culling, no per-voxel probes).
    ``grid``: that grid, if already built."""
    hist = np.zeros((len(xyz), NUM_BINS), np.uint16) if hist is None else hist
    if grid is None and opts.occlusion == "raytrace":
        grid = VoxelGrid.from_points(xyz, opts.voxel_size, levels=opts.levels)
    for v in views:
        p = v.camera.project(xyz, v.pose)
        idx = np.flatnonzero(p.valid & (p.depth >= opts.min_depth))
        if grid is not None:
            blocked = occluded_pyramid(grid, xyz[idx], v.pose.t, opts.margin_m, opts.margin_rel, opts.far_level,
                                       opts.near)
            idx = idx[~blocked]
        add_pixel_votes(hist, idx, p.u, p.v, v.labels)
    return hist


# The bench street: a continuous drive past buildings, parked cars, poles and walls, two profile
# scanners tilted +-30 deg at 100 lines/s x 1000 points per line (200 k shots/s; a Riegl VMX-250
# fires 2 x 300 k/s), reaching 150 m; two cameras triggered every 4 m at 8 m/s.
BENCH_LENGTH_M = 200.0
BENCH_SCAN = {"points_per_line": 1000, "line_rate": 100.0, "scan_range": 150.0}
NAIVE_VIEW_SAMPLE = 16


def _decision_agreement(xyz, t, views, opts: TransferOptions, n_views: int = 4) -> dict:
    """Per-voxel probes vs tracing every point vs Open3D, on the queries of a few views."""
    from .core import _bounds
    from .occlusion import Open3DTracer, occluded
    from .views import frustum_mask
    top = opts.voxel_size * (1 << opts.levels)
    origin = np.floor(xyz.min(axis=0) / top) * top
    same_point = same_o3d = same_o3d_point = total = 0
    for v in views[len(views) // 4: 3 * len(views) // 4: max(1, len(views) // (2 * n_views))][:n_views]:
        pts = xyz[np.abs(t - v.time) <= opts.time_window]
        p = v.camera.project(pts, v.pose)
        query = p.valid & (p.depth >= opts.min_depth) & (p.depth <= opts.max_range)
        occ = frustum_mask(pts, v.camera, v.pose, far=float(p.depth[query].max()), margin=np.sqrt(3.0) * opts.voxel_size,
                           bounds=_bounds(v.camera)) | query
        grid = VoxelGrid.from_points(pts[occ], opts.voxel_size, origin=origin, levels=opts.levels)
        q = pts[query]
        args = (opts.margin_m, opts.margin_rel)
        per_voxel = occluded(grid, q, v.pose.t, *args, "pyramid", opts.far_level, opts.near, per_voxel=True)
        per_point = occluded(grid, q, v.pose.t, *args, "pyramid", opts.far_level, opts.near)
        o3d = Open3DTracer(grid, v.pose.t, opts.far_level).occluded(q, v.pose.t, *args, opts.near)
        same_point += int((per_voxel == per_point).sum())
        same_o3d += int((per_voxel == o3d).sum())
        same_o3d_point += int((per_point == o3d).sum())
        total += len(q)
    return {"views": n_views, "decisions": total, "per_voxel_vs_per_point": same_point / total,
            "per_voxel_vs_open3d": same_o3d / total, "per_point_vs_open3d": same_o3d_point / total}


def bench_transfer_vs_naive(scale: float = 1.0) -> Measurement:
    """Whole transfer vs every point into every image, raytrace (and, in extra, without occlusion).

    The street is ``BENCH_LENGTH_M * scale`` metres long (at least 60), scanned as ``BENCH_SCAN``
    says; the transfer's votes stop at its ``max_range`` (80 m), the naive baseline has no such
    cut. The naive run projects and traces every point for every view, so it costs points x views:
    it is timed on ``NAIVE_VIEW_SAMPLE`` views spread evenly over the drive and its time scaled
    by views / timed views (its cost per view hardly varies: every view projects every point
    and traces its in-image ones; ``extra`` keeps the timed views' spread). The transfer runs
    on every view. Decision agreement (per-voxel probes vs every point vs Open3D) on a few views.
    """
    length = max(60.0, BENCH_LENGTH_M * scale)
    xyz, t, gt, views = _street(length, **BENCH_SCAN)
    m = len(views)
    step = max(1, m // NAIVE_VIEW_SAMPLE)
    sample = views[step // 2::step]
    out = {"street_m": length, "drive_s": float(t[-1] - t[0]), "scan": dict(BENCH_SCAN, scanners=2),
           "points": len(xyz), "images": m, "naive_views_timed": len(sample)}
    for mode in ("none", "raytrace", "raytrace_per_voxel"):
        opts = TransferOptions(occlusion=mode.split("_")[0], trace_per_voxel=mode.endswith("per_voxel"))
        transfer_labels(xyz[:1000], views[:1], times=t[:1000], options=opts)      # compile
        t_ours, (h_ours, st) = timed(transfer_labels, xyz, views, times=t, options=opts, return_stats=True)
        h_naive = np.zeros((len(xyz), NUM_BINS), np.uint16)
        if mode == "raytrace_per_voxel":     # the same naive run as for "raytrace"
            t_naive = out["raytrace"]["seconds_naive"]
        t_grid, grid = 0.0, None
        if mode == "raytrace":   # the naive grid is built once for all views
            t_grid, grid = timed(VoxelGrid.from_points, xyz, opts.voxel_size, None, opts.levels)
        if mode != "raytrace_per_voxel":
            per_view = [timed(_naive, xyz, [v], opts, h_naive, grid)[0] for v in sample]
            t_naive = t_grid + float(np.sum(per_view)) * m / len(sample)
        seen_o = h_ours.sum(1) > 0
        out[mode] = {"seconds_ours": t_ours, "seconds_naive": t_naive, "ratio": t_naive / t_ours,
                     "naive_seconds_per_view_min_median_max": [float(np.min(per_view)), float(np.median(per_view)),
                                                               float(np.max(per_view))],
                     "naive_grid_seconds": out.get("raytrace", {}).get("naive_grid_seconds", t_grid),
                     "votes": st.votes, "in_image": st.in_image, "occluded": st.occluded,
                     "window_points_per_view": st.window / m, "projected_per_view": st.candidates / m,
                     "seconds_by_phase_ours": {k: round(v, 3) for k, v in st.seconds.items()},
                     "accuracy_seen_ours": float((majority_label(h_ours)[seen_o] == gt[seen_o]).mean()),
                     "seen_share_ours": float(seen_o.mean())}
    out["decision_agreement"] = _decision_agreement(xyz, t, views, TransferOptions())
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
