"""The pipeline's configuration file (TOML): one table per stage, each with ``enabled``.

:data:`EXAMPLE` is the commented example that ``lt-pipeline --example`` prints; :func:`load_config`
fills in defaults and reports unknown keys with their table, so a typo never passes silently.
"""

from __future__ import annotations

import copy
from pathlib import Path

from ..cleaning.stage import TableOptions
from ..errors import InputError
from ..io.textfiles import load_toml
from ..options import options_to_dict

_TABLE = options_to_dict(TableOptions())   # [clean]'s defaults come from the cleaning stage's options

STAGE_ORDER = ("simulate", "segment", "transfer", "align", "occupancy", "cluster", "evaluate",
               "clean", "evaluate_clean", "export", "render", "report")

DEFAULTS: dict = {
    "out_dir": "pipeline_out",
    "dataset": "",                 # an existing dataset directory; empty when `simulate` makes one
    "seed": 0,
    "execution": {"scheduler": "auto", "workers": 1},
    "simulate": {"enabled": False, "preset": "small", "campaigns": 3, "noise": "all"},
    "segment": {"enabled": False, "model": "auto", "weights": "", "variant": "decoder", "input_size": "",
                "device": "cpu", "batch": 1, "probabilities": False},
    "transfer": {"enabled": True, "occlusion": "raytrace", "voxel_size": 0.10, "tracer": "pyramid", "soft": False,
                 "min_coverage": 0.0,
                 "time_window": 10.0},
    "align": {"enabled": True, "reference": ""},
    "occupancy": {"enabled": True, "voxel_size": 0.05},
    "cluster": {"enabled": True, "k": 32},
    "evaluate": {"enabled": True},
    "clean": {"enabled": True, "apply": "remove-or-flip", "table": True,   # pipeline-only keys, then TableOptions'
              **{k: _TABLE[k] for k in ("neighbourhood", "gt_free", "geometry", "test_size")},
              "n_iter": 8,                 # the pipeline's own default (lt-clean: TableOptions.n_iter)
              **{k: _TABLE[k] for k in ("max_points", "protocol")}},
    "evaluate_clean": {"enabled": True},
    "export": {"enabled": True, "tile_size": 50.0, "formats": ["laz", "npy"], "features": ["intensity"],
               "rgb": "label"},
    "render": {"enabled": True, "width": 960, "height": 600, "backend": "splat"},
    "report": {"enabled": True, "view_points": 60000},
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
model = "auto"                  # auto: from the weights file (ESPNetv2 / ESPNet by its keys, TorchScript, .onnx) |
                                # espnetv2 | espnet | torchscript | onnx | labels (existing label images)
weights = ""                    # e.g. ../shared/data/espnetv2_cityscapes/espnetv2_s_2.0_city_1024x512.pth (ESPNetv2)
variant = "decoder"             # ESPNet weights only: decoder (ESPNet) | encoder (ESPNet-C)
input_size = ""                 # "": the model's default; 1024x512 | native | WxH (lt-segment --input-size)
device = "cpu"
batch = 1
probabilities = false           # also write per-class probabilities (for transfer.soft)

[transfer]                      # pixel labels -> per-point 20-bin histograms
enabled = true
occlusion = "raytrace"          # raytrace | zbuffer | none
voxel_size = 0.10               # metres, the occlusion grid
tracer = "pyramid"              # pyramid (ours) | open3d
soft = false                    # sum probabilities instead of votes
min_coverage = 0.0              # stop the pipeline (exit 2) when less than this share of the points got a label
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
protocol = "both"               # Table 1's test split: spatial (whole tiles along the street) | random
                                # (the paper's 15 % of points; leaks between neighbours) | both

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
view_points = 60000             # points in the interactive 3-D view (a seeded subsample; 0: no view)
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
    if cfg["clean"]["protocol"] not in ("spatial", "random", "both"):
        raise InputError(f"{path}: clean.protocol", f"unknown protocol {cfg['clean']['protocol']!r}",
                         "use spatial, random or both")
    if cfg["clean"]["apply"] not in methods:
        raise InputError(f"{path}: clean.apply", f"unknown method {cfg['clean']['apply']!r}",
                         f"use one of {', '.join(methods)}")
    problems = value_problems(cfg)
    if problems:
        key, msg, fix = problems[0]
        more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
        raise InputError(f"{path}: {key}", msg + more, fix)
    return cfg


def value_problems(cfg: dict) -> list[tuple[str, str, str]]:
    """Every value's range and choice, checked before the first stage runs (a bad ``cluster.k``
    must not wait for the transfer to finish). (key, what, fix) per problem, in file order."""
    from ..simulate.presets import PRESETS
    from ..transfer.core import OCCLUSION_MODES
    from ..transfer.occlusion import TRACERS

    out: list[tuple[str, str, str]] = []

    def need(key: str, ok: bool, what: str, fix: str) -> None:
        if not ok:
            out.append((key, what, fix))

    def positive(key: str, value, integer: bool = False, zero: bool = False) -> None:
        ok = value >= 0 if zero else value > 0
        need(key, ok and value == value and value != float("inf"),
             f"must be {'>= 0' if zero else '> 0'}, got {value!r}",
             f"give a {'whole ' if integer else ''}number {'>= 0' if zero else '> 0'} (see lt-pipeline --example)")

    def choice(key: str, value, options) -> None:
        need(key, value in options, f"unknown value {value!r}", f"use one of {', '.join(map(str, options))}")

    ex, sim, seg, tr = cfg["execution"], cfg["simulate"], cfg["segment"], cfg["transfer"]
    positive("execution.workers", ex["workers"], True)
    need("seed", cfg["seed"] >= 0, f"must be >= 0, got {cfg['seed']}", "give a non-negative integer seed")
    if sim["enabled"]:
        choice("simulate.preset", sim["preset"], tuple(PRESETS))
        positive("simulate.campaigns", sim["campaigns"], True)
    if seg["enabled"]:
        positive("segment.batch", seg["batch"], True)
        choice("segment.variant", seg["variant"], ("decoder", "encoder"))
    choice("transfer.occlusion", tr["occlusion"], OCCLUSION_MODES)
    choice("transfer.tracer", tr["tracer"], TRACERS)
    positive("transfer.voxel_size", tr["voxel_size"])
    need("transfer.min_coverage", 0.0 <= tr["min_coverage"] <= 1.0, f"must lie in 0..1, got {tr['min_coverage']}",
         "give a share of the points, e.g. 0.01")
    positive("occupancy.voxel_size", cfg["occupancy"]["voxel_size"])
    positive("cluster.k", cfg["cluster"]["k"], True)
    cl = cfg["clean"]
    need("clean.test_size", 0.0 < cl["test_size"] < 1.0, f"must lie strictly between 0 and 1, got {cl['test_size']}",
         "give the held-out share, e.g. 0.15")
    positive("clean.n_iter", cl["n_iter"], True, zero=True)
    positive("clean.max_points", cl["max_points"], True)
    positive("export.tile_size", cfg["export"]["tile_size"])
    bad = [f for f in cfg["export"]["formats"] if f not in ("laz", "npy")]
    need("export.formats", not bad and bool(cfg["export"]["formats"]), f"unknown or no formats {bad or '[]'}",
         "use a list of laz and/or npy")
    rd = cfg["render"]
    for k in ("width", "height"):
        need(f"render.{k}", 16 <= rd[k] <= 20000, f"must be 16..20000 px, got {rd[k]}", "give a picture size in pixels")
    choice("render.backend", rd["backend"], ("auto", "splat", "open3d", "filament"))
    return out
