"""lt-pipeline on an imported real-style dataset: one frames campaign, no trajectory, no ground truth.

The example configuration, pointed at the dataset, runs to the report; every stage that cannot
apply is skipped with one line saying why.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from conftest import shared_path
from toolkit.dataset import open_dataset
from toolkit.importers import synthetic
from tools import import_, pipeline

NOT_APPLICABLE = ("align", "occupancy", "cluster", "clean", "evaluate_clean")
# evaluate runs: the imported label_2 boxes give the scorecard (lt-evaluate --boxes), no per-point truth needed


def _example(tmp_path, dataset, **sections) -> str:
    from toolkit.pipeline.config import EXAMPLE

    text = EXAMPLE.replace('dataset = ""', f'dataset = "{dataset}"').replace(
        'out_dir = "pipeline_out"', f'out_dir = "{tmp_path / "out"}"')
    for section, body in sections.items():
        start = text.index(f"[{section}]")
        end = text.index("\n[", start + 1)
        text = text[:start] + f"[{section}]\n{body}\n" + text[end + 1:]
    path = tmp_path / "pipeline.toml"
    path.write_text(text)
    return str(path)


def _statuses(out: str) -> dict:
    rows = {}
    for line in out.splitlines():
        parts = line.split()
        if parts and parts[0] in pipeline.STAGE_ORDER and len(parts) >= 3:
            rows[parts[0]] = (parts[1], line)
    return rows


@pytest.fixture(scope="module")
def frames_dataset(tmp_path_factory):
    """A synthetic KITTI object split imported by lt-import, with label images where lt-segment writes them."""
    root = tmp_path_factory.mktemp("src") / "training"
    synthetic.write_kitti_object(root, frames=3, seed=4)
    out = tmp_path_factory.mktemp("ds") / "kitti"
    assert import_.run(["kitti-object", str(root), "--out", str(out), "-q"]) == 0
    ds = open_dataset(out)
    c = ds.campaigns[0]
    rng = np.random.default_rng(0)
    for im in c.images:
        cam = ds.cameras[im.camera]
        label = np.where(np.arange(cam.height)[:, None] > cam.height // 2, 0, 2) * np.ones((1, cam.width), int)
        label[rng.random(label.shape) < 0.1] = 13
        Image.fromarray(label.astype(np.uint8)).save(c.label_path_for(im))
    return out


def test_example_pipeline_on_a_frames_dataset_runs_to_the_report(frames_dataset, tmp_path, capsys, caplog):
    config = _example(tmp_path, frames_dataset)
    assert pipeline.run([config]) == 0
    captured = capsys.readouterr()
    rows = _statuses(captured.out)
    assert rows["transfer"][0] == "ran" and rows["export"][0] == "ran" and rows["report"][0] == "ran"
    for name in NOT_APPLICABLE:
        status, line = rows[name]
        assert status == "n/a" and "(" in line, line          # the reason is on the summary line
    assert "single frames" in rows["align"][1] and rows["evaluate"][0] == "ran"
    assert "confident" in rows["clean"][1]
    # one log line per skipped stage (the cluster's "running" line precedes its skip: it learns late)
    err = caplog.messages
    for name in NOT_APPLICABLE:
        assert sum(f"stage {name}: skipped," in line for line in err) == 1, name
        if name != "cluster":
            assert not any(f"stage {name}: running" in line for line in err), name
    out = tmp_path / "out"
    assert not (out / "04_align").exists() and not (out / "07_evaluate" / "evaluation.json").exists()
    assert json.loads((out / "07_evaluate" / "scorecard.json").read_text())["original"]["in_view"] > 0
    # the training set: one tile per frame, each in its own sensor coordinates
    ds = open_dataset(frames_dataset)
    tiles = sorted(p.name for p in (out / "10_export" / "npy").iterdir() if p.is_dir())
    assert tiles == [f"frame_{s.stem}" for s in ds.campaigns[0].strips]
    meta = json.loads((out / "10_export" / "npy" / tiles[0] / "meta.json").read_text())
    assert meta["origin"][:2] == [0.0, 0.0]
    report = (out / "12_report" / "report.md").read_text()
    assert "Stages that could not apply" in report and "single frames" in report
    assert "Label quality against 3-D boxes" in report
    assert (out / "11_render" / "overlay.png").exists()
    # a rerun skips what is up to date and gives the same answers
    assert pipeline.run([config]) == 0
    again = _statuses(capsys.readouterr().out)
    assert again["transfer"][0] == "skipped" and all(again[n][0] == "n/a" for n in NOT_APPLICABLE)
    assert again["evaluate"][0] == "skipped"


def test_without_label_images_the_error_says_segment_must_be_on(tmp_path, capsys):
    root = tmp_path / "training"
    synthetic.write_kitti_object(root, frames=1)
    ds = tmp_path / "ds"
    assert import_.run(["kitti-object", str(root), "--out", str(ds), "-q"]) == 0
    assert pipeline.run([_example(tmp_path, ds)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "[segment]" in err[0] and "weights" in err[0], err


def test_confident_cleaning_runs_without_ground_truth(frames_dataset, tmp_path, capsys):
    """clean.apply = "confident" needs no truth: it runs (no Table 1, no v_norm); evaluate_clean still cannot."""
    config = _example(tmp_path, frames_dataset, clean='enabled = true\napply = "confident"\nmax_points = 20000',
                      cluster="enabled = false", render="enabled = false")
    assert pipeline.run([config]) == 0
    rows = _statuses(capsys.readouterr().out)
    assert rows["clean"][0] == "ran" and rows["evaluate_clean"][0] == "n/a"
    assert "ground truth" in rows["evaluate_clean"][1]
    assert not (tmp_path / "out" / "08_clean" / "table").exists()


@pytest.mark.slow
@pytest.mark.shared_data
def test_example_pipeline_on_the_imported_kitti_sample(tmp_path, capsys):
    src = shared_path("kitti_object", "training")
    weights = shared_path("espnet_cityscapes", "decoder", "espnet_p_2_q_8.pth")
    ds = tmp_path / "kitti"
    assert import_.run(["kitti-object", str(src), "--out", str(ds), "-q"]) == 0
    config = _example(tmp_path, ds, segment=f'enabled = true\nmodel = "espnet"\nweights = "{weights}"')
    assert pipeline.run([config]) == 0
    rows = _statuses(capsys.readouterr().out)
    assert rows["segment"][0] == "ran" and rows["transfer"][0] == "ran" and rows["report"][0] == "ran"
    for name in ("align", "occupancy", "clean", "evaluate_clean"):
        assert rows[name][0] == "n/a", rows[name]
    assert rows["evaluate"][0] == "ran"                        # against the label_2 boxes
    transfer = json.loads((tmp_path / "out" / "03_transfer" / "transfer.json").read_text())
    assert transfer["total"]["points"] == sum((src / "velodyne" / f"{k:06d}.bin").stat().st_size // 16 for k in range(3))
    assert transfer["total"]["seen"] > 20_000                  # the in-image points of three frames got votes
    assert (tmp_path / "out" / "12_report" / "report.html").exists()
