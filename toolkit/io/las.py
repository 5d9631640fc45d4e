"""LAS / LAZ 1.4 reading and writing through laspy (+ lazrs), streamed in chunks.

Reading is careful: the header is checked against the file before any point is decoded, so a
header whose point count the file cannot hold, a truncated point block, an undecodable
compressor or a count that disagrees with the data is refused with one clear line — memory stays
bounded by one chunk whatever the header claims.

Writing produces LAS 1.4 (point format 6, 7 with colour, 8 with NIR); every non-standard field
of the :class:`~toolkit.records.PointCloud` becomes one scalar extra-byte field (PDAL, laspy and
CloudCompare show them by name). Writes go to a temporary name and are renamed when complete.
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import PointFileError
from ..labels import ASPRS
from ..records import CORE_DTYPE, FIELDS, PASSTHROUGH_FIELDS, PointCloud, short_description
from .atomic import atomic_path

DEFAULT_CHUNK = 1_000_000
_LAZ_POINTWISE = 1        # LASzip 1.x unchunked ('pointwise') compression
_LAZ_LAYERED = 3   # LASzip compressor id of layered chunked compression (point formats 6-10)
_EXTRA_TYPES = {"u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4", "f8"}


def _laspy():
    import laspy
    return laspy


@dataclass(frozen=True)
class LasSummary:
    """What a LAS/LAZ header (plus a scan for time and field ranges, when asked) says."""

    path: str
    version: str
    point_format: int
    point_count: int
    compressed: bool
    bounds_min: tuple
    bounds_max: tuple
    scales: tuple
    offsets: tuple
    standard_fields: tuple
    extra_fields: tuple
    crs: str | None
    vlr_count: int
    time_span: tuple | None = None
    non_finite_times: int = 0
    field_ranges: dict = field(default_factory=dict)


class LasSource:
    """An opened LAS/LAZ file: header parsed and validated, points not yet read.

    Typical use: ``for chunk in LasSource("strip.laz").chunks(500_000): ...``
    """

    def __init__(self, path, campaign_id: int | None = None):
        self.path = Path(path)
        self.campaign_id = campaign_id
        where = str(self.path)
        if not self.path.is_file():
            from .names import missing_reason
            reason = missing_reason(self.path)
            raise PointFileError(where, "file not found" if reason == "not found" else reason,
                                 "check the path" if reason == "not found" else "point at the real file")
        size = self.path.stat().st_size
        with open(self.path, "rb") as fh:
            head = fh.read(375)
        if len(head) < 227 or head[:4] != b"LASF":
            raise PointFileError(where, "not a LAS/LAZ file (no 'LASF' signature or header too short)",
                                 "pass a LAS 1.0-1.4 or LAZ file")
        _check_raw_header(head, size, where)
        laspy = _laspy()
        try:
            with laspy.open(str(self.path), read_evlrs=False) as reader:
                self.header = reader.header
        except Exception as exc:  # laspy raises many types for broken headers
            raise PointFileError(where, f"unreadable LAS header ({_short(exc)})",
                                 "the file is corrupt; re-export it from the source software") from None
        h = self.header
        self.point_count = int(h.point_count)
        self.compressed = bool(h.are_points_compressed)
        self.record_size = int(h.point_format.size)
        scales, offsets = np.asarray(h.scales, dtype=np.float64), np.asarray(h.offsets, dtype=np.float64)
        if not (np.isfinite(scales).all() and np.isfinite(offsets).all()) or (scales == 0).any():
            # Coordinates are integers times scale plus offset: a non-finite or zero scale makes
            # every coordinate NaN/inf or zero, so refuse here rather than per point.
            raise PointFileError(where, f"header scale {scales.tolist()} / offset {offsets.tolist()} is not finite "
                                 "and non-zero: coordinates would be NaN, infinite or all equal",
                                 "repair the header (e.g. pdal translate)")
        data_start = int(h.offset_to_point_data)
        evlr_start = int(getattr(h, "start_of_first_evlr", 0) or 0)
        # Point data ends where the first EVLR (1.4) or the internal waveform block (1.3) begins.
        wave_start = int(getattr(h, "start_of_waveform_data_packet_record", 0) or 0)
        ends = [size]
        if evlr_start > data_start and int(getattr(h, "number_of_evlrs", 0) or 0) > 0:
            ends.append(evlr_start)
        if wave_start > data_start:
            ends.append(wave_start)
        data_end = min(ends)
        if data_start > size:
            raise PointFileError(where, f"header puts point data at byte {data_start} but the file has {size} bytes",
                                 "the file is truncated; copy it again")
        available = max(0, data_end - data_start)
        if not self.compressed:
            needed = self.point_count * self.record_size
            if needed > available:
                holds = available // self.record_size
                raise PointFileError(where, f"header says {self.point_count} points ({needed} bytes) but the "
                                     f"point block holds only {holds} ({available} bytes): truncated or wrong count",
                                     "copy the file again or repair its header (e.g. pdal translate)")
            spare = available - needed
            # Whole spare records after the points (up to the file's end or the first EVLR) mean the
            # header's count is smaller than the data: reading it would silently drop points.
            if spare >= self.record_size:
                raise PointFileError(where, f"header says {self.point_count} points but the point block holds "
                                     f"{available // self.record_size}: the header's point count disagrees with the data",
                                     "repair the header (e.g. pdal translate or lasinfo -repair)")
        else:
            self._check_chunk_table(data_start, data_end)
        self._check_extra_dims()

    def _check_chunk_table(self, data_start: int, data_end: int) -> None:
        """Check the LAZ chunk table against the header before decoding anything.

        A LAZ point block starts with the byte offset of its chunk table; the table lists each
        chunk's compressed size (and, for variable-size chunks, its point count). A truncated
        file loses the table, a corrupt one has sizes that do not add up, and a header count
        that disagrees with the data needs a different number of chunks. Within the last chunk,
        point formats 6-10 (layered compression) store the chunk's count, so the total is exact;
        for formats 0-5 a count larger than the data fails while decoding (see :meth:`chunks`)
        and a count smaller by less than one chunk (50 000 points) cannot be seen without
        decoding past it, so those files read as many points as the header says.
        """
        where = str(self.path)
        vlr_data = next((v.record_data for v in self.header.vlrs
                         if getattr(v, "record_id", None) == 22204 and hasattr(v, "record_data")), None)
        if vlr_data is None:
            raise PointFileError(where, "compressed points but no LASzip VLR", "the file is corrupt; re-export it")
        compressor = int.from_bytes(bytes(vlr_data)[:2], "little") if len(vlr_data) >= 2 else -1
        if compressor == _LAZ_POINTWISE:
            raise PointFileError(where, "an old unchunked LAZ (LASzip compressor 1, 'pointwise', as LASzip 1.2r0 "
                                 "wrote it) that the LAZ reader (lazrs) does not support",
                                 "convert it to chunked LAZ or LAS first: `laszip -i IN.laz -o OUT.laz` "
                                 "or `pdal translate IN.laz OUT.las`")
        import lazrs
        try:
            laz_vlr = lazrs.LazVlr(bytes(vlr_data))
        except Exception as exc:
            raise PointFileError(where, f"unreadable LASzip VLR ({_short(exc)})", "the file is corrupt") from None
        # Regular data compresses to a few bytes per thousand points, so bytes per point bound
        # nothing; but every chunk starts with one raw point record, which bounds the chunk count.
        if not laz_vlr.uses_variable_size_chunks():
            per = int(laz_vlr.chunk_size())
            most = (max(0, data_end - data_start - 8) // max(self.record_size, 1) + 1) * per
            if self.point_count > most:
                raise PointFileError(where, f"header claims {self.point_count} points but {data_end - data_start} "
                                     f"compressed bytes hold at most {most}: the count cannot be right",
                                     "the file is truncated or corrupt")
        with open(self.path, "rb") as fh:
            fh.seek(data_start)
            raw = fh.read(8)
            if len(raw) < 8:
                raise PointFileError(where, "the compressed point block is missing", "the file is truncated; copy it again")
            table_at = int.from_bytes(raw, "little", signed=True)
            if table_at == -1:
                return  # written by a streaming writer without a table; decoding checks the count
            if not data_start + 8 <= table_at <= data_end - 8:
                raise PointFileError(where, f"LAZ chunk table offset {table_at} lies outside the point block "
                                     f"({data_start}..{data_end})", "the file is truncated or corrupt; copy it again")
            fh.seek(table_at)
            version, n_chunks = np.frombuffer(fh.read(8), dtype="<u4")
            # Every chunk holds at least one byte of compressed data: bounds what the table may claim
            # before lazrs allocates for it.
            if int(n_chunks) > table_at - data_start - 8 or version != 0:
                raise PointFileError(where, f"LAZ chunk table (version {int(version)}, {int(n_chunks)} chunks) "
                                     "is corrupt", "the file is corrupt; re-export it")
            fh.seek(data_start)
            try:
                table = lazrs.read_chunk_table(fh, laz_vlr)
            except Exception as exc:
                raise PointFileError(where, f"unreadable LAZ chunk table ({_short(exc)})", "the file is corrupt") from None
        if table is None:
            return
        sizes = np.array([c[1] for c in table], dtype=np.int64)
        counts = np.array([c[0] for c in table], dtype=np.int64)
        if int(sizes.sum()) != table_at - data_start - 8 or (sizes <= 0).any():
            raise PointFileError(where, f"LAZ chunk sizes add up to {int(sizes.sum())} bytes but the compressed "
                                 f"block has {table_at - data_start - 8}", "the file is corrupt; re-export it")
        if laz_vlr.uses_variable_size_chunks():
            if int(counts.sum()) != self.point_count:
                raise PointFileError(where, f"header says {self.point_count} points but the LAZ chunks hold "
                                     f"{int(counts.sum())}: the header's point count disagrees with the data",
                                     "repair the header (e.g. pdal translate)")
        else:
            per = int(laz_vlr.chunk_size())
            expected = -(-self.point_count // per)
            if len(table) != expected:
                lo, hi = max(0, (len(table) - 1) * per + 1), len(table) * per
                raise PointFileError(where, f"header says {self.point_count} points but the LAZ data has "
                                     f"{len(table)} chunk(s) of {per} ({lo}..{hi} points): the header's point count "
                                     "disagrees with the data", "repair the header (e.g. pdal translate)")
            compressor = int.from_bytes(bytes(vlr_data)[:2], "little")
            if compressor == _LAZ_LAYERED and len(table):
                # Layered chunks (point formats 6-10) store their point count right after the
                # chunk's first, raw record: the last chunk tells the exact total.
                with open(self.path, "rb") as fh:
                    fh.seek(data_start + 8 + int(sizes[:-1].sum()) + self.record_size)
                    raw = fh.read(4)
                in_last = int.from_bytes(raw, "little") if len(raw) == 4 else -1
                total = (len(table) - 1) * per + in_last
                if in_last != self.point_count - (len(table) - 1) * per:
                    raise PointFileError(where, f"header says {self.point_count} points but the LAZ chunks hold "
                                         f"{total}: the header's point count disagrees with the data",
                                         "repair the header (e.g. pdal translate)")

    def _check_extra_dims(self) -> None:
        """Map each extra-byte dimension to record field names, unique and valid identifiers.

        ``campaign_id`` fills the core field; an array dimension (e.g. 3 x float) becomes one
        field per element (``name_0``, ``name_1``, ...); a name that clashes with a core or
        standard field, or with another extra dimension after cleaning, gets a numeric suffix
        so nothing the file holds is dropped or overwritten.
        """
        self.extra_names = []
        self._extra_map = []          # (dimension name, element index or None, field name, dtype)
        dims = set(self.header.point_format.dimension_names)
        taken = set(CORE_DTYPE.names) | {f.name for f in PASSTHROUGH_FIELDS if f.las_dimension in dims}

        def unique(name: str) -> str:
            out, k = name, 2
            while out in taken:
                out, k = f"{name}_{k}", k + 1
            taken.add(out)
            return out

        for dim in self.header.point_format.extra_dimensions:
            self.extra_names.append(dim.name)
            if dim.name == "campaign_id" and dim.num_elements == 1:
                continue
            base = np.dtype(dim.dtype).base if dim.dtype is not None else np.dtype("u1")
            scaled = dim.scales is not None or dim.offsets is not None
            kind = "f8" if scaled else base.str
            if dim.num_elements > 1:
                for i in range(dim.num_elements):
                    self._extra_map.append((dim.name, i, unique(f"{_clean(dim.name)}_{i}"), kind))
            else:
                self._extra_map.append((dim.name, None, unique(_clean(dim.name)), kind))

    # -- reading --------------------------------------------------------------------------------
    def chunks(self, chunk_size: int = DEFAULT_CHUNK, start: int = 0, stop: int | None = None) -> Iterator[PointCloud]:
        """Yield the points as :class:`PointCloud` blocks of at most ``chunk_size`` points.

        ``start`` / ``stop``: only the points [start, stop) (a LAZ reader seeks to the LASzip
        chunk holding ``start`` and decodes from there, not from the file's beginning).
        """
        where = str(self.path)

        def cloud_of(rec) -> PointCloud:
            cloud = self._to_cloud(rec)
            cloud.check_finite(where)   # a huge scale can still overflow to inf
            return cloud

        yield from self._blocks(chunk_size, start, stop, cloud_of)

    def coordinates(self, chunk_size: int = DEFAULT_CHUNK, start: int = 0, stop: int | None = None,
                    xyz: bool = True) -> Iterator[tuple[np.ndarray | None, np.ndarray]]:
        """Yield ``(xyz (n, 3) float64 or None, gps_time (n,))`` blocks of the points [start, stop).

        The same values as :meth:`chunks` (NaN times where the format has none), for passes that
        need only where and when: layered LAZ (formats 6-10) then decodes only those layers, about
        twice as fast, and no full record is built.
        """
        laspy = _laspy()
        where = str(self.path)
        sel = laspy.DecompressionSelection.XY_RETURNS_CHANNEL | laspy.DecompressionSelection.GPS_TIME
        if xyz:
            sel |= laspy.DecompressionSelection.Z
        has_time = "gps_time" in set(self.header.point_format.dimension_names)

        def where_and_when(rec):
            t = np.asarray(rec.gps_time, dtype=np.float64) if has_time else np.full(len(rec), np.nan)
            pts = None
            if xyz:
                with np.errstate(over="ignore", invalid="ignore"):
                    pts = np.stack([np.asarray(rec.x), np.asarray(rec.y), np.asarray(rec.z)], axis=1)
                if not np.isfinite(pts).all():
                    raise PointFileError(where, "non-finite coordinates (the header's scale overflows)",
                                         "remove or repair those points (e.g. pdal filters.expression)")
            return pts, t

        yield from self._blocks(chunk_size, start, stop, where_and_when, decompression_selection=sel)

    def _blocks(self, chunk_size: int, start: int, stop: int | None, convert, **open_options) -> Iterator:
        """``convert(records)`` of each block of at most ``chunk_size`` points in [start, stop): the one
        read loop of :meth:`chunks` and :meth:`coordinates`, with its error lines (a block that does
        not decode, a failure while converting, fewer points than the header says)."""
        laspy = _laspy()
        where = str(self.path)
        stop = self.point_count if stop is None else min(int(stop), self.point_count)
        start = min(max(int(start), 0), stop)
        seen = 0
        try:
            with laspy.open(str(self.path), read_evlrs=False, **open_options) as reader:
                if start:
                    reader.seek(start)
                while seen < stop - start:
                    n = min(chunk_size, stop - start - seen)
                    try:
                        rec = reader.read_points(n)
                    except Exception as exc:
                        raise PointFileError(where, f"cannot decode points {start + seen}..{start + seen + n} "
                                             f"({_short(exc)})",
                                             "the point data is corrupt or its compressor is not supported "
                                             "(LAZ needs lazrs: pip install lazrs)") from None
                    if len(rec) == 0:
                        break
                    seen += len(rec)
                    yield convert(rec)
        except PointFileError:
            raise
        except Exception as exc:
            raise PointFileError(where, f"read failed after {start + seen} points ({_short(exc)})",
                                 "the file is corrupt or truncated") from None
        if seen != stop - start:
            raise PointFileError(where, f"header says {self.point_count} points but only {start + seen} could be "
                                 "decoded", "the file is truncated; copy it again or repair its header")

    def read(self, max_points: int | None = None) -> PointCloud:
        """All points as one cloud (refuses files larger than ``max_points``)."""
        if max_points is not None and self.point_count > max_points:
            raise PointFileError(str(self.path), f"{self.point_count} points exceed the limit of {max_points}",
                                 "stream it with chunks() or raise the limit")
        parts = list(self.chunks())
        if not parts:
            return PointCloud.empty(0, self._extra_descr())
        return PointCloud.concatenate(parts)

    def _extra_descr(self) -> list[tuple[str, str]]:
        dims = set(self.header.point_format.dimension_names)
        out = [(f.name, f.dtype) for f in PASSTHROUGH_FIELDS if f.las_dimension in dims]
        return out + [(name, kind) for _, _, name, kind in self._extra_map]

    def _to_cloud(self, rec) -> PointCloud:
        n = len(rec)
        pc = PointCloud.empty(n, self._extra_descr())
        d = pc.data
        with np.errstate(over="ignore", invalid="ignore"):   # overflow is reported by check_finite
            d["x"], d["y"], d["z"] = rec.x, rec.y, rec.z
        dims = set(self.header.point_format.dimension_names)
        d["gps_time"] = rec.gps_time if "gps_time" in dims else np.nan
        d["intensity"] = rec.intensity
        d["strip_id"] = rec.point_source_id
        if "campaign_id" in self.extra_names and all(m[0] != "campaign_id" for m in self._extra_map):
            d["campaign_id"] = rec["campaign_id"]
        elif self.campaign_id is not None:
            d["campaign_id"] = self.campaign_id
        for f in PASSTHROUGH_FIELDS:
            if f.las_dimension in dims:
                d[f.name] = rec[f.las_dimension]
        for dim_name, element, name, _ in self._extra_map:
            values = np.asarray(rec[dim_name])
            d[name] = values if element is None else values[:, element]
        return pc

    @property
    def crs(self):
        """The file's CRS as a ``pyproj.CRS`` (WKT or GeoTIFF VLRs), or None when it has none."""
        try:
            return self.header.parse_crs()
        except Exception:
            return None

    def summary(self, scan: bool = False) -> LasSummary:
        """Header facts; with ``scan`` also the time span and per-extra-field ranges (reads all points)."""
        h = self.header
        fmt = h.point_format
        crs = None
        try:
            parsed = h.parse_crs()
            if parsed is not None:
                epsg = parsed.to_epsg()
                crs = f"EPSG:{epsg}" if epsg else parsed.name
        except Exception:
            crs = None
        time_span, non_finite, ranges = None, 0, {}
        if scan:
            tmin, tmax = np.inf, -np.inf
            for chunk in self.chunks():
                t = chunk["gps_time"]
                fin = np.isfinite(t)
                non_finite += int((~fin).sum())
                if fin.any():
                    tmin, tmax = min(tmin, float(t[fin].min())), max(tmax, float(t[fin].max()))
                for name in chunk.field_names:
                    if name in CORE_DTYPE.names:
                        continue
                    col = chunk[name]
                    lo, hi = (float(np.nanmin(col)), float(np.nanmax(col))) if len(col) else (np.nan, np.nan)
                    if name in ranges:
                        lo, hi = min(lo, ranges[name][0]), max(hi, ranges[name][1])
                    ranges[name] = (lo, hi)
            time_span = (tmin, tmax) if np.isfinite(tmin) else None
        return LasSummary(
            path=str(self.path), version=f"{h.version.major}.{h.version.minor}", point_format=fmt.id,
            point_count=self.point_count, compressed=self.compressed,
            bounds_min=tuple(float(v) for v in h.mins), bounds_max=tuple(float(v) for v in h.maxs),
            scales=tuple(float(v) for v in h.scales), offsets=tuple(float(v) for v in h.offsets),
            standard_fields=tuple(fmt.standard_dimension_names), extra_fields=tuple(self.extra_names),
            crs=crs, vlr_count=len(h.vlrs), time_span=time_span, non_finite_times=non_finite, field_ranges=ranges)


_VLR_HEADER_BYTES = 54


def _check_raw_header(head: bytes, size: int, where: str) -> None:
    """Check the fixed LAS header fields that bound what laspy will read, before laspy reads.

    laspy trusts the VLR count and reads that many VLR headers even past the end of the file, so
    random bytes after a 'LASF' signature can keep it busy for hours; every count and offset is
    checked against the file size here (LAS 1.4 R15, table 3: header size at byte 94, offset to
    point data at 96, number of VLRs at 100, point format at 104).
    """
    major, minor = head[24], head[25]
    header_size, data_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
    point_format = head[104] & 0x3F      # bits 6-7 flag LAZ compression
    problem = None
    if major != 1 or minor > 4:
        problem = f"LAS version {major}.{minor} is not 1.0-1.4"
    elif not 227 <= header_size <= size:
        problem = f"header size {header_size} is impossible (file has {size} bytes)"
    elif not header_size <= data_offset <= size:
        problem = f"offset to point data {data_offset} lies outside {header_size}..{size}"
    elif n_vlrs * _VLR_HEADER_BYTES > data_offset - header_size:
        problem = (f"header lists {n_vlrs} VLRs but only {data_offset - header_size} bytes lie between "
                   "header and points")
    elif point_format > 10:
        problem = f"point format {point_format} does not exist"
    if problem:
        raise PointFileError(where, f"corrupt LAS header: {problem}",
                             "the file is damaged or not LAS; copy or export it again")


def read_points(path, campaign_id: int | None = None, max_points: int | None = None) -> PointCloud:
    """Read a whole LAS/LAZ file (validated; see :class:`LasSource`)."""
    return LasSource(path, campaign_id).read(max_points)


class LasWriter:
    """Stream :class:`PointCloud` chunks into a LAS/LAZ 1.4 file, atomically.

    The layout (point format, extra bytes) is fixed by the first chunk's fields; every later
    chunk must have the same fields. ``.laz`` compresses with lazrs. On error nothing appears
    under the final name.
    """

    def __init__(self, path, overwrite: bool = False, offset=None, scale: float = 0.001,
                 epsg: int | None = None, fields: tuple[str, ...] | None = None, creation_date=None,
                 crs=None, classification_from: str | None = None):
        self.path = Path(path)
        # crs: EPSG code, "EPSG:n", WKT or a pyproj.CRS (e.g. LasSource(src).crs); epsg is the old spelling.
        self.crs = crs if crs is not None else epsg
        # classification_from: a trainId field (label, clean_label, train_label) whose classes become
        # the LAS `classification` through the Cityscapes -> ASPRS table (toolkit/asprs_classes.csv).
        self.classification_from = classification_from
        self.creation_date = creation_date   # datetime.date for the header (default: today)
        self.overwrite = overwrite
        self.offset = offset
        self.scale = scale
        self.epsg = epsg
        self.fields = fields
        self._ctx = None
        self._writer = None
        self._names = None
        self.count = 0

    def __enter__(self) -> "LasWriter":
        self._ctx = atomic_path(self.path, self.overwrite)
        self._tmp = self._ctx.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                if self._writer is None:
                    self._open(PointCloud.empty(0))
                try:
                    self._writer.close()
                except (OSError, PointFileError):
                    raise
                except Exception as write_exc:
                    raise _write_failure(self.path, self._tmp, write_exc) from None
            except BaseException as close_exc:
                # Finishing the file failed: discard the temporary file, keep what was there.
                self._ctx.__exit__(type(close_exc), close_exc, close_exc.__traceback__)
                raise
            self._ctx.__exit__(None, None, None)
            return False
        try:
            if self._writer is not None:
                self._writer.close()
        except Exception:
            pass  # the block's own exception is the one to report
        finally:
            self._ctx.__exit__(exc_type, exc, tb)
        return False

    def _open(self, chunk: PointCloud) -> None:
        laspy = _laspy()
        names = chunk.field_names if self.fields is None else tuple(self.fields)
        std = {f.name: f.las_dimension for f in PASSTHROUGH_FIELDS}
        fmt_id = 6
        if {"red", "green", "blue"} <= set(names):
            fmt_id = 7
        if fmt_id == 7 and "nir" in names:
            fmt_id = 8
        header = laspy.LasHeader(point_format=fmt_id, version="1.4")
        if self.creation_date is not None:
            header.creation_date = self.creation_date
        elif os.environ.get("SOURCE_DATE_EPOCH", "").isdigit():
            # Reproducible outputs (the reproducible-builds convention): a resumed pipeline run
            # stamps the same date as the run it continues.
            import datetime
            header.creation_date = datetime.datetime.fromtimestamp(
                int(os.environ["SOURCE_DATE_EPOCH"]), datetime.timezone.utc).date()
        if self.offset is None:
            if len(chunk):
                offset = np.floor(np.array([chunk["x"].min(), chunk["y"].min(), chunk["z"].min()]))
            else:
                offset = np.zeros(3)
        else:
            offset = np.asarray(self.offset, dtype=np.float64)
        header.offsets = offset
        header.scales = np.array([self.scale] * 3)
        fmt_dims = set(header.point_format.dimension_names)
        extras = []
        self._std = []
        for name in names:
            if name in CORE_DTYPE.names and name != "campaign_id":
                continue
            if name in std and std[name] in fmt_dims:
                self._std.append(name)
                continue
            dt = np.dtype(chunk.data.dtype[name]) if name in chunk.field_names else np.dtype(FIELDS[name].dtype)
            kind = dt.str.lstrip("<>|=")
            if dt.kind == "b":
                kind = "u1"
            if kind not in _EXTRA_TYPES:
                raise PointFileError(str(self.path), f"field {name!r} has dtype {dt} that LAS extra bytes cannot hold",
                                     "cast it to an integer or float type")
            spec = FIELDS.get(name)
            desc = spec.las_description if spec else short_description(name)
            no_data = None
            if spec is not None and spec.no_data is not None and np.dtype(kind) == np.dtype(spec.dtype):
                no_data = [spec.no_data]   # declared in the descriptor (options bit 0), LAS 1.4 R15 table 24
            extras.append(laspy.ExtraBytesParams(name=name, type=np.dtype(kind), description=desc, no_data=no_data))
        if extras:
            header.add_extra_dims(extras)
        if self.crs is not None:
            _add_crs(header, self.crs, str(self.path))
        self._extras = [e.name for e in extras]
        self._names = names
        self._header = header
        compress = self.path.suffix.lower() == ".laz"
        self._writer = laspy.open(str(self._tmp), mode="w", header=header, do_compress=compress)

    def write(self, chunk: PointCloud) -> None:
        if self._writer is None:
            self._open(chunk)
        if self.fields is None and chunk.field_names != self._names:
            raise PointFileError(str(self.path), "chunks have different fields", "write chunks of one layout")
        chunk.check_finite(str(self.path))
        laspy = _laspy()
        n = len(chunk)
        if n == 0:
            return
        rec = laspy.ScaleAwarePointRecord.zeros(n, header=self._header)
        rec.x, rec.y, rec.z = chunk["x"], chunk["y"], chunk["z"]
        t = chunk["gps_time"]
        rec.gps_time = np.where(np.isfinite(t), t, 0.0)
        rec.intensity = chunk["intensity"]
        rec.point_source_id = chunk["strip_id"]
        std = {f.name: f.las_dimension for f in PASSTHROUGH_FIELDS}
        for name in self._std:
            rec[std[name]] = chunk[name]
        # LAS 1.4 numbers returns from 1: a single-return scanner (or a source that left them 0)
        # gets 1 of 1, which readers need to show "first / last / only" returns.
        ret = np.asarray(rec.return_number)
        if (ret == 0).any():
            rec.return_number = np.where(ret == 0, 1, ret)
            rec.number_of_returns = np.maximum(np.asarray(rec.number_of_returns), np.asarray(rec.return_number))
        if self.classification_from is not None:
            if self.classification_from not in chunk:
                raise PointFileError(str(self.path), f"no field {self.classification_from!r} to classify from",
                                     "write the label field, or no classification")
            rec.classification = ASPRS.from_train_ids(chunk[self.classification_from])
        for name in self._extras:
            rec[name] = chunk[name]
        try:
            self._writer.write_points(rec)
        except OSError:
            raise
        except Exception as exc:        # lazrs reports a failed write as its own error type
            raise _write_failure(self.path, self._tmp, exc) from None
        self.count += n


def _write_failure(path, tmp, exc: Exception) -> Exception:
    """The error to raise when the LAS/LAZ writer fails: a full disk is named as such (lazrs says
    only "IoError: Failed to call write"), anything else stays the writer's own error."""
    import errno
    try:
        st = os.statvfs(Path(tmp).parent)
        full = st.f_bavail * st.f_frsize < 1 << 20
    except OSError:
        full = False
    if full or "No space left" in str(exc):
        return OSError(errno.ENOSPC, "No space left on device", str(path))
    if "IoError" in str(exc) or "Failed to call write" in str(exc):
        return PointFileError(str(path), f"writing failed ({_short(exc)})",
                              "check the output disk (space, permissions) and rerun")
    return exc


def write_points(path, cloud: PointCloud, overwrite: bool = False, **kwargs) -> Path:
    """Write one cloud to LAS/LAZ 1.4 atomically; returns the path."""
    with LasWriter(path, overwrite=overwrite, **kwargs) as w:
        w.write(cloud)
    return Path(path)


def _add_crs(header, crs, where: str) -> None:
    """Store ``crs`` the way LAS 1.4 expects for point formats 6-10: an OGC WKT VLR (LASF_Projection,
    record 2112; WKT1, which every reader parses) and the global-encoding WKT bit, no GeoTIFF keys."""
    try:
        import pyproj
    except ImportError:  # pragma: no cover - pyproj is a dependency
        return
    from laspy.vlrs.known import WktCoordinateSystemVlr

    try:
        if isinstance(crs, (int, np.integer)):
            crs = pyproj.CRS.from_epsg(int(crs))
        elif not isinstance(crs, pyproj.CRS):
            crs = pyproj.CRS.from_user_input(crs)
    except Exception as exc:
        raise PointFileError(where, f"unknown CRS {str(crs)[:60]!r} ({_short(exc)})",
                             "give an EPSG code or a WKT string") from None
    wkt = crs.to_wkt("WKT1_GDAL") or crs.to_wkt()
    header.vlrs.append(WktCoordinateSystemVlr(wkt))
    header.global_encoding.wkt = True


def _clean(name: str) -> str:
    return re.sub(r"\W+", "_", name.strip()).strip("_") or "extra"


def _short(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:160]
