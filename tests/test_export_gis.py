"""Exported tiles as GIS tools read them: CRS, ASPRS classification, label colours, extra-byte
descriptors (no-data, descriptions). Checked with laspy + pyproj and, independently of laspy, by
parsing the LAS 1.4 header and VLR bytes as the specification (R15) lays them out."""

from __future__ import annotations

import shutil
import struct
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pyproj
import pytest

from toolkit.io.las import LasSource, write_points
from toolkit.labels import ASPRS, CITYSCAPES
from toolkit.export import export_training_set
from toolkit.records import FIELDS, PointCloud

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Two strips in EPSG:25832 (as the simulator writes them) exported with label colours."""
    rng = np.random.default_rng(5)
    root = tmp_path_factory.mktemp("gis")
    n = 4000
    xyz = rng.uniform([500_000, 5_800_000, 10], [500_080, 5_800_040, 20], (n, 3))
    label = rng.choice([0, 1, 2, 8, 9, 13, 255], n).astype(np.uint8)
    keep = (rng.random(n) > 0.2).astype(np.uint8)
    clean = np.where(keep == 1, label, 255).astype(np.uint8)
    pc = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], gps_time=np.arange(n, dtype=float),
                                intensity=rng.integers(0, 65535, n).astype(np.uint16))
    pc = pc.with_fields(label=label, clean_label=clean, keep=keep, cluster=np.full(n, 65535, np.uint16))
    write_points(root / "a.laz", pc[: n // 2], epsg=25832)
    write_points(root / "b.laz", pc[n // 2:], epsg=25832)
    summary = export_training_set([root / "a.laz", root / "b.laz"], root / "out", tile_size=50.0, rgb="label")
    tiles = sorted((root / "out" / "laz").glob("*.laz"))
    return summary, tiles, root


def _raw_vlrs(path: Path) -> tuple[int, list[tuple[str, int, bytes]]]:
    """(global encoding, [(user id, record id, payload)]) read from the file's bytes (LAS 1.4 R15
    tables 3 and 4; VLRs follow the header, so LAZ compression does not touch them)."""
    data = path.read_bytes()
    assert data[:4] == b"LASF" and data[24:26] == bytes([1, 4])
    (encoding,) = struct.unpack_from("<H", data, 6)
    header_size, _, n_vlrs = struct.unpack_from("<HII", data, 94)
    vlrs, at = [], header_size
    for _ in range(n_vlrs):
        user = data[at + 2:at + 18].split(b"\0")[0].decode()
        record_id, length = struct.unpack_from("<HH", data, at + 18)
        vlrs.append((user, record_id, data[at + 54:at + 54 + length]))
        at += 54 + length
    return encoding, vlrs


def test_every_tile_carries_the_crs_as_las14_wants(exported):
    summary, tiles, _ = exported
    assert summary["crs"] == "EPSG:25832" and len(tiles) == summary["tiles"] == 2
    for tile in tiles:
        encoding, vlrs = _raw_vlrs(tile)
        assert encoding & 0x10, "global encoding WKT bit (required for point formats 6-10)"
        wkt = [p for u, r, p in vlrs if u == "LASF_Projection" and r == 2112]
        assert len(wkt) == 1
        assert pyproj.CRS.from_wkt(wkt[0].rstrip(b"\0").decode()).to_epsg() == 25832
        # no GeoTIFF keys for point formats 6-10 (they would be a second, competing CRS)
        assert not [r for u, r, _ in vlrs if u == "LASF_Projection" and r in (34735, 34736, 34737)]
        assert LasSource(tile).crs.to_epsg() == 25832


def test_lt_info_shows_the_tiles_crs(exported):
    _, tiles, _ = exported
    out = subprocess.run([sys.executable, "-m", "tools.info", str(tiles[0])], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "EPSG:25832" in out.stdout and "unknown" not in out.stdout.lower().split("crs")[1][:20]


def test_classification_colours_and_returns(exported):
    _, tiles, _ = exported
    seen = set()
    for tile in tiles:
        las = laspy.read(tile)
        assert las.header.point_format.id == 7          # RGB: format 7
        tl = np.asarray(las["train_label"])
        cls = np.asarray(las.classification)
        # the documented table: road 11, sidewalk 64+1, building 6, vegetation 5, terrain 2, car 64+13, void 1
        want = {0: 11, 1: 65, 2: 6, 8: 5, 9: 2, 13: 77, 255: 1}
        for t, c in want.items():
            assert (cls[tl == t] == c).all()
        assert np.array_equal(cls, ASPRS.from_train_ids(tl))
        pal = CITYSCAPES.palette()
        assert np.array_equal(np.asarray(las.red) // 257, pal[tl, 0])
        assert np.array_equal(np.asarray(las.blue) // 257, pal[tl, 2])
        assert (np.asarray(las.return_number) == 1).all() and (np.asarray(las.number_of_returns) == 1).all()
        seen |= set(np.unique(tl).tolist())
    assert seen == {0, 1, 2, 8, 9, 13, 255}


def test_asprs_table_rule():
    """Classes without an ASPRS meaning sit at 64 + trainId (user-definable), others at their code."""
    ids = np.arange(19)
    codes = ASPRS.from_train_ids(ids)
    std = {0: 11, 2: 6, 8: 5, 9: 2}
    for t in ids:
        assert codes[t] == std.get(int(t), 64 + int(t))
    assert len(set(codes.tolist())) == 19          # one class per code: the trainId is recoverable


def test_extra_byte_descriptors_declare_no_data_and_fit(exported):
    _, tiles, _ = exported
    _, vlrs = _raw_vlrs(tiles[0])
    (payload,) = [p for u, r, p in vlrs if u == "LASF_Spec" and r == 4]
    assert len(payload) % 192 == 0
    found = {}
    for k in range(len(payload) // 192):
        rec = payload[192 * k:192 * (k + 1)]
        data_type, options = rec[2], rec[3]
        name = rec[4:36].split(b"\0")[0].decode()
        desc_raw = rec[160:192]
        assert b"\0" in desc_raw, f"{name}: description fills all 32 bytes (no terminator)"
        desc = desc_raw.split(b"\0")[0].decode()
        no_data = struct.unpack_from("<Q", rec, 40)[0] if options & 1 else None
        found[name] = (data_type, desc, no_data)
    for name in ("train_label", "label", "clean_label"):
        assert found[name][0] == 1 and found[name][2] == 255          # uint8, no-data 255
    assert found["cluster"][0] == 3 and found["cluster"][2] == 65535   # uint16, no-data 65535
    assert found["keep"][2] is None
    for name, (_, desc, _) in found.items():
        spec = FIELDS.get(name)
        assert desc and len(desc.encode()) <= 31
        if spec is not None and spec.short is None:
            # a shortened description ends where a word of the full one ends
            full = " ".join(spec.description.split())
            assert full.startswith(desc) and full[len(desc):len(desc) + 1] in ("", " ", "(")


def test_rgb_none_keeps_format_6(tmp_path, exported):
    _, _, root = exported
    export_training_set([root / "a.laz"], tmp_path / "out", rgb="none", formats=("laz",))
    tile = next((tmp_path / "out" / "laz").glob("*.laz"))
    las = laspy.read(tile)
    assert las.header.point_format.id == 6 and las.classification.max() > 1


def test_another_reader_sees_crs_classes_and_extra_bytes(exported):
    """PDAL (not packaged in Debian 12, so usually skipped here) reads the same things."""
    pdal = shutil.which("pdal")
    if pdal is None:
        pytest.skip("pdal is not installed (Debian 12 has no pdal package; conda-forge has one)")
    import json
    _, tiles, _ = exported
    out = subprocess.run([pdal, "info", "--all", str(tiles[0])], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    meta = info["metadata"]
    assert "25832" in json.dumps(meta.get("srs", meta.get("comp_spatialreference", "")))
    dims = {d["name"] for d in info["schema"]["dimensions"]}
    assert {"Classification", "Red", "train_label"} <= dims
