"""The pipeline's configuration file (TOML): one table per stage, each with ``enabled``.

:data:`EXAMPLE` is the commented example that ``lt-pipeline --example`` prints; :func:`load_config`
fills in defaults and reports unknown keys with their table, so a typo never passes silently.
"""

from __future__ import annotations

import copy
from pathlib import Path

from ..errors import InputError
from ..io.textfiles import load_toml

STAGE_ORDER = ("simulate", "segment", "transfer", "align", "occupancy", "cluster", "evaluate",
               "clean", "evaluate_clean", "export", "render", "report")

DEFAULTS: dict = {
    "out_dir": "pipeline_out",
    "dataset": "",                 # an existing dataset directory; empty when `simulate` makes one
    "seed": 0,
    "execution": {"scheduler": "auto", "workers": 1},
    "simulate": {"enabled": False, "preset": "small", "campaigns": 3, "noise": "all"},
    "segment": {"enabled": False, "model": "espnet", "weights": "", "variant": "decoder", "device": "cpu",
                "batch": 1, "probabilities": False},
    "transfer": {"enabled": True, "occlusion": "raytrace", "voxel_size": 0.10, "tracer": "pyramid", "soft": False,
                 "time_window": 10.0},
    "align": {"enabled": True, "reference": ""},
    "occupancy": {"enabled": True, "voxel_size": 0.05},
    "cluster": {"enabled": True, "k": 32},
    "evaluate": {"enabled": True},
    "clean": {"enabled": True, "apply": "remove-or-flip", "table": True, "neighbourhood": True, "gt_free": True,
              "geometry": True, "test_size": 0.15, "n_iter": 8, "max_points": 200000},
    "evaluate_clean": {"enabled": True},
    "export": {"enabled": True, "tile_size": 50.0, "formats": ["laz", "npy"], "features": ["intensity"],
               "rgb": "label"},
    "render": {"enabled": True, "width": 960, "height": 600, "backend": "splat"},
    "report": {"enabled": True},
}

EXAMPLE = '''# lt-pipeline configuration. Paths are relative to this file.
out_dir = "pipeline_out"        # every stage writes into out_dir/NN_stage/
dataset = ""                    # an existing dataset (directory with dataset.toml) ...
seed = 0                        # ... or let the simulator make one (enable [simulate])

[execution]
scheduler = "auto"              # auto | sync | local | tcp://host:8786 (an existing Dask cluster)
workers = 1                     # processes of the embedded cluster

[simulate]                      # a virtual campaign set with exact ground truth
enabled = false
preset = "small"                # tiny | small | benchmark
campaigns = 3
noise = "all"                   # none | all | name=strength,...

[segment]                       # off: use the label images the dataset lists
enabled = false
model = "espnet"                # espnet | torchscript | onnx | labels (existing label images)
weights = ""                    # e.g. ../shared/data/espnet_cityscapes/decoder/espnet_p_2_q_8.pth
variant = "decoder"             # decoder (ESPNet) | encoder (ESPNet-C)
device = "cpu"
batch = 1
probabilities = false           # also write per-class probabilities (for transfer.soft)

[transfer]                      # pixel labels -> per-point 20-bin histograms
enabled = true
occlusion = "raytrace"          # raytrace | zbuffer | none
voxel_size = 0.10               # metres, the occlusion grid
tracer = "pyramid"              # pyramid (ours) | open3d
soft = false                    # sum probabilities instead of votes
time_window = 10.0              # seconds around each exposure (needs gps_time per point); 0: the whole strip

[align]                         # ICP of every campaign onto the reference campaign
enabled = true
reference = ""                  # campaign name; empty: the first campaign

[occupancy]                     # in how many campaigns was each voxel seen
enabled = true
voxel_size = 0.05

[cluster]                       # k-means on the histograms (paper fig. 4)
enabled = true
k = 32

[evaluate]                      # IoU against ground truth (datasets that have it)
enabled = true

[clean]                         # label-noise cleaning, trained on the ground-truth subset
enabled = true
apply = "remove-or-flip"        # the method whose labels go into the training set:
                                # entropy | remove | flip | remove-or-flip | confident (needs no ground truth)
                                # | none (only the table: nothing applied to every point)
table = true                    # also the paper's Table 1 over every method
neighbourhood = true            # neighbourhood features: Table 1's columns and the applied model's
gt_free = true                  # Table 1: the ground-truth-free columns
geometry = true                 # local shape features (with neighbourhood): the +geo columns, the applied model
test_size = 0.15                # held-out share of the ground-truth points
n_iter = 8                      # random-search candidates per learned method (3-fold CV each)
max_points = 200000             # ground-truth points sampled for training

[evaluate_clean]                # IoU again, after cleaning
enabled = true

[export]                        # the training set: tiles as LAZ and as .npy arrays
enabled = true
tile_size = 50.0                # metres
formats = ["laz", "npy"]
features = ["intensity"]
rgb = "label"                   # LAS colour: label (Cityscapes colour of the training label) | keep | none

[render]                        # off-screen pictures for the report
enabled = true
width = 960
height = 600
backend = "splat"               # splat (numpy; byte-identical reruns) | open3d | filament | auto

[report]                        # report.html + report.md
enabled = true
'''


def _merge(defaults: dict, given: dict, where: str, problems: list) -> dict:
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        if key not in defaults:
            problems.append((f"{where}{key}", f"unknown key (known: {', '.join(sorted(defaults))})"))
            continue
        if isinstance(defaults[key], dict):
            if not isinstance(value, dict):
                problems.append((f"{where}{key}", "must be a table"))
                continue
            out[key] = _merge(defaults[key], value, f"{where}{key}.", problems)
        else:
            want = type(defaults[key])
            if want is float and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if not isinstance(value, want) or (want is int and isinstance(value, bool)):
                problems.append((f"{where}{key}", f"expected {want.__name__}, got {value!r}"))
                continue
            out[key] = value
    return out


def load_config(path) -> dict:
    """Read and validate a pipeline config; relative paths resolve against the file's directory."""
    path = Path(path)
    given = load_toml(path, "pipeline config", "write one with `lt-pipeline --example > pipeline.toml`",
                      "fix the syntax (see lt-pipeline --example)")
    problems: list = []
    cfg = _merge(DEFAULTS, given, "", problems)
    if problems:
        key, msg = problems[0]
        more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InputError(f"{path}: {key}", msg + more, "see lt-pipeline --example")
    base = path.parent
    cfg["out_dir"] = str((base / cfg["out_dir"]).resolve())
    if cfg["dataset"]:
        cfg["dataset"] = str((base / cfg["dataset"]).resolve())
    if cfg["segment"]["weights"]:
        cfg["segment"]["weights"] = str((base / cfg["segment"]["weights"]).resolve())
    if not cfg["dataset"] and not cfg["simulate"]["enabled"]:
        raise InputError(f"{path}: dataset", "no dataset given and [simulate] is off",
                         "set dataset = \"DIR\" or enable [simulate]")
    methods = ("entropy", "remove", "flip", "remove-or-flip", "confident", "none")
    if cfg["clean"]["apply"] not in methods:
        raise InputError(f"{path}: clean.apply", f"unknown method {cfg['clean']['apply']!r}",
                         f"use one of {', '.join(methods)}")
    return cfg
