"""lt-render: pictures of labelled point clouds, off screen — renders, photo overlays, voxel slices, figures.

    lt-render out/transfer --color label --out label.png                      # bird's-eye, Cityscapes colours
    lt-render out/cluster --color cluster label --out clusters.png             # two panels side by side
    lt-render out/transfer --compare out/clean --color label --out before_after.png
    lt-render out/transfer --dataset sim/ --image cam_rear_left_000012 --color label --out cam.png
    lt-render out/transfer --dataset sim/ --image cam_rear_left_000012 --overlay --color depth --out overlay.png
    lt-render out/transfer --dataset sim/ --image cam_rear_left_000012 --overlay --color occlusion --out occ.png
    lt-render out/transfer --slice z=1.5 --voxel 0.1 --color label --out slice.png
    lt-render out/evaluate/evaluation.json --figures --out figures/

Inputs: LAS/LAZ strips (files or directories), KITTI ``.bin`` or nuScenes ``.pcd.bin`` scans.
Views: ``--view birdseye`` (default), ``exposure`` (the camera of ``--image``, so the render can
be laid over the photo), ``trajectory`` (chase view at ``--time``), ``look-at`` (``--eye``,
``--target``). Backends: ``--backend auto|splat|open3d|filament``.
"""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.progress import log

from ._options import make_parser, run_tool

CLOUD_MODES = ("label", "gt", "clean", "cluster", "v_norm", "intensity", "entropy", "action", "error", "clean_error",
               "rgb")
EXTRA_MODES = ("depth", "occlusion", "residual")


def build_parser():
    p = make_parser("lt-render", "Render labelled point clouds off screen (no display needed), draw them over "
                    "photos, slice the voxel grid, or draw the paper's evaluation figures.")
    p.add_argument("inputs", nargs="*", help="LAS/LAZ strips or directories; KITTI .bin / nuScenes .pcd.bin scans; "
                   "with --figures: evaluation.json files")
    p.add_argument("--out", default=None, help="output PNG (a directory with --figures); required except with --benchmark")
    p.add_argument("--color", nargs="+", default=["label"], metavar="MODE",
                   help=f"colour mode(s), one panel each: {', '.join(CLOUD_MODES + EXTRA_MODES)}")
    p.add_argument("--compare", nargs="+", default=None, metavar="INPUT",
                   help="a second cloud (e.g. after cleaning) drawn in its own panel(s) with the same view")
    p.add_argument("--label-field", default="label", help="label field for --color label/error (e.g. clean_label)")
    g = p.add_argument_group("view")
    g.add_argument("--view", choices=("birdseye", "exposure", "trajectory", "look-at"), default=None,
                   help="default: exposure with --image, look-at with --eye, else birdseye")
    g.add_argument("--dataset", type=Path, default=None, help="dataset manifest/directory (for --image, --time)")
    g.add_argument("--image", default=None, help="image name or stem from the dataset's image list")
    g.add_argument("--calib", type=Path, default=None,
                   help="real-data camera instead of --image: a KITTI calib/NNNNNN.txt or a nuScenes calib.json")
    g.add_argument("--camera", default="CAM_FRONT", help="camera of a nuScenes calib.json")
    g.add_argument("--photo", type=Path, default=None, help="photo for --overlay (default: the calibration's image)")
    g.add_argument("--campaign", default=None, help="campaign name (for --time; default the first)")
    g.add_argument("--time", type=float, default=None, help="trajectory time [s] of a chase view (default: middle)")
    g.add_argument("--eye", default=None, help="x,y,z of the eye (look-at view)")
    g.add_argument("--target", default=None, help="x,y,z the eye looks at (look-at view)")
    g.add_argument("--fov", type=float, default=60.0, help="field of view [deg] of look-at and chase views")
    g.add_argument("--width", type=int, default=960, help="image width [px]")
    g.add_argument("--height", type=int, default=None, help="image height [px] (default from the view)")
    d = p.add_argument_group("drawing")
    d.add_argument("--backend", choices=("auto", "splat", "open3d", "filament"), default="auto",
                   help="renderer: splat (numpy, always works), open3d (EGL), filament (Vulkan)")
    d.add_argument("--point-size", type=float, default=2.0, help="point size [px]")
    d.add_argument("--world-size", type=float, default=None,
                   help="point size [m] instead: near points drawn bigger (splat backend)")
    d.add_argument("--background", default=None, help="r,g,b background (default suits the colour mode)")
    d.add_argument("--no-legend", action="store_true", help="leave the legend out")
    d.add_argument("--palette", action="store_true", help="write an 8-bit palette PNG (several times smaller; for documents)")
    d.add_argument("--columns", type=int, default=None, help="panels per row")
    d.add_argument("--max-points", type=int, default=5_000_000,
                   help="render a uniform random subset of at most this many points")
    d.add_argument("--seed", type=int, default=0, help="subset sampling and cluster colours")
    o = p.add_argument_group("overlays, slices, figures")
    o.add_argument("--overlay", action="store_true", help="draw the points over the photo of --image")
    o.add_argument("--max-depth", type=float, default=None, help="overlay: only points nearer than this [m]")
    o.add_argument("--voxel", type=float, default=0.1, help="voxel size [m] for --slice")
    o.add_argument("--transfer-options", type=Path, default=None, metavar="FILE",
                   help="--color occlusion: the options the transfer used, a transfer.json or an lt-transfer "
                   "--config TOML (default: the transfer.json beside or above the inputs, else lt-transfer's "
                   "defaults); the decisions are then the transfer's own")
    o.add_argument("--slice", default=None, metavar="AXIS=LEVEL", help="voxel-grid slice, e.g. z=1.5")
    o.add_argument("--thickness", type=float, default=None, help="slice thickness [m] (default one voxel)")
    o.add_argument("--reference", nargs="+", default=None, help="reference cloud for --color residual (ICP check)")
    o.add_argument("--point-to-point", action="store_true",
                   help="--color residual: distance to the nearest reference point instead of to its local plane")
    o.add_argument("--residual-max", type=float, default=None,
                   help="residual [m] drawn brightest (default: the 95th percentile); fix it to compare pictures")
    o.add_argument("--figures", action="store_true", help="inputs are evaluation.json files: draw figures 7-13")
    o.add_argument("--benchmark", type=int, default=None, metavar="N",
                   help="time every backend on N random points (no inputs needed); prints JSON")
    return p


# -- input --------------------------------------------------------------------------------------

def _is_scan(path: Path) -> bool:
    return path.suffix.lower() == ".bin"


def read_scan(path: Path):
    """A KITTI velodyne .bin or a nuScenes .pcd.bin scan as a PointCloud (the toolkit's readers)."""
    if path.name.endswith(".pcd.bin"):
        from toolkit.io.nuscenes import read_sweep
        return read_sweep(path)
    from toolkit.io.kitti import read_velodyne
    return read_velodyne(path)


def load_points(inputs, max_points: int, seed: int, chunk_size: int = 1_000_000, read=None):
    """Every input point, or a uniform random subset of about ``max_points`` (memory bounded).

    ``read(inputs) -> [PointCloud]``: read the inputs whole this way instead (subsampled after)."""
    from toolkit.io.las import LasSource
    from toolkit.io.strips import find_strips
    from toolkit.records import PointCloud

    scans = [Path(p) for p in inputs if _is_scan(Path(p))]
    others = [p for p in inputs if not _is_scan(Path(p))]
    parts = []
    rng = np.random.default_rng(seed)
    if read is not None:
        parts, scans, others = read(inputs), [], []
    for s in scans:
        if not s.is_file():
            raise InputError(s, "not found", "pass a KITTI .bin or nuScenes .pcd.bin file")
        parts.append(read_scan(s))
    if others:
        strips = find_strips(others, "inputs")
        total = sum(LasSource(p).point_count for _, p in strips)
        rate = 1.0 if total <= max_points else max_points / total
        for _, path in strips:
            for chunk in LasSource(path).chunks(chunk_size):
                parts.append(chunk if rate >= 1.0 else chunk[rng.random(len(chunk)) < rate])
    if not parts:
        raise InputError(", ".join(map(str, inputs)), "no points", "pass strips or scans with points")
    names = parts[0].field_names
    if any(p.field_names != names for p in parts[1:]):        # mixed layouts: keep the common fields
        common = [n for n in names if all(n in p for p in parts)]
        parts = [PointCloud(p.data[common].copy()) if p.field_names != tuple(common) else p for p in parts]
    cloud = PointCloud.concatenate(parts)
    if len(cloud) > max_points:
        cloud = cloud[np.sort(rng.choice(len(cloud), max_points, replace=False))]
    if len(cloud) == 0:
        raise InputError(", ".join(map(str, inputs)), "no points", "pass strips or scans with points")
    return cloud


# -- the transfer's occlusion decisions ------------------------------------------------------------
OCCL_ASKED, OCCL_HIDDEN = "_occlusion_asked", "_occlusion_hidden"


def find_transfer_options(args):
    """(TransferOptions, where they came from) for --color occlusion: --transfer-options, else the
    transfer.json beside or above an input directory/strip, else lt-transfer's defaults."""
    from tools.transfer import options_from_file

    if args.transfer_options is not None:
        return options_from_file(args.transfer_options), str(args.transfer_options)
    for inp in args.inputs:
        p = Path(inp).resolve()
        for d in ([p] if p.is_dir() else []) + list(p.parents)[:2]:
            if (d / "transfer.json").is_file():
                return options_from_file(d / "transfer.json"), str(d / "transfer.json")
    from toolkit.transfer.core import TransferOptions
    return TransferOptions(), "lt-transfer's defaults"


def exposure_for(args):
    """(camera at the transfer's image size, pose, exposure time or None, trajectory or None) of
    --image / --calib."""
    if args.calib is not None:
        view, _ = view_from_calib(args.calib, args.camera)
        return view.camera, view.pose, None, None
    from toolkit.dataset import open_dataset
    from viz import views

    ds = open_dataset(args.dataset)
    view, rec = views.from_image(ds, args.image, args.campaign)
    cam = ds.cameras[rec.camera]
    traj = next(c.trajectory for c in ds.campaigns if any(r.path == rec.path for r in c.images))
    return cam, view.pose, rec.time + cam.time_offset, traj


def with_decisions(inputs, args):
    """Each input strip or scan read whole, with the transfer's decisions for --image as two fields.

    Per strip, as the transfer runs (one grid per strip, its origin from the LAS header's minimum,
    the time window around the exposure), through the same function
    (:func:`toolkit.transfer.core.occlusion_decisions`)."""
    from toolkit.io.las import LasSource
    from toolkit.io.strips import find_strips
    from toolkit.transfer.core import occlusion_decisions, scanner_baseline

    opts, where = find_transfer_options(args)
    log.warning("--color occlusion: the transfer's decisions with the options of %s (occlusion %s, far level %d, "
                "margin %.2f m + %.3f x range)", where, opts.occlusion, opts.far_level, opts.margin_m, opts.margin_rel)
    cam, pose, t, traj = exposure_for(args)
    parts = []
    for s in [Path(p) for p in inputs if _is_scan(Path(p))]:
        if not s.is_file():
            raise InputError(s, "not found", "pass a KITTI .bin or nuScenes .pcd.bin file")
        parts.append((read_scan(s), None))
    others = [p for p in inputs if not _is_scan(Path(p))]
    if others:
        for _, path in find_strips(others, "inputs"):
            src = LasSource(path)
            parts.append((src.read(), opts.grid_origin(src.header.mins)))
    out = []
    for cloud, origin in parts:
        times = cloud["gps_time"] if "gps_time" in cloud else None
        window = times
        if times is not None and t is not None and opts.time_window is not None:
            window = times[(times >= t - opts.time_window) & (times <= t + opts.time_window)]
        b = scanner_baseline(pose.t, window, traj)            # as the transfer's driver measures it
        d = occlusion_decisions(cloud.xyz, cam, pose, opts, grid_origin=origin, times=times, exposure_time=t,
                                baseline=b)
        out.append(cloud.with_fields(**{OCCL_ASKED: d.in_image.astype(np.uint8), OCCL_HIDDEN: d.hidden.astype(np.uint8)}))
    return out


# -- views ----------------------------------------------------------------------------------------

#: Largest picture (pixels over all panels) lt-render draws: 100 megapixels, ~1.6 GB of buffers.
MAX_RENDER_PIXELS = 100_000_000


def check_render_size(args) -> None:
    """Refuse sizes whose buffers cannot fit (a MemoryError half way), before any point is read."""
    if args.width < 16 or (args.height is not None and args.height < 16):
        raise InputError("--width/--height", "images must be at least 16 px", "give --width/--height >= 16")
    height = args.height if args.height is not None else args.width
    panels = len(args.color) * (2 if args.compare else 1)
    pixels = args.width * height * panels
    if pixels > MAX_RENDER_PIXELS:
        raise InputError("--width/--height", f"{args.width}x{height} px x {panels} panel(s) = {pixels:,} pixels, more "
                         f"than the {MAX_RENDER_PIXELS:,} a render may have", "give a smaller --width/--height")


def make_view(args, cloud):
    from viz import views

    kind = args.view or ("exposure" if (args.image or args.calib) else "look-at" if args.eye else "birdseye")
    width = args.width
    if width < 16 or (args.height is not None and args.height < 16):
        raise InputError("--width/--height", "images must be at least 16 px", "give --width/--height >= 16")
    record = None
    if kind == "exposure" and args.calib is not None:
        view, photo = view_from_calib(args.calib, args.camera)
        if args.photo is not None:
            photo = args.photo
        if args.width != 960 or args.height is not None:
            view = view.resized(width, args.height or round(view.height * width / view.width))
        return view, (None if photo is None else SimpleNamespace(path=Path(photo)))
    if kind == "exposure":
        if not args.image or args.dataset is None:
            raise InputError("--view exposure", "needs --dataset and --image", "name an image of the dataset")
        from toolkit.dataset import open_dataset
        view, record = views.from_image(open_dataset(args.dataset), args.image, args.campaign)
        if args.width != 960 or args.height is not None:
            h = args.height or round(view.height * width / view.width)
            view = view.resized(width, h)
        return view, record
    if kind == "trajectory":
        if args.dataset is None:
            raise InputError("--view trajectory", "needs --dataset (for the trajectory)", "")
        from toolkit.dataset import open_dataset
        ds = open_dataset(args.dataset)
        camp = ds.campaign(args.campaign) if args.campaign is not None else ds.campaigns[0]
        traj = camp.trajectory
        t = args.time if args.time is not None else 0.5 * (traj.start + traj.end)
        return views.from_trajectory(traj, t, width=width, height=args.height or width * 9 // 16,
                                     fov_deg=args.fov), None
    if kind == "look-at":
        if not (args.eye and args.target):
            raise InputError("--view look-at", "needs --eye and --target", "e.g. --eye 0,-20,10 --target 0,0,0")
        eye = views.parse_vector(args.eye, "--eye")
        target = views.parse_vector(args.target, "--target")
        return views.look_at(eye, target, width=width, height=args.height or width * 9 // 16, fov_deg=args.fov), None
    return views.birds_eye(cloud.xyz, width=width, height=args.height), None


def view_from_calib(path: Path, camera: str):
    """(view, photo path) of a real frame's camera: KITTI calib .txt or nuScenes calib.json."""
    from viz.views import View

    if not path.is_file():
        raise InputError(path, "calibration file not found", "pass a KITTI calib/NNNNNN.txt or a nuScenes calib.json")
    if path.suffix.lower() == ".json":
        from toolkit.geometry.nuscenes import read_calib
        cams = read_calib(path)
        if camera not in cams:
            raise InputError("--camera", f"no camera {camera!r} in {path}", f"use one of {', '.join(cams)}")
        cam = cams[camera]
        return View(cam.camera, cam.pose, camera), cam.image
    from toolkit.geometry.kitti import read_calib
    calib = read_calib(path)
    photo = path.parent.parent / "image_2" / (path.stem + ".png")
    return View(calib.camera, calib.pose, f"kitti {path.stem}"), (photo if photo.is_file() else None)


# -- colours --------------------------------------------------------------------------------------

def colors_for(mode: str, cloud, args, view=None):
    from viz import colors as vc
    from viz import overlay as vo

    if mode in CLOUD_MODES:
        names = None
        if mode == "cluster":
            report = next((Path(p) / "clusters.json" for p in args.inputs if (Path(p) / "clusters.json").is_file()), None)
            names = vc.cluster_names_from_report(report) if report else None
        return vc.colorize(cloud, mode, seed=args.seed, label_field=args.label_field, cluster_names=names)
    if mode == "occlusion":
        if view is None or not (args.image or args.calib) or OCCL_HIDDEN not in cloud:
            raise InputError("--color occlusion", "needs the camera of an image", "add --dataset and --image")
        return vo.occlusion_colors(cloud[OCCL_HIDDEN].astype(bool), cloud[OCCL_ASKED].astype(bool))
    if mode == "residual":
        if not args.reference:
            raise InputError("--color residual", "needs --reference (the cloud aligned to)", "")
        ref = load_points(args.reference, args.max_points, args.seed + 1)
        return vo.residual_colors(vo.icp_residuals(cloud.xyz, ref.xyz, max_distance=1.0,
                                                   to_plane=not args.point_to_point), args.residual_max)
    if mode == "depth":
        raise InputError("--color depth", "is for --overlay only", "add --overlay, or choose another mode")
    raise InputError("--color", f"unknown colour mode {mode!r}", f"use one of {', '.join(CLOUD_MODES + EXTRA_MODES)}")


def _background(args, legend):
    if args.background:
        from viz.views import parse_vector
        return tuple(int(np.clip(v, 0, 255)) for v in parse_vector(args.background, "--background"))
    return legend.background


# -- the kinds of picture ---------------------------------------------------------------------------

def _figures(args) -> int:
    from viz.figures import load_evaluations, paper_figures

    written, skipped = paper_figures(load_evaluations(args.inputs), args.out, overwrite=args.overwrite)
    for name, path in written.items():
        print(f"{name}: {path}")
    for name, why in skipped.items():
        print(f"{name}: skipped ({why})")
    return 0


def _panel(cloud, mode, args, view, title):
    from viz.render import draw_legend, draw_title, render_points

    rgb, legend = colors_for(mode, cloud, args, view)
    t0 = time.perf_counter()
    img = render_points(cloud.xyz, rgb, view, args.backend, args.point_size, args.world_size,
                        background=_background(args, legend))
    log.info("rendered %d points with %s in %.2f s", len(cloud), args.backend, time.perf_counter() - t0)
    if not args.no_legend:
        img = draw_legend(img, legend)
    return draw_title(img, title)


def _overlay_panel(cloud, mode, args, view, record, title):
    from toolkit.io.images import read_rgb
    from viz import overlay as vo
    from viz.render import draw_legend, draw_title

    photo = read_rgb(record.path)
    if photo.shape[:2] != (view.height, view.width):
        import cv2
        photo = cv2.resize(photo, (view.width, view.height), interpolation=cv2.INTER_AREA)
    if mode == "depth":
        out = vo.overlay_on_photo(photo, cloud.xyz, view.camera, view.pose, point_size=int(args.point_size),
                                  max_depth=args.max_depth)
    else:
        rgb, legend = colors_for(mode, cloud, args, view)
        out = vo.overlay_on_photo(photo, cloud.xyz, view.camera, view.pose, rgb, legend,
                                  point_size=int(args.point_size), max_depth=args.max_depth)
    img = out.image if args.no_legend or out.legend is None else draw_legend(out.image, out.legend)
    return draw_title(img, f"{title} ({out.drawn:,} points)")


def _slice(cloud, args):
    from viz import overlay as vo
    from viz.colors import majority_of
    from viz.render import draw_legend

    axis, _, level = args.slice.partition("=")
    axis = axis.strip().lower()
    try:
        lvl = float(level) if level.strip() else None
    except ValueError:
        raise InputError("--slice", f"level {level!r} is not a number", "e.g. --slice z=1.5") from None
    mode = args.color[0]
    labels = values = None
    if mode in ("label", "gt", "clean"):
        field = {"label": None, "gt": "gt_label", "clean": "clean_label"}[mode]
        labels = majority_of(cloud) if field is None else cloud[field] if field in cloud else None
        if labels is None:
            raise InputError(f"--color {mode}", f"the points have no {field!r} field", "")
    elif mode in ("v_norm", "entropy", "intensity") and mode in cloud:
        values = cloud[mode]
    img, legend, info = vo.voxel_slice(cloud.xyz, args.voxel, axis, lvl, args.thickness, values, labels)
    log.info("slice %s", info)
    return img if args.no_legend else draw_legend(img, legend)


def main(args) -> int:
    from viz.render import save_png, side_by_side

    if args.benchmark is not None:
        import json

        from viz.render import benchmark_backends
        print(json.dumps(benchmark_backends(args.benchmark, args.width if args.width != 960 else 640,
                                            args.height or 480), indent=2))
        return 0
    if not args.inputs:
        raise InputError("inputs", "nothing to render", "pass strips, scans or (with --figures) evaluation.json files")
    if args.out is None:
        raise InputError("--out", "no output given", "name the PNG (or the figures directory) with --out")
    if args.figures:
        return _figures(args)
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise InputError("--out", f"{out} is not a .png file", "name the output like picture.png")
    check_writable(out, args.overwrite)
    if args.max_points < 1:
        raise InputError("--max-points", f"must be positive, got {args.max_points}", "give a number of points >= 1")
    check_render_size(args)
    if args.backend in ("open3d", "filament"):
        from viz.render import available_backends
        problem = available_backends()[args.backend]
        if problem:
            where, _, rest = problem.partition(": ")
            what, _, fix = rest.partition("; ")
            raise InputError(f"--backend {args.backend}", what, (fix + ", or use --backend splat").lstrip(", "))
    read = None
    if "occlusion" in args.color and not args.slice:
        if not (args.image or args.calib):
            raise InputError("--color occlusion", "needs the camera of an image", "add --dataset and --image")
        def read(inputs):
            return with_decisions(inputs, args)
    clouds = [("", load_points(args.inputs, args.max_points, args.seed, read=read))]
    if args.compare:
        a, b = Path(args.inputs[0]).resolve(), Path(args.compare[0]).resolve()
        names = (a.name, b.name) if a.name != b.name else (f"{a.parent.name}/{a.name}", f"{b.parent.name}/{b.name}")
        clouds = [(names[0], clouds[0][1]), (names[1], load_points(args.compare, args.max_points, args.seed, read=read))]
    if args.slice:
        panels = [_slice(c, args) for _, c in clouds]
        save_png(out, side_by_side(panels, columns=args.columns), overwrite=args.overwrite, palette=args.palette)
        print(f"wrote {out}")
        return 0
    view, record = make_view(args, clouds[0][1])
    if args.overlay and record is None:
        raise InputError("--overlay", "needs the photo of an image",
                         "add --dataset and --image, or --calib (and --photo)")
    panels = []
    for name, cloud in clouds:
        for mode in args.color:
            title = " · ".join(t for t in (name, mode) if t)
            if args.overlay:
                panels.append(_overlay_panel(cloud, mode, args, view, record, title))
            else:
                panels.append(_panel(cloud, mode, args, view, title))
    image = panels[0] if len(panels) == 1 else side_by_side(panels, columns=args.columns)
    save_png(out, image, overwrite=args.overwrite, palette=args.palette)
    print(f"wrote {out} ({image.shape[1]}x{image.shape[0]}, {sum(len(c) for _, c in clouds):,} points)")
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "render")


if __name__ == "__main__":
    raise SystemExit(run())
