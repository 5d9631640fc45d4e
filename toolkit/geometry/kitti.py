"""KITTI frames in the toolkit's camera model: :func:`read_calib` / :func:`read_odometry_calib` turn
the matrices ``toolkit.io.kitti`` parses into a :class:`~toolkit.geometry.Camera` for ``image_2``
and its :class:`~toolkit.geometry.Pose` camera -> Velodyne. The file readers of ``toolkit.io.kitti``
(scans, labels, frames) are re-exported, so one module serves a KITTI frame.

The camera has ``K = P2[:, :3]`` (no distortion: KITTI images are rectified). P2's fourth column
is ``K · b`` with ``b`` the baseline offset of camera 2 from the rect frame; it is folded into the
pose (``b = K⁻¹ · P2[:, 3]``), so depth is measured along camera 2's own axis and
``camera.project(velodyne_points, pose)`` reproduces ``P2 · R0_rect · Tr_velo_to_cam · X``.

The calibrated rotation ``R0_rect · Tr_velo_to_cam[:, :3]`` is orthonormal only to about 1e-6.
The pose keeps it exactly (``pose.R`` is its transpose, so ``pose.R.T`` *is* the calibrated
matrix, and ``pose.t`` the exact camera centre): projections then match KITTI's formula to
float precision instead of drifting by ~1e-3 px at 80 m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, PointFileError  # re-exported with the readers
from ..io.kitti import (KittiFrame, KittiMatrices, KittiObject, frames, image_size, parse_label_line,
                        points_in_box, read_calib_matrices, read_labels, read_odometry_matrices, read_velodyne)
from .camera import Camera
from .pose import Pose

__all__ = ["InputError", "PointFileError", "KittiCalib", "KittiFrame", "KittiMatrices", "KittiObject",
           "camera_model", "frames", "image_size", "parse_label_line", "points_in_box", "read_calib",
           "read_calib_matrices", "read_labels", "read_odometry_calib", "read_odometry_matrices",
           "read_velodyne"]


@dataclass(frozen=True)
class KittiCalib(KittiMatrices):
    """One frame's calibration: the raw matrices and the toolkit camera model for ``image_2``.

    ``pose`` maps camera-2 coordinates to Velodyne coordinates (camera -> "world" = Velodyne).
    """

    camera: Camera
    pose: Pose


def camera_model(m: KittiMatrices) -> KittiCalib:
    """The matrices with their ``Camera`` (``image_2``) and ``Pose`` camera 2 -> Velodyne."""
    K, P2, R0, Tr = m.P2[:, :3], m.P2, m.R0_rect, m.Tr_velo_to_cam
    camera = Camera("image_2", int(m.image_size[0]), int(m.image_size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    # Velodyne -> camera 2:  X_cam2 = A · X + c, with A = R0 · Tr_rot and c = R0 · Tr_t + K⁻¹ · P2[:, 3].
    A = R0 @ Tr[:, :3]
    c = R0 @ Tr[:, 3] + np.linalg.solve(K, P2[:, 3])
    pose = Pose(A.T.copy(), -np.linalg.solve(A, c))
    return KittiCalib(m.P2, m.R0_rect, m.Tr_velo_to_cam, m.image_size, camera, pose)


def read_calib(path, image_size: tuple[int, int] | None = None) -> KittiCalib:
    """Read ``calib/NNNNNN.txt`` into the camera model; ``image_size`` (width, height) defaults to the
    frame's ``image_2`` PNG (read from its header). Without either the size is unknown: an
    :class:`~toolkit.errors.InputError`, never a guess (KITTI frames are 1224..1242 px wide)."""
    return camera_model(read_calib_matrices(path, image_size))


def read_odometry_calib(path, image_size: tuple[int, int] | None = None) -> KittiCalib:
    """Read a KITTI odometry ``calib.txt`` (``R0_rect`` = identity) into the camera model;
    ``image_size`` is required (no per-frame image lies beside an odometry calibration)."""
    return camera_model(read_odometry_matrices(path, image_size))
