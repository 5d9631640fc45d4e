"""Simulator configurations: one frozen dataclass, three presets.

========== ============ ========= ============ =================== ===================================
preset     street       campaigns laser        cameras             meant for
========== ============ ========= ============ =================== ===================================
tiny       50 m         2         2 x 12 kHz   2 x 256x192, 5 m    tests (seconds)
small      200 m + 1 x  3         2 x 60 kHz   2 x 512x384, 4 m    a fuller demo (about a minute, 2 cores)
demo       70 m + 1 x   3         2 x 25 kHz   2 x 512x384, 5 m    `make demo` (seconds)
benchmark  900 m + 3 x  14        2 x 80 kHz   2 x 640x480, 5 m    ~1e7 points per campaign (minutes)
========== ============ ========= ============ =================== ===================================

>>> PRESETS["tiny"].campaigns, PRESETS["small"].layout.crossings
(2, (100.0,))
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from ..errors import InputError
from .motion import StreetFrame
from .noise import NoiseConfig
from .scene import StreetLayout, Traffic


@dataclass(frozen=True)
class SimConfig:
    """Everything that determines a simulated dataset (with the seed)."""

    name: str = "tiny"
    layout: StreetLayout = field(default_factory=lambda: StreetLayout(length=50.0))
    traffic: Traffic = field(default_factory=Traffic)
    frame: StreetFrame = field(default_factory=StreetFrame)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    campaigns: int = 2
    speed: float = 8.0                  # m/s, the van's mean speed
    pulse_rate: float = 12_000.0        # per scanner [Hz]
    line_rate: float = 25.0             # profiles per second per scanner
    max_range: float = 80.0             # m
    strip_seconds: float = 30.0         # a strip holds one scanner's pulses of this long a span
    image_size: tuple = (256, 192)
    focal: float = 170.0                # px
    trigger_distance: float = 5.0       # m
    trajectory_rate: float = 200.0      # Hz
    epsg: int = 25832
    first_gps_time: float = 1_172_000_000.0   # adjusted GPS time of the first campaign's start
    campaign_interval: float = 1_296_000.0    # s between campaigns (two weeks)
    truth_labels: bool = True           # also write the noise-free label images (truth_labels/)
    photo_format: str = "png"           # "png" or "jpg" (the benchmark's photos would be GBs as PNG)
    edge_mix: float = 0.0               # share of depth-edge pulses returning a mixed range (lidar.scan)

    def to_dict(self) -> dict:
        d = asdict(self)
        # Layout options added after datasets were published are written only when set, so a
        # preset's truth.json keeps its bytes.
        for k in LATER_LAYOUT_KEYS:
            if not d["layout"].get(k):
                d["layout"].pop(k, None)
        for k in LATER_TRAFFIC_KEYS:
            if not d["traffic"].get(k):
                d["traffic"].pop(k, None)
        return d


LATER_LAYOUT_KEYS = ("road_crossfall", "foliage", "kerb_follows_road", "verges", "terrain_relief")
LATER_TRAFFIC_KEYS = ("car_shapes",)


PRESETS = {
    "tiny": SimConfig(),
    "small": SimConfig(name="small", layout=StreetLayout(length=200.0, crossings=(100.0,)), campaigns=3,
                       speed=10.0, pulse_rate=60_000.0, line_rate=50.0, max_range=100.0, image_size=(512, 384),
                       focal=340.0, trigger_distance=4.0),
    # `make demo`'s street: the small preset's sensors on 70 m of its length, 5/12 of its pulse rate and
    # an image every 5 m (about a sixth of its points and a third of its images), so that the whole
    # chain can fit in two minutes of an idle 2-core machine (README, "What make demo does").
    "demo": SimConfig(name="demo", layout=StreetLayout(length=70.0, crossings=(35.0,)), campaigns=3,
                      speed=10.0, pulse_rate=25_000.0, line_rate=50.0, max_range=100.0, image_size=(512, 384),
                      focal=340.0, trigger_distance=5.0),
    "benchmark": SimConfig(name="benchmark", campaigns=14, speed=10.0, pulse_rate=80_000.0, line_rate=100.0, max_range=120.0,
                           strip_seconds=20.0, image_size=(640, 480), focal=425.0, trigger_distance=5.0,
                           photo_format="jpg",
                           # Calibrated so that the raytraced transfer starts near the paper's figures
                           # (see cleaning/calibrate.py for the measured ones): stronger segmenter and
                           # calibration noise; car masks that spill over the ground below them and
                           # cars that overtake the van in the other lane (the rear cameras see them
                           # over road scanned empty): car predictions on road; picket fences (and the
                           # segmenter's fence confusions), low garden walls (fence and wall poor); racks of
                           # parked bicycles on the sidewalk; tree crowns that pass fewer laser rays.
                           layout=StreetLayout(length=900.0, crossings=(220.0, 480.0, 700.0),
                                               fence_slat_pitch=0.12, wall_height=0.6),
                           traffic=Traffic(oncoming_cars=3.0, followers=3.0, follower_gap=(15.0, 30.0),
                                           follower_speed=(1.05, 1.2), bicycle_racks=1.0),
                           noise=NoiseConfig(confusion=0.55, boundary=4.0, small_objects=0.8, spill=16.0,
                                             label_policy=0.4, boresight=0.3, time_offset=0.02)),
}


# What :func:`realistic` switches on (measured against real SemanticKITTI geometry with
# ``lt-simulate --realism``; docs/results/realism.md).
REALISTIC_LAYOUT = {"facade_detail": True, "furniture": 6.0, "hedges": 0.6, "terrain_roughness": 0.08,
                    "road_roughness": 0.04, "road_crossfall": 0.025, "foliage": 0.7, "kerb_follows_road": True}
REALISTIC_TRAFFIC = {"car_shapes": True}
REALISTIC_RANGE_NOISE = 0.02     # m, sigma: an HDL-64E's range noise is about 2 cm
REALISTIC_EDGE_MIX = 0.5


def realistic(cfg: SimConfig) -> SimConfig:
    """``cfg`` with the street detail real streets have (façade relief, street furniture, opaque hedges
    and bushes with relief, front hedges, bumpy gardens, a cambered road with the kerb above its
    gutter, cars of real shapes and sizes), range noise of a real scanner and mixed points at depth edges."""
    return replace(cfg, name=cfg.name + "+realistic", layout=replace(cfg.layout, **REALISTIC_LAYOUT),
                   traffic=replace(cfg.traffic, **REALISTIC_TRAFFIC),
                   noise=replace(cfg.noise, range=max(cfg.noise.range, REALISTIC_RANGE_NOISE)),
                   edge_mix=REALISTIC_EDGE_MIX)


def get_preset(name: str, campaigns: int | None = None, noise: NoiseConfig | None = None) -> SimConfig:
    if name not in PRESETS:
        raise InputError("--preset", f"unknown preset {name!r}", f"use one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]
    if campaigns is not None:
        if not 1 <= int(campaigns) <= 64:
            raise InputError("--campaigns", f"{campaigns} is outside 1..64", "choose 1 to 64 campaigns")
        cfg = replace(cfg, campaigns=int(campaigns))
    if noise is not None:
        cfg = replace(cfg, noise=noise)
    return cfg
