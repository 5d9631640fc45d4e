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

Output fields: everything the input had, ``hist_road`` .. ``hist_void``, ``n_views``, ``label``
(majority, the tie rule of :mod:`toolkit.histogram`), ``entropy``, ``never_seen``,
``campaign_id``; ``gt_label`` when the campaign has ground truth (a field of the strip, or a
directory of LAS files with the strips' names and ``gt_label``, joined 1:1 in point order);
``phist_*`` (float32 summed probabilities) with ``soft``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..dataset import Campaign, Dataset, ImageRecord, open_dataset
from ..errors import InputError
from ..io.images import read_label_image
from ..io.las import LasSource, LasWriter
from ..labels import NUM_BINS, VOID_TRAIN_ID
from ..records import PointCloud
from .core import Blocks, TransferOptions, View, ViewStats, accumulate_range, result_fields
from .views import time_slice


@dataclass(frozen=True)
class StripTask:
    manifest: str
    campaign: int
    strip: int
    out_path: str
    options: TransferOptions
    overwrite: bool = False


def strip_output_path(out_dir, campaign: Campaign, strip: Path) -> Path:
    """``<out>/<campaign name>/<strip stem>.laz``."""
    return Path(out_dir) / campaign.name / (Path(strip).stem + ".laz")


def soft_path_for(label_path: Path) -> Path:
    """Per-class probabilities written beside a label PNG: same stem, ``.npy``."""
    return Path(label_path).with_suffix(".npy")


def check_campaign(ds: Dataset, campaign: Campaign, soft: bool = False) -> list[tuple[float, ImageRecord]]:
    """Validate a campaign's images before any work; (effective exposure time, image) sorted by time.

    Refuses, with one line naming the image list row: a camera not in the manifest, an image or
    label file that is missing, an exposure time outside the trajectory.
    """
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


def _load_view(ds: Dataset, campaign: Campaign, im: ImageRecord, soft: bool) -> View:
    cam = ds.cameras[im.camera]
    label_path = campaign.label_path_for(im)
    bins = read_label_image(label_path, (cam.width, cam.height), ds.label_set)
    probs = None
    if soft:
        p = soft_path_for(label_path)
        try:
            probs = np.load(p, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(p, f"cannot read probabilities ({exc})", "write a float16 (H, W, 20) .npy") from None
        if probs.shape != (cam.height, cam.width, NUM_BINS) or probs.dtype.kind != "f":
            raise InputError(p, f"probabilities have shape {probs.shape} {probs.dtype}, need "
                             f"({cam.height}, {cam.width}, {NUM_BINS}) float", "write them in bin order at image size")
    pose = cam.pose_at(campaign.trajectory, im.time)
    return View(cam, pose, bins, probs, time=im.time + cam.time_offset, name=str(label_path))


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
            return np.asarray(cloud[self.field]).astype(np.uint8)
        n = len(cloud)
        while len(self._buf) < n:
            self._buf = np.concatenate([self._buf, next(self._iter)["gt_label"].astype(np.uint8)])
        out, self._buf = self._buf[:n], self._buf[n:]
        return out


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

    def add(self, chunk: PointCloud) -> None:
        self.points += len(chunk)
        seen = chunk["n_views"] > 0
        self.seen += int(seen.sum())
        if "gt_label" in chunk:
            ok = seen & (chunk["gt_label"] != VOID_TRAIN_ID) & (chunk["label"] != VOID_TRAIN_ID)
            self.gt_points += int(ok.sum())
            self.gt_correct += int((chunk["label"][ok] == chunk["gt_label"][ok]).sum())


def transfer_strip(task: StripTask) -> dict:
    """Transfer the labels of a campaign's images to one strip and write it (see module docstring)."""
    t_start = time.perf_counter()
    opts = task.options
    ds = open_dataset(task.manifest)
    campaign = ds.campaigns[task.campaign]
    strip = campaign.strips[task.strip]
    images = check_campaign(ds, campaign, opts.soft)
    src = LasSource(strip, campaign_id=campaign.index)
    top = opts.voxel_size * (1 << opts.levels)
    origin = np.floor(np.asarray(src.header.mins, dtype=np.float64) / top) * top
    scale = float(np.min(src.header.scales))
    out_path = Path(task.out_path)
    try:
        stats, tally, window_peak, mode = _stream(task, ds, campaign, strip, images, src, origin, scale, out_path)
    except _Unsorted:
        stats, tally, window_peak, mode = _whole(task, ds, campaign, strip, images, src, origin, scale, out_path)
    summary = {
        "campaign": campaign.name, "strip": strip.name, "output": str(out_path), "points": tally.points,
        "images_considered": stats["images_considered"], "images_used": stats["images_used"],
        "window": stats["view"].window, "candidates": stats["view"].candidates, "in_image": stats["view"].in_image,
        "occluded": stats["view"].occluded, "votes": stats["view"].votes,
        "seen": tally.seen, "seen_share": tally.seen / tally.points if tally.points else 0.0,
        "occlusion": opts.occlusion, "tracer": opts.tracer if opts.occlusion == "raytrace" else None,
        "mode": mode, "window_peak_points": window_peak, "grid_peak_bytes": stats["view"].grid_bytes,
        "seconds": {**{k: round(v, 4) for k, v in stats["view"].seconds.items()},
                    "labels_io": round(stats["labels_io"], 4), "total": round(time.perf_counter() - t_start, 4)},
        "options": asdict(opts),
    }
    if tally.gt_points:
        summary["gt_points_seen"] = tally.gt_points
        summary["gt_accuracy_seen"] = tally.gt_correct / tally.gt_points
    return summary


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
    view = _load_view(ds, campaign, im, opts.soft)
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
    with LasWriter(out_path, overwrite=task.overwrite, offset=src.header.offsets, scale=scale, epsg=ds.epsg) as writer:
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
    return stats, tally, window.peak_points, "streamed"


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
    with LasWriter(out_path, overwrite=task.overwrite, offset=src.header.offsets, scale=scale, epsg=ds.epsg) as writer:
        for s in range(0, len(cloud), opts.chunk_size):
            e = min(s + opts.chunk_size, len(cloud))
            chunk = _out_chunk(cloud[s:e], hist[s:e],
                               None if phist is None else phist[s:e], gt, campaign.index)
            writer.write(chunk)
            tally.add(chunk)
        if not len(cloud):
            writer.write(_out_chunk(cloud, hist, phist, gt, campaign.index))
    return stats, tally, len(cloud), "whole (times unsorted)" if opts.time_window is not None else "whole (no time window)"


def strip_tasks(ds: Dataset, out_dir, options: TransferOptions, overwrite: bool = False) -> list[StripTask]:
    """One task per (campaign, strip) of a dataset."""
    tasks = []
    for c in ds.campaigns:
        for j, s in enumerate(c.strips):
            tasks.append(StripTask(str(ds.path), c.index, j, str(strip_output_path(out_dir, c, s)), options, overwrite))
    return tasks
