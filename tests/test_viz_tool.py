"""lt-render end to end: strips in, PNGs out, on the synthetic scene, the simulator and the real scans."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import shared_path
from test_viz import BUILDING, CAR, CAR_CENTRE, VEG, WALL_X, color, make_scene, pixel_of
from toolkit.io.las import read_points, write_points
from tools.render import run
from viz import views
from viz.splat import render_splat


def _png(path):
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img[..., ::-1]


@pytest.fixture(scope="module")
def strip(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    pc = make_scene(density=0.3)
    pc = pc.with_fields(cluster=(pc["label"] // 2).astype(np.uint16),
                        gt_label=np.where(np.arange(len(pc)) % 10 == 0, VEG, pc["label"]).astype(np.uint8))
    write_points(d / "c0" / "s0.laz", pc)
    return d


def test_birds_eye_label_render(strip, tmp_path):
    out = tmp_path / "bev.png"
    assert run([str(strip), "--color", "label", "--width", "400", "--out", str(out), "-q"]) == 0
    img = _png(out)
    cloud = read_points(strip / "c0" / "s0.laz")
    view = views.birds_eye(cloud.xyz, width=400)            # the tool's own view of the same points
    assert img.shape[:2] == (view.height, view.width)
    r, c = pixel_of(view, CAR_CENTRE + [0, 0, 0.8])
    assert img[r, c].tolist() == color(CAR)
    r, c = pixel_of(view, (WALL_X, -5.0, 8.0))
    assert img[r, c].tolist() == color(BUILDING)
    legend_box = img[:60, -120:]
    assert (np.abs(legend_box.astype(int) - color(CAR)).max(axis=2) < 3).any()    # car swatch in the legend


def test_panels_compare_and_modes(strip, tmp_path):
    out = tmp_path / "panels.png"
    args = [str(strip), "--compare", str(strip), "--color", "label", "cluster", "error", "--width", "200",
            "--view", "look-at", "--eye", "0,0,1.5", "--target", "20,0,1", "--height", "150", "--out", str(out), "-q"]
    assert run(args) == 0
    img = _png(out)
    assert img.shape == (150, 6 * 200 + 5 * 4, 3)
    # the error panel: the planted 10 % wrong points are red somewhere, correct ones green
    err = img[:, 2 * 204:2 * 204 + 200]
    assert (np.abs(err.astype(int) - (213, 0, 0)).max(axis=2) < 3).sum() > 20
    assert (np.abs(err.astype(int) - (0, 158, 115)).max(axis=2) < 3).sum() > 1000


def test_slice_and_errors(strip, tmp_path, capsys):
    out = tmp_path / "slice.png"
    assert run([str(strip), "--slice", "z=0.05", "--voxel", "0.5", "--color", "label", "--out", str(out), "-q"]) == 0
    img = _png(out)
    assert (np.abs(img.astype(int) - color(CAR)).max(axis=2) == 0).sum() > 0
    assert run([str(strip), "--out", str(out), "-q"]) == 2                          # exists, no --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert run([str(strip), "--color", "v_norm", "--out", str(tmp_path / "v.png"), "-q"]) == 2
    assert "lt-occupancy" in capsys.readouterr().err
    assert run([str(tmp_path / "missing"), "--out", str(tmp_path / "m.png"), "-q"]) == 2
    assert run([str(strip), "--out", str(tmp_path / "x.jpg"), "-q"]) == 2
    assert run([str(strip), "--view", "exposure", "--out", str(tmp_path / "e.png"), "-q"]) == 2
    assert "--image" in capsys.readouterr().err


def test_figures_mode(tmp_path):
    from toolkit.evaluation import Evaluation, count_labels, write_report

    truth = np.repeat(np.array([0, 2, 13], np.uint8), 100)
    pred = truth.copy()
    pred[::7] = 0
    write_report(tmp_path / "ev", {"original": Evaluation.from_counts(count_labels(truth, pred))}, figures=False)
    assert run([str(tmp_path / "ev" / "evaluation.json"), "--figures", "--out", str(tmp_path / "figs"), "-q"]) == 0
    assert (tmp_path / "figs" / "fig08a_iou.png").stat().st_size > 1000
    assert (tmp_path / "figs" / "fig09b_confusion_row.png").is_file()


# -- the simulator ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    simulate = pytest.importorskip("tools.simulate")
    out = tmp_path_factory.mktemp("sim") / "tiny"
    assert simulate.run(["--preset", "tiny", "--seed", "0", "--out", str(out), "-q"]) == 0
    return out


def test_exposure_render_lines_up_with_the_label_image(sim):
    from toolkit.dataset import open_dataset
    from toolkit.records import PointCloud

    ds = open_dataset(sim)
    camp = ds.campaigns[0]
    cloud = PointCloud.concatenate([read_points(p) for p in camp.strips])
    rec = camp.images[len(camp.images) // 2]
    view, rec = views.from_image(ds, rec.path.stem)
    truth_path = rec.path.parent.parent / "truth_labels" / rec.path.name
    if not truth_path.is_file():
        pytest.skip(f"the simulator wrote no truth label image {truth_path}")
    truth = cv2.imread(str(truth_path), cv2.IMREAD_UNCHANGED)
    res = render_splat(cloud.xyz, np.zeros((len(cloud), 3), np.uint8), view, point_size=1)
    seen = res.covered
    agree = np.mean(cloud["gt_label"][res.index[seen]] == truth[seen])
    # the same points from another exposure's pose agree much less: the pose is what lines them up
    other = camp.images[0] if camp.images[0].path != rec.path else camp.images[-1]
    wrong_view, _ = views.from_image(ds, other.path.stem)
    res2 = render_splat(cloud.xyz, np.zeros((len(cloud), 3), np.uint8), wrong_view, point_size=1)
    agree_wrong = np.mean(cloud["gt_label"][res2.index[res2.covered]] == truth[res2.covered])
    assert seen.mean() > 0.05 and agree > 0.75 and agree > agree_wrong + 0.1, (agree, agree_wrong)


def test_overlay_and_occlusion_on_the_simulator(sim, tmp_path):
    from toolkit.dataset import open_dataset

    ds = open_dataset(sim)
    camp = ds.campaigns[0]
    rec = camp.images[len(camp.images) // 2]
    strips = str(sim / camp.strips[0].relative_to(sim).parent)
    out = tmp_path / "overlay.png"
    assert run([strips, "--dataset", str(sim), "--image", rec.path.stem, "--overlay", "--color", "depth", "gt",
                "--out", str(out), "-q"]) == 0
    img = _png(out)
    cam = ds.cameras[rec.camera]
    assert img.shape == (cam.height, 2 * cam.width + 4, 3)
    photo = cv2.imread(str(rec.path))[..., ::-1]
    # points were drawn: the panel differs from the photo in many pixels
    assert (np.abs(img[:, :cam.width].astype(int) - photo).max(axis=2) > 40).mean() > 0.03
    occ = tmp_path / "occ.png"
    assert run([strips, "--dataset", str(sim), "--image", rec.path.stem, "--color", "occlusion",
                "--out", str(occ), "-q"]) == 0
    img = _png(occ)
    kept = (np.abs(img.astype(int) - (0, 158, 115)).max(axis=2) < 3).sum()
    hidden = (np.abs(img.astype(int) - (213, 0, 0)).max(axis=2) < 3).sum()
    assert kept > 100 and hidden > 10


# -- real scans -----------------------------------------------------------------------------------------

@pytest.mark.shared_data
@pytest.mark.parametrize("scan", ["kitti", "nuscenes"])
def test_real_scan_birds_eye(scan, tmp_path):
    if scan == "kitti":
        path = shared_path("kitti_object", "training", "velodyne", "000000.bin")
    else:
        base = shared_path("nuscenes_sample")
        path = next(base.glob("*LIDAR_TOP*.pcd.bin"))
    out = tmp_path / f"{scan}.png"
    assert run([str(path), "--color", "intensity", "--width", "400", "--height", "400", "--out", str(out),
                "--no-legend", "-q"]) == 0
    img = _png(out)
    background = np.array([48, 48, 56])
    drawn = np.abs(img.astype(int) - background).max(axis=2) > 0
    n = np.fromfile(path, dtype="<f4").size // (4 if scan == "kitti" else 5)
    assert drawn.mean() > 0.02, drawn.mean()          # a 360° scan from above is not blank
    assert n > 10_000


@pytest.mark.shared_data
def test_real_frame_overlay_kitti(tmp_path):
    root = shared_path("kitti_object", "training")
    kitti = pytest.importorskip("toolkit.geometry.kitti")
    calib = kitti.read_calib(root / "calib" / "000000.txt")
    scan = kitti.read_velodyne(root / "velodyne" / "000000.bin")
    proj = calib.camera.project(scan.xyz, calib.pose)
    out = tmp_path / "kitti.png"
    assert run([str(root / "velodyne" / "000000.bin"), "--calib", str(root / "calib" / "000000.txt"), "--overlay",
                "--color", "depth", "--no-legend", "--point-size", "1", "--out", str(out), "-q"]) == 0
    img = _png(out)
    photo = cv2.imread(str(root / "image_2" / "000000.png"))[..., ::-1]
    assert img.shape == photo.shape
    changed = np.abs(img.astype(int) - photo.astype(int)).max(axis=2) > 0
    # every changed pixel (below the title strip) is one a point projects to, and most such pixels changed
    rows, cols = proj.pixel_indices()
    hit = np.zeros(changed.shape, bool)
    hit[rows[proj.valid], cols[proj.valid]] = True
    body = slice(30, None)
    assert not (changed[body] & ~hit[body]).any()
    assert changed[body][hit[body]].mean() > 0.9


def _real_transferred_strip(tmp_path, which: str):
    """A real scan labelled by lt-transfer from the ESPNet reference segmentation of its photo(s)."""
    frames = pytest.importorskip("toolkit.transfer.frames")
    transfer = pytest.importorskip("tools.transfer")
    ref = shared_path("espnet_cityscapes", "reference")
    if which == "kitti":
        kitti = pytest.importorskip("toolkit.geometry.kitti")
        root = shared_path("kitti_object", "training")
        calib = kitti.read_calib(root / "calib" / "000000.txt")
        cloud = kitti.read_velodyne(root / "velodyne" / "000000.bin")
        cams = [("image_2", calib.camera, calib.pose, ref / "kitti_000000__decoder_q8.png", root / "image_2" / "000000.png")]
    else:
        nus = pytest.importorskip("toolkit.geometry.nuscenes")
        base = shared_path("nuscenes_sample")
        rig = nus.read_calib(base / "calib.json")
        cloud = nus.read_sweep(next(base.glob("*LIDAR_TOP*.pcd.bin")))
        cams = [(n, rig[n].camera, rig[n].pose, ref / f"nuscenes_{n}__decoder_q8.png", rig[n].image)
                for n in ("CAM_FRONT", "CAM_BACK")]
    ds = frames.write_frame_dataset(tmp_path / "ds", cloud, cams, name=which)
    # the nuScenes sweep holds the ego car around its cameras: the transfer needs a camera margin there
    margin = ["--camera-margin", "1.5"] if which == "nuscenes" else []
    assert transfer.run(["--dataset", str(ds), "--out", str(tmp_path / "in"), "-q"] + margin) == 0
    out = read_points(next((tmp_path / "in").rglob("*.laz")))
    return ds, int((out["n_views"] > 0).sum()), len(out)


@pytest.mark.shared_data
@pytest.mark.parametrize("which", ["kitti", "nuscenes"])
def test_cluster_and_render_real_frames(which, tmp_path):
    from toolkit.labels import CITYSCAPES
    from tools.cluster import run as cluster

    ds, seen, n = _real_transferred_strip(tmp_path, which)
    assert seen > 5000
    out = tmp_path / "cluster"
    assert cluster(["--in", str(tmp_path / "in"), "--out", str(out), "--k", "4", "-q"]) == 0
    rep = json.loads((out / "clusters.json").read_text())
    assert sum(c["points"] for c in rep["clusters"]) == n
    # the transferred labels over the photo they came from, through the frame dataset's camera
    image = "image_2" if which == "kitti" else "CAM_FRONT"
    over = tmp_path / "over.png"
    assert run([str(out), "--dataset", str(ds), "--image", image, "--overlay", "--color", "label",
                "--no-legend", "--out", str(over), "-q"]) == 0
    from toolkit.dataset import open_dataset
    cam = open_dataset(ds).cameras[image]
    over_img = _png(over)
    assert over_img.shape[:2] == (cam.height, cam.width)
    palette = CITYSCAPES.colors[:19]
    labelled = (over_img.reshape(-1, 1, 3) == palette[None]).all(axis=2).any(axis=1).sum()
    assert labelled > 1000, labelled
    png = tmp_path / "real.png"
    assert run([str(out), "--color", "label", "cluster", "--width", "300", "--height", "300", "--out", str(png), "-q"]) == 0
    img = _png(png)
    assert img.shape == (300, 604, 3)
    # the points the camera saw carry Cityscapes class colours in the label panel
    panel = img[:, :300].reshape(-1, 3)
    classes = (panel[:, None, :] == CITYSCAPES.colors[None, :19, :]).all(axis=2).any(axis=1)
    assert classes.sum() > 500, classes.sum()


def test_residual_colours_against_a_reference(strip, tmp_path):
    """An ICP check: a copy shifted by 20 cm shows large residuals, the cloud against itself none."""
    cloud = read_points(strip / "c0" / "s0.laz")
    shifted = cloud.with_fields(x=cloud["x"] + 0.2)
    write_points(tmp_path / "moved" / "s0.laz", shifted)
    same, moved = tmp_path / "same.png", tmp_path / "moved.png"
    common = ["--color", "residual", "--reference", str(strip), "--residual-max", "0.3", "--width", "200",
              "--no-legend", "-q"]
    assert run([str(strip), "--out", str(same)] + common) == 0
    assert run([str(tmp_path / "moved"), "--out", str(moved)] + common) == 0
    a, b = _png(same).astype(int), _png(moved).astype(int)
    bg = np.array([48, 48, 56])
    drawn_a, drawn_b = (a != bg).any(axis=2), (b != bg).any(axis=2)
    assert drawn_a.mean() > 0.3 and drawn_b.mean() > 0.3
    # magma: zero residual is nearly black; 20 cm against a ~5 cm point spacing is much brighter
    assert a[drawn_a].sum(axis=1).mean() < 60 < b[drawn_b].sum(axis=1).mean()


def test_library_render_is_the_tool(strip, tmp_path):
    """viz.render.run draws the bytes lt-render writes; --in and the old --voxel spelling mean the same."""
    import viz.render
    from toolkit.errors import InputError, OutputExistsError

    argv = ["--color", "label", "entropy", "--width", "200", "--view", "look-at", "--eye", "0,0,1.5",
            "--target", "20,0,1", "-q"]
    assert run([str(strip), *argv, "--out", str(tmp_path / "cli.png")]) == 0
    assert run(["--in", str(strip), *argv, "--out", str(tmp_path / "in.png")]) == 0
    opts = viz.render.RenderOptions(color=["label", "entropy"], width=200, view="look-at", eye="0,0,1.5",
                                    target="20,0,1")
    report = viz.render.run([strip], tmp_path / "lib.png", opts)
    cli = (tmp_path / "cli.png").read_bytes()
    assert (tmp_path / "lib.png").read_bytes() == cli == (tmp_path / "in.png").read_bytes()
    assert report.size == (2 * 200 + 4, 200 * 9 // 16) and report.points == len(read_points(strip / "c0" / "s0.laz"))
    with pytest.raises(OutputExistsError):
        viz.render.run([strip], tmp_path / "lib.png", opts)
    for spelling in ("--voxel", "--voxel-size"):
        out = tmp_path / f"slice{spelling}.png"
        assert run([str(strip), "--slice", "z=0.05", spelling, "0.5", "--out", str(out), "-q"]) == 0
    assert (tmp_path / "slice--voxel.png").read_bytes() == (tmp_path / "slice--voxel-size.png").read_bytes()
    with pytest.raises(InputError, match="view"):
        viz.render.RenderOptions(view="sideways")
