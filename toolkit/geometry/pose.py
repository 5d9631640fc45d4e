"""Rigid transforms as (rotation matrix, translation) pairs, batched over leading axes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_from_rpy(roll, pitch, yaw) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) @ Ry(pitch) @ Rx(roll), angles in radians.

    This is the aerospace / ISO 8855 convention for body -> world: roll about the body's x
    (forward) axis, then pitch about y (left), then yaw (heading) about z (up).
    """
    angles = np.stack(np.broadcast_arrays(yaw, pitch, roll), axis=-1)
    return Rotation.from_euler("ZYX", angles.reshape(-1, 3)).as_matrix().reshape(angles.shape[:-1] + (3, 3))


def rpy_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_rpy`: (..., 3) roll, pitch, yaw in radians."""
    R = np.asarray(R)
    ypr = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZYX")
    return ypr[:, ::-1].reshape(R.shape[:-2] + (3,))


@dataclass(frozen=True)
class Pose:
    """``p_parent = R @ p_child + t``. ``R`` (..., 3, 3), ``t`` (..., 3)."""

    R: np.ndarray
    t: np.ndarray

    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Pose":
        T = np.asarray(T, dtype=np.float64)
        return cls(T[..., :3, :3].copy(), T[..., :3, 3].copy())

    def matrix(self) -> np.ndarray:
        T = np.zeros(self.R.shape[:-2] + (4, 4))
        T[..., :3, :3] = self.R
        T[..., :3, 3] = self.t
        T[..., 3, 3] = 1.0
        return T

    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition: (self @ other) maps other's child frame into self's parent frame."""
        R = self.R @ other.R
        t = np.einsum("...ij,...j->...i", self.R, other.t) + self.t
        return Pose(R, t)

    def inverse(self) -> "Pose":
        Rt = np.swapaxes(self.R, -1, -2)
        return Pose(Rt, -np.einsum("...ij,...j->...i", Rt, self.t))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform (n, 3) points; a batched pose (n, 3, 3) applies one pose per point."""
        points = np.asarray(points, dtype=np.float64)
        if self.R.ndim == 2:
            return points @ self.R.T + self.t
        return np.einsum("nij,nj->ni", self.R, points) + self.t

    def __getitem__(self, idx) -> "Pose":
        return Pose(self.R[idx], self.t[idx])

    @property
    def centre(self) -> np.ndarray:
        """Origin of the child frame in parent coordinates (the camera centre for a camera pose)."""
        return self.t


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` (SVD): calibrations are orthonormal only to ~1e-6, manifests check 1e-6."""
    u, _, vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def orthonormal_pose(pose: Pose) -> Pose:
    """``pose`` with its rotation made exactly orthonormal (what a frame dataset's manifest stores)."""
    return Pose(nearest_rotation(pose.R), np.asarray(pose.t, dtype=float))
