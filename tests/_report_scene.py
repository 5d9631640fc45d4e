"""A small labelled street for the report's tests: road, a façade, a tree row, with every field
the pipeline's last point stage writes (histogram, label, cluster, v_norm, cleaning, truth)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.histogram import majority_label
from toolkit.io.las import write_points
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud

ROAD, BUILDING, VEGETATION = 0, 2, 8


def labelled_street(n: int = 6000, seed: int = 1, x0: float = 0.0) -> PointCloud:
    rng = np.random.default_rng(seed)
    kind = rng.integers(0, 3, n)
    x = x0 + rng.uniform(0, 60, n)
    y = np.select([kind == 0, kind == 1], [rng.uniform(-6, 6, n), 8 + rng.normal(0, 0.05, n)],
                  rng.uniform(-14, -6, n))
    z = np.select([kind == 0, kind == 1], [rng.normal(0, 0.02, n), rng.uniform(0, 10, n)], rng.uniform(3, 7, n))
    gt = np.array([ROAD, BUILDING, VEGETATION], np.uint8)[kind]
    hist = np.zeros((n, 20), np.uint16)
    hist[np.arange(n), CITYSCAPES.bins_from_train_ids(gt)] = rng.integers(2, 9, n)
    noisy = rng.random(n) < 0.2
    hist[noisy, rng.integers(0, 19, int(noisy.sum()))] += rng.integers(1, 12, int(noisy.sum())).astype(np.uint16)
    hist[rng.random(n) < 0.03] = 0                                   # never seen
    label = majority_label(hist)
    clean = np.where(rng.random(n) < 0.1, 255, np.where(label == 255, 255, gt)).astype(np.uint8)
    return PointCloud.from_fields(
        x=x + 500_000.0, y=y + 5_800_000.0, z=z + 50.0,
        **{f: hist[:, i] for i, f in enumerate(CITYSCAPES.field_names)},
        label=label, gt_label=gt, cluster=(kind * 3 + rng.integers(0, 3, n)).astype(np.uint16),
        v_norm=rng.choice([1 / 3, 2 / 3, 1.0], n).astype(np.float32), clean_label=clean,
        keep=(clean != 255).astype(np.uint8))


def write_street(root: Path, campaigns=("c0", "c1"), n: int = 6000) -> list[Path]:
    """``n`` points in two strips per campaign under ``root/<campaign>/``; returns their paths."""
    paths = []
    for k, name in enumerate(campaigns):
        for s in range(2):
            p = Path(root) / name / f"strip_{s:03d}.las"
            write_points(p, labelled_street(n // (2 * len(campaigns)), seed=10 * k + s, x0=60.0 * s), overwrite=True)
            paths.append(p)
    return paths
