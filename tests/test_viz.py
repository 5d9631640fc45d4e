"""viz: renders of a known labelled scene land the right Cityscapes colour where the objects are."""

from __future__ import annotations

import json

import numpy as np
import pytest

from toolkit.geometry import Camera, Pose, Trajectory
from toolkit.labels import CITYSCAPES
from toolkit.records import PointCloud
from viz import colors as vc
from viz import overlay as vo
from viz import views
from viz.render import draw_legend, render_points, side_by_side
from viz.splat import render_splat

ROAD, BUILDING, CAR, VEG = (CITYSCAPES.index(n) for n in ("road", "building", "car", "vegetation"))
CAR_CENTRE = np.array([12.0, 2.0, 1.0])       # left of the camera's forward axis (+y is left)
WALL_X = 30.0


def make_scene(rng=None, density: float = 1.0) -> PointCloud:
    """Road plane z=0 (x 0..40, y -10..10), a wall at x=30 (building), a car box (x 11..13, y 1..3, z 0.2..1.8)."""
    rng = rng or np.random.default_rng(7)
    n_road, n_wall, n_car = int(120_000 * density), int(60_000 * density), int(30_000 * density)
    road = np.c_[rng.uniform(0, 40, n_road), rng.uniform(-10, 10, n_road), np.zeros(n_road)]
    wall = np.c_[np.full(n_wall, WALL_X), rng.uniform(-10, 10, n_wall), rng.uniform(0, 8, n_wall)]
    # car: points on the faces of a box, so that it is solid from every side
    u = rng.uniform(-1, 1, (n_car, 3))
    face = rng.integers(0, 3, n_car)
    u[np.arange(n_car), face] = np.sign(rng.uniform(-1, 1, n_car))
    car = CAR_CENTRE + u * np.array([1.0, 1.0, 0.8])
    xyz = np.vstack([road, wall, car])
    label = np.r_[np.full(n_road, ROAD), np.full(n_wall, BUILDING), np.full(n_car, CAR)].astype(np.uint8)
    hist = np.zeros((len(xyz), 20), np.uint16)
    hist[np.arange(len(xyz)), label] = 3
    return PointCloud.from_fields(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], label=label,
                                  intensity=rng.integers(0, 65535, len(xyz)).astype(np.uint16)).with_histogram(hist)


def street_view(width=320, height=240):
    return views.look_at(eye=(0.0, 0.0, 1.5), target=(20.0, 0.0, 1.0), width=width, height=height, fov_deg=70)


def pixel_of(view, point):
    p = view.project(np.asarray(point, dtype=np.float64)[None])
    assert p.valid[0]
    r, c = p.pixel_indices()
    return int(r[0]), int(c[0])


def color(i):
    return list(CITYSCAPES.colors[i])


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def test_splat_colours_at_known_objects(scene):
    view = street_view()
    rgb, _ = vc.colorize(scene, "label")
    res = render_splat(scene.xyz, rgb, view, point_size=2)
    img = res.image
    r, c = pixel_of(view, CAR_CENTRE - [1.0, 0, 0])         # the car's near face
    assert img[r, c].tolist() == color(CAR)
    assert c < view.width // 2                                # world +y (left) is left in the image
    r, c = pixel_of(view, (WALL_X, -6.0, 5.0))
    assert img[r, c].tolist() == color(BUILDING)
    r, c = pixel_of(view, (8.0, -3.0, 0.0))
    assert img[r, c].tolist() == color(ROAD)
    # nothing blank where the scene is: the wall's rectangle and the far road are fully covered
    top, left = pixel_of(view, (WALL_X, 9.5, 7.5))
    bottom, right = pixel_of(view, (WALL_X, -9.5, 0.5))
    assert res.covered[top:bottom, left:right].mean() > 0.99
    r_near, _ = pixel_of(view, (15.0, 0.0, 0.0))
    r_far, _ = pixel_of(view, (WALL_X - 1.0, 0.0, 0.0))
    assert res.covered[r_far:r_near, left:right].mean() > 0.97
    # the z-buffer kept the nearest point: depth at the car face ~ its distance along the axis
    r, c = pixel_of(view, CAR_CENTRE - [1.0, 0, 0])
    assert abs(res.depth[r, c] - view.project((CAR_CENTRE - [1.0, 0, 0])[None]).depth[0]) < 0.3


def test_car_hides_the_wall_behind_it(scene):
    view = street_view()
    rgb, _ = vc.colorize(scene, "label")
    img = render_splat(scene.xyz, rgb, view, point_size=2).image
    # a ray from the eye through the car's centre ends on the wall: the pixel must show the car
    eye = view.centre
    behind = eye + (CAR_CENTRE - eye) * (WALL_X - eye[0]) / (CAR_CENTRE[0] - eye[0])
    r, c = pixel_of(view, behind)
    assert img[r, c].tolist() == color(CAR)


def test_distorted_exposure_view_matches_opencv(scene):
    import cv2

    times = np.array([0.0, 1.0, 2.0])
    pos = np.array([[0.0, 0, 0], [5.0, 0, 0], [10.0, 0, 0]])
    traj = Trajectory(times, pos, np.repeat(np.eye(3)[None], 3, axis=0))
    R_body_cam = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)     # camera looks forward (+x)
    cam = Camera("front", 320, 240, 200.0, 200.0, 159.5, 119.5, (-0.2, 0.05, 0.001, -0.001, 0.0),
                 Pose(R_body_cam, np.array([0.0, 0.0, 1.5])))
    view = views.from_exposure(cam, traj, 0.4)                              # body at x = 2
    pose = cam.pose_at(traj, 0.4)
    assert np.allclose(view.pose.t, [2.0, 0.0, 1.5])
    rgb, _ = vc.colorize(scene, "label")
    img = render_splat(scene.xyz, rgb, view, point_size=1).image
    # where OpenCV puts the car's near-face centre, the render shows the car
    w2c = pose.inverse()
    rvec, _ = cv2.Rodrigues(w2c.R)
    pix, _ = cv2.projectPoints((CAR_CENTRE - [1.0, 0, 0])[None], rvec, w2c.t, cam.K, cam.dist_coeffs)
    c, r = np.floor(pix[0, 0] + 0.5).astype(int)
    assert img[r, c].tolist() == color(CAR)


def test_birds_eye_and_trajectory_views(scene):
    view = views.birds_eye(scene.xyz, width=400)
    assert view.height < view.width                # the footprint is 40 x 20 m, long axis horizontal
    rgb, _ = vc.colorize(scene, "label")
    res = render_splat(scene.xyz, rgb, view, point_size=2)
    r, c = pixel_of(view, CAR_CENTRE + [0, 0, 0.8])   # the car roof seen from above
    assert res.image[r, c].tolist() == color(CAR)
    r, c = pixel_of(view, (WALL_X, 0.0, 8.0))
    assert res.image[r, c].tolist() == color(BUILDING)
    top, left = pixel_of(view, (1.0, 9.5, 0.0))               # north (+y) is up, east (+x) right
    bottom, right = pixel_of(view, (29.0, -9.5, 0.0))
    assert res.covered[top:bottom, left:right].mean() > 0.99
    traj = Trajectory(np.array([0.0, 10.0]), np.array([[0.0, 0, 0], [20.0, 0, 0]]), np.repeat(np.eye(3)[None], 2, 0),
                      max_gap=20.0)
    chase = views.from_trajectory(traj, 2.0, width=320, height=180)
    assert np.allclose(chase.centre, [4.0 - 10.0, 0.0, 5.0])
    img = render_splat(scene.xyz, rgb, chase).image
    r, c = pixel_of(chase, CAR_CENTRE + [0, 0, 0.8])
    assert img[r, c].tolist() == color(CAR)


def test_colour_modes_and_legend(scene):
    n = len(scene)
    rng = np.random.default_rng(0)
    pc = scene.with_fields(cluster=(np.arange(n) % 5).astype(np.uint16), v_norm=np.linspace(0, 1, n).astype(np.float32),
                           clean_action=(np.arange(n) % 3).astype(np.uint8),
                           gt_label=np.where(rng.random(n) < 0.1, VEG, scene["label"]).astype(np.uint8))
    rgb, legend = vc.colorize(pc, "cluster")
    assert len({tuple(c) for c in rgb[:5]}) == 5 and legend.title == "5 clusters"
    rgb, legend = vc.colorize(pc, "v_norm")
    assert rgb[0].tolist() == [0, 0, 3] or rgb[0].max() < 10          # inferno starts black: seen once
    assert rgb[-1].min() > 150                                          # bright: every campaign
    rgb, legend = vc.colorize(pc, "action")
    assert rgb[1].tolist() == list(vc.FLIPPED) and rgb[2].tolist() == list(vc.REMOVED)
    rgb, legend = vc.colorize(pc, "error")
    wrong = pc["gt_label"] != pc["label"]
    assert (rgb[wrong] == vc.WRONG).all() and (rgb[~wrong] == vc.CORRECT).all()
    assert "10." in legend.entries[1][0] or "9." in legend.entries[1][0]
    rgb, legend = vc.colorize(pc.drop_fields("label"), "label")        # majority from the histogram
    assert (rgb[pc["label"] == CAR] == color(CAR)).all()
    blank = np.full((200, 300, 3), 255, np.uint8)
    drawn = draw_legend(blank, vc.colorize(pc, "label")[1])
    assert (drawn != 255).any(axis=2)[:, 150:].sum() > 200 and not (drawn != 255).any(axis=2)[:, :100].any()
    assert side_by_side([blank, blank], gap=4).shape == (200, 604, 3)
    from toolkit.errors import InputError
    with pytest.raises(InputError, match="unknown colour mode"):
        vc.colorize(pc, "nope")
    with pytest.raises(InputError, match="lt-clean"):
        vc.colorize(scene, "clean")


def test_overlay_on_photo_matches_projection(scene):
    view = street_view(160, 120)
    photo = np.zeros((120, 160, 3), np.uint8)
    rgb = CITYSCAPES.palette()[scene["label"]]
    out = vo.overlay_on_photo(photo, scene.xyz, view.camera, view.pose, rgb, point_size=1)
    r, c = pixel_of(view, CAR_CENTRE - [1.0, 0, 0])
    assert out.image[r, c].tolist() == color(CAR)           # near points drawn last, on top
    assert out.drawn == int(view.project(scene.xyz).valid.sum())
    depth = vo.overlay_on_photo(photo, scene.xyz, view.camera, view.pose, point_size=1)
    assert depth.legend is not None and depth.legend.ramp is not None
    from toolkit.errors import InputError
    with pytest.raises(InputError, match="photo is"):
        vo.overlay_on_photo(np.zeros((10, 10, 3), np.uint8), scene.xyz, view.camera, view.pose)


def test_occlusion_decisions_hide_the_wall_behind_the_car(scene):
    view = street_view()
    occ = vo.occlusion_decisions(scene.xyz, view, voxel_size=0.1)
    xyz = scene.xyz
    eye = view.centre
    # wall points whose line of sight passes through the car box are occluded; wall far from it is not
    wall = scene["label"] == BUILDING
    t = (CAR_CENTRE[0] - 1.0 - eye[0]) / (xyz[:, 0] - eye[0])
    hit = eye + (xyz - eye) * t[:, None]                     # where the sight line crosses the car's front face
    through_car = wall & (np.abs(hit[:, 1] - CAR_CENTRE[1]) < 0.8) & (np.abs(hit[:, 2] - CAR_CENTRE[2]) < 0.6)
    clear = wall & (xyz[:, 1] < -3.0) & (xyz[:, 2] > 2.0)
    assert through_car.sum() > 50 and occ[through_car].mean() > 0.95
    assert occ[clear].mean() < 0.02
    rgb, legend = vo.occlusion_colors(occ)
    assert "occluded" in legend.entries[1][0]


def test_voxel_slice_counts_cells(scene):
    img, legend, info = vo.voxel_slice(scene.xyz, 0.5, "z", 0.25, labels=scene["label"], scale=1)
    cells = np.floor(scene.xyz / 0.5).astype(np.int64)
    sel = cells[:, 2] == 0
    expect = len(np.unique(cells[sel][:, :2], axis=0))
    assert info["occupied"] == expect
    assert img.shape[:2] == (info["cells"][1], info["cells"][0])
    assert (img.reshape(-1, 3) == color(CAR)).all(axis=1).sum() == len(
        np.unique(cells[sel & (scene["label"] == CAR)][:, :2], axis=0))
    img2, legend2, _ = vo.voxel_slice(scene.xyz, 0.5, "x", WALL_X)
    assert legend2.ramp is not None


def test_icp_residuals_agree_with_open3d():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(2)
    ref = rng.uniform(0, 10, (5000, 3))
    src = ref[:2000] + rng.normal(0, 0.02, (2000, 3))
    d = vo.icp_residuals(src, ref)
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))
    assert np.allclose(d, np.asarray(a.compute_point_cloud_distance(b)), atol=1e-9)
    rgb, legend = vo.residual_colors(d)
    assert rgb.shape == (2000, 3) and legend.ramp is not None


def test_figures_from_an_evaluation(tmp_path):
    from toolkit.evaluation import Evaluation, count_labels, write_report
    from viz.figures import load_evaluations, paper_figures

    rng = np.random.default_rng(3)
    truth = rng.choice([ROAD, BUILDING, CAR, VEG], 2000).astype(np.uint8)
    hist = np.zeros((2000, 20), np.uint16)
    hist[np.arange(2000), truth] = 2
    noisy = np.where(rng.random(2000) < 0.3, ROAD, truth).astype(np.uint8)
    hist[np.arange(2000), noisy] += 3
    from toolkit.histogram import majority_label
    evals = {"original": Evaluation.from_counts(count_labels(truth, majority_label(hist), hist)),
             "entropy": Evaluation.from_counts(count_labels(truth, truth, hist))}
    write_report(tmp_path / "ev", evals, figures=False)
    loaded = load_evaluations([tmp_path / "ev"])
    written, skipped = paper_figures(loaded, tmp_path / "figs")
    assert {"fig07_distribution", "fig08a_iou", "fig08b_best_case", "fig09a_confusion_col", "fig10_entropy"} <= set(written)
    assert "fig11_removed" in skipped
    assert "fig_methods" in skipped          # two evaluations: it would only repeat fig_cleaned / fig10
    import cv2
    img = cv2.imread(str(written["fig09a_confusion_col"]))
    assert img is not None and img.shape[0] > 100 and (img < 250).any()
    # lt-evaluate on cleaned strips writes {original, cleaned}: NAME=PATH gives the cleaned one its role
    write_report(tmp_path / "ev_rm", {"original": evals["original"], "cleaned": evals["entropy"]}, figures=False)
    merged = load_evaluations([tmp_path / "ev_rm", f"remove={tmp_path / 'ev_rm'}"])
    assert list(merged) == ["original", "cleaned", "remove"]
    written, skipped = paper_figures(merged, tmp_path / "figs2")
    assert {"fig11_removed", "fig_cleaned", "fig_methods"} <= set(written) and "fig10_entropy" in skipped
    from toolkit.errors import InputError
    (tmp_path / "bad.json").write_text(json.dumps({"x": {"foo": 1}}))
    with pytest.raises(InputError, match="not an evaluation"):
        load_evaluations([tmp_path / "bad.json"])


@pytest.mark.parametrize("module", ["viz.views", "viz.colors", "viz.splat", "viz.render", "viz.overlay",
                                    "viz.figures", "viz.report", "viz.cloud3d"])
def test_viz_docstring_examples(module):
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_palette_png_keeps_label_colours_exact(scene, tmp_path):
    import cv2

    from viz.render import save_png

    view = street_view(200, 150)
    rgb, legend = vc.colorize(scene, "label")
    img = draw_legend(render_splat(scene.xyz, rgb, view).image, legend)
    noise = np.random.default_rng(0).integers(0, 256, (150, 200, 3)).astype(np.uint8)
    panel = side_by_side([img, noise])                  # many other colours compete for the palette
    save_png(tmp_path / "p.png", panel, palette=True)
    back = cv2.imread(str(tmp_path / "p.png"))[..., ::-1]
    left = back[:, :200]
    for b in (ROAD, BUILDING, CAR):
        was = (img == color(b)).all(axis=2)
        assert was.any() and (left[was] == color(b)).all()


def test_cluster_legend_names_from_report(tmp_path):
    report = {"clusters": [{"cluster": 3, "mixes": [["building", 0.58], ["vegetation", 0.41]]},
                           {"cluster": 65535, "mixes": []}]}
    (tmp_path / "clusters.json").write_text(json.dumps(report))
    names = vc.cluster_names_from_report(tmp_path / "clusters.json")
    assert names == {3: "building 58% + vegetation 41%"}
    _, legend = vc.cluster_colors(np.array([3, 3, 1, 65535]), names=names)
    assert legend.entries[0][0] == "3: building 58% + vegetation 41%" and legend.entries[-1][0] == "no votes"


def test_render_panel_has_legend_and_title(scene):
    from viz.render import render_panel

    view = street_view(320, 240)
    img = render_panel(scene, "label", view, point_size=2)
    plain = render_panel(scene, "label", view, point_size=2, legend=False, title="")
    r, c = pixel_of(view, (8.0, -3.0, 0.0))
    assert img[r, c].tolist() == color(ROAD)
    differ = (img != plain).any(axis=2)
    assert differ[:20, :60].any() and differ[:80, -100:].any() and not differ[120:, 60:200].any()


def test_point_to_plane_residuals_measure_the_offset():
    rng = np.random.default_rng(5)
    ref = np.c_[rng.uniform(0, 10, 20000), rng.uniform(0, 10, 20000), np.zeros(20000)]      # a plane z = 0
    src = np.c_[rng.uniform(1, 9, 3000), rng.uniform(1, 9, 3000), np.full(3000, 0.03)]      # 3 cm above it
    plane = vo.icp_residuals(src + 5e5, ref + 5e5, to_plane=True)
    point = vo.icp_residuals(src, ref)
    assert np.allclose(plane, 0.03, atol=1e-6)                  # exactly the offset along the normal
    assert (point >= plane - 1e-9).all() and point.mean() > 0.035   # point-to-point adds the sampling gap


def test_clean_error_separates_removed_wrong_and_unseen():
    from toolkit.records import PointCloud

    gt = np.array([0, 0, 13, 13, 2], np.uint8)
    label = np.array([0, 13, 13, 0, 255], np.uint8)         # right, wrong, right, wrong, never seen
    clean = np.array([0, 0, 255, 0, 255], np.uint8)         # kept, flipped right, removed, flipped wrong, -
    pc = PointCloud.from_fields(x=np.zeros(5), y=np.zeros(5), z=np.zeros(5), label=label, gt_label=gt,
                                clean_label=clean)
    before, leg_b = vc.colorize(pc, "error")
    after, leg_a = vc.colorize(pc, "clean_error")
    assert [tuple(c) for c in before] == [vc.CORRECT, vc.WRONG, vc.CORRECT, vc.WRONG, vc.VOID_GREY]
    assert [tuple(c) for c in after] == [vc.CORRECT, vc.CORRECT, vc.REMOVED_GREY, vc.WRONG, vc.VOID_GREY]
    assert "50.0%" in leg_b.entries[1][0] and "33.3%" in leg_a.entries[1][0] and "removed (25.0%)" in leg_a.entries[3][0]


def test_error_colours_are_told_apart():
    """Every colour an error map can show differs clearly from the others (issue 18: "no truth"
    and "no votes" were 200 vs 215 grey)."""
    from toolkit.records import PointCloud

    gt = np.array([0, 0, 255, 13, 2], np.uint8)
    label = np.array([0, 13, 0, 13, 255], np.uint8)          # right, wrong, no truth, -, never seen
    clean = np.array([0, 13, 0, 255, 255], np.uint8)         # right, wrong, no truth, removed, -
    pc = PointCloud.from_fields(x=np.zeros(5), y=np.zeros(5), z=np.zeros(5), label=label, gt_label=gt,
                                clean_label=clean)
    rgb, legend = vc.colorize(pc, "clean_error")
    shown = [tuple(int(v) for v in c) for c in rgb]
    assert shown == [vc.CORRECT, vc.WRONG, vc.UNKNOWN, vc.REMOVED_GREY, vc.VOID_GREY]
    assert [col for _, col in legend.entries] == [vc.CORRECT, vc.WRONG, vc.UNKNOWN, vc.REMOVED_GREY, vc.VOID_GREY]
    cols = np.array(shown, float)
    gaps = [np.abs(a - b).max() for i, a in enumerate(cols) for b in cols[i + 1:]]
    assert min(gaps) >= 40, gaps
