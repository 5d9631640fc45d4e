"""LAS/LAZ robustness and round trips.

Every real sample file either reads exactly what plain laspy reads or is refused with one line;
files corrupted here (truncated, lying counts, garbage) are refused before any large allocation.
"""

from __future__ import annotations

import struct
import tracemalloc
from pathlib import Path

import laspy
import numpy as np
import pytest

from conftest import SHARED_DATA, shared_path
from toolkit.errors import OutputExistsError, PointFileError
from toolkit.io.atomic import TMP_PREFIX
from toolkit.io.las import LasSource, LasWriter, read_points, write_points
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud

SAMPLES = sorted(str(p.relative_to(SHARED_DATA / "las_samples"))
                 for p in (SHARED_DATA / "las_samples").glob("*/*") if p.suffix.lower() in (".las", ".laz"))
PEAK_LIMIT = 200 * 2 ** 20   # bytes; a header claiming 10^11 points must not get near its ~3 TB

# Offsets in the LAS public header block (ASPRS LAS 1.4 R15, table 3).
LEGACY_COUNT_AT = 107        # uint32 legacy number of point records
COUNT_14_AT = 247            # uint64 number of point records (LAS 1.4)


def _one_line(exc: PointFileError) -> str:
    line = exc.line()
    assert "\n" not in line and line.strip() == line and len(line) < 400
    return line


def _set_count(data: bytes, count: int, version_14: bool) -> bytes:
    out = bytearray(data)
    if version_14:
        out[LEGACY_COUNT_AT:LEGACY_COUNT_AT + 4] = struct.pack("<I", 0)
        out[COUNT_14_AT:COUNT_14_AT + 8] = struct.pack("<Q", count)
    else:
        out[LEGACY_COUNT_AT:LEGACY_COUNT_AT + 4] = struct.pack("<I", count)
    return bytes(out)


def _refused(path: Path) -> str:
    """Open and read ``path``; it must fail with a PointFileError, peak Python memory bounded."""
    tracemalloc.start()
    try:
        with pytest.raises(PointFileError) as info:
            LasSource(path).read()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < PEAK_LIMIT, f"peak {peak / 2 ** 20:.0f} MiB"
    return _one_line(info.value)


# -- the real sample files ----------------------------------------------------------------------

@pytest.mark.parametrize("name", SAMPLES or ["(none)"])
def test_sample_reads_like_laspy_or_fails_in_one_line(name):
    path = shared_path("las_samples", name)
    try:
        src = LasSource(path)
        cloud = src.read()
    except PointFileError as exc:
        _one_line(exc)
        return
    assert len(cloud) == src.point_count
    ref = laspy.read(str(path))
    assert len(ref.points) == len(cloud)
    if len(cloud):
        np.testing.assert_array_equal(cloud["x"], np.asarray(ref.x))
        np.testing.assert_array_equal(cloud["z"], np.asarray(ref.z))
        np.testing.assert_array_equal(cloud["intensity"], np.asarray(ref.intensity))
        if "gps_time" in ref.point_format.dimension_names:
            np.testing.assert_array_equal(cloud["gps_time"], np.asarray(ref.gps_time))  # NaN == NaN here
        else:
            assert np.isnan(cloud["gps_time"]).all()
    # Every extra dimension the file holds arrives as a field (nothing silently dropped).
    n_extra = sum(d.num_elements for d in ref.point_format.extra_dimensions if d.name != "campaign_id")
    assert len(src._extra_map) == n_extra


def test_nan_gps_time_file_reads_and_is_counted():
    path = shared_path("las_samples", "pdal", "las_gps-time-nan.las")
    cloud = read_points(path)
    assert len(cloud) == 1 and np.isnan(cloud["gps_time"]).all()
    summary = LasSource(path).summary(scan=True)
    assert summary.time_span is None and summary.non_finite_times == 1


def test_empty_file_reads_as_empty_cloud():
    cloud = read_points(shared_path("las_samples", "pdal", "las_no-points.las"))
    assert len(cloud) == 0 and "classification" in cloud


def test_chunks_cover_the_file_in_order():
    path = shared_path("las_samples", "pdal", "laz_autzen_trim.laz")
    parts = list(LasSource(path).chunks(30_000))
    assert [len(p) for p in parts] == [30_000, 30_000, 30_000, 20_000]
    np.testing.assert_array_equal(np.concatenate([p["x"] for p in parts]), laspy.read(str(path)).x)


# -- files corrupted here ----------------------------------------------------------------------

@pytest.fixture
def las14():
    """An uncompressed LAS 1.4 file (1000 points, format 6) copied into tmp_path."""
    return shared_path("las_samples", "laspy", "test1_4.las").read_bytes()


@pytest.fixture
def laz_autzen():
    return shared_path("las_samples", "pdal", "laz_autzen_trim.laz").read_bytes()   # 1.2, 110 000 points


def test_truncated_point_block(tmp_path, las14):
    path = tmp_path / "cut.las"
    path.write_bytes(las14[:len(las14) - 4500])
    line = _refused(path)
    assert "truncated" in line and "1000 points" in line


def test_header_count_the_file_cannot_hold(tmp_path, las14):
    path = tmp_path / "huge.las"
    path.write_bytes(_set_count(las14, 10 ** 11, version_14=True))
    line = _refused(path)
    assert str(10 ** 11) in line


def test_header_count_smaller_than_the_data(tmp_path, las14):
    path = tmp_path / "short.las"
    path.write_bytes(_set_count(las14, 900, version_14=True))
    line = _refused(path)
    assert "disagrees" in line and "900" in line


def test_random_bytes_with_las_signature(tmp_path):
    rng = np.random.default_rng(7)
    for i in range(30):
        data = bytearray(b"LASF" + rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())
        if i >= 5:   # a plausible version, so the checks behind the version check are exercised
            data[24:26] = bytes([1, i % 5])
        if i >= 15:  # and a plausible header size
            data[94:96] = struct.pack("<H", 375 if i % 5 == 4 else 227)
        path = tmp_path / f"noise{i}.las"
        path.write_bytes(bytes(data))
        _refused(path)


def test_not_a_las_file(tmp_path):
    path = tmp_path / "text.las"
    path.write_text("x,y,z\n1,2,3\n")
    assert "signature" in _refused(path)
    with pytest.raises(PointFileError, match="not found"):
        LasSource(tmp_path / "missing.laz")


def test_truncated_laz(tmp_path, laz_autzen):
    for keep in (len(laz_autzen) // 2, len(laz_autzen) - 10, 3000):
        path = tmp_path / f"cut{keep}.laz"
        path.write_bytes(laz_autzen[:keep])
        _refused(path)


def test_laz_with_garbage_in_the_compressed_block(tmp_path, laz_autzen):
    rng = np.random.default_rng(3)
    start = laspy.open(str(shared_path("las_samples", "pdal", "laz_autzen_trim.laz"))).header.offset_to_point_data
    for lo, hi in ((start + 8, start + 300_000), (start + 100_000, start + 200_000), (start, start + 8)):
        data = bytearray(laz_autzen)
        data[lo:hi] = rng.integers(0, 256, hi - lo, dtype=np.uint8).tobytes()
        path = tmp_path / f"garbage{lo}.laz"
        path.write_bytes(bytes(data))
        _refused(path)


def test_laz_header_counts_that_disagree(tmp_path, laz_autzen):
    # 10^11 does not fit the 1.2 header's uint32: the largest it can hold is still absurd.
    for count in (2 ** 32 - 1, 220_000, 60_000, 110_100):
        path = tmp_path / f"count{count}.laz"
        path.write_bytes(_set_count(laz_autzen, count, version_14=False))
        line = _refused(path)
        assert str(count) in line or count == 110_100


def test_laz_14_count_off_by_one_is_refused(tmp_path):
    # Point formats 6-10 store each chunk's count: even one point too many or too few is seen.
    data = shared_path("las_samples", "laspy", "1_4_w_evlr.laz").read_bytes()   # 1000 points, format 6
    for count in (999, 1001):
        path = tmp_path / f"c{count}.laz"
        path.write_bytes(_set_count(data, count, version_14=True))
        assert "chunks hold 1000" in _refused(path)


def test_laz_14_header_claiming_1e11_points(tmp_path):
    data = shared_path("las_samples", "laspy", "1_4_w_evlr.laz").read_bytes()
    path = tmp_path / "huge.laz"
    path.write_bytes(_set_count(data, 10 ** 11, version_14=True))
    assert str(10 ** 11) in _refused(path)


def test_non_finite_scale_is_refused(tmp_path, las14):
    data = bytearray(las14)
    data[131:139] = struct.pack("<d", float("nan"))   # x scale factor
    path = tmp_path / "nan_scale.las"
    path.write_bytes(bytes(data))
    assert "scale" in _refused(path)
    data[131:139] = struct.pack("<d", 1e306)          # finite, but X * scale overflows to inf
    path.write_bytes(bytes(data))
    assert "non-finite x" in _refused(path)


# -- writing --------------------------------------------------------------------------------------

def _result_cloud(n: int, rng) -> PointCloud:
    hist = rng.integers(0, 65535, size=(n, 20), endpoint=True).astype(np.uint16)
    cloud = PointCloud.from_fields(
        x=550_000 + rng.uniform(0, 100, n).round(3), y=5_800_000 + rng.uniform(0, 100, n).round(3),
        z=rng.uniform(40, 60, n).round(3), gps_time=np.sort(rng.uniform(1000, 1010, n)),
        intensity=rng.integers(0, 65535, n).astype(np.uint16), strip_id=np.full(n, 7, np.uint16),
        campaign_id=np.full(n, 3, np.uint16), classification=rng.integers(0, 20, n).astype(np.uint8))
    return cloud.with_histogram(hist).with_fields(
        label=rng.integers(0, 19, n).astype(np.uint8), entropy=rng.uniform(0, 4, n).astype(np.float32),
        n_views=rng.integers(0, 30, n).astype(np.uint16))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_roundtrip_through_plain_laspy(tmp_path, rng, suffix):
    cloud = _result_cloud(5000, rng)
    path = tmp_path / f"strip{suffix}"
    with LasWriter(path, epsg=25832) as writer:
        writer.write(cloud[:3000])
        writer.write(cloud[3000:])
    las = laspy.read(str(path))
    assert str(las.header.version) == "1.4" and las.header.point_count == 5000
    assert las.header.are_points_compressed == (suffix == ".laz")
    extras = {d.name: np.dtype(d.dtype) for d in las.point_format.extra_dimensions}
    expected = {name: np.dtype("u2") for name in CITYSCAPES.field_names}
    expected.update(campaign_id=np.dtype("u2"), label=np.dtype("u1"), entropy=np.dtype("f4"),
                    n_views=np.dtype("u2"))
    assert extras == expected
    for name in expected:
        np.testing.assert_array_equal(np.asarray(las[name]), cloud[name])
    np.testing.assert_allclose(las.x, cloud["x"], atol=5e-4)
    np.testing.assert_allclose(las.y, cloud["y"], atol=5e-4)
    np.testing.assert_array_equal(las.gps_time, cloud["gps_time"])
    np.testing.assert_array_equal(las.point_source_id, cloud["strip_id"])
    np.testing.assert_array_equal(las.classification, cloud["classification"])
    assert las.header.parse_crs().to_epsg() == 25832
    # and back through our reader: same fields, same values
    back = read_points(path)
    assert set(cloud.field_names) <= set(back.field_names)
    np.testing.assert_array_equal(back.histogram(), cloud.histogram())
    np.testing.assert_array_equal(back["entropy"], cloud["entropy"])


def test_writer_error_keeps_the_old_file_and_leaves_no_temp(tmp_path, rng):
    path = tmp_path / "strip.laz"
    write_points(path, _result_cloud(100, rng))
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="boom"):
        with LasWriter(path, overwrite=True) as writer:
            writer.write(_result_cloud(200, rng))
            raise RuntimeError("boom")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["strip.laz"]
    assert not any(p.name.startswith(TMP_PREFIX) for p in tmp_path.iterdir())


def test_writer_refuses_to_overwrite_and_non_finite_points(tmp_path, rng):
    path = tmp_path / "strip.las"
    write_points(path, _result_cloud(10, rng))
    with pytest.raises(OutputExistsError):
        write_points(path, _result_cloud(10, rng))
    bad = _result_cloud(10, rng)
    bad["z"][4] = np.nan
    with pytest.raises(Exception, match="non-finite z"):
        write_points(tmp_path / "bad.las", bad)
    assert not (tmp_path / "bad.las").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["strip.las"]


def test_writer_mixed_chunk_layouts_are_refused(tmp_path, rng):
    cloud = _result_cloud(20, rng)
    with pytest.raises(PointFileError, match="different fields"):
        with LasWriter(tmp_path / "mixed.las") as writer:
            writer.write(cloud)
            writer.write(cloud.drop_fields("entropy"))
    assert list(tmp_path.iterdir()) == []


def test_clashing_extra_byte_names_are_kept(tmp_path, rng):
    las = laspy.LasData(laspy.LasHeader(point_format=6, version="1.4"))
    las.add_extra_dims([laspy.ExtraBytesParams("strip_id", np.uint8), laspy.ExtraBytesParams("my value", "f4"),
                        laspy.ExtraBytesParams("my-value", "f4")])
    las.x = np.arange(5.0)
    las.y = las.z = np.zeros(5)
    las["strip_id"] = np.arange(5, dtype=np.uint8)
    las.point_source_id = np.full(5, 9, np.uint16)
    las["my value"] = np.ones(5, np.float32)
    las["my-value"] = np.full(5, 2.0, np.float32)
    path = tmp_path / "clash.las"
    las.write(str(path))
    cloud = read_points(path)
    np.testing.assert_array_equal(cloud["my_value"], 1.0)
    np.testing.assert_array_equal(cloud["my_value_2"], 2.0)
    np.testing.assert_array_equal(cloud["strip_id"], 9)            # our core field: point_source_id
    np.testing.assert_array_equal(cloud["strip_id_2"], np.arange(5))  # the file's own extra field


@pytest.mark.parametrize("n", [0, 50_000, 100_001])
def test_highly_compressible_laz_reads(tmp_path, n):
    # Regular points compress to ~0.02 bytes each: no bytes-per-point bound may refuse them, and
    # counts on and just past a 50 000-point chunk boundary must agree with the chunk table.
    cloud = PointCloud.from_fields(x=np.arange(n) * 0.01, y=np.zeros(n), z=np.zeros(n))
    path = write_points(tmp_path / "regular.laz", cloud)
    assert path.stat().st_size < 2000 + n // 20
    back = read_points(path)
    assert len(back) == n
    np.testing.assert_allclose(back["x"], cloud["x"], atol=1e-9)
