"""The simulator: datasets a reader accepts, exact truth, each noise source doing what it claims.

The label checks project every point into every image with toolkit.geometry.Camera (the way a
naive label transfer would, without occlusion handling) and compare the label found there with
the point's gt_label. With every noise source off that transfer is exact; each test then switches
on one source and checks that wrong labels appear, and only where that source says.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from toolkit.dataset import open_dataset
from toolkit.errors import InputError
from toolkit.geometry import Pose, Trajectory
from toolkit.io.las import read_points
from toolkit.simulate import PRESETS, parse_noise, simulate_dataset
from toolkit.simulate import scene as S
from toolkit.simulate.campaign import setup_campaign, _pixel_rays
from toolkit.simulate.cameras import world_dirs
from toolkit.simulate.noise import CONFUSIONS, OBJECT_CONFUSIONS, SMALL_CLASSES, NoiseConfig, segmenter
from toolkit.simulate.presets import SimConfig

MOVER_CLASSES = (S.PERSON, S.RIDER, S.CAR, S.BICYCLE)

# A small street with dense traffic: a dataset in about a second.
MICRO = replace(PRESETS["tiny"], name="micro", layout=S.StreetLayout(length=32.0), campaigns=1,
                pulse_rate=5000.0, image_size=(160, 120), focal=106.0, trigger_distance=6.0,
                traffic=S.Traffic(persons=18.0, riders=8.0, oncoming_cars=6.0, standing_share=0.0))


def make(tmp_path_factory, name: str, noise: str, cfg: SimConfig = MICRO, seed: int = 3) -> Path:
    out = tmp_path_factory.mktemp(name)
    simulate_dataset(replace(cfg, noise=parse_noise(noise)), seed, out, overwrite=True)
    return out


def naive_transfer(root: Path, labels: str = "labels", cameras: dict | None = None, trajectory: str | None = None):
    """(point index, label, image index) for every point projected into every image of campaign 0."""
    ds = open_dataset(root, deep=True)
    c = ds.campaigns[0]
    pts = [read_points(p) for p in c.strips]
    xyz = np.concatenate([p.xyz for p in pts])
    gt = np.concatenate([p["gt_label"] for p in pts])
    inst = np.concatenate([p["gt_instance"] for p in pts])
    traj = Trajectory.read(root / trajectory) if trajectory else c.trajectory
    cams = cameras or ds.cameras
    out_p, out_l, out_i, out_truth_px = [], [], [], []
    for k, im in enumerate(c.images):
        cam = cams[im.camera]
        proj = cam.project(xyz, cam.pose_at(traj, im.time))
        idx = np.flatnonzero(proj.valid)
        with np.errstate(invalid="ignore"):              # NaN pixels of invalid points
            r, col = proj.pixel_indices()
        lab = cv2.imread(str(root / c.name / labels / (im.path.stem + ".png")), cv2.IMREAD_UNCHANGED)
        truth = cv2.imread(str(root / c.name / "truth_labels" / (im.path.stem + ".png")), cv2.IMREAD_UNCHANGED)
        out_p.append(idx)
        out_l.append(lab[r[idx], col[idx]])
        out_truth_px.append(truth[r[idx], col[idx]])
        out_i.append(np.full(len(idx), k))
    return dict(xyz=xyz, gt=gt, inst=inst, p=np.concatenate(out_p), label=np.concatenate(out_l),
                truth_px=np.concatenate(out_truth_px), image=np.concatenate(out_i), ds=ds)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return make(tmp_path_factory, "clean", "none")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    simulate_dataset(PRESETS["tiny"], 1, out)
    return out


# -- the dataset is a real one -------------------------------------------------------------------

def test_tiny_opens_deep_and_has_everything(tiny):
    ds = open_dataset(tiny, deep=True)
    assert ds.epsg == 25832 and len(ds.cameras) >= 2 and len(ds.campaigns) == 2
    for c in ds.campaigns:
        assert c.labels_dir is not None and c.ground_truth_field == "gt_label"
        traj = c.trajectory
        assert (len(traj) - 1) / (traj.end - traj.start) >= 100.0
        assert len(c.images) >= 10
        for im in c.images[:3]:
            rgb = cv2.imread(str(im.path), cv2.IMREAD_UNCHANGED)
            lab = cv2.imread(str(c.label_path_for(im)), cv2.IMREAD_UNCHANGED)
            assert rgb.ndim == 3 and rgb.shape[2] == 3 and lab.dtype == np.uint8 and lab.shape == rgb.shape[:2]
        pc = read_points(c.strips[0])
        for f in ("gps_time", "intensity", "strip_id", "campaign_id", "gt_label", "gt_instance"):
            assert f in pc.field_names
        # UTM-like float64 coordinates near the origin; times inside the trajectory.
        assert 5.4e5 < pc["x"].mean() < 5.6e5 and 5.7e6 < pc["y"].mean() < 5.9e6
        assert traj.covers(pc["gps_time"]).all()
        assert (pc["campaign_id"] == c.index).all()
    truth = json.loads((tiny / "truth.json").read_text())
    assert truth["seed"] == 1 and truth["preset"] == "tiny" and len(truth["campaigns"]) == 2
    assert np.asarray(truth["campaigns"][1]["georef"]).shape == (4, 4)
    assert {"car", "person"} <= {v["class"] for v in truth["instances"].values()}


def test_campaigns_share_the_street_but_not_everything(tiny):
    truth = json.loads((tiny / "truth.json").read_text())
    parked = {int(k): v for k, v in truth["instances"].items() if v["kind"] == "parked"}
    shared = [k for k, v in parked.items() if len(v["campaigns"]) == 2]
    own = [k for k, v in parked.items() if len(v["campaigns"]) == 1]
    assert shared and own                          # some parked cars stay, some change
    movers = [v for v in truth["instances"].values() if v["kind"] == "moving"]
    assert all(len(v["campaigns"]) == 1 for v in movers)
    G = [np.asarray(c["georef"]) for c in truth["campaigns"]]
    shifts = [np.linalg.norm(g[:3, 3] + g[:3, :3] @ [550000.0, 5800000.0, 50.0] - [550000.0, 5800000.0, 50.0]) for g in G]
    assert all(0.005 < s_ < 1.0 for s_ in shifts) and not np.allclose(G[0], G[1])
    summary = truth["campaigns"][1]["georef_at_centre"]
    c = np.asarray(summary["centre"])
    assert np.allclose(G[1][:3, :3] @ c + G[1][:3, 3] - c, summary["shift_m"])
    ds = open_dataset(tiny)
    static_ids = [set(np.unique(read_points(p)["gt_instance"]).tolist()) for c in ds.campaigns for p in c.strips[:1]]
    assert len(static_ids[0] & static_ids[1]) > 10  # the same static objects are measured in both


def test_ground_truth_classes_present(tiny):
    ds = open_dataset(tiny)
    gt = np.concatenate([read_points(p)["gt_label"] for c in ds.campaigns for p in c.strips])
    present = set(np.unique(gt).tolist())
    for cls in (S.ROAD, S.SIDEWALK, S.BUILDING, S.POLE, S.VEGETATION, S.TERRAIN, S.CAR, S.PERSON):
        assert cls in present, cls
    assert S.SKY not in present          # the laser never measures sky
    labels = np.concatenate([cv2.imread(str(ds.campaigns[0].label_path_for(im)), 0).ravel()
                             for im in ds.campaigns[0].images])
    assert S.SKY in set(np.unique(labels).tolist())


def test_lt_info_reads_it(tiny, capsys):
    from tools.info import run
    assert run([str(tiny), "--deep"]) == 0
    assert "campaign_01" in capsys.readouterr().out


def test_same_seed_byte_identical(tmp_path):
    cfg = replace(MICRO, traffic=S.Traffic())
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    simulate_dataset(cfg, 5, a)
    simulate_dataset(cfg, 5, b, workers=2)          # worker processes write the same bytes
    simulate_dataset(cfg, 6, c)

    def hashes(root):
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}
    ha, hb, hc = hashes(a), hashes(b), hashes(c)
    assert len(ha) > 20 and ha == hb
    assert ha["dataset.toml"] != hc["dataset.toml"] or ha != hc
    assert ha["campaign_00/strips/strip_000.laz"] != hc["campaign_00/strips/strip_000.laz"]


def test_tool_refuses_to_overwrite(tmp_path, capsys):
    from tools.simulate import run
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert run(["--preset", "tiny", "--campaigns", "1", "--out", str(out), "-q"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert run(["--preset", "tiny", "--noise", "bogus=1", "--out", str(tmp_path / "n"), "-q"]) == 2
    assert "unknown noise source" in capsys.readouterr().err
    assert run(["--seed", "-1", "--out", str(tmp_path / "n"), "-q"]) == 2
    assert run(["--campaigns", "0", "--out", str(tmp_path / "n"), "-q"]) == 2
    assert not (tmp_path / "n").exists()


def test_noise_syntax():
    cfg = parse_noise("none,label_policy=0.7,capture_time=on")
    assert cfg.label_policy == 0.7 and cfg.capture_time == 1.0 and cfg.confusion == 0.0
    assert parse_noise("segmenter=off").boundary == 0.0 and parse_noise("segmenter=off").label_policy > 0
    assert parse_noise("all") == NoiseConfig()
    for bad in ("label_policy=2", "range=-1", "georef=abc", "segmenter=0.3", "what"):
        with pytest.raises(InputError):
            parse_noise(bad)


# -- noise sources, one at a time ------------------------------------------------------------------

def test_all_noise_off_transfer_is_exact(clean):
    t = naive_transfer(clean)
    assert len(t["p"]) > 10_000
    assert np.array_equal(t["label"], t["gt"][t["p"]])          # every point, every image
    # Label images are the truth images, the georeferencing is the identity.
    ds = t["ds"]
    for im in ds.campaigns[0].images:
        a = cv2.imread(str(ds.campaigns[0].label_path_for(im)), 0)
        b = cv2.imread(str(clean / "campaign_00" / "truth_labels" / (im.path.stem + ".png")), 0)
        assert np.array_equal(a, b)
    truth = json.loads((clean / "truth.json").read_text())
    assert np.array_equal(np.asarray(truth["campaigns"][0]["georef"]), np.eye(4))
    # Movers are frozen: every instance is "standing" or static.
    assert not any(v["kind"] == "moving" for v in truth["instances"].values())


def test_label_policy_wrong_only_behind_crowns(tmp_path_factory):
    root = make(tmp_path_factory, "policy", "none,label_policy=0.9")
    t = naive_transfer(root)
    wrong = t["label"] != t["gt"][t["p"]]
    assert wrong.sum() > 20
    # Every wrong label is a crown in the image on a point that is not vegetation: a point seen
    # by the laser through a crown, labelled "tree" by the camera.
    assert (t["label"][wrong] == S.VEGETATION).all()
    assert (t["gt"][t["p"][wrong]] != S.VEGETATION).all()


def test_capture_time_wrong_only_on_moving_objects(tmp_path_factory):
    root = make(tmp_path_factory, "capture", "none,capture_time=1")
    t = naive_transfer(root)
    truth = json.loads((root / "truth.json").read_text())
    moving = np.array(sorted(int(k) for k, v in truth["instances"].items() if v["kind"] == "moving"))
    assert len(moving) > 3
    wrong = t["label"] != t["gt"][t["p"]]
    assert wrong.sum() > 20
    on_mover = np.isin(t["inst"][t["p"][wrong]], moving)
    # A wrong label is a moving object's point labelled with what is there at exposure time,
    # or a static point covered at exposure time by a moving object.
    assert (on_mover | np.isin(t["label"][wrong], MOVER_CLASSES)).all()
    assert on_mover.mean() > 0.3


def test_occlusion_on_gives_wrong_labels_that_the_filter_removes(tmp_path_factory, clean):
    root = make(tmp_path_factory, "occlusion", "none,occlusion=1")
    t = naive_transfer(root)
    wrong = t["label"] != t["gt"][t["p"]]
    assert wrong.mean() > 0.005
    n_on = len(t["xyz"])
    n_off = len(naive_transfer(clean)["xyz"])
    assert n_off < n_on                               # occlusion=0 removed the affected points
    # The points that remain with occlusion off are exactly the points that are never wrong
    # here: every point wrong in some image is gone there.
    bad_points = np.unique(t["p"][wrong])
    clean_xyz = {tuple(v) for v in np.round(naive_transfer(clean)["xyz"], 3).tolist()}
    assert not any(tuple(v) in clean_xyz for v in np.round(t["xyz"][bad_points], 3).tolist())


def test_occlusion_strength_keeps_that_share_of_affected_points(tmp_path_factory):
    root = make(tmp_path_factory, "occl_half", "none,occlusion=0.5")
    strips = json.loads((root / "truth.json").read_text())["campaigns"][0]["strips"]
    affected = sum(s["occlusion_affected"] for s in strips)
    removed = sum(s["removed"] for s in strips)
    assert affected > 500 and 0.4 < removed / affected < 0.6


def test_calibration_error_is_the_one_in_truth(tmp_path_factory):
    root = make(tmp_path_factory, "calib", "none,boresight=0.3,time_offset=0.01")
    t = naive_transfer(root)
    assert (t["label"] != t["gt"][t["p"]]).mean() > 0.002      # nominal calibration: wrong labels
    truth = json.loads((root / "truth.json").read_text())
    true_cams = {}
    for name, cam in t["ds"].cameras.items():
        cal = truth["calibration"][name]
        R = np.asarray(cal["true_rotation"])
        assert np.allclose(R, cam.mounting.R @ np.asarray(cal["boresight_error"]))
        assert cal["boresight_error_deg"] > 0.01 and abs(cal["time_offset"]) == pytest.approx(0.01)
        true_cams[name] = replace(cam, mounting=Pose(R, cam.mounting.t), time_offset=cal["time_offset"])
    fixed = naive_transfer(root, cameras=true_cams)
    assert np.array_equal(fixed["label"], fixed["gt"][fixed["p"]])


def test_trajectory_noise_only_in_written_trajectory(tmp_path_factory):
    root = make(tmp_path_factory, "traj", "none,trajectory=0.05")
    ds = open_dataset(root)
    written = ds.campaigns[0].trajectory
    clean_traj = Trajectory.read(root / "campaign_00" / "truth_trajectory.csv")
    err = np.linalg.norm(written.positions - clean_traj.positions, axis=1)
    assert 0.003 < np.sqrt((err ** 2).mean()) < 0.3
    t = naive_transfer(root, trajectory="campaign_00/truth_trajectory.csv")
    assert np.array_equal(t["label"], t["gt"][t["p"]])          # the truth trajectory is exact


def test_georef_moves_strips_and_trajectory_together(tmp_path_factory):
    import open3d as o3d

    root = make(tmp_path_factory, "georef", "none,georef=0.2")
    truth = json.loads((root / "truth.json").read_text())
    G = np.asarray(truth["campaigns"][0]["georef"])
    assert np.linalg.norm(G[:3, 3] - 0) > 0 and not np.allclose(G, np.eye(4))
    # Label transfer inside the campaign stays exact.
    t = naive_transfer(root)
    assert np.array_equal(t["label"], t["gt"][t["p"]])
    # Static points mapped with G lie on the true street surface; unmapped they do not.
    from toolkit.simulate.campaign import _static_scene
    from toolkit.simulate.motion import StreetFrame
    mesh = _static_scene(MICRO.layout, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    static = (t["inst"] < S.POOL_BASE) & (t["gt"] != S.VEGETATION)     # foliage returns lie inside crowns
    xyz = t["xyz"][static][::7]
    frame = StreetFrame(**{k: tuple(v) if isinstance(v, list) else v for k, v in truth["street_frame"].items() if k != "note"})

    def dist(p):
        q = frame.to_street(p).astype(np.float32)
        return scene.compute_distance(o3d.core.Tensor(q)).numpy()
    mapped = xyz @ G[:3, :3].T + G[:3, 3]
    assert np.percentile(dist(mapped), 99) < 0.003        # LAS millimetre grid + float32
    assert np.median(dist(xyz)) > 0.01


def test_range_noise_scatters_points_off_the_surfaces(tmp_path_factory):
    import open3d as o3d
    from toolkit.simulate.campaign import _static_scene
    from toolkit.simulate.motion import StreetFrame

    root = make(tmp_path_factory, "range", "none,range=0.02")
    t = naive_transfer(root)
    assert np.array_equal(t["label"], t["gt"][t["p"]])       # labels unaffected
    mesh = _static_scene(MICRO.layout, 3)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    keep = (t["inst"] < S.POOL_BASE) & (t["gt"] != S.VEGETATION)
    q = StreetFrame().to_street(t["xyz"][keep][::5]).astype(np.float32)
    d = scene.compute_distance(o3d.core.Tensor(q)).numpy()
    # |N(0, 0.02)| along the ray has median 0.0135; grazing rays shorten the distance to the plane.
    assert 0.004 < np.median(d) < 0.016 and np.percentile(d, 99) < 0.1


# -- the segmenter model on rendered truth images ---------------------------------------------------

@pytest.fixture(scope="module")
def rendered():
    cfg = replace(MICRO, noise=NoiseConfig().off())
    setup = setup_campaign(cfg, 3, 0)
    out = []
    for ex in setup.exposures[:6]:
        cam = setup.cameras[ex.camera].true
        d = world_dirs(_pixel_rays(cam), ex.pose_street.R).reshape(-1, 3)
        hits = setup.world.cast(np.broadcast_to(ex.pose_street.t, d.shape), d, np.full(len(d), ex.time))
        out.append((hits.label.reshape(cam.height, cam.width), hits.instance.reshape(cam.height, cam.width)))
    return out


def _diff(noise: NoiseConfig, rendered, seed=0):
    rng = np.random.default_rng(seed)
    return [(truth, segmenter(truth, inst, noise, rng), inst) for truth, inst in rendered]


def test_confusions_only_between_listed_pairs(rendered):
    allowed = {(a, b) for a, b, _ in CONFUSIONS + OBJECT_CONFUSIONS}
    changed = 0
    for truth, noisy, _ in _diff(replace(NoiseConfig().off(), confusion=0.8), rendered):
        m = truth != noisy
        changed += int(m.sum())
        assert set(zip(truth[m].tolist(), noisy[m].tolist())) <= allowed
    assert changed > 100


def test_small_objects_missed_only_small_classes(rendered):
    changed = 0
    for truth, noisy, inst in _diff(replace(NoiseConfig().off(), small_objects=1.0, small_pixels=400), rendered):
        m = truth != noisy
        changed += int(m.sum())
        assert np.isin(truth[m], SMALL_CLASSES).all()
        ids, counts = np.unique(inst[m], return_counts=True)
        sizes = {i: int((inst == i).sum()) for i in ids.tolist()}
        assert all(sizes[i] < 400 for i in ids.tolist())
    assert changed > 0


def test_boundary_noise_stays_near_boundaries(rendered):
    from scipy import ndimage
    changed = 0
    for truth, noisy, _ in _diff(replace(NoiseConfig().off(), boundary=2.0), rendered):
        m = truth != noisy
        changed += int(m.sum())
        edge = np.zeros_like(m)
        edge[:, 1:] |= truth[:, 1:] != truth[:, :-1]
        edge[1:, :] |= truth[1:, :] != truth[:-1, :]
        dist = ndimage.distance_transform_edt(~edge)
        assert (dist[m] <= 2.0 + 2.5).all()
    assert changed > 50


def test_car_spill_grows_cars_down_over_ground_only(rendered):
    from toolkit.simulate.noise import GROUND_CLASSES
    changed = 0
    for truth, noisy, _ in _diff(replace(NoiseConfig().off(), spill=6.0), rendered):
        m = truth != noisy
        changed += int(m.sum())
        assert (noisy[m] == S.CAR).all() and np.isin(truth[m], GROUND_CLASSES).all()
        # Every changed pixel has a true car pixel at most 6 rows above it and 3 columns beside it.
        rows, cols = np.nonzero(m)
        car = truth == S.CAR
        for r, c in zip(rows[::7], cols[::7]):
            assert car[max(0, r - 6):r + 1, max(0, c - 3):c + 4].any()
    assert changed > 0


@pytest.mark.slow
def test_small_preset_is_a_valid_dataset(tmp_path):
    # About a minute of CPU: the demo's dataset, written by two worker processes.
    from tools.info import dataset_report
    simulate_dataset(PRESETS["small"], 7, tmp_path / "small", workers=2)
    rep = dataset_report(tmp_path / "small", deep=True)
    assert len(rep["campaigns"]) == 3
    assert all(c["points"] > 1_000_000 and c["images"] >= 80 for c in rep["campaigns"])


# -- benchmark traffic and garden edges (issue 7's calibration) --------------------------------

def _meet(speed=10.0):
    return lambda x: np.asarray(x, dtype=np.float64) / speed


def test_followers_off_leave_the_campaign_objects_as_they_were():
    layout = S.StreetLayout(length=200.0)
    plain = S.campaign_objects(layout, S.Traffic(), 3, 1, _meet(), 1.0)
    explicit = S.campaign_objects(layout, S.Traffic(followers=0.0, follower_gap=(1.0, 2.0)), 3, 1, _meet(), 1.0)
    assert plain.table == explicit.table
    assert [(m.p0, m.velocity, m.kind) for m in plain.moving] == [(m.p0, m.velocity, m.kind) for m in explicit.moving]
    assert np.array_equal(plain.parked.vertices, explicit.parked.vertices)


def test_followers_drive_behind_the_van_in_their_lane_at_about_its_speed():
    layout = S.StreetLayout(length=900.0)
    traffic = S.Traffic(followers=3.0, follower_lanes=(1.75,), follower_gap=(5.0, 12.0), follower_speed=(0.88, 1.0))
    van = 10.0
    objs = S.campaign_objects(layout, traffic, 7, 0, _meet(van), 1.0)
    followers = [m for m in objs.moving if m.kind == "follower"]
    before = S.campaign_objects(layout, replace(traffic, followers=0.0), 7, 0, _meet(van), 1.0)
    # Drawn after every other object: everything else is unchanged.
    assert [(m.p0, m.velocity) for m in objs.moving if m.kind != "follower"] == [(m.p0, m.velocity) for m in before.moving]
    assert 10 <= len(followers) <= 50                                  # Poisson(27)
    for m in followers:
        van_x = m.t0 * van                                            # where the van is at t0
        gap = van_x - m.p0[0]
        assert 5.0 <= gap <= 12.0
        assert abs(m.p0[1] - 1.75) <= 0.2 + 1e-9
        assert 0.88 * van - 1e-9 <= m.velocity[0] <= van + 1e-9 and m.yaw == 0.0
        assert objs.table[m.instances[0]]["class"] == "car"
    frozen = S.campaign_objects(layout, traffic, 7, 0, _meet(van), 0.0)
    assert all(m.velocity[0] == 0.0 for m in frozen.moving if m.kind == "follower")
    # The benchmark's kind: faster than the van, they come up from behind and are ahead a minute later.
    fast = replace(traffic, follower_speed=(1.05, 1.2), follower_gap=(15.0, 30.0))
    for m in [m for m in S.campaign_objects(layout, fast, 7, 0, _meet(van), 1.0).moving if m.kind == "follower"]:
        assert 15.0 <= m.t0 * van - m.p0[0] <= 30.0
        assert m.positions(np.array([m.t0 + 60.0]))[0, 0] >= (m.t0 + 60.0) * van


def test_bicycle_racks_park_bicycles_across_the_sidewalk_and_change_nothing_else():
    layout = S.StreetLayout(length=900.0, crossings=(220.0,))
    traffic = S.Traffic(followers=1.0, follower_speed=(1.05, 1.2))
    plain = S.campaign_objects(layout, traffic, 7, 2, _meet(), 1.0)
    racks = S.campaign_objects(layout, replace(traffic, bicycle_racks=2.0), 7, 2, _meet(), 1.0)
    assert [(m.p0, m.velocity) for m in racks.moving] == [(m.p0, m.velocity) for m in plain.moving]
    bikes = {i for i, row in racks.table.items() if row["class"] == "bicycle" and row["kind"] == "parked"}
    assert 12 <= len(bikes) <= 120 and not any(r["kind"] == "parked" and r["class"] == "bicycle" for r in plain.table.values())
    m = np.isin(racks.parked.instance, list(bikes))
    assert (racks.parked.label[m] == S.BICYCLE).all()
    v = racks.parked.vertices[np.unique(racks.parked.triangles[m])]
    # On the sidewalk (between the curb and its outer edge), standing on it, never at the crossing.
    assert (np.abs(v[:, 1]) > S.ROAD_HALF).all() and (np.abs(v[:, 1]) < S.SIDEWALK_OUT).all()
    assert v[:, 2].min() >= S.CURB - 1e-9 and (np.abs(v[:, 0] - 220.0) > 3.5).all()
    # The parked cars are the same ones, in the same order, ahead of the bicycles.
    n = len(plain.parked.vertices)
    assert np.array_equal(racks.parked.vertices[:n], plain.parked.vertices)


def test_picket_fence_is_slats_of_one_instance_and_walls_take_their_height():
    solid = S.build_static_scene(S.StreetLayout(length=300.0, fence_fraction=1.0), seed=2)
    picket = S.build_static_scene(S.StreetLayout(length=300.0, fence_fraction=1.0, fence_slat_pitch=0.12), seed=2)
    f_solid, f_picket = solid.label == S.FENCE, picket.label == S.FENCE
    assert f_solid.any() and f_picket.sum() > 20 * f_solid.sum()       # many slats per run
    # Same runs, same instance ids: one instance per fence run in both.
    assert np.array_equal(np.unique(solid.instance[f_solid]), np.unique(picket.instance[f_picket]))
    zmax = picket.vertices[picket.triangles[f_picket]][..., 2].max()
    assert zmax == pytest.approx(0.1 + 1.2)
    low = S.build_static_scene(S.StreetLayout(length=300.0, fence_fraction=0.0, wall_height=0.6), seed=2)
    garden = (low.label == S.WALL) & (np.abs(low.vertices[low.triangles][:, :, 1]).max(axis=1) < S.FACADE - 0.5)
    assert garden.any()
    assert low.vertices[low.triangles[garden]][..., 2].max() == pytest.approx(0.1 + 0.6)


# -- the stage as a library call -------------------------------------------------------------------

@pytest.mark.slow
def test_simulate_run_writes_the_same_bytes_and_threads_the_creation_date(tiny, tmp_path, capsys):
    """toolkit.simulate.run(out, SimulateOptions) is lt-simulate without argv: lt-simulate writes the
    same files as simulate_dataset for the same preset and seed; the library call (on an executor)
    differs only in the creation_date it was given, which reaches every strip's LAS header."""
    import datetime

    from toolkit import simulate
    from toolkit.io.las import LasSource
    from toolkit.parallel import Executor
    from tools.simulate import build_parser, run as cli

    def hashes(root):
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    args = build_parser().parse_args(["--out", "x"])
    assert all(getattr(args, k) == getattr(simulate.SimulateOptions(), k)
               for k in ("preset", "seed", "campaigns", "noise", "workers", "realistic"))
    assert cli(["--preset", "tiny", "--seed", "1", "--out", str(tmp_path / "a"), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    ha = hashes(tmp_path / "a")
    assert ha == hashes(tiny)
    day = datetime.date(2020, 2, 29)
    opts = simulate.SimulateOptions(preset="tiny", seed=1)
    report = simulate.run(tmp_path / "b", opts, executor=Executor("sync"), creation_date=day)
    assert report.to_dict()["campaigns"] == printed["campaigns"] and len(report.campaigns) == 2
    assert report.points > 0 and report.summary_line().startswith(f"wrote {tmp_path / 'b'}: 2 campaigns")
    hb = hashes(tmp_path / "b")
    strips = [k for k in ha if k.endswith(".laz")]
    assert strips and all(ha[k] != hb[k] for k in strips)
    assert {k: v for k, v in ha.items() if k not in strips} == {k: v for k, v in hb.items() if k not in strips}
    for k in strips:
        assert LasSource(tmp_path / "b" / k).header.creation_date == day
        assert LasSource(tmp_path / "a" / k).header.creation_date != day
        pa, pb = read_points(tmp_path / "a" / k), read_points(tmp_path / "b" / k)
        assert pa.field_names == pb.field_names and all(np.array_equal(pa[n], pb[n]) for n in pa.field_names)
    with pytest.raises(InputError, match="not empty"):
        simulate.run(tmp_path / "b", opts)
