"""Label transfer: image labels -> per-point 20-bin histograms (the paper's sections 3.1, 3.2.2).

For every view (a calibrated camera, its camera -> world pose at the exposure and the label
image) the candidate points are projected with lens distortion; those inside the image, deeper
than ``min_depth`` and nearer than ``max_range`` that pass the occlusion test get one vote in
their histogram: the bin of the pixel they fall in. Votes saturate at 65535.

Two layers:

* :func:`transfer_labels` works on any geometry — an (n, 3) array or a
  :class:`~toolkit.records.PointCloud` plus any views — and returns the histograms. The real
  KITTI / nuScenes frames use it directly.
* :func:`transfer_strip` is the dataset driver for one strip of one campaign: a pure function of
  a small serialisable :class:`StripTask` that streams the strip in time order, keeps only the
  points inside the time window of the images still to come (memory bounded by the window, not
  by the strip's length), writes the strip with its new fields and returns a summary.

>>> from toolkit.geometry import Camera, Pose
>>> cam = Camera("c", 4, 4, 4.0, 4.0, 1.5, 1.5)
>>> labels = np.full((4, 4), 13, dtype=np.uint8)            # every pixel "car"
>>> hist = transfer_labels(np.array([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0]]),
...                        [(cam, Pose.identity(), labels)], occlusion="none")
>>> hist[:, 13].tolist()                                   # the point behind the camera gets none
[1, 0]
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from typing import Iterable

import numpy as np

from ..errors import InputError
from ..geometry import Camera, Pose
from ..histogram import summary_fields
from ..labels import CITYSCAPES, NUM_BINS
from ..records import PointCloud
from ._kernels import _gather_rows3, _queries_far, _view_queries_occluders, _vote, _vote_projected, _vote_rows
from .occlusion import TRACERS, occluded, occluded_pyramid_grouped_keys, zbuffer_visible
from .views import BLOCK, block_bounds, candidates, frustum_bounds, frustum_mask, time_slice
from .voxels import VoxelGrid, cell_indices

OCCLUSION_MODES = ("raytrace", "zbuffer", "none")
FILTER_CLASSES = ("things", "all")
#: Cityscapes' object ("thing") classes, the bins ``filter_classes="things"`` filters.
THING_CLASSES = ("person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle")
SOFT_FIELD_NAMES = tuple("p" + n for n in CITYSCAPES.field_names)   # phist_road ... phist_void


@dataclass(frozen=True)
class TransferOptions:
    """Everything that decides a transfer; plain values so a task can travel to a worker.

    occlusion : 'raytrace' (the paper), 'zbuffer' (fast) or 'none'.
    tracer : 'pyramid' (our numba voxel-pyramid DDA) or 'open3d' (RaycastingScene, the reference).
    voxel_size : grid cell edge [m] (10 cm as in the paper); levels: pyramid levels above it.
    margin, margin_rel : the segment from a point to the camera starts ``margin + margin_rel * range``
        metres away from the point (its own voxel and grazing neighbours excluded); ``margin``
        None means two voxels.
    far_level, near : beyond ``near`` metres from that start, an occupied cell of pyramid level
        ``far_level`` (40 cm for level 2) already blocks: it closes the gaps between sparse scan
        lines through which rays would slip into hollow objects; 0 traces level 0 all the way.
    min_depth, max_range : depth limits [m] of a vote (max_range also bounds each view's grid).
    time_window : half-width [s] of the time window around an exposure from which candidate
        points come; None uses the whole strip for every image (memory then grows with the strip).
    zbuffer_* : footprint [m] of a splatted point (None: the voxel size), largest splat radius
        [px], absolute [m] and relative depth tolerances.
    soft : also sum per-class probabilities (``<label stem>.npy``, float16 (H, W, 20)).
    chunk_size : points read / written per block.
    parallax : derive the pull-back and the reach of the coarse level from the view's baseline
        ``b`` (the distance from the camera centre to the scanner positions of its points, see
        :func:`scanner_baseline`): the laser ray from the scanner to a point was free, and the
        camera's ray stays within one voxel of it for the first ``voxel * range / b`` metres, so
        a hit there is the grid's quantisation, not an occluder: the segment starts at least that
        far off the point (``margin_rel`` >= voxel / b) and the level-``far_level`` cells block
        only beyond ``near + cell * range / b``. Mobile-mapping strips (cameras far from where
        the points were scanned, b of tens of metres) keep their margins nearly unchanged; a
        single rotating scan with the camera beside the LiDAR (KITTI: b = 0.33 m) traces voxels
        only, and only where the camera's ray has left the laser's. False: the options as given.
    camera_margin : [m] the traced segment stops this far short of the camera (a floor for the
        derived margin below).
    ego_margin : derive each view's camera margin from its scan (:func:`ego_margin`): the
        occluders that sit on the camera's own vehicle — a chain of points that starts within
        ``ego_gap`` metres of the camera centre, in steps under ``ego_gap``, and ends in an empty
        shell at least ``ego_gap`` thick within ``ego_reach`` metres — are the vehicle body, and the
        segment stops one coarse cell's diagonal beyond the farthest of them (never into the scene
        beyond the shell). A rotating scan with the LiDAR on the roof (nuScenes) sees the roof
        and not the ground beside the car, so its body is such a chain; a scan that does not
        hold the vehicle (KITTI, mobile-mapping strips: nothing within ``ego_gap`` of a camera)
        gets 0. False: ``camera_margin`` only.
    edge_px, edge_tol, edge_tol_rel : silhouette guard (0: off): a point that passed the occlusion
        test gets no vote where a surface nearer by more than ``edge_tol + edge_tol_rel * depth``
        lies within ``edge_px`` pixels of it in the image (a min-depth buffer of the occluders,
        dilated by that many pixels): the segmenter's masks bleed over silhouettes, so pixels
        next to a nearer object carry its label.
    trace_per_voxel, trace_group_level : trace less (default): the query points are grouped by cell
        of pyramid level ``trace_group_level`` (2: 40 cm); per cell its extreme points along x, y
        and z (up to six probes; level 0: two probes per voxel) are traced, and where they agree
        the cell's other points take their answer, else every point of the cell is traced
        (:func:`~toolkit.transfer.occlusion.occluded_pyramid_grouped`). Measured >= 99.9 % of
        the decisions of tracing every point on the bench street, the KITTI frames and the
        nuScenes rig (tests), ~3x fewer ray steps on the bench street. False: trace every point
        (the exact reference; ``lt-transfer --exact-trace``).
    trace_split_level : with ``trace_per_voxel``, a cell whose probes differ is split into its child
        cells, each probed the same way, down to this pyramid level (default 1: 20 cm), and only
        the cells of that level whose probes differ are traced point by point; None: every point
        of a cell whose probes differ is traced (~20 % more rays on the bench street).
    trace_group_rel : with ``trace_per_voxel``, a query's probe cell is made finer than
        ``trace_group_level`` (down to ``trace_split_level``) while its edge exceeds
        ``trace_group_rel`` x the query's distance from the camera (default 0.015: 40 cm cells
        from 26.7 m, 20 cm nearer; 0: ``trace_group_level`` everywhere). Near the camera a cell
        spans a wide angle and thin shadows slip between its probes: on the tests' simulator
        street 40 cm cells everywhere matched the exact tracer in 99.47 % of the decisions, these
        99.91 %; on the bench street 99.97 % at the same cost (docs/results/transfer_speed.md).
    filter_classes : the votes the two filters below look at: ``things`` (Cityscapes' object
        classes person, rider, car, truck, bus, train, motorcycle, bicycle — small, rare, where a
        wrong vote costs a training set most and where masks spill over silhouettes) or ``all``.
        A filtered point keeps its other views' votes; with none left it gets no vote (coverage
        shows it).
    min_confidence : confidence filter (default 0.8; 0: off): a vote is dropped where the segmenter's
        confidence at the pixel (the largest class probability: ``lt-segment``'s
        ``confidence/<label>.png``, else the ``.npy`` probabilities, see
        :func:`~toolkit.segment.jobs.read_confidence`) is below ``min_confidence``. A view without
        confidence (label images made elsewhere, the simulator's exact ones) votes unfiltered: the
        strip's summary counts such views, and the transfer warns when a strip mixes views with and
        without. Chosen on the real frames: docs/results/precision_real.md.
    bleed_px : label-bleed guard (default 8 px; 0: off): a vote is dropped where a surface nearer by more than
        ``edge_tol + edge_tol_rel * depth`` lies within ``bleed_px`` pixels and carries the *same*
        label (the point took the label of the object in front of it: a segmenter's mask spilling
        over a silhouette); the surfaces are the view's other voting points. Unlike ``edge_px``, a
        point whose label differs from the nearer object's keeps its vote. With ``filter_classes``
        ``all`` a slanted surface (far road above near road in the image) counts as a jump too.
    objects, objects_evidence : object consistency after the transfer (``lt-transfer --objects on|off|frames``;
        default ``frames``: on for ``kind = "frames"`` campaigns, whose strips are single scans, off
        for trajectory strips, which the pass would read whole into memory;
        :mod:`toolkit.transfer.objects`, docs/results/objects_real.md): every compact off-ground
        object whose points mostly carry one thing class takes that class on all its points, and
        stray thing votes on the ground are dropped. ``objects_evidence``: ``unfiltered`` decides
        the objects by the votes before the confidence filter (a second pass without it, only for
        strips where it dropped votes), ``votes`` by the kept votes.
    """

    occlusion: str = "raytrace"
    tracer: str = "pyramid"
    voxel_size: float = 0.10
    levels: int = 5
    margin: float | None = None
    margin_rel: float = 0.03
    min_depth: float = 0.5
    max_range: float = 80.0
    far_level: int = 2
    near: float = 2.0
    camera_margin: float = 0.0
    ego_margin: bool = True
    ego_gap: float = 1.0
    ego_reach: float = 5.0
    time_window: float | None = 10.0
    zbuffer_footprint: float | None = None
    zbuffer_radius: int = 4
    zbuffer_tol: float = 0.2
    zbuffer_tol_rel: float = 0.02
    soft: bool = False
    chunk_size: int = 1_000_000
    trace_per_voxel: bool = True
    trace_group_level: int = 2
    parallax: bool = True
    edge_px: int = 0
    edge_tol: float = 0.5
    edge_tol_rel: float = 0.1
    # -- vote filters (docs/results/precision_real.md) --
    min_confidence: float = 0.8
    filter_classes: str = "things"
    bleed_px: int = 8
    # -- object consistency after the transfer (toolkit/transfer/objects.py, docs/results/objects_real.md) --
    objects: bool | str = "frames"
    objects_evidence: str = "unfiltered"
    # -- tracing less (docs/results/transfer_speed.md) --
    trace_split_level: int | None = 1
    trace_group_rel: float = 0.015

    def __post_init__(self):
        if self.occlusion not in OCCLUSION_MODES:
            raise InputError("--occlusion", f"unknown mode {self.occlusion!r}", f"use one of {', '.join(OCCLUSION_MODES)}")
        if self.tracer not in TRACERS:
            raise InputError("--tracer", f"unknown tracer {self.tracer!r}", f"use one of {', '.join(TRACERS)}")
        for key in ("voxel_size", "max_range"):
            if not getattr(self, key) > 0:
                raise InputError(f"--{key.replace('_', '-')}", f"must be > 0, got {getattr(self, key)}", "")
        for key in ("margin_rel", "min_depth", "zbuffer_tol", "zbuffer_tol_rel", "camera_margin", "near", "edge_tol",
                    "edge_tol_rel", "edge_px", "ego_gap", "ego_reach"):
            if not getattr(self, key) >= 0:
                raise InputError(f"--{key.replace('_', '-')}", f"must be >= 0, got {getattr(self, key)}", "")
        if self.margin is not None and not self.margin >= 0:
            raise InputError("--margin", f"must be >= 0, got {self.margin}", "")
        if self.time_window is not None and not self.time_window > 0:
            raise InputError("--time-window", f"must be > 0 seconds, got {self.time_window}",
                             "omit it to use the whole strip for every image")
        if not 0 <= int(self.trace_group_level) <= 7:
            raise InputError("--trace-group-level", f"must be 0..7, got {self.trace_group_level}", "")
        if not 0 <= int(self.levels) <= 7:
            raise InputError("--levels", f"must be 0..7, got {self.levels}", "")
        if self.trace_split_level is not None and (isinstance(self.trace_split_level, bool)
                                                   or not 0 <= int(self.trace_split_level) <= 7):
            raise InputError("--trace-split-level", f"must be 0..7, got {self.trace_split_level!r}",
                             "the pyramid level a disagreeing probe cell is split down to (default 1: 20 cm)")
        if not 0 <= float(self.trace_group_rel) < 1:
            raise InputError("--trace-group-rel", f"must be in [0, 1), got {self.trace_group_rel!r}",
                             "the largest probe cell as a share of its distance from the camera (default 0.015)")
        if int(self.chunk_size) < 1:
            raise InputError("--chunk-size", f"must be >= 1, got {self.chunk_size}", "")
        if isinstance(self.min_confidence, bool) or not 0 <= self.min_confidence < 1:
            raise InputError("--min-confidence", f"must be in [0, 1), got {self.min_confidence!r}",
                             "give the smallest class probability a vote needs, e.g. 0.8 (0: no filter)")
        if self.filter_classes not in FILTER_CLASSES:
            raise InputError("--filter-classes", f"unknown choice {self.filter_classes!r}",
                             f"use one of {', '.join(FILTER_CLASSES)}")
        if isinstance(self.bleed_px, bool) or int(self.bleed_px) != self.bleed_px or not 0 <= self.bleed_px <= 64:
            raise InputError("--bleed-px", f"must be a whole number of pixels 0..64, got {self.bleed_px!r}",
                             "e.g. 6 (0: off)")

    @property
    def filters_votes(self) -> bool:
        """Whether a vote filter (``min_confidence``, ``bleed_px``) is on."""
        return self.min_confidence > 0 or self.bleed_px > 0

    def grid_origin(self, mins) -> np.ndarray:
        """Every view's grid starts on this lattice (``mins`` floored to a top-level cell), so the
        voxels of one strip are the same whichever points, block or task built the grid."""
        top = self.voxel_size * (1 << self.levels)
        return np.floor(np.asarray(mins, dtype=np.float64) / top) * top

    @property
    def margin_m(self) -> float:
        return 2.0 * self.voxel_size if self.margin is None else float(self.margin)

    @property
    def footprint_m(self) -> float:
        return self.voxel_size if self.zbuffer_footprint is None else float(self.zbuffer_footprint)

    def margins_for(self, baseline: float | None) -> tuple[float, float]:
        """(margin_rel, near_rel) of a view whose camera is ``baseline`` metres from the scanner
        positions of its points (see ``parallax``); (margin_rel, 0) without a baseline."""
        if not self.parallax or baseline is None or not baseline > 0:
            return self.margin_rel, 0.0
        cell = self.voxel_size * (1 << int(min(self.far_level, self.levels)))
        return max(self.margin_rel, self.voxel_size / baseline), (cell / baseline if self.far_level > 0 else 0.0)


def ego_margin(occluders: np.ndarray, centre, opts: "TransferOptions") -> float:
    """The camera margin [m] a view's own vehicle needs (``TransferOptions.ego_margin``), 0 when
    the view's occluders hold no vehicle body.

    ``occluders``: (n, 3) the points that enter the view's grid; ``centre``: the camera centre.
    Sorted by distance d from the centre, the body is the run of points from the first (which
    must lie within ``ego_gap``: the camera sits on the body) up to the first step of at least
    ``ego_gap`` (the shell the body's shadow leaves empty), and that step must begin within
    ``ego_reach``; else (no point near the camera, or the scene reaches the camera without a
    shell — a road under a low camera) there is no body. The margin is the body's last distance
    plus the diagonal of a level-``far_level`` cell (a body point's coarse cell reaches that far),
    but at most the scene's first distance less a voxel diagonal (no scene voxel is dropped).

    >>> body = np.array([[0.0, 0.2, 0.3], [0.0, 0.5, 1.2]])          # roof ahead of the camera
    >>> scene = np.array([[0.0, -1.5, 8.0], [1.0, -1.5, 9.0]])
    >>> round(ego_margin(np.vstack([body, scene]), np.zeros(3), TransferOptions()), 3)
    1.993
    >>> ego_margin(scene, np.zeros(3), TransferOptions())
    0.0
    """
    pts = np.asarray(occluders, dtype=np.float64).reshape(-1, 3)
    if not len(pts):
        return 0.0
    return _ego_margin_of_distances(np.linalg.norm(pts - np.asarray(centre, dtype=np.float64).reshape(1, 3), axis=1),
                                    opts)


def _ego_margin_of_distances(d: np.ndarray, opts: "TransferOptions") -> float:
    """:func:`ego_margin` from the occluders' distances to the camera centre (at least those under
    ``ego_reach + ego_gap``; farther ones do not matter)."""
    gap, reach = float(opts.ego_gap), float(opts.ego_reach)
    if not len(d) or not gap > 0:
        return 0.0
    d = np.sort(d[d < reach + gap])
    if not len(d) or not d[0] < gap:
        return 0.0
    steps = np.flatnonzero(np.diff(np.append(d, np.inf)) >= gap)
    k = int(steps[0])
    if not d[k] < reach:
        return 0.0
    diag = np.sqrt(3.0) * opts.voxel_size
    cell = np.sqrt(3.0) * opts.voxel_size * (1 << int(min(opts.far_level, opts.levels)))
    scene = float(d[k + 1]) if k + 1 < len(d) else np.inf
    return float(max(float(d[k]) + diag, min(float(d[k]) + cell, scene - diag)))


def scanner_baseline(centre, times: np.ndarray | None = None, trajectory=None, sample: int = 2001) -> float:
    """Median distance from a camera centre to the scanner positions of points measured at
    ``times``: the trajectory's positions then (the body origin stands for the scanner), or the
    world origin for a single frame without a trajectory (its points are in the LiDAR's frame).
    ``sample`` evenly spaced times of the sorted ``times`` are used."""
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    if trajectory is None or times is None or not len(times):
        return float(np.linalg.norm(c))
    t = np.sort(np.asarray(times, dtype=np.float64))
    t = t[np.isfinite(t)]
    if not len(t):       # no point time (--time-window 0 on strips without gps_time): anywhere on the drive
        t = np.asarray(trajectory.times, dtype=np.float64)
    t = t[np.linspace(0, len(t) - 1, min(len(t), int(sample))).astype(np.int64)]
    t = np.clip(t, trajectory.start, trajectory.end)
    pos = trajectory.pose_at(t).t
    return float(np.median(np.linalg.norm(np.asarray(pos).reshape(-1, 3) - c, axis=1)))


@dataclass
class View:
    """One exposure: camera, camera -> world pose, label bins (H, W) uint8 0..19, optional
    probabilities (H, W, 20) in bin order, optional exposure time (for time windows), optional
    confidence (H, W): uint8 0..255 (255 x the largest class probability, ``lt-segment``'s
    ``confidence/`` PNG) or floats in [0, 1] (stored as that uint8)."""

    camera: Camera
    pose: Pose
    labels: np.ndarray
    probs: np.ndarray | None = None
    time: float | None = None
    name: str = ""
    baseline: float | None = None      # camera <-> scanner distance of its points (TransferOptions.parallax)
    confidence: np.ndarray | None = None

    def __post_init__(self):
        lab = np.asarray(self.labels)
        where = self.name or f"view of {self.camera.name}"
        if lab.ndim == 3:           # a probability image: the vote is its argmax
            if self.probs is None:
                self.probs = lab
            lab = np.argmax(lab, axis=2).astype(np.uint8)
        if lab.shape != (self.camera.height, self.camera.width):
            raise InputError(where, f"label image is {lab.shape[1]}x{lab.shape[0]}, the camera's images are "
                             f"{self.camera.width}x{self.camera.height}", "segment the images at their own size")
        if lab.dtype != np.uint8:
            if lab.size and (lab.min() < 0 or lab.max() >= NUM_BINS):
                raise InputError(where, f"label bins must be 0..{NUM_BINS - 1}", "convert trainIds with "
                                 "CITYSCAPES.bins_from_train_ids")
            lab = lab.astype(np.uint8)
        elif lab.size and lab.max() >= NUM_BINS:
            raise InputError(where, f"label bin {int(lab.max())} is outside 0..{NUM_BINS - 1}",
                             "convert trainIds (255 = void) with CITYSCAPES.bins_from_train_ids")
        self.labels = np.ascontiguousarray(lab)
        if self.probs is not None:
            p = self.probs
            if p.shape != (self.camera.height, self.camera.width, NUM_BINS):
                raise InputError(where, f"probabilities have shape {p.shape}, need "
                                 f"({self.camera.height}, {self.camera.width}, {NUM_BINS})", "write (H, W, 20) in bin order")
        if self.confidence is not None:
            conf = np.asarray(self.confidence)
            if conf.shape != (self.camera.height, self.camera.width):
                raise InputError(where, f"confidence image is {conf.shape[1] if conf.ndim == 2 else '?'}x"
                                 f"{conf.shape[0]}, the camera's images are {self.camera.width}x{self.camera.height}",
                                 "segment the images at their own size")
            if conf.dtype != np.uint8:
                if conf.size and not (np.nanmin(conf) >= 0 and np.nanmax(conf) <= 1):
                    raise InputError(where, "confidence must be uint8 0..255 or floats in [0, 1]",
                                     "pass 255 x the largest class probability as uint8")
                conf = np.floor(np.nan_to_num(conf.astype(np.float32), nan=0.0) * np.float32(255) + np.float32(0.5))
                conf = conf.astype(np.uint8)
            self.confidence = np.ascontiguousarray(conf)


def as_view(item) -> View:
    if isinstance(item, View):
        return item
    item = tuple(item)
    if len(item) == 3:
        return View(item[0], item[1], item[2])
    if len(item) == 4:
        return View(item[0], item[1], item[2], time=item[3])
    raise InputError("views", "each view is a View or a (camera, pose, labels[, time]) tuple", "")


def add_projected_votes(hist: np.ndarray, proj, labels: np.ndarray, min_depth: float = 0.0,
                        max_depth: float = np.inf) -> int:
    """One vote per point of a :class:`~toolkit.geometry.Projection` inside the image and the depth
    limits, in one compiled pass; returns the number of votes."""
    return int(_vote_projected(hist, proj.u, proj.v, proj.valid, proj.depth, float(min_depth), float(max_depth),
                               np.ascontiguousarray(labels)))


def add_pixel_votes(hist: np.ndarray, idx: np.ndarray, u: np.ndarray, v: np.ndarray, labels: np.ndarray) -> None:
    """Compiled, saturating equivalent of ``toolkit.histogram.add_votes`` for pixel lookups."""
    _vote(hist, np.ascontiguousarray(idx, dtype=np.int64), u, v, labels)


@dataclass
class ViewStats:
    window: int = 0           # points in the view's time window
    candidates: int = 0       # of those, in blocks whose boxes meet the frustum (projected)
    in_image: int = 0         # inside the image and the depth limits
    occluded: int = 0
    votes: int = 0
    occluders: int = 0        # points in the view's voxel grid / depth buffer
    grid_bytes: int = 0
    camera_margin: float = 0.0   # the largest camera margin a view used (TransferOptions.ego_margin)
    seconds: dict = field(default_factory=lambda: {"project": 0.0, "occlusion": 0.0, "vote": 0.0})
    unsure: int = 0           # votes dropped below min_confidence
    bled: int = 0             # votes dropped by the bleed guard (bleed_px)
    no_confidence: int = 0    # views that had no confidence although min_confidence asked for it

    def add(self, other: "ViewStats") -> None:
        for k in ("window", "candidates", "in_image", "occluded", "votes", "occluders", "unsure", "bled",
                  "no_confidence"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.grid_bytes = max(self.grid_bytes, other.grid_bytes)
        self.camera_margin = max(self.camera_margin, other.camera_margin)
        for k, v in other.seconds.items():
            self.seconds[k] = self.seconds.get(k, 0.0) + v


_BOUNDS_CACHE: dict = {}


def _bounds(camera: Camera) -> np.ndarray:
    key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, camera.distortion)
    b = _BOUNDS_CACHE.get(key)
    if b is None:
        b = _BOUNDS_CACHE[key] = frustum_bounds(camera)
    return b


def _decide(xyz: np.ndarray, proj, cam: Camera, pose: Pose, opts: TransferOptions,
            grid_origin: np.ndarray | None, st: ViewStats | None = None, baseline: float | None = None):
    """The occlusion decision of one view: (indices of the queries, their ``blocked`` mask or None).

    Queries are the points inside the image and the depth limits; occluders every point whose
    voxel can reach into the frustum up to the farthest query. The one place that decides; both
    the transfer (:func:`accumulate_view`) and :func:`occlusion_decisions` (``lt-render --color
    occlusion``) call it.
    """
    if (_FUSED and opts.occlusion == "raytrace" and opts.tracer == "pyramid" and opts.edge_px <= 0
            and grid_origin is not None and len(xyz)):
        return _decide_fused(xyz, proj, cam, pose, opts, grid_origin, st, baseline)
    query = proj.valid & (proj.depth >= opts.min_depth) & (proj.depth <= opts.max_range)
    qidx = np.flatnonzero(query)
    if opts.occlusion == "none" or not len(qidx):
        return qidx, None
    far = float(proj.depth[qidx].max())
    diag = np.sqrt(3.0) * opts.voxel_size
    occ = frustum_mask(xyz, cam, pose, far=far, margin=diag, bounds=_bounds(cam))
    occ |= query
    if st is not None:
        st.occluders = int(occ.sum())
    if opts.occlusion == "raytrace":
        grid = VoxelGrid.from_points(xyz[occ], opts.voxel_size, origin=grid_origin, levels=opts.levels)
        if st is not None:
            st.grid_bytes = grid.nbytes
        margin_rel, near_rel = opts.margins_for(baseline)
        camera_margin = opts.camera_margin
        if opts.ego_margin:
            camera_margin = max(camera_margin, ego_margin(xyz[occ], pose.t, opts))
        if st is not None:
            st.camera_margin = max(st.camera_margin, camera_margin)
        blocked = occluded(grid, xyz[qidx], pose.t, opts.margin_m, margin_rel, opts.tracer,
                           opts.far_level, opts.near, camera_margin, per_voxel=opts.trace_per_voxel,
                           near_rel=near_rel, group_level=opts.trace_group_level,
                           split_level=opts.trace_split_level, group_rel=opts.trace_group_rel)
    else:
        visible = zbuffer_visible(proj.u, proj.v, proj.depth, np.flatnonzero(occ), qidx, cam.width, cam.height,
                                  0.5 * (cam.fx + cam.fy), opts.footprint_m, opts.zbuffer_radius,
                                  opts.zbuffer_tol, opts.zbuffer_tol_rel)
        blocked = ~visible
    blocked = np.asarray(blocked, dtype=np.bool_)
    if opts.edge_px > 0:
        near_edge = ~zbuffer_visible(proj.u, proj.v, proj.depth, np.flatnonzero(occ), qidx, cam.width, cam.height,
                                     0.5 * (cam.fx + cam.fy), 1e6, int(opts.edge_px), opts.edge_tol, opts.edge_tol_rel)
        blocked |= near_edge
    return qidx, blocked


# The one-pass path of _decide (pyramid tracer, no silhouette guard, a given grid origin); the same
# decisions as the generic path below it, which tests check by switching this off.
_FUSED = True
_SCRATCH = threading.local()


def _scratch(n: int):
    """Per-thread work arrays of at least ``n`` entries (queries, their cell keys, occluder keys,
    ego distances), kept between views so a view allocates none of them."""
    buf = getattr(_SCRATCH, "buf", None)
    if buf is None or len(buf[0]) < n:
        m = max(n, 1 << 16)
        m = m + m // 4
        buf = _SCRATCH.buf = (np.empty(m, np.int64), np.empty(m, np.int64), np.empty(m, np.int64),
                              np.empty(m, np.float64))
    return buf


def _decide_fused(xyz, proj, cam, pose, opts, grid_origin, st, baseline):
    """:func:`_decide` for the pyramid tracer in one compiled pass over the candidates (queries,
    occluder voxel keys, the queries' cell keys, the distances the ego margin needs), a grid
    built from those keys and the grouped tracer fed with them: no occluder mask, no gathered
    occluders, no second cell-index pass, no sort of the queries."""
    valid = np.ascontiguousarray(proj.valid, dtype=np.bool_)
    depth = np.ascontiguousarray(proj.depth, dtype=np.float64)
    nq, far = _queries_far(valid, depth, float(opts.min_depth), float(opts.max_range))
    if not nq:
        return np.zeros(0, dtype=np.int64), None
    b = _bounds(cam)
    diag = np.sqrt(3.0) * opts.voxel_size
    margin = float(diag) * float(np.sqrt(1.0 + np.max(np.abs(b)) ** 2))     # as views.frustum_mask widens
    reach = float(opts.ego_reach) + float(opts.ego_gap)
    ego_r2 = reach * reach * (1.0 + 1e-9) if opts.ego_margin else -1.0
    qidx, qkeys, okeys, ego_d = _scratch(len(xyz))
    pts = np.ascontiguousarray(xyz, dtype=np.float64)
    origin = np.ascontiguousarray(grid_origin, dtype=np.float64)
    nq, n_occ, nk, ne, ok = _view_queries_occluders(
        pts, valid, depth, float(opts.min_depth), float(opts.max_range),
        np.ascontiguousarray(pose.R, dtype=np.float64), np.ascontiguousarray(pose.t, dtype=np.float64),
        float(b[0]), float(b[1]), float(b[2]), float(b[3]), 1e-6, float(far) + margin, margin,
        origin, 1.0 / float(opts.voxel_size), int(opts.trace_group_level), ego_r2, qidx, qkeys, okeys, ego_d,
        float(opts.trace_group_rel) if opts.trace_per_voxel else 0.0,
        0 if opts.trace_split_level is None else int(max(opts.trace_split_level, 0)))
    if not ok:
        cell_indices(pts, origin, opts.voxel_size)          # raises the grid's range error
    if st is not None:
        st.occluders = int(n_occ)
    grid = VoxelGrid.from_keys(okeys[:nk], opts.voxel_size, origin, levels=opts.levels)
    if st is not None:
        st.grid_bytes = grid.nbytes
    margin_rel, near_rel = opts.margins_for(baseline)
    camera_margin = opts.camera_margin
    if opts.ego_margin:
        camera_margin = max(camera_margin, _ego_margin_of_distances(ego_d[:ne], opts))
    if st is not None:
        st.camera_margin = max(st.camera_margin, camera_margin)
    q = qidx[:nq].copy()
    if opts.trace_per_voxel:
        blocked = occluded_pyramid_grouped_keys(grid, pts, q, qkeys[:nq], pose.t, opts.margin_m, margin_rel,
                                                opts.far_level, opts.near, camera_margin, near_rel,
                                                group_level=int(opts.trace_group_level),
                                                split_level=opts.trace_split_level)
    else:
        blocked = occluded(grid, pts[q], pose.t, opts.margin_m, margin_rel, opts.tracer, opts.far_level, opts.near,
                           camera_margin, near_rel=near_rel)
    return q, np.asarray(blocked, dtype=np.bool_)


@dataclass
class Decisions:
    """One view's decisions for a set of points: ``in_image`` (inside the image and the depth
    limits: the transfer asks about it) and ``hidden`` (asked, and the occlusion test hid it);
    ``voted`` = in_image and not hidden."""

    in_image: np.ndarray
    hidden: np.ndarray

    @property
    def voted(self) -> np.ndarray:
        return self.in_image & ~self.hidden


def occlusion_decisions(points, camera: Camera, pose: Pose, opts: TransferOptions,
                        grid_origin: np.ndarray | None = None, times: np.ndarray | None = None,
                        exposure_time: float | None = None, baseline: float | None = None) -> Decisions:
    """The transfer's occlusion decisions for one view (``camera`` at ``pose``), as ``lt-transfer``
    makes them.

    ``points``: (n, 3) world coordinates (or a PointCloud) — the strip the transfer read;
    ``times``, ``exposure_time``: the points' times and the exposure's (camera time offset included; with
    ``opts.time_window`` only the points in the window take part, as in the transfer); ``grid_origin``: the transfer's grid origin (default:
    ``opts.grid_origin`` of the points' minimum, as :func:`transfer_labels` and — from the LAS
    header's minimum — :func:`~toolkit.transfer.strip.transfer_strip` take it). Same points,
    view and options give the same mask as the votes of that view in the transfer.
    ``baseline``: the view's camera <-> scanner distance (:func:`scanner_baseline`; the
    transfer's driver gives every view one).
    """
    if isinstance(points, PointCloud):
        if times is None and "gps_time" in points:
            times = points["gps_time"]
        xyz = points.xyz
    else:
        xyz = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    in_image = np.zeros(n, dtype=np.bool_)
    hidden = np.zeros(n, dtype=np.bool_)
    if not n:
        return Decisions(in_image, hidden)
    if grid_origin is None:
        grid_origin = opts.grid_origin(xyz.min(axis=0))
    sel = None
    if times is not None and opts.time_window is not None and exposure_time is not None:
        t = np.asarray(times, dtype=np.float64)            # the bounds of views.time_slice
        sel = np.flatnonzero((t >= exposure_time - opts.time_window) & (t <= exposure_time + opts.time_window))
        sub = np.ascontiguousarray(xyz[sel])
    else:
        sub = xyz
    proj = camera.project(sub, pose)
    qidx, blocked = _decide(sub, proj, camera, pose, opts, grid_origin, baseline=baseline)
    if sel is not None:
        qidx = sel[qidx]
    in_image[qidx] = True
    if blocked is not None:
        hidden[qidx[blocked]] = True
    return Decisions(in_image, hidden)


THING_BINS = np.array([CITYSCAPES.index(n) for n in THING_CLASSES], dtype=np.int64)


def _filters(opts: TransferOptions, view: View) -> bool:
    """Whether a vote filter applies to ``view`` (then the fused no-occlusion pass is not used)."""
    return opts.bleed_px > 0 or (opts.min_confidence > 0 and (view.confidence is not None or view.probs is not None))


def confidence_at(view: View, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
    """uint8 confidence (255 x the largest class probability) at pixels ``rows``, ``cols`` of
    ``view``: its confidence image, else the largest of its probabilities; None without either."""
    if view.confidence is not None:
        return view.confidence[rows, cols]
    if view.probs is not None:
        p = np.asarray(view.probs[rows, cols], dtype=np.float32).max(axis=1)
        return np.clip(np.floor(p * np.float32(255) + np.float32(0.5)), 0, 255).astype(np.uint8)
    return None


def bleeding(rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, bins: np.ndarray, px: int,
             tol: float, tol_rel: float, chosen: np.ndarray | None = None) -> np.ndarray:
    """Which of a view's votes (pixels ``rows``, ``cols``, camera ``depth``, label ``bins``) have a
    vote of the same label within ``px`` pixels (a disc) nearer by more than ``tol + tol_rel *
    depth``: their label is the nearer object's (``TransferOptions.bleed_px``). ``chosen``: only
    votes of these labels are asked about (a bool mask over the votes; None: all).

    >>> rows, cols = np.array([5, 5, 5]), np.array([5, 7, 20])
    >>> bleeding(rows, cols, np.array([10.0, 20.0, 20.0]), np.array([13, 13, 13]), 3, 0.5, 0.1).tolist()
    [False, True, False]
    """
    import cv2

    n = len(rows)
    out = np.zeros(n, dtype=np.bool_)
    if n < 2 or px <= 0:
        return out
    r0, c0 = int(rows.min()), int(cols.min())
    h, w = int(rows.max()) - r0 + 1, int(cols.max()) - c0 + 1
    rr, cc = rows - r0, cols - c0
    z = np.asarray(depth, dtype=np.float32)
    need = z - np.float32(tol) - np.float32(tol_rel) * z
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(px) + 1, 2 * int(px) + 1))
    for b in np.unique(bins if chosen is None else bins[chosen]):
        sel = np.flatnonzero(bins == b)
        if len(sel) < 2:
            continue
        nearest = np.full((h, w), np.inf, dtype=np.float32)
        np.minimum.at(nearest, (rr[sel], cc[sel]), z[sel])
        nearest = cv2.erode(nearest, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=float(np.inf))
        out[sel] = nearest[rr[sel], cc[sel]] < need[sel]
    return out


def vote_filter(qidx: np.ndarray, proj, view: View, opts: TransferOptions, st: ViewStats | None = None) -> np.ndarray:
    """Which of the votes ``qidx`` (indices into ``proj``, a view's visible points) survive the vote
    filters ``min_confidence`` and ``bleed_px`` (a bool mask over ``qidx``)."""
    keep = np.ones(len(qidx), dtype=np.bool_)
    if not len(qidx):
        return keep
    rows = np.floor(proj.v[qidx] + 0.5).astype(np.intp)
    cols = np.floor(proj.u[qidx] + 0.5).astype(np.intp)
    bins = view.labels[rows, cols]
    chosen = np.isin(bins, THING_BINS) if opts.filter_classes == "things" else None
    if opts.bleed_px > 0:
        bled = bleeding(rows, cols, proj.depth[qidx], bins, int(opts.bleed_px), opts.edge_tol, opts.edge_tol_rel,
                        chosen)
        keep &= ~bled
        if st is not None:
            st.bled += int(bled.sum())
    if opts.min_confidence > 0:
        conf = confidence_at(view, rows, cols)
        if conf is None:
            if st is not None:
                st.no_confidence += 1
        else:
            low = conf.astype(np.float64) < 255.0 * opts.min_confidence - 1e-9
            if chosen is not None:
                low &= chosen
            low &= keep
            keep &= ~low
            if st is not None:
                st.unsure += int(low.sum())
    return keep


def accumulate_view(xyz: np.ndarray, view: View, opts: TransferOptions, hist: np.ndarray,
                    phist: np.ndarray | None = None, grid_origin: np.ndarray | None = None,
                    rows: np.ndarray | None = None) -> ViewStats:
    """Add one view's votes to ``hist`` (and probabilities to ``phist``) for the points ``xyz``.

    ``rows`` (optional): the histogram row of each point (default: row i for point i).
    """
    st = ViewStats(window=len(xyz), candidates=len(xyz))
    if not len(xyz):
        return st
    cam, pose = view.camera, view.pose
    t0 = time.perf_counter()
    if opts.occlusion == "none" and phist is None and not _filters(opts, view):   # one fused pass: project, test, vote
        n_votes = cam.project_votes(xyz, pose, view.labels, hist, opts.min_depth, opts.max_range, rows=rows)
        st.in_image = st.votes = int(n_votes)
        st.no_confidence = int(opts.min_confidence > 0 and n_votes > 0)
        st.seconds["project"] += time.perf_counter() - t0
        return st
    proj = cam.project(xyz, pose)
    t1 = time.perf_counter()
    st.seconds["project"] += t1 - t0
    qidx, blocked = _decide(xyz, proj, cam, pose, opts, grid_origin, st, view.baseline)
    st.in_image = len(qidx)
    if blocked is not None:
        st.occluded = int(blocked.sum())
        qidx = qidx[~blocked]
    if opts.filters_votes:
        qidx = qidx[vote_filter(qidx, proj, view, opts, st)]
    t2 = time.perf_counter()
    st.seconds["occlusion"] += t2 - t1
    if rows is None:
        add_pixel_votes(hist, qidx, proj.u, proj.v, view.labels)
    else:
        _vote_rows(hist, rows, np.ascontiguousarray(qidx, dtype=np.int64), proj.u, proj.v, view.labels)
    if phist is not None and view.probs is not None and len(qidx):
        pr = np.floor(proj.v[qidx] + 0.5).astype(np.intp)
        pc = np.floor(proj.u[qidx] + 0.5).astype(np.intp)
        target = qidx if rows is None else rows[qidx]
        phist[target] += np.asarray(view.probs[pr, pc], dtype=np.float32)   # rows are unique per view
    st.votes = len(qidx)
    st.seconds["vote"] += time.perf_counter() - t2
    return st


class Blocks:
    """Bounding boxes of consecutive blocks of points (time order makes them small), for culling."""

    def __init__(self, xyz: np.ndarray | None = None, block: int = BLOCK):
        self.block = block
        self.lo = np.zeros((0, 3))
        self.hi = np.zeros((0, 3))
        self.start = np.zeros(0, dtype=np.int64)
        if xyz is not None:
            self.extend(xyz, 0)

    def extend(self, xyz: np.ndarray, offset: int) -> None:
        lo, hi = block_bounds(xyz, self.block)
        self.lo = np.concatenate([self.lo, lo])
        self.hi = np.concatenate([self.hi, hi])
        self.start = np.concatenate([self.start, offset + self.block * np.arange(len(lo), dtype=np.int64)])

    def drop_before(self, n: int) -> None:
        """Forget the points before index n (a whole number of leading blocks) and renumber."""
        keep = self.start >= n
        self.lo, self.hi, self.start = self.lo[keep], self.hi[keep], self.start[keep] - n


def accumulate_range(xyz: np.ndarray, lo: int, hi: int, blocks: Blocks | None, view: View, opts: TransferOptions,
                     hist: np.ndarray, phist: np.ndarray | None = None, grid_origin: np.ndarray | None = None,
                     row_map: np.ndarray | None = None) -> ViewStats:
    """:func:`accumulate_view` for the points [lo, hi) of time-sorted arrays, after block culling.

    ``row_map`` (optional): the histogram row of each point of ``xyz`` (default: the same index).
    """
    if blocks is None:
        blocks = Blocks(xyz[lo:hi])
        blocks.start += lo
    bounds = _bounds(view.camera)
    widen = np.sqrt(3.0) * opts.voxel_size * float(np.sqrt(1.0 + np.max(np.abs(bounds)) ** 2)) + 1e-6
    idx = candidates(blocks.lo, blocks.hi, blocks.start, lo, hi, view.camera, view.pose, opts.max_range, widen, bounds)
    if opts.occlusion == "none" and phist is None and not _filters(opts, view):
        # The fused kernel reads the candidates in place: no gather of their coordinates.
        st = ViewStats(window=hi - lo, candidates=len(idx))
        t0 = time.perf_counter()
        if len(idx):
            n_votes = view.camera.project_votes(xyz, view.pose, view.labels, hist, opts.min_depth, opts.max_range,
                                                index=idx, rows=row_map)
            st.in_image = st.votes = int(n_votes)
            st.no_confidence = int(opts.min_confidence > 0 and st.votes > 0)
        st.seconds["project"] += time.perf_counter() - t0
        return st
    sub = np.empty((len(idx), 3))
    _gather_rows3(np.ascontiguousarray(xyz), idx, sub)
    # Votes go straight into the rows of the full histogram: no gather / scatter of histograms.
    st = accumulate_view(sub, view, opts, hist, phist, grid_origin, rows=idx if row_map is None else row_map[idx])
    st.window = hi - lo
    return st


def transfer_labels(points, views: Iterable, occlusion: str = "raytrace", voxel_size: float = 0.10,
                    times: np.ndarray | None = None, options: TransferOptions | None = None,
                    soft: bool = False, return_stats: bool = False, scanner=None, **overrides):
    """Label histograms of ``points`` from ``views``.

    Parameters
    ----------
    points : (n, 3) world coordinates or a :class:`PointCloud`.
    views : iterable of :class:`View` or ``(camera, pose camera->world, labels[, time])``;
        labels are bins (H, W) 0..19 or probabilities (H, W, 20).
    occlusion, voxel_size, **overrides : fields of :class:`TransferOptions` (or pass ``options``).
    times : per-point times; with views that carry a time and ``time_window`` set, each view only
        considers the points within the window (``points`` need not be sorted).
    soft : also return the summed probabilities (n, 20) float32.
    scanner : where the points were scanned from, for the ``parallax`` margins: a trajectory
        (positions at the points' times, as lt-transfer does) or one (3,) position (a single
        frame: its LiDAR's origin, usually zeros). None: views keep their own ``baseline``
        (none: the margins as given).

    Returns the (n, 20) uint16 histogram; ``(hist, phist)`` with ``soft``; plus a
    :class:`ViewStats` total with ``return_stats``.
    """
    if options is None:
        options = TransferOptions(occlusion=occlusion, voxel_size=voxel_size, **overrides)
    elif overrides:
        options = replace(options, **overrides)
    if isinstance(points, PointCloud):
        if times is None and options.time_window is not None:
            times = points["gps_time"]
        xyz = points.xyz
    else:
        xyz = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    hist = np.zeros((n, NUM_BINS), dtype=np.uint16)
    phist = np.zeros((n, NUM_BINS), dtype=np.float32) if soft else None
    total = ViewStats()
    order = None
    if times is not None and options.time_window is not None:
        times = np.asarray(times, dtype=np.float64)
        if n > 1 and not bool(np.all(times[1:] >= times[:-1])):
            order = np.argsort(times, kind="stable")
            times = times[order]
            xyz = np.ascontiguousarray(xyz[order])
    origin = options.grid_origin(xyz.min(axis=0)) if n else np.zeros(3)
    blocks = Blocks(xyz)
    for item in views:
        view = as_view(item)
        lo, hi = 0, n
        if times is not None and options.time_window is not None and view.time is not None:
            lo, hi = time_slice(times, view.time, options.time_window)
        if scanner is not None and view.baseline is None:
            if hasattr(scanner, "pose_at"):
                b = scanner_baseline(view.pose.t, None if times is None else times[lo:hi], scanner)
            else:
                b = float(np.linalg.norm(np.asarray(view.pose.t, dtype=np.float64) - np.asarray(scanner, dtype=np.float64)))
            view = replace(view, baseline=b)
        # Votes land in the caller's row order: sorted row i is original row order[i].
        total.add(accumulate_range(xyz, lo, hi, blocks, view, options, hist, phist, origin, row_map=order))
    out = (hist, phist) if soft else hist
    if return_stats:
        return (*out, total) if soft else (out, total)
    return out


def result_fields(hist: np.ndarray, phist: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The per-point output fields of a transfer: hist_*, n_views, label, entropy, never_seen (+ phist_*)."""
    out = {name: hist[:, i] for i, name in enumerate(CITYSCAPES.field_names)}
    out.update(summary_fields(hist))
    if phist is not None:
        out.update({name: phist[:, i] for i, name in enumerate(SOFT_FIELD_NAMES)})
    return out

