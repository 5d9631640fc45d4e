"""The dataset driver of the label transfer: one strip of one campaign per task.

:func:`transfer_strip` is a pure function of a small, serialisable :class:`StripTask` (paths,
indices, :class:`~toolkit.transfer.core.TransferOptions`): it writes
``<out>/<campaign>/<strip stem>.laz`` and returns a summary dict, so a tool can map it over
strips in-process or on Dask workers.

Streaming: the strip is read in time order, chunk by chunk. An image is processed as soon as
every point of its time window ``[t - w, t + w]`` has been read; a chunk is written out as soon
as no image still to come can reach it (its last time lies before the next image's window).
Memory is therefore bounded by the points of about one time window plus one chunk, whatever the
strip's length. A strip whose times are not sorted (or not finite) is read whole instead, sorted,
and written back in its own order.

Time blocks (:func:`plan_strip`, :func:`transfer_block`, :func:`merge_blocks`, driven by
:func:`run_strips`): one long strip can keep many workers busy. A plan pass reads only the
strip's times and finds, for every image, the point range ``[lo, hi)`` of its time window; the
images are cut into blocks of consecutive exposures. A block task seeks to the points its images'
windows reach (nothing before, nothing after), runs exactly the per-image work of the streamed
path on them, and writes its votes to a part file (``.npy``, no pickle) in a temporary folder
beside the output; a merge task streams the strip once more, adds the parts' votes (saturating
uint16: a sum of non-negative counts, so the order of the parts does not matter) and writes the
strip — the same fields, byte for byte, as :func:`transfer_strip`. Every image is traced once.
With ``soft`` the float32 probability sums depend on the order of the additions, so blocks then
own disjoint point ranges instead and run every image that reaches them (boundary images run in
two blocks, in exposure order). Strips whose times are unsorted, and ``time_window`` None, keep
one task per strip.

Output fields: everything the input had, ``hist_road`` .. ``hist_void``, ``n_views``, ``label``
(majority, the tie rule of :mod:`toolkit.histogram`), ``entropy``, ``never_seen``,
``campaign_id``; ``gt_label`` when the campaign has ground truth (a field of the strip, or a
directory of LAS files with the strips' names and ``gt_label``, joined 1:1 in point order);
``phist_*`` (float32 summed probabilities) with ``soft``.
"""

from __future__ import annotations

import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset import Campaign, Dataset, ImageRecord, check_frames_window, open_dataset
from ..errors import InputError
from ..histogram import HIST_MAX
from ..io.atomic import TMP_PREFIX, atomic_path
from ..io.images import read_label_image
from ..io.las import LasSource, LasWriter
from ..io.names import check_unique_outputs, safe_component
from ..io.strips import declared_points_format
from ..labels import NUM_BINS, VOID_TRAIN_ID
from ..records import PointCloud
from .core import Blocks, TransferOptions, View, ViewStats, accumulate_range, result_fields, scanner_baseline
from .views import time_slice


@dataclass(frozen=True)
class StripTask:
    manifest: str
    campaign: int
    strip: int
    out_path: str
    options: TransferOptions
    overwrite: bool = False
    creation_date: Any = None    # datetime.date of the LAS header (None: LasWriter's default)


def strip_output_path(out_dir, campaign: Campaign, strip: Path) -> Path:
    """``<out>/<campaign name>/<strip stem>.laz`` (both names checked: one plain path component each);
    ``.las`` where ``out_dir`` declares that format (:func:`toolkit.io.strips.declare_points_format`:
    the pipeline's uncompressed intermediates)."""
    where = f"campaigns[{campaign.index}]"
    folder = safe_component(campaign.name, f"{where}.name", "campaign name")
    stem = safe_component(Path(strip).stem, f"{where}.strips: {Path(strip).name!r}", "strip file name")
    return Path(out_dir) / folder / (stem + (declared_points_format(out_dir) or ".laz"))


def soft_path_for(label_path: Path) -> Path:
    """Per-class probabilities written beside a label PNG: same stem, ``.npy``."""
    return Path(label_path).with_suffix(".npy")


def check_campaign(ds: Dataset, campaign: Campaign, soft: bool = False,
                   time_window=...) -> list[tuple[float, ImageRecord]]:
    """Validate a campaign's images before any work; (effective exposure time, image) sorted by time.

    Refuses, with one line naming the image list row: a camera not in the manifest, an image or
    label file that is missing, an exposure time outside the trajectory; and, when ``time_window``
    is given, a window that would mix the frames of a ``kind = "frames"`` campaign.
    """
    if time_window is not ...:
        check_frames_window(campaign, time_window)
    traj = campaign.trajectory
    out = []
    where_list = campaign.images_path or f"campaigns[{campaign.index}]"
    for im in campaign.images:
        where = f"{where_list} row {im.index + 2}"
        cam = ds.cameras.get(im.camera)
        if cam is None:
            raise InputError(where, f"camera {im.camera!r} is not defined in the manifest",
                             f"use one of {', '.join(sorted(ds.cameras))} or add a [cameras.{im.camera}] table")
        if not im.path.is_file():
            raise InputError(where, f"image {im.path} is listed but missing", "restore the file or drop its row")
        label = campaign.label_path_for(im)
        if not label.is_file():
            raise InputError(where, f"label image {label} not found", "run lt-segment first, or fix labels_dir")
        if soft and not soft_path_for(label).is_file():
            raise InputError(where, f"--soft needs probabilities {soft_path_for(label)}, not found",
                             "run lt-segment with probabilities, or drop --soft")
        t = im.time + cam.time_offset
        if not traj.covers(t)[0]:
            inside = traj.start <= t <= traj.end
            what = (f"falls in a gap of more than {traj.max_gap} s of the trajectory" if inside else
                    f"is outside the trajectory {traj.start:.6f}..{traj.end:.6f} s")
            raise InputError(where, f"exposure time {im.time:.6f} s (+{cam.time_offset} s offset) {what} "
                             f"({campaign.trajectory_path.name})", "use the trajectory of this campaign, or drop the image")
        out.append((t, im))
    out.sort(key=lambda x: x[0])
    return out


def _load_confidence(label_path: Path, cam) -> np.ndarray | None:
    """A view's confidence (uint8, 255 x the largest class probability): ``confidence/<label>.png``
    as lt-segment writes it, else from the ``.npy`` probabilities beside the label, else None."""
    from ..segment.jobs import confidence_image, confidence_path, read_confidence

    path = confidence_path(label_path)
    if path.is_file():
        return read_confidence(path, (cam.width, cam.height))
    if soft_path_for(label_path).is_file():
        return confidence_image(_load_probabilities(label_path, cam))
    return None


def _load_probabilities(label_path: Path, cam) -> np.ndarray:
    """The float (H, W, 20) probabilities beside a label image (memory-mapped), checked."""
    p = soft_path_for(label_path)
    try:
        probs = np.load(p, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(p, f"cannot read probabilities ({exc})", "write a float16 (H, W, 20) .npy") from None
    if probs.shape != (cam.height, cam.width, NUM_BINS) or probs.dtype.kind != "f":
        raise InputError(p, f"probabilities have shape {probs.shape} {probs.dtype}, need "
                         f"({cam.height}, {cam.width}, {NUM_BINS}) float", "write them in bin order at image size")
    return probs


def _load_view(ds: Dataset, campaign: Campaign, im: ImageRecord, soft: bool, confidence: bool = False) -> View:
    """One image as a :class:`View`; ``soft``: with its probabilities; ``confidence``: with its
    confidence image where one exists (:func:`_load_confidence`)."""
    cam = ds.cameras[im.camera]
    label_path = campaign.label_path_for(im)
    bins = read_label_image(label_path, (cam.width, cam.height), ds.label_set)
    probs = _load_probabilities(label_path, cam) if soft else None
    pose = cam.pose_at(campaign.trajectory, im.time)
    conf = _load_confidence(label_path, cam) if confidence else None
    return View(cam, pose, bins, probs, time=im.time + cam.time_offset, name=str(label_path), confidence=conf)


class _Unsorted(Exception):
    """The strip's times are not non-decreasing: fall back to reading it whole."""


class _GroundTruth:
    """Serves ground-truth labels for consecutive blocks of a strip."""

    def __init__(self, campaign: Campaign, strip: Path, n_points: int, fields: tuple[str, ...]):
        self.field = campaign.ground_truth_field
        self.path = campaign.ground_truth_path(strip)
        self._iter = None
        self._buf = np.zeros(0, dtype=np.uint8)
        if self.field is not None and self.field not in fields:
            raise InputError(f"campaigns[{campaign.index}].ground_truth", f"strip {strip.name} has no field "
                             f"{self.field!r} (fields: {', '.join(fields)})", "name an existing field, or remove the key")
        if self.path is not None:
            if not self.path.is_file():
                raise InputError(self.path, f"ground truth for strip {strip.name} not found",
                                 "give every strip a LAS file of the same name in the ground-truth directory")
            src = LasSource(self.path)
            if src.point_count != n_points:
                raise InputError(self.path, f"ground truth has {src.point_count} points, the strip {strip.name} has "
                                 f"{n_points}", "the ground truth must list the strip's points 1:1 in the same order")
            if "gt_label" not in src.extra_names:
                raise InputError(self.path, "no gt_label field", "write the ground truth as an extra field gt_label")
            self._iter = src.chunks()

    @property
    def present(self) -> bool:
        return self.field is not None or self.path is not None

    def take(self, cloud: PointCloud) -> np.ndarray:
        if self.field is not None:
            return self._checked(np.asarray(cloud[self.field]), f"field {self.field!r}")
        n = len(cloud)
        while len(self._buf) < n:
            self._buf = np.concatenate([self._buf, self._checked(next(self._iter)["gt_label"], "gt_label")])
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _checked(self, values: np.ndarray, what: str) -> np.ndarray:
        """Ground truth must be Cityscapes trainIds 0..18 or 255 (void); anything else is refused, not wrapped."""
        ok = (values == VOID_TRAIN_ID) | ((values >= 0) & (values < NUM_BINS - 1))
        if not ok.all():
            bad = np.unique(values[~ok])[:5].tolist()
            raise InputError(self.path or f"ground truth {what}", f"{what} holds {bad}, not trainIds 0..18 or 255 (void)",
                             "convert the ground truth to Cityscapes trainIds (unlabelled points: 255)")
        return values.astype(np.uint8)


class _Window:
    """The points read but not yet written, with their histograms (concatenated, time order)."""

    def __init__(self, soft: bool):
        self.soft = soft
        self.clouds: list[PointCloud] = []
        self.xyz = np.zeros((0, 3))
        self.t = np.zeros(0)
        self.hist = np.zeros((0, NUM_BINS), dtype=np.uint16)
        self.phist = np.zeros((0, NUM_BINS), dtype=np.float32) if soft else None
        self.blocks = Blocks()
        self.peak_points = 0

    def __len__(self) -> int:
        return len(self.t)

    def append(self, cloud: PointCloud) -> None:
        n = len(cloud)
        self.clouds.append(cloud)
        xyz = cloud.xyz
        self.blocks.extend(xyz, len(self.t))
        self.xyz = np.concatenate([self.xyz, xyz])
        self.t = np.concatenate([self.t, cloud["gps_time"]])
        self.hist = np.concatenate([self.hist, np.zeros((n, NUM_BINS), dtype=np.uint16)])
        if self.soft:
            self.phist = np.concatenate([self.phist, np.zeros((n, NUM_BINS), dtype=np.float32)])
        self.peak_points = max(self.peak_points, len(self.t))

    def pop_before(self, t_limit: float):
        """Remove and yield (cloud, hist, phist) of the leading chunks whose last time < t_limit."""
        while self.clouds and (t_limit == np.inf or self.t[len(self.clouds[0]) - 1] < t_limit):
            cloud = self.clouds.pop(0)
            n = len(cloud)
            part = (cloud, self.hist[:n], None if self.phist is None else self.phist[:n])
            self.xyz, self.t, self.hist = self.xyz[n:], self.t[n:], self.hist[n:]
            self.blocks.drop_before(n)
            if self.phist is not None:
                self.phist = self.phist[n:]
            yield part


def _out_chunk(cloud: PointCloud, hist, phist, gt: _GroundTruth, campaign_index: int) -> PointCloud:
    fields = result_fields(np.ascontiguousarray(hist), None if phist is None else np.ascontiguousarray(phist))
    fields["campaign_id"] = np.full(len(cloud), campaign_index, dtype=np.uint16)
    if gt.present:
        fields["gt_label"] = gt.take(cloud)
    return cloud.with_fields(**fields)


class _Tally:
    def __init__(self):
        self.points = 0
        self.seen = 0
        self.gt_points = 0
        self.gt_correct = 0
        self.time_not_finite = 0

    def add(self, chunk: PointCloud) -> None:
        self.points += len(chunk)
        self.time_not_finite += int((~np.isfinite(chunk["gps_time"])).sum())
        seen = chunk["n_views"] > 0
        self.seen += int(seen.sum())
        if "gt_label" in chunk:
            ok = seen & (chunk["gt_label"] != VOID_TRAIN_ID) & (chunk["label"] != VOID_TRAIN_ID)
            self.gt_points += int(ok.sum())
            self.gt_correct += int((chunk["label"][ok] == chunk["gt_label"][ok]).sum())


def _task_strip(task: StripTask):
    """The dataset, campaign and strip path a task names (each worker opens the manifest itself)."""
    ds = open_dataset(task.manifest)
    campaign = ds.campaigns[task.campaign]
    return ds, campaign, campaign.strips[task.strip]


def transfer_strip(task: StripTask) -> dict:
    """Transfer the labels of a campaign's images to one strip and write it (see module docstring)."""
    t_start, c_start = time.perf_counter(), time.process_time()
    opts = task.options
    ds, campaign, strip = _task_strip(task)
    images = check_campaign(ds, campaign, opts.soft, opts.time_window)
    src = LasSource(strip, campaign_id=campaign.index)
    origin = opts.grid_origin(src.header.mins)
    scale = float(np.min(src.header.scales))
    out_path = Path(task.out_path)
    try:
        stats, tally, window_peak, mode = _stream(task, ds, campaign, strip, images, src, origin, scale, out_path)
    except _Unsorted:
        stats, tally, window_peak, mode = _whole(task, ds, campaign, strip, images, src, origin, scale, out_path)
    shutil.rmtree(parts_dir_for(out_path), ignore_errors=True)   # parts of an interrupted block run
    return _summary(campaign, strip, out_path, opts, stats, tally, mode, window_peak,
                    {"total": time.perf_counter() - t_start, "cpu": time.process_time() - c_start})


def _summary(campaign, strip, out_path, opts, stats, tally, mode, window_peak, seconds: dict) -> dict:
    summary = {
        "campaign": campaign.name, "strip": strip.name, "output": str(out_path), "points": tally.points,
        "images_considered": stats["images_considered"], "images_used": stats["images_used"],
        "window": stats["view"].window, "candidates": stats["view"].candidates, "in_image": stats["view"].in_image,
        "occluded": stats["view"].occluded, "votes": stats["view"].votes,
        "seen": tally.seen, "seen_share": tally.seen / tally.points if tally.points else 0.0,
        "occlusion": opts.occlusion, "tracer": opts.tracer if opts.occlusion == "raytrace" else None,
        "mode": mode, "window_peak_points": window_peak, "grid_peak_bytes": stats["view"].grid_bytes,
        "camera_margin_max_m": round(stats["view"].camera_margin, 3),
        "seconds": {**{k: round(v, 4) for k, v in stats["view"].seconds.items()},
                    "labels_io": round(stats["labels_io"], 4), **{k: round(v, 4) for k, v in seconds.items()}},
        "options": asdict(opts),
    }
    if opts.filters_votes:     # the vote filters' share (keys only when a filter is on: old reports unchanged)
        summary["votes_unsure"] = stats["view"].unsure
        summary["votes_bled"] = stats["view"].bled
        summary["views_without_confidence"] = stats["view"].no_confidence
    if tally.time_not_finite:
        summary["points_time_not_finite"] = tally.time_not_finite
    if tally.points and not tally.seen:
        summary["why_unseen"] = [why_unseen(stats)]
    if tally.gt_points:
        summary["gt_points_seen"] = tally.gt_points
        summary["gt_accuracy_seen"] = tally.gt_correct / tally.gt_points
    return summary


def why_unseen(stats: dict) -> str:
    """The stage at which a strip's points fell out of every view (for the warning of a 0 % strip)."""
    v = stats["view"]
    if stats["images_considered"] == 0 or v.window == 0:
        return ("no exposure lies within the time window of the strip's points: its gps_time does not match "
                "the image times (another campaign's trajectory, or times in another epoch)")
    if v.in_image == 0:
        return ("no point projects into any image within the depth limits: the points lie far from the "
                "trajectory, the cameras face away, or the calibration is wrong")
    if v.occluded >= v.in_image:
        return "every point in view was occluded"
    return "no image gave a class vote (label images all void?)"


def check_strip_fields(ds: Dataset, campaigns, time_window=10.0) -> None:
    """Every strip's header before any work: a strip without gps_time cannot be matched to an exposure
    (with ``time_window`` None, ``--time-window 0``, every image votes on the whole strip: no check)."""
    if time_window is None:
        return
    for c in campaigns:
        for j, strip in enumerate(c.strips):
            src = LasSource(strip)
            if "gps_time" not in set(src.header.point_format.dimension_names):
                raise InputError(f"campaigns[{c.index}].strips[{j}] ({strip.name})",
                                 f"point format {src.header.point_format.id} has no gps_time: no point can be "
                                 "matched to an exposure", "export the strip with GPS time (point format 1, 3 or 6-10), or "
                                 "run with --time-window 0 (every image then votes on the whole strip)")


def _relevant(images, t_lo: float, t_hi: float, w: float | None):
    if w is None:
        return images
    return [(t, im) for t, im in images if t + w >= t_lo and t - w <= t_hi]


def _run_image(ds, campaign, im, t, window: _Window, opts, origin, stats, lo_hi=None) -> None:
    lo, hi = time_slice(window.t, t, opts.time_window) if lo_hi is None else lo_hi
    stats["images_considered"] += 1
    if hi <= lo:
        return
    t0 = time.perf_counter()
    view = _load_view(ds, campaign, im, opts.soft, confidence=opts.min_confidence > 0)
    view.baseline = scanner_baseline(view.pose.t, window.t[lo:hi], campaign.trajectory)
    stats["labels_io"] += time.perf_counter() - t0
    st = accumulate_range(window.xyz, lo, hi, window.blocks, view, opts, window.hist, window.phist, origin)
    stats["view"].add(st)
    stats["images_used"] += int(st.votes > 0)


def _new_stats() -> dict:
    return {"images_considered": 0, "images_used": 0, "labels_io": 0.0, "view": ViewStats()}


def _stream(task, ds, campaign, strip, images, src, origin, scale, out_path):
    opts = task.options
    w = opts.time_window
    if w is None:
        raise _Unsorted()          # no time window: every image sees the whole strip
    window = _Window(opts.soft)
    gt = _GroundTruth(campaign, strip, src.point_count, _field_names(src))
    stats, tally = _new_stats(), _Tally()
    queue = list(images)
    last_t = -np.inf
    first = True
    with LasWriter(out_path, overwrite=task.overwrite, offset=src.header.offsets, scale=scale, epsg=ds.epsg,
                   creation_date=task.creation_date) as writer:
        for cloud in src.chunks(opts.chunk_size):
            t = cloud["gps_time"]
            if len(t) and not (np.isfinite(t).all() and t[0] >= last_t and (np.diff(t) >= 0).all()):
                raise _Unsorted()
            if not len(t):
                continue
            if first:
                queue = [(ti, im) for ti, im in queue if ti + w >= t[0]]
                first = False
            last_t = float(t[-1])
            window.append(cloud)
            while queue and queue[0][0] + w < last_t:
                ti, im = queue.pop(0)
                _run_image(ds, campaign, im, ti, window, opts, origin, stats)
            limit = queue[0][0] - w if queue else np.inf
            for part in window.pop_before(limit):
                chunk = _out_chunk(*part, gt, campaign.index)
                writer.write(chunk)
                tally.add(chunk)
        for ti, im in queue:
            if ti - w <= last_t:
                _run_image(ds, campaign, im, ti, window, opts, origin, stats)
        for part in window.pop_before(np.inf):
            chunk = _out_chunk(*part, gt, campaign.index)
            writer.write(chunk)
            tally.add(chunk)
        if writer.count == 0:      # a strip without points still gets every transfer field, empty
            writer.write(_empty_out(src, gt, campaign.index, opts.soft))
    return stats, tally, window.peak_points, "streamed"


def _empty_out(src: LasSource, gt: "_GroundTruth", campaign_index: int, soft: bool) -> PointCloud:
    empty = src.read(max_points=0)
    hist = np.zeros((0, NUM_BINS), np.uint16)
    return _out_chunk(empty, hist, np.zeros((0, NUM_BINS), np.float32) if soft else None, gt, campaign_index)


def _field_names(src: LasSource) -> tuple[str, ...]:
    return tuple(n for n, _ in src._extra_descr()) + ("x", "y", "z", "gps_time", "intensity", "strip_id")


def _whole(task, ds, campaign, strip, images, src, origin, scale, out_path):
    """Fallback: read the whole strip, sort by time, process, write back in the original order."""
    opts = task.options
    cloud = src.read()
    t = cloud["gps_time"]
    order = np.argsort(np.where(np.isfinite(t), t, np.inf), kind="stable")
    window = _Window(opts.soft)
    window.append(cloud[order])
    stats, tally = _new_stats(), _Tally()
    fin = np.isfinite(window.t)
    t_lo = float(window.t[fin].min()) if fin.any() else np.inf
    t_hi = float(window.t[fin].max()) if fin.any() else -np.inf
    n_fin = int(fin.sum())
    if opts.time_window is not None and len(cloud) and not n_fin:
        # Without per-point times no point falls in any exposure's window: say so rather than
        # write a strip without a single vote.
        raise InputError(str(src.path), f"none of its {len(cloud)} points has a finite gps_time, which the time "
                         "window needs", "pass --time-window 0 (every image sees the whole strip; pipeline: "
                         "[transfer] time_window = 0) or write per-point gps_time into the strips")
    for ti, im in _relevant(images, t_lo, t_hi, opts.time_window):
        if opts.time_window is None:
            lo_hi = (0, len(window))
        else:
            lo_hi = time_slice(window.t[:n_fin], ti, opts.time_window)
        _run_image(ds, campaign, im, ti, window, opts, origin, stats, lo_hi)
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    hist = window.hist[inverse]
    phist = None if window.phist is None else window.phist[inverse]
    gt = _GroundTruth(campaign, strip, src.point_count, cloud.field_names)
    with LasWriter(out_path, overwrite=task.overwrite, offset=src.header.offsets, scale=scale, epsg=ds.epsg,
                   creation_date=task.creation_date) as writer:
        for s in range(0, len(cloud), opts.chunk_size):
            e = min(s + opts.chunk_size, len(cloud))
            chunk = _out_chunk(cloud[s:e], hist[s:e],
                               None if phist is None else phist[s:e], gt, campaign.index)
            writer.write(chunk)
            tally.add(chunk)
        if not len(cloud):
            writer.write(_out_chunk(cloud, hist, phist, gt, campaign.index))
    return stats, tally, len(cloud), "whole (times unsorted)" if opts.time_window is not None else "whole (no time window)"


def strip_tasks(ds: Dataset, out_dir, options: TransferOptions, overwrite: bool = False,
                creation_date=None) -> list[StripTask]:
    """One task per (campaign, strip) of a dataset; ``creation_date`` goes into every output's LAS header."""
    tasks, outputs = [], []
    for c in ds.campaigns:
        for j, s in enumerate(c.strips):
            out = strip_output_path(out_dir, c, s)
            outputs.append((f"campaigns[{c.index}].strips[{j}] ({s.name})", out))
            tasks.append(StripTask(str(ds.path), c.index, j, str(out), options, overwrite, creation_date))
    check_unique_outputs(outputs, "give the strips distinct file names, or the campaigns distinct names")
    return tasks


# -- time blocks: one strip on many workers ---------------------------------------------------

#: Points a block task reads at most, where its images allow. Measured: a block reading the
#: small preset's 840 k-point strip peaked ~180 MB above the worker's baseline (coordinates, times,
#: histogram rows, one decoded read chunk, the per-view temporaries), so 2 M points stay at a few
#: hundred MB.
BLOCK_POINTS = 2_000_000


@dataclass(frozen=True)
class BlockTask:
    """One time block of a strip: consecutive images and the points their time windows reach."""

    strip: StripTask
    index: int
    images: tuple[int, ...]      # positions in the campaign's image list, in exposure order
    read: tuple[int, int]        # points [start, stop) of the time-sorted strip that are read
    write: tuple[int, int]       # histogram rows [start, stop) its part holds (inside ``read``)
    parts_dir: str


@dataclass(frozen=True)
class StripPlan:
    """How one strip runs: as ``blocks``, or (none) as one :func:`transfer_strip` task, and why."""

    task: StripTask
    blocks: tuple[BlockTask, ...] = ()
    reason: str = ""
    points: int = 0
    seconds: float = 0.0
    cpu: float = 0.0             # process CPU seconds of the plan pass (all threads)

    @property
    def parts_dir(self) -> Path:
        return parts_dir_for(self.task.out_path)


@dataclass(frozen=True)
class MergeTask:
    plan: StripPlan
    parts: tuple[dict, ...]      # the strip's block summaries (:func:`transfer_block`), in block order


def parts_dir_for(out_path) -> Path:
    """The temporary folder of a strip's part files, beside its output (hidden, skipped by find_strips)."""
    out_path = Path(out_path)
    return out_path.with_name(f"{TMP_PREFIX}{out_path.stem}.parts")


def _image_groups(lo: np.ndarray, hi: np.ndarray, images_per_task: int | None, blocks: int,
                  max_points: int) -> list[np.ndarray]:
    """Consecutive image groups: at least ``blocks`` of them (and at most ``images_per_task``
    images each), equal in image count; a group whose windows span more than ``max_points``
    points is halved until it fits or holds one image."""
    m = len(lo)
    if m == 0:
        return []
    k = max(1, int(blocks))
    if images_per_task:
        k = max(k, math.ceil(m / int(images_per_task)))
    cuts = np.linspace(0, m, min(k, m) + 1).round().astype(np.int64)

    def fit(g: np.ndarray) -> list[np.ndarray]:
        if len(g) > 1 and int(hi[g].max() - lo[g].min()) > max_points:
            h = len(g) // 2
            return fit(g[:h]) + fit(g[h:])
        return [g]

    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        out += fit(np.arange(a, b))
    return out


def plan_strip(task: StripTask, images_per_task: int | None = None, blocks: int = 1,
               max_points: int = BLOCK_POINTS) -> StripPlan:
    """Cut a strip into time blocks (see the module docstring); reads the strip's times once.

    Each image's window ``[t - w, t + w]`` becomes the point range ``[lo, hi)`` that
    ``time_slice`` would give on the whole strip (counts of earlier points summed over chunks,
    so exactly the same indices). No blocks (one task) without a time window, for unsorted or
    non-finite times, or where one block is all there is.
    """
    t_start, c_start = time.perf_counter(), time.process_time()
    opts = task.options
    if opts.time_window is None:
        return StripPlan(task, reason="no time window: every image sees the whole strip")
    if not images_per_task and blocks <= 1:
        return StripPlan(task, reason="one block")
    ds, campaign, strip = _task_strip(task)
    images = check_campaign(ds, campaign, opts.soft, opts.time_window)
    w = opts.time_window
    t_img = np.array([t for t, _ in images], dtype=np.float64)
    lo = np.zeros(len(images), dtype=np.int64)
    hi = np.zeros(len(images), dtype=np.int64)
    last, n = -np.inf, 0
    for _, t in LasSource(strip).coordinates(opts.chunk_size, xyz=False):
        if not len(t):
            continue
        if not (np.isfinite(t).all() and t[0] >= last and (np.diff(t) >= 0).all()):
            return StripPlan(task, reason="times unsorted: read whole", seconds=time.perf_counter() - t_start)
        lo += np.searchsorted(t, t_img - w, side="left")
        hi += np.searchsorted(t, t_img + w, side="right")
        last, n = float(t[-1]), n + len(t)
    use = np.flatnonzero(hi > lo)               # images whose window holds points at all
    groups = [use[g] for g in _image_groups(lo[use], hi[use], images_per_task, blocks, max_points)]
    if len(groups) <= 1:
        return StripPlan(task, reason="one block", points=n, seconds=time.perf_counter() - t_start)
    position = {id(im): k for k, im in enumerate(campaign.images)}
    rows = np.array([position[id(im)] for _, im in images], dtype=np.int64)
    parts = parts_dir_for(task.out_path)
    shutil.rmtree(parts, ignore_errors=True)     # a stale folder of an interrupted run is ours
    parts.mkdir(parents=True, exist_ok=True)
    out = []
    if not opts.soft:
        # Blocks of images; each block's part covers its images' windows; parts overlap and add.
        for g in groups:
            read = (int(lo[g].min()), int(hi[g].max()))
            out.append(BlockTask(task, len(out), tuple(int(r) for r in rows[g]), read, read, str(parts)))
    else:
        # Blocks own disjoint point ranges and run every image reaching them, in exposure order:
        # float sums then add up in the same order as in one task.
        starts = [0] + [int(lo[g[0]]) for g in groups[1:]] + [n]
        for s, e in zip(starts[:-1], starts[1:]):
            sel = use[(hi[use] > s) & (lo[use] < e)]
            if e <= s or not len(sel):
                continue                        # rows no image reaches stay zero in the merge
            read = (min(int(lo[sel].min()), s), max(int(hi[sel].max()), e))
            out.append(BlockTask(task, len(out), tuple(int(r) for r in rows[sel]), read, (s, e), str(parts)))
    return StripPlan(task, tuple(out), f"{len(out)} blocks", n, time.perf_counter() - t_start,
                     time.process_time() - c_start)


class _Points:
    """The points a block reads, shaped like the streamed path's window for :func:`_run_image`."""

    def __init__(self, xyz: np.ndarray, t: np.ndarray, soft: bool):
        self.xyz, self.t = xyz, t
        self.blocks = Blocks(xyz)
        self.hist = np.zeros((len(t), NUM_BINS), dtype=np.uint16)
        self.phist = np.zeros((len(t), NUM_BINS), dtype=np.float32) if soft else None


def _save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path, overwrite=True) as tmp:    # a retried task replaces its part whole
        np.save(tmp, np.ascontiguousarray(array), allow_pickle=False)


def transfer_block(block: BlockTask) -> dict:
    """Run one block's images on the points it reads; write its votes as part files; a summary."""
    t_start, c_start = time.perf_counter(), time.process_time()
    task = block.strip
    opts = task.options
    ds, campaign, strip = _task_strip(task)
    src = LasSource(strip, campaign_id=campaign.index)
    origin = opts.grid_origin(src.header.mins)
    r0, r1 = block.read
    xyz, times = [], []
    for pts, t in src.coordinates(opts.chunk_size, r0, r1):      # only where and when: LAZ decodes less
        xyz.append(pts)
        times.append(t)
    t = np.concatenate(times) if times else np.zeros(0)
    if len(t) != r1 - r0 or not (np.isfinite(t).all() and (np.diff(t) >= 0).all()):
        raise InputError(strip, f"points {r0}..{r1} are not the time-sorted points seen when the transfer was "
                         "planned (the strip changed while it ran?)", "run lt-transfer again")
    pts = _Points(np.ascontiguousarray(np.concatenate(xyz)) if xyz else np.zeros((0, 3)), t, opts.soft)
    del xyz, times
    stats = _new_stats()
    for k in block.images:
        im = campaign.images[k]
        _run_image(ds, campaign, im, im.time + ds.cameras[im.camera].time_offset, pts, opts, origin, stats)
    w0, w1 = block.write
    parts = Path(block.parts_dir)
    hist_path = parts / f"{TMP_PREFIX}block-{block.index:05d}-hist.npy"
    _save_npy(hist_path, pts.hist[w0 - r0:w1 - r0])
    phist_path = None
    if pts.phist is not None:
        phist_path = parts / f"{TMP_PREFIX}block-{block.index:05d}-phist.npy"
        _save_npy(phist_path, pts.phist[w0 - r0:w1 - r0])
    return {"index": block.index, "hist": str(hist_path), "phist": None if phist_path is None else str(phist_path),
            "write": [int(w0), int(w1)], "read_points": int(r1 - r0), "images": len(block.images),
            "images_considered": stats["images_considered"], "images_used": stats["images_used"],
            "labels_io": stats["labels_io"], "view": asdict(stats["view"]),
            "seconds": time.perf_counter() - t_start, "cpu": time.process_time() - c_start}


def _add_saturating(target: np.ndarray, part: np.ndarray) -> None:
    """``target += part`` for vote counts, saturating at 65535 like the vote kernel (counts are
    non-negative, so saturated sums do not depend on the order of the parts)."""
    total = target.astype(np.uint32)
    total += part
    np.minimum(total, HIST_MAX, out=total)
    target[...] = total


def merge_blocks(merge: MergeTask) -> dict:
    """Write a strip from its blocks' parts (in point order) with the fields of :func:`transfer_strip`;
    the parts folder is removed afterwards."""
    t_start, c_start = time.perf_counter(), time.process_time()
    plan = merge.plan
    task = plan.task
    opts = task.options
    ds, campaign, strip = _task_strip(task)
    src = LasSource(strip, campaign_id=campaign.index)
    scale = float(np.min(src.header.scales))
    out_path = Path(task.out_path)
    parts = sorted(merge.parts, key=lambda p: p["write"][0])
    try:
        hists, phists = [], []
        for p in parts:
            w0, w1 = p["write"]
            for key, store in (("hist", hists), ("phist", phists)):
                if p[key] is None:
                    store.append(None)
                    continue
                try:
                    a = np.load(p[key], mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError) as exc:
                    raise InputError(p[key], f"part file unreadable ({exc})", "run lt-transfer again") from None
                if a.shape != (w1 - w0, NUM_BINS):
                    raise InputError(p[key], f"part file has shape {a.shape}, expected ({w1 - w0}, {NUM_BINS})",
                                     "run lt-transfer again")
                store.append(a)
        gt = _GroundTruth(campaign, strip, src.point_count, _field_names(src))
        tally = _Tally()
        with LasWriter(out_path, overwrite=task.overwrite, offset=src.header.offsets, scale=scale,
                       epsg=ds.epsg, creation_date=task.creation_date) as writer:
            pos = 0
            for cloud in src.chunks(opts.chunk_size):     # the chunks the streamed path writes
                s, e = pos, pos + len(cloud)
                pos = e
                hist = np.zeros((e - s, NUM_BINS), dtype=np.uint16)
                phist = np.zeros((e - s, NUM_BINS), dtype=np.float32) if opts.soft else None
                covered = s               # rows >= covered hold no earlier part's votes yet (parts sorted)
                for p, h, ph in zip(parts, hists, phists):
                    w0, w1 = p["write"]
                    a, b = max(s, w0), min(e, w1)
                    if a >= b:
                        continue
                    m = min(max(a, covered), b)     # [a, m): added to earlier parts; [m, b): copied
                    if m > a:
                        _add_saturating(hist[a - s:m - s], h[a - w0:m - w0])
                    hist[m - s:b - s] = h[m - w0:b - w0]
                    if phist is not None and ph is not None:
                        if m > a:
                            phist[a - s:m - s] += ph[a - w0:m - w0]
                        phist[m - s:b - s] = ph[m - w0:b - w0]
                    covered = max(covered, b)
                chunk = _out_chunk(cloud, hist, phist, gt, campaign.index)
                writer.write(chunk)
                tally.add(chunk)
        del hists, phists
    finally:
        shutil.rmtree(plan.parts_dir, ignore_errors=True)
    stats = _new_stats()
    for p in parts:
        stats["images_considered"] += p["images_considered"]
        stats["images_used"] += p["images_used"]
        stats["labels_io"] += p["labels_io"]
        stats["view"].add(ViewStats(**p["view"]))
    block_seconds = sum(p["seconds"] for p in parts)
    merge_seconds = time.perf_counter() - t_start
    summary = _summary(campaign, strip, out_path, opts, stats, tally, f"blocks ({len(parts)})",
                       max(p["read_points"] for p in parts),
                       {"plan": plan.seconds, "blocks": block_seconds, "merge": merge_seconds,
                        "total": plan.seconds + block_seconds + merge_seconds,
                        "cpu": plan.cpu + sum(p["cpu"] for p in parts) + time.process_time() - c_start})
    summary["blocks"] = len(parts)
    return summary


def transfer_unit(unit) -> dict:
    """A :class:`StripTask` (one task per strip) or a :class:`BlockTask`: what :func:`run_strips` maps."""
    return transfer_block(unit) if isinstance(unit, BlockTask) else transfer_strip(unit)


def _worker_slots(executor) -> int:
    client = executor.client
    if client is None:
        return 1
    try:
        return max(1, sum(int(w.get("nthreads", 1)) for w in client.scheduler_info()["workers"].values()))
    except Exception:   # pragma: no cover - a scheduler that does not report its workers
        return 1


def run_strips(executor, tasks, images_per_task: int | None = None, max_points: int = BLOCK_POINTS,
               desc: str = "transfer") -> list[dict]:
    """Transfer every strip of ``tasks`` on ``executor``; the strips' summaries in task order.

    With at least as many strips as workers (in-process: one) and ``images_per_task`` unset, one
    streamed task per strip. With more workers than strips, or ``images_per_task`` set, strips are planned
    (:func:`plan_strip`), their blocks run as tasks next to the strips that stay whole, and each
    blocked strip is merged (:func:`merge_blocks`). The outputs are the same either way.
    """
    tasks = list(tasks)
    if executor.client is None and executor.mode != "sync":
        with executor:                      # one cluster for all three phases
            return run_strips(executor, tasks, images_per_task, max_points, desc)
    workers = _worker_slots(executor)
    # Strips alone keep the workers busy once there are as many as workers (no plan, no merge);
    # fewer strips are cut into about two tasks per worker, so uneven blocks still balance.
    blocks = math.ceil(2 * workers / len(tasks)) if tasks and len(tasks) < workers else 1
    if not images_per_task and blocks <= 1:
        return executor.map(transfer_strip, tasks, desc=desc, unit="strip")
    plans = executor.map(plan_strip, tasks, desc=f"{desc} (plan)", unit="strip",
                         images_per_task=images_per_task or None, blocks=blocks, max_points=max_points)
    try:
        whole = [p.task for p in plans if not p.blocks]
        units = whole + [b for p in plans for b in p.blocks]
        done = executor.map(transfer_unit, units, desc=desc, unit="task")
        results = dict(zip((id(t) for t in whole), done[:len(whole)]))
        parts = iter(done[len(whole):])
        merges = [MergeTask(p, tuple(next(parts) for _ in p.blocks)) for p in plans if p.blocks]
        merged = iter(executor.map(merge_blocks, merges, desc=f"{desc} (merge)", unit="strip"))
    except BaseException:
        for p in plans:
            if p.blocks:
                shutil.rmtree(p.parts_dir, ignore_errors=True)
        raise
    out = []
    for p in plans:
        out.append(next(merged) if p.blocks else results[id(p.task)])
    return out
