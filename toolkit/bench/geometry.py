"""Projection throughput: the compiled kernel, the numpy reference and ``cv2.projectPoints``.

A benchmark function, not a test (speed is never asserted in tests): ``lt-bench`` can call
:func:`projection_throughput` and report its dict. Run it alone with
``python -m toolkit.bench.geometry [n_points]``.

All three project the same float64 points through the same distorted camera; the result also
records how far the pixels of the kernel and of numpy lie from OpenCV's.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ..geometry.camera import Camera
from ..geometry.pose import Pose, rotation_from_rpy
from .harness import Measurement


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_scene(n: int, seed: int = 0) -> tuple[Camera, Pose, np.ndarray]:
    """A 2452 x 2056 camera with Brown distortion and ``n`` world points spread in front of it."""
    rng = np.random.default_rng(seed)
    cam = Camera("bench", 2452, 2056, 2560.0, 2555.0, 1226.0, 1028.0, (-0.12, 0.08, 1e-4, -2e-4, -0.01))
    pose = Pose(rotation_from_rpy(0.02, -0.01, 1.2) @ np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]),
                np.array([550_000.0, 5_800_000.0, 52.0]))
    local = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-15, 15, n), rng.uniform(2, 60, n)])
    return cam, pose, pose.apply(local)


def projection_throughput(n: int = 10_000_000, repeats: int = 3, seed: int = 0) -> dict:
    """Median seconds and million points per second of each projection path on ``n`` float64 points."""
    import cv2

    cam, pose, points = bench_scene(n, seed)
    cam.project(points[:1000], pose)                  # compile (or load the cached kernel) first
    R_cw = pose.R.T
    rvec, _ = cv2.Rodrigues(R_cw)
    tvec = -R_cw @ pose.t
    K, dist = cam.K, cam.dist_coeffs
    pts_cv = points.reshape(-1, 1, 3)

    def run_cv():
        return cv2.projectPoints(pts_cv, rvec, tvec, K, dist)[0]

    paths = {"numba kernel (Camera.project)": lambda: cam.project(points, pose),
             "numpy (Camera.project_numpy)": lambda: cam.project_numpy(points, pose),
             "cv2.projectPoints": run_cv}
    result = {"points": n, "repeats": repeats, "camera": f"{cam.width}x{cam.height}, Brown k1,k2,p1,p2,k3",
              "paths": {}}
    for name, fn in paths.items():
        seconds = _median_time(fn, repeats)
        result["paths"][name] = {"median_s": round(seconds, 4), "mpoints_per_s": round(n / seconds / 1e6, 2)}
    # Agreement on a subset of in-image points, in camera coordinates: cv2's Rodrigues round trip
    # of the rotation alone moves far points by ~1e-6 px, which is not the projection's error.
    sub = slice(0, min(n, 1_000_000))
    cam_pts = pose.inverse().apply(points[sub])
    ours, ref = cam.project(cam_pts, Pose.identity()), cam.project_numpy(cam_pts, Pose.identity())
    cv_uv = cv2.projectPoints(cam_pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    ok = ours.valid
    result["max_px_vs_cv2"] = {"kernel": float(np.abs(np.column_stack([ours.u, ours.v])[ok] - cv_uv[ok]).max()),
                               "numpy": float(np.abs(np.column_stack([ref.u, ref.v])[ok] - cv_uv[ok]).max())}
    ok = cam.project(points[sub], pose).valid
    result["in_image_share"] = round(float(ok.mean()), 3)
    return result


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    n = int(float(argv[0])) if argv else 10_000_000
    rep = projection_throughput(n)
    print(f"projection of {rep['points']:,} float64 points ({rep['camera']}), median of {rep['repeats']}:")
    for name, r in rep["paths"].items():
        print(f"  {name:<32} {r['median_s']:8.3f} s  {r['mpoints_per_s']:7.2f} M points/s")
    print(f"  max |pixel difference| vs cv2 (in-image points): kernel {rep['max_px_vs_cv2']['kernel']:.2e} px, "
          f"numpy {rep['max_px_vs_cv2']['numpy']:.2e} px")
    return 0


def bench_projection(scale: float = 1.0) -> Measurement:
    """Camera projection with Brown distortion: the compiled kernel vs numpy (cv2 in extra)."""
    r = projection_throughput(n=max(100_000, int(10_000_000 * scale)), repeats=1)
    rate = {name.split(" ")[0]: v["mpoints_per_s"] * 1e6 for name, v in r["paths"].items()}
    return Measurement("projection", "points/s", rate["numba"], rate["numpy"], "numpy (Camera.project_numpy)",
                       extra={"points": r["points"], "cv2_points_per_s": rate["cv2.projectPoints"],
                              "max_px_vs_cv2": r["max_px_vs_cv2"], "camera": r["camera"]})


if __name__ == "__main__":
    raise SystemExit(main())
