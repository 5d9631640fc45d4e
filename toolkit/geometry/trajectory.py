"""The GNSS/IMU trajectory: time-stamped body -> world poses with interpolation.

Positions are interpolated linearly, orientations by spherical-linear interpolation (SLERP)
between the two neighbouring samples. Asking for a time outside the covered interval, or inside
a gap between samples longer than ``max_gap`` seconds, raises :class:`TrajectoryError` — a label
transferred with an extrapolated pose would be silently wrong.

File formats
------------
CSV (header required): ``t,x,y,z,roll,pitch,yaw`` — time [s], body origin in world coordinates
[m], and the body -> world rotation as roll/pitch/yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll);
body x forward, y left, z up). Columns ``roll_deg,pitch_deg,yaw_deg`` give degrees instead.

TUM (whitespace separated, ``#`` comments): ``t tx ty tz qx qy qz qw`` with the quaternion of the
body -> world rotation.
"""

from __future__ import annotations

import warnings

import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError, TrajectoryError
from .pose import Pose, rotation_from_rpy, rpy_from_rotation


class Trajectory:
    """Body -> world poses sampled at increasing times.

    Parameters
    ----------
    times : (n,) float64, strictly increasing
    positions : (n, 3) float64 world coordinates of the body origin
    rotations : (n, 3, 3) body -> world rotation matrices, or a scipy ``Rotation`` of length n
    max_gap : float
        Longest interval between samples [s] across which interpolation is allowed.
    source : str
        Where the trajectory came from, used in error messages.
    """

    def __init__(self, times, positions, rotations, max_gap: float = 1.0, source: str = "trajectory"):
        self.source = str(source)
        times = np.asarray(times, dtype=np.float64)
        positions = np.asarray(positions, dtype=np.float64)
        rot = rotations if isinstance(rotations, Rotation) else Rotation.from_matrix(np.asarray(rotations))
        if times.ndim != 1 or len(times) < 2:
            raise InputError(self.source, f"a trajectory needs at least 2 samples, got {times.size}",
                             "check the file is complete")
        if positions.shape != (len(times), 3) or len(rot) != len(times):
            raise InputError(self.source, "times, positions and rotations differ in length", "")
        if not (np.isfinite(times).all() and np.isfinite(positions).all()):
            raise InputError(self.source, "non-finite time or position values", "remove those rows")
        dt = np.diff(times)
        if (dt <= 0).any():
            i = int(np.flatnonzero(dt <= 0)[0])
            raise InputError(self.source, f"times are not strictly increasing (row {i + 1}: "
                             f"{float(times[i + 1])!r} after {float(times[i])!r})", "sort the trajectory and drop duplicate times")
        self.times = times
        self.positions = positions
        self.rotations = rot
        self.max_gap = float(max_gap)

    def __len__(self) -> int:
        return len(self.times)

    def __repr__(self) -> str:
        return f"Trajectory({len(self)} samples, t={self.start:.3f}..{self.end:.3f} s, source={self.source!r})"

    @property
    def start(self) -> float:
        return float(self.times[0])

    @property
    def end(self) -> float:
        return float(self.times[-1])

    def covers(self, t) -> np.ndarray:
        """Boolean mask: which times can be interpolated (inside coverage, not in a long gap)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        ok = np.isfinite(t) & (t >= self.times[0]) & (t <= self.times[-1])
        idx = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        gap = self.times[idx + 1] - self.times[idx]
        return ok & (gap <= self.max_gap)

    def check_covers(self, t, what: str = "time") -> None:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        ok = self.covers(t)
        if not ok.all():
            bad = t[~ok]
            first = float(bad[0])
            if not np.isfinite(first):
                reason = f"{what} is not a finite number"
            elif first < self.start or first > self.end:
                reason = (f"{what} {first:.6f} s is outside the trajectory's coverage "
                          f"{self.start:.6f}..{self.end:.6f} s")
            else:
                reason = f"{what} {first:.6f} s falls in a gap longer than {self.max_gap} s"
            more = f" ({bad.size} such times)" if bad.size > 1 else ""
            raise TrajectoryError(self.source, reason + more,
                                  "use the trajectory of this campaign, or drop the data outside it")

    def pose_at(self, t) -> Pose:
        """Interpolated body -> world pose(s) at time(s) ``t`` (batched over ``t``)."""
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        self.check_covers(t_arr)
        i = np.clip(np.searchsorted(self.times, t_arr, side="right") - 1, 0, len(self.times) - 2)
        t0, t1 = self.times[i], self.times[i + 1]
        w = ((t_arr - t0) / (t1 - t0))[:, None]
        pos = self.positions[i] * (1.0 - w) + self.positions[i + 1] * w
        # SLERP per segment: q(w) = q0 * exp(w * log(q0^-1 q1)).
        r0 = self.rotations[i]
        delta = (r0.inv() * self.rotations[i + 1]).as_rotvec()
        rot = (r0 * Rotation.from_rotvec(delta * w)).as_matrix()
        if np.ndim(t) == 0:
            return Pose(rot[0], pos[0])
        return Pose(rot, pos)

    # -- I/O ------------------------------------------------------------------------------------
    @classmethod
    def read(cls, path, fmt: str | None = None, max_gap: float = 1.0) -> "Trajectory":
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "trajectory file not found", "check the path in the manifest")
        fmt = fmt or ("tum" if path.suffix.lower() in (".tum", ".txt") else "csv")
        if fmt == "csv":
            return cls._read_csv(path, max_gap)
        if fmt == "tum":
            return cls._read_tum(path, max_gap)
        raise InputError(path, f"unknown trajectory format {fmt!r}", "use 'csv' or 'tum'")

    @classmethod
    def _read_csv(cls, path: Path, max_gap: float) -> "Trajectory":
        with open(path, "r", encoding="utf-8") as fh:
            header = [h.strip() for h in fh.readline().strip().split(",")]
        deg = all(h in header for h in ("roll_deg", "pitch_deg", "yaw_deg"))
        angles = ["roll_deg", "pitch_deg", "yaw_deg"] if deg else ["roll", "pitch", "yaw"]
        needed = ["t", "x", "y", "z"] + angles
        missing = [h for h in needed if h not in header]
        if missing:
            raise InputError(path, f"CSV header lacks columns {missing} (has {header})",
                             "write a header line t,x,y,z,roll,pitch,yaw (radians) or *_deg columns")
        try:
            with warnings.catch_warnings():      # "input contained no data": reported below, in one line
                warnings.simplefilter("ignore", UserWarning)
                table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
        except ValueError as exc:
            raise InputError(path, f"cannot parse CSV trajectory ({exc})", "every row needs numbers only") from None
        if table.size == 0:
            raise InputError(path, "the trajectory has no samples (only a header)", "write one row per pose sample")
        if table.shape[1] != len(header):
            raise InputError(path, f"rows have {table.shape[1]} columns, header has {len(header)}",
                             "give every row one value per header column")
        col = {h: table[:, header.index(h)] for h in needed}
        rpy = np.stack([col[a] for a in angles], axis=1)
        if deg:
            rpy = np.radians(rpy)
        if not np.isfinite(rpy).all():
            raise InputError(path, "non-finite roll/pitch/yaw values", "remove those rows")
        R = rotation_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        return cls(col["t"], np.stack([col["x"], col["y"], col["z"]], axis=1), R, max_gap, str(path))

    @classmethod
    def _read_tum(cls, path: Path, max_gap: float) -> "Trajectory":
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                table = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
            if table.size == 0:
                raise ValueError("no samples")
        except ValueError as exc:
            raise InputError(path, f"cannot parse TUM trajectory ({exc})", "rows are 't tx ty tz qx qy qz qw'") from None
        if table.shape[1] != 8:
            raise InputError(path, f"TUM rows need 8 values, found {table.shape[1]}", "rows are 't tx ty tz qx qy qz qw'")
        q = table[:, 4:8]
        norms = np.linalg.norm(q, axis=1)
        if not np.all(np.isfinite(norms)) or (norms < 1e-9).any():
            raise InputError(path, "zero or non-finite quaternion", "fix those rows")
        return cls(table[:, 0], table[:, 1:4], Rotation.from_quat(q / norms[:, None]), max_gap, str(path))

    def write_csv(self, path, degrees: bool = False) -> None:
        """Write the documented CSV format (atomically)."""
        from ..io.atomic import atomic_path

        rpy = rpy_from_rotation(self.rotations.as_matrix())
        names = "roll_deg,pitch_deg,yaw_deg" if degrees else "roll,pitch,yaw"
        if degrees:
            rpy = np.degrees(rpy)
        table = np.column_stack([self.times, self.positions, rpy])
        with atomic_path(path) as tmp:
            np.savetxt(tmp, table, delimiter=",", header=f"t,x,y,z,{names}", comments="", fmt="%.9f")

    def write_tum(self, path) -> None:
        from ..io.atomic import atomic_path

        table = np.column_stack([self.times, self.positions, self.rotations.as_quat()])
        with atomic_path(path) as tmp:
            np.savetxt(tmp, table, header="t tx ty tz qx qy qz qw", fmt="%.9f")
