"""Colour modes: per-point RGB for a cloud, and a legend that says what the colours mean.

Categorical modes use fixed colours (labels in the official Cityscapes colours from
:data:`toolkit.labels.CITYSCAPES`); scalar modes use a 256-entry colour ramp:

=========== ===================================================================================
label       majority label (``label`` field, else the majority of the ``hist_*`` fields)
gt          ground truth (``gt_label``)
clean       label after cleaning (``clean_label``; removed points grey)
cluster     histogram k-means cluster (``cluster``), distinct random colours
v_norm      voxel recurrence: black = seen in one campaign, bright = seen in every campaign
intensity   return intensity, grey ramp stretched between the 1st and 99th percentiles
entropy     entropy of the label histogram [bits], 0 = one peak only
action      cleaning decision (``clean_action``): kept, flipped, removed
error       majority label against ground truth: correct, wrong, no truth
clean_error the cleaned label against ground truth (removed points grey)
rgb         the points' own colour (``red``/``green``/``blue``)
=========== ===================================================================================

>>> from toolkit.records import PointCloud
>>> pc = PointCloud.from_fields(x=np.zeros(2), y=np.zeros(2), z=np.zeros(2), label=np.array([13, 0], np.uint8))
>>> rgb, legend = colorize(pc, "label")
>>> rgb.tolist(), [name for name, _ in legend.entries]
([[0, 0, 142], [128, 64, 128]], ['road', 'car'])
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np

from toolkit.errors import InputError
from toolkit.histogram import majority_label
from toolkit.labels import CITYSCAPES, VOID_TRAIN_ID

REMOVED_GREY = (170, 170, 170)
VOID_GREY = (215, 215, 215)      # no class vote: light grey rather than Cityscapes' black, so it recedes
NO_CLUSTER_GREY = (200, 200, 200)
# Okabe-Ito colours: distinguishable with colour-blindness.
KEPT, FLIPPED, REMOVED = (190, 190, 190), (0, 114, 178), (213, 94, 0)
# "no truth" is Okabe-Ito sky blue, so it is not mistaken for the light grey of "no votes" (VOID_GREY).
CORRECT, WRONG, UNKNOWN = (0, 158, 115), (213, 0, 0), (86, 180, 233)
WHITE, DARK = (255, 255, 255), (48, 48, 56)

MODES = ("label", "gt", "clean", "cluster", "v_norm", "intensity", "entropy", "action", "error", "clean_error", "rgb")


@dataclass(frozen=True)
class Legend:
    """What the colours of an image mean: categorical ``entries`` or a ``ramp`` with end labels."""

    title: str
    entries: tuple = ()                  # ((name, (r, g, b)), ...)
    ramp: np.ndarray | None = field(default=None, repr=False)   # (256, 3) uint8
    ramp_labels: tuple = ()              # (low text, high text)
    background: tuple = WHITE            # the background that suits these colours


def ramp_lut(name: str) -> np.ndarray:
    """(256, 3) uint8 colour ramp from a matplotlib colormap name."""
    import matplotlib

    cmap = matplotlib.colormaps[name]
    return (cmap(np.linspace(0.0, 1.0, 256))[:, :3] * 255 + 0.5).astype(np.uint8)


def ramp_colors(values: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis", title: str = "",
                labels: tuple | None = None, background=DARK) -> tuple[np.ndarray, Legend]:
    """Map scalars to a colour ramp (NaN -> the lowest colour)."""
    values = np.asarray(values, dtype=np.float64)
    span = vmax - vmin if vmax > vmin else 1.0
    t = np.clip((np.nan_to_num(values, nan=vmin) - vmin) / span, 0.0, 1.0)
    lut = ramp_lut(cmap)
    rgb = lut[np.round(t * 255).astype(np.intp)]
    labels = labels or (f"{vmin:.3g}", f"{vmax:.3g}")
    return rgb, Legend(title, ramp=lut, ramp_labels=labels, background=background)


def label_colors(train_ids: np.ndarray, title: str = "label", max_entries: int = 20,
                 removed: np.ndarray | None = None) -> tuple[np.ndarray, Legend]:
    """Cityscapes colours of trainIds; the legend lists the classes present, most frequent first."""
    ids = np.asarray(train_ids, dtype=np.uint8)
    rgb = CITYSCAPES.palette()[ids]
    rgb[ids == VOID_TRAIN_ID] = VOID_GREY
    bins = CITYSCAPES.bins_from_train_ids(ids, where=title)
    counts = np.bincount(bins, minlength=CITYSCAPES.num_bins)
    if removed is not None:
        rgb[removed] = REMOVED_GREY
        counts = np.bincount(bins[~removed], minlength=CITYSCAPES.num_bins)
    order = [int(b) for b in np.argsort(-counts, kind="stable") if counts[b] > 0][:max_entries]
    void_bin = CITYSCAPES.num_bins - 1
    entries = [(CITYSCAPES.names[b] if b != void_bin else "void / no votes",
                tuple(int(c) for c in CITYSCAPES.colors[b]) if b != void_bin else VOID_GREY) for b in order]
    if removed is not None and removed.any():
        entries.append(("removed", REMOVED_GREY))
    return rgb, Legend(title, tuple(entries), background=WHITE)


def distinct_colors(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) uint8 well-separated random colours: golden-ratio hue steps, shuffled, varied value."""
    rng = np.random.default_rng(seed)
    hues = (np.arange(n) * 0.618033988749895) % 1.0
    sat = 0.55 + 0.45 * ((np.arange(n) * 7) % 3) / 2
    val = 0.95 - 0.3 * ((np.arange(n) * 5) % 2)
    cols = np.array([colorsys.hsv_to_rgb(h, s, v) for h, s, v in zip(hues, sat, val)]) if n else np.zeros((0, 3))
    cols = cols[rng.permutation(n)]
    return (cols * 255 + 0.5).astype(np.uint8)


def cluster_names_from_report(path) -> dict:
    """{cluster id: "building 58% + vegetation 41%"} from an lt-cluster ``clusters.json``."""
    from toolkit.io.textfiles import load_json

    data = load_json(path, "cluster report", "pass the clusters.json lt-cluster wrote")
    out = {}
    for c in data.get("clusters", []):
        mixes = c.get("mixes") or []
        if mixes:
            out[int(c["cluster"])] = " + ".join(f"{name} {share:.0%}" for name, share in mixes[:2])
    return out


def cluster_colors(cluster_ids: np.ndarray, seed: int = 0, max_entries: int = 12,
                   names: dict | None = None) -> tuple[np.ndarray, Legend]:
    """Distinct colours per cluster; ``names`` ({id: text}, e.g. the classes a cluster mixes) label the legend."""
    from toolkit.cluster import NO_CLUSTER

    ids = np.asarray(cluster_ids).astype(np.int64)
    none = ids == NO_CLUSTER
    k = int(ids[~none].max()) + 1 if (~none).any() else 0
    pal = distinct_colors(k, seed)
    rgb = np.empty((len(ids), 3), np.uint8)
    rgb[none] = NO_CLUSTER_GREY
    rgb[~none] = pal[ids[~none]]
    counts = np.bincount(ids[~none], minlength=k) if k else np.zeros(0, np.int64)
    order = [int(c) for c in np.argsort(-counts, kind="stable") if counts[c] > 0]
    names = names or {}
    entries = [(f"{c}: {names[c]}" if c in names else f"cluster {c}", tuple(int(v) for v in pal[c]))
               for c in order[:max_entries]]
    if len(order) > max_entries:
        entries.append((f"+{len(order) - max_entries} more", NO_CLUSTER_GREY))
    if none.any():
        entries.append(("no votes", NO_CLUSTER_GREY))
    return rgb, Legend(f"{len(order)} clusters", tuple(entries), background=WHITE)


def _need(cloud, name: str, mode: str, fix: str):
    if name not in cloud:
        raise InputError(f"--color {mode}", f"the points have no {name!r} field", fix)
    return cloud[name]


def majority_of(cloud) -> np.ndarray:
    """The ``label`` field, or the majority of the histogram when only ``hist_*`` is there."""
    if "label" in cloud:
        return np.asarray(cloud["label"])
    return majority_label(cloud.histogram())


def colorize(cloud, mode: str, *, seed: int = 0, label_field: str = "label",
             cluster_names: dict | None = None) -> tuple[np.ndarray, Legend]:
    """(n, 3) uint8 colours and a :class:`Legend` for a :class:`~toolkit.records.PointCloud`."""
    if mode == "label":
        if label_field != "label":
            return label_colors(_need(cloud, label_field, mode, "choose an existing --label-field"), label_field)
        if "label" not in cloud and "hist_road" not in cloud:
            raise InputError("--color label", "the points have neither 'label' nor hist_* fields",
                             "run lt-transfer first, or colour by intensity")
        return label_colors(majority_of(cloud), "majority label")
    if mode == "gt":
        return label_colors(_need(cloud, "gt_label", mode, "use a cloud with ground truth (the simulator writes it)"),
                            "ground truth")
    if mode == "clean":
        lab = np.asarray(_need(cloud, "clean_label", mode, "run lt-clean first"))
        removed = lab == VOID_TRAIN_ID
        if "keep" in cloud:
            removed = removed | (np.asarray(cloud["keep"]) == 0)
        return label_colors(np.where(removed, 0, lab).astype(np.uint8), "cleaned label", removed=removed)
    if mode == "cluster":
        return cluster_colors(_need(cloud, "cluster", mode, "run lt-cluster first"), seed, names=cluster_names)
    if mode == "v_norm":
        if "v_norm" in cloud:
            v = np.asarray(cloud["v_norm"], dtype=np.float64)
        else:
            count = np.asarray(_need(cloud, "v_count", mode, "run lt-occupancy first"), dtype=np.float64)
            v = count / max(float(count.max()), 1.0)
        return ramp_colors(v, 0.0, 1.0, "inferno", "voxel recurrence v", ("seen once", "every campaign"))
    if mode == "intensity":
        val = np.asarray(cloud["intensity"], dtype=np.float64)
        lo, hi = (np.percentile(val, [1, 99]) if len(val) else (0.0, 1.0))
        return ramp_colors(val, float(lo), float(hi), "gray", "intensity")
    if mode == "entropy":
        ent = np.asarray(cloud["entropy"], dtype=np.float64) if "entropy" in cloud else None
        if ent is None:
            from toolkit.histogram import entropy
            ent = entropy(cloud.histogram()).astype(np.float64)
        hi = max(1.0, float(np.percentile(ent, 99))) if len(ent) else 1.0
        return ramp_colors(ent, 0.0, hi, "viridis", "entropy [bits]", ("0 (one class)", f"{hi:.1f}"))
    if mode == "action":
        act = np.asarray(_need(cloud, "clean_action", mode, "run lt-clean first"))
        table = np.array([KEPT, FLIPPED, REMOVED], np.uint8)
        rgb = table[np.clip(act, 0, 2).astype(np.intp)]
        counts = np.bincount(np.clip(act, 0, 2).astype(np.intp), minlength=3)
        entries = tuple((f"{name} ({c:,})", col) for name, col, c in
                        zip(("kept", "flipped", "removed"), (KEPT, FLIPPED, REMOVED), counts))
        return rgb, Legend("cleaning", entries, background=WHITE)
    if mode in ("error", "clean_error"):
        gt = np.asarray(_need(cloud, "gt_label", mode, "use a cloud with ground truth"))
        removed = np.zeros(len(gt), bool)
        if mode == "clean_error":
            field_ = "clean_label"
            lab = np.asarray(_need(cloud, "clean_label", mode, "run lt-clean first"))
            removed = lab == VOID_TRAIN_ID
            if "keep" in cloud:
                removed |= np.asarray(cloud["keep"]) == 0
        else:
            field_ = label_field
            lab = np.asarray(cloud[label_field]) if label_field != "label" else majority_of(cloud)
        # Points no image saw have no label to be right or wrong (the evaluation leaves them out too).
        unseen = (majority_of(cloud) == VOID_TRAIN_ID) if ("label" in cloud or "hist_road" in cloud) else \
            np.zeros(len(gt), bool)
        removed &= ~unseen
        known = (gt != VOID_TRAIN_ID) & ~removed & ~unseen
        wrong = known & (lab != gt)
        rgb = np.empty((len(gt), 3), np.uint8)
        rgb[:] = UNKNOWN
        rgb[known & ~wrong] = CORRECT
        rgb[wrong] = WRONG
        rgb[removed] = REMOVED_GREY
        rgb[unseen] = VOID_GREY
        n_known = max(int(known.sum()), 1)
        entries = (("correct", CORRECT), (f"wrong ({wrong.sum() / n_known:.1%})", WRONG), ("no truth", UNKNOWN))
        if removed.any():
            entries += ((f"removed ({removed.sum() / max(int((~unseen).sum()), 1):.1%})", REMOVED_GREY),)
        if unseen.any():
            entries += ("no votes", VOID_GREY),
        return rgb, Legend(f"{field_} vs truth", entries, background=WHITE)
    if mode == "rgb":
        cols = [np.asarray(_need(cloud, c, mode, "use a cloud with colour")) for c in ("red", "green", "blue")]
        rgb = np.stack(cols, axis=1).astype(np.float64)
        scale = 257.0 if rgb.max(initial=0) > 255 else 1.0      # LAS colours are 16-bit
        return np.clip(rgb / scale + 0.5, 0, 255).astype(np.uint8), Legend("colour", background=WHITE)
    raise InputError("--color", f"unknown colour mode {mode!r}", f"use one of {', '.join(MODES)}")


def mask_colors(mask: np.ndarray, names=("kept", "occluded"), colors=(CORRECT, WRONG),
                title: str = "") -> tuple[np.ndarray, Legend]:
    """Two colours for a boolean mask (False -> first, True -> second), counts in the legend."""
    mask = np.asarray(mask, dtype=bool)
    table = np.array(colors, np.uint8)
    rgb = table[mask.astype(np.intp)]
    n_true = int(mask.sum())
    entries = ((f"{names[0]} ({len(mask) - n_true:,})", tuple(colors[0])), (f"{names[1]} ({n_true:,})", tuple(colors[1])))
    return rgb, Legend(title, entries, background=WHITE)
