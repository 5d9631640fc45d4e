"""The one point-record type that travels through the pipeline, and the table of its fields.

:class:`PointCloud` wraps a numpy structured array. The core fields (x, y, z as float64 world
coordinates, gps_time, intensity, strip_id, campaign_id) are always there; every stage adds its
results as further named fields (``hist_road`` ... ``hist_void``, ``label``, ``n_views``,
``entropy``, ``v_count``, ...). :data:`FIELDS` says, for each known field, its dtype, what it means
and how it is stored in LAS (a standard dimension or an extra-byte field), so every reader and
writer uses the same schema. Fields read from a file that the table does not know are kept and
written back as extra bytes, so nothing a user brought is dropped.

>>> pc = PointCloud.empty(3)
>>> pc = pc.with_fields(label=np.array([0, 13, 255], dtype=np.uint8))
>>> pc.field_names[:3], int(pc["label"][1])
(('x', 'y', 'z'), 13)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np

from .errors import InputError
from .labels import CITYSCAPES


@dataclass(frozen=True)
class FieldSpec:
    name: str
    dtype: str
    description: str
    las_dimension: str | None = None   # standard LAS dimension name, or None for an extra-byte field
    no_data: int | float | None = None  # the value that means "none" (declared in the LAS extra-bytes VLR)
    short: str | None = None            # LAS extra-byte description (<= 31 bytes); None: shortened description

    @property
    def las_description(self) -> str:
        """The description as LAS stores it: at most 31 bytes (+ NUL), never cut inside a word."""
        return short_description(self.short or self.description)


def short_description(text: str, limit: int = 31) -> str:
    """``text`` cut to ``limit`` bytes at a word boundary, a trailing parenthesis dropped first.

    >>> short_description("number of images whose label was transferred to the point")
    'number of images whose label'
    >>> short_description("votes for traffic light (saturates at 65535)")
    'votes for traffic light'
    """
    text = " ".join(text.split())
    if len(text.encode()) <= limit:
        return text
    if "(" in text:
        head = text[:text.index("(")].rstrip(" ,;:")
        if head and len(head.encode()) <= limit:
            return head
        text = head or text
    words, out = text.split(" "), ""
    for w in words:
        nxt = f"{out} {w}" if out else w
        if len(nxt.encode()) > limit:
            break
        out = nxt
    out = out.rstrip(" ,;:-/")
    return out or text.encode()[:limit].decode(errors="ignore")


CORE_FIELDS = (
    FieldSpec("x", "f8", "world easting [m] (CRS of the manifest)", "x"),
    FieldSpec("y", "f8", "world northing [m]", "y"),
    FieldSpec("z", "f8", "world height [m]", "z"),
    FieldSpec("gps_time", "f8", "time of measurement [s], the trajectory's time base", "gps_time"),
    FieldSpec("intensity", "u2", "return intensity", "intensity"),
    FieldSpec("strip_id", "u2", "scan strip / scanner id (LAS point_source_id)", "point_source_id"),
    FieldSpec("campaign_id", "u2", "index of the campaign in the manifest", short="campaign index (manifest)"),
)

# Standard LAS dimensions we carry through unchanged when a file has them.
PASSTHROUGH_FIELDS = (
    FieldSpec("return_number", "u1", "LAS return number", "return_number"),
    FieldSpec("number_of_returns", "u1", "LAS number of returns", "number_of_returns"),
    FieldSpec("classification", "u1", "LAS (ASPRS) classification", "classification"),
    FieldSpec("scan_angle", "i2", "LAS 1.4 scan angle (0.006 deg units)", "scan_angle"),
    FieldSpec("user_data", "u1", "LAS user data", "user_data"),
    FieldSpec("red", "u2", "colour red", "red"),
    FieldSpec("green", "u2", "colour green", "green"),
    FieldSpec("blue", "u2", "colour blue", "blue"),
    FieldSpec("nir", "u2", "near infrared", "nir"),
)

HIST_FIELDS = tuple(FieldSpec(name, "u2", f"votes for {cls} (saturates at 65535)")
                    for name, cls in zip(CITYSCAPES.field_names, CITYSCAPES.names))

SOFT_HIST_FIELDS = tuple(FieldSpec("p" + name, "f4", f"summed probability of {cls} (lt-transfer --soft)",
                                   short=f"probability sum, {cls}")
                         for name, cls in zip(CITYSCAPES.field_names, CITYSCAPES.names))

RESULT_FIELDS = HIST_FIELDS + SOFT_HIST_FIELDS + (
    FieldSpec("n_views", "u2", "number of images whose label was transferred to the point",
              short="images that voted for the point"),
    FieldSpec("label", "u1", "majority trainId (255 = void / never seen)", no_data=255,
              short="majority Cityscapes trainId"),
    FieldSpec("entropy", "f4", "Shannon entropy of the normalised histogram [bits]", short="label entropy [bits]"),
    FieldSpec("never_seen", "u1", "1 if no image ever saw the point", short="1 = no image saw the point"),
    FieldSpec("gt_label", "u1", "ground-truth trainId (255 = void / unknown)", no_data=255,
              short="ground-truth trainId"),
    FieldSpec("gt_instance", "u4", "ground-truth object instance id (0 = stuff)", short="ground-truth instance id"),
    FieldSpec("v_count", "u2", "number of distinct campaigns that measured the point's voxel",
              short="campaigns that saw the voxel"),
    FieldSpec("v_norm", "f4", "v_count / number of campaigns, 0 (dynamic) .. 1 (static)",
              short="v_count / campaigns, 0..1"),
    FieldSpec("cluster", "u2", "histogram k-means cluster id (65535 = no votes)", no_data=65535,
              short="histogram k-means cluster id"),
    FieldSpec("clean_label", "u1", "label after cleaning (255 = removed)", no_data=255,
              short="trainId after cleaning"),
    FieldSpec("keep", "u1", "1 if the point survives cleaning", short="1 = kept by cleaning"),
    FieldSpec("clean_action", "u1", "0 keep, 1 flipped, 2 removed", short="0 keep, 1 flipped, 2 removed"),
    FieldSpec("train_label", "u1", "final training label, trainId (255 = ignore: removed / void)", no_data=255,
              short="training trainId"),
)

# Per-point sensor attributes some readers provide (stored as extra bytes).
SENSOR_FIELDS = (
    FieldSpec("ring", "u1", "laser beam / ring index of a multi-beam scanner (nuScenes, KITTI raw)",
              short="laser ring / beam index"),
)

FIELDS: Mapping[str, FieldSpec] = {f.name: f for f in CORE_FIELDS + PASSTHROUGH_FIELDS + RESULT_FIELDS + SENSOR_FIELDS}
CORE_DTYPE = np.dtype([(f.name, f.dtype) for f in CORE_FIELDS])


def field_dtype(name: str, default: str | np.dtype | None = None) -> np.dtype:
    if name in FIELDS:
        return np.dtype(FIELDS[name].dtype)
    if default is None:
        raise InputError(name, "unknown point field and no dtype given", "pass an array with the dtype you want")
    return np.dtype(default)


def _check_fits(key: str, values: np.ndarray, target: np.dtype) -> None:
    """Refuse values an integer field cannot hold (numpy would wrap 300 to 44 in a uint8 silently)."""
    if target.kind not in "iu" or values.dtype.kind not in "iuf" or values.size == 0:
        return
    info = np.iinfo(target)
    lo, hi = values.min(), values.max()
    if values.dtype.kind == "f" and not (np.isfinite(lo) and np.isfinite(hi)):
        raise InputError("point record", f"field {key!r} ({target}) got non-finite values",
                             "replace NaN/inf by a valid value first")
    if lo < info.min or hi > info.max:
        raise InputError("point record", f"field {key!r} holds {lo}..{hi}, outside {target}'s {info.min}..{info.max}",
                         "clip or saturate the values first (see toolkit.histogram for votes)")


class PointCloud:
    """A block of points as one numpy structured array.

    Indexing by a field name returns that column (a view); indexing by a mask, slice or index
    array returns a new :class:`PointCloud`. Fields are added with :meth:`with_fields`, which
    rebuilds the array (structured arrays cannot grow in place).
    """

    __slots__ = ("data",)

    def __init__(self, data: np.ndarray):
        if data.dtype.names is None:
            raise TypeError("PointCloud needs a structured array")
        missing = [n for n in CORE_DTYPE.names if n not in data.dtype.names]
        if missing:
            raise InputError("point record", f"missing core fields {missing}", "build it with PointCloud.from_fields")
        self.data = data

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def empty(cls, n: int = 0, extra: Iterable[tuple[str, str]] = ()) -> "PointCloud":
        dtype = np.dtype(CORE_DTYPE.descr + [(n_, np.dtype(d).str) for n_, d in extra])
        return cls(np.zeros(n, dtype=dtype))

    @classmethod
    def from_fields(cls, **columns: np.ndarray) -> "PointCloud":
        """Build from columns; x, y, z are required, other core fields default to 0."""
        for key in ("x", "y", "z"):
            if key not in columns:
                raise InputError("point record", f"column {key!r} is required", "pass x, y and z")
        n = len(np.asarray(columns["x"]))
        extra = [(k, np.asarray(v).dtype if k not in FIELDS else FIELDS[k].dtype)
                 for k, v in columns.items() if k not in CORE_DTYPE.names]
        pc = cls.empty(n, extra)
        for key, values in columns.items():
            values = np.asarray(values)
            if len(values) != n:
                raise InputError("point record", f"column {key!r} has {len(values)} values, x has {n}",
                                 "give every column one value per point")
            _check_fits(key, values, pc.data.dtype[key])
            pc.data[key] = values
        return pc

    @classmethod
    def concatenate(cls, clouds: Iterable["PointCloud"]) -> "PointCloud":
        clouds = list(clouds)
        if not clouds:
            return cls.empty(0)
        names = clouds[0].field_names
        for c in clouds[1:]:
            if c.field_names != names:
                raise InputError("point record", "cannot concatenate clouds with different fields",
                                 "add the same fields to every part first")
        return cls(np.concatenate([c.data for c in clouds]))

    # -- access ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, key):
        if isinstance(key, str):
            return self.data[key]
        return PointCloud(np.atleast_1d(self.data[key]))

    def __setitem__(self, key: str, values) -> None:
        if key not in self.data.dtype.names:
            raise KeyError(f"no field {key!r}; add it with with_fields()")
        self.data[key] = values

    def __contains__(self, name: str) -> bool:
        return name in self.data.dtype.names

    def __repr__(self) -> str:
        return f"PointCloud({len(self)} points, fields={list(self.field_names)})"

    @property
    def field_names(self) -> tuple[str, ...]:
        return self.data.dtype.names

    @property
    def xyz(self) -> np.ndarray:
        """(n, 3) float64 copy of the coordinates."""
        return np.stack([self.data["x"], self.data["y"], self.data["z"]], axis=1)

    def histogram(self) -> np.ndarray:
        """(n, 20) uint16 label histogram assembled from the ``hist_*`` fields."""
        names = CITYSCAPES.field_names
        missing = [n for n in names if n not in self]
        if missing:
            raise InputError("point record", f"no label histogram (missing {missing[0]} ...)",
                             "run lt-transfer first")
        # one pass over the records (a strided view of the 20 fields, then one copy) instead of
        # 20 passes with np.stack: the same array, about 10x faster on wide LAS records
        from numpy.lib.recfunctions import structured_to_unstructured
        return structured_to_unstructured(self.data[list(names)]).copy()

    # -- modification ---------------------------------------------------------------------------
    def with_fields(self, **columns: np.ndarray) -> "PointCloud":
        """New cloud with fields added or replaced (dtype from :data:`FIELDS` where known)."""
        n = len(self)
        new = []
        retyped = {}
        for key, values in columns.items():
            values = np.asarray(values)
            if values.shape[:1] != (n,):
                raise InputError("point record", f"field {key!r} has shape {values.shape}, need ({n},)",
                                 "give one value per point")
            if key not in self.data.dtype.names:
                new.append((key, field_dtype(key, values.dtype).str))
            elif key in FIELDS and self.data.dtype[key] != field_dtype(key):
                # An input field of a known name but the wrong type (hist_road as float, label as
                # int32) is replaced with the field's own type, never kept as it came.
                retyped[key] = field_dtype(key).str
        if new or retyped:
            descr = [(name, retyped.get(name, self.data.dtype[name].str)) for name in self.data.dtype.names]
            out = np.zeros(n, dtype=np.dtype(descr + new))
            for name in self.data.dtype.names:
                if name not in retyped:
                    out[name] = self.data[name]
        else:
            out = self.data.copy()
        for key, values in columns.items():
            values = np.asarray(values)
            _check_fits(key, values, out.dtype[key])
            out[key] = values
        return PointCloud(out)

    def with_histogram(self, hist: np.ndarray) -> "PointCloud":
        hist = np.asarray(hist)
        return self.with_fields(**{name: hist[:, i] for i, name in enumerate(CITYSCAPES.field_names)})

    def drop_fields(self, *names: str) -> "PointCloud":
        keep = [n for n in self.field_names if n not in names]
        missing = set(CORE_DTYPE.names) - set(keep)
        if missing:
            raise InputError("point record", f"cannot drop core fields {sorted(missing)}", "")
        out = np.zeros(len(self), dtype=np.dtype([(n, self.data.dtype[n]) for n in keep]))
        for n in keep:
            out[n] = self.data[n]
        return PointCloud(out)

    def check_finite(self, where: str, fields: Iterable[str] = ("x", "y", "z")) -> None:
        """Raise a clear :class:`InputError` if any of ``fields`` holds NaN or infinity."""
        for name in fields:
            col = self.data[name]
            if col.dtype.kind == "f":
                bad = ~np.isfinite(col)
                if bad.any():
                    first = int(np.flatnonzero(bad)[0])
                    raise InputError(where, f"{int(bad.sum())} point(s) have a non-finite {name} "
                                     f"(first at index {first})",
                                     "remove or repair those points (e.g. pdal filters.expression)")
