"""lt-pipeline: one command from campaigns to a clean, evaluated training set.

    lt-pipeline --example > pipeline.toml     # a commented configuration
    lt-pipeline pipeline.toml                 # run (or resume) it
    lt-pipeline pipeline.toml --force clean   # rerun one stage and what depends on it

Stages (each switchable in the config): simulate -> segment -> transfer -> align -> occupancy ->
cluster -> evaluate -> clean -> evaluate_clean -> export -> render -> report. Each writes into
``<out_dir>/NN_<stage>/``; a stage whose inputs and options are unchanged (content hashes) is
skipped, and a run killed at any moment resumes where it stopped (toolkit.pipeline.runner).
A stage that cannot apply to the dataset is skipped with one line saying why (status ``n/a``):
align and occupancy without two campaigns with a trajectory (one campaign, or single frames from
``lt-import``), cluster with fewer distinct vote histograms than k, evaluate and evaluate_clean
without per-point ground truth (evaluate still scores against 3-D boxes when the dataset has them), clean when its method needs ground truth the dataset lacks
(``clean.apply = "confident"`` needs none). A dataset without label images needs ``[segment]``
on; the transfer stage says so in one line. Single-frame datasets are exported one frame per
tile (``frame_<strip>``), in each frame's own sensor coordinates.
Every stage runs the same library code as its own ``lt-<stage>`` command, with the same checks.
This module is the one place that knows both toolkit stages and viz (renders, report).
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path

from toolkit.errors import InputError
from toolkit.io.atomic import write_text_atomic
from toolkit.io.lock import output_lock
from toolkit.io.strips import find_strips
from toolkit.io.textfiles import read_json_or
from toolkit.pipeline import Stage, StageNotApplicable, run_stages
from toolkit.pipeline.config import EXAMPLE, STAGE_ORDER, load_config
from toolkit.pipeline.provenance import provenance
from toolkit.options import options_from_mapping

from ._options import make_parser, run_tool

def build_parser():
    p = make_parser("lt-pipeline", "Run the whole chain from campaigns to a clean, evaluated training set; "
                    "resumable (unchanged stages are skipped).", overwrite=False)
    p.add_argument("config_file", nargs="?", type=Path, help="pipeline TOML (see --example)")
    p.add_argument("--example", action="store_true", help="print a commented example configuration and exit")
    p.add_argument("--force", nargs="*", default=[], choices=STAGE_ORDER, metavar="STAGE",
                   help="rerun these stages even if up to date")
    return p


# -- the stages: each builds its options object and calls one library function ------------------

def _dataset_dir(ctx) -> Path:
    if "segment" in ctx.stage_dirs:
        return ctx.stage_dirs["segment"] / "dataset.toml"
    if "simulate" in ctx.stage_dirs:
        return ctx.stage_dirs["simulate"] / "dataset"
    return Path(ctx.config["dataset"])


def _dataset(ctx):
    from toolkit.dataset import open_dataset

    return open_dataset(_dataset_dir(ctx))


def _strip_fields(points_dir: Path) -> set[str]:
    """Field names of the first strip under a stage's output (all strips of a stage share them)."""
    from toolkit.io.las import LasSource

    for _, strip in find_strips(points_dir):
        src = LasSource(strip)
        return set(src.header.point_format.dimension_names)
    return set()


def _no_truth_reason(ds) -> str:
    boxes = [c.name for c in ds.campaigns if c.boxes_path is not None]
    extra = f"; campaign {boxes[0]!r} has 3-D boxes for lt-evaluate --boxes" if boxes else ""
    return f"no per-point ground truth (no campaign sets ground_truth{extra})"


def _multi_campaign_reason(ds, stage: str) -> str | None:
    """Why align / occupancy cannot apply (None when they can): they compare campaigns of one place."""
    frames = [c.name for c in ds.campaigns if c.is_frames]
    if frames:
        return (f"{stage} needs campaigns with a trajectory; {frames[0]!r} holds single frames, each in its own "
                "sensor coordinates")
    if len(ds.campaigns) < 2:
        return f"{stage} compares campaigns of one place and the dataset has only one ({ds.campaigns[0].name!r})"
    return None


def _append_stage_log(ctx, name: str, options, summary: str) -> None:
    """One call line (the options as JSON) and the stage's summary line in <out>/logs/<name>.log."""
    from toolkit.options import options_to_dict

    _write_stage_log(ctx, name, f"$ toolkit.{name}.run {json.dumps(options_to_dict(options), sort_keys=True)}", summary)


def stage_simulate(ctx) -> dict:
    from toolkit import simulate
    from toolkit.options import options_from_mapping

    table = dict(ctx.options, workers=ctx.config["execution"]["workers"])
    options = options_from_mapping(simulate.SimulateOptions, table, "pipeline [simulate]")
    # No creation_date: the simulator stamps each campaign's own simulated day, the same for every
    # run of a seed, so the pipeline's dataset is byte for byte lt-simulate's.
    report = simulate.run(ctx.out_dir / "dataset", options, executor=_executor(ctx), overwrite=True)
    _append_stage_log(ctx, "simulate", options, report.summary_line())
    return {"dataset": "dataset"}


def stage_segment(ctx) -> dict:
    """Segment every image into this stage's directory, through a derived manifest pointing here."""
    from toolkit import segment
    from toolkit.dataset import open_dataset, write_relocated_manifest
    from toolkit.options import options_from_mapping

    source = ctx.stage_dirs.get("simulate")
    ds = open_dataset(source / "dataset" if source else Path(ctx.config["dataset"]))
    manifest = write_relocated_manifest(ds, ctx.out_dir, labels_dir="labels")
    table = dict(ctx.options)
    if table.get("model") != "espnet":
        table["variant"] = ""      # the pipeline's variant applies to an explicit espnet model only
    options = options_from_mapping(segment.SegmentOptions, table, "pipeline [segment]")
    # Blocks of images on the stage's workers; one GPU is better served by one process.
    executor = _executor(ctx) if options.device == "cpu" else None
    report = segment.run(manifest, options, executor=executor, overwrite=True)
    _append_stage_log(ctx, "segment", options, report.summary())
    if report.failed:
        raise InputError("lt-segment", f"{len(report.failed)} image(s) failed, e.g. {report.failed[0][1]}",
                         f"see {ctx.config['_logs'] / 'segment.log'}")
    return {}


def _check_label_images(ctx) -> None:
    """Without [segment], every listed image needs its label image: say so in one line if not."""
    ds = _dataset(ctx)
    for c in ds.campaigns:
        for im in c.images:
            try:
                label = c.label_path_for(im)
            except InputError:
                label = None
            if label is None or not label.is_file():
                n = sum(1 for cc in ds.campaigns for _ in cc.images)
                raise InputError("pipeline [segment]", f"is off and dataset {ds.name!r} has no label image for "
                                 f"{im.path.name} ({n} images listed)",
                                 "set [segment] enabled = true with your weights (see lt-pipeline --example), or run "
                                 f"lt-segment --dataset {ds.root} first")


def _executor(ctx):
    """The run's executor, or one from the config's [execution] table."""
    from toolkit.parallel import Executor

    ex = ctx.config["execution"]
    return ctx.executor or Executor(ex["scheduler"], ex["workers"])


def _write_stage_log(ctx, name: str, *lines: str) -> None:
    """Append lines to <out>/logs/<name>.log (what a stage called, what it said)."""
    log_dir = ctx.config["_logs"]
    log_dir.mkdir(parents=True, exist_ok=True)
    with open(log_dir / f"{name}.log", "a", encoding="utf-8") as fh:
        fh.writelines(line + "\n" for line in lines)


def stage_transfer(ctx) -> dict:
    from toolkit import transfer
    from toolkit.pipeline.config import TRANSFER_MIN_COVERAGE, transfer_options

    o = ctx.options
    if "segment" not in ctx.stage_dirs:
        _check_label_images(ctx)
    opts = transfer_options(o, "pipeline [transfer]")
    dataset = _dataset_dir(ctx)
    _write_stage_log(ctx, "transfer", f"$ toolkit.transfer.run({str(dataset)!r}, {str(ctx.out_dir)!r}, {opts!r})")
    report = transfer.run(dataset, ctx.out_dir, opts, executor=_executor(ctx), overwrite=True,
                          creation_date=ctx.creation_date,
                          min_coverage=o.get("min_coverage", TRANSFER_MIN_COVERAGE))
    _write_stage_log(ctx, "transfer", report.summary_line())
    return dict(report.total)


def check_align(ctx) -> str | None:
    return _multi_campaign_reason(_dataset(ctx), "alignment")


def check_occupancy(ctx) -> str | None:
    return _multi_campaign_reason(_dataset(ctx), "occupancy")


def check_evaluate(ctx) -> str | None:
    from toolkit.evaluation_boxes import has_boxes

    src = _latest_points(ctx, "cluster", "occupancy", "transfer")
    ds = _dataset(ctx)
    if "gt_label" in _strip_fields(src) or has_boxes(ds):     # boxes: the scorecard (lt-evaluate --boxes)
        return None
    return _no_truth_reason(ds)


def check_clean(ctx) -> str | None:
    src = _latest_points(ctx, "cluster", "occupancy", "transfer")
    apply = ctx.options["apply"]
    if "gt_label" in _strip_fields(src) or apply == "confident":
        return None
    return (f"clean.apply = {apply!r} trains on per-point ground truth and the dataset has none "
            "(clean.apply = \"confident\" needs none)")


def check_evaluate_clean(ctx) -> str | None:
    if "clean" not in ctx.stage_dirs:
        return "the clean stage did not run"
    src = ctx.stage_dirs["clean"] / "points"
    if not src.is_dir():
        return "the clean stage applied no model (clean.apply = \"none\")"
    return None if "gt_label" in _strip_fields(src) else _no_truth_reason(_dataset(ctx))


@contextlib.contextmanager
def _stage_call(ctx, name: str, options):
    """The executor for a stage's library call, with the call and its stdout logged to
    ``<out>/logs/<name>.log``."""
    log_dir = ctx.config["_logs"]
    log_dir.mkdir(parents=True, exist_ok=True)
    ex = _executor(ctx)
    with open(log_dir / f"{name}.log", "a", encoding="utf-8") as fh, contextlib.redirect_stdout(fh):
        print(f"toolkit.{name}.run: {options!r}")
        yield ex


def _stage_options(ctx, cls, name: str):
    from toolkit.options import options_from_mapping

    table = {k: v for k, v in ctx.options.items() if k != "enabled"}
    return options_from_mapping(cls, table, f"pipeline [{name}]")


def stage_align(ctx) -> dict:
    from toolkit import align

    options = _stage_options(ctx, align.AlignOptions, "align")
    with _stage_call(ctx, "align", options) as ex:
        report = align.run([ctx.input_dir("transfer")], ctx.out_dir, options, dataset=_dataset_dir(ctx), executor=ex,
                           overwrite=True, creation_date=ctx.creation_date)
        print(report.outputs["transforms"])
    return {}


def stage_occupancy(ctx) -> dict:
    from toolkit import occupancy

    options = _stage_options(ctx, occupancy.OccupancyOptions, "occupancy")
    transforms = ctx.stage_dirs["align"] / "transforms.json" if "align" in ctx.stage_dirs else None
    with _stage_call(ctx, "occupancy", options) as ex:
        report = occupancy.run([ctx.input_dir("transfer")], ctx.out_dir, options, transforms=transforms, executor=ex,
                               overwrite=True, creation_date=ctx.creation_date)
        print(report.outputs["report"])
    return {}


def _latest_points(ctx, *order: str) -> Path:
    for name in order:
        if name in ctx.stage_dirs:
            return ctx.stage_dirs[name]
    raise InputError("pipeline", f"no point stage ran before this one (needs one of {order})",
                     "enable [transfer] in the config")


def stage_cluster(ctx) -> dict:
    from toolkit import cluster

    src = _latest_points(ctx, "occupancy", "transfer")
    options = _stage_options(ctx, cluster.ClusterOptions, "cluster")   # seed: the config's (build_stages)
    try:
        with _stage_call(ctx, "cluster", options) as ex:
            report = cluster.run([src], ctx.out_dir, options, executor=ex, overwrite=True,
                                 creation_date=ctx.creation_date)
            print(report.summary_line())
    except InputError as exc:
        if "distinct voted histograms" not in exc.what:
            raise
        raise StageNotApplicable(f"{exc.what}; lower cluster.k") from None
    return {}


def _where(ctx, name: str) -> str:
    return f"{ctx.config.get('_config_file', 'pipeline')}: [{name}]"


def _evaluate(ctx, name: str, src: Path, **kw):
    from toolkit import evaluation

    options = options_from_mapping(evaluation.EvaluateOptions, ctx.options, _where(ctx, name))
    _write_stage_log(ctx, "evaluate", f"$ toolkit.evaluation.run({str(src)!r}, {str(ctx.out_dir)!r}, {options!r}"
                     + "".join(f", {k}={str(v)!r}" for k, v in kw.items()) + ")")
    report = evaluation.run(src, ctx.out_dir, options, executor=_executor(ctx), overwrite=True,
                            creation_date=ctx.creation_date, **kw)
    _write_stage_log(ctx, "evaluate", *report.summary_lines())
    return report


def stage_evaluate(ctx) -> dict:
    src = _latest_points(ctx, "cluster", "occupancy", "transfer")
    scorecard = _box_scorecard(ctx)
    if scorecard and "gt_label" not in _strip_fields(src):      # real data with boxes, no per-point truth
        return scorecard
    return {**_summary_of_evaluation(_evaluate(ctx, "evaluate", src)), **scorecard}


def _box_scorecard(ctx) -> dict:
    """The scorecard against 3-D boxes of the transferred strips when the dataset's campaigns name
    boxes (scorecard.json / .md beside evaluation.json); {} otherwise."""
    from toolkit.evaluation_boxes import has_boxes

    if "transfer" not in ctx.stage_dirs or not has_boxes(_dataset(ctx)):
        return {}
    report = _evaluate(ctx, "evaluate", ctx.stage_dirs["transfer"], dataset=_dataset_dir(ctx), boxes=True)
    data = report.results["original"]
    return {"box_coverage": data.coverage, **{f"box_{k}_iou": v.get("iou") for k, v in data.classes.items()}}


def stage_evaluate_clean(ctx) -> dict:
    src = ctx.input_dir("clean") / "points"
    return _summary_of_evaluation(_evaluate(ctx, "evaluate_clean", src))


def _summary_of_evaluation(report) -> dict:
    data = report.results["original"].to_dict()
    keep = ("mean_iou", "best_mean_iou", "points", "removed", "removed_share")
    return {k: data[k] for k in keep if k in data}


def stage_clean(ctx) -> dict:
    """Table 1 over every method (optional), then train the chosen method and apply it to every point
    (toolkit.cleaning.table / train / apply, options from the [clean] table)."""
    from toolkit import cleaning
    from toolkit.options import options_from_mapping
    from toolkit.parallel import Executor

    o, where = ctx.options, "pipeline config: [clean]"
    src = _latest_points(ctx, "cluster", "occupancy", "transfer")
    fields = _strip_fields(src)
    shared = {"seed": ctx.config["seed"], **{k: o[k] for k in ("test_size", "n_iter", "max_points")}}
    log_dir = ctx.config["_logs"]
    log_dir.mkdir(parents=True, exist_ok=True)
    ex = ctx.executor or Executor(ctx.config["execution"]["scheduler"], ctx.config["execution"]["workers"])
    with open(log_dir / "clean.log", "a", encoding="utf-8") as log, contextlib.ExitStack() as stack:
        if ctx.executor is None:
            stack.enter_context(ex)
        if o["table"] and "gt_label" in fields:      # Table 1 scores every method against the truth
            table = options_from_mapping(cleaning.TableOptions, {**shared, "protocol": o.get("protocol", "both"),
                                         **{k: o[k] for k in ("neighbourhood", "gt_free", "geometry")}}, where)
            report = cleaning.table([src], ctx.out_dir / "table", table, executor=ex, overwrite=True)
            log.write("".join(line + "\n" for line in report.lines()))
        if o["apply"] == "none":  # Table 1 only (sample_data/table1.toml): nothing applied to every point
            return {"method": "none"}
        model = ctx.out_dir / "model" / o["apply"].replace("-", "_")
        # The applied model gets the features whose columns the table shows (they raise its IoU most).
        # Not the GT-free one: with shape features it removed 20 % of the demo's points and lost 18
        # points of mIoU (it gains only on strong noise), so it keeps its neighbourhood-only features.
        gt_free = o["apply"] == "confident"
        train = options_from_mapping(cleaning.TrainOptions, {
            **shared, "method": o["apply"], "v_norm": "v_norm" in fields,
            "neighbourhood": o["neighbourhood"] and not gt_free, "geometry": o["geometry"] and not gt_free}, where)
        report = cleaning.train([src], model, train, executor=ex, overwrite=True)
        log.write("".join(line + "\n" for line in report.lines()))
        report = cleaning.apply([src], model, ctx.out_dir / "points", cleaning.ApplyOptions(unknown="keep"),
                                executor=ex, overwrite=True, creation_date=ctx.creation_date)
        log.write("".join(line + "\n" for line in report.lines()))
    return {"method": o["apply"]}


def stage_render(ctx) -> dict:
    """The report's pictures: labelled, clusters, v, before/after cleaning, an overlay, evaluation figures."""
    from dataclasses import replace

    from toolkit.dataset import open_dataset
    from toolkit.options import options_from_mapping
    from viz.render import RenderOptions, run as render_run

    o = ctx.options
    ds_path = _dataset_dir(ctx)
    ds = open_dataset(ds_path)
    campaign = ds.campaigns[0]
    points = _latest_points(ctx, "clean", "cluster", "occupancy", "transfer")
    if "clean" in ctx.stage_dirs and (points / "points").is_dir():
        points = points / "points"
    first = points / campaign.name
    base = options_from_mapping(RenderOptions, {**o, "dataset": str(ds_path), "seed": ctx.config["seed"]},
                                "pipeline [render]")
    chase = replace(base, view="trajectory", campaign=campaign.name)
    if campaign.is_frames:
        # single frames overlap in their sensor coordinates: show the first one, from above
        stem = campaign.strips[0].stem        # .las or .laz: the pipeline's intermediate format
        first = next(p for _, p in find_strips(first) if p.stem == stem)
        chase = base
    made = {}

    def render(name, inputs, options):
        out = ctx.out_dir / f"{name}.png"
        _write_stage_log(ctx, "render", f"$ viz.render.run({[str(i) for i in inputs]!r}, {str(out)!r}, {options!r})")
        report = render_run(inputs, out, options, overwrite=True)
        _write_stage_log(ctx, "render", *report.lines)
        made[name] = f"{name}.png"

    render("labels", [first], replace(chase, color=("label",)))
    names = _strip_fields(first)
    if "cluster" in names:
        render("clusters", [first], replace(chase, color=("cluster",)))
    if "v_norm" in names:
        render("v_norm", [first], replace(chase, color=("v_norm",)))
    if "clean_label" in names:
        render("cleaning", [first], replace(chase, color=("label", "clean", "action"), columns=3))
    if "gt_label" in names:
        render("errors", [first], replace(chase, color=("gt", "error")))
    images = campaign.images
    if images and campaign.is_frames:
        images = [im for im in images if im.time == min(i.time for i in images)]   # the frame drawn above
    if images:
        image = images[len(images) // 2]
        render("overlay", [first], replace(base, overlay=True, image=image.path.stem, color=("label",)))
        made["overlay_image"] = image.path.name
    evaluations = [ctx.stage_dirs[s] / "evaluation.json" for s in ("evaluate", "evaluate_clean")
                   if s in ctx.stage_dirs and (ctx.stage_dirs[s] / "evaluation.json").exists()]
    if evaluations:
        figures = ctx.out_dir / "figures"
        _write_stage_log(ctx, "render", f"$ viz.render.run({[str(e) for e in evaluations]!r}, {str(figures)!r}, "
                         "figures=True)")
        report = render_run(evaluations, figures, RenderOptions(figures=True), overwrite=True)
        _write_stage_log(ctx, "render", *report.lines)
        made["figures"] = "figures"
    return made


def stage_report(ctx) -> dict:
    from viz.pipeline_report import build_report

    html_path, md_path = build_report(ctx.out_dir, ctx.stage_dirs, ctx.config)
    return {"html": html_path.name, "markdown": md_path.name}


def stage_export(ctx) -> dict:
    from toolkit import export

    src = _latest_points(ctx, "clean", "cluster", "occupancy", "transfer")
    if "clean" in ctx.stage_dirs and (src / "points").is_dir():
        src = src / "points"
    frames = all(c.is_frames for c in _dataset(ctx).campaigns)
    options = options_from_mapping(export.ExportOptions, ctx.options, f"{ctx.config.get('_config', 'pipeline')}: "
                                   "[export]", per_strip=frames)
    return export.run(src, ctx.out_dir, options, overwrite=True, creation_date=ctx.creation_date).to_dict()


def _read_json(path: Path, key: str | None = None) -> dict:
    data = read_json_or(path, {})
    if not isinstance(data, dict):
        return {}
    return data.get(key, {}) if key else data


STAGE_FUNCS = {
    "simulate": (stage_simulate, ()),
    "segment": (stage_segment, ("simulate",)),
    "transfer": (stage_transfer, ("simulate", "segment")),
    "align": (stage_align, ("transfer",)),
    "occupancy": (stage_occupancy, ("transfer", "align")),
    "cluster": (stage_cluster, ("occupancy", "transfer")),
    "evaluate": (stage_evaluate, ("cluster", "occupancy", "transfer")),
    "clean": (stage_clean, ("cluster", "occupancy", "transfer")),
    "evaluate_clean": (stage_evaluate_clean, ("clean",)),
    "export": (stage_export, ("clean", "cluster", "occupancy", "transfer")),
    "render": (stage_render, ("simulate", "segment", "transfer", "occupancy", "cluster", "clean", "evaluate",
                              "evaluate_clean")),
    "report": (stage_report, STAGE_ORDER[:-1]),
}


#: Why a stage cannot apply to this run's data (None: it can), asked before it runs.
STAGE_CHECKS = {"align": check_align, "occupancy": check_occupancy, "evaluate": check_evaluate,
                "clean": check_clean, "evaluate_clean": check_evaluate_clean}


#: Stages that write strips, and where (relative to their directory): they write them in the
#: config's ``intermediate`` format — the transfer too (strip_output_path reads the declaration),
#: so only the simulator's / importer's input strips and the export's tiles are LAZ.
POINT_STAGE_DIRS = {"transfer": (".",), "align": (".",), "occupancy": (".",), "cluster": (".",),
                    "clean": ("points",)}


def build_stages(cfg: dict) -> list[Stage]:
    stages = []
    for name in STAGE_ORDER:
        if name not in STAGE_FUNCS:  # keeps the fixed NN_ numbering of the output layout
            stages.append(Stage(name, lambda ctx: {}, enabled=False))
            continue
        func, reads = STAGE_FUNCS[name]
        options = dict(cfg[name])
        enabled = options.pop("enabled", True)
        paths = ()
        if name in ("segment", "transfer") and cfg["dataset"] and not cfg["simulate"]["enabled"]:
            paths = (Path(cfg["dataset"]),)
        if name == "segment" and options.get("weights"):
            paths = paths + (Path(options["weights"]),)
        if name in ("simulate", "cluster"):
            options["seed"] = cfg["seed"]
        points = {"points_format": "." + cfg["intermediate"], "points_dirs": POINT_STAGE_DIRS[name]} \
            if name in POINT_STAGE_DIRS else {}
        stages.append(Stage(name, func, reads_stages=reads, reads_paths=paths, options=options, enabled=enabled,
                            check=STAGE_CHECKS.get(name), **points))
    return stages


def _output_date(out: Path, started: float):
    """The LAS creation date of every file this output directory gets (StageContext.creation_date):
    a user's SOURCE_DATE_EPOCH, else the date of the directory's first run, stamped in
    ``<out>/.run_epoch`` so a run resumed on another day writes the same bytes."""
    import datetime
    import os

    epoch = os.environ.get("SOURCE_DATE_EPOCH", "")
    if not epoch.isdigit():
        stamp = out / ".run_epoch"
        if not stamp.exists():
            write_text_atomic(stamp, str(int(started)))
        epoch = stamp.read_text().strip()
    return datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc).date()


def main(args) -> int:
    if args.example:
        sys.stdout.write(EXAMPLE)
        return 0
    if args.config_file is None:
        raise InputError("lt-pipeline", "no configuration file given", "pass CONFIG (see lt-pipeline --example)")
    cfg = load_config(args.config_file)
    if cfg["dataset"] and not cfg["simulate"]["enabled"]:
        from toolkit.dataset import open_dataset
        open_dataset(cfg["dataset"])     # the manifest's problems before the first stage, not after it
    out = Path(cfg["out_dir"])
    with output_lock(out, "lt-pipeline", where=f"{args.config_file}: out_dir"):
        return _run(args, cfg, out)


def _run(args, cfg: dict, out: Path) -> int:
    cfg["_logs"] = out / "logs"
    cfg["_config_file"] = str(args.config_file)
    started = time.time()
    cfg["_creation_date"] = _output_date(out, started)
    from toolkit.parallel import Executor

    # One executor for the whole run: its Dask cluster starts at the first stage that maps work
    # (none when every stage is up to date) and serves every later stage with warm workers,
    # instead of a cluster (worker start, imports, compiled kernels) per stage.
    ex = cfg["execution"]
    with Executor(ex["scheduler"], ex["workers"], lazy=True, lifetime="lt-pipeline") as executor:
        records = run_stages(build_stages(cfg), out, cfg, executor=executor, force=args.force)
    write_text_atomic(out / "provenance.json", json.dumps(provenance(cfg, records, started), indent=2, default=str))
    for r in records:
        why = f"  ({r.summary['reason']})" if r.status == "n/a" else ""
        print(f"{r.name:<15} {r.status:<8} {r.seconds:8.1f} s  {r.cpu_seconds:8.1f} CPU-s{why}")
    report = out / f"{len(STAGE_ORDER):02d}_report" / "report.html"
    print(f"report: {report}" if report.exists() else f"outputs: {out}")
    if report.with_suffix(".md").exists():
        print(f"Markdown report: {report.with_suffix('.md')}")
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "pipeline")


if __name__ == "__main__":
    raise SystemExit(run())
