"""The simulator: virtual mobile-mapping campaigns over one procedural street, with exact truth.

Modules: :mod:`.scene` (street meshes, parked and moving objects), :mod:`.motion` (van motion,
frames, georeferencing and trajectory errors), :mod:`.raycast` (Open3D ray casting with moving
objects and porous crowns), :mod:`.lidar` (two profile scanners), :mod:`.cameras` (rig,
rendering, shading), :mod:`.noise` (noise strengths, ``--noise`` parser, segmenter model),
:mod:`.presets` (tiny / small / benchmark), :mod:`.campaign` (pure per-strip / per-image units
and the dataset writer), :mod:`.stage` (the stage: :func:`run` with :class:`SimulateOptions`).
"""

from .campaign import setup_campaign, simulate_dataset, simulate_images, simulate_strip
from .noise import NoiseConfig, parse_noise
from .presets import PRESETS, SimConfig, get_preset
from .stage import SimulateOptions, SimulateReport, run, sim_config

__all__ = ["setup_campaign", "simulate_dataset", "simulate_images", "simulate_strip", "NoiseConfig",
           "parse_noise", "PRESETS", "SimConfig", "get_preset", "SimulateOptions", "SimulateReport", "run", "sim_config"]
