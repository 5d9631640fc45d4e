import json

import numpy as np

from toolkit.io.las import LasSource, write_points
from toolkit.export import export_training_set
from toolkit.records import PointCloud


def test_tiles_partition_points_and_keep_labels(tmp_path, rng):
    n = 5000
    xyz = rng.uniform([1000, 2000, 10], [1120, 2080, 20], (n, 3))
    label = rng.choice([0, 2, 13], n).astype(np.uint8)
    keep = (rng.random(n) > 0.2).astype(np.uint8)
    clean = np.where(keep == 1, label, 255).astype(np.uint8)
    pc = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], intensity=rng.integers(0, 65535, n).astype(np.uint16),
                                gps_time=np.arange(n, dtype=float))
    pc = pc.with_fields(label=label, clean_label=clean, keep=keep)
    write_points(tmp_path / "a.laz", pc[: n // 2])
    write_points(tmp_path / "b.laz", pc[n // 2:])
    summary = export_training_set([tmp_path / "a.laz", tmp_path / "b.laz"], tmp_path / "out", tile_size=50.0)
    # 120 m x 80 m starting at (1000, 2000): tiles 20..22 x 40..41.
    assert summary["tiles"] == 6 and summary["points"] == n and summary["kept"] == int(keep.sum())
    total, kept_labels = 0, []
    for tile in sorted((tmp_path / "out" / "npy").glob("tile_*")):
        meta = json.loads((tile / "meta.json").read_text())
        pts = np.load(tile / "points.npy") + np.array(meta["origin"])
        ix, iy = meta["tile"]
        assert (np.floor(pts[:, 0] / 50) == ix).all() and (np.floor(pts[:, 1] / 50) == iy).all()
        labels = np.load(tile / "labels.npy")
        assert len(labels) == len(pts) == meta["points"]
        kept_labels.append(labels[labels != 255])
        total += len(pts)
    assert total == n
    assert np.array_equal(np.sort(np.concatenate(kept_labels)), np.sort(label[keep == 1]))
    laz = sum(LasSource(p).point_count for p in (tmp_path / "out" / "laz").glob("*.laz"))
    assert laz == n
    cmap = json.loads((tmp_path / "out" / "npy" / "class_map.json").read_text())
    assert cmap["ignore_index"] == 255 and cmap["classes"][13]["name"] == "car"


def test_run_is_the_export_with_checks_first_and_the_given_date(tmp_path, rng):
    """toolkit.export.run: the same files as export_training_set, every LAS header dated as asked,
    bad options and an existing export refused before anything is written."""
    import datetime

    import pytest

    from toolkit import ExportOptions, OutputExistsError, export
    from toolkit.errors import InputError
    from toolkit.pipeline.runner import hash_tree

    n = 3000
    xyz = rng.uniform([0, 0, 0], [90, 40, 5], (n, 3))
    label = rng.choice([0, 8, 13], n).astype(np.uint8)
    pc = PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2],
                                intensity=rng.integers(0, 65535, n).astype(np.uint16)).with_fields(label=label)
    write_points(tmp_path / "in" / "c0" / "s.laz", pc)
    day = datetime.date(2020, 2, 29)
    summary = export_training_set([tmp_path / "in" / "c0" / "s.laz"], tmp_path / "ref", tile_size=30.0,
                                  creation_date=day)
    report = export.run(tmp_path / "in", tmp_path / "out", ExportOptions(tile_size=30.0), creation_date=day)
    assert report.to_dict() == summary and report.tiles == 6 and report.points == n
    assert hash_tree(tmp_path / "out" / "npy") == hash_tree(tmp_path / "ref" / "npy")
    assert hash_tree(tmp_path / "out" / "laz") == hash_tree(tmp_path / "ref" / "laz")
    for tile in (tmp_path / "out" / "laz").glob("*.laz"):
        assert LasSource(tile).header.creation_date == day
    before = hash_tree(tmp_path / "out")
    with pytest.raises(OutputExistsError):
        export.run(tmp_path / "in", tmp_path / "out", ExportOptions(tile_size=30.0))
    with pytest.raises(InputError, match="export.rgb"):
        export.run(tmp_path / "in", tmp_path / "out", ExportOptions(rgb="rainbow"), overwrite=True)
    assert hash_tree(tmp_path / "out") == before
    with pytest.raises(InputError, match="export.tile_size"):
        export.run(tmp_path / "in", tmp_path / "new", ExportOptions(tile_size=0.0))
    assert not (tmp_path / "new").exists()
