"""The camera rig: backward-looking cameras with lens distortion, trigger schedule, rendering.

Cameras look backwards and sideways (as on the paper's van) and fire together every
``trigger_distance`` metres. An image is rendered by casting one ray per pixel centre through
the lens model (:meth:`toolkit.geometry.Camera.pixel_rays`, distortion included) at the exposure
time, tree crowns solid; misses are sky. The truth label image is the class of the first
surface hit; the photo is a simple shading of per-class albedo with a few procedural textures
(windows, lane markings, paving, foliage noise), sun light and haze, enough for a real
segmentation CNN to find the classes.

>>> spec = CameraSpec("rear_left", 160, 120, 120.0, azimuth_deg=135.0)
>>> cam = spec.camera()
>>> fwd = cam.mounting.R[:, 2]                     # optical axis in the body frame
>>> bool(fwd[0] < 0 and fwd[1] > 0)                # looks backwards and to the left
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import Camera, Pose, rotation_from_rpy
from .scene import BUILDING, ROAD, SIDEWALK, TERRAIN, VEGETATION
from .raycast import Hits, World


@dataclass(frozen=True)
class CameraSpec:
    """A rig camera: image size, focal length [px], distortion, lever arm and viewing direction."""

    name: str
    width: int
    height: int
    focal: float
    distortion: tuple = (-0.10, 0.03, 0.0, 0.0, 0.0)
    lever_arm: tuple = (-1.1, 0.5, 1.5)
    azimuth_deg: float = 135.0       # viewing direction in the body frame, from x (forward) towards y (left)
    elevation_deg: float = -8.0      # negative = looking down a little

    def mounting(self) -> Pose:
        az, el = np.radians(self.azimuth_deg), np.radians(self.elevation_deg)
        fwd = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        return Pose(np.stack([right, down, fwd], axis=1), np.asarray(self.lever_arm, dtype=np.float64))

    def camera(self, mounting: Pose | None = None) -> Camera:
        return Camera(self.name, int(self.width), int(self.height), float(self.focal), float(self.focal),
                      (self.width - 1) / 2.0, (self.height - 1) / 2.0, tuple(self.distortion),
                      self.mounting() if mounting is None else mounting)


def rig(width: int, height: int, focal: float) -> tuple[CameraSpec, CameraSpec]:
    """The default two-camera rig: rear-left and rear-right, 45 deg off the backward direction."""
    return (CameraSpec("rear_left", width, height, focal, lever_arm=(-1.1, 0.55, 1.5), azimuth_deg=135.0,
                       distortion=(-0.10, 0.03, 0.0005, -0.0003, 0.0)),
            CameraSpec("rear_right", width, height, focal, lever_arm=(-1.1, -0.55, 1.5), azimuth_deg=-135.0,
                       distortion=(-0.09, 0.025, -0.0004, 0.0002, 0.0)))


def boresight_error(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    """A small rotation (camera frame) with rms angle ``sigma_deg`` per axis."""
    if sigma_deg <= 0:
        return np.eye(3)
    rpy = np.radians(rng.normal(0.0, sigma_deg, 3))
    return rotation_from_rpy(rpy[0], rpy[1], rpy[2])


@dataclass
class Render:
    """One rendered exposure: truth labels, instances, depth and the photo."""

    label: np.ndarray      # (h, w) uint8 trainIds (sky where nothing was hit)
    instance: np.ndarray   # (h, w) uint32
    depth: np.ndarray      # (h, w) float32 ray length, inf for sky
    rgb: np.ndarray        # (h, w, 3) uint8


def world_dirs(pixel_rays: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Camera-frame rays -> street-frame directions, elementwise (the same bits for any subset of
    pixels, so a single pixel's ray re-cast later is exactly the rendered one)."""
    return pixel_rays[..., 0:1] * R[:, 0] + pixel_rays[..., 1:2] * R[:, 1] + pixel_rays[..., 2:3] * R[:, 2]


def render(world: World, pose_street: Pose, pixel_rays: np.ndarray, time: float, seed_seq) -> Render:
    """Ray-cast one image at ``time``: camera pose in the street frame, pixel rays in the camera frame."""
    h, w, _ = pixel_rays.shape
    d = world_dirs(pixel_rays, pose_street.R).reshape(-1, 3)
    o = np.broadcast_to(pose_street.t, d.shape)
    hits = world.cast(o, d, np.full(len(d), time))
    rgb = shade(hits, o, d, np.random.default_rng(seed_seq))
    return Render(hits.label.reshape(h, w), hits.instance.reshape(h, w),
                  hits.t.astype(np.float32).reshape(h, w), rgb.reshape(h, w, 3))


_SUN = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])


def _hash01(cells: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer 3-D cell."""
    c = cells.astype(np.int64)
    h = (c[:, 0] * 73856093) ^ (c[:, 1] * 19349663) ^ (c[:, 2] * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float64) / 65536.0


def shade(hits: Hits, origins: np.ndarray, dirs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) uint8 RGB for the rays: albedo x sun light x texture, haze, sky gradient, sensor noise."""
    n = len(dirs)
    hit = hits.hit
    lab = hits.label
    col = hits.albedo.astype(np.float32)
    tex = np.ones(n, dtype=np.float32)
    t_hit = np.where(hit, hits.t, 0.0)

    def at(mask):
        i = np.flatnonzero(mask)
        return i, origins[i] + dirs[i] * t_hit[i, None]

    def fr(v, s):
        return np.mod(v / s, 1.0)

    # Facade windows (faces looking across the street).
    i, p = at(hit & (lab == BUILDING) & (np.abs(hits.normal[:, 1]) > 0.7))
    fx, fz = fr(p[:, 0], 3.0), fr(p[:, 2], 3.2)
    col[i[(fx > 0.3) & (fx < 0.7) & (fz > 0.35) & (fz < 0.8) & (p[:, 2] > 1.0)]] = (55, 66, 84)
    # Lane markings: dashed centre line, solid lines along the parking strips.
    i, p = at(hit & (lab == ROAD))
    ay = np.abs(p[:, 1])
    col[i[((ay < 0.07) & (fr(p[:, 0], 6.0) < 0.5)) | (np.abs(ay - 3.5) < 0.06)]] = (225, 225, 220)
    # Paving joints on sidewalks.
    i, p = at(hit & (lab == SIDEWALK))
    tex[i[(fr(p[:, 0], 0.6) < 0.06) | (fr(p[:, 1], 0.6) < 0.06)]] *= 0.75
    # Foliage and grass: blotchy value noise; everything else a fine grain.
    green = hit & ((lab == VEGETATION) | (lab == TERRAIN))
    i, p = at(green)
    tex[i] *= 0.7 + 0.6 * _hash01(np.floor(p * 5.0)).astype(np.float32)
    i, p = at(hit & ~green)
    tex[i] *= 0.94 + 0.12 * _hash01(np.floor(p * 4.0)).astype(np.float32)
    light = 0.45 + 0.55 * np.clip(hits.normal @ _SUN.astype(np.float32), 0.0, 1.0)
    col *= (light * tex)[:, None]
    # Sky: brighter near the horizon; haze with distance.
    elev = np.clip(dirs[:, 2], -1.0, 1.0).astype(np.float32)[:, None]
    sky = np.array([140.0, 185.0, 235.0], np.float32) * (1 - elev) + np.array([60.0, 110.0, 200.0], np.float32) * elev
    haze = np.where(hit, 1.0 - np.exp(-t_hit / 350.0), 1.0).astype(np.float32)[:, None]
    col = col * (1 - haze) + sky * haze
    # A little sensor noise, quantised to whole levels in rare pixels only: photos stay a few
    # hundred kB as PNG instead of incompressible.
    col += np.where(rng.random(n, dtype=np.float32) < 0.1, 2.0, 0.0).astype(np.float32)[:, None]
    return np.clip(np.rint(col), 0, 255).astype(np.uint8)
