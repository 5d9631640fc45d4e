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

import argparse

from toolkit import transfer
from toolkit.options import default_of
from toolkit.parallel import executor_from_args
from toolkit.progress import log
from toolkit.transfer import TransferOptions, load_options
from toolkit.transfer.core import FILTER_CLASSES, OCCLUSION_MODES
from toolkit.transfer.occlusion import TRACERS
from toolkit.transfer.stage import CoverageError

from ._options import (add_chunk_size, add_dataset, add_execution_options, add_out, make_parser, options_from_args,
                       run_tool)

#: lt-render's name for :func:`toolkit.transfer.load_options` (kept for old callers).
options_from_file = load_options


def _d(name):
    return default_of(TransferOptions, name)


def _objects_choice(text: str):
    """--objects on|off|frames (also true/false, yes/no) to the option's value."""
    value = {"on": True, "true": True, "yes": True, "off": False, "false": False, "no": False,
             "frames": "frames"}.get(str(text).lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected on, off or frames, got {text!r}")
    return value


def build_parser():
    p = make_parser("lt-transfer", "Transfer image labels to the strips' points: per-point 20-bin label histograms, "
                    "majority label, entropy, with occlusion by voxel ray tracing (or a z-buffer).")
    add_dataset(p)
    add_out(p, help="output directory (<out>/<campaign>/<strip>.laz)")
    p.add_argument("--occlusion", choices=OCCLUSION_MODES, default=_d("occlusion"),
                   help="raytrace: voxel ray tracing (the paper); zbuffer: per-image depth buffer; none")
    p.add_argument("--tracer", choices=TRACERS, default=_d("tracer"),
                   help="raytrace implementation: our voxel-pyramid DDA or Open3D RaycastingScene (reference)")
    p.add_argument("--voxel-size", type=float, default=_d("voxel_size"), help="voxel edge [m]")
    p.add_argument("--levels", type=int, default=_d("levels"), help="voxel pyramid levels above the voxels")
    p.add_argument("--margin", type=float, default=_d("margin"), help="segment start pulled back from the point [m] "
                   "(None: 2 voxels)")
    p.add_argument("--margin-rel", type=float, default=_d("margin_rel"), help="plus this fraction of the point's "
                   "range (grazing views)")
    p.add_argument("--far-level", type=int, default=_d("far_level"), help="beyond --near, an occupied cell of this "
                   "pyramid level blocks (closes gaps between scan lines; 0: voxels only)")
    p.add_argument("--near", type=float, default=_d("near"), help="[m] see --far-level")
    p.add_argument("--camera-margin", type=float, default=_d("camera_margin"), help="[m] the traced segment stops "
                   "this far short of the camera (a floor for the margin derived from the scan, --no-ego-margin)")
    p.add_argument("--no-ego-margin", dest="ego_margin", action="store_false", default=_d("ego_margin"),
                   help="use --camera-margin as given; by default a view whose nearest occluders form a body around "
                   "the camera (within 1 m of it, then an empty shell >= 1 m thick within 5 m: the scan holds the "
                   "vehicle, as nuScenes' does) stops its segments just beyond that body; 0 on KITTI and strips")
    p.add_argument("--no-parallax", dest="parallax", action="store_false", default=_d("parallax"),
                   help="use --margin-rel / --near as given; by default each view's margins follow its camera <-> "
                   "scanner distance b (pull-back >= voxel * range / b, coarse level beyond near + cell * range / b): "
                   "unchanged on mobile-mapping strips, voxels only on a single scan with the camera beside the LiDAR")
    p.add_argument("--edge-px", type=int, default=_d("edge_px"), help="silhouette guard: no vote for a point with a "
                   "surface nearer by more than 0.5 m + 10 %% of its depth within this many pixels (segmenter masks "
                   "bleed over silhouettes; 0: off)")
    p.add_argument("--min-confidence", type=float, default=_d("min_confidence"),
                   help="vote filter: drop a view's vote where the segmenter's confidence (largest class probability, "
                   "lt-segment's confidence/<label>.png or the .npy probabilities) is below this, for the classes "
                   "of --filter-classes (0: off; default %(default)s, docs/results/precision_real.md)")
    p.add_argument("--filter-classes", choices=FILTER_CLASSES, default=_d("filter_classes"),
                   help="which votes --min-confidence and --bleed-px filter: things (person, rider, car, truck, bus, train, "
                   "motorcycle, bicycle) or all (default %(default)s)")
    p.add_argument("--bleed-px", type=int, default=_d("bleed_px"),
                   help="label-bleed guard: drop a vote where a point nearer by more than 0.5 m + 10 %% of its depth "
                   "lies within this many pixels with the same label (the point took the label of the object in "
                   "front of it; 0: off; default %(default)s)")
    p.add_argument("--objects", type=_objects_choice, nargs="?", const=True, default=_d("objects"),
                   metavar="on|off|frames",
                   help="object consistency after the transfer: each compact off-ground object whose points mostly "
                   "carry one thing class (car, person, ...) takes it on all its points, stray thing votes on the "
                   "ground are dropped; frames: only for single-scan frame campaigns (lt-import's KITTI / nuScenes), "
                   "whose strips are small (default %(default)s; docs/results/objects_real.md)")
    p.add_argument("--no-objects", dest="objects", action="store_const", const=False,
                   help="the same as --objects off")
    p.add_argument("--objects-evidence", choices=("unfiltered", "votes"), default=_d("objects_evidence"),
                   help="what decides an object: its votes before the confidence filter (unfiltered: a second pass "
                   "without --min-confidence where it dropped votes) or the kept votes (default %(default)s)")
    p.add_argument("--min-depth", type=float, default=_d("min_depth"), help="minimum depth of a vote [m]")
    p.add_argument("--max-range", type=float, default=_d("max_range"), help="maximum depth of a vote [m]")
    p.add_argument("--time-window", type=float, default=_d("time_window"),
                   help="candidate points lie within +- this many seconds of an exposure; 0: the whole strip")
    p.add_argument("--exact-trace", dest="trace_per_voxel", action="store_false", default=_d("trace_per_voxel"),
                   help="trace every point (the reference); by default points are grouped per 40 cm cell and "
                   "only where a cell's extreme points disagree is every point traced (>= 99.9 %% identical "
                   "decisions, ~3x fewer ray steps on dense strips)")
    p.add_argument("--trace-per-voxel", dest="trace_per_voxel", action="store_true",
                   help="probes per cell (the default; kept for old configs)")
    p.add_argument("--trace-group-level", type=int, default=_d("trace_group_level"),
                   help="pyramid level of the probe cells (0: two probes per voxel)")
    p.add_argument("--trace-split-level", type=int, default=_d("trace_split_level"),
                   help="a probe cell whose probes disagree is split down to this level before every point is "
                   "traced (default %(default)s: 20 cm cells)")
    p.add_argument("--trace-group-rel", type=float, default=_d("trace_group_rel"),
                   help="largest probe cell as a share of its distance from the camera (default %(default)s: "
                   "finer cells near the camera, where one cell spans many pixels)")
    p.add_argument("--zbuffer-tolerance", type=float, default=_d("zbuffer_tol"), help="zbuffer: depth tolerance [m]")
    p.add_argument("--soft", action="store_true", default=_d("soft"), help="also sum per-class probabilities "
                   "(<label stem>.npy, float16 H x W x 20) into phist_* fields")
    p.add_argument("--campaign", action="append", default=None, help="only this campaign (name; repeatable)")
    add_chunk_size(p, default=_d("chunk_size"))
    p.add_argument("--images-per-task", type=int, default=0,
                   help="cut each strip into time blocks of at most this many consecutive images, one task each "
                   "(0: only with more workers than strips, then about two tasks per worker, each reading at "
                   "most ~2 M points where the time window allows)")
    p.add_argument("--min-coverage", type=float, default=0.0,
                   help="fail (exit 2) when less than this share (0..1) of all points got a label; the outputs "
                   "are still written, so a pipeline can stop on 'nothing labelled' (e.g. 0.01)")
    add_execution_options(p)
    return p


def main(args) -> int:
    opts = options_from_args(TransferOptions, args, zbuffer_tol=args.zbuffer_tolerance,
                             time_window=args.time_window or None)
    try:
        report = transfer.run(args.dataset, args.out, opts, executor=executor_from_args(args),
                              overwrite=args.overwrite, campaigns=args.campaign,
                              images_per_task=args.images_per_task, min_coverage=args.min_coverage)
    except CoverageError as exc:       # the outputs are written: say what they hold, then fail
        log.warning("%s", exc.report.summary_line())
        raise
    log.warning("%s", report.summary_line())
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "transfer")


if __name__ == "__main__":
    raise SystemExit(run())
