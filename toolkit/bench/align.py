"""Benchmark case of the alignment stage: Open3D ICP of one tile, in CPU seconds (the campaign
projection's ICP part)."""

from __future__ import annotations

import time

import numpy as np

from .harness import Measurement


def _street_tile(rng, length: float, width: float, height: float, step: float) -> np.ndarray:
    """Samples of a street corridor at ``step`` spacing (jittered): road and two facades."""
    xs = np.arange(0.0, length, step)
    road = np.stack(np.meshgrid(xs, np.arange(-width / 2, width / 2, step)), -1).reshape(-1, 2)
    road = np.c_[road, 0.02 * np.sin(road[:, 0] / 7.0)]
    wall = np.stack(np.meshgrid(xs, np.arange(0.0, height, step)), -1).reshape(-1, 2)
    left = np.c_[wall[:, 0], np.full(len(wall), width / 2), wall[:, 1]]
    right = np.c_[wall[:, 0], np.full(len(wall), -width / 2) - 0.5 * np.sin(wall[:, 0] / 11.0), wall[:, 1]]
    pts = np.concatenate([road, left, right])
    return pts + rng.normal(0, step / 4, pts.shape)


def bench_icp_tile(scale: float = 1.0) -> Measurement:
    """One tile of lt-align as the stage runs it (:func:`toolkit.align.register_tile`: planarity of
    the samples, point-to-plane ICP with a Tukey kernel at three scales, the constraint check) on a
    street tile with the tile's support margin (100 m of a 16 m road between two 8 m facades) and
    ``max_source_samples`` source samples: tiles per CPU-second (Open3D's own threads counted).
    No baseline: the projection needs the stage's own cost per tile."""
    from ..align import AlignOptions, register_tile

    rng = np.random.default_rng(0)
    opt = AlignOptions()
    step = 0.2          # every scale: more samples than max_source_samples, the stage's bound per tile
    target = _street_tile(rng, 100.0, 16.0, 8.0, step)
    angle = np.deg2rad(0.05)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    source = _street_tile(rng, 100.0, 16.0, 8.0, step) @ rot.T + np.array([0.3, -0.2, 0.05])
    keep = rng.permutation(len(source))[:opt.max_source_samples]
    source = source[np.sort(keep)]
    register_tile(source[:2000], target[:2000], opt)      # Open3D's first call loads its kernels
    repeats = max(1, round(2 * scale))     # the scale sets only the repeats
    c0 = time.process_time()
    for _ in range(repeats):
        result = register_tile(source, target, opt, "bench", (0, 0))
    cpu = (time.process_time() - c0) / repeats
    return Measurement("icp_tile", "tiles/s", 1.0 / cpu, None, "",
                       extra={"cpu_seconds_per_tile": cpu, "source_samples": len(source),
                              "target_samples": len(target), "status": result.status,
                              "translation_m": result.translation_m, "tile_size_m": opt.tile_size})
