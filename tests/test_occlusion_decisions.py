"""One occlusion decision for lt-transfer and lt-render: same options, same mask.

Both paths end in :func:`toolkit.transfer.core.occlusion_decisions` / ``_decide``; these tests
run the two tools end to end on a dataset with a single image, where the transfer's votes are
that image's decisions (a point in the image got a vote exactly when it was not hidden), and
compare them with what lt-render shows for that image.
"""

from __future__ import annotations

import json
import shutil
from argparse import Namespace
from dataclasses import replace

import numpy as np
import pytest

from conftest import shared_path
from toolkit.dataset import open_dataset
from toolkit.io.las import read_points
from toolkit.transfer.core import TransferOptions, occlusion_decisions
from tools import render, transfer

# Not the defaults: a render that ignored the transfer's options would show other decisions.
# The occlusion decisions alone: the vote filters (--bleed-px, --min-confidence) act after them and are
# no occlusion, so lt-render --color occlusion does not show them.
OPTIONS = ["--far-level", "1", "--near", "1.0", "--margin-rel", "0.05", "--bleed-px", "0"]


def _one_image(dataset, dest, index):
    """A copy of a one-campaign dataset that lists only its ``index``-th image."""
    shutil.copytree(dataset, dest)
    ds = open_dataset(dest)
    camp = ds.campaigns[0]
    stem = camp.images[index].path.stem
    rows = camp.images_path.read_text().splitlines()
    assert stem in rows[1 + index]
    camp.images_path.write_text("\n".join([rows[0], rows[1 + index]]) + "\n")
    return dest, stem


def _render_decisions(inputs, dataset=None, image=None, calib=None, transfer_options=None):
    args = Namespace(inputs=[str(i) for i in inputs], dataset=dataset, image=image, calib=calib, camera="CAM_FRONT",
                     campaign=None, transfer_options=transfer_options)
    clouds = render.with_decisions(args.inputs, args)
    assert len(clouds) == 1
    c = clouds[0]
    return c[render.OCCL_ASKED].astype(bool), c[render.OCCL_HIDDEN].astype(bool)


def _transfer_votes(dataset, out, extra=()):
    assert transfer.run(["--dataset", str(dataset), "--out", str(out), "-q", *OPTIONS, *extra]) == 0
    ds = open_dataset(dataset)
    stem = ds.campaigns[0].strips[0].stem
    return read_points(out / ds.campaigns[0].name / f"{stem}.laz")["n_views"] > 0


def test_render_shows_the_transfers_decisions_on_the_street(street, tmp_path):
    ds_path, stem = _one_image(street, tmp_path / "one", 4)
    voted = _transfer_votes(ds_path, tmp_path / "t")
    strip = open_dataset(ds_path).campaigns[0].strips[0]
    asked, hidden = _render_decisions([strip], ds_path, stem)          # no transfer.json near the dataset
    # The strip lies in the dataset, not beside transfer.json: lt-render fell back to the defaults ...
    asked_t, hidden_t = _render_decisions([strip], ds_path, stem, transfer_options=tmp_path / "t" / "transfer.json")
    assert asked_t.sum() > 1000 and hidden_t.sum() > 50
    np.testing.assert_array_equal(asked_t & ~hidden_t, voted)         # ... with the transfer's options: identical
    assert (hidden != hidden_t).sum() > 0                             # the options matter on this street
    # The transfer's output strip found its transfer.json by itself.
    out_strip = tmp_path / "t" / open_dataset(ds_path).campaigns[0].name / strip.with_suffix(".laz").name
    asked_o, hidden_o = _render_decisions([out_strip], ds_path, stem)
    np.testing.assert_array_equal(hidden_o, hidden_t)
    # A TOML config of lt-transfer gives the same options as its transfer.json.
    cfg = tmp_path / "transfer.toml"
    cfg.write_text("[transfer]\nfar_level = 1\nnear = 1.0\nmargin_rel = 0.05\nbleed_px = 0\n")
    assert transfer.options_from_file(cfg) == transfer.options_from_file(tmp_path / "t" / "transfer.json")


def test_occlusion_decisions_match_the_transfer_per_view(street):
    from toolkit.io.las import LasSource
    from toolkit.transfer.core import transfer_labels
    from toolkit.transfer.strip import _load_view

    ds = open_dataset(street)
    camp = ds.campaigns[0]
    src = LasSource(camp.strips[0])
    cloud = src.read()
    for mode in ("raytrace", "zbuffer"):
        opts = TransferOptions(occlusion=mode, far_level=1, trace_per_voxel=mode == "raytrace", bleed_px=0)
        origin = opts.grid_origin(src.header.mins)
        for im in camp.images[::5]:
            view = _load_view(ds, camp, im, False)
            view.baseline = 2.0                             # parallax margins in play
            d = occlusion_decisions(cloud, view.camera, view.pose, opts, grid_origin=origin, exposure_time=view.time,
                                    baseline=2.0)
            hist = transfer_labels(cloud, [view], options=opts)
            np.testing.assert_array_equal(hist.sum(1) > 0, d.voted)


@pytest.mark.shared_data
def test_render_shows_the_transfers_decisions_on_a_kitti_frame(tmp_path):
    from toolkit.geometry import kitti
    from toolkit.transfer.frames import write_frame_dataset

    frame = kitti.frames(shared_path("kitti_object", "training"))[0]
    cal = kitti.read_calib(frame.calib)
    png = shared_path("espnetv2_cityscapes", "reference", "kitti_000000__s2.0_1024x512.png")
    ds = write_frame_dataset(tmp_path / "k", kitti.read_velodyne(frame.velodyne),
                             [("image_2", cal.camera, cal.pose, png, frame.image)], "kitti")
    voted = _transfer_votes(ds, tmp_path / "t")
    asked, hidden = _render_decisions([tmp_path / "t" / "kitti"], ds, "image_2")
    assert hidden.sum() > 500
    np.testing.assert_array_equal(asked & ~hidden, voted)
    # --calib (the KITTI calibration itself) gives the same camera, hence the same decisions.
    asked_c, hidden_c = _render_decisions([tmp_path / "t" / "kitti"], calib=frame.calib,
                                          transfer_options=tmp_path / "t" / "transfer.json")
    assert (hidden_c == hidden).mean() > 0.999
    rep = json.loads((tmp_path / "t" / "transfer.json").read_text())
    assert rep["total"]["occluded"] == int(hidden.sum())


@pytest.mark.shared_data
def test_parallax_margins_stop_hiding_a_single_scan_but_keep_the_strip_decisions(street):
    """KITTI: the camera is 0.33 m from the LiDAR, so true occlusion is rare; the old margins hid
    about a third of the in-image points (the coarse cells of the ground block grazing rays), the
    parallax margins hide a few per cent. A mobile-mapping strip (cameras metres from where the
    points were scanned) keeps nearly the same decisions."""
    from toolkit.geometry import kitti
    from toolkit.io.las import LasSource
    from toolkit.transfer.core import scanner_baseline
    from toolkit.transfer.strip import _load_view

    frame = kitti.frames(shared_path("kitti_object", "training"))[0]
    cal = kitti.read_calib(frame.calib)
    xyz = kitti.read_velodyne(frame.velodyne).xyz
    b = scanner_baseline(cal.pose.t)
    assert 0.2 < b < 0.5
    old = occlusion_decisions(xyz, cal.camera, cal.pose, TransferOptions(parallax=False))
    new = occlusion_decisions(xyz, cal.camera, cal.pose, TransferOptions(), baseline=b)
    assert (old.in_image == new.in_image).all()
    assert old.hidden[old.in_image].mean() > 0.25 and new.hidden[new.in_image].mean() < 0.08
    assert not (new.hidden & ~old.hidden).any() or (new.hidden & ~old.hidden).sum() < 0.002 * new.in_image.sum()
    ds = open_dataset(street)
    camp = ds.campaigns[0]
    src = LasSource(camp.strips[0])
    cloud = src.read()
    t = cloud["gps_time"]
    same = total = 0
    for im in camp.images[::4]:
        v = _load_view(ds, camp, im, False)
        opts = TransferOptions()
        w = t[(t >= v.time - opts.time_window) & (t <= v.time + opts.time_window)]
        base = scanner_baseline(v.pose.t, w, camp.trajectory)
        kw = dict(grid_origin=opts.grid_origin(src.header.mins), times=t, exposure_time=v.time)
        a = occlusion_decisions(cloud, v.camera, v.pose, TransferOptions(parallax=False), **kw)
        p = occlusion_decisions(cloud, v.camera, v.pose, opts, baseline=base, **kw)
        same += int((a.hidden == p.hidden)[a.in_image].sum())
        total += int(a.in_image.sum())
    assert total > 10_000 and same / total > 0.98


def _agreement(xyz, views, opts, **kw):
    """Share of in-image decisions with per-voxel probes equal to tracing every point."""
    same = total = 0
    for cam, pose, extra in views:
        a = occlusion_decisions(xyz, cam, pose, opts, **kw, **extra)
        b = occlusion_decisions(xyz, cam, pose, replace(opts, trace_per_voxel=False), **kw, **extra)
        assert (a.in_image == b.in_image).all()
        same += int((a.hidden == b.hidden)[a.in_image].sum())
        total += int(a.in_image.sum())
    return same / total, total


def test_per_voxel_probes_agree_with_the_exact_tracer_on_the_street(street):
    from toolkit.io.las import LasSource
    from toolkit.transfer.strip import _load_view

    ds = open_dataset(street)
    camp = ds.campaigns[0]
    src = LasSource(camp.strips[0])
    cloud = src.read()
    opts = TransferOptions()
    views = []
    for im in camp.images[::3]:
        v = _load_view(ds, camp, im, False)
        views.append((v.camera, v.pose, {"exposure_time": v.time, "baseline": 10.0}))
    share, total = _agreement(cloud.xyz, views, opts, grid_origin=opts.grid_origin(src.header.mins),
                              times=cloud["gps_time"])
    assert total > 10_000 and share >= 0.999


@pytest.mark.shared_data
def test_per_voxel_probes_agree_with_the_exact_tracer_on_real_frames():
    from toolkit.geometry import kitti, nuscenes
    from toolkit.transfer.core import scanner_baseline

    for frame in kitti.frames(shared_path("kitti_object", "training")):
        cal = kitti.read_calib(frame.calib)
        xyz = kitti.read_velodyne(frame.velodyne).xyz
        share, total = _agreement(xyz, [(cal.camera, cal.pose, {"baseline": scanner_baseline(cal.pose.t)})],
                                  TransferOptions())
        assert total > 10_000 and share >= 0.999, (frame.frame, share)
    calib = shared_path("nuscenes_sample", "calib.json")
    cams = nuscenes.read_calib(calib)
    xyz = nuscenes.read_sweep(nuscenes.sweep_path(calib)).xyz
    opts = TransferOptions(camera_margin=1.5)
    share, total = _agreement(xyz, [(c.camera, c.pose, {"baseline": scanner_baseline(c.pose.t)}) for c in cams.values()],
                              opts)
    assert total > 10_000 and share >= 0.999, share


def _body_scene():
    """A camera (at a voxel centre, looking +z, y down) on a vehicle whose hood the scan holds: a
    sheet of points 7 cm below the camera from 1 cm to 1 m ahead, 2 m wide; a wall at 10 m seen
    over the hood; a pillar at 5 m in front of part of the wall. Every segment from a wall point
    to the camera crosses the hood's plane (y = 0.12) beyond its end (z > 1.27 m) or never, so the
    hood hides nothing; the pillar hides what lies behind it."""
    from toolkit.geometry import Camera, Pose

    cam = Camera("c", 160, 120, 100.0, 100.0, 79.5, 59.5)
    pose = Pose(np.eye(3), np.array([0.05, 0.05, 0.05]))
    g = np.arange(-1.0, 1.0001, 0.04)
    hx, hz = np.meshgrid(g, np.arange(0.06, 1.0001, 0.04))
    hood = np.column_stack([hx.ravel(), np.full(hx.size, 0.12), hz.ravel()])
    wx, wy = np.meshgrid(np.arange(-4.0, 4.0001, 0.05), np.arange(-3.0, 0.6001, 0.05))
    wall = np.column_stack([wx.ravel(), wy.ravel(), np.full(wx.size, 10.0)])
    px, py, pz = np.meshgrid(np.arange(-0.5, 0.5001, 0.04), np.arange(-2.0, 0.2001, 0.04), np.arange(4.9, 5.1001, 0.04))
    pillar = np.column_stack([px.ravel(), py.ravel(), pz.ravel()])
    return cam, pose, hood, wall, pillar


def _behind_pillar(wall, centre, shrink):
    """Exact truth: does the segment from each wall point to the camera cross the pillar's slab
    (z 4.9..5.1) inside its x/y extent, shrunk (> 0) or grown (< 0) by ``shrink`` metres?"""
    t = (5.0 - wall[:, 2]) / (centre[2] - wall[:, 2])
    at = wall + t[:, None] * (centre - wall)
    return ((np.abs(at[:, 0]) <= 0.5 - shrink) & (at[:, 1] >= -2.0 + shrink) & (at[:, 1] <= 0.2 - shrink))


def test_the_camera_margin_follows_a_vehicle_body_around_the_camera():
    from toolkit.transfer.core import ego_margin

    cam, pose, hood, wall, pillar = _body_scene()
    xyz = np.vstack([hood, wall, pillar])
    n_hood, n_wall = len(hood), len(wall)
    on_wall = slice(n_hood, n_hood + n_wall)
    opts = TransferOptions()
    far = np.hypot(1.0, 1.0) + 0.01                 # the hood's farthest point from the camera
    m = ego_margin(xyz, pose.t, opts)
    assert far < m < 4.0                            # beyond the body, short of the pillar (4.85 m)
    new = occlusion_decisions(xyz, cam, pose, opts)
    old = occlusion_decisions(xyz, cam, pose, replace(opts, ego_margin=False))
    in_image = new.in_image[on_wall]
    assert in_image.sum() > 10_000 and (old.in_image == new.in_image).all()
    hidden_new, hidden_old = new.hidden[on_wall], old.hidden[on_wall]
    clear = ~_behind_pillar(wall, pose.t, -0.6)     # rays that pass the pillar by more than 0.6 m
    behind = _behind_pillar(wall, pose.t, 0.3)      # rays through its core
    assert (in_image & clear).sum() > 5_000 and (in_image & behind).sum() > 500
    # Without the margin the hood's cells around the camera hide (nearly) every wall point.
    assert hidden_old[in_image & clear].mean() > 0.9
    # With it: the body hides nothing, the pillar still hides what is behind it.
    assert not hidden_new[in_image & clear].any()
    assert hidden_new[in_image & behind].all()
    # A hand-set margin is a floor: a larger one drops the pillar as an occluder.
    wide = occlusion_decisions(xyz, cam, pose, replace(opts, camera_margin=6.0))
    assert not wide.hidden[on_wall][in_image & behind].any()
    # No body: the same scene without the hood has margin 0 and the same decisions either way.
    scene = np.vstack([wall, pillar])
    assert ego_margin(scene, pose.t, opts) == 0.0
    a = occlusion_decisions(scene, cam, pose, opts)
    b = occlusion_decisions(scene, cam, pose, replace(opts, ego_margin=False))
    assert (a.hidden == b.hidden).all() and (a.in_image == b.in_image).all()


def test_the_derived_camera_margin_is_zero_on_kitti_and_on_the_street(street):
    """Neither a KITTI scan nor a mobile-mapping strip holds the vehicle: every view's derived
    margin is 0 and its decisions are the old ones, point for point."""
    from toolkit.io.las import LasSource
    from toolkit.transfer.core import _bounds, ego_margin, scanner_baseline
    from toolkit.transfer.strip import _load_view
    from toolkit.transfer.views import frustum_mask

    opts = TransferOptions()
    ds = open_dataset(street)
    checked = 0
    for camp in ds.campaigns:
        src = LasSource(camp.strips[0])
        cloud = src.read()
        t = cloud["gps_time"]
        for im in camp.images[::3]:
            v = _load_view(ds, camp, im, False)
            near = np.linalg.norm(cloud.xyz - v.pose.t, axis=1) < opts.ego_reach + opts.ego_gap
            assert ego_margin(cloud.xyz[near], v.pose.t, opts) == 0.0
            checked += 1
        v = _load_view(ds, camp, camp.images[0], False)
        kw = dict(grid_origin=opts.grid_origin(src.header.mins), times=t, exposure_time=v.time, baseline=10.0)
        a = occlusion_decisions(cloud, v.camera, v.pose, opts, **kw)
        b = occlusion_decisions(cloud, v.camera, v.pose, replace(opts, ego_margin=False), **kw)
        assert a.in_image.sum() > 1000 and (a.hidden == b.hidden).all()
    assert checked >= 4
    root = shared_path("kitti_object", "training")
    from toolkit.geometry import kitti

    for frame in kitti.frames(root):
        cal = kitti.read_calib(frame.calib)
        xyz = kitti.read_velodyne(frame.velodyne).xyz
        occ = frustum_mask(xyz, cal.camera, cal.pose, far=80.0, margin=np.sqrt(3) * opts.voxel_size,
                           bounds=_bounds(cal.camera))
        assert ego_margin(xyz[occ], cal.pose.t, opts) == 0.0, frame.frame
        b = scanner_baseline(cal.pose.t)
        new = occlusion_decisions(xyz, cal.camera, cal.pose, opts, baseline=b)
        old = occlusion_decisions(xyz, cal.camera, cal.pose, replace(opts, ego_margin=False), baseline=b)
        assert (new.hidden == old.hidden).all() and (new.in_image == old.in_image).all()
