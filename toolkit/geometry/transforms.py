"""Per-tile rigid transforms of a campaign and their file, ``transforms.json`` (written by lt-align).

A campaign's world coordinates are moved onto the reference campaign's by one 4x4 matrix per
fixed-origin x/y tile (``p_ref = T @ p``); tiles without a matrix stay as they are. lt-align
writes them, lt-occupancy applies them before voxelising.

>>> T = np.eye(4); T[:3, 3] = [0.1, 0.0, 0.0]
>>> tiles = TileTransforms(50.0, (0.0, 0.0), {(0, 0): T})
>>> tiles.apply(np.array([[1.0, 2.0, 3.0], [60.0, 2.0, 3.0]])).round(3).tolist()
[[1.1, 2.0, 3.0], [60.0, 2.0, 3.0]]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.textfiles import load_json

TRANSFORMS_FORMAT = "lt-align-transforms/1"



@dataclass(frozen=True)
class TileTransforms:
    """One campaign's transforms: a 4x4 matrix per aligned tile; other tiles stay as they are."""

    tile_size: float
    tile_origin: tuple
    matrices: dict = field(default_factory=dict)   # (tx, ty) -> (4, 4) array

    def tiles_of(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.asarray(xyz, dtype=np.float64)
        return (np.floor((xyz[:, 0] - self.tile_origin[0]) / self.tile_size).astype(np.int64),
                np.floor((xyz[:, 1] - self.tile_origin[1]) / self.tile_size).astype(np.int64))

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        """Each point moved by the transform of the tile it lies in (identity where none)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        out = xyz.copy()
        if not self.matrices or not len(xyz):
            return out
        tx, ty = self.tiles_of(xyz)
        for (a, b), T in self.matrices.items():
            sel = (tx == a) & (ty == b)
            if sel.any():
                T = np.asarray(T, dtype=np.float64)
                out[sel] = xyz[sel] @ T[:3, :3].T + T[:3, 3]
        return out

    def to_json(self) -> dict:
        return {"tiles": [{"tile": [int(a), int(b)], "matrix": np.asarray(T).tolist()}
                          for (a, b), T in sorted(self.matrices.items())]}


def load_transforms(path) -> tuple[str, dict[str, TileTransforms]]:
    """Read ``transforms.json`` written by lt-align: (reference name, campaign -> TileTransforms)."""
    path = Path(path)
    data = load_json(path, "transforms file", "run lt-align first and pass its transforms.json",
                     "pass the transforms.json written by lt-align")
    if not isinstance(data, dict) or data.get("format") != TRANSFORMS_FORMAT:
        raise InputError(path, f"not an lt-align transforms file (format {data.get('format') if isinstance(data, dict) else None!r})",
                         "pass the transforms.json written by lt-align")
    fix = "pass the transforms.json written by lt-align (rerun lt-align if it was edited)"
    try:
        size = float(data["tile_size"])
        origin = tuple(float(v) for v in data["tile_origin"])
        campaigns = data["campaigns"]
        if not isinstance(campaigns, dict):
            raise TypeError("campaigns")
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, f"tile_size, tile_origin or campaigns missing or malformed ({type(exc).__name__})",
                         fix) from None
    if not (np.isfinite(size) and size > 0) or len(origin) != 2 or not np.isfinite(origin).all():
        raise InputError(path, f"tile_size {size} / tile_origin {list(origin)} are not a positive size and x, y", fix)
    out = {}
    for name, entry in campaigns.items():
        mats = {}
        where = f"{path}: campaigns.{name}"
        tiles = entry.get("tiles") if isinstance(entry, dict) else None
        if not isinstance(tiles, list):
            raise InputError(where, "has no list of tiles", fix)
        for k, t in enumerate(tiles):
            try:
                T = np.asarray(t["matrix"], dtype=np.float64)
                key = tuple(int(v) for v in t["tile"])
                if len(key) != 2:
                    raise ValueError("tile")
            except (KeyError, TypeError, ValueError):
                raise InputError(f"{where}.tiles[{k}]", "needs 'tile' [i, j] and a 4x4 'matrix'", fix) from None
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise InputError(f"{where}.tiles[{k}]", f"tile {list(key)} has no finite 4x4 matrix", fix)
            R = T[:3, :3]
            if (not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
                    or np.linalg.det(R) < 0):
                raise InputError(f"{where}.tiles[{k}]", f"tile {list(key)}'s matrix is not a rigid transform "
                                 "(rotation + translation, last row 0 0 0 1)", fix)
            mats[key] = T
        out[name] = TileTransforms(size, origin, mats)
    return str(data.get("reference")), out
