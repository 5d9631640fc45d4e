"""The simulate stage as one library call: :func:`run` with :class:`SimulateOptions`.

    >>> from toolkit.simulate import SimulateOptions
    >>> SimulateOptions().preset, SimulateOptions(preset="small", campaigns=2).campaigns
    ('tiny', 2)

``run(out, SimulateOptions(preset="small", seed=7))`` writes the dataset directory ``out`` (layout in
:mod:`toolkit.simulate.campaign`) and returns a :class:`SimulateReport`; ``lt-simulate`` and the
pipeline's ``[simulate]`` stage are thin faces of it. The same options and seed give the same bytes.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

from ..errors import InputError
from ..io.lock import output_lock
from .campaign import check_output_dir, simulate_dataset
from .noise import parse_noise
from .presets import get_preset, realistic

__all__ = ["SimulateOptions", "SimulateReport", "run", "sim_config"]


@dataclass(frozen=True)
class SimulateOptions:
    """What ``lt-simulate`` can be told about the dataset it writes.

    ``preset`` — tiny | small | demo | benchmark (:data:`toolkit.simulate.PRESETS`); ``seed`` — the
    random seed (>= 0; the same seed gives byte-identical files); ``campaigns`` — number of campaigns
    (None: the preset's; 1..64); ``noise`` — noise sources applied left to right on the preset's strengths,
    e.g. ``none``, ``all``, ``none,label_policy=0.7``, ``capture_time=off,boundary=3`` (see
    :func:`toolkit.simulate.noise.parse_noise`); ``workers`` — processes for strips and image batches
    (0: one per core, at most 4; tiny: 1; any number gives the same files; unused when an executor
    is given); ``realistic`` — façade relief, street furniture, opaque hedges and bushes with relief, bumpy
    gardens, a cambered road with the kerb above its gutter,
    2 cm range noise, mixed points at depth edges (:func:`toolkit.simulate.presets.realistic`).
    """

    preset: str = "tiny"
    seed: int = 0
    campaigns: int | None = None
    noise: str = "all"
    workers: int = 0
    realistic: bool = False


@dataclass(frozen=True)
class SimulateReport:
    """What a simulation wrote: the directory, per campaign its points and images, the time taken."""

    out: str
    campaigns: tuple[dict, ...]
    seconds: float
    noise: str = ""

    @property
    def points(self) -> int:
        return sum(c["points"] for c in self.campaigns)

    @property
    def images(self) -> int:
        return sum(c["images"] for c in self.campaigns)

    def to_dict(self) -> dict:
        """lt-simulate --json's content: out, campaigns (name, points, images), seconds."""
        return {"out": self.out, "campaigns": [dict(c) for c in self.campaigns], "seconds": self.seconds}

    def summary_line(self) -> str:
        return (f"wrote {self.out}: {len(self.campaigns)} campaigns, {self.points:,} points, {self.images} images "
                f"in {self.seconds:.1f} s (noise: {self.noise})")

    def markdown(self) -> str:
        rows = [f"| {c['name']} | {c['points']:,} | {c['images']} |" for c in self.campaigns]
        return "\n".join(["# Simulation", "", self.summary_line() + ".", "", "| campaign | points | images |",
                          "|---|---:|---:|"] + rows + [""])


def _noise(options: SimulateOptions):
    # --noise items apply on top of the preset's own default strengths.
    return parse_noise(options.noise, base=get_preset(options.preset).noise)


def sim_config(options: SimulateOptions):
    """The :class:`~toolkit.simulate.presets.SimConfig` the options describe (checked)."""
    noise = _noise(options)
    if options.seed < 0:
        raise InputError("--seed", f"{options.seed} is negative", "use a seed >= 0")
    if options.workers < 0:
        raise InputError("--workers", f"{options.workers} is negative", "use 0 (automatic) or a positive number")
    cfg = get_preset(options.preset, options.campaigns, noise)
    return realistic(cfg) if options.realistic else cfg


def run(out, options: SimulateOptions | None = None, *, executor=None, overwrite: bool = False,
        creation_date=None) -> SimulateReport:
    """Simulate the campaigns ``options`` describe and write them as the dataset directory ``out``.

    ``out`` must be new or empty unless ``overwrite`` (then an earlier simulation's files are replaced).
    ``executor``: a :class:`toolkit.parallel.Executor` to run the strips and image batches on; None:
    ``options.workers`` local processes. ``creation_date``: the LAS header date of every strip (None:
    each campaign's own simulated day, the same for every run of a seed).
    """
    options = SimulateOptions() if options is None else options
    cfg = sim_config(options)
    # Automatic: one process per core (at most 4); tiny is done before workers would have started.
    workers = options.workers or (1 if options.preset == "tiny" else min(4, os.cpu_count() or 1))
    t0 = time.perf_counter()
    with output_lock(out, "lt-simulate"):
        check_output_dir(out, overwrite)    # under the lock: a second writer hears who holds it, not "not empty"
        summary = simulate_dataset(cfg, options.seed, out, overwrite=overwrite, workers=workers, executor=executor,
                                   creation_date=creation_date)
    return SimulateReport(str(summary["out"]), tuple(summary["campaigns"]), round(time.perf_counter() - t0, 2),
                          _noise(options).describe())
