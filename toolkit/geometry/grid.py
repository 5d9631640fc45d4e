"""The fixed-origin voxel grid and its tiles.

Voxel indices are ``floor((p - origin) / voxel)`` per axis: one grid for every campaign and every
run, whatever the data's extent. Tiles are square columns of ``tile_voxels`` x ``tile_voxels``
voxels in x/y, so a voxel lies in exactly one tile and tiles can be counted independently: the
result is the same for any tile size. Inside a tile a voxel is one packed int64 key::

    key = local_x << 43 | local_y << 23 | (z_index + 2**22)

>>> g = Grid(voxel=0.05, tile=50.0)
>>> ix, iy, iz = g.voxel_indices(np.array([[50.01, -0.01, 1.0]]))
>>> (int(ix[0]), int(iy[0]), int(iz[0])), g.tile_voxels
((1000, -1, 20), 1000)
>>> tx, ty = g.tile_of(ix, iy)
>>> int(tx[0]), int(ty[0])
(1, -1)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..arrays import pack_voxel_keys
from ..errors import InputError

_LOCAL_BITS = 20
_Z_BITS = 23
_Z_OFFSET = 1 << (_Z_BITS - 1)


@dataclass(frozen=True)
class Grid:
    """Voxel size [m], tile edge [m] (a whole number of voxels) and the grid origin (world)."""

    voxel: float = 0.05
    tile: float = 50.0
    origin: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not (self.voxel > 0 and np.isfinite(self.voxel)):
            raise InputError("--voxel-size", f"voxel size {self.voxel!r} must be a positive number of metres", "e.g. 0.05")
        n = self.tile / self.voxel
        if not (self.tile > 0 and abs(n - round(n)) < 1e-6 and round(n) >= 1):
            raise InputError("--tile-size", f"tile size {self.tile} m is not a whole number of {self.voxel} m voxels",
                             f"use a multiple of the voxel size, e.g. {round(max(n, 1)) * self.voxel:g}")
        if round(n) >= (1 << _LOCAL_BITS):
            raise InputError("--tile-size", f"tile of {round(n)} voxels is too large (max {(1 << _LOCAL_BITS) - 1})",
                             "use smaller tiles")
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))

    @property
    def tile_voxels(self) -> int:
        return int(round(self.tile / self.voxel))

    def voxel_indices(self, xyz: np.ndarray):
        xyz = np.asarray(xyz, dtype=np.float64)
        o = self.origin
        return (np.floor((xyz[:, 0] - o[0]) / self.voxel).astype(np.int64),
                np.floor((xyz[:, 1] - o[1]) / self.voxel).astype(np.int64),
                np.floor((xyz[:, 2] - o[2]) / self.voxel).astype(np.int64))

    def tile_of(self, ix: np.ndarray, iy: np.ndarray):
        return ix // self.tile_voxels, iy // self.tile_voxels

    def pack_local(self, ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
        """Packed tile-local keys (a voxel's key is unique within its tile)."""
        n = self.tile_voxels
        z = iz + _Z_OFFSET
        if len(z) and (int(z.min()) < 0 or int(z.max()) >= (1 << _Z_BITS)):
            raise InputError("points", f"heights span more than {(1 << _Z_BITS) * self.voxel / 1000:.0f} km "
                             "of voxels around the grid origin", "set the grid origin near the data (--grid-origin)")
        return pack_voxel_keys(ix % n, iy % n, z, _LOCAL_BITS, _Z_BITS)
