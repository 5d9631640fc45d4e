"""Benchmark case of the local shape features (``toolkit.features.geometry_features``) against Open3D."""

from __future__ import annotations

import time

import numpy as np

from .harness import Measurement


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

    from ..features import geometry_features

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
