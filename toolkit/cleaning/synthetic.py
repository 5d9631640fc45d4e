"""Synthetic point sets with planted label noise and exact truth, for tests and benchmarks.

Points sit in small objects ("blobs") along a street, each of one true class. Each point's label
histogram is drawn vote by vote from a planted process that mimics the paper's noise sources:

* segmenter confusion: a static point's votes go to its own class with probability 1 - e, the
  rest to a typical Cityscapes confusion partner (sidewalk/road, wall/building, terrain/vegetation,
  fence/vegetation, pole/building, traffic sign/pole, rider/person, ...), with e drawn per object;
* label policy: some building objects stand behind a crown and get mostly vegetation votes;
* capture time: moving objects (walking persons, riders, bicycles, half of the cars) get mostly
  the votes of the ground behind them and a low ``v_norm``; static structure a high one.

So the majority label is wrong in patterns that depend on the histogram, v_norm and the
neighbourhood — which the learned cleaners must find.

>>> d = planted_noise(2000, seed=0)
>>> d.cloud.histogram().shape, bool((d.label != d.truth).mean() > 0.15)
((2000, 20), True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..features import FeatureSpec, point_features
from ..histogram import majority_label
from ..labels import CITYSCAPES, PAPER_EVAL_CLASSES
from ..records import PointCloud

_ID = {n: CITYSCAPES.index(n) for n in CITYSCAPES.names}
# (class, share of objects, confusion partner, mean confusion e, moving share, ground behind when moving)
_PLAN = [
    ("road", 0.18, "sidewalk", 0.10, 0.0, None), ("sidewalk", 0.12, "road", 0.35, 0.0, None),
    ("building", 0.16, "wall", 0.08, 0.0, None), ("wall", 0.04, "building", 0.55, 0.0, None),
    ("fence", 0.03, "vegetation", 0.6, 0.0, None), ("pole", 0.04, "building", 0.45, 0.0, None),
    ("traffic light", 0.02, "pole", 0.5, 0.0, None), ("traffic sign", 0.02, "pole", 0.5, 0.0, None),
    ("vegetation", 0.14, "terrain", 0.10, 0.0, None), ("terrain", 0.06, "vegetation", 0.3, 0.0, None),
    ("person", 0.04, "sidewalk", 0.3, 0.7, "sidewalk"), ("rider", 0.02, "person", 0.5, 0.8, "road"),
    ("car", 0.10, "road", 0.15, 0.5, "road"), ("bicycle", 0.03, "sidewalk", 0.4, 0.7, "sidewalk"),
]


@dataclass(frozen=True)
class PlantedNoise:
    cloud: PointCloud        # x, y, z, hist_*, gt_label, gt_instance, v_norm, label, n_views, entropy
    X: np.ndarray            # features of ``spec``
    spec: FeatureSpec
    label: np.ndarray        # majority label
    truth: np.ndarray        # true class
    moving: np.ndarray       # bool: on a moving object
    policy: np.ndarray       # bool: a building point behind a crown


def planted_noise(n: int, seed: int = 0, points_per_object: int = 40,
                  spec: FeatureSpec | None = None) -> PlantedNoise:
    """``n`` points with planted noise (see module docstring); deterministic for a seed."""
    rng = np.random.default_rng(seed)
    n_obj = max(len(_PLAN), n // points_per_object)
    share = np.array([p[1] for p in _PLAN])
    cls_of_obj = rng.choice(len(_PLAN), size=n_obj, p=share / share.sum())
    cls_of_obj[:len(_PLAN)] = np.arange(len(_PLAN))  # every class present
    obj = np.sort(rng.integers(0, n_obj, size=n))
    obj[:n_obj] = np.arange(n_obj) if n >= n_obj else obj[:n_obj]
    obj = np.sort(obj)
    plan_idx = cls_of_obj[obj]
    truth = np.array([_ID[_PLAN[i][0]] for i in range(len(_PLAN))], np.uint8)[plan_idx]
    partner = np.array([_ID[_PLAN[i][2]] for i in range(len(_PLAN))], np.uint8)[plan_idx]
    # per-object confusion strength and motion
    e_obj = np.clip(rng.beta(2, 2, n_obj) * 2 * np.array([p[3] for p in _PLAN])[cls_of_obj], 0, 0.95)
    moving_obj = rng.random(n_obj) < np.array([p[4] for p in _PLAN])[cls_of_obj]
    behind = np.array([_ID[p[5]] if p[5] else 0 for p in _PLAN], np.uint8)[cls_of_obj]
    policy_obj = (cls_of_obj == [i for i, p in enumerate(_PLAN) if p[0] == "building"][0]) & (rng.random(n_obj) < 0.3)
    moving, policy = moving_obj[obj], policy_obj[obj]
    # geometry: objects along a street, 1.5 m apart, points within 0.3 m
    centre = np.stack([np.arange(n_obj) * 1.5, rng.uniform(-8, 8, n_obj), rng.uniform(0, 3, n_obj)], 1)
    xyz = centre[obj] + rng.normal(0, 0.3, (n, 3))
    n_views = 1 + rng.poisson(5, n)
    # each point's vote distribution over (own, partner, other): then votes drawn multinomially
    e = e_obj[obj]
    p_own = 1 - e
    p_partner = e * 0.85
    target_partner = partner.copy()
    mv = moving
    p_own = np.where(mv, rng.uniform(0.1, 0.45, n), p_own)
    p_partner = np.where(mv, 1 - p_own - 0.05, p_partner)
    target_partner = np.where(mv, behind[obj], target_partner)
    p_own = np.where(policy, rng.uniform(0.15, 0.45, n), p_own)
    p_partner = np.where(policy, 1 - p_own - 0.05, p_partner)
    target_partner = np.where(policy, _ID["vegetation"], target_partner)
    p_other = np.clip(1 - p_own - p_partner, 0, 1)
    probs = np.stack([p_own, p_partner, p_other], 1)
    probs /= probs.sum(1, keepdims=True)
    counts = np.stack([rng.multinomial(k, p) for k, p in zip(n_views, probs)]).astype(np.int64)
    hist = np.zeros((n, 20), np.int64)
    rows = np.arange(n)
    np.add.at(hist, (rows, truth.astype(np.intp)), counts[:, 0])
    np.add.at(hist, (rows, target_partner.astype(np.intp)), counts[:, 1])
    other = rng.choice([_ID[c] for c in PAPER_EVAL_CLASSES], size=n)
    np.add.at(hist, (rows, other), counts[:, 2])
    hist = hist.astype(np.uint16)
    v_norm = np.where(moving, rng.uniform(0.0, 0.3, n), rng.uniform(0.6, 1.0, n)).astype(np.float32)
    label = majority_label(hist)
    cloud = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], gps_time=np.arange(n) * 1e-5,
                                   gt_label=truth, gt_instance=(obj + 1).astype(np.uint32),
                                   v_norm=v_norm, label=label, n_views=n_views.astype(np.uint16))
    cloud = cloud.with_histogram(hist)
    spec = spec or FeatureSpec()
    return PlantedNoise(cloud, point_features(cloud, spec), spec, label, truth, moving, policy)
