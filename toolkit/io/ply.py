"""PLY point files through Open3D's tensor I/O, into and out of :class:`~toolkit.records.PointCloud`.

Coordinates are kept as float64 (``property double x``), and every other record field becomes one
scalar vertex property under its own name, so CloudCompare and Open3D show them. PLY as Open3D
writes it holds uint8, uint16, int32, float32 and float64 only: other integer fields are stored in
the smallest of those that holds their values exactly (uint32 ids as int32 while they fit, else
float64) and are cast back to their :data:`~toolkit.records.FIELDS` dtype when read. Files are
always written binary: Open3D's ASCII writer prints six significant digits, which would round
UTM coordinates to metres.

Reading checks the header against the file size first (Open3D warns but returns zero-filled points
for a truncated file, and allocates whatever the header claims): a vertex count the file cannot
hold is refused before anything is allocated. PLY colours (``red``/``green``/``blue``) map to the
record's 16-bit colour fields, normals to ``nx``/``ny``/``nz``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import MissingDependencyError, PointFileError
from ..records import FIELDS, PointCloud
from .atomic import atomic_path

_PLY_TYPES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_MAX_HEADER = 1 << 16


def _open3d():
    try:
        import open3d
    except ImportError:
        raise MissingDependencyError("open3d", "PLY reading and writing", "open3d") from None
    return open3d


def _check_header(path: Path) -> int:
    """Validate the PLY header against the file; returns the vertex count."""
    where = str(path)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(_MAX_HEADER)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise PointFileError(where, "not a PLY file (no 'ply' magic or no end_header in the first 64 KiB)",
                             "pass a PLY point file")
    body_start = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements = None, []
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) >= 2:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            try:
                elements.append([parts[1], int(parts[2]), 0, False])
            except ValueError:
                raise PointFileError(where, f"element count {parts[2]!r} is not an integer", "the header is corrupt") from None
        elif parts[0] == "property" and elements:
            if len(parts) >= 2 and parts[1] == "list":
                elements[-1][3] = True
            elif len(parts) == 3 and parts[1] in _PLY_TYPES:
                elements[-1][2] += _PLY_TYPES[parts[1]]
            else:
                raise PointFileError(where, f"unknown PLY property line {line.strip()!r}", "the header is corrupt")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PointFileError(where, f"unknown PLY format {fmt!r}", "the header is corrupt")
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    if vertex is None or vertex[1] < 0:
        raise PointFileError(where, "no vertex element", "pass a PLY point file")
    count = vertex[1]
    available = size - body_start
    if fmt != "ascii":
        needed, fixed = 0, True
        for name, n, record, has_list in elements:
            if has_list:
                fixed = False
                break
            needed += n * record
            if name == "vertex":
                break
        if needed > available or (not fixed and count > available):
            raise PointFileError(where, f"header says {count} vertices but the file holds only {available} bytes of data",
                                 "the file is truncated or its header is wrong; export it again")
    else:
        # One vertex per line; count lines without reading the file at once.
        if count > available // 2:
            raise PointFileError(where, f"header says {count} vertices but {available} bytes cannot hold that many lines",
                                 "the file is truncated or its header is wrong")
        lines_found, last = 0, b"\n"
        with open(path, "rb") as fh:
            fh.seek(body_start)
            while lines_found < count:
                block = fh.read(1 << 22)
                if not block:
                    lines_found += last != b"\n"    # a last line without its newline
                    break
                lines_found += block.count(b"\n")
                last = block[-1:]
        if lines_found < count:
            raise PointFileError(where, f"header says {count} vertices but the file has {lines_found} data lines",
                                 "the file is truncated; export it again")
    return count


def _clean(name: str) -> str:
    return re.sub(r"\W+", "_", name).strip("_") or "field"


def read_ply(path, campaign_id: int | None = None) -> PointCloud:
    """Read a PLY point file into a :class:`PointCloud` (coordinates float64; scalars kept)."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise PointFileError(where, "file not found", "check the path")
    count = _check_header(path)
    o3d = _open3d()
    try:
        pcd = o3d.t.io.read_point_cloud(str(path))
    except Exception as exc:
        raise PointFileError(where, f"Open3D cannot read it ({str(exc).strip().splitlines()[0][:160]})",
                             "the file is corrupt") from None
    attrs = {k: pcd.point[k].numpy() for k in pcd.point}
    if "positions" not in attrs or len(attrs["positions"]) != count:
        got = len(attrs.get("positions", ()))
        raise PointFileError(where, f"header says {count} vertices but {got} were read", "the file is corrupt")
    pos = attrs.pop("positions").astype(np.float64)
    columns = {"x": pos[:, 0], "y": pos[:, 1], "z": pos[:, 2]}
    if "gps_time" not in attrs:
        columns["gps_time"] = np.full(count, np.nan)
    colors = attrs.pop("colors", None)
    if colors is not None:
        if colors.dtype == np.uint8:
            rgb = colors.astype(np.uint16) * 257
        elif colors.dtype == np.uint16:
            rgb = colors
        else:
            rgb = np.round(np.clip(colors.astype(np.float64), 0, 1) * 65535).astype(np.uint16)
        columns.update(red=rgb[:, 0], green=rgb[:, 1], blue=rgb[:, 2])
    normals = attrs.pop("normals", None)
    if normals is not None:
        columns.update(nx=normals[:, 0].astype(np.float32), ny=normals[:, 1].astype(np.float32),
                       nz=normals[:, 2].astype(np.float32))
    for name, values in attrs.items():
        values = values.reshape(count, -1)
        names = [_clean(name)] if values.shape[1] == 1 else [f"{_clean(name)}_{i}" for i in range(values.shape[1])]
        for i, field_name in enumerate(names):
            col = values[:, i]
            if field_name in FIELDS:
                target = np.dtype(FIELDS[field_name].dtype)
                cast = col.astype(target)
                if target.kind in "iu" and not np.array_equal(cast.astype(np.float64), col.astype(np.float64)):
                    raise PointFileError(where, f"property {name!r} holds values that do not fit {target}",
                                         f"store {field_name} as {target}")
                col = cast
            columns[field_name] = col
    cloud = PointCloud.from_fields(**columns)
    if campaign_id is not None and "campaign_id" not in attrs:
        cloud["campaign_id"] = campaign_id
    cloud.check_finite(where)
    return cloud


def _ply_column(name: str, col: np.ndarray, where: str) -> np.ndarray:
    """The column in a dtype Open3D's PLY writer takes, without losing a value."""
    kind, size = col.dtype.kind, col.dtype.itemsize
    if col.dtype in (np.uint8, np.uint16, np.int32, np.float32, np.float64):
        return col
    if kind == "b":
        return col.astype(np.uint8)
    if kind in "iu" and (size < 4 or (len(col) == 0 or (col.min() >= -2 ** 31 and col.max() < 2 ** 31))):
        return col.astype(np.int32)
    if kind in "iu":
        out = col.astype(np.float64)
        if not np.array_equal(out.astype(col.dtype), col):
            raise PointFileError(where, f"field {name!r} ({col.dtype}) has values PLY cannot hold exactly",
                                 "write it to LAS/LAZ instead (extra bytes hold 64-bit integers)")
        return out
    if kind == "f":
        return col.astype(np.float64)
    raise PointFileError(where, f"field {name!r} has dtype {col.dtype} that PLY cannot hold",
                         "cast it to an integer or float type")


def write_ply(path, cloud: PointCloud, overwrite: bool = False) -> Path:
    """Write a :class:`PointCloud` as binary PLY (float64 coordinates, one property per field), atomically."""
    path = Path(path)
    where = str(path)
    cloud.check_finite(where)
    o3d = _open3d()
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(cloud.xyz)))
    for name in cloud.field_names:
        if name in ("x", "y", "z"):
            continue
        col = _ply_column(name, np.ascontiguousarray(cloud[name]), where)
        pcd.point[name] = o3d.core.Tensor(col.reshape(-1, 1))
    with atomic_path(path, overwrite) as tmp:
        if not o3d.t.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False):
            raise PointFileError(where, "Open3D could not write the file", "check the directory is writable")
    return path

