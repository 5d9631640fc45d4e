"""lt-render: pictures of labelled point clouds, off screen — renders, photo overlays, voxel slices, figures.

    lt-render out/transfer --color label --out label.png                      # bird's-eye, Cityscapes colours
    lt-render out/cluster --color cluster label --out clusters.png             # two panels side by side
    lt-render out/transfer --compare out/clean --color label --out before_after.png
    lt-render out/transfer --dataset sim/ --image cam_rear_left_000012 --color label --out cam.png
    lt-render out/transfer --dataset sim/ --image cam_rear_left_000012 --overlay --color depth --out overlay.png
    lt-render out/transfer --dataset sim/ --image cam_rear_left_000012 --overlay --color occlusion --out occ.png
    lt-render out/transfer --slice z=1.5 --voxel-size 0.1 --color label --out slice.png
    lt-render out/evaluate/evaluation.json --figures --out figures/

Inputs: LAS/LAZ strips (files or directories), KITTI ``.bin`` or nuScenes ``.pcd.bin`` scans.
Views: ``--view birdseye`` (default), ``exposure`` (the camera of ``--image``, so the render can
be laid over the photo), ``trajectory`` (chase view at ``--time``), ``look-at`` (``--eye``,
``--target``). Backends: ``--backend auto|splat|open3d|filament``.
"""

from __future__ import annotations

from pathlib import Path

from toolkit.options import default_of
from viz.render import (CLOUD_MODES, EXTRA_MODES, OCCL_ASKED, OCCL_HIDDEN, VIEWS, RenderOptions,  # noqa: F401
                        find_transfer_options, load_points, read_scan, with_decisions)
from viz.render import run as render

from ._options import add_old_spelling, add_seed, make_parser, options_from_args, run_tool


def _d(name):
    return default_of(RenderOptions, name)


def build_parser():
    p = make_parser("lt-render", "Render labelled point clouds off screen (no display needed), draw them over "
                    "photos, slice the voxel grid, or draw the paper's evaluation figures.")
    p.add_argument("inputs", nargs="*", help="LAS/LAZ strips or directories; KITTI .bin / nuScenes .pcd.bin scans; "
                   "with --figures: evaluation.json files")
    p.add_argument("--in", dest="inputs_in", nargs="+", default=None, metavar="PATH",
                   help="the inputs as an option (the same as the positional inputs, added after them)")
    p.add_argument("--out", default=None, help="output PNG (a directory with --figures); required except with --benchmark")
    p.add_argument("--color", nargs="+", default=list(_d("color")), metavar="MODE",
                   help=f"colour mode(s), one panel each: {', '.join(CLOUD_MODES + EXTRA_MODES)}")
    p.add_argument("--compare", nargs="+", default=_d("compare"), metavar="INPUT",
                   help="a second cloud (e.g. after cleaning) drawn in its own panel(s) with the same view")
    p.add_argument("--label-field", default=_d("label_field"), help="label field for --color label/error (e.g. clean_label)")
    g = p.add_argument_group("view")
    g.add_argument("--view", choices=VIEWS, default=_d("view"),
                   help="None: exposure with --image, look-at with --eye, else birdseye")
    g.add_argument("--dataset", type=Path, default=_d("dataset"), help="dataset manifest/directory (for --image, --time)")
    g.add_argument("--image", default=_d("image"), help="image name or stem from the dataset's image list")
    g.add_argument("--calib", type=Path, default=_d("calib"),
                   help="real-data camera instead of --image: a KITTI calib/NNNNNN.txt or a nuScenes calib.json")
    g.add_argument("--camera", default=_d("camera"), help="camera of a nuScenes calib.json")
    g.add_argument("--photo", type=Path, default=_d("photo"), help="photo for --overlay (None: the calibration's image)")
    g.add_argument("--campaign", default=_d("campaign"), help="campaign name (for --time; None: the first)")
    g.add_argument("--time", type=float, default=_d("time"), help="trajectory time [s] of a chase view (None: middle)")
    g.add_argument("--eye", default=_d("eye"), help="x,y,z of the eye (look-at view)")
    g.add_argument("--target", default=_d("target"), help="x,y,z the eye looks at (look-at view)")
    g.add_argument("--fov", type=float, default=_d("fov"), help="field of view [deg] of look-at and chase views")
    g.add_argument("--width", type=int, default=_d("width"), help="image width [px]")
    g.add_argument("--height", type=int, default=_d("height"), help="image height [px] (None: from the view)")
    d = p.add_argument_group("drawing")
    d.add_argument("--backend", choices=("auto", "splat", "open3d", "filament"), default=_d("backend"),
                   help="renderer: splat (numpy, always works), open3d (EGL), filament (Vulkan)")
    d.add_argument("--point-size", type=float, default=_d("point_size"), help="point size [px]")
    d.add_argument("--world-size", type=float, default=_d("world_size"),
                   help="point size [m] instead: near points drawn bigger (splat backend)")
    d.add_argument("--background", default=_d("background"), help="r,g,b background (None: suits the colour mode)")
    d.add_argument("--no-legend", action="store_true", help="leave the legend out")
    d.add_argument("--palette", action="store_true", help="write an 8-bit palette PNG (several times smaller; for documents)")
    d.add_argument("--columns", type=int, default=_d("columns"), help="panels per row")
    d.add_argument("--max-points", type=int, default=_d("max_points"),
                   help="render a uniform random subset of at most this many points")
    add_seed(p, default=_d("seed"), help="subset sampling and cluster colours")
    o = p.add_argument_group("overlays, slices, figures")
    o.add_argument("--overlay", action="store_true", help="draw the points over the photo of --image")
    o.add_argument("--max-depth", type=float, default=_d("max_depth"), help="overlay: only points nearer than this [m]")
    o.add_argument("--voxel-size", type=float, default=_d("voxel_size"), help="voxel size [m] for --slice")
    add_old_spelling(o, "--voxel", "voxel_size", type=float)
    o.add_argument("--transfer-options", type=Path, default=_d("transfer_options"), metavar="FILE",
                   help="--color occlusion: the options the transfer used, a transfer.json or an lt-transfer "
                   "--config TOML (None: the transfer.json beside or above the inputs, else lt-transfer's "
                   "defaults); the decisions are then the transfer's own")
    o.add_argument("--slice", default=_d("slice"), metavar="AXIS=LEVEL", help="voxel-grid slice, e.g. z=1.5")
    o.add_argument("--thickness", type=float, default=_d("thickness"), help="slice thickness [m] (None: one voxel)")
    o.add_argument("--reference", nargs="+", default=_d("reference"), help="reference cloud for --color residual (ICP check)")
    o.add_argument("--point-to-point", action="store_true",
                   help="--color residual: distance to the nearest reference point instead of to its local plane")
    o.add_argument("--residual-max", type=float, default=_d("residual_max"),
                   help="residual [m] drawn brightest (None: the 95th percentile); fix it to compare pictures")
    o.add_argument("--figures", action="store_true", help="inputs are evaluation.json files: draw figures 7-13")
    o.add_argument("--benchmark", type=int, default=_d("benchmark"), metavar="N",
                   help="time every backend on N random points (no inputs needed); prints JSON")
    return p


def main(args) -> int:
    report = render(list(args.inputs or []) + list(args.inputs_in or []), args.out,
                    options_from_args(RenderOptions, args), overwrite=args.overwrite)
    for line in report.lines:
        print(line)
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "render")


if __name__ == "__main__":
    raise SystemExit(run())
