"""KITTI odometry / SemanticKITTI sequence -> one dataset (see :mod:`toolkit.importers`).

Sequence layout: ``velodyne/NNNNNN.bin``; ``image_2/NNNNNN.png`` when present; ``calib.txt``
(``P2``, ``Tr`` = Velodyne -> camera 0; or ``--calib FILE``); ``times.txt`` (one time per scan)
and ``poses.txt`` (one 3x4 camera-0 pose per scan, in the first scan's camera-0 frame) when
present; SemanticKITTI ``labels/NNNNNN.label`` (uint32 per point, lower 16 bits the semantic id)
when present, mapped through :data:`toolkit.label_maps.SEMANTICKITTI_TO_TRAIN_ID` into the strips'
``gt_label`` field (``ground_truth = "field:gt_label"``).

With ``poses.txt`` and ``times.txt``: one trajectory campaign. The body is the Velodyne; its pose
at scan i is ``Tr^-1 · P_i · Tr`` (world = the first scan's Velodyne frame, z up); points are
written in world coordinates at their scan's time, ``--scans-per-strip`` scans per strip.
Without poses: a frames campaign, one strip per scan in its own coordinates (``times.txt`` is
then recorded in ``import.json`` only: real times 0.1 s apart would let neighbouring scans vote on
each other). The calibration is needed only for images or poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError, PointFileError
from ..geometry import Trajectory
from ..geometry import kitti
from ..label_maps import semantickitti_train_ids
from ..progress import progress
from ..records import PointCloud
from ._writer import DatasetBuilder, frame_time, require_points


def _read_table(path: Path, columns: int, what: str) -> np.ndarray:
    try:
        table = np.loadtxt(path, ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise InputError(path, f"cannot parse {what} ({exc})", f"use an unmodified KITTI {path.name}") from None
    if table.size == 0:
        table = table.reshape(0, columns)
    if table.shape[1] != columns or not np.isfinite(table).all():
        raise InputError(path, f"{what} rows need {columns} finite numbers, got {table.shape[1]}",
                         f"use an unmodified KITTI {path.name}")
    return table


def read_labels(path: Path, n_points: int) -> tuple[np.ndarray, int]:
    """A SemanticKITTI ``.label`` file -> (uint8 trainIds, points with an id outside the table)."""
    size = path.stat().st_size
    if size % 4 or size // 4 != n_points:
        raise PointFileError(path, f"{size} bytes is not {n_points} uint32 labels (one per point of the scan)",
                             "use the .label file that belongs to this scan")
    return semantickitti_train_ids(np.fromfile(path, dtype="<u4"))


def velodyne_poses(poses: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """(n, 4, 4) Velodyne -> world (first scan's Velodyne frame) from KITTI camera-0 poses (n, 12)."""
    T = np.eye(4)
    T[:3, :] = Tr
    P = np.repeat(np.eye(4)[None], len(poses), axis=0)
    P[:, :3, :] = poses.reshape(-1, 3, 4)
    return np.linalg.inv(T)[None] @ P @ T[None]


def import_kitti_odometry(seq, out, overwrite: bool = False, name: str | None = None, calib: Path | None = None,
                          scans_per_strip: int = 100, creation_date=None) -> Path:
    seq = Path(seq)
    if not (seq / "velodyne").is_dir():
        raise InputError(seq, "lacks velodyne/", "pass a KITTI odometry sequence directory (velodyne/, calib.txt, ...)")
    scans = sorted((seq / "velodyne").glob("*.bin"))
    if not scans:
        raise InputError(seq / "velodyne", "no .bin scans", "pass a sequence directory with velodyne/NNNNNN.bin")
    if scans_per_strip < 1:
        raise InputError("--scans-per-strip", f"must be >= 1, got {scans_per_strip}", "give a positive number")
    try:
        index = [int(p.stem) for p in scans]
    except ValueError:
        raise InputError(seq / "velodyne", "scan names are not scan numbers (NNNNNN.bin)",
                         "keep KITTI's file names") from None
    images_dir = seq / "image_2"
    has_images = images_dir.is_dir()
    poses_path, times_path = seq / "poses.txt", seq / "times.txt"
    has_poses = poses_path.is_file()
    calib_path = Path(calib) if calib is not None else seq / "calib.txt"
    need_calib = has_images or has_poses
    if calib is not None and not calib_path.is_file():
        raise InputError(calib_path, "calibration file not found", "check the --calib path")
    if need_calib and not calib_path.is_file():
        raise InputError(calib_path, "calibration file not found (needed for image_2/ and poses.txt)",
                         "put the sequence's calib.txt there, or pass --calib FILE")
    times = _read_table(times_path, 1, "times")[:, 0] if times_path.is_file() else None
    poses = _read_table(poses_path, 12, "poses") if has_poses else None
    for what, table, path in (("time", times, times_path), ("pose", poses, poses_path)):
        if table is not None and max(index) >= len(table):
            raise InputError(path, f"has {len(table)} rows but scan {max(index):06d} needs row {max(index) + 1}",
                             f"use the {path.name} of this sequence")
    if has_poses and times is None:
        raise InputError(times_path, "poses.txt needs times.txt (the scan times)", "put the sequence's times.txt beside it")
    trajectory_kind = has_poses and len(scans) >= 2
    labels_dir = seq / "labels"
    has_labels = labels_dir.is_dir()
    calib_obj = None
    max_gap = None
    with DatasetBuilder(out, overwrite, name or seq.name, creation_date) as b:
        if calib_path.is_file():
            # the image size comes from the images; without images only Tr is used
            size = kitti.image_size(images_dir / f"{scans[0].stem}.png") if has_images else (1, 1)
            calib_obj = kitti.read_odometry_calib(calib_path, image_size=size)
        traj = None
        if trajectory_kind:
            T = velodyne_poses(poses[index], calib_obj.Tr_velo_to_cam)
            t_scan = times[index]
            if (np.diff(t_scan) <= 0).any():
                raise InputError(times_path, "scan times are not strictly increasing", "use the sequence's times.txt")
            traj = Trajectory(t_scan, T[:, :3, 3], T[:, :3, :3], max_gap=np.inf, source=str(poses_path))
            traj.write_csv(b.tmp / "trajectory.csv")
            max_gap = max(1.0, float(np.max(np.diff(t_scan))) * 1.5)
        unknown = 0
        group: list[PointCloud] = []
        group_stem = None
        for k, (scan, i) in enumerate(progress(list(zip(scans, index)), desc="import kitti-odometry", unit="scan")):
            t = float(times[i]) if trajectory_kind else frame_time(k)
            cloud = require_points(kitti.read_velodyne(scan), scan)
            fields = {"gps_time": np.full(len(cloud), t)}
            if has_labels:
                label_path = labels_dir / f"{scan.stem}.label"
                if not label_path.is_file():
                    raise InputError(label_path, f"scan {scan.stem} has no label file while labels/ exists",
                                     "restore it, or move labels/ away to import without ground truth")
                fields["gt_label"], bad = read_labels(label_path, len(cloud))
                unknown += bad
            if trajectory_kind:
                pose = traj.pose_at(t)
                xyz = cloud.xyz @ pose.R.T + pose.t
                fields.update(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
            cloud = cloud.with_fields(**fields)
            if has_images:
                image = images_dir / f"{scan.stem}.png"
                if not image.is_file():
                    raise InputError(image, f"scan {scan.stem} has no image while image_2/ exists",
                                     "restore it, or move image_2/ away to import the scans alone")
                size = kitti.image_size(image)
                cam = kitti.read_odometry_calib(calib_path, image_size=size)
                b.add_image(image, b.camera("image_2", cam.camera, cam.pose), t)
            if not trajectory_kind:
                b.add_strip(scan.stem, cloud)
                continue
            if group_stem is None:
                group_stem = scan.stem
            group.append(cloud)
            if len(group) == scans_per_strip:
                b.add_strip(group_stem, PointCloud.concatenate(group))
                group, group_stem = [], None
        if group:
            b.add_strip(group_stem, PointCloud.concatenate(group))
        if unknown:
            b.notes.append(f"{unknown} points have a semantic id outside the SemanticKITTI table: gt_label 255")
        if times is not None and not trajectory_kind:
            b.notes.append("times.txt is not used for single frames (frame k is at k * 1000 s)")
        if not has_images:
            b.notes.append("no image_2/: no cameras or images; lt-transfer has nothing to vote with")
        return b.commit("trajectory" if trajectory_kind else "frames",
                        {"source": "kitti-odometry", "dir": str(seq.resolve()), "scans": len(scans),
                         "semantickitti_labels": has_labels, "poses": bool(trajectory_kind)},
                        ground_truth="field:gt_label" if has_labels else None,
                        trajectory="trajectory.csv" if trajectory_kind else None,
                        max_gap=max_gap)
