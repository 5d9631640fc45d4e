"""Realism measurement (real vs simulated geometry) and the street detail behind options."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import shared_path

from toolkit import realism as R
from toolkit.simulate import scene as S
from toolkit.simulate.presets import PRESETS, realistic


def test_semantickitti_ids_map_to_trainids():
    raw = np.array([40, 60, 48, 50, 51, 80, 81, 70, 71, 72, 30, 31, 10, 252, 11, 0, 44, 99], np.uint32)
    raw[2] |= 7 << 16                                  # an instance id in the upper bits is ignored
    assert R.map_semantickitti(raw).tolist() == [0, 0, 1, 2, 4, 5, 7, 8, 8, 9, 11, 12, 13, 13, 18, 255, 255, 255]


def test_thinning_keeps_one_point_per_voxel_and_fov_cut():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (5000, 3)) * [10, 10, 1]
    lab = rng.integers(0, 3, 5000).astype(np.uint8)
    t, tl = R.thin(xyz, lab, 0.5)
    keys = R.voxel_keys(t, 0.5)
    assert len(np.unique(keys)) == len(t) == len(np.unique(R.voxel_keys(xyz, 0.5)))
    # A point 10 m away and 8 m above the sensor is outside the HDL-64E's +2 degree limit.
    c = R.prepare("x", np.array([[10.0, 0, 8.0], [10.0, 0, -1.5], [30.0, 0, 0]]), np.array([2, 0, 0]))
    assert c.label.tolist() == [0]


def test_identical_clouds_have_zero_distance_and_a_perfect_model_scores_one():
    rng = np.random.default_rng(1)
    xyz = np.concatenate([rng.uniform(0, 20, (4000, 3)) * [1, 1, 0], rng.uniform(0, 20, (4000, 3)) * [1, 0, 0.5]
                          + [0, 10, 3]])                     # a wall from 3 m up: no cube holds both
    lab = np.repeat(np.array([0, 2], np.uint8), 4000)
    c = R.Cloud("a", xyz, lab, R.shape_features(xyz))
    d = R.compare([c], c)
    assert set(d) == {"road", "building"}
    assert all(d[k][f]["ks"] == 0.0 for k in d for f in R.FEATURES)

    class Oracle:
        def predict(self, X):
            return np.where(X[:, 2] > 0.5, 2, 0)        # vertical surfaces are the building
    s = R.score(Oracle(), c)
    assert s["classes"] == 2 and s["mean_iou"] > 0.95


def test_plain_scene_is_a_subset_of_the_detailed_one():
    # The detail draws from its own random streams: every plain triangle is still there.
    plain = S.StreetLayout(length=120.0, crossings=(60.0,))
    detailed = S.StreetLayout(length=120.0, crossings=(60.0,), facade_detail=True, furniture=8.0, hedges=0.8)
    a, b = S.build_static_scene(plain, 3), S.build_static_scene(detailed, 3)

    def tris(m):
        return {tuple(np.round(m.vertices[t].ravel(), 6)) + (int(l),) for t, l in zip(m.triangles, m.label)}
    ta, tb = tris(a), tris(b)
    assert ta <= tb and len(tb) > len(ta)
    extra = b.subset(np.array([t not in ta for t in (tuple(np.round(b.vertices[t].ravel(), 6)) + (int(l),)
                                                    for t, l in zip(b.triangles, b.label))]))
    labels = set(np.unique(extra.label).tolist())
    assert {S.BUILDING, S.POLE, S.VEGETATION} <= labels and extra.crown[extra.label == S.VEGETATION].any()


def test_realistic_keeps_the_presets_and_adds_detail():
    cfg = realistic(PRESETS["small"])
    assert PRESETS["small"].layout.furniture == 0 and not PRESETS["small"].layout.facade_detail
    assert cfg.layout.facade_detail and cfg.noise.range >= 0.02 and cfg.edge_mix > 0
    assert cfg.layout.foliage > 0 and cfg.layout.kerb_follows_road and not PRESETS["small"].layout.foliage
    rough = S.build_static_scene(S.StreetLayout(length=60.0, road_roughness=0.04, terrain_roughness=0.08), 1)
    road = rough.vertices[np.unique(rough.triangles[rough.label == S.ROAD])]
    assert road[:, 2].std() > 0.01 and road[:, 2].min() < -0.03


@pytest.mark.slow
def test_realism_report_on_the_real_scans(tmp_path):
    real_dir = shared_path("semantickitti_sample")
    from toolkit.simulate import get_preset
    cfg = R.short_config(get_preset("tiny"), 60.0)
    r = R.realism_report(real_dir, tmp_path, cfg, seed=1, seconds=3.0)
    assert (tmp_path / "realism.png").is_file() and (tmp_path / "realism.md").is_file() and r["distances"]
    t = r["transfer"]
    assert 0.0 <= t["sim_to_real"]["mean_iou"] <= 1.0 and t["real_to_real"]["mean_iou"] > 0.2


def test_velodyne_beams_hit_flat_ground_on_their_rings():
    from toolkit.simulate.lidar import HDL64_BEAMS, Scanner, Velodyne
    from toolkit.simulate.raycast import World
    v = Velodyne("v", (0.0, 0.0, 1.73))
    assert len(v.beams) == 64 and max(v.beams) == 2.0 and v.edge_stride == 64 and v.steps_per_turn == 2000
    i = np.arange(64 * 2000)
    d = v.pulse_directions(i, i / v.pulse_rate)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    el = np.degrees(np.arcsin(d[:, 2]))
    assert np.allclose(el, np.array(HDL64_BEAMS)[i % 64])
    az = np.degrees(np.arctan2(d[::64, 1], d[::64, 0])) % 360
    assert np.allclose(np.diff(az)[:100], 360 / 2000)
    # Cast against a flat ground: each downward beam meets it at h / sin(-elevation).
    b = S.MeshBuilder()
    b.rect_z(-200, 200, -200, 200, 0.0, S.ROAD)
    world = World(b.build(), [])
    down = el < -1.0
    o = np.tile([0.0, 0.0, 1.73], (int(down.sum()), 1))
    h = world.cast(o, d[down], np.zeros(int(down.sum())))
    assert np.allclose(h.t, 1.73 / np.sin(np.radians(-el[down])), rtol=1e-4)
    # The profile scanner's hook is its old direction function, bit for bit.
    s = Scanner("left", (-0.9, 0.45, 1.4), 45.0)
    t = np.linspace(0, 0.1, 999)
    assert np.array_equal(s.pulse_directions(np.arange(999), t), s.directions_body(t)) and s.edge_stride == 1


def test_road_crossfall_lowers_the_gutters():
    lay = S.StreetLayout(length=40.0, road_roughness=0.01, road_crossfall=0.025)
    m = S.build_static_scene(lay, 2)
    v = m.vertices[np.unique(m.triangles[m.label == S.ROAD])]
    crown, gutter = v[np.abs(v[:, 1]) < 0.6, 2].mean(), v[np.abs(v[:, 1]) > 5.0, 2].mean()
    assert 0.10 < crown - gutter < 0.20                 # 0.01 + 2.5 % of 5.5 m = 0.1475 m
    assert realistic(PRESETS["small"]).layout.road_crossfall == 0.025 and PRESETS["small"].layout.road_crossfall == 0


def test_supported_mean_leaves_out_tiny_classes():
    xyz = np.zeros((160, 3))
    lab = np.array([0] * 100 + [2] * 50 + [5] * 10, np.uint8)
    c = R.Cloud("a", xyz, lab, np.zeros((160, len(R.FEATURES)), np.float32))

    class Road:
        def predict(self, X):
            return np.zeros(len(X), np.int64)
    s = R.score(Road(), c)
    # road IoU 100/160, building and pole 0: the mean counts three classes, the supported mean two
    assert s["support"] == {"road": 100, "building": 50, "pole": 10}
    assert np.isclose(s["mean_iou"], (100 / 160) / 3) and np.isclose(s["mean_iou_supported"], (100 / 160) / 2)
    assert set(R.REAL_LABEL_SET) == {0, 1, 2, 4, 5, 7, 8, 9, 11, 12, 13, 18}


def test_foliage_hedges_are_opaque_rough_vegetation_and_plain_scenes_do_not_change():
    lay = S.StreetLayout(length=60.0, crossings=(30.0,), hedges=0.6, terrain_roughness=0.08, road_roughness=0.04)
    plain = S.build_static_scene(lay, 4)
    leafy = S.build_static_scene(replace(lay, foliage=1.0), 4)
    assert np.array_equal(S.build_static_scene(lay, 4).vertices, plain.vertices)    # deterministic
    veg = leafy.label == S.VEGETATION
    assert veg.sum() > 5 * (plain.label == S.VEGETATION).sum()
    # The front hedges line the sidewalk's outer edge (|y| 8 m): opaque to the laser (no crown flag).
    v = leafy.vertices[np.unique(leafy.triangles[veg & ~leafy.crown])]
    front = v[(np.abs(np.abs(v[:, 1]) - S.SIDEWALK_OUT) < 0.15) & (v[:, 2] > 0.5)]
    assert len(front) > 100
    # Their faces carry relief: the street-facing vertices scatter about the face by centimetres.
    assert 0.02 < np.std(np.abs(front[:, 1]) - S.SIDEWALK_OUT) < 0.3
    # Cast a flat ray fan at 1 m height against a lone hedge: every ray stops on it (opaque).
    from toolkit.simulate.raycast import World
    b = S.MeshBuilder()
    S._foliage_hedge(b, np.random.default_rng(0), 0.0, 10.0, 5.0, 1.0, 1.6, 1.0, 1)
    world = World(b.build(), [])
    o = np.stack([np.linspace(2, 8, 50), np.zeros(50), np.full(50, 1.0)], 1)
    h = world.cast(o, np.tile([0.0, 1.0, 0.0], (50, 1)), np.zeros(50), porosity=1.0)
    assert h.hit.all() and np.all((h.t > 4.2) & (h.t < 5.8)) and h.t.std() > 0.01


def test_kerb_follows_the_cambered_road():
    lay = S.StreetLayout(length=40.0, road_roughness=0.04, road_crossfall=0.025, kerb_follows_road=True)
    m = S.build_static_scene(lay, 2)
    camber = S.road_camber(lay)
    side = m.vertices[np.unique(m.triangles[m.label == S.SIDEWALK])]
    inner = side[np.abs(np.abs(side[:, 1]) - S.ROAD_HALF) < 1e-9, 2]
    # The kerb face runs from the gutter up CURB; the surface then rises 2 % to the outer edge.
    assert np.isclose(inner.min(), -camber) and np.isclose(inner.max(), S.CURB - camber)
    outer = side[np.abs(np.abs(side[:, 1]) - S.SIDEWALK_OUT) < 1e-9, 2]
    assert np.allclose(outer, S.CURB - camber + 0.02 * (S.SIDEWALK_OUT - S.ROAD_HALF))
    # Poles reach down to the lowered sidewalk (no gap under their bases).
    poles = m.vertices[np.unique(m.triangles[m.label == S.POLE])]
    assert poles[:, 2].min() < S.CURB - camber + 0.05
    assert S.sidewalk_z(S.StreetLayout(), 7.0) == S.CURB


def test_checkerboard_tiles_split_a_scan_into_disjoint_halves():
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-25, 25, (2000, 3))
    c = R.Cloud("a", xyz, np.zeros(2000, np.uint8), np.zeros((2000, len(R.FEATURES)), np.float32))
    a, b = R._tiles(c, 0), R._tiles(c, 1)
    assert not (a & b).any() and (a | b).all() and 0.35 < a.mean() < 0.65
    # Two points in the same 8 m square share a colour; neighbouring squares differ.
    two = R.Cloud("b", np.array([[0.5, 0.5, 0], [7.5, 7.5, 0], [8.5, 0.5, 0]]), np.zeros(3, np.uint8),
                  np.zeros((3, len(R.FEATURES)), np.float32))
    assert R._tiles(two, 0).tolist() == [True, True, False]


def test_lean_levels_the_lane_and_shaped_cars_have_real_sizes():
    lay = realistic(PRESETS["small"]).layout
    M = R.lean_matrix(lay)
    assert np.array_equal(R.lean_matrix(PRESETS["small"].layout), np.eye(3))
    # The right half of the cambered road (z rising towards the crown) is level in the car's frame.
    y = np.linspace(-5.0, -0.5, 10)
    road = np.stack([np.zeros(10), y, S.road_camber(lay) * (1 + y / S.ROAD_HALF)], 1)
    assert np.ptp((road @ M.T)[:, 2]) < 1e-3 and np.ptp(road[:, 2]) > 0.1
    assert realistic(PRESETS["small"]).traffic.car_shapes and not PRESETS["small"].traffic.car_shapes
    heights, vans = [], 0
    for k in range(60):
        a, b = np.random.default_rng(k), np.random.default_rng(k)
        m = S.car_mesh(1000 + k, a, shaped=True)
        S.car_mesh(1000 + k, b)
        assert a.random() == b.random()                 # the same draws from the shared stream
        body = m.vertices
        heights.append(body[:, 2].max())
        vans += body[:, 2].max() > 1.7
    heights = np.array(heights)
    assert heights.min() >= 1.40 and heights.max() <= 2.0 and 3 <= vans <= 20
