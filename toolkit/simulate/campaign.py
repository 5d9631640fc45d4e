"""Simulate campaigns and write them as a dataset directory, exactly like a real one.

Layout written under ``DIR``::

    dataset.toml                         the manifest (toolkit.dataset), cameras with NOMINAL calibration
    truth.json                           seed, config, noise, per-campaign georeferencing G_k (4x4),
                                         calibration errors, instance table (not part of the manifest)
    campaign_00/trajectory.csv           GNSS/IMU trajectory (with trajectory noise, in campaign 0's frame)
    campaign_00/truth_trajectory.csv     the same without trajectory noise (truth, for tests)
    campaign_00/images.csv               image,camera,time  (listed exposure times)
    campaign_00/images/rear_left_00000.png   photos (RGB; .jpg where photo_format says so)
    campaign_00/labels/rear_left_00000.png   simulated segmenter output (8-bit trainIds, 255 void)
    campaign_00/truth_labels/...png      the exact labels (every label-noise source off)
    campaign_00/strips/strip_000.laz     one scanner over ``strip_seconds``: gps_time, intensity,
                                         strip_id, campaign_id, gt_label, gt_instance

Every unit of work is a pure function of (config, seed, campaign[, strip or image]) that rebuilds
what it needs from the seed — :func:`simulate_strip` and :func:`simulate_images` can be mapped over
workers. Same seed and config -> byte-identical files.
"""

from __future__ import annotations

import datetime as _dt
import json
import re
import shutil
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..dataset import camera_table, write_image_list, write_manifest
from ..errors import InputError
from ..geometry import Camera, Pose, Trajectory
from ..io.atomic import write_text_atomic
from ..io.images import write_label_image, write_rgb
from ..io.las import LasWriter
from ..io.lock import LOCK_NAME
from ..labels import CITYSCAPES
from ..progress import log, progress
from ..records import PointCloud
from .scene import (CampaignObjects, LANE, Mesh, StreetLayout, build_static_scene, campaign_objects,
                    static_instance_table)
from .cameras import boresight_error, render, rig, world_dirs
from .lidar import Scanner, scan
from .motion import Drive, georef_error, sampled_trajectory, trajectory_noise
from .noise import segmenter
from .presets import SimConfig
from .raycast import World

LAS_SCALE = 0.001
GPS_EPOCH = _dt.date(1980, 1, 6)


def campaign_name(k: int) -> str:
    return f"campaign_{k:02d}"


def _seq(seed: int, *keys: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed)] + [int(k) for k in keys])


# -- the deterministic set-up of one campaign --------------------------------------------------

@dataclass
class CameraTruth:
    nominal: Camera          # what the manifest lists
    true: Camera             # true mounting and clock offset (time_offset = true - listed)
    error: np.ndarray        # boresight error rotation (camera frame): R_true = R_nominal @ error


@dataclass
class Exposure:
    index: int
    camera: str
    stem: str
    time: float              # true exposure, campaign time [s]
    listed_gps: float        # what images.csv says
    pose_street: Pose        # true camera -> street pose


@dataclass
class CampaignSetup:
    cfg: SimConfig
    seed: int
    index: int
    name: str
    drive: Drive
    t_start: float           # GPS time of campaign time 0
    G: np.ndarray            # 4x4: maps this campaign's coordinates to the true frame
    static: Mesh
    objects: CampaignObjects
    trajectory_clean: Trajectory   # body -> campaign frame, no trajectory noise
    trajectory_written: Trajectory
    cameras: dict
    exposures: list
    scanners: tuple

    _world: World | None = None

    @property
    def world(self) -> World:
        """The ray-casting world (built on first use, so a parent process never touches Open3D)."""
        if self._world is None:
            self._world = World(Mesh.concatenate([self.static, self.objects.parked]), self.objects.moving)
        return self._world

    @property
    def duration(self) -> float:
        return self.drive.duration

    def strip_spans(self) -> list[tuple[int, int, float, float]]:
        """(strip index, scanner index, t_begin, t_end) in campaign time."""
        n = max(1, int(np.ceil(self.duration / self.cfg.strip_seconds - 1e-9)))
        out = []
        for j in range(n):
            t0, t1 = j * self.cfg.strip_seconds, min((j + 1) * self.cfg.strip_seconds, self.duration)
            for s in range(len(self.scanners)):
                out.append((j * len(self.scanners) + s, s, t0, t1))
        return out

    def to_campaign_frame(self, street_xyz: np.ndarray) -> np.ndarray:
        """Street frame -> this campaign's (slightly wrong) world frame: inv(G) (frame(p))."""
        M = np.linalg.inv(self.G) @ self.cfg.frame.pose.matrix()
        return affine(street_xyz, M)

    def to_street(self, campaign_xyz: np.ndarray) -> np.ndarray:
        M = self.cfg.frame.pose.inverse().matrix() @ self.G
        return affine(campaign_xyz, M)


def affine(p: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(n, 3) points through a 4x4 transform, elementwise (no BLAS threads; float64 exact enough)."""
    p = np.asarray(p, dtype=np.float64)
    return (M[:3, 3] + p[:, 0:1] * M[:3, 0] + p[:, 1:2] * M[:3, 1] + p[:, 2:3] * M[:3, 2])


@lru_cache(maxsize=4)
def _static_scene(layout: StreetLayout, seed: int) -> Mesh:
    return build_static_scene(layout, seed)


def calibration_truth(cfg: SimConfig, seed: int) -> dict[str, CameraTruth]:
    """Nominal and true cameras (the calibration error is a property of the system: same in every campaign)."""
    rng = np.random.default_rng(_seq(seed, 0xCA1))
    out = {}
    for spec in rig(*cfg.image_size, cfg.focal):
        nominal = spec.camera()
        E = boresight_error(rng, cfg.noise.boresight)
        dt = float(rng.choice([-1.0, 1.0]) * cfg.noise.time_offset) if cfg.noise.time_offset > 0 else 0.0
        true = replace(nominal, mounting=Pose(nominal.mounting.R @ E, nominal.mounting.t.copy()), time_offset=dt)
        out[spec.name] = CameraTruth(nominal, true, E)
    return out


def scanners(cfg: SimConfig) -> tuple[Scanner, Scanner]:
    common = dict(line_rate=cfg.line_rate, pulse_rate=cfg.pulse_rate, max_range=cfg.max_range)
    return (Scanner("scanner_left", (-0.95, 0.45, 1.45), 45.0, phase=0.0, **common),
            Scanner("scanner_right", (-0.95, -0.45, 1.45), -45.0, phase=np.pi / 3, **common))


def setup_campaign(cfg: SimConfig, seed: int, k: int) -> CampaignSetup:
    """Everything about campaign k that is cheap to compute: motion, frames, objects, exposures."""
    rng = np.random.default_rng(_seq(seed, 0xC0, k))
    L = cfg.layout.length
    drive = Drive(speed=cfg.speed, start_x=0.0, end_x=L, phase=float(rng.uniform(0, 2 * np.pi)),
                  lane_y=-LANE + float(rng.uniform(-0.15, 0.15)))
    t_start = cfg.first_gps_time + k * cfg.campaign_interval + float(np.round(rng.uniform(0, 3600), 3))
    centre = cfg.frame.to_world(np.array([[L / 2, 0.0, 0.0]]))[0]
    G = georef_error(rng, cfg.noise.georef, centre)
    objects = campaign_objects(cfg.layout, cfg.traffic, seed, k, drive.time_at, cfg.noise.capture_time)
    static = _static_scene(cfg.layout, seed)
    true_traj = sampled_trajectory(drive, cfg.frame, t_start, cfg.trajectory_rate)
    Gi = Pose.from_matrix(np.linalg.inv(G))
    clean_R = Gi.R @ true_traj.rotations.as_matrix()
    clean_t = true_traj.positions @ Gi.R.T + Gi.t
    clean = Trajectory(true_traj.times, clean_t, clean_R, source="truth trajectory")
    dpos, dang = trajectory_noise(np.random.default_rng(_seq(seed, 0x7A, k)), true_traj.times, cfg.noise.trajectory)
    if cfg.noise.trajectory > 0:
        from ..geometry import rotation_from_rpy
        noisy_R = clean_R @ rotation_from_rpy(dang[:, 0], dang[:, 1], dang[:, 2])
        written = Trajectory(true_traj.times, clean_t + dpos, noisy_R, source="trajectory")
    else:
        written = clean
    cams = calibration_truth(cfg, seed)
    exposures = []
    xs = np.arange(cfg.trigger_distance / 2, L, cfg.trigger_distance)
    times = drive.time_at(xs)
    street_from_campaign = cfg.frame.pose.inverse() @ Pose.from_matrix(G)
    i = 0
    for x_i, t_e in zip(xs, times):
        for name, ct in cams.items():
            listed = t_start + float(t_e) - ct.true.time_offset
            pose_c = ct.true.pose_at(clean, listed)           # camera -> campaign frame, as a reader computes it
            exposures.append(Exposure(i, name, f"{name}_{i // len(cams):05d}", float(t_e), listed,
                                      street_from_campaign @ pose_c))
            i += 1
    return CampaignSetup(cfg, seed, k, campaign_name(k), drive, t_start, G, static, objects, clean, written,
                         cams, exposures, scanners(cfg))


# -- images -------------------------------------------------------------------------------------

_RAYS: dict = {}


def _pixel_rays(cam: Camera) -> np.ndarray:
    """Camera-frame pixel-centre rays (cached per intrinsics; the mounting does not matter)."""
    key = (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion)
    if key not in _RAYS:
        if len(_RAYS) > 8:
            _RAYS.clear()
        _RAYS[key] = cam.pixel_rays()
    return _RAYS[key]


def simulate_images(setup: CampaignSetup, out_dir: Path, indices=None, truth_labels: bool = True) -> list[dict]:
    """Render, shade and segment the campaign's exposures; write photos and label images."""
    cfg = setup.cfg
    rows = []
    cdir = Path(out_dir) / setup.name
    exps = setup.exposures if indices is None else [setup.exposures[i] for i in indices]
    for ex in exps:
        cam = setup.cameras[ex.camera].true
        img = render(setup.world, ex.pose_street, _pixel_rays(cam), ex.time,
                     _seq(setup.seed, 0x1A, setup.index, ex.index))
        rgb, truth = img.rgb, img.label
        noisy = truth
        if cfg.noise.segmenter_on:
            noisy = segmenter(truth, img.instance, cfg.noise,
                              np.random.default_rng(_seq(setup.seed, 0x5E, setup.index, ex.index)))
        photo = f"{ex.stem}.{cfg.photo_format}"
        write_rgb(cdir / "images" / photo, rgb)
        write_label_image(cdir / "labels" / f"{ex.stem}.png", noisy)
        if truth_labels:
            write_label_image(cdir / "truth_labels" / f"{ex.stem}.png", truth)
        rows.append({"image": f"{setup.name}/images/{photo}", "camera": ex.camera, "time": ex.listed_gps})
    return rows


# -- strips -------------------------------------------------------------------------------------

def _quantise(xyz: np.ndarray, offset: np.ndarray) -> np.ndarray:
    return offset + np.round((xyz - offset) / LAS_SCALE) * LAS_SCALE


def occlusion_affected(setup: CampaignSetup, xyz_campaign: np.ndarray, times: np.ndarray,
                       labels: np.ndarray, passed_crown: np.ndarray) -> np.ndarray:
    """Points whose label would be wrong in some image because laser and camera rays differ.

    For every exposure the point projects into (true calibration, noise-free trajectory, the
    same projection a reader does), the pixel-centre ray is cast against the world *as it was
    when the point was scanned*, with crowns transparent for points the laser saw through a
    crown. Where that ray hits another class the point is affected: it is hidden from the camera
    or sits at a silhouette. What remains is left to the other noise sources (capture time,
    label policy, calibration, segmenter).
    """
    affected = np.zeros(len(xyz_campaign), dtype=bool)
    for ex in setup.exposures:
        cam = setup.cameras[ex.camera].true
        pose = cam.pose_at(setup.trajectory_clean, ex.listed_gps)
        proj = cam.project(xyz_campaign, pose)
        idx = np.flatnonzero(proj.valid & ~affected)
        if not len(idx):
            continue
        with np.errstate(invalid="ignore"):          # NaN pixels of points behind the camera
            r, c = proj.pixel_indices()
        rays = _pixel_rays(cam)[r[idx], c[idx]]
        d = world_dirs(rays, ex.pose_street.R)
        o = np.broadcast_to(ex.pose_street.t, d.shape)
        hits = setup.world.cast(o, d, times[idx], crown_transparent=passed_crown[idx])
        affected[idx[hits.label != labels[idx]]] = True
    return affected


def simulate_strip(setup: CampaignSetup, strip: int, out_dir: Path, creation_date=None) -> dict:
    """Scan one strip and write ``<campaign>/strips/strip_NNN.laz``; returns its summary.

    ``creation_date``: the LAS header date (``datetime.date``); None: the campaign's own day (GPS
    epoch + its start time), so the same seed gives the same bytes whenever it runs."""
    cfg, noise = setup.cfg, setup.cfg.noise
    spans = {s[0]: s for s in setup.strip_spans()}
    _, s_idx, t0, t1 = spans[strip]
    rng = np.random.default_rng(_seq(setup.seed, 0x57, setup.index, strip))
    parts = list(scan(setup.world, setup.drive, setup.scanners[s_idx], t0, t1, noise.label_policy,
                      noise.range, rng, edge_mix=cfg.edge_mix))
    cat = {k: np.concatenate([p[k] for p in parts]) if parts else np.zeros(0) for k in
           ("xyz", "time", "label", "instance", "intensity", "passed_crown")}
    xyz = cat["xyz"].reshape(-1, 3)
    xyz_c = setup.to_campaign_frame(xyz)
    offset = np.floor(xyz_c.min(axis=0)) if len(xyz_c) else np.zeros(3)
    xyz_c = _quantise(xyz_c, offset)
    keep = np.ones(len(xyz_c), dtype=bool)
    n_affected = 0
    if noise.occlusion < 1.0 and len(xyz_c):
        aff = occlusion_affected(setup, xyz_c, cat["time"], cat["label"].astype(np.uint8),
                                 cat["passed_crown"].astype(bool))
        n_affected = int(aff.sum())
        keep = ~aff | (rng.random(len(aff)) < noise.occlusion)
    pc = PointCloud.from_fields(
        x=xyz_c[keep, 0], y=xyz_c[keep, 1], z=xyz_c[keep, 2],
        gps_time=cat["time"][keep] + setup.t_start,
        intensity=cat["intensity"][keep].astype(np.uint16),
        strip_id=np.full(int(keep.sum()), strip, dtype=np.uint16),
        campaign_id=np.full(int(keep.sum()), setup.index, dtype=np.uint16),
        gt_label=cat["label"][keep].astype(np.uint8),
        gt_instance=cat["instance"][keep].astype(np.uint32))
    path = Path(out_dir) / setup.name / "strips" / f"strip_{strip:03d}.laz"
    date = creation_date if creation_date is not None else GPS_EPOCH + _dt.timedelta(seconds=float(setup.t_start))
    with LasWriter(path, overwrite=True, offset=offset, scale=LAS_SCALE, epsg=cfg.epsg,
                   creation_date=date) as w:
        for a in range(0, len(pc), 1_000_000):
            w.write(pc[a:a + 1_000_000])
    return {"strip": strip, "scanner": setup.scanners[s_idx].name, "points": len(pc),
            "pulses": int(np.floor((t1 - t0) * cfg.pulse_rate)), "occlusion_affected": n_affected,
            "removed": int((~keep).sum())}


# -- the whole dataset --------------------------------------------------------------------------

def check_output_dir(out, overwrite: bool) -> None:
    """The output collisions, checked before anything is written: ``out`` must be a new or empty
    directory, or ``overwrite`` given."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a directory", "choose a directory for --out")
    if out.is_dir() and not overwrite and any(p.name != LOCK_NAME for p in out.iterdir()):
        raise InputError(out, "directory is not empty", "pass --overwrite to replace a simulated dataset, or choose another --out")


def _clear(out: Path, overwrite: bool) -> None:
    check_output_dir(out, overwrite)
    if out.is_dir():
        for p in out.iterdir():
            if p.is_dir() and re.fullmatch(r"campaign_\d+", p.name):
                shutil.rmtree(p)
            elif p.name in ("dataset.toml", "truth.json"):
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _georef_summary(G: np.ndarray, centre: np.ndarray) -> dict:
    """G in words: the shift it applies at the street's centre and its rotation angles."""
    from ..geometry import rpy_from_rotation

    shift = G[:3, :3] @ centre + G[:3, 3] - centre
    rpy = np.degrees(rpy_from_rotation(G[:3, :3]))
    return {"centre": [float(v) for v in centre], "shift_m": [float(v) for v in shift],
            "roll_pitch_yaw_deg": [float(v) for v in rpy]}


def _matrix(M: np.ndarray) -> list:
    return [[float(v) for v in row] for row in np.asarray(M)]


@lru_cache(maxsize=2)
def _cached_setup(cfg: SimConfig, seed: int, k: int) -> CampaignSetup:
    return setup_campaign(cfg, seed, k)


def run_unit(cfg: SimConfig, seed: int, k: int, kind: str, arg, out_dir: str, creation_date=None):
    """One unit of work (a strip, or a batch of exposures) of campaign k; pure in its arguments."""
    setup = _cached_setup(cfg, seed, k)
    if kind == "strip":
        return simulate_strip(setup, arg, Path(out_dir), creation_date)
    return simulate_images(setup, Path(out_dir), indices=arg, truth_labels=cfg.truth_labels)


def _run_unit_tuple(unit):
    return run_unit(*unit)


def _map_units(units, workers: int, executor=None):
    """Run (fn args) units, in worker processes when workers > 1 (or on ``executor``, a
    :class:`toolkit.parallel.Executor`, when given); results in submission order."""
    if executor is not None:
        return executor.map(_run_unit_tuple, units, desc="simulating", unit="unit")
    if workers <= 1 or len(units) <= 1:
        return [run_unit(*u) for u in progress(units, desc="simulating", unit="unit")]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    import sys

    # Forking is fast and safe while this process has not started Open3D's threads; otherwise spawn.
    method = "fork" if "fork" in mp.get_all_start_methods() and "open3d" not in sys.modules else "spawn"
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(method)) as pool:
        futures = [pool.submit(run_unit, *u) for u in units]
        for f in progress(futures, desc="simulating", unit="unit"):
            f.result()
        return [f.result() for f in futures]


def simulate_dataset(cfg: SimConfig, seed: int, out_dir, overwrite: bool = False, workers: int = 1,
                     executor=None, creation_date=None) -> dict:
    """Simulate ``cfg.campaigns`` campaigns and write the dataset; returns a summary dict.

    ``workers`` > 1 runs strips and image batches in that many processes (same files as 1);
    ``executor`` (a :class:`toolkit.parallel.Executor`) runs them there instead. ``creation_date``:
    the LAS header date of every strip (None: each campaign's own day, see :func:`simulate_strip`).
    """
    out = Path(out_dir)
    _clear(out, overwrite)
    manifest_campaigns, truth_campaigns, summary = [], [], []
    instances = {str(i): v for i, v in static_instance_table(_static_scene(cfg.layout, seed)).items()}
    setups = [setup_campaign(cfg, seed, k) for k in range(cfg.campaigns)]
    units, owners = [], []
    batch = 8
    for setup in setups:
        for s in setup.strip_spans():
            units.append((cfg, seed, setup.index, "strip", s[0], str(out), creation_date))
            owners.append((setup.index, "strip"))
        n = len(setup.exposures)
        for a in range(0, n, batch):
            units.append((cfg, seed, setup.index, "images", tuple(range(a, min(a + batch, n))), str(out)))
            owners.append((setup.index, "images"))
    results = _map_units(units, workers, executor)
    cams = setups[0].cameras
    for setup in setups:
        k = setup.index
        strips = [r for r, (o, kind) in zip(results, owners) if o == k and kind == "strip"]
        rows = [row for r, (o, kind) in zip(results, owners) if o == k and kind == "images" for row in r]
        cdir = out / setup.name
        setup.trajectory_written.write_csv(cdir / "trajectory.csv")
        setup.trajectory_clean.write_csv(cdir / "truth_trajectory.csv")
        write_image_list(cdir / "images.csv", rows)
        manifest_campaigns.append({
            "name": setup.name, "trajectory": f"{setup.name}/trajectory.csv", "images": f"{setup.name}/images.csv",
            "labels_dir": f"{setup.name}/labels",
            "strips": [f"{setup.name}/strips/strip_{s['strip']:03d}.laz" for s in strips],
            "ground_truth": "field:gt_label"})
        for inst, v in setup.objects.table.items():
            entry = instances.setdefault(str(inst), dict(v, campaigns=[]))
            entry["campaigns"].append(setup.name)
        truth_campaigns.append({
            "name": setup.name, "index": k, "gps_start": setup.t_start, "duration_s": setup.duration,
            "georef": _matrix(setup.G),
            "georef_note": "maps this campaign's coordinates (strips, trajectory) to the true frame",
            "georef_at_centre": _georef_summary(setup.G, cfg.frame.to_world(np.array([[cfg.layout.length / 2, 0, 0]]))[0]),
            "truth_trajectory": f"{setup.name}/truth_trajectory.csv",
            "truth_labels_dir": f"{setup.name}/truth_labels" if cfg.truth_labels else None,
            "strips": strips, "images": len(rows)})
        summary.append({"name": setup.name, "points": sum(s["points"] for s in strips), "images": len(rows)})
        log.info("%s: %d points, %d images", setup.name, summary[-1]["points"], len(rows))
    manifest = {
        "dataset": {"name": f"simulated-{cfg.name}-seed{seed}", "format_version": 1, "label_set": "cityscapes"},
        "crs": {"epsg": int(cfg.epsg), "origin": [float(v) for v in cfg.frame.origin]},
        "cameras": {n: camera_table(ct.nominal) for n, ct in cams.items()},
        "campaigns": manifest_campaigns,
    }
    truth = {
        "simulator": "toolkit.simulate", "seed": int(seed), "preset": cfg.name, "config": cfg.to_dict(),
        "noise": cfg.noise.to_dict(),
        "street_frame": {"origin": [float(v) for v in cfg.frame.origin], "heading_deg": cfg.frame.heading_deg,
                         "note": "world = origin + Rz(heading) @ street (x along the street, y left, z up)"},
        "calibration": {n: {"boresight_error": _matrix(ct.error),
                            "boresight_error_deg": float(np.degrees(np.arccos(np.clip((np.trace(ct.error) - 1) / 2, -1, 1)))),
                            "true_rotation": _matrix(ct.true.mounting.R), "lever_arm": [float(v) for v in ct.true.mounting.t],
                            "time_offset": ct.true.time_offset,
                            "note": "true exposure time = listed time + time_offset; R_true = R_nominal @ boresight_error"}
                        for n, ct in cams.items()},
        "campaigns": truth_campaigns,
        "instances": dict(sorted(instances.items(), key=lambda kv: int(kv[0]))),
        "classes": {str(i): CITYSCAPES.names[i] for i in range(19)},
    }
    write_manifest(out / "dataset.toml", manifest, overwrite=True)
    write_text_atomic(out / "truth.json", json.dumps(truth, indent=1, sort_keys=False) + "\n")
    return {"out": str(out), "campaigns": summary}
