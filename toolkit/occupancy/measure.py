"""How well v_norm separates moving objects from static structure, measured against simulator truth.

The simulator's ``truth.json`` lists every object instance with its kind (``static``, ``parked``,
``standing``, ``moving``); points with ``gt_instance == 0`` are stuff (road, sidewalk, terrain...),
which is static too. :func:`separation` streams occupancy output strips and reports mean v_norm
per kind.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import InputError
from ..io.las import LasSource
from ..io.strips import find_strips
from ..io.textfiles import load_json


@dataclass(frozen=True)
class Separation:
    """Mean v_norm (and point counts) per kind of object."""

    mean_v_norm: dict          # kind -> mean v_norm
    points: dict               # kind -> number of points
    static_minus_moving: float

    def as_dict(self) -> dict:
        return asdict(self)


def instance_kinds(truth_path) -> dict[int, str]:
    """gt_instance -> kind, from a simulator truth.json (instance 0, stuff, is ``static``)."""
    data = load_json(truth_path, "truth file", "pass the truth.json that lt-simulate wrote")
    kinds = {0: "static"}
    for key, v in data.get("instances", {}).items():
        kinds[int(key)] = str(v.get("kind", "static"))
    return kinds


def separation(occupancy_dir, truth_path) -> Separation:
    """Mean v_norm of the points of each kind over all strips under ``occupancy_dir``."""
    kinds = instance_kinds(truth_path)
    names = sorted(set(kinds.values()))
    lut_size = max(kinds) + 1
    lut = np.full(lut_size, -1, dtype=np.int64)
    for inst, kind in kinds.items():
        lut[inst] = names.index(kind)
    sums = np.zeros(len(names))
    counts = np.zeros(len(names), dtype=np.int64)
    for _, path in find_strips(occupancy_dir):
        for chunk in LasSource(path).chunks():
            if "v_norm" not in chunk or "gt_instance" not in chunk:
                raise InputError(path, "needs v_norm and gt_instance fields", "run lt-occupancy on simulator strips")
            inst = chunk["gt_instance"].astype(np.int64)
            k = np.where(inst < lut_size, lut[np.minimum(inst, lut_size - 1)], -1)
            ok = k >= 0
            sums += np.bincount(k[ok], weights=chunk["v_norm"][ok].astype(np.float64), minlength=len(names))
            counts += np.bincount(k[ok], minlength=len(names))
    mean = {n: (float(sums[i] / counts[i]) if counts[i] else float("nan")) for i, n in enumerate(names)}
    pts = {n: int(counts[i]) for i, n in enumerate(names)}
    return Separation(mean, pts, mean.get("static", float("nan")) - mean.get("moving", float("nan")))
