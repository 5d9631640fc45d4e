"""The render stage: pictures of labelled point clouds, off screen, as one library call.

>>> options = RenderOptions(color=["label", "entropy"], backend="splat", width=640)
>>> options.color, options.height
(('label', 'entropy'), None)
>>> report = run(["out/transfer"], "label.png", options)          # doctest: +SKIP

:func:`run` is what ``lt-render`` and the pipeline's render stage call: it collects the inputs
(LAS/LAZ strips or directories, KITTI ``.bin`` / nuScenes ``.pcd.bin`` scans; evaluation.json
files with ``figures``), chooses the view (bird's-eye, the camera of an image, a chase view, an
explicit look-at), colours every panel (one per colour mode, twice with ``compare``), draws photo
overlays, voxel slices, the paper's evaluation figures or times the backends (``benchmark``),
writes the PNG atomically and returns a :class:`RenderReport` whose ``lines`` are what lt-render
prints. :class:`RenderOptions` holds every choice; its defaults are lt-render's. The drawing
primitives (:mod:`viz.drawing`: ``render_points``, ``draw_legend``, ``side_by_side``, ``save_png``,
...) are importable from here too.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.io.lock import output_file_lock, output_lock
from toolkit.progress import log

from .drawing import (BACKENDS, available_backends, benchmark_backends, draw_legend, draw_title,  # noqa: F401
                      render_panel, render_points, save_png, side_by_side)

CLOUD_MODES = ("label", "gt", "clean", "cluster", "v_norm", "intensity", "entropy", "action", "error", "clean_error",
               "rgb")
EXTRA_MODES = ("depth", "occlusion", "residual")
VIEWS = ("birdseye", "exposure", "trajectory", "look-at")

_PATH_FIELDS = ("dataset", "calib", "photo", "transfer_options")
_LIST_FIELDS = ("color", "compare", "reference")


@dataclass(frozen=True)
class RenderOptions:
    """Everything a picture depends on (plain values; paths as strings, lists as tuples).

    color : colour modes, one panel each (:data:`CLOUD_MODES` + :data:`EXTRA_MODES`).
    compare : a second cloud (strips / directories) drawn in its own panels with the same view.
    label_field : label field for the label / error modes (e.g. ``clean_label``).
    view : birdseye | exposure | trajectory | look-at; None: exposure with ``image`` / ``calib``,
        look-at with ``eye``, else birdseye.
    dataset, image, campaign, time : the dataset (for an image's camera, a trajectory), an image
        name or stem of its image list, the campaign (default the first) and a chase view's time [s].
    calib, camera, photo : a real frame's camera instead (KITTI calib .txt or nuScenes calib.json,
        its camera), the photo for ``overlay`` (default: the calibration's image).
    eye, target, fov : "x,y,z" of a look-at view; field of view [deg] of look-at and chase views.
    width, height : picture size [px] (height None: from the view).
    backend : auto | splat | open3d | filament.
    point_size, world_size : point size [px], or [m] (near points bigger; splat backend).
    background : "r,g,b" (None: what suits the colour mode). no_legend, palette (8-bit PNG), columns.
    max_points, seed : a uniform random subset of at most this many points; its seed (and the
        cluster colours').
    overlay, max_depth : draw the points over the photo of ``image``; only points nearer than this [m].
    voxel_size, slice, thickness : a voxel-grid slice ("z=1.5") of this voxel edge and thickness [m].
    transfer_options : ``color = occlusion``: the transfer.json / lt-transfer TOML whose options
        decide (None: the transfer.json beside or above the inputs, else lt-transfer's defaults).
    reference, point_to_point, residual_max : ``color = residual``: the reference cloud, distance to
        its nearest point instead of its local plane, the residual drawn brightest.
    figures : the inputs are evaluation.json files: draw figures 7-13 into the ``out`` directory.
    benchmark : time every backend on this many random points (no inputs, no output).
    """

    color: tuple[str, ...] = ("label",)
    compare: tuple[str, ...] | None = None
    label_field: str = "label"
    view: str | None = None
    dataset: str | None = None
    image: str | None = None
    calib: str | None = None
    camera: str = "CAM_FRONT"
    photo: str | None = None
    campaign: str | None = None
    time: float | None = None
    eye: str | None = None
    target: str | None = None
    fov: float = 60.0
    width: int = 960
    height: int | None = None
    backend: str = "auto"
    point_size: float = 2.0
    world_size: float | None = None
    background: str | None = None
    no_legend: bool = False
    palette: bool = False
    columns: int | None = None
    max_points: int = 5_000_000
    seed: int = 0
    overlay: bool = False
    max_depth: float | None = None
    voxel_size: float = 0.1
    transfer_options: str | None = None
    slice: str | None = None
    thickness: float | None = None
    reference: tuple[str, ...] | None = None
    point_to_point: bool = False
    residual_max: float | None = None
    figures: bool = False
    benchmark: int | None = None

    def __post_init__(self):
        for name in _PATH_FIELDS:
            value = getattr(self, name)
            if value is not None and not isinstance(value, str):
                object.__setattr__(self, name, str(value))
        for name in _LIST_FIELDS:
            value = getattr(self, name)
            if value is not None and not isinstance(value, tuple):
                object.__setattr__(self, name, tuple(str(v) for v in ([value] if isinstance(value, str) else value)))
        if self.view is not None and self.view not in VIEWS:
            raise InputError("--view", f"unknown view {self.view!r}", f"use one of {', '.join(VIEWS)}")


@dataclass(frozen=True)
class RenderReport:
    """What a render wrote: ``lines`` are lt-render's output lines."""

    out: str
    kind: str                       # render | overlay | slice | figures | benchmark
    lines: tuple[str, ...] = ()
    size: tuple[int, int] | None = None
    points: int = 0
    figures: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)
    benchmark: dict | None = None

    def summary_line(self) -> str:
        return "\n".join(self.lines)


def _args(inputs, out, options: RenderOptions, overwrite: bool) -> SimpleNamespace:
    """The options as the attribute bag the drawing helpers read (paths as Paths)."""
    values = {f.name: getattr(options, f.name) for f in dataclasses.fields(options)}
    for name in _PATH_FIELDS:
        if values[name] is not None:
            values[name] = Path(values[name])
    for name in _LIST_FIELDS:
        if values[name] is not None:
            values[name] = list(values[name])
    return SimpleNamespace(**values, inputs=[str(p) for p in (inputs or [])], out=out, overwrite=overwrite)


def run(inputs, out=None, options: RenderOptions | None = None, *, overwrite: bool = False) -> RenderReport:
    """Draw ``inputs`` (strips, directories, scans; evaluation.json files with ``figures``) into
    ``out`` (a .png; a directory with ``figures``; None only with ``benchmark``).

    Without ``overwrite`` an existing output is an :class:`~toolkit.errors.OutputExistsError`
    before any point is read. Bad options raise :class:`~toolkit.errors.InputError`."""
    opts = RenderOptions() if options is None else options
    if not isinstance(opts, RenderOptions):
        raise InputError("options", f"expected RenderOptions, got {type(opts).__name__}",
                         "build them with RenderOptions(...)")
    if isinstance(inputs, (str, Path)):
        inputs = [inputs]
    return _run(_args(inputs, out, opts, overwrite))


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
    from toolkit.transfer import load_options as options_from_file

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

def _figures(args) -> "RenderReport":
    from viz.figures import load_evaluations, paper_figures

    evaluations = load_evaluations(args.inputs)
    with output_lock(args.out, "lt-render --figures"):
        written, skipped = paper_figures(evaluations, args.out, overwrite=args.overwrite)
    lines = [f"{name}: {path}" for name, path in written.items()]
    lines += [f"{name}: skipped ({why})" for name, why in skipped.items()]
    return RenderReport(str(args.out), "figures", tuple(lines), figures={k: str(v) for k, v in written.items()},
                        skipped=dict(skipped))


def _panel(cloud, mode, args, view, title):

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
    img, legend, info = vo.voxel_slice(cloud.xyz, args.voxel_size, axis, lvl, args.thickness, values, labels)
    log.info("slice %s", info)
    return img if args.no_legend else draw_legend(img, legend)


def _run(args) -> RenderReport:

    if args.benchmark is not None:
        import json

        result = benchmark_backends(args.benchmark, args.width if args.width != 960 else 640, args.height or 480)
        return RenderReport("", "benchmark", (json.dumps(result, indent=2),), benchmark=result)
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
        problem = available_backends()[args.backend]
        if problem:
            where, _, rest = problem.partition(": ")
            what, _, fix = rest.partition("; ")
            raise InputError(f"--backend {args.backend}", what, (fix + ", or use --backend splat").lstrip(", "))
    with output_file_lock(out, "lt-render"):
        return _draw(args, out)


def _draw(args, out: Path) -> RenderReport:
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
        image = side_by_side(panels, columns=args.columns)
        save_png(out, image, overwrite=args.overwrite, palette=args.palette)
        return RenderReport(str(out), "slice", (f"wrote {out}",), size=(image.shape[1], image.shape[0]),
                            points=sum(len(c) for _, c in clouds))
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
    points = sum(len(c) for _, c in clouds)
    return RenderReport(str(out), "overlay" if args.overlay else "render",
                        (f"wrote {out} ({image.shape[1]}x{image.shape[0]}, {points:,} points)",),
                        size=(image.shape[1], image.shape[0]), points=points)
