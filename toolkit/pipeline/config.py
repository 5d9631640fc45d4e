"""The pipeline's configuration file (TOML): one table per stage, each with ``enabled``.

:data:`EXAMPLE` is the commented example that ``lt-pipeline --example`` prints; :func:`load_config`
fills in defaults and reports unknown keys with their table, so a typo never passes silently.
"""

from __future__ import annotations

import copy
import inspect
from pathlib import Path

from ..align import AlignOptions
from ..cleaning.stage import TableOptions
from ..cluster import ClusterOptions
from ..errors import InputError
from ..evaluation import EvaluateOptions
from ..export import ExportOptions
from ..io.textfiles import load_toml
from ..occupancy import OccupancyOptions
from ..options import options_from_mapping, options_to_dict
from ..segment.stage import SegmentOptions
from ..simulate.stage import SimulateOptions
from ..transfer.core import TransferOptions
from ..transfer.stage import run as _transfer_run


def _from_options(options, *keys: str) -> dict:
    """A stage table's defaults read from its options dataclass (the one place they live)."""
    values = options_to_dict(options)
    return {k: values[k] for k in keys}


_TABLE = options_to_dict(TableOptions())   # [clean]'s defaults come from the cleaning stage's options

STAGE_ORDER = ("simulate", "segment", "transfer", "align", "occupancy", "cluster", "evaluate",
               "clean", "evaluate_clean", "export", "render", "report")

TRANSFER_MIN_COVERAGE = inspect.signature(_transfer_run).parameters["min_coverage"].default
#: [transfer] keys that are not TransferOptions fields.
TRANSFER_RUN_KEYS = ("enabled", "min_coverage")


def _stage_table(options, pipeline_keys: dict, drop: tuple[str, ...] = ()) -> dict:
    """A stage's config table from its options object: the pipeline-only keys (``enabled``), then every
    option with a value TOML can write (an option whose default is None stays at its default)."""
    return {**pipeline_keys, **{k: v for k, v in options_to_dict(options).items() if v is not None and k not in drop}}


#: The pipeline simulates a small 3-campaign street unless told otherwise; the seed is the top-level
#: ``seed`` and the processes come from [execution].
PIPELINE_SIMULATE = SimulateOptions(preset="small", campaigns=3)

DEFAULTS: dict = {
    "out_dir": "pipeline_out",
    "dataset": "",                 # an existing dataset directory; empty when `simulate` makes one
    "seed": 0,
    # Strips between the stages (occupancy, cluster, clean): "las" (uncompressed, no LAZ coding
    # cost, ~13x the bytes) or "laz"; the export's tiles are LAZ either way, byte for byte the same.
    "intermediate": "las",
    "execution": {"scheduler": "auto", "workers": 1},
    "simulate": _stage_table(PIPELINE_SIMULATE, {"enabled": False}, drop=("seed", "workers")),
    "segment": _stage_table(SegmentOptions(), {"enabled": False}),
    # Every TransferOptions field (the dataclass is the one place its defaults live), plus the
    # run's min_coverage and the pipeline's own `enabled`; time_window = 0 means the whole strip.
    "transfer": {"enabled": True, **options_to_dict(TransferOptions()), "min_coverage": TRANSFER_MIN_COVERAGE},
    # align / occupancy / cluster: every field of the stage's options (defaults from the dataclass);
    # the cluster seed is the top-level one.
    "align": {"enabled": True, **options_to_dict(AlignOptions())},
    "occupancy": {"enabled": True, **options_to_dict(OccupancyOptions())},
    "cluster": {"enabled": True, **{k: v for k, v in options_to_dict(ClusterOptions()).items() if k != "seed"}},
    "evaluate": {"enabled": True, **_from_options(EvaluateOptions(), "unlabelled", "figures")},
    "clean": {"enabled": True, "apply": "remove-or-flip", "table": True,   # pipeline-only keys, then TableOptions'
              **{k: _TABLE[k] for k in ("neighbourhood", "gt_free", "geometry", "test_size")},
              "n_iter": 8,                 # the pipeline's own default (lt-clean: TableOptions.n_iter)
              **{k: _TABLE[k] for k in ("max_points", "protocol")}},
    "evaluate_clean": {"enabled": True, **_from_options(EvaluateOptions(), "unlabelled", "figures")},
    "export": {"enabled": True, **_from_options(ExportOptions(), "tile_size", "formats", "features", "rgb")},
    "render": {"enabled": True, "width": 960, "height": 600, "backend": "splat"},
    "report": {"enabled": True, "view_points": 60000},
}

_EXAMPLE = '''# lt-pipeline configuration. Paths are relative to this file.
out_dir = "pipeline_out"        # every stage writes into out_dir/NN_stage/
dataset = ""                    # an existing dataset (directory with dataset.toml) ...
seed = 0                        # ... or let the simulator make one (enable [simulate])
intermediate = "las"            # strips between the stages: las (uncompressed: faster, ~13x the bytes) | laz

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
variant = ""                    # model = "espnet" only: decoder (ESPNet) | encoder (ESPNet-C) | "": from the weights
input_size = ""                 # "": the model's default; 1024x512 | native | WxH (lt-segment --input-size)
device = "cpu"
batch = 1
probabilities = false           # also write per-class probabilities (for transfer.soft)

@TRANSFER@
[align]                         # ICP of every campaign onto the reference campaign (lt-align's options)
enabled = true
reference = ""                  # campaign name; empty: the first campaign
tile_size = 50.0                # metres; one transform per tile
max_offset = 1.0                # largest offset searched for [m]

[occupancy]                     # in how many campaigns was each voxel seen (lt-occupancy's options)
enabled = true
voxel_size = 0.05
tile_size = 25.0                # metres, a multiple of voxel_size; memory is bounded by one tile

[cluster]                       # k-means on the histograms (paper fig. 4; lt-cluster's options)
enabled = true
k = 32
sample = 200000                 # voted histograms sampled to fit

[evaluate]                      # IoU against ground truth (datasets that have it)
enabled = true
unlabelled = "exclude"          # points without a class vote: exclude (reported) | wrong (counted as misses)
figures = true                  # confusion matrices, distributions and IoU bars as PNG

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
unlabelled = "exclude"
figures = true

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



def _example_line(key: str, value, comment: str) -> str:
    text = f'"{value}"' if isinstance(value, str) else str(value).lower() if isinstance(value, bool) else (
        f"{value:.2f}" if key == "voxel_size" else repr(value))
    return f"{key} = {text}".ljust(32) + f"# {comment}\n"


def _transfer_example() -> str:
    """The [transfer] table of :data:`EXAMPLE`, its values read from :class:`TransferOptions`."""
    d = TransferOptions()
    return ("[transfer]                      # pixel labels -> per-point 20-bin histograms\nenabled = true\n"
            + _example_line("occlusion", d.occlusion, "raytrace | zbuffer | none")
            + _example_line("voxel_size", d.voxel_size, "metres, the occlusion grid")
            + _example_line("tracer", d.tracer, "pyramid (ours) | open3d")
            + _example_line("soft", d.soft, "sum probabilities instead of votes")
            + _example_line("min_coverage", TRANSFER_MIN_COVERAGE,
                            "stop the pipeline (exit 2) when less than this share of the points got a label")
            + _example_line("time_window", d.time_window,
                            "seconds around each exposure (needs gps_time per point); 0: the whole strip")
            + "\n")


EXAMPLE = _EXAMPLE.replace("@TRANSFER@\n", _transfer_example())


def transfer_options(table: dict, where: str = "transfer") -> TransferOptions:
    """The :class:`TransferOptions` of a [transfer] table (pipeline-only keys left out)."""
    from ..transfer.stage import options_from_table

    return options_from_table({k: v for k, v in table.items() if k not in TRANSFER_RUN_KEYS}, where)


def _merge(defaults: dict, given: dict, where: str, problems: list) -> dict:
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        if key not in defaults:
            problems.append((f"{where}{key}", f"unknown key (known: {', '.join(sorted(defaults))})"))
            continue
        if defaults[key] is None:      # an options field whose default is None: its dataclass checks it
            out[key] = value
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
    for key in ("weights", "model_config", "labels_from"):     # [segment]'s paths
        if cfg["segment"][key]:
            cfg["segment"][key] = str((base / cfg["segment"][key]).resolve())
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
    need("execution.scheduler", ex["scheduler"] in ("auto", "sync", "local") or ":" in ex["scheduler"],
         f"unknown value {ex['scheduler']!r}", "use auto, sync, local or host:port of a running Dask scheduler")
    need("seed", cfg["seed"] >= 0, f"must be >= 0, got {cfg['seed']}", "give a non-negative integer seed")
    choice("intermediate", cfg["intermediate"], ("las", "laz"))
    if sim["enabled"]:
        choice("simulate.preset", sim["preset"], tuple(PRESETS))
        positive("simulate.campaigns", sim["campaigns"], True)
    if seg["enabled"]:
        positive("segment.batch", seg["batch"], True)
        choice("segment.variant", seg["variant"], ("", "decoder", "encoder"))
    choice("transfer.occlusion", tr["occlusion"], OCCLUSION_MODES)
    choice("transfer.tracer", tr["tracer"], TRACERS)
    positive("transfer.voxel_size", tr["voxel_size"])
    need("transfer.min_coverage", 0.0 <= tr["min_coverage"] <= 1.0, f"must lie in 0..1, got {tr['min_coverage']}",
         "give a share of the points, e.g. 0.01")
    if not any(key.startswith("transfer.") for key, _, _ in out):
        try:                          # every other field as TransferOptions checks it
            transfer_options(tr)
        except InputError as exc:
            where = str(exc.where)
            key = where.split(": ", 1)[1] if where.startswith("transfer: ") else where.lstrip("-").replace("-", "_")
            out.append((f"transfer.{key}", exc.what, exc.fix or "see lt-transfer --help"))
    positive("occupancy.voxel_size", cfg["occupancy"]["voxel_size"])
    positive("cluster.k", cfg["cluster"]["k"], True)
    for name, cls in (("align", AlignOptions), ("occupancy", OccupancyOptions), ("cluster", ClusterOptions)):
        table = {k: v for k, v in cfg[name].items() if k != "enabled"}
        try:
            opts = options_from_mapping(cls, table, name)
            if name == "occupancy":
                opts.grid               # the tile must be a whole number of voxels
        except InputError as exc:   # "align: support" -> "align.support"; a value check names its option
            key = exc.where.replace(f"{name}: ", f"{name}.", 1) if exc.where.startswith(f"{name}: ") else name
            out.append((key, exc.what, exc.fix))
    cl = cfg["clean"]
    need("clean.test_size", 0.0 < cl["test_size"] < 1.0, f"must lie strictly between 0 and 1, got {cl['test_size']}",
         "give the held-out share, e.g. 0.15")
    positive("clean.n_iter", cl["n_iter"], True, zero=True)
    positive("clean.max_points", cl["max_points"], True)
    for name in ("evaluate", "evaluate_clean"):
        choice(f"{name}.unlabelled", cfg[name]["unlabelled"], ("exclude", "wrong"))
    positive("export.tile_size", cfg["export"]["tile_size"])
    bad = [f for f in cfg["export"]["formats"] if f not in ("laz", "npy")]
    need("export.formats", not bad and bool(cfg["export"]["formats"]), f"unknown or no formats {bad or '[]'}",
         "use a list of laz and/or npy")
    choice("export.rgb", cfg["export"]["rgb"], ("label", "keep", "none"))
    need("export.features", all(isinstance(f, str) for f in cfg["export"]["features"]),
         f"must be a list of point field names, got {cfg['export']['features']!r}", 'e.g. features = ["intensity"]')
    positive("report.view_points", cfg["report"]["view_points"], True, zero=True)
    rd = cfg["render"]
    for k in ("width", "height"):
        need(f"render.{k}", 16 <= rd[k] <= 20000, f"must be 16..20000 px, got {rd[k]}", "give a picture size in pixels")
    choice("render.backend", rd["backend"], ("auto", "splat", "open3d", "filament"))
    return out
