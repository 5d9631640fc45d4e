"""How the van moves, where the street lies in the world, and each campaign's georeferencing error.

The van's true motion is an analytic function of time (:class:`Drive`): speed and lateral
position vary smoothly, heading follows the path, roll and pitch sway a little. It can be
evaluated exactly at every laser pulse's own time. The written GNSS/IMU trajectory samples it at
``rate`` Hz; the cameras' poses are taken from that sampled trajectory exactly as the toolkit
will read it back (:meth:`toolkit.geometry.Trajectory.pose_at`), so an exact label transfer is
possible when all noise is off.

Frames: street frame (see :mod:`.scene`) -> world by :class:`StreetFrame` (a heading rotation
about z plus a UTM-like origin). Campaign k's data are written in its own, slightly wrong world
frame: ``p_written = inv(G_k) p_true``; truth.json stores ``G_k`` (4x4) which maps campaign k's
coordinates back to the true frame.

>>> d = Drive(speed=10.0, start_x=0.0, end_x=50.0)
>>> float(d.position(np.array([0.0]))[0, 0]), d.duration > 4.0
(0.0, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Pose, Trajectory, rotation_from_rpy

BODY_HEIGHT = 0.9      # m, IMU (body origin) above the road


@dataclass(frozen=True)
class StreetFrame:
    """street frame -> world: world = origin + Rz(heading) @ street."""

    origin: tuple = (550_000.0, 5_800_000.0, 50.0)
    heading_deg: float = 23.0

    @property
    def pose(self) -> Pose:
        h = np.radians(self.heading_deg)
        return Pose(rotation_from_rpy(0.0, 0.0, h), np.asarray(self.origin, dtype=np.float64))

    def to_world(self, p: np.ndarray) -> np.ndarray:
        return self.pose.apply(p)

    def to_street(self, p: np.ndarray) -> np.ndarray:
        return self.pose.inverse().apply(p)


@dataclass(frozen=True)
class Drive:
    """The van's path along the street: x(t) with a varying speed, y(t) wandering in its lane."""

    speed: float = 10.0            # m/s mean
    speed_variation: float = 0.15  # relative amplitude
    start_x: float = 0.0
    end_x: float = 200.0
    lane_y: float = -1.75
    wander: float = 0.25           # m lateral amplitude
    sway_deg: float = 0.4          # roll/pitch amplitude
    phase: float = 0.0             # campaign-specific phase of the variations

    # speed v(t) = v0 (1 + a sin(w t + phase)); x(t) its integral.
    @property
    def _w(self) -> float:
        return 2 * np.pi / 17.0

    def along(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        a, w, p = self.speed_variation, self._w, self.phase
        return self.start_x + self.speed * (t + a / w * (np.cos(p) - np.cos(w * t + p)))

    def _along_rate(self, t):
        return self.speed * (1.0 + self.speed_variation * np.sin(self._w * t + self.phase))

    @property
    def duration(self) -> float:
        """Seconds from start_x to end_x."""
        t = np.linspace(0.0, 3.0 * (self.end_x - self.start_x) / self.speed + 10.0, 200_001)
        return float(np.interp(self.end_x, self.along(t), t))

    def time_at(self, x: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`along`: when the van passes street position x (clipped to the drive)."""
        t = np.linspace(0.0, self.duration, 100_001)
        return np.interp(np.asarray(x, dtype=np.float64), self.along(t), t)

    def position(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        y = self.lane_y + self.wander * np.sin(2 * np.pi * t / 9.0 + 1.3 * self.phase)
        z = BODY_HEIGHT + 0.01 * np.sin(2 * np.pi * t / 1.3 + self.phase)
        return np.stack([self.along(t), y, z], axis=-1)

    def rpy(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        dy = self.wander * 2 * np.pi / 9.0 * np.cos(2 * np.pi * t / 9.0 + 1.3 * self.phase)
        yaw = np.arctan2(dy, self._along_rate(t))
        s = np.radians(self.sway_deg)
        roll = s * np.sin(2 * np.pi * t / 2.3 + 0.7 * self.phase)
        pitch = 0.5 * s * np.sin(2 * np.pi * t / 3.1 + 0.3 * self.phase)
        return np.stack([roll, pitch, yaw], axis=-1)

    def body_pose(self, t: np.ndarray) -> Pose:
        """Exact body -> street poses at times t (batched)."""
        rpy = self.rpy(t)
        return Pose(rpy_matrix(rpy[..., 0], rpy[..., 1], rpy[..., 2]), self.position(t))


def rpy_matrix(roll, pitch, yaw) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) in closed form (the convention of toolkit.geometry.rotation_from_rpy).

    >>> a = np.array([0.1, -0.2]), np.array([0.05, 0.3]), np.array([1.0, -2.0])
    >>> bool(np.allclose(rpy_matrix(*a), rotation_from_rpy(*a)))
    True
    """
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def sampled_trajectory(drive: Drive, frame: StreetFrame, t_start: float, rate: float,
                       pad: float = 1.0) -> Trajectory:
    """The true body -> world trajectory sampled at ``rate`` Hz (campaign time + t_start = GPS time)."""
    n = int(np.ceil((drive.duration + 2 * pad) * rate)) + 1
    t = -pad + np.arange(n) / rate
    body = frame.pose @ drive.body_pose(t)
    return Trajectory(t + t_start, body.t, body.R, source="simulated trajectory")


def georef_error(rng: np.random.Generator, sigma: float, centre: np.ndarray) -> np.ndarray:
    """A small rigid error G (4x4, world): translation ~ sigma per axis (half in z), yaw ~ sigma / 200 m.

    The rotation is about ``centre`` (the scene centre in world coordinates), so points near the
    street move by about sigma; the matrix's translation column still holds c - R c + t, which
    is large (a rotation of 1e-4 rad about a UTM origin's axis moves the centre by hundreds of
    metres) — apply G as a whole, in float64.
    """
    if sigma <= 0:
        return np.eye(4)
    t = rng.normal(0.0, sigma, 3) * [1.0, 1.0, 0.5]
    yaw = rng.normal(0.0, sigma / 200.0)
    tilt = rng.normal(0.0, sigma / 2000.0, 2)
    R = rotation_from_rpy(tilt[0], tilt[1], yaw)
    c = np.asarray(centre, dtype=np.float64)
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = c - R @ c + t
    return G


def trajectory_noise(rng: np.random.Generator, times: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Smooth position (m) and attitude (rad) errors of a GNSS/IMU solution: sums of slow sinusoids."""
    if sigma <= 0:
        return np.zeros((len(times), 3)), np.zeros((len(times), 3))
    t = times - times[0]
    pos = np.zeros((len(t), 3))
    ang = np.zeros((len(t), 3))
    for _ in range(4):
        period = rng.uniform(5.0, 60.0, 6)
        phase = rng.uniform(0, 2 * np.pi, 6)
        amp = rng.normal(0.0, 0.5, 6)
        pos += sigma * amp[:3] * np.sin(2 * np.pi * t[:, None] / period[:3] + phase[:3])
        ang += np.radians(sigma * 0.2) * amp[3:] * np.sin(2 * np.pi * t[:, None] / period[3:] + phase[3:])
    return pos, ang
