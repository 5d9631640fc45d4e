"""The simulator's label-noise sources: one dataclass of strengths, a parser, the segmenter model.

Every source is switchable and has one strength (0 = off); with every source off the label
images are the exact truth and a point's label, looked up at its projection, is its class.

=================  =========  ==================================================================
name               default    what it does (strength)
=================  =========  ==================================================================
confusion          0.25       segmenter: region-wise class confusions typical of a Cityscapes CNN
                              (sidewalk<->road, terrain<->vegetation, wall<->building, fence->
                              vegetation/building, rider<->person, bicycle->rider); the share of
                              a class's area that is relabelled (patches, or whole objects)
boundary           1.5        segmenter: boundaries jitter by up to this many pixels and thin
                              objects (poles, signs, lights, persons, riders, bicycles) erode
small_objects      0.5        segmenter: chance that an object smaller than ``small_pixels``
                              pixels is missed (filled with what surrounds it)
spill              0          segmenter: car masks spill this many pixels down (and half as
                              far sideways) over the ground below them: shadows and the dark
                              road under the body, which CNN car masks take in
label_policy       0.6        laser porosity of tree crowns: chance that a laser ray passes a
                              crown (cameras label everything behind a crown "vegetation")
occlusion          1.0        share of occlusion-affected points kept in the strips. 1: real
                              geometry (points hidden from, or at a silhouette in, a camera get
                              the occluder's label); 0: every such point is removed, so the rest
                              is what the cameras see
capture_time       1.0        speed factor of moving objects (0 freezes them: no difference
                              between scan time and exposure time matters)
boresight          0.08       camera mounting error, rms degrees per axis (images rendered with
                              the true mounting, the manifest lists the nominal one)
time_offset        0.003      camera clock error [s]: true exposure = listed time + this
trajectory         0.01       GNSS/IMU error of the written trajectory [m] (attitude scaled)
range              0.005      laser range noise, sigma [m]
georef             0.05       per-campaign georeferencing error, sigma [m] (strips and
                              trajectory move together; only cross-campaign alignment sees it)
=================  =========  ==================================================================

Each preset carries its own defaults (``SimConfig.noise``; tune them there, e.g. for the
benchmark). ``--noise`` syntax: comma-separated items applied left to right, starting from the
preset's defaults:
``none`` (everything off), ``all`` (the defaults), ``NAME=VALUE``, ``NAME=on`` (its default; 8 for spill),
``NAME=off``; groups ``segmenter`` (confusion, boundary, small_objects, spill) and ``calibration``
(boresight, time_offset) take ``on``/``off``.

>>> parse_noise("none,label_policy=0.7").label_policy, parse_noise("none").occlusion
(0.7, 0.0)
>>> parse_noise("calibration=off").boresight, parse_noise("").confusion
(0.0, 0.25)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from scipy import ndimage

from ..errors import InputError
from .scene import (BICYCLE, BUILDING, CAR, FENCE, LIGHT, PERSON, POLE, RIDER, ROAD, SIDEWALK, SIGN, TERRAIN,
                    VEGETATION, WALL)


@dataclass(frozen=True)
class NoiseConfig:
    confusion: float = 0.25
    boundary: float = 1.5
    small_objects: float = 0.5
    small_pixels: int = 120          # parameter of small_objects: area threshold [px]
    spill: float = 0.0
    label_policy: float = 0.6
    occlusion: float = 1.0
    capture_time: float = 1.0
    boresight: float = 0.08
    time_offset: float = 0.003
    trajectory: float = 0.01
    range: float = 0.005
    georef: float = 0.05

    # Values of each source when switched off (occlusion and capture_time "off" = 0 too).
    def off(self) -> "NoiseConfig":
        return replace(self, **{f.name: 0.0 for f in fields(self) if f.name != "small_pixels"})

    def to_dict(self) -> dict:
        return asdict(self)

    @property
    def segmenter_on(self) -> bool:
        return self.confusion > 0 or self.boundary > 0 or self.small_objects > 0 or self.spill > 0

    def describe(self) -> str:
        d = self.to_dict()
        return ",".join(f"{k}={d[k]:g}" for k in d if k != "small_pixels")


NOISE_NAMES = tuple(f.name for f in fields(NoiseConfig))
GROUPS = {"segmenter": ("confusion", "boundary", "small_objects", "spill"), "calibration": ("boresight", "time_offset")}
# "on" for a source whose default is off everywhere (spill is set by the benchmark preset only).
_ON_WHEN_DEFAULT_OFF = {"spill": 8.0}
_BOUNDS = {"label_policy": (0.0, 1.0), "occlusion": (0.0, 1.0), "confusion": (0.0, 1.0),
           "small_objects": (0.0, 1.0)}


def parse_noise(text: str | None, base: NoiseConfig | None = None, where: str = "--noise") -> NoiseConfig:
    """Parse the ``--noise`` syntax (see the module docstring) onto ``base`` (default strengths)."""
    default = base or NoiseConfig()
    cfg = default
    for item in [s.strip() for s in (text or "").split(",") if s.strip()]:
        if item == "none":
            cfg = cfg.off()
            continue
        if item == "all":
            cfg = default
            continue
        if "=" not in item:
            raise InputError(where, f"cannot read {item!r}",
                             "use none, all, NAME=VALUE, NAME=on or NAME=off, comma-separated "
                             f"(names: {', '.join(NOISE_NAMES + tuple(GROUPS))})")
        name, value = (s.strip() for s in item.split("=", 1))
        names = GROUPS.get(name, (name,))
        for n in names:
            if n not in NOISE_NAMES:
                raise InputError(where, f"unknown noise source {name!r}",
                                 f"use one of {', '.join(NOISE_NAMES + tuple(GROUPS))}")
            if value.lower() in ("on", "true", "yes"):
                v = getattr(default, n) or getattr(NoiseConfig(), n) or _ON_WHEN_DEFAULT_OFF.get(n, 0.0)
            elif value.lower() in ("off", "false", "no"):
                v = 0.0
            else:
                if name in GROUPS:
                    raise InputError(where, f"group {name!r} takes on/off, got {value!r}",
                                     f"set its members one by one: {', '.join(names)}")
                try:
                    v = float(value)
                except ValueError:
                    raise InputError(where, f"{name}={value!r} is not a number", "give a number, on or off") from None
                if not np.isfinite(v) or v < 0:
                    raise InputError(where, f"{name}={value} must be a finite number >= 0", "")
                lo, hi = _BOUNDS.get(n, (0.0, np.inf))
                if v > hi:
                    raise InputError(where, f"{name}={value} is above its maximum {hi:g}", "it is a probability")
            if n == "small_pixels":
                v = int(v)
            cfg = replace(cfg, **{n: v})
    return cfg


# -- the segmenter model (image space) ---------------------------------------------------------

# (from class, to class, relative rate): directions a Cityscapes CNN typically confuses.
CONFUSIONS = (
    (SIDEWALK, ROAD, 1.0), (ROAD, SIDEWALK, 0.25), (TERRAIN, VEGETATION, 0.8),
    (VEGETATION, TERRAIN, 0.3), (WALL, BUILDING, 1.0), (BUILDING, WALL, 0.1),
    # Fence is the class Cityscapes CNNs segment worst (thin, see-through, often taken for what is
    # behind it), so its rates are the highest.
    (FENCE, VEGETATION, 1.0), (FENCE, BUILDING, 0.6), (FENCE, WALL, 0.5),
)
GROUND_CLASSES = (ROAD, SIDEWALK, TERRAIN)
# Whole objects that flip (per instance): rider -> person and back, bicycle -> rider.
OBJECT_CONFUSIONS = ((RIDER, PERSON, 1.0), (PERSON, RIDER, 0.15), (BICYCLE, RIDER, 0.2))
THIN_CLASSES = (POLE, LIGHT, SIGN, PERSON, RIDER, BICYCLE)
SMALL_CLASSES = (POLE, LIGHT, SIGN, PERSON, RIDER, BICYCLE, CAR)


def _smooth_field(rng, shape, cell: float) -> np.ndarray:
    """A smooth random field in [0, 1) of the image size (bilinearly upsampled coarse noise)."""
    import cv2

    h, w = shape
    gh, gw = max(2, int(np.ceil(h / cell)) + 1), max(2, int(np.ceil(w / cell)) + 1)
    coarse = rng.random((gh, gw)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)


def _fill_from_neighbours(label: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Replace the masked pixels by the label of the nearest unmasked pixel."""
    if not mask.any() or mask.all():
        return label
    _, (ri, ci) = ndimage.distance_transform_edt(mask, return_indices=True)
    out = label.copy()
    out[mask] = label[ri[mask], ci[mask]]
    return out


def _spill_cars(label: np.ndarray, pixels: float) -> np.ndarray:
    """Grow the car masks ``pixels`` down and ``pixels / 2`` sideways, over ground pixels only."""
    import cv2

    down, side = int(round(pixels)), int(round(pixels / 2))
    if down < 1:
        return label
    car = (label == CAR).astype(np.uint8)
    # The anchor on the kernel's bottom row makes the dilation reach below the mask, not above it.
    kernel = np.ones((down + 1, 2 * side + 1), np.uint8)
    grown = cv2.dilate(car, kernel, anchor=(side, down)).astype(bool)
    out = label.copy()
    out[grown & np.isin(label, GROUND_CLASSES)] = CAR
    return out


def segmenter(truth: np.ndarray, instance: np.ndarray, cfg: NoiseConfig, rng: np.random.Generator) -> np.ndarray:
    """A simulated CNN's output for one image: the truth label image with the configured errors.

    Order: small objects missed, whole-object confusions, patch confusions, car spill, boundary
    jitter and erosion. Each step only changes what its docstring entry claims, so tests can check them
    one at a time.
    """
    import cv2

    out = truth.copy()
    h, w = truth.shape
    if cfg.small_objects > 0:
        ids, counts = np.unique(instance[instance > 0], return_counts=True)
        small = ids[counts < cfg.small_pixels]
        if len(small):
            # The class of each small instance (its first pixel) decides whether it can be missed.
            missed = small[rng.random(len(small)) < cfg.small_objects]
            mask = np.isin(instance, missed) & np.isin(truth, SMALL_CLASSES)
            out = _fill_from_neighbours(out, mask)
    if cfg.confusion > 0:
        ids = np.unique(instance[instance > 0])
        draws = dict(zip(ids.tolist(), rng.random(len(ids)).tolist()))
        for src, dst, rate in OBJECT_CONFUSIONS:
            sel = (out == src) & (truth == src)
            if sel.any():
                flip_ids = [i for i in np.unique(instance[sel]).tolist() if draws.get(i, 1.0) < cfg.confusion * rate]
                if flip_ids:
                    out[sel & np.isin(instance, flip_ids)] = dst
        cell = max(h, w) / 6.0
        for src, dst, rate in CONFUSIONS:
            sel = (out == src) & (truth == src)
            if sel.any():
                field = _smooth_field(rng, (h, w), cell)
                out[sel & (field < min(1.0, cfg.confusion * rate))] = dst
    if cfg.spill > 0:
        out = _spill_cars(out, float(cfg.spill))
    if cfg.boundary > 0:
        amp = float(cfg.boundary)
        dx = (_smooth_field(rng, (h, w), 12.0) - 0.5) * 2 * amp
        dy = (_smooth_field(rng, (h, w), 12.0) - 0.5) * 2 * amp
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        out = cv2.remap(out, gx + dx, gy + dy, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        r = int(round(amp / 2))
        if r > 0:
            thin = np.isin(out, THIN_CLASSES)
            kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
            eroded = cv2.erode(thin.astype(np.uint8), kernel).astype(bool)
            out = _fill_from_neighbours(out, thin & ~eroded)
    return out
