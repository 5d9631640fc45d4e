"""Multi-campaign alignment: every campaign onto a reference campaign, tile by tile, with ICP.

The paper aligns all campaigns (strip adjustment) before counting voxel occupancy (section 3.2.3).
Here each campaign is registered to a reference campaign by Open3D's point-to-plane ICP with a
Tukey robust kernel, coarse to fine, separately in every fixed-origin x/y tile, so a georeferencing
error that drifts along a long trajectory is followed tile by tile.

The work is three maps over independent units (each a module-level function with plain arguments
that writes its own output, so :class:`toolkit.parallel.Executor` can run them anywhere):

1. :func:`voxel_sample_strip` (per strip): streams the strip, drops points whose label is a dynamic class
   (when a label field exists), and keeps one centroid per ``sample_voxel`` voxel, written per tile;
2. :func:`align_tile` (per campaign and tile): merges the samples, keeps planar-looking ones
   (ground, facades: static structure), runs multi-scale ICP against the reference's samples of the
   tile and its neighbours, and checks the result: enough overlap (fitness), convergence, a
   well-constrained solution (no sliding along a plain wall or road) and a plausible size. A tile
   that fails is reported with the reason and left unaligned (identity), never silently mis-aligned;
3. :func:`write_aligned_strip` (per strip, on request): applies the tile transforms.

Transforms map a campaign's world coordinates onto the reference's: ``p_ref = T @ p``
(:class:`toolkit.geometry.transforms.TileTransforms`, ``transforms.json``).

:func:`run` is the stage (what ``lt-align`` and the pipeline call): strips from a dataset and/or
strip directories (:func:`toolkit.strips.collect_strips`), one :class:`AlignOptions`, the reports
written into the output directory, an :class:`AlignReport` returned.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import uuid
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .errors import InputError, MissingDependencyError
from .geometry.grid import Grid
from .geometry.transforms import TRANSFORMS_FORMAT, TileTransforms
from .io.atomic import TMP_PREFIX, check_writable, write_text_atomic
from .io.las import LasSource, LasWriter
from .io.lock import output_lock
from .io.strips import StripRef, campaign_extents, check_common_frame, output_path
from .labels import CITYSCAPES
from .parallel import Executor
from .progress import log
from .strips import collect_strips, dataset_and_inputs

# Classes whose objects move between (or during) campaigns: their points are no static structure.
DYNAMIC_CLASSES = ("person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle")
REPORT_FILES = ("transforms.json", "align_report.json", "align_report.md")


def dynamic_train_ids() -> np.ndarray:
    """trainIds of :data:`DYNAMIC_CLASSES` (from the one label table)."""
    return np.array([CITYSCAPES.train_ids[CITYSCAPES.index(n)] for n in DYNAMIC_CLASSES], dtype=np.uint8)


# ---------------------------------------------------------------------------------------------
# Pass 1: per-strip samples
# ---------------------------------------------------------------------------------------------

_SAMPLE_DTYPE = np.dtype([("x", "f8"), ("y", "f8"), ("z", "f8"), ("n", "u4")])


@dataclass(frozen=True)
class SampleSummary:
    strip: int
    campaign: str
    points: int
    dynamic_dropped: int
    samples: int
    tiles: tuple


def _label_column(chunk, label_field: str | None):
    if label_field in (None, "", "none"):
        return None
    if label_field == "auto":
        for name in ("label", "gt_label"):
            if name in chunk:
                return chunk[name]
        return None
    if label_field not in chunk:
        raise InputError(label_field, "label field not in the strips", "pass --label-field auto, none or an existing field")
    return chunk[label_field]


def _voxel_centroids(xyz: np.ndarray, grid: Grid, weights: np.ndarray | None = None):
    """(tile x, tile y, centroid xyz, weight) of the occupied voxels of ``xyz``."""
    ix, iy, iz = grid.voxel_indices(xyz)
    tx, ty = grid.tile_of(ix, iy)
    keys = grid.pack_local(ix, iy, iz)
    order = np.lexsort((keys, ty, tx))
    tx, ty, keys = tx[order], ty[order], keys[order]
    w = np.ones(len(xyz)) if weights is None else np.asarray(weights, dtype=np.float64)[order]
    pts = xyz[order] * w[:, None]
    new = np.ones(len(keys), dtype=bool)
    new[1:] = (keys[1:] != keys[:-1]) | (tx[1:] != tx[:-1]) | (ty[1:] != ty[:-1])
    starts = np.flatnonzero(new)
    wsum = np.add.reduceat(w, starts) if len(starts) else np.zeros(0)
    cent = (np.add.reduceat(pts, starts, axis=0) / wsum[:, None]) if len(starts) else np.zeros((0, 3))
    return tx[starts], ty[starts], cent, wsum


def voxel_sample_strip(strip: StripRef, work_dir: str, sample_voxel: float, tile_size: float, tile_origin: tuple,
                 label_field: str | None = "auto", chunk_size: int = 1_000_000) -> SampleSummary:
    """Pass 1: one centroid per occupied ``sample_voxel`` voxel, written per tile under ``work_dir``."""
    grid = Grid(sample_voxel, tile_size, (tile_origin[0], tile_origin[1], 0.0))
    dyn = dynamic_train_ids()
    parts = []
    points = dropped = 0
    for chunk in LasSource(strip.path).chunks(chunk_size):
        chunk.check_finite(strip.path)
        points += len(chunk)
        labels = _label_column(chunk, label_field)
        if labels is not None:
            keep = ~np.isin(labels, dyn)
            dropped += int((~keep).sum())
            chunk = chunk[keep]
        if len(chunk):
            parts.append(_voxel_centroids(chunk.xyz, grid))
    tiles = []
    n_samples = 0
    if parts:
        tx = np.concatenate([p[0] for p in parts])
        ty = np.concatenate([p[1] for p in parts])
        cent = np.concatenate([p[2] for p in parts])
        w = np.concatenate([p[3] for p in parts])
        # Voxels cut by chunk borders appear more than once: merge them (weighted centroids).
        tx, ty, cent, w = _voxel_centroids(cent, grid, w)
        order = np.lexsort((ty, tx))
        tx, ty, cent, w = tx[order], ty[order], cent[order], w[order]
        bounds = np.flatnonzero(np.r_[True, (tx[1:] != tx[:-1]) | (ty[1:] != ty[:-1]), True])
        for a, b in zip(bounds[:-1], bounds[1:]):
            rec = np.zeros(b - a, dtype=_SAMPLE_DTYPE)
            rec["x"], rec["y"], rec["z"] = cent[a:b, 0], cent[a:b, 1], cent[a:b, 2]
            rec["n"] = w[a:b].astype(np.uint32)
            tile = (int(tx[a]), int(ty[a]))
            d = Path(work_dir) / f"c{strip.campaign_index}" / f"{tile[0]}_{tile[1]}"
            d.mkdir(parents=True, exist_ok=True)
            np.save(d / f"s{strip.index}.npy", rec, allow_pickle=False)
            tiles.append(tile)
            n_samples += b - a
    return SampleSummary(strip.index, strip.campaign, points, dropped, n_samples, tuple(tiles))


def _load_samples(work_dir: str, campaign_index: int, tiles) -> np.ndarray:
    parts = []
    for a, b in tiles:
        d = Path(work_dir) / f"c{campaign_index}" / f"{a}_{b}"
        if d.is_dir():
            for f in sorted(d.glob("s*.npy")):
                rec = np.load(f, allow_pickle=False)
                parts.append(np.stack([rec["x"], rec["y"], rec["z"], rec["n"].astype(np.float64)], axis=1))
    return np.concatenate(parts) if parts else np.zeros((0, 4))


# ---------------------------------------------------------------------------------------------
# Pass 2: ICP per tile
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AlignOptions:
    """The alignment stage's options: how tiles are aligned, when a tile's result is accepted, and
    what the stage writes. The one place their defaults live (lt-align's ``--help``, the pipeline's
    ``[align]`` table and :func:`run` all read them from here).

    ``reference``: the campaign the others are aligned onto ("" = the first); ``grid_origin``: x, y
    of a tile corner [m]; ``write_strips``: also write the aligned strips; ``chunk_size``: points
    per read / write block. ``align_report.json`` records the fields before ``reference``.
    """

    tile_size: float = 50.0
    sample_voxel: float = 0.1        # finest ICP scale [m]; the coarser scales are 2x and 4x
    max_offset: float = 1.0          # largest offset searched for [m] (coarsest correspondence distance)
    min_points: int = 500            # static samples needed in both campaigns of a tile
    min_fitness: float = 0.3         # fraction of source samples with a partner at the finest scale
    min_planarity: float = 0.5       # (l2 - l3) / l1 of the local covariance: planar structure only
    min_constraint: float = 0.002    # weakest direction's share of the point-to-plane information
    max_iterations: int = 60
    support: float | None = None     # margin [m] around a tile whose samples also inform it (None: tile_size / 2)
    neighbours: int = 16
    max_source_samples: int = 50_000  # source samples ICP uses per tile (a fixed random subset beyond)
    label_field: str | None = "auto"
    reference: str = ""
    grid_origin: tuple[float, float] = (0.0, 0.0)
    write_strips: bool = False
    chunk_size: int = 1_000_000

    def __post_init__(self):
        origin = tuple(self.grid_origin)
        if len(origin) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin) \
                or not np.isfinite(origin).all():
            raise InputError("--grid-origin", f"expected 'X,Y' in metres, got {self.grid_origin!r}",
                             "e.g. --grid-origin 0,0")
        object.__setattr__(self, "grid_origin", tuple(float(v) for v in origin))
        if not (isinstance(self.max_offset, (int, float)) and 0 < self.max_offset < float("inf")):
            raise InputError("--max-offset", f"must be > 0 metres, got {self.max_offset!r}",
                             "give the largest offset to search for, e.g. --max-offset 1.0")


# The options align_report.json records (what decides the transforms; as written before the stage
# options were one object).
_REPORTED_OPTIONS = ("tile_size", "sample_voxel", "max_offset", "min_points", "min_fitness", "min_planarity",
                     "min_constraint", "max_iterations", "support", "neighbours", "max_source_samples",
                     "label_field")


def _reported_options(opt: AlignOptions) -> dict:
    return {f.name: getattr(opt, f.name) for f in fields(opt) if f.name in _REPORTED_OPTIONS}


@dataclass(frozen=True)
class TileAlignment:
    """One campaign's alignment in one tile, as data (JSON-ready)."""

    campaign: str
    tile: tuple
    status: str                      # reference | aligned | too_little_overlap | not_converged | degenerate | implausible
    message: str
    source_samples: int
    target_samples: int
    fitness: float
    inlier_rmse: float
    point_to_plane_rmse: float
    converged: bool
    iterations: int
    constraint: float
    translation_m: float
    rotation_deg: float
    matrix: tuple                    # 4x4, row-major; identity unless status == aligned

    @property
    def aligned(self) -> bool:
        return self.status == "aligned"


def _rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def _o3d():
    try:
        import open3d as o3d
    except ImportError:
        raise MissingDependencyError("open3d", "ICP alignment (lt-align)", "open3d") from None
    except OSError as exc:  # libusb missing on Debian
        raise MissingDependencyError("open3d", f"ICP alignment ({exc}; apt-get install libusb-1.0-0)", "open3d") from None
    return o3d


def _symmetric_eigenvalues(C: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues of many symmetric 3x3 matrices (closed form, vectorised)."""
    q = np.trace(C, axis1=1, axis2=2) / 3.0
    p1 = C[:, 0, 1] ** 2 + C[:, 0, 2] ** 2 + C[:, 1, 2] ** 2
    p2 = (C[:, 0, 0] - q) ** 2 + (C[:, 1, 1] - q) ** 2 + (C[:, 2, 2] - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    safe = np.where(p > 0, p, 1.0)
    B = (C - q[:, None, None] * np.eye(3)) / safe[:, None, None]
    r = np.clip(np.linalg.det(B) / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    hi = q + 2.0 * p * np.cos(phi)
    lo = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return np.stack([lo, 3.0 * q - hi - lo, hi], axis=1)


def _local_structure(xyz: np.ndarray, k: int):
    """Normals and planarity from the covariance of each point's k nearest neighbours.

    Open3D's (C++, multithreaded) k-NN covariances and normals; the normals reuse the covariances.
    """
    o3d = _o3d()
    k = int(min(k, len(xyz)))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz, dtype=np.float64)))
    knn = o3d.geometry.KDTreeSearchParamKNN(k)
    pc.estimate_covariances(knn)
    pc.estimate_normals(knn)
    l3, l2, l1 = _symmetric_eigenvalues(np.asarray(pc.covariances)).T
    planarity = (l2 - l3) / np.maximum(l1, 1e-18)
    return np.asarray(pc.normals).copy(), planarity


def _planarity_at(xyz: np.ndarray, query: np.ndarray, k: int) -> np.ndarray:
    """Planarity (as in :func:`_local_structure`) of ``query`` points among their k neighbours in ``xyz``."""
    from scipy.spatial import cKDTree

    k = int(min(k, len(xyz)))
    _, idx = cKDTree(xyz).query(query, k=k)
    nb = xyz[idx]
    nb = nb - nb.mean(axis=1, keepdims=True)
    l3, l2, l1 = _symmetric_eigenvalues(np.einsum("nki,nkj->nij", nb, nb) / k).T
    return (l2 - l3) / np.maximum(l1, 1e-18)


def _icp_levels(opt: AlignOptions) -> list[tuple[float, float]]:
    s = opt.sample_voxel
    coarse = max(4 * s, opt.max_offset / 2)
    return [(coarse, max(opt.max_offset, 2 * coarse)), (2 * s, 4 * s), (s, 2 * s)]


def _constraint(src: np.ndarray, tgt: np.ndarray, normals: np.ndarray, max_dist: float) -> tuple[float, float, int]:
    """(weakest-direction information share, point-to-plane RMSE, pairs) of the final pairing."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(tgt).query(src, k=1, distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    if ok.sum() < 6:
        return 0.0, float("nan"), int(ok.sum())
    p, n = src[ok], normals[j[ok]]
    residual = np.einsum("ij,ij->i", p - tgt[j[ok]], n)
    c = p.mean(axis=0)
    L = np.sqrt(((p - c) ** 2).sum(axis=1).mean())
    J = np.hstack([np.cross(p - c, n) / max(L, 1e-9), n])
    evals = np.linalg.eigvalsh(J.T @ J / len(J))
    return float(max(evals[0], 0.0)), float(np.sqrt(np.mean(residual ** 2))), int(ok.sum())


def _identity_tuple():
    return tuple(tuple(float(v) for v in row) for row in np.eye(4))


def _down_sampled(o3d, xyz: np.ndarray, normals, voxel: float):
    """Voxel centroids (and unit mean normals) as a tensor cloud for ICP's coarse levels.

    Open3D's legacy voxel_down_sample: several times faster on CPU than the tensor one.
    """
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals))
    pc = pc.voxel_down_sample(voxel)
    out = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(pc.points)))
    if normals is not None:
        n = np.asarray(pc.normals)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        out.point.normals = o3d.core.Tensor(np.ascontiguousarray(n))
    return out


# Open3D's tensor ICP sums its normal equations in parallel threads in no fixed order, so two
# identical runs differ in the last bits of a transform (~1e-16 relative). Outputs are rounded far
# below any meaning — rotation entries to 1e-12, translations to 0.1 µm, statistics to 9
# significant digits — so identical runs write identical bytes (docs/reliability.md).
_ROT_DECIMALS, _TRANS_DECIMALS, _STAT_DIGITS = 12, 7, 9


def stable_float(v: float) -> float:
    return float(f"{v:.{_STAT_DIGITS}g}") if np.isfinite(v) else v


def stable_matrix(M: np.ndarray) -> tuple:
    M = np.asarray(M, dtype=np.float64)
    out = np.round(M, _ROT_DECIMALS)
    out[:3, 3] = np.round(M[:3, 3], _TRANS_DECIMALS)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return tuple(tuple(float(v) + 0.0 for v in row) for row in out)


def register_tile(source: np.ndarray, target: np.ndarray, opt: AlignOptions, campaign: str = "",
                  tile: tuple = (0, 0)) -> TileAlignment:
    """ICP of one tile's source samples onto the target samples (both (n, 3) world coordinates)."""
    o3d = _o3d()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    reg = o3d.t.pipelines.registration
    kernel_mod = reg.robust_kernel

    def result(status, message, **kw):
        kw = {k: stable_float(v) if isinstance(v, float) else v for k, v in kw.items()}
        base = dict(campaign=campaign, tile=tuple(tile), status=status, message=message,
                    source_samples=len(source), target_samples=len(target), fitness=0.0, inlier_rmse=float("nan"),
                    point_to_plane_rmse=float("nan"), converged=False, iterations=0, constraint=0.0,
                    translation_m=0.0, rotation_deg=0.0, matrix=_identity_tuple())
        base.update(kw)
        return TileAlignment(**base)

    if len(source) < opt.min_points or len(target) < opt.min_points:
        return result("too_little_overlap", f"{len(source)} source / {len(target)} reference samples "
                      f"(need {opt.min_points} each)")
    centre = np.floor(np.median(target, axis=0))  # local frame keeps float32-free precision in ICP
    src_l, tgt_l = source - centre, target - centre
    tgt_normals, tgt_planarity = _local_structure(tgt_l, opt.neighbours)
    if len(src_l) > opt.max_source_samples:
        # Tens of thousands of planar samples pin a tile's 6 parameters to far below a millimetre;
        # more only cost time. The subset's planarity still comes from all source neighbours.
        pick = np.sort(np.random.default_rng(0).choice(len(src_l), opt.max_source_samples, replace=False))
        src_planarity = _planarity_at(src_l, src_l[pick], opt.neighbours)
        src_l = src_l[pick]
    else:
        _, src_planarity = _local_structure(src_l, opt.neighbours)
    src_l = src_l[src_planarity >= opt.min_planarity]
    keep_t = tgt_planarity >= opt.min_planarity
    tgt_l, tgt_normals = tgt_l[keep_t], tgt_normals[keep_t]
    if len(src_l) < opt.min_points or len(tgt_l) < opt.min_points:
        return result("too_little_overlap", f"only {len(src_l)} source / {len(tgt_l)} reference samples are "
                      f"planar (need {opt.min_points} each)", source_samples=len(src_l), target_samples=len(tgt_l))
    core = o3d.core
    src_pc = o3d.t.geometry.PointCloud(core.Tensor(np.ascontiguousarray(src_l)))
    tgt_pc = o3d.t.geometry.PointCloud(core.Tensor(np.ascontiguousarray(tgt_l)))
    tgt_pc.point.normals = core.Tensor(np.ascontiguousarray(tgt_normals))
    T = core.Tensor(np.eye(4))
    res = None
    iterations = 0
    levels = _icp_levels(opt)
    for i, (voxel, dist) in enumerate(levels):
        last = i == len(levels) - 1
        s = src_pc if last else _down_sampled(o3d, src_l, None, voxel)
        t = tgt_pc if last else _down_sampled(o3d, tgt_l, tgt_normals, voxel)
        method = reg.TransformationEstimationPointToPlane(
            kernel_mod.RobustKernel(kernel_mod.RobustKernelMethod.TukeyLoss, dist))
        res = reg.icp(s, t, dist, T, method, reg.ICPConvergenceCriteria(1e-7, 1e-7, opt.max_iterations))
        T = res.transformation
        iterations += int(res.num_iterations)
    M_local = T.numpy()
    fitness, rmse, converged = float(res.fitness), float(res.inlier_rmse), bool(res.converged)
    moved = src_l @ M_local[:3, :3].T + M_local[:3, 3]
    constraint, p2p, _ = _constraint(moved, tgt_l, tgt_normals, levels[-1][1])
    C = np.eye(4)
    C[:3, 3] = centre
    M = C @ M_local @ np.linalg.inv(C)
    trans = float(np.linalg.norm(M_local[:3, 3]))   # the shift at the tile's centre
    rot = _rotation_angle_deg(M_local[:3, :3])
    stats = dict(source_samples=len(src_l), target_samples=len(tgt_l), fitness=fitness, inlier_rmse=rmse,
                 point_to_plane_rmse=p2p, converged=converged, iterations=iterations, constraint=constraint,
                 translation_m=trans, rotation_deg=rot)
    if fitness < opt.min_fitness:
        return result("too_little_overlap", f"fitness {fitness:.3f} < {opt.min_fitness}", **stats)
    if constraint < opt.min_constraint:
        return result("degenerate", f"structure constrains one direction too weakly ({constraint:.2e} < "
                      f"{opt.min_constraint}): e.g. only road or one plain wall", **stats)
    if not converged:
        return result("not_converged", f"ICP did not converge in {opt.max_iterations} iterations at the finest scale",
                      **stats)
    if trans > opt.max_offset:
        return result("implausible", f"offset {trans:.3f} m exceeds --max-offset {opt.max_offset} m", **stats)
    return result("aligned", "", matrix=stable_matrix(M), **stats)


def align_tile(task: dict) -> TileAlignment:
    """Pass 2: align one campaign's tile to the reference (samples from pass 1).

    ``task``: campaign, campaign_index, reference_index, tile (tx, ty), work_dir, tile_origin, options.
    """
    opt: AlignOptions = task["options"]
    a, b = task["tile"]
    support = opt.tile_size / 2 if opt.support is None else opt.support
    reach = int(np.ceil((support + opt.max_offset + 2 * opt.sample_voxel) / opt.tile_size))
    neighbourhood = [(a + i, b + j) for i in range(-reach, reach + 1) for j in range(-reach, reach + 1)]
    x0 = task["tile_origin"][0] + opt.tile_size * a
    y0 = task["tile_origin"][1] + opt.tile_size * b

    def crop(pts, m):
        return pts[(pts[:, 0] >= x0 - m) & (pts[:, 0] < x0 + opt.tile_size + m)
                   & (pts[:, 1] >= y0 - m) & (pts[:, 1] < y0 + opt.tile_size + m)]

    # The tile's transform is estimated from the tile plus a support margin: partial tiles at the
    # ends of a street stay well constrained and neighbouring transforms agree where they meet.
    own = _load_samples(task["work_dir"], task["campaign_index"], [(a, b)])
    if len(own) < opt.min_points:
        ref_own = _load_samples(task["work_dir"], task["reference_index"], [(a, b)])
        return TileAlignment(task["campaign"], (a, b), "too_little_overlap",
                             f"{len(own)} samples of this campaign in the tile (need {opt.min_points})",
                             len(own), len(ref_own), 0.0, float("nan"), float("nan"), False, 0, 0.0, 0.0, 0.0,
                             _identity_tuple())
    src = crop(_load_samples(task["work_dir"], task["campaign_index"], neighbourhood), support)
    # Reference samples reach a little farther, for source points near the edge.
    tgt = crop(_load_samples(task["work_dir"], task["reference_index"], neighbourhood),
               support + opt.max_offset + 2 * opt.sample_voxel)
    return register_tile(src[:, :3], tgt[:, :3], opt, task["campaign"], (a, b))


# ---------------------------------------------------------------------------------------------
# The whole run
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CampaignSummary:
    campaign: str
    tiles: int
    aligned: int
    by_status: dict
    median_translation_m: float
    median_rotation_deg: float


@dataclass(frozen=True)
class AlignReport:
    """What the alignment found: per campaign and tile, the transform or why there is none.

    :meth:`to_dict` is ``align_report.json``, :meth:`markdown` ``align_report.md``,
    :meth:`transforms_json` ``transforms.json``; ``outputs`` names the files :func:`run` wrote.
    """

    reference: str
    campaigns: tuple
    options: dict
    tile_origin: tuple
    summaries: tuple                 # CampaignSummary per campaign
    tiles: tuple                     # TileAlignment per (campaign, tile)
    strips: tuple                    # SampleSummary per strip
    outputs: dict = field(default_factory=dict, compare=False)   # name -> path written by run()

    def to_dict(self) -> dict:
        out = asdict(self)
        del out["outputs"]
        return out

    def summary_lines(self) -> list[str]:
        """One line per campaign: tiles aligned, median shift and rotation (what lt-align prints)."""
        return [f"{s.campaign}: {s.aligned}/{s.tiles} tiles aligned, median shift {s.median_translation_m:.4f} m, "
                f"rotation {s.median_rotation_deg:.5f} deg" for s in self.summaries]

    def transforms(self) -> dict[str, TileTransforms]:
        out = {}
        for c in self.campaigns:
            mats = {t.tile: np.asarray(t.matrix) for t in self.tiles if t.campaign == c and t.aligned}
            out[c] = TileTransforms(self.options["tile_size"], self.tile_origin, mats)
        return out

    def transforms_json(self) -> dict:
        return {"format": TRANSFORMS_FORMAT, "reference": self.reference, "tile_size": self.options["tile_size"],
                "tile_origin": list(self.tile_origin),
                "campaigns": {c: tt.to_json() for c, tt in self.transforms().items()}}

    def markdown(self) -> str:
        lines = [f"# Alignment onto `{self.reference}`", "",
                 f"Tiles of {self.options['tile_size']} m; ICP point-to-plane (Tukey), scales "
                 f"{', '.join(f'{v:g}' for v, _ in _icp_levels(AlignOptions(**self.options)))} m.", "",
                 "| campaign | tiles | aligned | median shift [m] | median rotation [deg] | other |",
                 "|---|---|---|---|---|---|"]
        for s in self.summaries:
            other = ", ".join(f"{k}: {v}" for k, v in sorted(s.by_status.items()) if k not in ("aligned", "reference"))
            lines.append(f"| {s.campaign} | {s.tiles} | {s.aligned} | {s.median_translation_m:.4f} | "
                         f"{s.median_rotation_deg:.5f} | {other or '-'} |")
        bad = [t for t in self.tiles if t.status not in ("aligned", "reference")]
        if bad:
            lines += ["", "## Tiles left unaligned", "", "| campaign | tile | status | why |", "|---|---|---|---|"]
            lines += [f"| {t.campaign} | {t.tile[0]},{t.tile[1]} | {t.status} | {t.message} |" for t in bad]
        return "\n".join(lines) + "\n"


def _summaries(campaigns, tiles) -> tuple:
    out = []
    for c in campaigns:
        ts = [t for t in tiles if t.campaign == c]
        status: dict[str, int] = {}
        for t in ts:
            status[t.status] = status.get(t.status, 0) + 1
        al = [t for t in ts if t.aligned or t.status == "reference"]
        out.append(CampaignSummary(c, len(ts), len(al), status,
                                   float(np.median([t.translation_m for t in al])) if al else float("nan"),
                                   float(np.median([t.rotation_deg for t in al])) if al else float("nan")))
    return tuple(out)


def align_campaigns(strips: list[StripRef], campaigns: list[str], reference: str | None, opt: AlignOptions,
                    work_root, executor=None, tile_origin: tuple = (0.0, 0.0)) -> AlignReport:
    """Align every campaign to ``reference`` (default: the first); returns the report (nothing written)."""
    from .parallel import Executor

    reference = reference or campaigns[0]
    if reference not in campaigns:
        raise InputError("--reference", f"no campaign {reference!r}", f"use one of {campaigns}")
    ref_index = campaigns.index(reference)
    extents = campaign_extents(strips, campaigns)
    check_common_frame(extents, reference, opt.max_offset)
    Grid(opt.sample_voxel, opt.tile_size)  # validates the sizes before any work
    work = Path(work_root) / f"{TMP_PREFIX}align-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    ex = executor or Executor("sync")
    try:
        samples = ex.map(voxel_sample_strip, strips, desc="sample strips", unit="strip", work_dir=str(work),
                         sample_voxel=opt.sample_voxel, tile_size=opt.tile_size, tile_origin=tile_origin,
                         label_field=opt.label_field, chunk_size=opt.chunk_size)
        tiles_of: dict[int, set] = {i: set() for i in range(len(campaigns))}
        for s, ref in zip(samples, strips):
            tiles_of[ref.campaign_index].update(s.tiles)
        results: list[TileAlignment] = []
        for t in sorted(tiles_of[ref_index]):
            results.append(TileAlignment(reference, t, "reference", "", 0, 0, 1.0, 0.0, 0.0, True, 0, 1.0, 0.0, 0.0,
                                         _identity_tuple()))
        tasks = [dict(campaign=c, campaign_index=i, reference_index=ref_index, tile=t, work_dir=str(work),
                      tile_origin=tile_origin, options=opt)
                 for i, c in enumerate(campaigns) if i != ref_index for t in sorted(tiles_of[i])]
        results += ex.map(align_tile, tasks, desc="align tiles", unit="tile")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return AlignReport(reference, tuple(campaigns), _reported_options(opt), tuple(tile_origin),
                           _summaries(campaigns, results), tuple(results), tuple(samples))


def check_every_campaign_aligned(report: AlignReport, report_path) -> None:
    """A campaign with no aligned tile at all is an input problem: say so (after the report is written)."""
    for s in report.summaries:
        if s.campaign != report.reference and s.aligned == 0:
            why = ", ".join(f"{k}: {v}" for k, v in sorted(s.by_status.items())) or "no tiles"
            raise InputError(s.campaign, f"no tile could be aligned to the reference {report.reference!r} ({why})",
                             f"see {report_path}; the campaign may not overlap the reference")


def write_report(report: AlignReport, out_dir, overwrite: bool = False) -> dict[str, Path]:
    out_dir = Path(out_dir)
    paths = {"transforms": out_dir / "transforms.json", "report": out_dir / "align_report.json",
             "markdown": out_dir / "align_report.md"}
    write_text_atomic(paths["transforms"], json.dumps(report.transforms_json(), indent=1), overwrite=overwrite)
    write_text_atomic(paths["report"], json.dumps(report.to_dict(), indent=1, default=_json_default),
                      overwrite=overwrite)
    write_text_atomic(paths["markdown"], report.markdown(), overwrite=overwrite)
    return paths


def _json_default(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v).__name__)


# ---------------------------------------------------------------------------------------------
# Pass 3: aligned strips
# ---------------------------------------------------------------------------------------------

def write_aligned_strip(strip: StripRef, out_dir: str, transforms: TileTransforms, overwrite: bool = False,
                        chunk_size: int = 1_000_000, creation_date=None) -> str:
    """Write ``strip`` with every point moved by its tile's transform; all fields kept."""
    dst = output_path(out_dir, Path(strip.relative))
    src = LasSource(strip.path)
    with LasWriter(dst, overwrite=overwrite, epsg=_epsg_of(src), creation_date=creation_date) as w:
        for chunk in src.chunks(chunk_size):
            xyz = transforms.apply(chunk.xyz)
            chunk["x"], chunk["y"], chunk["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
            w.write(chunk)
    return str(dst)


def _epsg_of(src: LasSource) -> int | None:
    crs = src.summary().crs
    if crs and crs.startswith("EPSG:"):
        return int(crs.split(":")[1])
    return None


def _write_aligned(item, out_dir: str, overwrite: bool, chunk_size: int, creation_date) -> str:
    strip, transforms = item
    return write_aligned_strip(strip, out_dir, transforms, overwrite, chunk_size, creation_date)


# ---------------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------------

def run(inputs=None, out=None, options: AlignOptions | None = None, *, dataset=None, executor=None,
        overwrite: bool = False, creation_date=None) -> AlignReport:
    """Align every campaign onto the reference; write ``transforms.json``, ``align_report.json`` /
    ``.md`` (and with ``options.write_strips`` the aligned strips) into ``out``.

    ``inputs``: strip directories laid out ``<dir>/<campaign>/<strip>.laz`` (a path or a list), or a
    dataset (an opened :class:`~toolkit.dataset.Dataset`, its directory or its ``dataset.toml``);
    ``dataset=`` adds a manifest to strip directories (campaign order and names from it).
    ``executor``: a :class:`~toolkit.parallel.Executor` (None: in-process). ``creation_date``: the
    LAS header date of the aligned strips (None: today). Every output is checked for collisions
    before anything is written (:class:`~toolkit.errors.OutputExistsError` unless ``overwrite``).
    A campaign none of whose tiles could be aligned is an :class:`~toolkit.errors.InputError`,
    raised after the reports are written.
    """
    opt = AlignOptions() if options is None else options
    dataset, inputs = dataset_and_inputs(inputs, dataset)
    if out is None:
        raise InputError("--out", "no output directory given", "pass --out DIR")
    out = Path(out)
    with output_lock(out, "lt-align"):
        for name in REPORT_FILES:
            check_writable(out / name, overwrite)
        strips, campaigns, _ = collect_strips(dataset, inputs)
        if opt.write_strips:
            for s in strips:
                check_writable(output_path(out, Path(s.relative)), overwrite)
        out.mkdir(parents=True, exist_ok=True)
        ex = executor or Executor("sync")
        with ex if ex.client is None else contextlib.nullcontext():
            report = align_campaigns(strips, campaigns, opt.reference or None, opt, out, ex, tuple(opt.grid_origin))
            paths = write_report(report, out, overwrite=overwrite)
            for line in report.summary_lines():
                log.warning("%s", line)
            check_every_campaign_aligned(report, paths["report"])
            if opt.write_strips:
                transforms = report.transforms()
                ex.map(_write_aligned, [(s, transforms[s.campaign]) for s in strips], desc="write aligned strips",
                       unit="strip", out_dir=str(out), overwrite=overwrite, chunk_size=opt.chunk_size,
                       creation_date=creation_date)
    return replace(report, outputs=paths)
