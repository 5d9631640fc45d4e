"""lt-transfer: transfer the segmented images' labels to the LiDAR strips (label histograms).

    lt-transfer --dataset sim/ --out transfer/                         # raytrace, pyramid tracer
    lt-transfer --dataset sim/ --out t_zb/ --occlusion zbuffer
    lt-transfer --dataset sim/ --out t_o3d/ --tracer open3d --voxel-size 0.1 --workers 2
    lt-transfer --dataset sim/ --out t_blk/ --workers 4 --images-per-task 20     # time blocks as tasks

Writes ``<out>/<campaign>/<strip stem>.laz`` (all input fields + hist_road .. hist_void, n_views,
label, entropy, never_seen, campaign_id, gt_label where the dataset has ground truth, phist_* with
--soft) and ``<out>/transfer.json`` / ``transfer.md`` (per strip: points, images used, votes, seen
share, occlusion mode; the accuracy on seen points where ground truth exists; the run's warnings —
timings are logged at -v, never written, so identical runs write identical bytes).

A strip that ends up with no labelled point (or with points of non-finite gps_time) gives a
``warning:`` line that -q does not hide; ``--min-coverage`` turns "too little labelled" into exit 2.

With more workers than strips (or with --images-per-task),
each strip is cut into time blocks of consecutive images that run as separate tasks and are
merged into the strip's file afterwards (toolkit.transfer.strip.run_strips); the outputs are
the same as with one task per strip.
"""

from __future__ import annotations

import json
from pathlib import Path

from toolkit.dataset import open_dataset
from toolkit.errors import InputError, OutputExistsError
from toolkit.io.atomic import write_text_atomic
from toolkit.parallel import executor_from_args
from toolkit.io.lock import output_lock
from toolkit.progress import log, recorded_warnings, reset_warnings, warn
from toolkit.transfer.core import OCCLUSION_MODES, TransferOptions
from toolkit.transfer.occlusion import TRACERS
from toolkit.transfer.strip import check_campaign, check_strip_fields, run_strips, strip_tasks

from ._options import add_execution_options, make_parser, run_tool


def build_parser():
    p = make_parser("lt-transfer", "Transfer image labels to the strips' points: per-point 20-bin label histograms, "
                    "majority label, entropy, with occlusion by voxel ray tracing (or a z-buffer).")
    p.add_argument("--dataset", type=Path, required=True, help="dataset directory or dataset.toml")
    p.add_argument("--out", type=Path, required=True, help="output directory (<out>/<campaign>/<strip>.laz)")
    p.add_argument("--occlusion", choices=OCCLUSION_MODES, default="raytrace",
                   help="raytrace: voxel ray tracing (the paper); zbuffer: per-image depth buffer; none")
    p.add_argument("--tracer", choices=TRACERS, default="pyramid",
                   help="raytrace implementation: our voxel-pyramid DDA or Open3D RaycastingScene (reference)")
    p.add_argument("--voxel-size", type=float, default=0.10, help="voxel edge [m]")
    p.add_argument("--levels", type=int, default=5, help="voxel pyramid levels above the voxels")
    p.add_argument("--margin", type=float, default=None, help="segment start pulled back from the point [m] "
                   "(default: 2 voxels)")
    p.add_argument("--margin-rel", type=float, default=0.03, help="plus this fraction of the point's range "
                   "(grazing views)")
    p.add_argument("--far-level", type=int, default=2, help="beyond --near, an occupied cell of this pyramid "
                   "level blocks (closes gaps between scan lines; 0: voxels only)")
    p.add_argument("--near", type=float, default=2.0, help="[m] see --far-level")
    p.add_argument("--camera-margin", type=float, default=0.0, help="[m] the traced segment stops this far short "
                   "of the camera (when the scan holds the vehicle itself)")
    p.add_argument("--no-parallax", dest="parallax", action="store_false",
                   help="use --margin-rel / --near as given; by default each view's margins follow its camera <-> "
                   "scanner distance b (pull-back >= voxel * range / b, coarse level beyond near + cell * range / b): "
                   "unchanged on mobile-mapping strips, voxels only on a single scan with the camera beside the LiDAR")
    p.add_argument("--edge-px", type=int, default=0, help="silhouette guard: no vote for a point with a surface nearer "
                   "by more than 0.5 m + 10 %% of its depth within this many pixels (segmenter masks bleed over "
                   "silhouettes; 0: off)")
    p.add_argument("--min-depth", type=float, default=0.5, help="minimum depth of a vote [m]")
    p.add_argument("--max-range", type=float, default=80.0, help="maximum depth of a vote [m]")
    p.add_argument("--time-window", type=float, default=10.0,
                   help="candidate points lie within +- this many seconds of an exposure; 0: the whole strip")
    p.add_argument("--exact-trace", dest="trace_per_voxel", action="store_false",
                   help="trace every point (the reference); by default points are grouped per 40 cm cell and "
                   "only where a cell's extreme points disagree is every point traced (>= 99.9 %% identical "
                   "decisions, ~3x fewer ray steps on dense strips)")
    p.add_argument("--trace-per-voxel", dest="trace_per_voxel", action="store_true",
                   help="probes per cell (the default; kept for old configs)")
    p.add_argument("--trace-group-level", type=int, default=2,
                   help="pyramid level of the probe cells (0: two probes per voxel)")
    p.add_argument("--zbuffer-tolerance", type=float, default=0.2, help="zbuffer: depth tolerance [m]")
    p.add_argument("--soft", action="store_true", help="also sum per-class probabilities (<label stem>.npy, "
                   "float16 H x W x 20) into phist_* fields")
    p.add_argument("--campaign", action="append", default=None, help="only this campaign (name; repeatable)")
    p.add_argument("--chunk-size", type=int, default=1_000_000, help="points per read/write block")
    p.add_argument("--images-per-task", type=int, default=0,
                   help="cut each strip into time blocks of at most this many consecutive images, one task each "
                   "(0: only with more workers than strips, then about two tasks per worker, each reading at "
                   "most ~2 M points where the time window allows)")
    p.add_argument("--min-coverage", type=float, default=0.0,
                   help="fail (exit 2) when less than this share (0..1) of all points got a label; the outputs "
                   "are still written, so a pipeline can stop on 'nothing labelled' (e.g. 0.01)")
    add_execution_options(p)
    return p


def options_from_args(args) -> TransferOptions:
    return TransferOptions(occlusion=args.occlusion, tracer=args.tracer, voxel_size=args.voxel_size,
                           levels=args.levels, margin=args.margin, margin_rel=args.margin_rel,
                           far_level=args.far_level, near=args.near, camera_margin=args.camera_margin, min_depth=args.min_depth,
                           max_range=args.max_range, time_window=args.time_window or None,
                           zbuffer_tol=args.zbuffer_tolerance, soft=args.soft, chunk_size=args.chunk_size,
                           trace_per_voxel=args.trace_per_voxel, trace_group_level=args.trace_group_level,
                           parallax=args.parallax, edge_px=args.edge_px)


def options_from_file(path) -> TransferOptions:
    """The options a transfer used: a ``transfer.json`` (its ``options``) or an lt-transfer
    ``--config`` TOML (keys = lt-transfer's long option names, top level or under ``[transfer]``)."""
    from dataclasses import fields

    from toolkit.io.textfiles import load_toml

    from ._options import _config_defaults

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "transfer options file not found", "pass the transfer.json lt-transfer wrote, "
                         "or the TOML config it ran with")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(path, f"not readable JSON ({exc})", "pass the transfer.json lt-transfer wrote") from None
        opts = data.get("options") if isinstance(data, dict) else None
        if not isinstance(opts, dict):
            raise InputError(path, "has no 'options' table", "pass the transfer.json lt-transfer wrote")
        known = {f.name for f in fields(TransferOptions)}
        return TransferOptions(**{k: v for k, v in opts.items() if k in known})
    load_toml(path, "transfer options", "check the --transfer-options path")
    p = build_parser()
    p.set_defaults(**_config_defaults(p, path, "transfer"))
    return options_from_args(p.parse_args(["--dataset", ".", "--out", "."]))


def markdown(report: dict) -> str:
    lines = [f"# lt-transfer: {report['dataset']}", "",
             f"occlusion `{report['options']['occlusion']}`"
             + (f", tracer `{report['options']['tracer']}`" if report['options']['occlusion'] == "raytrace" else "")
             + f", voxel {report['options']['voxel_size']} m", "",
             "| campaign | strip | points | images used | votes | seen | accuracy (seen, gt) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for s in report["strips"]:
        acc = f"{100 * s['gt_accuracy_seen']:.2f} %" if "gt_accuracy_seen" in s else "–"
        lines.append(f"| {s['campaign']} | {s['strip']} | {s['points']:,} | {s['images_used']} | {s['votes']:,} | "
                     f"{100 * s['seen_share']:.1f} % | {acc} |")
    t = report["total"]
    acc = f"{100 * t['gt_accuracy_seen']:.2f} %" if "gt_accuracy_seen" in t else "–"
    lines.append(f"| **all** | | {t['points']:,} | {t['images_used']} | {t['votes']:,} | "
                 f"{100 * t['seen_share']:.1f} % | {acc} |")
    if report.get("warnings"):
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in report["warnings"]]
    return "\n".join(lines) + "\n"


def check_options(args) -> None:
    """Every option's range before any work (config files pass here too)."""
    if args.images_per_task < 0:
        raise InputError("--images-per-task", f"must be >= 0, got {args.images_per_task}",
                         "give a number of images per task, or 0 for the automatic choice")
    if not 0.0 <= args.min_coverage <= 1.0:
        raise InputError("--min-coverage", f"must lie in 0..1, got {args.min_coverage}",
                         "give a share of the points, e.g. 0.01 for 1 %")
    if args.chunk_size < 1:
        raise InputError("--chunk-size", f"must be >= 1, got {args.chunk_size}", "give points per block, e.g. 1000000")


def coverage_warnings(results: list[dict]) -> None:
    """A warning (shown also with -q, recorded in transfer.json) for every strip that kept points unlabelled."""
    for r in results:
        name = f"{r['campaign']}/{r['strip']}"
        if r["points"] == 0:
            warn(f"{name}: the strip has no points")
        elif r["seen"] == 0:
            why = "; ".join(r.get("why_unseen", [])) or "no image saw any of its points"
            warn(f"{name}: no point got a label ({why})")
        if r.get("points_time_not_finite"):
            warn(f"{name}: {r['points_time_not_finite']:,} points have a non-finite gps_time and stay unlabelled")


def main(args) -> int:
    check_options(args)
    opts = options_from_args(args)
    with output_lock(args.out, "lt-transfer"):
        return _main(args, opts)


def _main(args, opts) -> int:
    reset_warnings()
    ds = open_dataset(args.dataset)
    campaigns = ds.campaigns
    if args.campaign:
        campaigns = [ds.campaign(name) for name in args.campaign]
    for c in campaigns:                      # every problem with images, labels, times before any work
        if not check_campaign(ds, c, opts.soft, opts.time_window):
            warn(f"campaign {c.name}: no images listed ({c.images_path}), so its points get no label")
    check_strip_fields(ds, campaigns, opts.time_window)
    keep = {c.index for c in campaigns}
    tasks = [t for t in strip_tasks(ds, args.out, opts, args.overwrite) if t.campaign in keep]
    report_path = args.out / "transfer.json"
    if not args.overwrite:
        for path in [report_path] + [Path(t.out_path) for t in tasks]:
            if path.exists():
                raise OutputExistsError(str(path))
    with executor_from_args(args) as ex:
        results = run_strips(ex, tasks, images_per_task=args.images_per_task or None)
    total = {k: sum(r[k] for r in results) for k in ("points", "images_used", "votes", "seen", "occluded")}
    total["seen_share"] = total["seen"] / total["points"] if total["points"] else 0.0
    gt_n = sum(r.get("gt_points_seen", 0) for r in results)
    if gt_n:
        total["gt_points_seen"] = gt_n
        total["gt_accuracy_seen"] = sum(r["gt_accuracy_seen"] * r["gt_points_seen"] for r in results if "gt_points_seen" in r) / gt_n
    for r in results:     # timings stay out of the output (identical runs, identical bytes); -v logs them
        log.info("%s/%s: %s s", r["campaign"], r["strip"], r.pop("seconds", {}))
    coverage_warnings(results)
    report = {"dataset": str(ds.path), "options": results[0]["options"] if results else vars(opts),
              "strips": results, "total": total, "warnings": recorded_warnings()}
    write_text_atomic(report_path, json.dumps(report, indent=2, default=str) + "\n", overwrite=True)
    write_text_atomic(args.out / "transfer.md", markdown(report), overwrite=True)
    acc = f", accuracy on seen points {100 * total['gt_accuracy_seen']:.2f} %" if gt_n else ""
    log.warning("lt-transfer: %d strips, %d points, %.1f %% seen%s -> %s", len(results), total["points"],
                100 * total["seen_share"], acc, args.out)
    if total["seen_share"] < args.min_coverage:
        raise InputError("--min-coverage", f"only {100 * total['seen_share']:.2f} % of the points got a label, "
                         f"less than the {100 * args.min_coverage:.2f} % asked for (outputs are in {args.out})",
                         "check the warnings above (trajectory, cameras, times), or lower --min-coverage")
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "transfer")


if __name__ == "__main__":
    raise SystemExit(run())
