"""toolkit.transfer.run, the transfer stage as one library call (issue 17): the same bytes as
lt-transfer, options that clone and travel, bad options refused with the option's name."""

from __future__ import annotations

import dataclasses
import datetime
import pickle
import shutil

import laspy
import pytest

import toolkit.transfer
from toolkit.dataset import open_dataset
from toolkit.errors import InputError, OutputExistsError
from toolkit.options import options_from_mapping, options_to_dict
from toolkit.transfer import TransferOptions, TransferReport, load_options
from tools import simulate
from tools import transfer as tool


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "sim"
    assert simulate.run(["--preset", "tiny", "--seed", "0", "--campaigns", "1", "--out", str(out), "-q"]) == 0
    return out


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_library_call_writes_the_bytes_of_the_cli(tiny, tmp_path):
    out = tmp_path / "out"
    assert tool.run(["--dataset", str(tiny), "--out", str(out), "-q", "--far-level", "1"]) == 0
    by_cli = _files(out)
    shutil.rmtree(out)
    # One line from a notebook, into the same directory (transfer.json names its outputs' paths).
    report = toolkit.transfer.run(open_dataset(tiny), out, TransferOptions(far_level=1))
    by_library = _files(out)
    assert set(by_library) == set(by_cli) and any(p.suffix == ".laz" for p in by_cli)
    for name in by_cli:
        assert by_library[name] == by_cli[name], name
    assert isinstance(report, TransferReport)
    assert (out / "transfer.json").read_text() == report.to_json()
    assert (out / "transfer.md").read_text() == report.markdown()
    assert report.total["points"] == sum(s["points"] for s in report.strips) > 0
    assert 0.3 < report.seen_share <= 1.0
    # The options it ran with come back from its report, the same object.
    assert load_options(out / "transfer.json") == TransferOptions(far_level=1)
    # No silent overwrite: refused before anything changes.
    with pytest.raises(OutputExistsError):
        toolkit.transfer.run(tiny, out, TransferOptions(far_level=1))
    assert _files(out) == by_library


def test_creation_date_reaches_every_header(tiny, tmp_path):
    day = datetime.date(2021, 3, 4)
    # in one task per strip, and as time blocks merged into the strip (another LasWriter)
    for name, per_task in (("whole", 0), ("blocks", 2)):
        report = toolkit.transfer.run(tiny, tmp_path / name, creation_date=day, images_per_task=per_task)
        assert report.strips and all(
            laspy.open(s["output"]).header.creation_date == day for s in report.strips), name
    assert any(s.get("blocks", 0) > 1 for s in report.strips)      # the blocks path ran


def test_options_clone_and_travel():
    o = TransferOptions(occlusion="zbuffer", voxel_size=0.2, margin=0.3, time_window=None, edge_px=2)
    assert pickle.loads(pickle.dumps(o)) == o                                  # to a Dask worker and back
    assert options_from_mapping(TransferOptions, options_to_dict(o)) == o     # through JSON / TOML
    c = dataclasses.replace(o, voxel_size=0.05)
    assert c.voxel_size == 0.05 and o.voxel_size == 0.2 and c.occlusion == "zbuffer"
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.voxel_size = 1.0


@pytest.mark.parametrize("table, where", [
    ({"voxel_size": 0}, "--voxel-size"),
    ({"occlusion": "xray"}, "--occlusion"),
    ({"voxel": 0.1}, "voxel"),
    ({"levels": "five"}, "levels"),
    ({"time_window": -1.0}, "--time-window"),
    ({"ego_gap": -1.0}, "--ego-gap"),
    ({"ego_reach": -0.5}, "--ego-reach"),
    ({"ego_margin": "yes"}, "ego_margin"),
])
def test_bad_option_names_it(table, where):
    with pytest.raises(InputError) as exc:
        options_from_mapping(TransferOptions, table, "cfg")
    assert where in exc.value.where


def test_bad_run_keywords_are_refused_before_writing(tiny, tmp_path):
    for kwargs, where in (({"images_per_task": -1}, "--images-per-task"), ({"min_coverage": 2.0}, "--min-coverage")):
        with pytest.raises(InputError) as exc:
            toolkit.transfer.run(tiny, tmp_path / "out", **kwargs)
        assert exc.value.where == where
    with pytest.raises(InputError, match="TransferOptions"):
        toolkit.transfer.run(tiny, tmp_path / "out", {"voxel_size": 0.1})
    assert not (tmp_path / "out").exists()


def test_load_options_reads_lt_transfer_flags_from_toml(tmp_path):
    cfg = tmp_path / "t.toml"
    cfg.write_text("[transfer]\nexact-trace = true\nno_parallax = true\nzbuffer_tolerance = 0.3\ntime_window = 0\n"
                   "workers = 2\n")
    assert load_options(cfg) == TransferOptions(trace_per_voxel=False, parallax=False, zbuffer_tol=0.3,
                                                time_window=None)
    cfg.write_text("[transfer]\nfar_levle = 1\n")
    with pytest.raises(InputError) as exc:
        load_options(cfg)
    assert "far_levle" in exc.value.where


def test_pipeline_defaults_are_the_dataclass():
    from toolkit.pipeline.config import DEFAULTS, EXAMPLE, transfer_options

    table = {k: v for k, v in DEFAULTS["transfer"].items()}
    assert transfer_options(table) == TransferOptions()
    assert table["enabled"] is True and table["min_coverage"] == 0.0
    assert f'occlusion = "{TransferOptions().occlusion}"' in EXAMPLE
    assert f"time_window = {TransferOptions().time_window!r}" in EXAMPLE
