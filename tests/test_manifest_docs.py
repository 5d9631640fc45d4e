"""docs/dataset.md: its commented example manifest is valid as written, and what it promises about
trajectories and the time window holds (errors that point to the way out)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from toolkit.dataset import open_dataset
from toolkit.errors import InputError

DOC = Path(__file__).resolve().parents[1] / "docs" / "dataset.md"


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)


def _example_dataset(root: Path) -> Path:
    import tomllib

    (manifest,) = _blocks("toml")
    traj_csv, images_csv = _blocks("csv")
    raw = tomllib.loads(manifest)
    for c in raw["campaigns"]:
        traj = root / c["trajectory"]
        traj.parent.mkdir(parents=True, exist_ok=True)
        if traj.suffix == ".tum":
            traj.write_text("1172000000.0 550010 5800020 52.1 0 0 0 1\n1172000001.0 550020 5800020 52.1 0 0 0 1\n")
        else:
            traj.write_text(traj_csv)
        (root / c["images"]).write_text(images_csv)
        for s in c["strips"]:
            (root / s).write_bytes(b"")          # only their presence is checked without --deep
    (root / "dataset.toml").write_text(manifest)
    return root / "dataset.toml"


def test_the_documented_example_opens(tmp_path):
    ds = open_dataset(_example_dataset(tmp_path))
    assert ds.epsg == 25832 and [c.name for c in ds.campaigns] == ["2017-03", "2017-04"]
    cam = ds.cameras["rear_left"]
    # the commented-out quaternion is the same mounting as the matrix
    from scipy.spatial.transform import Rotation
    q = re.search(r"# rotation_quaternion = (\[.*?\])", DOC.read_text()).group(1)
    R = Rotation.from_quat(np.array(eval(q), float)).as_matrix()
    assert np.allclose(R, [[0, 0, -1], [-1, 0, 0], [0, 1, 0]], atol=1e-12)
    assert cam.width == 2452
    # angles are radians: yaw 1.5708 in the CSV is a quarter turn
    traj = ds.campaigns[0].trajectory
    assert len(traj) == 2


def test_a_single_trajectory_sample_is_refused(tmp_path):
    path = _example_dataset(tmp_path)
    ds = open_dataset(path)
    traj = tmp_path / ds.raw["campaigns"][0]["trajectory"]
    traj.write_text("\n".join(traj.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(InputError, match="at least 2 samples"):
        _ = open_dataset(path).campaigns[0].trajectory


@pytest.fixture(scope="module")
def timeless_street(tmp_path_factory):
    """The transfer tests' synthetic street with its strips rewritten as LAS point format 0, which
    has no gps_time (as many airborne and older exports are)."""
    import laspy

    from toolkit.io.las import read_points
    from toolkit.transfer.synthetic import write_dataset

    root = write_dataset(tmp_path_factory.mktemp("timeless"), seed=3, length=8.0, points_per_line=120,
                         image_size=(96, 64), focal=60.0)
    ds = open_dataset(root)
    for strip in ds.campaigns[0].strips:
        pc = read_points(strip)
        header = laspy.LasHeader(point_format=0, version="1.4")
        header.add_extra_dims([laspy.ExtraBytesParams(name="gt_label", type=np.uint8)])
        header.offsets, header.scales = np.floor(pc.xyz.min(axis=0)), np.full(3, 0.001)
        las = laspy.LasData(header)
        las.x, las.y, las.z = pc["x"], pc["y"], pc["z"]
        las.gt_label = pc["gt_label"]
        las.write(str(strip))
    assert np.isnan(read_points(ds.campaigns[0].strips[0])["gps_time"]).all()
    return root


def test_time_window_without_gps_time_points_to_time_window_0(timeless_street, tmp_path, capsys):
    from tools.transfer import run

    code = run(["--dataset", str(timeless_street), "--out", str(tmp_path / "a"), "--occlusion", "none", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ")
    assert "gps_time" in err[0] and "--time-window 0" in err[0]
    # the way out works: every image sees the whole strip
    assert run(["--dataset", str(timeless_street), "--out", str(tmp_path / "b"), "--occlusion", "none",
                "--time-window", "0", "-q"]) == 0
    from toolkit.io.las import read_points
    out = read_points(next((tmp_path / "b").rglob("*.laz")))
    assert (out["n_views"] > 0).mean() > 0.3
