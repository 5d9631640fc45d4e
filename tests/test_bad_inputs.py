"""The bad-input corpus: every case is a spoiled input, run through the tool that consumes it.

Cases are generated here from a tiny simulated dataset (tests/badinputs.py:build_world) and the
LAS/LAZ samples in ../shared/data/las_samples. Each runs one tool as a child process and must be
refused the same way (tests/badinputs.py:check_refused): exit 2, one ``error: where: what; fix``
line, no traceback, no write outside the output directory, no existing file changed, no
temporary file left, under an address-space limit. See docs/reliability.md.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from badinputs import World, build_world, check_refused, copy_dataset, edit_manifest, run_tool, snapshot
from conftest import SHARED_DATA

CASES: dict[str, callable] = {}


def case(name):
    def deco(func):
        assert name not in CASES, name
        CASES[name] = func
        return func
    return deco


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    return build_world(tmp_path_factory.mktemp("world"))


def _transfer(ds, d, *extra):
    return "transfer", ["--dataset", ds, "--out", d / "out", "-q", *extra], d / "out"


def _info_deep(ds, d):
    return "info", ["-q", ds, "--deep"], d / "out"


def _ds(world, d, edit=None):
    ds = copy_dataset(world, d / "ds")
    if edit is not None:
        edit_manifest(ds, edit)
    return ds


def _camp(m):
    return m["campaigns"][0]


# -- manifest names that become paths ----------------------------------------------------------------

for _name, _value in [("dotdot", "../../X"), ("absolute", "/tmp/lt-abs-campaign"), ("newline", "a\nb"),
                      ("empty", ""), ("dot", "."), ("separator", "a/b"), ("nul", "a\x00b"), ("tab", "a\tb"),
                      ("trailing_dot", "camp."), ("backslash", "a\\b"), ("subdir_dot", "c0/.")]:
    def _make(world, d, value=_value):
        return _transfer(_ds(world, d, lambda m: _camp(m).update(name=value)), d)
    case(f"manifest_campaign_name_{_name}")(_make)


@case("manifest_campaign_names_collide_case")
def _(world, d):
    def edit(m):
        second = dict(_camp(m))
        second["name"] = "C0"
        m["campaigns"].append(second)
    return _transfer(_ds(world, d, edit), d)


@case("manifest_two_strips_one_file_name")
def _(world, d):
    ds = _ds(world, d)
    (ds / "c0" / "other").mkdir()
    shutil.copy(ds / "c0" / "strip_000.laz", ds / "c0" / "other" / "strip_000.laz")
    edit_manifest(ds, lambda m: _camp(m).update(strips=_camp(m)["strips"] + ["c0/other/strip_000.laz"]))
    return _transfer(ds, d)


@case("manifest_camera_name_separator")
def _(world, d):
    def edit(m):
        m["cameras"]["x/../y"] = m["cameras"]["front"]
    return _transfer(_ds(world, d, edit), d)


@case("manifest_image_stem_control_char")
def _(world, d):
    ds = _ds(world, d)
    rows = (ds / "c0" / "images.csv").read_text().splitlines()
    first = rows[1].split(",")
    src = ds / first[0]
    bad = src.with_name("bad\x07name.png")
    shutil.copy(src, bad)
    rows[1] = ",".join([str(bad.relative_to(ds))] + first[1:])
    (ds / "c0" / "images.csv").write_text("\n".join(rows) + "\n")
    return _transfer(ds, d)


# -- manifest structure and values -------------------------------------------------------------------

_MANIFEST_EDITS = {
    "format_version_2": lambda m: m["dataset"].update(format_version=2),
    "label_set_unknown": lambda m: m["dataset"].update(label_set="mapillary-9000"),
    "no_cameras": lambda m: m.pop("cameras"),
    "camera_width_text": lambda m: m["cameras"]["front"].update(width="big"),
    "camera_fx_negative": lambda m: m["cameras"]["front"].update(fx=-1.0),
    "camera_distortion_1e30": lambda m: m["cameras"]["front"].update(distortion=[1e30, 0, 0, 0, 0]),
    "camera_distortion_four": lambda m: m["cameras"]["front"].update(distortion=[0, 0, 0, 0]),
    "camera_rotation_not_orthonormal": lambda m: m["cameras"]["front"].update(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
    "camera_unknown_key": lambda m: m["cameras"]["front"].update(focal=3.0),
    "crs_epsg_text": lambda m: m.update(crs={"epsg": "25832"}),
    "no_campaigns": lambda m: m.pop("campaigns"),
    "campaign_unknown_key": lambda m: _camp(m).update(trajectroy="x.csv"),
    "campaign_trajectory_missing": lambda m: _camp(m).update(trajectory="c0/nope.csv"),
    "campaign_strip_missing": lambda m: _camp(m).update(strips=["c0/nope.laz"]),
    "campaign_no_strips": lambda m: _camp(m).update(strips=[]),
    "campaign_strip_not_text": lambda m: _camp(m).update(strips=[3]),
    "campaign_images_missing": lambda m: _camp(m).update(images="c0/nope.csv"),
    "campaign_max_gap_zero": lambda m: _camp(m).update(max_gap=0),
    "campaign_ground_truth_dir_missing": lambda m: _camp(m).update(ground_truth="gt_nowhere"),
    "campaign_ground_truth_field_missing": lambda m: _camp(m).update(ground_truth="field:no_such_field"),
    "campaign_name_duplicate": lambda m: m["campaigns"].append(dict(_camp(m))),
}
for _name, _edit in _MANIFEST_EDITS.items():
    case(f"manifest_{_name}")(lambda world, d, e=_edit: _transfer(_ds(world, d, e), d))


@case("manifest_not_toml")
def _(world, d):
    ds = _ds(world, d)
    (ds / "dataset.toml").write_text("[dataset\nname = 3\n")
    return _transfer(ds, d)


@case("manifest_missing")
def _(world, d):
    (d / "empty").mkdir()
    return _transfer(d / "empty", d)


@case("manifest_symlink_loop")
def _(world, d):
    (d / "loop").mkdir()
    os.symlink("dataset.toml", d / "loop" / "dataset.toml")
    return _transfer(d / "loop" / "dataset.toml", d)


@case("manifest_binary")
def _(world, d):
    (d / "bin").mkdir()
    (d / "bin" / "dataset.toml").write_bytes(b"\xff\xfe\x00garbage\x80\x81")
    return _transfer(d / "bin", d)


# -- image lists, photos, label images ------------------------------------------------------------

def _rows_edit(world, d, func):
    ds = _ds(world, d)
    path = ds / "c0" / "images.csv"
    rows = path.read_text().splitlines()
    path.write_text("\n".join(func(rows)) + "\n")
    return ds


_ROW_EDITS = {
    "header_lacks_time": lambda r: ["image,camera"] + [",".join(x.split(",")[:2]) for x in r[1:]],
    "time_not_number": lambda r: r[:1] + [",".join(r[1].split(",")[:2] + ["soon"])] + r[2:],
    "time_inf": lambda r: r[:1] + [",".join(r[1].split(",")[:2] + ["inf"])] + r[2:],
    "time_outside_trajectory": lambda r: r[:1] + [",".join(r[1].split(",")[:2] + ["99999.0"])] + r[2:],
    "camera_unknown": lambda r: r[:1] + [",".join([r[1].split(",")[0], "roof", r[1].split(",")[2]])] + r[2:],
    "image_missing": lambda r: r[:1] + [",".join(["c0/images/nope.png"] + r[1].split(",")[1:])] + r[2:],
}
for _name, _func in _ROW_EDITS.items():
    case(f"images_{_name}")(lambda world, d, f=_func: _transfer(_rows_edit(world, d, f), d))


def _label_edit(world, d, func, deep=False):
    ds = _ds(world, d)
    label = sorted((ds / "c0" / "labels").glob("*.png"))[3]
    func(label)
    return _info_deep(ds, d) if deep else _transfer(ds, d)


def _png(width: int, height: int, rows: bytes | None = None) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    data = zlib.compress(rows if rows is not None else b"\x00" * (width + 1))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


_LABEL_EDITS = {
    "missing": lambda p: p.unlink(),
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "not_png": lambda p: p.write_bytes(b"this is no image"),
    "wrong_size": lambda p: p.write_bytes(_png(10, 10, b"".join(b"\x00" + b"\x00" * 10 for _ in range(10)))),
    "invalid_train_id": lambda p: p.write_bytes(_png(64, 48, b"".join(b"\x00" + bytes([77]) * 64 for _ in range(48)))),
    "oversized_header": lambda p: p.write_bytes(_png(100_000, 100_000)),
}
for _name, _func in _LABEL_EDITS.items():
    case(f"label_png_{_name}")(lambda world, d, f=_func: _label_edit(world, d, f))
for _name in ("truncated", "invalid_train_id", "oversized_header"):
    case(f"info_deep_label_png_{_name}")(lambda world, d, f=_LABEL_EDITS[_name]: _label_edit(world, d, f, deep=True))


# -- trajectories ---------------------------------------------------------------------------------

def _traj_edit(world, d, func):
    ds = _ds(world, d)
    path = ds / "c0" / "trajectory.csv"
    rows = path.read_text().splitlines()
    path.write_text("\n".join(func(rows)) + "\n")
    return _transfer(ds, d)


_TRAJ_EDITS = {
    "empty": lambda r: r[:1],
    "not_numbers": lambda r: r[:1] + ["a,b,c,d,e,f,g"] + r[2:],
    "unsorted": lambda r: r[:1] + list(reversed(r[1:])),
    "duplicate_time": lambda r: r[:2] + r[1:],
    "short_rows": lambda r: r[:1] + [",".join(x.split(",")[:4]) for x in r[1:]],
    "nan_position": lambda r: r[:2] + [",".join(r[2].split(",")[:1] + ["nan"] + r[2].split(",")[2:])] + r[3:],
}
for _name, _func in _TRAJ_EDITS.items():
    case(f"trajectory_{_name}")(lambda world, d, f=_func: _traj_edit(world, d, f))


# -- strips (LAS/LAZ) -------------------------------------------------------------------------------

def _strip_edit(world, d, func):
    ds = _ds(world, d)
    func(ds / "c0" / "strip_001.laz")
    return _transfer(ds, d)


def _truncate(frac):
    return lambda p: p.write_bytes(p.read_bytes()[: int(len(p.read_bytes()) * frac)])


def _no_gps_time(path: Path):
    import laspy
    src = laspy.read(str(path))
    las = laspy.create(point_format=0, file_version="1.2")
    las.header.offsets, las.header.scales = src.header.offsets, src.header.scales
    las.x, las.y, las.z = src.x, src.y, src.z
    las.write(str(path))


def _laz_compressor(value: int):
    def edit(path: Path):
        data = bytearray(path.read_bytes())
        i = data.index(b"laszip encoded")
        start = i - 2 + 54
        data[start:start + 2] = value.to_bytes(2, "little")
        path.write_bytes(bytes(data))
    return edit


def _header_count(factor: int):
    def edit(path: Path):
        data = bytearray(path.read_bytes())
        legacy = int.from_bytes(data[107:111], "little")
        if data[25] >= 4:                                        # LAS 1.4: the 64-bit count rules
            n = int.from_bytes(data[247:255], "little")
            data[247:255] = (n * factor + 123_456_789).to_bytes(8, "little")
            data[107:111] = (0).to_bytes(4, "little")
        else:
            data[107:111] = min(legacy * factor + 12_345, 2**32 - 1).to_bytes(4, "little")
        path.write_bytes(bytes(data))
    return edit


def _chunk_table_offset(path: Path):
    data = bytearray(path.read_bytes())
    start = int.from_bytes(data[96:100], "little")
    data[start:start + 8] = (len(data) * 3).to_bytes(8, "little", signed=True)
    path.write_bytes(bytes(data))


_STRIP_EDITS = {
    "truncated_10pct": _truncate(0.10),
    "truncated_60pct": _truncate(0.60),
    "truncated_header": _truncate(0.02),
    "not_las": lambda p: p.write_bytes(b"not a point cloud at all" * 20),
    "empty_file": lambda p: p.write_bytes(b""),
    "no_gps_time": _no_gps_time,
    "laz_pointwise_compressor": _laz_compressor(1),
    "laz_unknown_compressor": _laz_compressor(9),
    "header_count_huge": _header_count(1000),
    "chunk_table_offset": _chunk_table_offset,
    "directory_instead": lambda p: (p.unlink(), p.mkdir()),
}
for _name, _func in _STRIP_EDITS.items():
    case(f"strip_{_name}")(lambda world, d, f=_func: _strip_edit(world, d, f))


@case("strip_gt_label_200")
def _(world, d):
    import laspy
    ds = _ds(world, d)
    path = ds / "c0" / "strip_000.laz"
    las = laspy.read(str(path))
    gt = np.asarray(las["gt_label"]).copy()
    gt[::7] = 200
    las["gt_label"] = gt
    las.write(str(path))
    return _transfer(ds, d)


# -- the LAS samples of ../shared, spoiled --------------------------------------------------------------

_SAMPLES = {"simple_laz": "laspy/simple.laz", "simple_las": "laspy/simple.las", "autzen_laz": "laspy/autzen_trim.laz",
            "evlr_las": "laspy/1_4_w_evlr.las", "extra_laz": "laspy/extra.laz"}


def _sample(world, d, key, func, tool="info"):
    src = SHARED_DATA / "las_samples" / _SAMPLES[key]
    if not src.is_file():
        pytest.skip(f"{src} is absent (real data lives in ../shared/data beside the checkout)")
    dst = d / ("in" + src.suffix)
    shutil.copy(src, dst)
    func(dst)
    if tool == "info":
        return "info", [dst, "--scan", "-q"], d / "out"
    return "cluster", ["--in", dst, "--out", d / "out", "-q"], d / "out"


for _key in _SAMPLES:
    for _frac in (0.05, 0.5):
        case(f"sample_{_key}_truncated_{int(_frac * 100)}pct")(
            lambda world, d, k=_key, f=_frac: _sample(world, d, k, _truncate(f)))
    case(f"sample_{_key}_count_huge")(lambda world, d, k=_key: _sample(world, d, k, _header_count(10_000)))
for _key in ("simple_laz", "autzen_laz"):
    case(f"sample_{_key}_pointwise_compressor")(lambda world, d, k=_key: _sample(world, d, k, _laz_compressor(1)))
    case(f"sample_{_key}_chunk_table")(lambda world, d, k=_key: _sample(world, d, k, _chunk_table_offset))
case("sample_simple_las_no_histogram_cluster")(lambda world, d: _sample(world, d, "simple_las", lambda p: None, "cluster"))


# -- options and config files of the standalone tools ---------------------------------------------------

def _config(d, text):
    (d / "cfg.toml").write_text(text)
    return d / "cfg.toml"


_TRANSFER_OPTIONS = {
    "config_voxel_size_text": lambda d: ["--config", _config(d, 'voxel_size = "big"\n')],
    "config_voxel_size_bool": lambda d: ["--config", _config(d, "voxel_size = true\n")],
    "config_unknown_key": lambda d: ["--config", _config(d, "voxel = 0.1\n")],
    "config_not_toml": lambda d: ["--config", _config(d, "voxel_size = = 3\n")],
    "config_list_for_number": lambda d: ["--config", _config(d, "voxel_size = [1, 2]\n")],
    "config_choice_unknown": lambda d: ["--config", _config(d, 'occlusion = "xray"\n')],
    "config_missing": lambda d: ["--config", d / "nope.toml"],
    "workers_zero": lambda d: ["--workers", "0"],
    "workers_text": lambda d: ["--workers", "many"],
    "time_window_negative": lambda d: ["--time-window", "-1"],
    "voxel_size_zero": lambda d: ["--voxel-size", "0"],
    "min_coverage_two": lambda d: ["--min-coverage", "2"],
    "images_per_task_negative": lambda d: ["--images-per-task", "-1"],
    "chunk_size_zero": lambda d: ["--chunk-size", "0"],
    "campaign_unknown": lambda d: ["--campaign", "c9"],
    "min_confidence_two": lambda d: ["--min-confidence", "2"],
    "bleed_px_negative": lambda d: ["--bleed-px", "-1"],
    "config_filter_classes_unknown": lambda d: ["--config", _config(d, 'filter_classes = "some"\n')],
    "objects_unknown": lambda d: ["--objects", "sometimes"],
    "config_objects_unknown": lambda d: ["--config", _config(d, 'objects = "sometimes"\n')],
    "config_objects_evidence_unknown": lambda d: ["--config", _config(d, 'objects_evidence = "hearsay"\n')],
    "trace_split_level_nine": lambda d: ["--trace-split-level", "9"],
    "trace_group_rel_two": lambda d: ["--trace-group-rel", "2"],
}
for _name, _args in _TRANSFER_OPTIONS.items():
    case(f"transfer_{_name}")(lambda world, d, a=_args: _transfer(world.dataset, d, *a(d)))


@case("transfer_out_is_a_file")
def _(world, d):
    (d / "out").write_text("precious\n")
    return "transfer", ["--dataset", world.dataset, "--out", d / "out", "-q"], d / "elsewhere"


@case("transfer_out_parent_is_a_file")
def _(world, d):
    (d / "file").write_text("precious\n")
    return "transfer", ["--dataset", world.dataset, "--out", d / "file" / "out", "-q"], d / "elsewhere"


@case("transfer_output_exists")
def _(world, d):
    shutil.copytree(world.transfer, d / "out")
    return _transfer(world.dataset, d)


# -- models (lt-clean apply) ---------------------------------------------------------------------------

def _model_copy(world, d) -> Path:
    dst = d / "model"
    shutil.copytree(world.model.parent, dst)
    return dst / world.model.name


def _apply(world, d, model):
    return "clean", ["apply", "--model", model, "--in", world.transfer, "--out", d / "out", "-q"], d / "out"


def _sidecar_edit(func):
    def make(world, d):
        m = _model_copy(world, d)
        data = json.loads(m.read_text())
        data = func(data, m)
        m.write_text(json.dumps(data))
        return _apply(world, d, m)
    return make


@case("clean_apply_guard_unknown")
def _(world, d):
    tool, args, out = _apply(world, d, world.model)
    return tool, [*args, "--config", _config(d, 'guard = "sometimes"\n')], out


def _booster_path(m: Path) -> Path:
    return m.with_name(json.loads(m.read_text())["boosters"]["flip"])


def _booster_edit(func):
    def make(world, d):
        m = _model_copy(world, d)
        b = _booster_path(m)
        b.write_text(func(b.read_text()))
        return _apply(world, d, m)
    return make


_SIDECAR_EDITS = {
    "json_list": lambda s, m: [s],
    "json_number": lambda s, m: 3,
    "format_other": lambda s, m: {**s, "format": "something-else"},
    "format_version_future": lambda s, m: {**s, "format_version": 99},
    "method_unknown": lambda s, m: {**s, "method": "magic"},
    "booster_absolute_path": lambda s, m: {**s, "boosters": {"flip": str(_booster_path(m).resolve())}},
    "booster_dotdot": lambda s, m: {**s, "boosters": {"flip": "../" + _booster_path(m).name}},
    "booster_missing": lambda s, m: {**s, "boosters": {"flip": "nope.txt"}},
    "boosters_list": lambda s, m: {**s, "boosters": ["x"]},
    "input_classes_99": lambda s, m: {**s, "input_classes": [0, 99]},
    "decision_text": lambda s, m: {**s, "decision": {"bias": "high"}},
    "feature_spec_list": lambda s, m: {**s, "feature_spec": [1, 2]},
    "features_mismatch": lambda s, m: {**s, "features": ["nope"]},
    "unknown_classes_in_input": lambda s, m: {**s, "input_classes": [0]},
}
for _name, _func in _SIDECAR_EDITS.items():
    case(f"model_{_name}")(_sidecar_edit(_func))


@case("model_json_not_json")
def _(world, d):
    m = _model_copy(world, d)
    m.write_text("{ not json")
    return _apply(world, d, m)


_BOOSTER_EDITS = {
    "truncated_10pct": lambda t: t[: len(t) // 10],
    "truncated_in_trees": lambda t: t[: t.index("end of trees") - 40],
    "truncated_half": lambda t: t[: len(t) // 2],
    "truncated_tree_sizes": lambda t: t.replace("tree_sizes=", "tree_sizes=1 ", 1),
    "no_num_cat": lambda t: t.replace("num_cat=0", "nom_cat=0", 1),
    "no_split_gain": lambda t: t.replace("split_gain=", "split_gainx=", 1),
    "leaf_value_short": lambda t: t.replace("leaf_value=", "leaf_value=1 ", 1),
    "child_out_of_range": lambda t: t.replace("left_child=", "left_child=9999 ", 1),
    "empty": lambda t: "",
    "other_text": lambda t: "hello\n" * 50,
}
for _name, _func in _BOOSTER_EDITS.items():
    case(f"booster_{_name}")(_booster_edit(_func))


@case("booster_binary")
def _(world, d):
    m = _model_copy(world, d)
    _booster_path(m).write_bytes(bytes(range(256)) * 8)
    return _apply(world, d, m)


# -- lt-cluster, lt-occupancy transforms, lt-render, lt-evaluate ---------------------------------------

_CLUSTER_ARGS = {"n_init_zero": ["--n-init", "0"], "k_zero": ["--k", "0"], "k_negative": ["--k", "-3"],
                 "sample_zero": ["--sample", "0"], "chunk_size_zero": ["--chunk-size", "0"]}
for _name, _a in _CLUSTER_ARGS.items():
    case(f"cluster_{_name}")(lambda world, d, a=_a: ("cluster", ["--in", world.transfer, "--out", d / "out", "-q", *a],
                                                      d / "out"))
case("cluster_in_missing")(lambda world, d: ("cluster", ["--in", d / "nope", "--out", d / "out", "-q"], d / "out"))
case("cluster_in_no_strips")(lambda world, d: (d.joinpath("emptydir").mkdir() or "cluster",
                                               ["--in", d / "emptydir", "--out", d / "out", "-q"], d / "out"))


def _transforms_edit(func):
    def make(world, d):
        data = json.loads(world.transforms.read_text())
        path = d / "transforms.json"
        out = func(data)
        path.write_text(out if isinstance(out, str) else json.dumps(out))
        return "occupancy", ["--in", world.transfer, "--transforms", path, "--out", d / "out", "-q"], d / "out"
    return make


def _tile(data, **kw):
    data["campaigns"]["c0"]["tiles"][0].update(kw)
    return data


_TRANSFORM_EDITS = {
    "not_json": lambda t: "{",
    "a_list": lambda t: [t],
    "format_other": lambda t: {**t, "format": "x"},
    "no_campaigns": lambda t: {k: v for k, v in t.items() if k != "campaigns"},
    "tiles_not_list": lambda t: {**t, "campaigns": {"c0": {"tiles": 3}}},
    "matrix_3x3": lambda t: _tile(t, matrix=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
    "matrix_all_zero": lambda t: _tile(t, matrix=[[0] * 4] * 4),
    "matrix_scaled": lambda t: _tile(t, matrix=[[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]),
    "matrix_text": lambda t: _tile(t, matrix=[["a"] * 4] * 4),
    "matrix_nan": lambda t: _tile(t, matrix=[[float("nan")] * 4] * 4),
    "tile_missing": lambda t: {**t, "campaigns": {"c0": {"tiles": [{"matrix": np.eye(4).tolist()}]}}},
    "tile_size_negative": lambda t: {**t, "tile_size": -5},
    "campaign_missing": lambda t: {**t, "campaigns": {"other": t["campaigns"]["c0"]}},
}
for _name, _func in _TRANSFORM_EDITS.items():
    case(f"transforms_{_name}")(_transforms_edit(_func))


_RENDER_ARGS = {"huge": ["--width", "100000", "--height", "100000"], "tiny": ["--width", "8"],
                "not_png": ["--out-name", "x.jpg"], "max_points_zero": ["--max-points", "0"],
                "color_unknown": ["--color", "rainbow"]}
for _name, _a in _RENDER_ARGS.items():
    def _render(world, d, a=_a):
        a = list(a)
        out = d / "out" / "r.png"
        if a[:1] == ["--out-name"]:
            out, a = d / "out" / a[1], []
        return "render", [world.transfer / "c0", "--out", out, "-q", *a], d / "out"
    case(f"render_{_name}")(_render)
@case("evaluate_out_is_a_file")
def _(world, d):
    (d / "out").write_text("precious\n")
    return "evaluate", ["--in", world.transfer, "--out", d / "out", "-q"], d / "elsewhere"


@case("cluster_out_is_a_file")
def _(world, d):
    (d / "out").write_text("precious\n")
    return "cluster", ["--in", world.transfer, "--out", d / "out", "-q"], d / "elsewhere"


case("evaluate_in_missing")(lambda world, d: ("evaluate", ["--in", d / "nope", "--out", d / "out", "-q"], d / "out"))


# -- pipeline configs (refused before the first stage) ---------------------------------------------------

def _pipeline(world, d, text, dataset=True):
    head = f'out_dir = "{(d / "out").as_posix()}"\n' + (f'dataset = "{world.dataset.as_posix()}"\n' if dataset else "")
    (d / "p.toml").write_text(head + text)
    return "pipeline", [d / "p.toml", "-q"], d / "out"


_PIPELINE_TEXTS = {
    "cluster_k_negative": "[cluster]\nk = -3\n",
    "transfer_voxel_bool": "[transfer]\nvoxel_size = true\n",
    "transfer_occlusion_unknown": '[transfer]\nocclusion = "xray"\n',
    "min_coverage_two": "[transfer]\nmin_coverage = 2.0\n",
    "unknown_key": "[clusterr]\nk = 3\n",
    "unknown_stage_key": "[cluster]\nkk = 3\n",
    "test_size_big": "[clean]\ntest_size = 1.5\n",
    "export_format_unknown": '[export]\nformats = ["xyz"]\n',
    "render_huge": "[render]\nwidth = 100000\n",
    "workers_zero": "[execution]\nworkers = 0\n",
    "stage_not_table": "cluster = 3\n",
    "not_toml": "[cluster\n",
}
for _name, _text in _PIPELINE_TEXTS.items():
    case(f"pipeline_{_name}")(lambda world, d, t=_text: _pipeline(world, d, t))
case("pipeline_no_dataset")(lambda world, d: _pipeline(world, d, "", dataset=False))
case("pipeline_simulate_preset_unknown")(
    lambda world, d: _pipeline(world, d, '[simulate]\nenabled = true\npreset = "huge"\n', dataset=False))


@case("pipeline_dataset_bad_manifest")
def _(world, d):
    ds = _ds(world, d, lambda m: _camp(m).update(name="../../escape"))
    (d / "p.toml").write_text(f'out_dir = "{(d / "out").as_posix()}"\ndataset = "{ds.as_posix()}"\n')
    return "pipeline", [d / "p.toml", "-q"], d / "out"


@case("pipeline_out_dir_is_a_file")
def _(world, d):
    (d / "outfile").write_text("precious\n")
    (d / "p.toml").write_text(f'out_dir = "{(d / "outfile").as_posix()}"\ndataset = "{world.dataset.as_posix()}"\n')
    return "pipeline", [d / "p.toml", "-q"], d / "elsewhere"


# Wrong types and values in each stage table (toolkit.options.options_from_mapping, value_problems).
_PIPELINE_TYPES = {
    "execution_workers_text": '[execution]\nworkers = "two"\n',
    "execution_scheduler_unknown": '[execution]\nscheduler = "nope"\n',
    "simulate_campaigns_text": '[simulate]\nenabled = true\ncampaigns = "x"\n',
    "segment_batch_float": '[segment]\nenabled = true\nmodel = "labels"\nlabels_from = "x"\nbatch = 1.5\n',
    "transfer_time_window_text": '[transfer]\ntime_window = "x"\n',
    "transfer_margin_list": "[transfer]\nmargin = [1, 2]\n",
    "align_support_text": '[align]\nsupport = "x"\n',
    "align_grid_origin_text": '[align]\ngrid_origin = ["a", "b"]\n',
    "align_max_offset_negative": "[align]\nmax_offset = -1.0\n",
    "occupancy_tile_size_text": '[occupancy]\ntile_size = "x"\n',
    "occupancy_tile_not_a_voxel_multiple": "[occupancy]\ntile_size = 0.07\n",
    "cluster_sample_float": "[cluster]\nsample = 1.5\n",
    "evaluate_figures_text": '[evaluate]\nfigures = "yes"\n',
    "clean_table_int": "[clean]\ntable = 1\n",
    "evaluate_clean_unlabelled_int": "[evaluate_clean]\nunlabelled = 3\n",
    "export_features_int": "[export]\nfeatures = [3]\n",
    "export_features_text": '[export]\nfeatures = "intensity"\n',
    "export_rgb_unknown": '[export]\nrgb = "rainbow"\n',
    "render_width_float": "[render]\nwidth = 1.5\n",
    "report_view_points_text": '[report]\nview_points = "x"\n',
    "report_view_points_negative": "[report]\nview_points = -1\n",
    "transfer_min_confidence_text": '[transfer]\nmin_confidence = "high"\n',
    "transfer_bleed_px_negative": "[transfer]\nbleed_px = -2\n",
    "segment_flip_text": '[segment]\nenabled = true\nmodel = "labels"\nlabels_from = "x"\nflip = "yes"\n',
    "intermediate_unknown": 'intermediate = "zip"\n',
}
for _name, _text in _PIPELINE_TYPES.items():
    case(f"pipeline_{_name}")(lambda world, d, t=_text: _pipeline(world, d, t))


# -- lt-import on spoiled KITTI / nuScenes sources ---------------------------------------------------------

def _import(kind, write, spoil):
    def make(world, d):
        src = d / "src"
        write(src)
        spoil(src)
        return "import_", [kind, src, "--out", d / "out", "-q"], d / "out"
    return make


def _kitti_object(src):
    from toolkit.importers.synthetic import write_kitti_object
    write_kitti_object(src, frames=2, points=400)


def _nuscenes(src):
    from toolkit.importers.synthetic import write_nuscenes
    write_nuscenes(src, points=300)


def _kitti_odometry(src):
    from toolkit.importers.synthetic import write_kitti_odometry
    write_kitti_odometry(src, scans=3, points=300)


def _cut(rel, keep):
    """Keep ``keep`` bytes of ``src/rel`` (negative: drop that many from the end)."""
    def spoil(src):
        data = (src / rel).read_bytes()
        (src / rel).write_bytes(data[:keep] if keep >= 0 else data[:len(data) + keep])
    return spoil


def _write(rel, text):
    return lambda src: (src / rel).write_text(text)


def _cams_2x2(src):
    calib = json.loads((src / "calib.json").read_text())
    for cam in calib["cameras"].values():
        cam["cam2img"] = [[1, 0], [0, 1]]
    (src / "calib.json").write_text(json.dumps(calib))


_IMPORTS = {
    "kitti_object_empty_source": ("kitti-object", lambda s: s.mkdir(), lambda s: None),
    "kitti_object_velodyne_truncated": ("kitti-object", _kitti_object, _cut("velodyne/000000.bin", -5)),
    "kitti_object_velodyne_empty": ("kitti-object", _kitti_object, _cut("velodyne/000000.bin", 0)),
    "kitti_object_calib_empty": ("kitti-object", _kitti_object, _write("calib/000000.txt", "")),
    "kitti_object_calib_truncated": ("kitti-object", _kitti_object, _cut("calib/000000.txt", 120)),
    "kitti_object_calib_missing": ("kitti-object", _kitti_object, lambda s: (s / "calib/000000.txt").unlink()),
    "kitti_object_label_short_row": ("kitti-object", _kitti_object, _write("label_2/000000.txt", "Car 0 0\n")),
    "kitti_object_label_text": ("kitti-object", _kitti_object, _write("label_2/000000.txt", "Car " + "a " * 14 + "\n")),
    "kitti_object_image_missing": ("kitti-object", _kitti_object, lambda s: (s / "image_2/000000.png").unlink()),
    "nuscenes_empty_source": ("nuscenes", lambda s: s.mkdir(), lambda s: None),
    "nuscenes_calib_truncated": ("nuscenes", _nuscenes, _cut("calib.json", 200)),
    "nuscenes_calib_list": ("nuscenes", _nuscenes, _write("calib.json", "[]")),
    "nuscenes_cam2img_2x2": ("nuscenes", _nuscenes, _cams_2x2),
    "nuscenes_sweep_truncated": ("nuscenes", _nuscenes, _cut("x__LIDAR_TOP__1.pcd.bin", -7)),
    "nuscenes_sweep_empty": ("nuscenes", _nuscenes, _cut("x__LIDAR_TOP__1.pcd.bin", 0)),
    "nuscenes_boxes_truncated": ("nuscenes", _nuscenes, _cut("boxes.json", 100)),
    "kitti_odometry_empty_source": ("kitti-odometry", lambda s: s.mkdir(), lambda s: None),
    "kitti_odometry_poses_short_rows": ("kitti-odometry", _kitti_odometry, _write("poses.txt", "1 0 0\n")),
    "kitti_odometry_poses_truncated": ("kitti-odometry", _kitti_odometry,
                                       lambda s: _cut("poses.txt", len((s / "poses.txt").read_bytes()) // 2)(s)),
    "kitti_odometry_label_truncated": ("kitti-odometry", _kitti_odometry, _cut("labels/000001.label", -3)),
    "kitti_odometry_times_short": ("kitti-odometry", _kitti_odometry, _write("times.txt", "0.0\n")),
    "kitti_odometry_calib_empty": ("kitti-odometry", _kitti_odometry, _write("calib.txt", "")),
    "kitti_odometry_velodyne_empty": ("kitti-odometry", _kitti_odometry, _cut("velodyne/000000.bin", 0)),
}
for _name, (_kind, _w, _s) in _IMPORTS.items():
    case(f"import_{_name}")(_import(_kind, _w, _s))
case("import_source_missing")(lambda world, d: ("import_", ["kitti-object", d / "nope", "--out", d / "out", "-q"],
                                                d / "out"))


# -- --config with a key the tool does not know, for every tool that reads one ---------------------------

_CONFIG_TOOLS = {
    "segment": lambda w, d: ["--dataset", w.dataset, "--model", "labels", "--labels-from", w.dataset / "c0" / "labels"],
    "simulate": lambda w, d: ["--out", d / "out"],
    "clean": lambda w, d: ["calibrate", "--in", w.transfer, "--out", d / "out"],
    "import_": lambda w, d: ["kitti-object", d, "--out", d / "out"],
    "cluster": lambda w, d: ["--in", w.transfer, "--out", d / "out"],
    "occupancy": lambda w, d: ["--in", w.transfer, "--out", d / "out"],
    "align": lambda w, d: ["--in", w.transfer, "--out", d / "out"],
    "evaluate": lambda w, d: ["--in", w.transfer, "--out", d / "out"],
    "render": lambda w, d: [w.transfer / "c0", "--out", d / "out" / "r.png"],
    "info": lambda w, d: [w.dataset],
}
for _tool, _argv in _CONFIG_TOOLS.items():
    def _unknown_key(world, d, tool=_tool, argv=_argv):
        return tool, [*argv(world, d), "-q", "--config", _config(d, "no_such_option = 3\n")], d / "out"
    case(f"config_unknown_key_{_tool}")(_unknown_key)


# -- lt-clean smooth (the GT-free cleaner) -------------------------------------------------------------

case("clean_smooth_cell_negative")(lambda world, d: ("clean", ["smooth", "--in", world.transfer, "--out", d / "out",
                                                                "--smooth-cell", "-1", "-q"], d / "out"))
case("clean_smooth_no_out")(lambda world, d: ("clean", ["smooth", "--in", world.transfer, "-q"], d / "out"))


@case("clean_smooth_output_exists")
def _(world, d):
    (d / "out").mkdir()
    assert run_tool("clean", ["smooth", "--in", world.transfer, "--out", d / "out", "-q"], cwd=d).rc == 0
    return "clean", ["smooth", "--in", world.transfer, "--out", d / "out", "-q"], d / "out"


# -- a legitimate run that labels nothing: warned, and refused with --min-coverage -------------------------

@case("transfer_far_points_min_coverage")
def _(world, d):
    from badinputs import shift_strips
    ds = _ds(world, d)
    shift_strips(ds, [1e6, 1e6, 0.0])
    return _transfer(ds, d, "--min-coverage", "0.01")


# Each case costs one child process (~2.5 CPU-s of imports and work): the fast suite runs one or a
# few cases per family and per defect of issue 16; `-m slow` runs the whole corpus.
FAST = {
    "manifest_campaign_name_dotdot", "manifest_campaign_name_absolute", "manifest_campaign_name_newline",
    "manifest_campaign_name_subdir_dot", "manifest_campaign_names_collide_case", "manifest_two_strips_one_file_name",
    "manifest_camera_name_separator", "manifest_image_stem_control_char", "manifest_camera_distortion_1e30",
    "manifest_camera_width_text", "manifest_not_toml", "manifest_symlink_loop", "manifest_campaign_strip_missing",
    "images_time_outside_trajectory", "images_header_lacks_time", "label_png_truncated", "label_png_oversized_header",
    "info_deep_label_png_truncated", "trajectory_unsorted", "trajectory_empty", "strip_truncated_60pct",
    "strip_no_gps_time", "strip_laz_pointwise_compressor", "strip_gt_label_200", "sample_simple_laz_truncated_50pct",
    "sample_simple_laz_pointwise_compressor", "transfer_config_voxel_size_text", "transfer_config_voxel_size_bool",
    "transfer_workers_zero", "transfer_out_is_a_file", "transfer_output_exists", "model_json_list",
    "model_booster_absolute_path", "model_booster_dotdot", "booster_truncated_10pct", "booster_truncated_in_trees",
    "booster_no_num_cat", "cluster_n_init_zero", "cluster_sample_zero", "transforms_matrix_all_zero",
    "transforms_matrix_text", "transforms_a_list", "render_huge", "pipeline_cluster_k_negative",
    "pipeline_transfer_voxel_bool", "pipeline_dataset_bad_manifest", "pipeline_out_dir_is_a_file",
    "pipeline_execution_scheduler_unknown", "pipeline_export_rgb_unknown", "pipeline_occupancy_tile_not_a_voxel_multiple",
    "import_kitti_object_velodyne_empty", "import_nuscenes_sweep_empty", "import_kitti_odometry_velodyne_empty",
    "import_kitti_object_velodyne_truncated", "config_unknown_key_segment", "config_unknown_key_import_",
    "transfer_min_confidence_two", "pipeline_intermediate_unknown", "clean_smooth_cell_negative",
    "clean_smooth_output_exists", "transfer_objects_unknown", "transfer_config_objects_unknown",
    "clean_apply_guard_unknown",
}


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in CASES])
def test_bad_input_is_refused(world, tmp_path, name):
    d = tmp_path / "case"
    d.mkdir()
    tool, argv, out_dir = CASES[name](world, d)
    roots = (world.root, d)
    before = snapshot(*roots)
    res = run_tool(tool, argv, cwd=d)
    check_refused(res, before, snapshot(*roots), out_dir, roots)


def test_corpus_is_large_enough():
    assert len(CASES) >= 80, len(CASES)
    assert FAST <= set(CASES), FAST - set(CASES)
