"""Two full-circle profile scanners with inclined scan planes (Riegl VMX-250 style), and a
rotating multi-beam scanner (:class:`Velodyne`, HDL-64E style) for comparisons with such data.

Each scanner spins its beam in a vertical plane that contains the body's z axis and a horizontal
direction at ``plane_yaw`` (about +-45 deg from the driving direction), so on the ground the two
scanners' profiles cross like an X. Pulse i of a scanner fires at ``t0 + i / pulse_rate`` with
scan angle ``2 pi line_rate (t - t0)``; every pulse is cast at its own time with the van at its
exact pose then (:meth:`Drive.body_pose`), against the world as it is at that time.

>>> s = Scanner("left", (-0.9, 0.45, 1.4), 45.0, line_rate=10.0, pulse_rate=1000.0)
>>> d = s.directions_body(np.array([0.0, 0.025]))        # straight up, then a quarter turn
>>> np.round(d, 3).tolist()
[[0.0, 0.0, 1.0], [0.707, 0.707, 0.0]]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .motion import Drive
from .raycast import World


@dataclass(frozen=True)
class Scanner:
    """One profile scanner: lever arm in the body frame, scan-plane yaw, rates and range limits."""

    name: str
    lever_arm: tuple
    plane_yaw_deg: float
    line_rate: float = 100.0          # profiles per second
    pulse_rate: float = 300_000.0     # pulses per second
    max_range: float = 120.0
    min_range: float = 1.5
    phase: float = 0.0                # scan angle at t0 [rad]
    crown_depth: float = 0.4          # mean depth [m] at which a return comes from inside a crown

    def directions_body(self, t: np.ndarray) -> np.ndarray:
        """Beam directions (body frame) at campaign time ``t`` (the scan angle runs continuously)."""
        theta = 2 * np.pi * self.line_rate * np.asarray(t, dtype=np.float64) + self.phase
        yaw = np.radians(self.plane_yaw_deg)
        h = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        return np.cos(theta)[:, None] * np.array([0.0, 0.0, 1.0]) + np.sin(theta)[:, None] * h

    def pulse_directions(self, i: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Beam directions (body frame) of pulses ``i`` fired at times ``t`` (:func:`scan`'s hook)."""
        return self.directions_body(t)

    @property
    def edge_stride(self) -> int:
        """Pulses between one pulse and its neighbour along the scan line (the profile's next)."""
        return 1


# The HDL-64E's 64 beams: an upper block of 32 from +2 deg down in 1/3 deg steps, a lower block of
# 32 from -8.83 deg down in 1/2 deg steps (to -24.33 deg; the data sheet's field of view is +2 to -24.9).
HDL64_BEAMS = tuple(float(a) for a in np.concatenate([2.0 - np.arange(32) / 3.0, -8.83 - 0.5 * np.arange(32)]))


@dataclass(frozen=True)
class Velodyne:
    """A rotating multi-beam scanner (HDL-64E style): ``len(beams)`` lasers at fixed elevations
    (degrees, body frame) spin about the body's z axis ``rotation_rate`` times a second; every
    azimuth step fires all beams (pulse i: beam ``i % n``, azimuth step ``i // n``).

    The KITTI car's HDL-64E: 10 Hz, about 2,000 azimuth steps per turn (0.18 deg), 1.73 m above
    the road. A drop-in for :class:`Scanner` in :func:`scan`.

    >>> v = Velodyne("v", (0.0, 0.0, 1.73), beams=(0.0, -45.0), rotation_rate=10.0, pulse_rate=800.0)
    >>> np.round(v.pulse_directions(np.arange(4), np.arange(4) / 80.0), 3).tolist()   # 2 beams, 40 steps a turn
    [[1.0, 0.0, 0.0], [0.707, 0.0, -0.707], [0.988, 0.156, 0.0], [0.698, 0.111, -0.707]]
    """

    name: str
    lever_arm: tuple = (0.0, 0.0, 1.73)
    beams: tuple = HDL64_BEAMS
    rotation_rate: float = 10.0       # turns per second
    pulse_rate: float = 1_280_000.0   # pulses per second (all beams): 64 x 2,000 steps x 10 Hz
    max_range: float = 120.0
    min_range: float = 2.5
    phase: float = 0.0                # azimuth at t0 [rad]
    crown_depth: float = 0.4

    @property
    def edge_stride(self) -> int:
        return len(self.beams)          # the same beam at the next azimuth step

    @property
    def steps_per_turn(self) -> float:
        return self.pulse_rate / (len(self.beams) * self.rotation_rate)

    def pulse_directions(self, i: np.ndarray, t: np.ndarray) -> np.ndarray:
        n = len(self.beams)
        i = np.asarray(i, dtype=np.int64)
        el = np.radians(np.asarray(self.beams, dtype=np.float64))[i % n]
        az = 2 * np.pi * (i // n) / self.steps_per_turn + self.phase
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def scan(world: World, drive: Drive, scanner: Scanner, t_begin: float, t_end: float,
         porosity: float, range_noise: float, rng: np.random.Generator, chunk: int = 250_000,
         edge_mix: float = 0.0):
    """Simulate every pulse of ``scanner`` in campaign time [t_begin, t_end).

    Yields per chunk a dict of street-frame points and attributes (only pulses that hit within
    range): ``xyz`` (n, 3), ``time`` (campaign time), ``label``, ``instance``, ``intensity``,
    ``passed_crown``, ``origin`` (the scanner centre at the pulse's time).

    ``edge_mix``: the share of pulses at a depth edge (the next pulse of the profile — for a
    :class:`Velodyne` the same beam's next azimuth step — lands more
    than 0.3 m nearer or farther) whose footprint straddles it and returns a range between the
    two ("mixed points"; the point keeps the label of its own hit). 0 (the presets): none.
    """
    n_total = int(np.floor((t_end - t_begin) * scanner.pulse_rate))
    lever = np.asarray(scanner.lever_arm, dtype=np.float64)
    for start in range(0, n_total, chunk):
        i = np.arange(start, min(start + chunk, n_total), dtype=np.float64)
        dt = i / scanner.pulse_rate
        t = t_begin + dt
        body = drive.body_pose(t)
        R = body.R
        # Per-pulse rotations applied elementwise (faster than a batched einsum).
        origin = body.t + R[:, :, 0] * lever[0] + R[:, :, 1] * lever[1] + R[:, :, 2] * lever[2]
        db = scanner.pulse_directions(i.astype(np.int64), t)
        dirs = R[:, :, 0] * db[:, 0:1] + R[:, :, 1] * db[:, 1:2] + R[:, :, 2] * db[:, 2:3]
        hits = world.cast(origin, dirs, t, porosity=porosity, rng=rng, max_range=scanner.max_range)
        if scanner.crown_depth > 0 and hits.crown.any():
            # Foliage: a pulse stopped by a crown returns from inside it, not from its hull.
            c = np.flatnonzero(hits.crown & np.isfinite(hits.t))
            start = origin[c] + dirs[c] * (hits.t[c] + 1e-3)[:, None]
            inner = world.cast(start, dirs[c], t[c]).t
            depth = np.minimum(rng.exponential(scanner.crown_depth, len(c)), 0.9 * np.where(np.isfinite(inner), inner, 1.0))
            hits.t[c] += depth
        k = scanner.edge_stride
        if edge_mix > 0 and len(hits.t) > k:
            a, b_ = hits.t[:-k], hits.t[k:]
            with np.errstate(invalid="ignore"):        # misses have an infinite range
                edge = np.flatnonzero(hits.hit[:-k] & hits.hit[k:] & (np.abs(b_ - a) > 0.3))
            mix = edge[rng.random(len(edge)) < edge_mix]
            hits.t[mix] += rng.random(len(mix)) * (hits.t[mix + k] - hits.t[mix])
        ok = hits.hit & (hits.t >= scanner.min_range) & (hits.t <= scanner.max_range)
        rng_t = hits.t[ok]
        if range_noise > 0:
            rng_t = rng_t + rng.normal(0.0, range_noise, len(rng_t))
        xyz = origin[ok] + dirs[ok] * rng_t[:, None]
        cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[ok].astype(np.float64), dirs[ok]))
        falloff = 1.0 / (1.0 + (hits.t[ok] / 60.0) ** 2)
        raw = hits.reflectance[ok] * (0.25 + 0.75 * cos_inc) * falloff
        raw = raw * rng.uniform(0.9, 1.1, len(raw))
        intensity = np.clip(raw * 60_000.0, 0, 65_535).astype(np.uint16)
        yield {"xyz": xyz, "time": t[ok], "label": hits.label[ok], "instance": hits.instance[ok],
               "intensity": intensity, "passed_crown": hits.passed_crown[ok], "origin": origin[ok]}
