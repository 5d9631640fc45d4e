"""Benchmark cases of the label transfer (run by ``lt-bench``; ratios within one run, not timed tests).

* :func:`bench_projection_histogram` — projection (lens distortion) + in-image test + vote, one
  core, against the same steps in plain numpy (``project_numpy`` + ``np.add.at``). Goal: >= 20 M
  point-views/s per core.
* :func:`bench_transfer_vs_naive` — the whole transfer (time window, block culling, per-view
  grids, pyramid tracer; also with per-voxel probes) against projecting every point into every
  image with the same tracer over one grid of the whole strip, both timed on the same 16 views
  spread over the drive, on drives of 200, 500 and 1000 m scanned at 200 k shots/s to 150 m
  (``BENCH_LENGTHS_M``, ``BENCH_SCAN``); headline: the 1000 m drive. Goal: >= 10x. Measured
  13 Dec 2026 (load ~2-4 on 2 cores, CPU seconds): 17.7x with ray tracing at 1000 m (24.5x with
  per-voxel probes), 6.6x at 500 m, 1.65x at 200 m (a 200 m strip is shorter than the
  transfer's own reach, so it prunes little); without occlusion 2.0x at 1000 m.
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

from ..geometry import Camera, Pose
from ..histogram import add_votes, majority_label
from ..labels import NUM_BINS
from ..transfer.core import TransferOptions, View, add_pixel_votes, add_projected_votes, transfer_labels
from ..transfer.occlusion import Open3DTracer, occluded_pyramid
from ..transfer.synthetic import Scene, camera_rig, render_labels, scan, street_scene, van_trajectory
from ..transfer.voxels import VoxelGrid
from .harness import Measurement, timed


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


def _drive(length: float, points_per_line: int = 600, trigger: float = 4.0, seed: int = 0, scan_range: float = 60.0,
           line_rate: float = 50.0):
    """Points of a drive along the street (time order), their times and truth, the scene, the
    trajectory and the exposure times (one camera pair every ``trigger`` metres at 8 m/s)."""
    scene = street_scene(seed, length)
    traj = van_trajectory(length)
    t0, t1 = traj.start + 0.5, traj.end - 0.5
    parts = [_scan_near(scene, traj, t0, t1, line_rate, points_per_line, scan_range, tilt) for tilt in (30.0, -30.0)]
    xyz, t, gt = (np.concatenate(a) for a in zip(*parts))
    del parts
    order = np.argsort(t, kind="stable")
    xyz, t, gt = xyz[order], t[order], gt[order]
    exposures = [t0 + k * trigger / 8.0 for k in range(int((t1 - t0) * 8.0 / trigger) + 1)]
    return xyz, t, gt, scene, traj, exposures


def _render_view(scene: Scene, traj, cam, te: float) -> View:
    from ..labels import CITYSCAPES
    pose = cam.pose_at(traj, te)
    labels = render_labels(_boxes_in_front(scene, pose), cam, pose)
    return View(cam, pose, CITYSCAPES.bins_from_train_ids(labels), time=te)


def _street(length: float, points_per_line: int = 600, trigger: float = 4.0, seed: int = 0, scan_range: float = 60.0,
            line_rate: float = 50.0):
    """Points (time order), their times and truth, and the views of a drive along the street.

    Built once per process and argument set (``lt-bench --repeats`` reuses it; building is not
    what is measured).
    """
    key = (length, points_per_line, trigger, seed, scan_range, line_rate)
    if key in _STREETS:
        return _STREETS[key]
    _STREETS.clear()                     # keep one street: they are large
    gc.collect()
    xyz, t, gt, scene, traj, exposures = _drive(length, points_per_line, trigger, seed, scan_range, line_rate)
    cams = list(camera_rig().values())
    _STREETS[key] = (xyz, t, gt, [_render_view(scene, traj, cam, te) for te in exposures for cam in cams])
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


def _naive(xyz, views, opts: TransferOptions, hist: np.ndarray | None = None, grid: VoxelGrid | None = None,
           chunk: int = 2_000_000):
    """Every point into every image; occlusion by the same tracer over one grid of the whole strip,
    every in-image point traced (no time window, no range cut, no culling, no per-voxel probes).
    ``grid``: that grid, if already built. Points go through in chunks of ``chunk`` (the per-point
    projection arrays stay bounded; the work is the same)."""
    hist = np.zeros((len(xyz), NUM_BINS), np.uint16) if hist is None else hist
    if grid is None and opts.occlusion == "raytrace":
        grid = VoxelGrid.from_points(xyz, opts.voxel_size, levels=opts.levels)
    for v in views:
        for lo in range(0, len(xyz), chunk):
            part = xyz[lo:lo + chunk]
            p = v.camera.project(part, v.pose)
            idx = np.flatnonzero(p.valid & (p.depth >= opts.min_depth))
            if grid is not None:
                blocked = occluded_pyramid(grid, part[idx], v.pose.t, opts.margin_m, opts.margin_rel, opts.far_level,
                                           opts.near)
                idx = idx[~blocked]
            add_pixel_votes(hist[lo:lo + chunk], idx, p.u, p.v, v.labels)
    return hist


# The bench street: a continuous drive past buildings, parked cars, poles and walls, two profile
# scanners tilted +-30 deg at 100 lines/s x 1000 points per line (200 k shots/s; a Riegl VMX-250
# fires 2 x 300 k/s), reaching 150 m; two cameras triggered every 4 m at 8 m/s.
BENCH_LENGTH_M = 200.0
BENCH_LENGTHS_M = (200.0, 500.0, 1000.0)     # the transfer-vs-naive case's strips (x scale)
BENCH_SCAN = {"points_per_line": 1000, "line_rate": 100.0, "scan_range": 150.0}
NAIVE_VIEW_SAMPLE = 16


def _decision_agreement(xyz, t, views, opts: TransferOptions, n_views: int = 4) -> dict:
    """Per-voxel probes vs tracing every point vs Open3D, on the queries of a few views."""
    from ..transfer.core import _bounds
    from ..transfer.occlusion import Open3DTracer, occluded
    from ..transfer.views import frustum_mask
    origin = opts.grid_origin(xyz.min(axis=0))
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
        per_voxel = occluded(grid, q, v.pose.t, *args, "pyramid", opts.far_level, opts.near, per_voxel=True,
                             group_level=opts.trace_group_level, split_level=opts.trace_split_level,
                             group_rel=opts.trace_group_rel)
        per_point = occluded(grid, q, v.pose.t, *args, "pyramid", opts.far_level, opts.near)
        o3d = Open3DTracer(grid, v.pose.t, opts.far_level).occluded(q, v.pose.t, *args, opts.near)
        same_point += int((per_voxel == per_point).sum())
        same_o3d += int((per_voxel == o3d).sum())
        same_o3d_point += int((per_point == o3d).sum())
        total += len(q)
    return {"views": n_views, "decisions": total, "per_voxel_vs_per_point": same_point / total,
            "per_voxel_vs_open3d": same_o3d / total, "per_point_vs_open3d": same_o3d_point / total}


def _cpu_timed(func, *args, **kwargs):
    """(process CPU seconds, wall seconds, result) of one call, gc outside the clocks."""
    gc.collect()
    c0, w0 = time.process_time(), time.perf_counter()
    out = func(*args, **kwargs)
    return time.process_time() - c0, time.perf_counter() - w0, out


def _drive_prefix(total_length: float, length: float, sample: int):
    """The first ``length`` metres of one drive along a street of ``total_length`` metres (the
    points scanned and the exposures taken until then: a shorter strip of the same pass), with
    ``sample`` of its ``m`` views rendered, spread evenly: ``(xyz, t, views, m)``.

    The drive is built once per process (``lt-bench --repeats`` reuses it)."""
    key = ("drive", total_length, tuple(sorted(BENCH_SCAN.items())))
    if key not in _STREETS:
        _STREETS.clear()                 # keep one street: they are large
        gc.collect()
        _STREETS[key] = _drive(total_length, **BENCH_SCAN)
    xyz, t, _, scene, traj, exposures = _STREETS[key]
    t_end = traj.start + 0.5 + length / 8.0 - 1.0          # as _drive ends a street of ``length`` (8 m/s)
    n = int(np.searchsorted(t, t_end, side="right"))
    cams = list(camera_rig().values())
    pairs = [(te, cam) for te in exposures if te <= t_end for cam in cams]
    m = len(pairs)
    step = max(1, m // sample)
    return xyz[:n], t[:n], [_render_view(scene, traj, cam, te) for te, cam in pairs[step // 2::step]], m


def _transfer_vs_naive_at(xyz: np.ndarray, t: np.ndarray, views: list, m: int, length: float) -> dict:
    """Both sides on the same ``views`` (spread evenly over the drive's ``m``) of a street of
    ``length`` metres, each scaled to all its views; see :func:`bench_transfer_vs_naive`."""
    k = len(views)
    out = {"street_m": length, "drive_s": float(t[-1] - t[0]), "points": len(xyz), "images": m, "views_timed": k}
    h_naive = np.zeros((len(xyz), NUM_BINS), np.uint16)
    h_naive[:] = 1                           # touch its pages outside the timing
    h_naive[:] = 0
    grid_cpu = grid_wall = 0.0
    grid = None
    for mode in ("none", "raytrace", "raytrace_exact"):    # raytrace: the default (probes per cell)
        opts = TransferOptions(occlusion=mode.split("_")[0], trace_per_voxel=not mode.endswith("exact"))
        transfer_labels(xyz[:1000], views[:1], times=t[:1000], options=opts)      # compile
        # Ours: everything transfer_labels does for the sampled views (time window, block culling,
        # per-view grids, projection, tracing, votes) minus its per-strip fixed cost (the time-order
        # check, the grid origin, the block boxes, the histogram), which is measured alone and
        # added once.
        fix_cpu, fix_wall, _ = _cpu_timed(transfer_labels, xyz, [], times=t, options=opts)
        c, w, (h_ours, st) = _cpu_timed(transfer_labels, xyz, views, times=t, options=opts, return_stats=True)
        del h_ours
        ours_cpu = fix_cpu + max(c - fix_cpu, 0.0) * m / k
        ours_wall = fix_wall + max(w - fix_wall, 0.0) * m / k
        row = {"seconds_ours": ours_cpu, "wall_seconds_ours": ours_wall, "fixed_seconds_ours": fix_cpu,
               "votes": int(round(st.votes * m / k)), "in_image": int(round(st.in_image * m / k)),
               "occluded": int(round(st.occluded * m / k)), "window_points_per_view": st.window / k,
               "projected_per_view": st.candidates / k,
               "seconds_by_phase_ours": {key: round(v * m / k, 3) for key, v in st.seconds.items()}}
        if mode == "raytrace_exact":         # the same naive run as for "raytrace"
            naive = {key: out["raytrace"][key] for key in ("seconds_naive", "wall_seconds_naive", "naive_grid_seconds",
                                                           "naive_seconds_per_view_min_median_max", "votes_naive")}
        else:
            if mode == "raytrace":           # the naive grid: the whole strip, built once for all views
                grid_cpu, grid_wall, grid = _cpu_timed(VoxelGrid.from_points, xyz, opts.voxel_size, None, opts.levels)
            _naive(xyz[:1000], views[:1], opts, None, grid)                           # compile
            h_naive[:] = 0
            per_view = [_cpu_timed(_naive, xyz, [v], opts, h_naive, grid)[:2] for v in views]
            cpu_views = [p[0] for p in per_view]
            naive = {"seconds_naive": grid_cpu + float(np.sum(cpu_views)) * m / k,
                     "wall_seconds_naive": grid_wall + float(np.sum([p[1] for p in per_view])) * m / k,
                     "naive_grid_seconds": grid_cpu,
                     "naive_seconds_per_view_min_median_max": [float(np.min(cpu_views)), float(np.median(cpu_views)),
                                                               float(np.max(cpu_views))],
                     "votes_naive": int(round(int(h_naive.sum(dtype=np.int64)) * m / k))}
        row.update(naive)
        row["ratio"] = row["seconds_naive"] / row["seconds_ours"]
        row["wall_ratio"] = row["wall_seconds_naive"] / row["wall_seconds_ours"]
        out[mode] = row
    del grid, h_naive
    return out


def bench_transfer_vs_naive(scale: float = 1.0) -> Measurement:
    """Whole transfer vs every point into every image, raytrace (and, in extra, without occlusion
    and with per-voxel probes), on streets of ``BENCH_LENGTHS_M`` x ``scale`` metres (at least 60).

    Each street is one continuous drive scanned as ``BENCH_SCAN`` says (~20 k points per metre);
    the shorter ones are the first metres of the longest drive (the points and exposures until
    then), so one drive is simulated.
    Both sides run on the same ``NAIVE_VIEW_SAMPLE`` views spread evenly over the drive and are
    scaled by views / timed views: ours is :func:`transfer_labels` on the full point arrays with
    those views (time window, block culling, per-view grids, projection, tracing, votes) plus
    its per-strip fixed cost once; the naive baseline projects every point into every image (in
    chunks) and traces every in-image point with the same pyramid tracer over one grid of the
    whole strip (built once, timed once); it has no time window and no range cut, so its cost is
    points x views and grows with the square of the strip's length, ours linearly. Times are
    process CPU seconds (wall seconds in extra). The headline ratio is the longest street's;
    ``extra["lengths"]`` has every street, and the top-level ``points`` / ``raytrace`` of extra
    are the longest street's (its votes scaled to all views). Decision agreement (per-voxel
    probes vs every point vs Open3D) on a few views of the shortest street.

    Measured 13 Dec 2026 (``lt-bench --cases transfer_vs_naive --repeats 1 --scale 1``, load ~2-4
    on 2 cores, 16-17 views timed per street, peak RSS 2.8 GB, ~14 min): ray tracing 1.65x /
    6.6x / 17.7x at 200 / 500 / 1000 m (per-voxel probes 2.1x / 8.4x / 24.5x; no occlusion 2.0x /
    1.3x / 2.0x); the naive run's views cost 0.3-37 s each at 1000 m (the forward camera at the
    start traces the whole strip ahead), ours ~0.85 s.
    """
    lengths = sorted({max(60.0, L * scale) for L in BENCH_LENGTHS_M})
    per_length = []
    agreement = None
    for length in lengths:
        xyz, t, views, m = _drive_prefix(lengths[-1], length, NAIVE_VIEW_SAMPLE)
        per_length.append(_transfer_vs_naive_at(xyz, t, views, m, length))
        if agreement is None:
            agreement = _decision_agreement(xyz, t, views, TransferOptions())
        del xyz, t, views
    head = per_length[-1]
    out = {"street_m": head["street_m"], "points": head["points"], "images": head["images"],
           "views_timed": head["views_timed"], "scan": dict(BENCH_SCAN, scanners=2),
           "time": "process CPU seconds, both sides scaled by views / timed views",
           "raytrace": head["raytrace"], "none": head["none"], "raytrace_exact": head["raytrace_exact"],
           "ratio_by_length": {f"{L['street_m']:g} m": {mode: round(L[mode]["ratio"], 2)
                                                          for mode in ("raytrace", "raytrace_exact", "none")}
                               for L in per_length},
           "lengths": per_length, "decision_agreement": agreement}
    r = head["raytrace"]
    return Measurement("transfer_end_to_end", "point-views/s", r["votes"] / r["seconds_ours"],
                       r["votes"] / r["seconds_naive"],
                       "every point into every image (same tracer, one grid of the strip), "
                       f"{head['street_m']:g} m street", goal=">= 10x", extra=out)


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


def _main() -> None:  # pragma: no cover - manual use: python -m toolkit.bench.transfer
    import json
    for case in (bench_projection_histogram, bench_tracer_vs_open3d, bench_transfer_vs_naive, bench_zbuffer_vs_raytrace,
                 bench_transfer_memory):
        t0 = time.perf_counter()
        m = case(float(sys.argv[1]) if len(sys.argv) > 1 else 1.0)
        print(json.dumps({"case": m.name, "ours": m.ours, "baseline": m.baseline, "ratio": m.ratio, "unit": m.unit,
                          "extra": m.extra, "wall_s": time.perf_counter() - t0}, default=float), flush=True)


if __name__ == "__main__":  # pragma: no cover
    _main()
