"""How real is the simulated street's geometry? Shape features real against simulated, sim -> real.

Real geometry: labelled Velodyne scans in the SemanticKITTI layout (``velodyne/NNNNNN.bin`` float32
x, y, z, reflectance; ``labels/NNNNNN.label`` uint32, semantic id in the low 16 bits), mapped to
Cityscapes trainIds (:data:`SEMANTICKITTI_TO_TRAINID`). Simulated geometry (:func:`simulated_cloud`):
by default one sweep a second of an HDL-64E-style rotating scanner on the van
(:class:`toolkit.simulate.lidar.Velodyne`, :func:`simulated_sweeps`), each sweep cut, thinned and
featured on its own like a real scan; or (``scanner="profile"``) one campaign's two profile scanners
over a stretch of a preset's street, cast directly (:func:`simulated_points`) and featured as one cloud.

The two scanners sample space differently (a rotating 64-beam HDL-64E at one place against two
profile scanners driven along the street), so both clouds are first limited to what an HDL-64E
sees — ``max_range`` metres horizontally from the sensor (the scanner's position at each pulse
for the simulator) and its vertical field of view (:data:`HDL64_ELEVATION`, +2° to -24.9° from
the sensor; the profile scanners see whole façades and crowns above it) — then **thinned to one
point per ``voxel``** (the first point of each 10 cm voxel; its label); the features are computed
the same way on both: the cube covariance features of :func:`toolkit.features.geometry_features`
(3 x 3 x 3 voxels of ``cell``) — planarity, linearity, verticality (1 - |normal z|), the height
spread, the height over the cube's mean, the height above the local ground — and the local
density (log of the thinned points in the cube).

:func:`compare` gives per feature and class the Kolmogorov-Smirnov statistic (0: the same
distribution, 1: disjoint) and the 1-D Wasserstein distance between real and simulated values;
:func:`transfer_scores` trains a geometry-only LightGBM classifier (these features, no label
histogram; the classes of SemanticKITTI's label set, :data:`REAL_LABEL_SET`, equal class weights)
on the simulated points and applies it to every real scan (sim -> real, the mean over the scans),
next to models trained on one real scan and tested on each other one (real -> real, the mean over
the ordered pairs): mean IoU over the classes present in the test scan that the simulator has,
and over those with at least :data:`MIN_SUPPORT` points. The three scans lie within 1.4 m of each
other, so real -> real is also scored spatially disjoint (train on one colour of an 8 m
checkerboard of one scan, test on the other colour of another; sim -> real on the same test
squares). The simulated sweeps are turned into the frame of a car leaning with its lane's cross
slope (:func:`lean_matrix`), as a real scan's points are in its sensor's frame.
:func:`realism_report` writes all of it (JSON, Markdown with the sim -> real confusion, a figure).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .evaluation import iou_from_confusion
from .features import geometry_features, neighbourhood_sums, voxel_keys
from .io.atomic import write_text_atomic
from .labels import CITYSCAPES, VOID_TRAIN_ID as VOID

# SemanticKITTI semantic id -> Cityscapes trainId (the sample's README; 255 ignore).
SEMANTICKITTI_TO_TRAINID = {40: 0, 60: 0, 48: 1, 50: 2, 51: 4, 80: 5, 81: 7, 70: 8, 71: 8, 72: 9, 30: 11, 254: 11,
                            31: 12, 32: 12, 253: 12, 255: 12, 10: 13, 252: 13, 18: 14, 258: 14, 13: 15, 257: 15,
                            16: 16, 256: 16, 15: 17, 11: 18}
# Classes the simulator builds (the paper's 14); real points of other classes are left out of scoring.
SIM_CLASSES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 18)
FEATURES = ("planarity", "linearity", "verticality", "height_spread", "height_in_cube", "height_above_ground",
            "density")
HDL64_ELEVATION = (-24.9, 2.0)   # degrees: the HDL-64E's vertical field of view
# The trainIds SemanticKITTI's label set can give (its README's table) among the simulator's: a
# geometry model meant for such data is trained on these only (no wall, no traffic light class).
REAL_LABEL_SET = tuple(sorted(set(SEMANTICKITTI_TO_TRAINID.values()) & set(SIM_CLASSES)))
MIN_SUPPORT = 50                 # test points a class needs to count in the "supported" mean


@dataclass
class Cloud:
    """Thinned points with their trainIds and shape features."""

    name: str
    xyz: np.ndarray
    label: np.ndarray
    X: np.ndarray            # (n, len(FEATURES)) float32


def map_semantickitti(raw: np.ndarray) -> np.ndarray:
    lut = np.full(1 << 16, VOID, np.uint8)
    for k, v in SEMANTICKITTI_TO_TRAINID.items():
        lut[k] = v
    return lut[np.asarray(raw, np.uint32) & 0xFFFF]


def read_semantickitti(root) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, xyz float64 (n, 3), trainId uint8 (n,)) of every labelled scan under ``root``."""
    root = Path(root)
    velo, labels = root / "velodyne", root / "labels"
    if not velo.is_dir() or not labels.is_dir():
        raise InputError(root, "no velodyne/ and labels/ directories (SemanticKITTI layout)",
                         "pass the directory that holds velodyne/NNNNNN.bin and labels/NNNNNN.label")
    out = []
    for b in sorted(velo.glob("*.bin")):
        lab = labels / (b.stem + ".label")
        if not lab.is_file():
            continue
        pts = np.fromfile(b, np.float32)
        raw = np.fromfile(lab, np.uint32)
        if pts.size % 4 or pts.size // 4 != raw.size:
            raise InputError(b, f"{pts.size // 4} points but {raw.size} labels", "the scan and its labels differ")
        out.append((b.stem, pts.reshape(-1, 4)[:, :3].astype(np.float64), map_semantickitti(raw)))
    if not out:
        raise InputError(root, "no scan with a label file", "check the directory")
    return out


def thin(xyz: np.ndarray, label: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (the first) per ``voxel``-sized voxel, with its label."""
    if not len(xyz):
        return xyz, label
    _, first = np.unique(voxel_keys(xyz, voxel), return_index=True)
    first = np.sort(first)
    return xyz[first], label[first]


def shape_features(xyz: np.ndarray, cell: float = 0.5) -> np.ndarray:
    """(n, len(FEATURES)) float32 of thinned points (see the module docstring)."""
    g = geometry_features(xyz, cell)
    _, counts = neighbourhood_sums(xyz, np.zeros((len(xyz), 1)), cell)
    out = np.empty((len(xyz), len(FEATURES)), np.float32)
    out[:, 0] = g[:, 2]                 # planarity
    out[:, 1] = g[:, 1]                 # linearity
    out[:, 2] = 1.0 - g[:, 0]           # verticality of the surface (1: a wall, 0: the ground)
    out[:, 3] = g[:, 3]                 # height spread in the cube
    out[:, 4] = g[:, 4]                 # height over the cube's mean
    out[:, 5] = g[:, 5]                 # height above the local ground
    out[:, 6] = np.log1p(counts)
    return out


def prepare(name: str, xyz, label, origin=None, voxel: float = 0.1, cell: float = 0.5,
            max_range: float = 25.0, min_range: float = 2.5, elevation=HDL64_ELEVATION) -> Cloud:
    """Range and field-of-view limits (from ``origin``: one (3,) sensor position or one per
    point; default the coordinate origin, a Velodyne scan's sensor), thinning, features."""
    xyz, label = np.asarray(xyz, np.float64), np.asarray(label, np.uint8)
    o = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    d = xyz - o
    r = np.linalg.norm(d[:, :2], axis=1)
    keep = (r <= max_range) & (r >= min_range)
    if elevation is not None:
        el = np.degrees(np.arctan2(d[:, 2], np.maximum(r, 1e-9)))
        keep &= (el >= elevation[0]) & (el <= elevation[1])
    xyz, label = thin(xyz[keep], label[keep], voxel)
    return Cloud(name, xyz, label, shape_features(xyz, cell))


def simulated_points(cfg, seed: int = 7, seconds: float = 8.0, start: float | None = None, campaign: int = 0):
    """Street-frame points, trainIds and sensor positions of one campaign's scanners over ``seconds``
    from ``start`` (default: the middle of the drive); the preset's range noise applies."""
    from .simulate.campaign import setup_campaign
    from .simulate.lidar import scan
    setup = setup_campaign(cfg, seed, campaign)
    t0 = max(0.0, 0.5 * (setup.duration - seconds)) if start is None else float(start)
    t1 = min(setup.duration, t0 + seconds)
    xyz, lab, org = [], [], []
    for k, sc in enumerate(setup.scanners):
        rng = np.random.default_rng([int(seed), 0x5EA1, k])
        for part in scan(setup.world, setup.drive, sc, t0, t1, cfg.noise.label_policy, cfg.noise.range, rng,
                         edge_mix=cfg.edge_mix):
            xyz.append(part["xyz"])
            lab.append(part["label"].astype(np.uint8))
            org.append(part["origin"])
    if not xyz:
        raise InputError("simulator", "no laser returns in the chosen span", "scan a longer span")
    return np.concatenate(xyz), np.concatenate(lab), np.concatenate(org)



KITTI_VELODYNE_HEIGHT = 1.73     # m: the KITTI car's HDL-64E above the road


def lean_matrix(layout) -> np.ndarray:
    """Street frame -> the frame of a car in the right lane of ``layout``'s road (3 x 3, about x).

    The van keeps level in the simulator; on a cambered road a real car right of the crown has
    its left wheels higher: it rolls by the cross slope, atan(camber / half width), and its
    sensor sees the street tilted the other way. Identity for a flat road."""
    from .simulate.scene import ROAD_HALF, road_camber
    roll = float(np.arctan(road_camber(layout) / ROAD_HALF))
    c, s = np.cos(roll), np.sin(roll)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])      # Rx(-roll)


def simulated_sweeps(cfg, seed: int = 7, seconds: float = 8.0, start: float | None = None, campaign: int = 0,
                     every: float = 1.0, scanner=None, lean: bool = True) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """One rotating multi-beam sweep (:class:`toolkit.simulate.lidar.Velodyne`, HDL-64E style, on
    the van's roof at the KITTI car's 1.73 m) every ``every`` seconds over ``seconds`` of one
    campaign (default: the middle of the drive): per sweep street-frame points, trainIds and the
    sensor position at the sweep's middle. The preset's range noise and edge mixing apply. With
    ``lean`` (default) the points are turned into the frame of a sensor on a car that leans with
    its lane's cross slope (a cambered road's; none on a flat one), as a real scan's are."""
    from .simulate.campaign import setup_campaign
    from .simulate.lidar import Velodyne, scan
    from .simulate.motion import BODY_HEIGHT
    setup = setup_campaign(cfg, seed, campaign)
    sc = scanner or Velodyne("velodyne", (0.0, 0.0, KITTI_VELODYNE_HEIGHT - BODY_HEIGHT), max_range=cfg.max_range)
    roll_matrix = lean_matrix(cfg.layout)
    roll = lean and not np.array_equal(roll_matrix, np.eye(3))
    span = 1.0 / sc.rotation_rate
    t0 = max(0.0, 0.5 * (setup.duration - seconds)) if start is None else float(start)
    t1 = min(setup.duration - span, t0 + seconds)
    out = []
    for k, ts in enumerate(np.arange(t0, t1 + 1e-9, every)):
        rng = np.random.default_rng([int(seed), 0x7E10, k])
        parts = list(scan(setup.world, setup.drive, sc, float(ts), float(ts) + span, cfg.noise.label_policy,
                          cfg.noise.range, rng, edge_mix=cfg.edge_mix))
        if not parts:
            continue
        xyz = np.concatenate([q["xyz"] for q in parts])
        lab = np.concatenate([q["label"] for q in parts]).astype(np.uint8)
        org = np.concatenate([q["origin"] for q in parts])
        o = org[len(org) // 2]
        if roll:
            # The sensor's frame (as a real scan's points are): a car on a cambered road leans
            # with the lane's cross slope, so the street beyond looks tilted to its sensor.
            xyz = o + (xyz - o) @ roll_matrix.T
        out.append((xyz, lab, o))
    if not out:
        raise InputError("simulator", "no laser returns in the chosen span", "scan a longer span")
    return out


def concat_clouds(name: str, clouds: list[Cloud]) -> Cloud:
    """Clouds prepared one by one (each sweep its own density and features) as one training set."""
    return Cloud(name, np.concatenate([c.xyz for c in clouds]), np.concatenate([c.label for c in clouds]),
                 np.concatenate([c.X for c in clouds]))


def _present(label, classes=SIM_CLASSES) -> list[int]:
    u = np.unique(label)
    return [int(c) for c in u if c in classes]


def compare(real: list[Cloud], sim: Cloud, min_points: int = 50) -> dict:
    """Per class present in both and per feature: KS statistic and Wasserstein distance."""
    from scipy.stats import ks_2samp, wasserstein_distance
    rl = np.concatenate([c.label for c in real])
    rX = np.concatenate([c.X for c in real])
    out = {}
    for c in _present(rl):
        r_sel, s_sel = rl == c, sim.label == c
        if r_sel.sum() < min_points or s_sel.sum() < min_points:
            continue
        name = CITYSCAPES.names[c]
        out[name] = {"real_points": int(r_sel.sum()), "sim_points": int(s_sel.sum())}
        for j, f in enumerate(FEATURES):
            a, b = rX[r_sel, j], sim.X[s_sel, j]
            out[name][f] = {"ks": float(ks_2samp(a, b).statistic), "wasserstein": float(wasserstein_distance(a, b)),
                            "real_median": float(np.median(a)), "sim_median": float(np.median(b))}
    return out


def _balanced(label, cap: int, rng) -> np.ndarray:
    idx = []
    for c in np.unique(label):
        sel = np.flatnonzero(label == c)
        idx.append(sel if len(sel) <= cap else rng.choice(sel, cap, replace=False))
    return np.sort(np.concatenate(idx))


def train_geometry_model(cloud: Cloud, cap: int = 5_000, seed: int = 0, n_estimators: int = 60,
                         classes=SIM_CLASSES, balance: str = "sqrt"):
    """LightGBM multiclass on the shape features of the points of ``classes`` (at most ``cap``
    points per class; weights n_c^-0.5 with ``balance="sqrt"``, n_c^-1 — every class the same
    total weight, no prior from the training street's class shares — with ``"full"``)."""
    from lightgbm import LGBMClassifier
    if balance not in ("sqrt", "full"):
        raise InputError("balance", f"unknown class balance {balance!r}", "use 'sqrt' or 'full'")
    ok = np.isin(cloud.label, classes)
    X, y = cloud.X[ok], cloud.label[ok]
    rng = np.random.default_rng(seed)
    pick = _balanced(y, cap, rng)
    X, y = X[pick], y[pick]
    _, inv, counts = np.unique(y, return_inverse=True, return_counts=True)
    w = counts[inv].astype(np.float64) ** (-0.5 if balance == "sqrt" else -1.0)
    m = LGBMClassifier(objective="multiclass", n_estimators=n_estimators, learning_rate=0.1, num_leaves=31,
                       max_depth=8, min_child_samples=20, subsample=0.8, subsample_freq=1, colsample_bytree=0.8,
                       verbose=-1, n_jobs=1, random_state=seed)
    m.fit(X, y, sample_weight=w / w.mean())
    return m


def confusion(model, cloud: Cloud, mask=None) -> np.ndarray:
    """19 x 19 confusion (rows truth, columns prediction) over the points of the simulator's classes."""
    ok = np.isin(cloud.label, SIM_CLASSES) if mask is None else mask & np.isin(cloud.label, SIM_CLASSES)
    truth = cloud.label[ok].astype(np.int64)
    pred = np.asarray(model.predict(cloud.X[ok]), np.int64) if ok.any() else np.zeros(0, np.int64)
    return np.bincount(truth * 19 + pred, minlength=19 * 19).reshape(19, 19)


def score(model, cloud: Cloud, mask=None, min_support: int = MIN_SUPPORT) -> dict:
    """Mean IoU over the classes present in ``cloud`` (among the simulator's), per-class IoU and
    support; ``mean_iou_supported`` over the classes with at least ``min_support`` points."""
    cm = confusion(model, cloud, mask)
    iou = iou_from_confusion(cm)
    support = cm.sum(axis=1)
    present = [c for c in SIM_CLASSES if support[c] > 0]
    per = {CITYSCAPES.names[c]: float(np.nan_to_num(iou[c])) for c in present}
    sup = {CITYSCAPES.names[c]: int(support[c]) for c in present}
    big = [per[CITYSCAPES.names[c]] for c in present if support[c] >= min_support]
    return {"mean_iou": float(np.mean(list(per.values()))) if per else float("nan"), "iou": per,
            "support": sup, "mean_iou_supported": float(np.mean(big)) if big else float("nan"),
            "points": int(support.sum()), "classes": len(present)}


def _mean_scores(runs: list[dict], names: list[str]) -> dict:
    """The mean of several :func:`score` results (per class over the runs where it occurs)."""
    classes = sorted({c for r in runs for c in r["iou"]}, key=CITYSCAPES.names.index)
    return {"mean_iou": float(np.mean([r["mean_iou"] for r in runs])),
            "mean_iou_supported": float(np.nanmean([r["mean_iou_supported"] for r in runs])),
            "iou": {c: float(np.mean([r["iou"][c] for r in runs if c in r["iou"]])) for c in classes},
            "support": {c: int(sum(r["support"].get(c, 0) for r in runs)) for c in classes},
            "classes": int(np.mean([r["classes"] for r in runs])), "runs": dict(zip(names, runs))}


def _half(c: Cloud, front: bool) -> Cloud:
    sel = c.xyz[:, 0] > 0 if front else c.xyz[:, 0] < 0
    return Cloud(c.name + (" x>0" if front else " x<0"), c.xyz[sel], c.label[sel], c.X[sel])


TILE = 8.0                       # m: the checkerboard of the spatially disjoint real -> real protocol


def _tiles(c: Cloud, parity: int, tile: float = TILE) -> np.ndarray:
    """The points of ``c`` on the black (parity 0) or white (1) squares of a ``tile``-metre checkerboard."""
    ij = np.floor(c.xyz[:, :2] / tile).astype(np.int64)
    return (ij.sum(axis=1) & 1) == parity


def _subset(c: Cloud, mask: np.ndarray, tag: str) -> Cloud:
    return Cloud(c.name + tag, c.xyz[mask], c.label[mask], c.X[mask])


def transfer_scores(real: list[Cloud], sim: Cloud, seed: int = 0, classes=REAL_LABEL_SET,
                    balance: str = "full") -> dict:
    """sim -> real: a model trained on ``sim`` tested on every real scan (the mean over them), and
    on every scan's rear half (x < 0); real -> real: trained on one scan, tested on each other
    one (the mean over the ordered pairs), and a disjoint-space version (one scan's front half
    x > 0 trains, another's rear half tests). Both train on ``classes`` with ``balance``."""
    sim_model = train_geometry_model(sim, seed=seed, classes=classes, balance=balance)
    names = [c.name for c in real]
    out = {"test_scans": names, "classes_trained": [CITYSCAPES.names[c] for c in classes], "balance": balance,
           "sim_to_real": _mean_scores([score(sim_model, c) for c in real], names),
           "sim_to_real_rear_half": _mean_scores([score(sim_model, c, c.xyz[:, 0] < 0) for c in real], names)}
    cm = sum(confusion(sim_model, c) for c in real)
    out["sim_to_real_confusion"] = cm.tolist()
    if len(real) > 1:
        full = [train_geometry_model(c, seed=seed, classes=classes, balance=balance) for c in real]
        front = [train_geometry_model(_half(c, True), seed=seed, classes=classes, balance=balance) for c in real]
        pairs = [(i, j) for i in range(len(real)) for j in range(len(real)) if i != j]
        pn = [f"{names[i]}->{names[j]}" for i, j in pairs]
        out["real_to_real"] = _mean_scores([score(full[i], real[j]) for i, j in pairs], pn)
        out["real_to_real_disjoint_half"] = _mean_scores(
            [score(front[i], real[j], real[j].xyz[:, 0] < 0) for i, j in pairs], pn)
        # Spatially disjoint: train on one scan's black squares of an 8 m checkerboard, test on
        # another scan's white ones (and the reverse): the scans are 0.1 s apart, so the
        # whole-scan pairs test on the places (and objects) the model was trained on.
        tiled = [[train_geometry_model(_subset(c, _tiles(c, par), f" tiles {par}"), seed=seed, classes=classes,
                                       balance=balance) for par in (0, 1)] for c in real]
        tn = [f"{names[i]}[{par}]->{names[j]}[{1 - par}]" for i, j in pairs for par in (0, 1)]
        out["real_to_real_tiles"] = _mean_scores(
            [score(tiled[i][par], real[j], _tiles(real[j], 1 - par)) for i, j in pairs for par in (0, 1)], tn)
        out["sim_to_real_tiles"] = _mean_scores(
            [score(sim_model, real[j], _tiles(real[j], 1 - par)) for i, j in pairs for par in (0, 1)], tn)
    out["sim_self"] = score(sim_model, sim)
    return out


SCANNERS = ("velodyne", "profile")


def simulated_cloud(cfg, seed: int = 7, seconds: float = 8.0, scanner: str = "velodyne", voxel: float = 0.1,
                    cell: float = 0.5, max_range: float = 25.0, every: float = 1.0) -> Cloud:
    """The simulated street as the realism check sees it: ``"velodyne"`` — one HDL-64E-style sweep
    every ``every`` s, each cut, thinned and featured on its own like a real scan; ``"profile"`` —
    the campaign's two profile scanners over ``seconds``, cut around each pulse's scanner position
    (lifted to the HDL-64E's 1.73 m), thinned and featured as one cloud."""
    label = f"{cfg.name} (seed {seed}, {seconds:g} s, {scanner})"
    if scanner == "velodyne":
        sweeps = simulated_sweeps(cfg, seed, seconds, every=every)
        return concat_clouds(label, [prepare(f"sweep {k}", x, lab, o, voxel, cell, max_range)
                                     for k, (x, lab, o) in enumerate(sweeps)])
    if scanner != "profile":
        raise InputError("scanner", f"unknown scanner {scanner!r}", f"use one of {', '.join(SCANNERS)}")
    sxyz, slab, sorg = simulated_points(cfg, seed, seconds)
    # The HDL-64E sits 1.73 m above the road, the profile scanners at 1.45 m + the van's body.
    sorg = sorg + np.array([0.0, 0.0, max(0.0, KITTI_VELODYNE_HEIGHT - float(np.median(sorg[:, 2])))])
    return prepare(label, sxyz, slab, sorg, voxel, cell, max_range)


def realism_report(real_dir, out_dir, cfg, seed: int = 7, seconds: float = 8.0, voxel: float = 0.1,
                   cell: float = 0.5, max_range: float = 25.0, overwrite: bool = False, scanner: str = "velodyne",
                   balance: str = "full", classes=REAL_LABEL_SET) -> dict:
    """Compare ``cfg``'s simulated street with the real scans; write realism.json/.md/.png."""
    from .io.atomic import check_writable
    out_dir = Path(out_dir)
    paths = [out_dir / n for n in ("realism.json", "realism.md", "realism.png")]
    for p in paths:
        check_writable(p, overwrite)
    real = [prepare(n, xyz, lab, None, voxel, cell, max_range) for n, xyz, lab in read_semantickitti(real_dir)]
    sim = simulated_cloud(cfg, seed, seconds, scanner, voxel, cell, max_range)
    dist = compare(real, sim)
    transfer = transfer_scores(real, sim, seed, classes=classes, balance=balance)
    result = {"preset": cfg.name, "seed": seed, "seconds": seconds, "scanner": scanner, "voxel": voxel, "cell": cell,
              "max_range": max_range, "layout": _layout_flags(cfg), "real_scans": [c.name for c in real],
              "real_points": [len(c.label) for c in real], "sim_points": len(sim.label),
              "distances": dist, "transfer": transfer}
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_distributions(real, sim, paths[2], title=f"real (SemanticKITTI) vs simulated ({cfg.name}, {scanner})")
    write_text_atomic(paths[0], json.dumps(result, indent=1), overwrite=True)
    write_text_atomic(paths[1], realism_markdown(result), overwrite=True)
    result["written"] = [str(p) for p in paths]
    return result


def _layout_flags(cfg) -> dict:
    from dataclasses import asdict
    return {k: v for k, v in asdict(cfg.layout).items() if k not in ("crossings",)}


def realism_markdown(r: dict) -> str:
    t = r["transfer"]
    scans = ", ".join(r["real_scans"])
    lines = ["# Simulator realism on real geometry", "",
             f"Simulated: preset `{r['preset']}`, seed {r['seed']}, {r['seconds']:g} s of one campaign seen by "
             + ("one HDL-64E-style rotating sweep a second (each sweep cut, thinned and featured on its own, in "
                "the frame of a car leaning with its lane's cross slope)"
                if r.get("scanner", "profile") == "velodyne" else "its two profile scanners")
             + f" ({r['sim_points']:,} points after thinning). Real: SemanticKITTI scans "
             f"{scans} ({', '.join(f'{n:,}' for n in r['real_points'])} points after thinning). "
             f"Both thinned to one point per {100 * r['voxel']:g} cm voxel, {r['max_range']:g} m around the sensor, "
             f"features over 3 x 3 x 3 voxels of {r['cell']:g} m.", "",
             "## Geometry-only classifier (shape features, no label histogram)", "",
             f"Trained on the classes {', '.join(t['classes_trained'])} (class weights: {t['balance']}). sim → real: "
             f"the simulated street's model on each real scan, the mean over the scans; real → real: trained on one "
             f"scan, tested on each other one, the mean over the ordered pairs. Mean IoU over the classes present in "
             f"the test scan; *supported*: only classes with at least {MIN_SUPPORT} test points.", "",
             "| trained on | tested on | mean IoU % | supported mean IoU % | classes |", "|---|---|---:|---:|---:|"]
    rows = [("simulated street", "each real scan", t["sim_to_real"]),
            ("simulated street", "each real scan's rear half (x < 0)", t["sim_to_real_rear_half"])]
    if "real_to_real" in t:
        rows += [("a real scan", "each other real scan", t["real_to_real"]),
                 ("a real scan's front half", "each other scan's rear half", t["real_to_real_disjoint_half"])]
    if "real_to_real_tiles" in t:
        rows += [("simulated street", f"each real scan's squares of one colour ({TILE:g} m checkerboard)",
                  t["sim_to_real_tiles"]),
                 ("a real scan's squares of one colour", "each other scan's squares of the other colour",
                  t["real_to_real_tiles"])]
    sim_self = ("simulated street", "simulated street (training points)", t["sim_self"])
    for a, b, s in rows + [sim_self]:
        lines.append(f"| {a} | {b} | {100 * s['mean_iou']:.1f} | {100 * s['mean_iou_supported']:.1f} | {s['classes']} |")
    classes = sorted({c for _, _, s in rows for c in s["iou"]}, key=CITYSCAPES.names.index)
    lines += ["", "Per class (IoU %; test points summed over the test scans or pairs):", "",
              "| class | test points (sim → real) | " + " | ".join(f"{a} → {b}" for a, b, _ in rows) + " |",
              "|---|---:|" + "---:|" * len(rows)]
    for c in classes:
        lines.append(f"| {c} | {t['sim_to_real']['support'].get(c, 0):,} | "
                     + " | ".join(f"{100 * s['iou'][c]:.1f}" if c in s["iou"] else "–" for _, _, s in rows) + " |")
    cm = np.asarray(t.get("sim_to_real_confusion", []))
    if cm.size:
        cols = [c for c in SIM_CLASSES if cm[:, c].sum() > 0 or cm[c].sum() > 0]
        lines += ["", "sim → real confusion over the real scans (% of each true class's points; rows truth, "
                  "columns prediction):", "", "| truth \\ predicted | " + " | ".join(CITYSCAPES.names[c] for c in cols)
                  + " |", "|---|" + "---:|" * len(cols)]
        for c in cols:
            if cm[c].sum():
                lines.append(f"| {CITYSCAPES.names[c]} | " + " | ".join(f"{100 * cm[c, d] / cm[c].sum():.0f}"
                                                                       for d in cols) + " |")
    lines += ["", "## Feature distributions: Kolmogorov-Smirnov statistic real vs simulated (0 same, 1 disjoint)", "",
              "| class | real pts | sim pts | " + " | ".join(FEATURES) + " |", "|---|---:|---:|" + "---:|" * len(FEATURES)]
    for c, d in r["distances"].items():
        lines.append(f"| {c} | {d['real_points']:,} | {d['sim_points']:,} | "
                     + " | ".join(f"{d[f]['ks']:.2f}" for f in FEATURES) + " |")
    if r["distances"]:
        mean_ks = np.mean([d[f]["ks"] for d in r["distances"].values() for f in FEATURES])
        lines += ["", f"Mean KS over classes and features: {mean_ks:.3f}."]
    lines += ["", "Medians real / simulated:", "", "| class | " + " | ".join(FEATURES) + " |",
              "|---|" + "---:|" * len(FEATURES)]
    for c, d in r["distances"].items():
        lines.append(f"| {c} | " + " | ".join(f"{d[f]['real_median']:.2f} / {d[f]['sim_median']:.2f}"
                                             for f in FEATURES) + " |")
    return "\n".join(lines) + "\n"


def mean_ks(result: dict) -> float:
    d = result["distances"]
    return float(np.mean([v[f]["ks"] for v in d.values() for f in FEATURES])) if d else float("nan")


def plot_distributions(real: list[Cloud], sim: Cloud, path, title: str = "") -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rl = np.concatenate([c.label for c in real])
    rX = np.concatenate([c.X for c in real])
    classes = [c for c in _present(rl) if (rl == c).sum() >= 50 and (sim.label == c).sum() >= 50]
    fig, axes = plt.subplots(len(FEATURES), max(1, len(classes)), figsize=(2.0 * max(1, len(classes)), 1.7 * len(FEATURES)),
                             squeeze=False)
    for i, f in enumerate(FEATURES):
        lo, hi = np.percentile(np.concatenate([rX[:, i], sim.X[:, i]]), [1, 99])
        bins = np.linspace(lo, hi if hi > lo else lo + 1, 30)
        for j, c in enumerate(classes):
            ax = axes[i, j]
            ax.hist(rX[rl == c, i], bins, density=True, alpha=0.55, color="tab:blue", label="real")
            ax.hist(sim.X[sim.label == c, i], bins, density=True, alpha=0.55, color="tab:orange", label="sim")
            ax.set_yticks([])
            ax.tick_params(labelsize=6)
            if i == 0:
                ax.set_title(CITYSCAPES.names[c], fontsize=8)
            if j == 0:
                ax.set_ylabel(f, fontsize=7)
    if classes:
        axes[0, 0].legend(fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path


def short_config(cfg, length: float = 120.0):
    """``cfg`` on a street of ``length`` metres with one crossing in its middle (fast to scan)."""
    return replace(cfg, layout=replace(cfg.layout, length=length, crossings=(length / 2,)))
