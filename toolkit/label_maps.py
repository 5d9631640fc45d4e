"""Other label sets mapped onto the Cityscapes trainIds of :mod:`toolkit.labels`, as data.

:data:`SEMANTICKITTI_TO_TRAIN_ID` is the SemanticKITTI semantic id -> Cityscapes trainId table of
``../shared/data/semantickitti_sample/README.md`` (255 = ignore). SemanticKITTI has no wall, traffic
light or sky class; ``lane-marking`` counts as road, ``trunk`` as vegetation, the moving-* classes as
their static counterparts. Ids the table does not list (none occur in SemanticKITTI's own
definition) map to 255 as well and are counted by :func:`semantickitti_train_ids`.

>>> semantickitti_train_ids(np.array([40, 10 | (7 << 16), 252, 44], dtype=np.uint32))[0].tolist()
[0, 13, 13, 255]
"""

from __future__ import annotations

import numpy as np

from .labels import VOID_TRAIN_ID

#: SemanticKITTI semantic id (lower 16 bits of a ``.label`` value) -> Cityscapes trainId.
SEMANTICKITTI_TO_TRAIN_ID: dict[int, int] = {
    40: 0, 60: 0,                        # road, lane-marking -> road
    48: 1,                               # sidewalk
    50: 2,                               # building
    51: 4,                               # fence
    80: 5,                               # pole
    81: 7,                               # traffic-sign
    70: 8, 71: 8,                        # vegetation, trunk -> vegetation
    72: 9,                               # terrain
    30: 11, 254: 11,                     # person, moving-person
    31: 12, 32: 12, 253: 12, 255: 12,    # bicyclist, motorcyclist (+ moving) -> rider
    10: 13, 252: 13,                     # car, moving-car
    18: 14, 258: 14,                     # truck, moving-truck
    13: 15, 257: 15,                     # bus, moving-bus
    16: 16, 256: 16,                     # on-rails, moving-on-rails -> train
    15: 17,                              # motorcycle
    11: 18,                              # bicycle
    0: 255, 1: 255, 20: 255, 44: 255, 49: 255, 52: 255, 99: 255, 259: 255,   # unlabeled, outlier, other-*, parking
}

_LUT = np.full(1 << 16, VOID_TRAIN_ID, dtype=np.uint8)
for _k, _v in SEMANTICKITTI_TO_TRAIN_ID.items():
    _LUT[_k] = _v


def semantickitti_train_ids(raw: np.ndarray) -> tuple[np.ndarray, int]:
    """uint32 ``.label`` values -> (uint8 trainIds, number of points whose id is not in the table)."""
    semantic = np.asarray(raw, dtype=np.uint32) & 0xFFFF
    known = np.isin(semantic, np.fromiter(SEMANTICKITTI_TO_TRAIN_ID, dtype=np.uint32))
    return _LUT[semantic], int((~known).sum())
