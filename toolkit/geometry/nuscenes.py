"""A nuScenes keyframe in the toolkit's camera model: :func:`read_calib` turns each camera of
``calib.json`` (parsed by ``toolkit.io.nuscenes``) into a :class:`~toolkit.geometry.Camera` and its
:class:`~toolkit.geometry.Pose` camera -> lidar. The file readers of ``toolkit.io.nuscenes`` (sweep,
boxes) are re-exported, so one module serves a keyframe.

``lidar2cam`` maps LiDAR -> camera and already contains the ego motion between the LiDAR and
camera time stamps, so one pose per camera suffices: ``camera.project(lidar_points, pose)`` equals
``K · (lidar2cam · [x y z 1])[:3] / depth``. As for KITTI, the pose keeps the calibrated rotation
exactly (``pose.R.T`` is ``lidar2cam[:3, :3]``) rather than re-orthonormalising it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, PointFileError  # re-exported with the readers
from ..io.nuscenes import (CAMERA_NAMES, NuscenesBox, NuscenesMatrices, points_in_boxes, read_boxes,
                           read_calib_matrices, read_sweep, sweep_path)
from .camera import Camera
from .pose import Pose

__all__ = ["CAMERA_NAMES", "InputError", "PointFileError", "NuscenesBox", "NuscenesCamera",
           "NuscenesMatrices", "camera_model", "points_in_boxes", "read_boxes", "read_calib",
           "read_calib_matrices", "read_sweep", "sweep_path"]


@dataclass(frozen=True)
class NuscenesCamera:
    """One camera of the rig: the toolkit camera, its pose camera -> lidar, its image file."""

    camera: Camera
    pose: Pose
    image: Path | None
    timestamp: float | None


def camera_model(m: NuscenesMatrices) -> NuscenesCamera:
    """One camera's matrices as a ``Camera`` and its ``Pose`` camera -> lidar."""
    K = m.K
    camera = Camera(m.name, int(m.image_size[0]), int(m.image_size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    A, b = m.lidar2cam[:3, :3], m.lidar2cam[:3, 3]
    pose = Pose(A.T.copy(), -np.linalg.solve(A, b))
    return NuscenesCamera(camera, pose, m.image, m.timestamp)


def read_calib(path, image_size: tuple[int, int] | None = None) -> dict[str, NuscenesCamera]:
    """Read ``calib.json`` -> {camera name: :class:`NuscenesCamera`}, poses in the LiDAR frame.

    ``image_size`` (width, height) defaults to each camera's image file (read from its header); a
    camera without either is an :class:`~toolkit.errors.InputError`, never a guessed size.
    """
    return {name: camera_model(m) for name, m in read_calib_matrices(path, image_size).items()}
