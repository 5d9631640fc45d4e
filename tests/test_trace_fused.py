"""The one-pass path of the transfer's occlusion decision (``core._decide_fused``) against the
generic path it replaces (``core._FUSED = False``: occluder mask, gathered occluders, a grid of
their cells, sorted probe groups): the same decisions, bit for bit, on the simulator street and on
the real KITTI / nuScenes frames, for the grouped probes and for the exact tracer; and the parts it
is built of against independent numpy answers."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import shared_path
from toolkit.errors import InputError
from toolkit.transfer import core
from toolkit.transfer._kernels import _group_keys, _pack_level
from toolkit.transfer.core import TransferOptions, occlusion_decisions
from toolkit.transfer.voxels import VoxelGrid, cell_indices


def _both_paths(monkeypatch, xyz, cam, pose, opts, **kw):
    monkeypatch.setattr(core, "_FUSED", True)
    a = occlusion_decisions(xyz, cam, pose, opts, **kw)
    monkeypatch.setattr(core, "_FUSED", False)
    b = occlusion_decisions(xyz, cam, pose, opts, **kw)
    monkeypatch.setattr(core, "_FUSED", True)
    return a, b


def _assert_same(a, b):
    assert (a.in_image == b.in_image).all()
    assert (a.hidden == b.hidden).all()


def test_fused_decisions_equal_the_generic_path_on_the_street(street, monkeypatch):
    from toolkit.dataset import open_dataset
    from toolkit.io.las import LasSource
    from toolkit.transfer.strip import _load_view

    ds = open_dataset(street)
    camp = ds.campaigns[0]
    src = LasSource(camp.strips[0])
    cloud = src.read()
    asked = hidden = 0
    for per_voxel in (True, False):
        opts = TransferOptions(trace_per_voxel=per_voxel)
        for im in camp.images[::4]:
            v = _load_view(ds, camp, im, False)
            a, b = _both_paths(monkeypatch, cloud.xyz, v.camera, v.pose, opts,
                               grid_origin=opts.grid_origin(src.header.mins), times=cloud["gps_time"],
                               exposure_time=v.time, baseline=10.0)
            _assert_same(a, b)
            asked += int(a.in_image.sum())
            hidden += int(a.hidden.sum())
    assert asked > 10_000 and 0 < hidden < asked       # the views hide some points and show others


@pytest.mark.shared_data
def test_fused_decisions_equal_the_generic_path_on_real_frames(monkeypatch):
    from toolkit.geometry import kitti, nuscenes
    from toolkit.transfer.core import scanner_baseline

    frames = list(kitti.frames(shared_path("kitti_object", "training")))[:2]
    assert frames
    for frame in frames:
        cal = kitti.read_calib(frame.calib)
        xyz = kitti.read_velodyne(frame.velodyne).xyz
        for per_voxel in (True, False):
            a, b = _both_paths(monkeypatch, xyz, cal.camera, cal.pose, TransferOptions(trace_per_voxel=per_voxel),
                               baseline=scanner_baseline(cal.pose.t))
            _assert_same(a, b)
            assert a.in_image.sum() > 10_000
    calib = shared_path("nuscenes_sample", "calib.json")
    cams = nuscenes.read_calib(calib)
    xyz = nuscenes.read_sweep(nuscenes.sweep_path(calib)).xyz
    margins = []
    for c in cams.values():      # the derived ego margin (a vehicle body around the camera) goes through both
        st = core.ViewStats()
        opts = TransferOptions()
        a, b = _both_paths(monkeypatch, xyz, c.camera, c.pose, opts, baseline=scanner_baseline(c.pose.t))
        _assert_same(a, b)
        proj = c.camera.project(xyz, c.pose)
        core._decide(xyz, proj, c.camera, c.pose, opts, opts.grid_origin(xyz.min(axis=0)), st,
                     scanner_baseline(c.pose.t))
        margins.append(st.camera_margin)
    assert max(margins) > 0.5          # the nuScenes rig has a body the margin follows


def test_group_keys_groups_like_numpy_unique_and_keeps_the_input_order(rng):
    keys = rng.integers(0, 50, 5000).astype(np.int64) * 7919 + (1 << 40)
    idx = rng.permutation(20_000)[:5000].astype(np.int64)
    for bound in (0, 50, 10_000):
        order = np.empty(len(keys), np.int64)
        start = np.empty(len(keys) + 1, np.int64)
        ng = _group_keys(keys, idx, bound, order, start)
        distinct = np.unique(keys)
        assert ng == len(distinct) and start[0] == 0 and start[ng] == len(keys)
        seen = set()
        for g in range(ng):
            members = order[start[g]:start[g + 1]]
            k = keys[np.isin(idx, members)]
            assert len(np.unique(k)) == 1 and k[0] not in seen
            seen.add(k[0])
            assert (members == idx[keys == k[0]]).all()        # stable: the members in their input order
    order = np.empty(0, np.int64)
    start = np.empty(1, np.int64)
    assert _group_keys(np.empty(0, np.int64), np.empty(0, np.int64), 0, order, start) == 0 and start[0] == 0


def test_grid_from_keys_is_the_grid_of_the_points(rng):
    pts = rng.uniform(-3, 3, (4000, 3))
    origin = np.array([-6.4, -6.4, -6.4])
    a = VoxelGrid.from_points(pts, 0.1, origin=origin, levels=3)
    packed = np.empty(len(pts), np.int64)
    _pack_level(cell_indices(pts, origin, 0.1), 0, packed)
    b = VoxelGrid.from_keys(np.concatenate([packed[::-1], packed[:100]]), 0.1, origin, levels=3)
    assert a.counts == b.counts and (a.keys0 == b.keys0).all() and (a.table == b.table).all()


def test_fused_path_refuses_points_beyond_the_key_range_like_the_grid():
    from toolkit.geometry import Camera, Pose

    cam = Camera("c", 64, 48, 40.0, 40.0, 31.5, 23.5)
    xyz = np.array([[0.0, 0.0, 5.0], [0.1, 0.0, 5.0], [0.0, 0.0, 60_000.0]])
    opts = TransferOptions(max_range=1e6)
    with pytest.raises(InputError, match="km from the grid origin"):
        occlusion_decisions(xyz, cam, Pose.identity(), opts, grid_origin=np.zeros(3))
    opts2 = replace(opts, trace_per_voxel=False)
    with pytest.raises(InputError, match="km from the grid origin"):
        occlusion_decisions(xyz, cam, Pose.identity(), opts2, grid_origin=np.zeros(3))


# -- the probes without a sort (occlusion._probe_cells) and split into child cells -------------------
def _street_view(street, every=4):
    from toolkit.dataset import open_dataset
    from toolkit.io.las import LasSource
    from toolkit.transfer.strip import _load_view

    ds = open_dataset(street)
    camp = ds.campaigns[0]
    src = LasSource(camp.strips[0])
    cloud = src.read()
    return cloud, src, [_load_view(ds, camp, im, False) for im in camp.images[::every]]


def test_unsplit_probe_cells_are_the_sorted_kernel_bit_for_bit(rng):
    from test_transfer import boxes_on_plane
    from toolkit.transfer.occlusion import occluded_pyramid_grouped, occluded_pyramid_grouped_keys

    pts = boxes_on_plane(rng, 60000, 0.03)
    pts = pts[rng.permutation(len(pts))]                 # any order: the probes must not depend on it
    grid = VoxelGrid.from_points(pts, 0.1, levels=5)
    centre = np.array([0.4, -0.3, 2.4])
    qidx = np.flatnonzero(rng.random(len(pts)) < 0.7)
    for level in (0, 1, 2, 3):
        keys = np.empty(len(qidx), np.int64)
        _pack_level(cell_indices(pts[qidx], grid.origin, 0.1), level, keys)
        sorted_kernel = occluded_pyramid_grouped(grid, pts[qidx], centre, 0.2, 0.03, 2, 2.0, group_level=level,
                                                 probes=6)
        got = occluded_pyramid_grouped_keys(grid, pts, qidx, keys, centre, 0.2, 0.03, 2, 2.0, group_level=level)
        np.testing.assert_array_equal(got, sorted_kernel)
        assert 0.05 < got.mean() < 0.95


def test_a_cell_whose_probes_differ_is_split_and_its_children_probed():
    from toolkit.transfer.occlusion import occluded_pyramid, occluded_pyramid_grouped_keys

    # A wall of voxels at x = 5.0-5.1 m, z < 0.1 hides the lower level-1 cells (20 cm) of a
    # level-2 cell (40 cm) at x = 8.0-8.4 from a camera at x = 2, z = 0 (rays from z < 0.198 meet
    # it): the cell's probes differ; split, each child's probes agree.
    wall = np.array([[50, j, 0] for j in range(-8, 12)])
    grid0 = VoxelGrid.from_cells(wall, 0.1, np.zeros(3), levels=3)
    g = np.arange(0.01, 0.4, 0.035)
    cell = np.array([[8.05, y, z] for y in g for z in g])
    centre = np.array([2.0, 0.2, 0.0])
    grid = VoxelGrid.from_points(np.vstack([grid0.cells0() * 0.1 + 0.05, cell]), 0.1, np.zeros(3), levels=3)
    exact = occluded_pyramid(grid, cell, centre, 0.2)
    assert exact.any() and not exact.all()
    qidx = np.arange(len(cell), dtype=np.int64)
    keys = np.empty(len(cell), np.int64)
    _pack_level(cell_indices(cell, grid.origin, 0.1), 2, keys)
    for split in (None, 1, 0):
        got = occluded_pyramid_grouped_keys(grid, cell, qidx, keys, centre, 0.2, group_level=2, split_level=split)
        np.testing.assert_array_equal(got, exact)


def _exact_agreement(xyz, cam, pose, opts, **kw):
    a = occlusion_decisions(xyz, cam, pose, opts, **kw)
    b = occlusion_decisions(xyz, cam, pose, replace(opts, trace_per_voxel=False), **kw)
    c = occlusion_decisions(xyz, cam, pose, replace(opts, trace_split_level=None), **kw)
    assert (a.in_image == b.in_image).all() and (a.in_image == c.in_image).all()
    q = a.in_image
    return int((a.hidden == b.hidden)[q].sum()), int((a.hidden == c.hidden)[q].sum()), int(q.sum())


def test_split_probes_agree_with_the_exact_tracer_on_the_street(street):
    cloud, src, views = _street_view(street, 3)
    opts = TransferOptions()
    assert opts.trace_split_level is not None                     # the default splits
    same = same_unsplit = total = 0
    for v in views:
        s, u, n = _exact_agreement(cloud.xyz, v.camera, v.pose, opts, grid_origin=opts.grid_origin(src.header.mins),
                                   times=cloud["gps_time"], exposure_time=v.time, baseline=10.0)
        same, same_unsplit, total = same + s, same_unsplit + u, total + n
    assert total > 10_000 and same / total >= 0.999 and same_unsplit / total >= 0.999


@pytest.mark.shared_data
def test_split_probes_agree_with_the_exact_tracer_on_real_frames():
    from toolkit.geometry import kitti, nuscenes
    from toolkit.transfer.core import scanner_baseline

    opts = TransferOptions()
    same = same_unsplit = total = 0
    for frame in kitti.frames(shared_path("kitti_object", "training")):
        cal = kitti.read_calib(frame.calib)
        xyz = kitti.read_velodyne(frame.velodyne).xyz
        s, u, n = _exact_agreement(xyz, cal.camera, cal.pose, opts, baseline=scanner_baseline(cal.pose.t))
        assert n > 10_000 and s / n >= 0.999, (frame.frame, s / n)
        same, same_unsplit, total = same + s, same_unsplit + u, total + n
    calib = shared_path("nuscenes_sample", "calib.json")
    xyz = nuscenes.read_sweep(nuscenes.sweep_path(calib)).xyz
    for c in nuscenes.read_calib(calib).values():
        s, u, n = _exact_agreement(xyz, c.camera, c.pose, opts, baseline=scanner_baseline(c.pose.t))
        same, same_unsplit, total = same + s, same_unsplit + u, total + n
    assert same / total >= 0.999
    # Measured: splitting changed no decision on these frames (the label quality of real_frames.md).
    assert same_unsplit / total >= 0.9999
