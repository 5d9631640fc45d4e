"""``provenance.json``: what made a pipeline output directory — config, versions, timings, hashes."""

from __future__ import annotations

import platform
import time
from importlib import metadata

from .._version import __version__

#: The libraries whose versions a run records (those installed).
LIBRARIES = ("numpy", "scipy", "open3d-cpu", "open3d", "torch", "lightgbm", "laspy", "lazrs", "scikit-learn",
             "opencv-python-headless", "dask", "distributed", "numba")


def provenance(cfg: dict, records, started: float) -> dict:
    """The record of one run: toolkit / Python / library versions, the config (without the
    pipeline's private ``_`` keys), the start time and each stage's status, timings and hashes."""
    versions = {}
    for lib in LIBRARIES:
        try:
            versions[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            pass
    return {
        "toolkit": __version__, "python": platform.python_version(), "platform": platform.platform(),
        "libraries": versions, "config": {k: v for k, v in cfg.items() if not k.startswith("_")},
        "started_unix": round(started, 3), "wall_seconds": round(time.time() - started, 3),
        "stages": [{"stage": r.name, "status": r.status, "seconds": round(r.seconds, 3),
                    "cpu_seconds": round(r.cpu_seconds, 3), "key": r.key,
                    "outputs_hash": r.outputs_hash} for r in records],
    }
