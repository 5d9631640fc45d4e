"""The dataset manifest: a small valid dataset opens; every kind of bad value is reported with its key."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from toolkit.dataset import camera_table, open_dataset, write_image_list, write_manifest
from toolkit.errors import InputError, ManifestError
from toolkit.geometry import Camera, Pose
from toolkit.io.las import write_points
from toolkit.records import PointCloud

# body_from_camera of a camera looking forward (body x forward, y left, z up; camera x right,
# y down, z forward): camera x -> body -y, camera y -> body -z, camera z -> body x.
FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _make_dataset(root, n_images=3):
    """A tiny but complete dataset: two cameras, one campaign with trajectory, images and a strip."""
    (root / "c1" / "images").mkdir(parents=True)
    t = np.arange(100.0, 110.0 + 1e-9, 0.1)
    traj = np.column_stack([t, 550_000 + 10 * (t - 100), np.full_like(t, 5_800_000), np.full_like(t, 50),
                            np.zeros_like(t), np.zeros_like(t), np.full_like(t, 0.1)])
    np.savetxt(root / "c1" / "trajectory.csv", traj, delimiter=",", header="t,x,y,z,roll,pitch,yaw", comments="",
               fmt="%.6f")
    rows = []
    for i in range(n_images):
        name = f"c1/images/img_{i:03d}.jpg"
        (root / name).write_bytes(b"jpeg")
        rows.append({"image": name, "camera": "rear" if i % 2 else "front", "time": 101.0 + i})
    write_image_list(root / "c1" / "images.csv", rows)
    n = 50
    rng = np.random.default_rng(1)
    cloud = PointCloud.from_fields(x=550_000 + rng.uniform(0, 100, n), y=5_800_000 + rng.uniform(-5, 5, n),
                                   z=rng.uniform(45, 55, n), gps_time=np.linspace(100, 110, n))
    write_points(root / "c1" / "strip_000.laz", cloud)
    front = Camera("front", 640, 480, 500.0, 500.0, 319.5, 239.5, (-0.1, 0.01, 0.0, 0.0, 0.0),
                   Pose(FRONT, np.array([1.0, 0.0, 1.8])))
    manifest = {
        "dataset": {"name": "tiny", "format_version": 1, "label_set": "cityscapes"},
        "crs": {"epsg": 25832, "origin": [550_000.0, 5_800_000.0, 0.0]},
        "cameras": {"front": camera_table(front),
                    "rear": {"width": 640, "height": 480, "fx": 510.0, "fy": 505.0, "cx": 320.0, "cy": 240.0,
                             "rotation_quaternion": [0.5, -0.5, -0.5, 0.5], "lever_arm": [-1.0, 0.0, 1.8],
                             "time_offset": 0.02}},
        "campaigns": [{"name": "2017-03", "trajectory": "c1/trajectory.csv", "images": "c1/images.csv",
                       "strips": ["c1/strip_000.laz"], "ground_truth": "field:gt_label"}],
    }
    write_manifest(root / "dataset.toml", manifest, overwrite=True)
    return manifest


def _problems(root, manifest, deep=False) -> dict[str, str]:
    write_manifest(root / "dataset.toml", manifest, overwrite=True)
    with pytest.raises(ManifestError) as info:
        open_dataset(root, deep=deep)
    err = info.value
    assert "\n" not in err.line()
    return dict(err.problems)


@pytest.fixture
def tiny(tmp_path):
    return tmp_path, _make_dataset(tmp_path)


def test_valid_dataset_opens(tiny):
    root, _ = tiny
    ds = open_dataset(root, deep=True)
    assert ds.name == "tiny" and ds.epsg == 25832 and ds.label_set.name == "cityscapes"
    np.testing.assert_array_equal(ds.origin, [550_000.0, 5_800_000.0, 0.0])
    assert set(ds.cameras) == {"front", "rear"}
    rear = ds.cameras["rear"]
    assert (rear.fx, rear.fy, rear.time_offset) == (510.0, 505.0, 0.02)
    np.testing.assert_allclose(rear.mounting.R @ rear.mounting.R.T, np.eye(3), atol=1e-12)
    # The quaternion [0.5, -0.5, -0.5, 0.5] is the rear-looking boresight: optical axis = body -x.
    np.testing.assert_allclose(rear.mounting.R @ [0, 0, 1], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(ds.cameras["front"].distortion, (-0.1, 0.01, 0, 0, 0))
    [c] = ds.campaigns
    assert c.name == "2017-03" and c.ground_truth_field == "gt_label" and len(c.strips) == 1
    assert len(c.images) == 3 and [im.camera for im in c.images] == ["front", "rear", "front"]
    assert c.trajectory.start == pytest.approx(100.0) and c.trajectory.end == pytest.approx(110.0)
    assert ds.campaign("2017-03") is c and ds.campaign(0) is c
    with pytest.raises(InputError, match="no campaign"):
        ds.campaign("nope")


@pytest.mark.parametrize("edit, key, words", [
    (lambda m: m["campaigns"][0].update(trajectory="c1/nope.csv"), "campaigns[0].trajectory", "not found"),
    (lambda m: m["cameras"]["front"].update(distortion=[0.1, 0.0, 0.0]), "cameras.front.distortion", "got 3"),
    (lambda m: m["cameras"]["front"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0.1, 1]]), "cameras.front.rotation",
     "not a rotation"),
    (lambda m: m["cameras"]["front"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "cameras.front.rotation",
     "det +1"),
    (lambda m: m["cameras"]["rear"].update(focal=500.0), "cameras.rear.focal", "unknown key"),
    (lambda m: m["cameras"]["rear"].update(fy=-5.0), "cameras.rear.fy", "must be > 0"),
    (lambda m: m["cameras"]["rear"].update(rotation_quaternion=[0, 0, 0, 0]), "cameras.rear.rotation_quaternion",
     "zero"),
    (lambda m: m["campaigns"].append(dict(m["campaigns"][0])), "campaigns[1].name", "duplicate"),
    (lambda m: m["campaigns"][0].update(strips=["c1/strip_000.laz", "c1/missing.laz"]), "campaigns[0].strips[1]",
     "not found"),
    (lambda m: m["campaigns"][0].update(trajectroy="x.csv"), "campaigns[0].trajectroy", "unknown key"),
    (lambda m: m["crs"].update(epsg="25832"), "crs.epsg", "integer"),
    (lambda m: m["cameras"].update(side=3), "cameras.side", "must be a table"),
])
def test_each_bad_value_is_reported_with_its_key(tiny, edit, key, words):
    root, manifest = tiny
    bad = copy.deepcopy(manifest)
    edit(bad)
    problems = _problems(root, bad)
    assert key in problems, problems
    assert words in problems[key]


def test_image_list_missing_a_column(tiny):
    root, manifest = tiny
    (root / "c1" / "images.csv").write_text("image,time\nc1/images/img_000.jpg,101.0\n")
    problems = _problems(root, manifest)
    assert "camera" in problems["campaigns[0].images"]


def test_deep_check_finds_exposure_outside_trajectory_and_missing_images(tiny):
    root, manifest = tiny
    open_dataset(root)   # shallow: the files are not looked at
    write_image_list(root / "c1" / "images.csv", [
        {"image": "c1/images/img_000.jpg", "camera": "front", "time": 101.0},
        {"image": "c1/images/img_001.jpg", "camera": "front", "time": 250.0},       # after the trajectory
        {"image": "c1/images/gone.jpg", "camera": "rear", "time": 102.0},          # no such file
        {"image": "c1/images/img_002.jpg", "camera": "rear", "time": 109.99},      # + 0.02 s offset: outside
        {"image": "c1/images/img_002.jpg", "camera": "side", "time": 102.0},       # unknown camera
    ])
    open_dataset(root)
    problems = _problems(root, manifest, deep=True)
    assert "outside the trajectory" in problems["campaigns[0].images row 3"]
    assert "gone.jpg not found" in problems["campaigns[0].images row 4"]
    assert "outside the trajectory" in problems["campaigns[0].images row 5"]
    assert "'side'" in problems["campaigns[0].images row 6"]
    assert "campaigns[0].images row 2" not in problems


def test_deep_check_finds_a_malformed_strip(tiny):
    root, manifest = tiny
    strip = root / "c1" / "strip_000.laz"
    strip.write_bytes(strip.read_bytes()[:400])
    open_dataset(root)
    problems = _problems(root, manifest, deep=True)
    assert "strip_000.laz" in problems["campaigns[0].strips[0]"]


def test_several_problems_are_all_listed(tiny):
    root, manifest = tiny
    bad = copy.deepcopy(manifest)
    bad["campaigns"][0]["trajectory"] = "c1/nope.csv"
    bad["cameras"]["front"]["distortion"] = [0.1]
    bad["cameras"]["rear"]["rotation"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    del bad["cameras"]["rear"]["rotation_quaternion"]
    bad["cameras"]["rear"]["colour"] = "red"
    bad["campaigns"].append(copy.deepcopy(manifest["campaigns"][0]))
    write_manifest(root / "dataset.toml", bad, overwrite=True)
    with pytest.raises(ManifestError) as info:
        open_dataset(root)
    keys = [k for k, _ in info.value.problems]
    assert set(keys) >= {"campaigns[0].trajectory", "cameras.front.distortion", "cameras.rear.rotation",
                         "cameras.rear.colour", "campaigns[1].name"}
    assert "(+" in info.value.line()   # the one line says more problems follow
    report = info.value.report().splitlines()
    assert len(report) == len(keys) and all(line.startswith(k) for line, k in zip(report, keys))


def test_not_a_manifest(tmp_path):
    with pytest.raises(InputError, match="manifest not found"):
        open_dataset(tmp_path)
    (tmp_path / "dataset.toml").write_text("[dataset\nname=")
    with pytest.raises(InputError, match="not valid TOML"):
        open_dataset(tmp_path)
    (tmp_path / "dataset.toml").write_text('crs = 5\ncampaigns = [1]\n')
    with pytest.raises(ManifestError) as info:
        open_dataset(tmp_path)
    keys = dict(info.value.problems)
    assert {"crs", "cameras", "campaigns[0]"} <= set(keys)
