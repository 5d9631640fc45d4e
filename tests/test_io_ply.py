"""PLY through Open3D: round trips keep float64 coordinates and scalar fields; bad files refused."""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from toolkit.errors import InputError, OutputExistsError, PointFileError   # noqa: E402
from toolkit.io.ply import read_ply, write_ply                                  # noqa: E402
from toolkit.records import PointCloud                                          # noqa: E402


def _cloud(n, rng):
    return PointCloud.from_fields(
        x=550_000 + rng.uniform(0, 100, n), y=5_800_000 + rng.uniform(0, 100, n), z=rng.uniform(40, 60, n),
        gps_time=1e9 + np.sort(rng.uniform(0, 10, n)), intensity=rng.integers(0, 65535, n).astype(np.uint16),
        strip_id=np.full(n, 4, np.uint16), campaign_id=np.full(n, 2, np.uint16),
        label=rng.integers(0, 19, n).astype(np.uint8), entropy=rng.uniform(0, 4, n).astype(np.float32),
        gt_instance=rng.integers(0, 2 ** 32 - 1, n, dtype=np.int64).astype(np.uint32),
        hist_road=rng.integers(0, 65535, n).astype(np.uint16))


def test_roundtrip_keeps_every_field(tmp_path, rng):
    cloud = _cloud(2000, rng)
    path = write_ply(tmp_path / "c.ply", cloud)
    back = read_ply(path)
    assert set(back.field_names) == set(cloud.field_names)
    for name in cloud.field_names:
        assert back[name].dtype == cloud[name].dtype, name
        np.testing.assert_array_equal(back[name], cloud[name], err_msg=name)
    # Independent reader (Open3D's legacy API) sees the same coordinates at full precision.
    legacy = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(legacy.points), cloud.xyz)
    with pytest.raises(OutputExistsError):
        write_ply(path, cloud)


def test_reads_colours_and_normals_from_an_open3d_file(tmp_path, rng):
    pts = rng.uniform(-5, 5, (50, 3))
    legacy = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    legacy.colors = o3d.utility.Vector3dVector(np.tile([1.0, 0.0, 0.5], (50, 1)))
    legacy.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (50, 1)))
    path = tmp_path / "legacy.ply"
    o3d.io.write_point_cloud(str(path), legacy)
    cloud = read_ply(path, campaign_id=5)
    np.testing.assert_array_equal(cloud.xyz, pts)
    assert (cloud["red"] == 65535).all() and (cloud["green"] == 0).all() and (cloud["blue"] == 128 * 257).all()
    np.testing.assert_array_equal(cloud["nz"], 1.0)
    assert np.isnan(cloud["gps_time"]).all() and (cloud["campaign_id"] == 5).all()


def _header(count: int, fmt: str = "binary_little_endian") -> bytes:
    return (f"ply\nformat {fmt} 1.0\nelement vertex {count}\nproperty double x\nproperty double y\n"
            "property double z\nend_header\n").encode()


def test_truncated_and_lying_files_are_refused_before_allocating(tmp_path, rng):
    good = write_ply(tmp_path / "good.ply", _cloud(1000, rng)).read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good[:len(good) // 2])
    with pytest.raises(PointFileError, match="1000 vertices"):
        read_ply(cut)
    huge = tmp_path / "huge.ply"
    huge.write_bytes(_header(10 ** 11) + b"\0" * 240)
    tracemalloc.start()
    try:
        with pytest.raises(PointFileError, match=str(10 ** 11)):
            read_ply(huge)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2 ** 20
    ascii_cut = tmp_path / "ascii.ply"
    ascii_cut.write_bytes(_header(3, "ascii") + b"1 2 3\n4 5 6\n")
    with pytest.raises(PointFileError, match="2 data lines"):
        read_ply(ascii_cut)
    for name, data in (("text.ply", b"x y z\n1 2 3\n"), ("fmt.ply", _header(1, "binary_middle_endian") + b"\0" * 24)):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(PointFileError):
            read_ply(tmp_path / name)


def test_ascii_file_without_final_newline_reads(tmp_path):
    path = tmp_path / "a.ply"
    path.write_bytes(_header(2, "ascii") + b"1 2 3\n4 5 6.5")
    np.testing.assert_array_equal(read_ply(path).xyz, [[1, 2, 3], [4, 5, 6.5]])


def test_non_finite_coordinates_are_refused_with_one_line(tmp_path):
    path = tmp_path / "nan.ply"
    path.write_bytes(_header(2) + struct.pack("<6d", 1, 2, 3, np.inf, 0, 0))
    with pytest.raises(InputError, match="non-finite x") as info:
        read_ply(path)
    assert "\n" not in info.value.line()
    cloud = PointCloud.from_fields(x=[0.0, np.nan], y=[0.0, 0.0], z=[0.0, 0.0])
    with pytest.raises(InputError, match="non-finite x"):
        write_ply(tmp_path / "out.ply", cloud)
    assert not (tmp_path / "out.ply").exists()
