"""A real-data scorecard: transferred labels against 3D boxes as partial truth, with coverage.

Real campaigns rarely come with a label per point, but object benchmarks (KITTI ``label_2``,
nuScenes) give 3D boxes. They are *partial* truth: a point inside a Car box is car; a point that
projects into an image within range and lies in no box is "none of the boxed objects". This
module scores the transfer's labels on exactly those points:

* **truth** of a point: the ``train_id`` of the box it lies in; *background* (not any boxed class)
  when it projects into some image of its campaign within ``[min_depth, max_range]`` and lies in no
  box; **ignored** when it lies in an ignore box (``train_id`` null: Van, Truck, Cyclist, …), within
  ``margin`` (0.3 m) of any box without being strictly inside it, inside boxes of two classes, or
  projects into a 2-D ignore region (KITTI DontCare: ``bbox2d`` of an image, no 3-D box). Points
  in no image within range are not scored (no camera could label them).
* per class c of the boxes: IoU = TP / (TP + FP + FN), precision TP / (TP + FP), recall
  TP / (TP + FN) over the scored points that got a vote (``unlabelled="wrong"`` counts points
  without a vote as misses of their class instead), where FP includes background points labelled c;
* **coverage** = share of the in-image points within range that got a vote (``n_views > 0``),
  overall, per truth class and per distance band (the smallest camera depth of the point). It is
  always shown next to precision: an occlusion test that hides points raises precision, and the
  scorecard shows what that cost.

Counts are additive (:class:`BoxCounts`, summed over chunks, strips, campaigns and datasets);
:class:`BoxScore` derives the figures. The box file (``lt-boxes-1``, written by ``lt-import``)::

    {"format": "lt-boxes-1", "boxes": [
      {"strip": "<strip path as listed in the campaign>", "category": "Car", "train_id": 13,
       "center": [x, y, z], "size": [length, width, height], "yaw": 0.1,
       "image": "<image path as in images.csv>" or null, "bbox2d": [x1, y1, x2, y2] or null}, ...]}

``center`` is the gravity centre in strip coordinates, ``yaw`` turns the box about +z (length
along +x at 0); ``train_id`` null marks an ignore box; ``center``/``size`` null with ``bbox2d``
and ``image`` is a 2-D ignore region of that image.

>>> b = Box("s.laz", "Car", 13, (0.0, 0.0, 1.0), (4.0, 2.0, 2.0), 0.0)
>>> b.contains(np.array([[1.9, 0.9, 1.9], [2.1, 0.0, 1.0]])).tolist()
[True, False]
>>> b.contains(np.array([[2.1, 0.0, 1.0]]), margin=0.3).tolist()
[True]
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .errors import InputError
from .histogram import majority_label
from .labels import CITYSCAPES, NUM_CLASSES, VOID_TRAIN_ID
from .metrics import sum_parts

BOXES_FORMAT = "lt-boxes-1"
MARGIN = 0.3                                   # [m] ignored shell around every box
BANDS = (0.0, 10.0, 20.0, 40.0, float("inf"))  # distance bands [m] of the coverage table
BACKGROUND = NUM_CLASSES                       # truth row: in view, in no box
VOID_COL, NO_VOTE = NUM_CLASSES, NUM_CLASSES + 1  # prediction columns: void majority, no vote at all
DEFAULT_CLASSES = ("car", "person")            # shown first; every class the boxes give follows


# -- boxes -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Box:
    """One box of an ``lt-boxes-1`` file (see the module docstring)."""

    strip: str
    category: str
    train_id: int | None
    center: tuple[float, float, float] | None
    size: tuple[float, float, float] | None
    yaw: float = 0.0
    image: str | None = None
    bbox2d: tuple[float, float, float, float] | None = None

    @property
    def is_region(self) -> bool:
        """A 2-D ignore region (DontCare): no 3-D extent, a rectangle in one image."""
        return self.center is None

    def contains(self, xyz: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask of the (n, 3) points inside the closed box grown by ``margin`` on every side."""
        if self.center is None:
            return np.zeros(len(xyz), bool)
        d = np.asarray(xyz, dtype=np.float64) - np.asarray(self.center)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        lx = c * d[:, 0] + s * d[:, 1]             # rotate by -yaw into the box frame
        ly = -s * d[:, 0] + c * d[:, 1]
        l, w, h = self.size
        return ((np.abs(lx) <= l / 2 + margin) & (np.abs(ly) <= w / 2 + margin)
                & (np.abs(d[:, 2]) <= h / 2 + margin))

    def to_dict(self) -> dict:
        return {"strip": self.strip, "category": self.category, "train_id": self.train_id,
                "center": None if self.center is None else list(self.center),
                "size": None if self.size is None else list(self.size), "yaw": self.yaw,
                "image": self.image, "bbox2d": None if self.bbox2d is None else list(self.bbox2d)}


def _numbers(value, n: int, key: str, positive: bool = False) -> tuple | None:
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (n,) or not np.isfinite(arr).all() or (positive and (arr <= 0).any()):
        raise InputError(key, f"expected {n} finite{' positive' if positive else ''} numbers, got {value!r}",
                         "write the boxes with lt-import or follow the lt-boxes-1 layout")
    return tuple(float(v) for v in arr)


def box_from_dict(row: dict, key: str = "boxes[0]") -> Box:
    """One validated :class:`Box` from its JSON object."""
    if not isinstance(row, dict):
        raise InputError(key, "is not an object", "each box is a JSON object (see lt-boxes-1)")
    strip = row.get("strip")
    if not isinstance(strip, str) or not strip:
        raise InputError(f"{key}.strip", "missing", "name the strip as the campaign lists it")
    tid = row.get("train_id")
    if tid is not None and (isinstance(tid, bool) or not isinstance(tid, int) or not 0 <= tid < NUM_CLASSES):
        raise InputError(f"{key}.train_id", f"{tid!r} is not a Cityscapes trainId 0..18",
                         "use a trainId, or null for an ignore box")
    center = _numbers(row.get("center"), 3, f"{key}.center")
    size = _numbers(row.get("size"), 3, f"{key}.size", positive=True)
    bbox = _numbers(row.get("bbox2d"), 4, f"{key}.bbox2d")
    yaw = row.get("yaw", 0.0)
    if yaw is None:
        yaw = 0.0
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)) or not np.isfinite(yaw):
        raise InputError(f"{key}.yaw", f"{yaw!r} is not a finite angle", "give radians about +z")
    image = row.get("image")
    if image is not None and not isinstance(image, str):
        raise InputError(f"{key}.image", f"{image!r} is not a path", "give the image path as in images.csv, or null")
    if (center is None) != (size is None):
        raise InputError(key, "has only one of center and size", "give both (a 3-D box) or neither (a 2-D region)")
    if center is None:
        if bbox is None or image is None:
            raise InputError(key, "has no 3-D extent and no image rectangle",
                             "give center and size, or image and bbox2d for an ignore region")
        if tid is not None:
            raise InputError(f"{key}.train_id", "a 2-D region can only be ignored",
                             "set train_id to null for image regions (DontCare)")
    return Box(strip, str(row.get("category", "")), tid, center, size, float(yaw), image, bbox)


def read_boxes(path) -> list[Box]:
    """Read and validate an ``lt-boxes-1`` file."""
    from .io.textfiles import load_json

    path = Path(path)
    data = load_json(path, "box file", "check the path (lt-import writes it beside the dataset)",
                     "fix the JSON syntax")
    if not isinstance(data, dict) or data.get("format") != BOXES_FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"{path}: format", f"expected {BOXES_FORMAT!r}, got {got!r}",
                         "write the boxes with lt-import")
    rows = data.get("boxes")
    if not isinstance(rows, list):
        raise InputError(f"{path}: boxes", "missing or not a list", "write the boxes with lt-import")
    return [box_from_dict(r, f"{path}: boxes[{i}]") for i, r in enumerate(rows)]


def write_boxes(path, boxes: Iterable[Box]) -> Path:
    """Write an ``lt-boxes-1`` file atomically."""
    from .io.atomic import write_text_atomic

    write_text_atomic(path, json.dumps({"format": BOXES_FORMAT, "boxes": [b.to_dict() for b in boxes]}, indent=1)
                      + "\n", overwrite=True)
    return Path(path)


# -- counts ------------------------------------------------------------------------------------

def _band_of(distance: np.ndarray) -> np.ndarray:
    return np.clip(np.searchsorted(np.asarray(BANDS[1:-1]), distance, side="right"), 0, len(BANDS) - 2)


@dataclass
class BoxCounts:
    """Additive counts of one box evaluation (``+`` sums chunks, strips and datasets).

    ``confusion[band, truth, pred]``: scored points; truth 0..18 a box class, 19 background;
    pred 0..18 the majority label, 19 a void majority, 20 no vote. ``in_view[band]`` /
    ``seen[band]``: every in-image point within range / those with a vote (ignored ones included).
    ``ignored[band]``: in-view points left out. ``boxes``: one row per 3-D box with a class.
    """

    confusion: np.ndarray = field(default_factory=lambda: np.zeros((len(BANDS) - 1, 20, 21), np.int64))
    in_view: np.ndarray = field(default_factory=lambda: np.zeros(len(BANDS) - 1, np.int64))
    seen: np.ndarray = field(default_factory=lambda: np.zeros(len(BANDS) - 1, np.int64))
    ignored: np.ndarray = field(default_factory=lambda: np.zeros(len(BANDS) - 1, np.int64))
    points: int = 0
    boxes: list = field(default_factory=list)

    def __add__(self, other: "BoxCounts") -> "BoxCounts":
        return BoxCounts(self.confusion + other.confusion, self.in_view + other.in_view, self.seen + other.seen,
                         self.ignored + other.ignored, self.points + other.points, self.boxes + other.boxes)

    def to_dict(self) -> dict:
        return {"confusion": self.confusion.tolist(), "in_view": self.in_view.tolist(), "seen": self.seen.tolist(),
                "ignored": self.ignored.tolist(), "points": self.points, "boxes": self.boxes}

    @classmethod
    def from_dict(cls, d: dict) -> "BoxCounts":
        return cls(np.asarray(d["confusion"], np.int64), np.asarray(d["in_view"], np.int64),
                   np.asarray(d["seen"], np.int64), np.asarray(d["ignored"], np.int64), int(d["points"]),
                   list(d.get("boxes", [])))


@dataclass(frozen=True)
class BoxView:
    """One image as the scorecard needs it: camera, camera -> strip pose, exposure time, image key."""

    camera: object
    pose: object
    time: float = 0.0
    image: str | None = None


def truth_from_boxes(xyz: np.ndarray, boxes: Sequence[Box], margin: float = MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """(truth, ignored) per point from the 3-D boxes: truth = the box's trainId, ``BACKGROUND``
    outside every box; ignored = in an ignore box, in a margin shell, or in boxes of two classes."""
    n = len(xyz)
    truth = np.full(n, BACKGROUND, np.int64)
    ignored = np.zeros(n, bool)
    claimed = np.zeros(n, bool)
    for b in boxes:
        if b.is_region:
            continue
        grown = b.contains(xyz, margin)
        if not grown.any():
            continue
        inside = b.contains(xyz) & grown
        ignored |= grown & ~inside                           # the margin shell
        if b.train_id is None:
            ignored |= inside
            continue
        ignored |= inside & claimed & (truth != b.train_id)  # two classes claim the point
        truth[inside] = b.train_id
        claimed |= inside
    truth[ignored] = BACKGROUND
    return truth, ignored


def count_boxes(xyz: np.ndarray, pred: np.ndarray, voted: np.ndarray, views: Sequence[BoxView],
                boxes: Sequence[Box], times: np.ndarray | None = None, margin: float = MARGIN,
                min_depth: float = 0.5, max_range: float = 80.0, time_window: float | None = None,
                box_rows: bool = True) -> BoxCounts:
    """Counts of one block of points (see :class:`BoxCounts`).

    ``pred``: trainIds (255 = void / none); ``voted``: the point got at least one vote (n_views > 0);
    ``views``: every image of the campaign; ``times`` with ``time_window``: a point is a candidate of
    an image only within that many seconds of its exposure (NaN times always are).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    n = len(xyz)
    pred = np.asarray(pred).astype(np.int64)
    voted = np.asarray(voted, bool)
    if len(pred) != n or len(voted) != n:
        raise InputError("labels", f"{len(pred)} labels / {len(voted)} vote flags for {n} points", "")
    depth = np.full(n, np.inf)
    region = np.zeros(n, bool)
    regions = {}
    for b in boxes:
        if b.is_region:
            regions.setdefault(b.image, []).append(b.bbox2d)
    for view in views:
        proj = view.camera.project(xyz, view.pose)
        ok = proj.valid & (proj.depth >= min_depth) & (proj.depth <= max_range)
        if time_window is not None and times is not None:
            dt = np.abs(np.asarray(times, np.float64) - view.time)
            ok &= ~(dt > time_window)                       # NaN times stay candidates
        depth = np.where(ok, np.minimum(depth, proj.depth), depth)
        for x1, y1, x2, y2 in regions.get(view.image, ()):
            region |= ok & (proj.u >= x1) & (proj.u <= x2) & (proj.v >= y1) & (proj.v <= y2)
    in_view = np.isfinite(depth)
    band = _band_of(np.where(in_view, depth, 0.0))
    truth, ignored = truth_from_boxes(xyz, [b for b in boxes if not b.is_region], margin)
    ignored |= region
    nb = len(BANDS) - 1
    c = BoxCounts(points=n)
    c.in_view = np.bincount(band[in_view], minlength=nb).astype(np.int64)
    c.seen = np.bincount(band[in_view & voted], minlength=nb).astype(np.int64)
    c.ignored = np.bincount(band[in_view & ignored], minlength=nb).astype(np.int64)
    scored = in_view & ~ignored
    col = np.where(~voted, NO_VOTE, np.where((pred >= 0) & (pred < NUM_CLASSES), pred, VOID_COL))
    flat = (band[scored] * 20 + truth[scored]) * 21 + col[scored]
    c.confusion = np.bincount(flat, minlength=nb * 20 * 21).reshape(nb, 20, 21).astype(np.int64)
    if box_rows:
        for i, b in enumerate(boxes):
            if b.is_region or b.train_id is None:
                continue
            sel = scored & (truth == b.train_id) & b.contains(xyz)
            k = int(sel.sum())
            c.boxes.append({"strip": b.strip, "category": b.category, "train_id": b.train_id, "index": i,
                            "distance": float(np.median(depth[sel])) if k else None, "points": k,
                            "voted": int(voted[sel].sum()), "correct": int((voted & (pred == b.train_id))[sel].sum())})
    return c


def merge_box_rows(rows: list[dict]) -> list[dict]:
    """One row per box (chunks of a strip each report every box)."""
    out: dict = {}
    for r in rows:
        key = (r["strip"], r["index"])
        if key not in out:
            out[key] = dict(r, _depths=[(r["distance"], r["points"])] if r["points"] else [])
            continue
        o = out[key]
        for k in ("points", "voted", "correct"):
            o[k] += r[k]
        if r["points"]:
            o["_depths"].append((r["distance"], r["points"]))
    merged = []
    for o in out.values():
        d = o.pop("_depths")
        o["distance"] = (sum(a * w for a, w in d) / sum(w for _, w in d)) if d else None
        merged.append(o)
    return merged


# -- figures -----------------------------------------------------------------------------------

def _div(a, b):
    return float(a) / float(b) if b else None


def _class_figures(cm: np.ndarray, cid: int, unlabelled: str) -> dict:
    """IoU, precision, recall, coverage of class ``cid`` from a (20, 21) truth x pred matrix."""
    use = cm if unlabelled == "wrong" else cm[:, :NO_VOTE]
    tp = int(use[cid, cid])
    fp = int(use[:, cid].sum()) - tp
    fn = int(use[cid].sum()) - tp
    truth_pts = int(cm[cid].sum())
    return {"iou": _div(tp, tp + fp + fn), "precision": _div(tp, tp + fp), "recall": _div(tp, tp + fn),
            "coverage": _div(truth_pts - int(cm[cid, NO_VOTE]), truth_pts), "truth_points": truth_pts,
            "tp": tp, "fp": fp, "fn": fn, "unvoted": int(cm[cid, NO_VOTE])}


def band_names() -> list[str]:
    out = []
    for lo, hi in zip(BANDS[:-1], BANDS[1:]):
        out.append(f"{lo:g}–{hi:g} m" if np.isfinite(hi) else f"≥ {lo:g} m")
    return out


def box_classes(counts: BoxCounts, classes: Sequence[str] | None = None) -> list[int]:
    """trainIds to report: ``classes`` if given, else car and person, then every class with box points."""
    if classes:
        out = []
        for name in classes:
            name = str(name).replace("_", " ")
            if name.isdigit():
                out.append(int(name))
            elif name in CITYSCAPES.names[:NUM_CLASSES]:
                out.append(CITYSCAPES.index(name))
            else:
                raise InputError("--classes", f"unknown class {name!r}", "use Cityscapes class names or trainIds")
        return out
    have = counts.confusion.sum(axis=(0, 2))[:NUM_CLASSES]
    ids = [CITYSCAPES.index(n) for n in DEFAULT_CLASSES]
    return ids + [int(i) for i in np.flatnonzero(have) if int(i) not in ids]


@dataclass(frozen=True)
class BoxScore:
    """The scorecard of some :class:`BoxCounts`: per class and distance band, with coverage."""

    classes: dict          # name -> {iou, precision, recall, coverage, truth_points, tp, fp, fn, unvoted}
    coverage: float | None
    in_view: int
    seen: int
    scored: int
    ignored: int
    points: int
    bands: list            # [{band, in_view, seen, coverage, classes: {name: figures}}]
    boxes: list
    unlabelled: str
    counts: BoxCounts

    @classmethod
    def from_counts(cls, counts: BoxCounts, classes: Sequence[str] | None = None,
                    unlabelled: str = "exclude") -> "BoxScore":
        if unlabelled not in ("exclude", "wrong"):
            raise InputError("--unlabelled", f"unknown policy {unlabelled!r}", "use 'exclude' or 'wrong'")
        ids = box_classes(counts, classes)
        total = counts.confusion.sum(axis=0)
        per_class = {CITYSCAPES.names[i]: _class_figures(total, i, unlabelled) for i in ids}
        bands = []
        for k, name in enumerate(band_names()):
            bands.append({"band": name, "in_view": int(counts.in_view[k]), "seen": int(counts.seen[k]),
                          "coverage": _div(counts.seen[k], counts.in_view[k]),
                          "classes": {CITYSCAPES.names[i]: _class_figures(counts.confusion[k], i, unlabelled)
                                      for i in ids}})
        iv, sn = int(counts.in_view.sum()), int(counts.seen.sum())
        return cls(per_class, _div(sn, iv), iv, sn, int(counts.confusion.sum()), int(counts.ignored.sum()),
                   counts.points, bands, merge_box_rows(counts.boxes), unlabelled, counts)

    def to_dict(self) -> dict:
        return {"classes": self.classes, "coverage": self.coverage, "in_view": self.in_view, "seen": self.seen,
                "scored": self.scored, "ignored": self.ignored, "points": self.points, "bands": self.bands,
                "boxes": self.boxes, "unlabelled": self.unlabelled, "counts": self.counts.to_dict()}

    def markdown(self, title: str = "Scorecard against 3-D boxes") -> str:
        p = _pct
        lines = [f"## {title}", "",
                 f"{self.points:,} points; {self.in_view:,} project into an image within range, "
                 f"{self.seen:,} of them got a vote: **coverage {p(self.coverage)} %**; {self.scored:,} scored, "
                 f"{self.ignored:,} ignored (ignore boxes, DontCare regions, {MARGIN} m margins); points without a "
                 + ("vote count as misses." if self.unlabelled == "wrong" else "vote are left out of IoU / precision / "
                    "recall (they lower the coverage)."), "",
                 "| class | IoU % | precision % | coverage % | recall % | truth points |",
                 "|---|---:|---:|---:|---:|---:|"]
        for name, f in self.classes.items():
            lines.append(f"| {name} | {p(f['iou'])} | {p(f['precision'])} | {p(f['coverage'])} | {p(f['recall'])} | "
                         f"{f['truth_points']:,} |")
        names = list(self.classes)
        lines += ["", "By distance band (smallest camera depth of the point):", "",
                  "| band | in-image points | coverage % | " + " | ".join(f"{n} IoU % | {n} precision % | "
                                                                           f"{n} coverage %" for n in names) + " |",
                  "|---|---:|---:|" + "---:|" * (3 * len(names))]
        for b in self.bands:
            cells = []
            for n in names:
                f = b["classes"][n]
                cells += [p(f["iou"]), p(f["precision"]), p(f["coverage"])]
            lines.append(f"| {b['band']} | {b['in_view']:,} | {p(b['coverage'])} | " + " | ".join(cells) + " |")
        shown = [r for r in self.boxes if r["points"]]
        if shown:
            lines += ["", "Boxes with scored points (box = its position in the box file):", "",
                      "| strip | box | class | distance m | points in view | voted | right class |",
                      "|---|---|---|---:|---:|---:|---:|"]
            for r in shown:
                d = "–" if r["distance"] is None else f"{r['distance']:.1f}"
                right = f"{r['correct']:,} ({p(_div(r['correct'], r['voted']))} %)"
                lines.append(f"| {short_name(r['strip'])} | {r['index']} {r['category']} | "
                             f"{CITYSCAPES.names[r['train_id']]} | {d} | {r['points']:,} | {r['voted']:,} | {right} |")
            if len(shown) < len(self.boxes):
                lines.append(f"\n{len(self.boxes) - len(shown)} more boxes have no scored point in view.")
        return "\n".join(lines) + "\n"


def _pct(x) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.1f}"


def short_name(strip: str) -> str:
    """A strip's stem, long nuScenes-style names cut to their last two ``__`` parts."""
    stem = Path(strip).stem
    parts = stem.split("__")
    return "__".join(parts[-2:]) if len(stem) > 24 and len(parts) > 2 else stem


# -- datasets and strips -----------------------------------------------------------------------

def campaign_views(dataset, campaign) -> list[BoxView]:
    """Every image of a campaign as a :class:`BoxView` (pose from the trajectory at exposure)."""
    views = []
    for im in campaign.images:
        cam = dataset.cameras[im.camera]
        views.append(BoxView(cam, cam.pose_at(campaign.trajectory, im.time), im.time + cam.time_offset,
                             str(im.path.resolve())))
    return views


def boxes_for_campaign(dataset, campaign, boxes: Sequence[Box] | None = None,
                       boxes_root: Path | None = None) -> dict[int, list[Box]]:
    """Boxes by strip index of ``campaign``: ``boxes`` (relative paths against ``boxes_root``), or the
    campaign's own ``boxes`` file (relative paths against the dataset or the box file's directory:
    a derived manifest, such as lt-pipeline's segment stage writes, may list the strips elsewhere).
    A box's ``strip`` is the strip path as the campaign lists it (or the same file); its ``image``
    is resolved against the same directory to match the image list (see :func:`campaign_views`)."""
    roots = [Path(boxes_root if boxes_root is not None else dataset.root)]
    if boxes is None:
        path = getattr(campaign, "boxes_path", None)
        if path is None:
            rel = dataset.raw["campaigns"][campaign.index].get("boxes")
            path = dataset.root / rel if rel else None
        boxes = read_boxes(path) if path is not None else []
        roots = [dataset.root] + ([Path(path).parent] if path is not None else [])
    listed = dataset.raw["campaigns"][campaign.index].get("strips", [])
    out: dict[int, list[Box]] = {j: [] for j in range(len(campaign.strips))}
    resolved = {str(p.resolve()): j for j, p in enumerate(campaign.strips)}
    by_name = {s: j for j, s in enumerate(listed)}
    for b in boxes:
        j, root = by_name.get(b.strip), roots[0]
        for r in roots:
            if j is not None:
                break
            j, root = resolved.get(str((r / b.strip).resolve())), r
        if j is None:
            continue
        image = b.image
        if image is not None:
            image = str((root / image).resolve())
        out[j].append(Box(b.strip, b.category, b.train_id, b.center, b.size, b.yaw, image, b.bbox2d))
    return out


def has_boxes(dataset) -> bool:
    """Whether any campaign of the dataset names a boxes file."""
    return any(isinstance(t, dict) and t.get("boxes") for t in dataset.raw.get("campaigns", []))


def score_strip(strip_path, dataset_path, campaign: int, strip: int, boxes: list[dict], margin: float = MARGIN,
                min_depth: float = 0.5, max_range: float = 80.0, time_window: float | None = 10.0,
                chunk_size: int = 1_000_000) -> dict:
    """Counts of one transferred strip (a pure unit: map it over strips and sum).

    Returns ``{"original": BoxCounts-dict, "cleaned": BoxCounts-dict or None}``; the original label
    is the histogram's majority (or ``label``), the cleaned one ``clean_label`` where ``keep``
    (a removed point counts as one without a vote).
    """
    from .dataset import open_dataset
    from .io.las import LasSource

    ds = open_dataset(dataset_path)
    camp = ds.campaigns[campaign]
    views = campaign_views(ds, camp)
    box_list = [box_from_dict(b) for b in boxes]
    src = LasSource(strip_path)
    names = set(src.extra_names)
    has_hist = all(n in names for n in CITYSCAPES.field_names)
    if not has_hist and "label" not in names:
        raise InputError(strip_path, "no label histogram and no label field", "run lt-transfer first")
    cleaned = "clean_label" in names
    orig = BoxCounts()
    clean = BoxCounts() if cleaned else None
    for pc in src.chunks(chunk_size):
        hist = pc.histogram() if has_hist else None
        label = majority_label(hist) if has_hist else pc["label"]
        if "n_views" in pc:
            voted = pc["n_views"] > 0
        elif hist is not None:
            voted = hist.sum(axis=1) > 0
        else:
            voted = label != VOID_TRAIN_ID
        times = pc["gps_time"] if "gps_time" in pc else None
        common = dict(views=views, boxes=box_list, times=times, margin=margin, min_depth=min_depth,
                      max_range=max_range, time_window=time_window)
        orig += count_boxes(pc.xyz, label, voted, **common)
        if cleaned:
            keep = pc["keep"].astype(bool) if "keep" in pc else pc["clean_label"] != VOID_TRAIN_ID
            clean += count_boxes(pc.xyz, pc["clean_label"], voted & keep, **common)
    return {"original": orig.to_dict(), "cleaned": clean.to_dict() if clean is not None else None}


def sum_box_counts(parts: Iterable[dict | None]) -> BoxCounts | None:
    return sum_parts(BoxCounts, parts)


def write_scorecard(out_dir, scores: dict[str, BoxScore], per_strip: dict[str, BoxScore] | None = None,
                    meta: dict | None = None, overwrite: bool = False) -> dict[str, Path]:
    """``scorecard.json`` and ``scorecard.md``: pooled scores (original, cleaned) and one row per strip."""
    from .io.atomic import check_writable, write_text_atomic

    out_dir = Path(out_dir)
    json_path, md_path = out_dir / "scorecard.json", out_dir / "scorecard.md"
    for p in (json_path, md_path):
        check_writable(p, overwrite)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(json_path, json.dumps(scorecard_dict(scores, per_strip, meta), indent=1) + "\n",
                      overwrite=True)
    write_text_atomic(md_path, scorecard_markdown(scores, per_strip, meta), overwrite=True)
    return {"json": json_path, "markdown": md_path}


def scorecard_dict(scores: dict[str, BoxScore], per_strip: dict[str, BoxScore] | None = None,
                   meta: dict | None = None) -> dict:
    """The content of ``scorecard.json``."""
    data = {"meta": meta or {}, **{k: s.to_dict() for k, s in scores.items()}}
    if per_strip:
        data["strips"] = {k: s.to_dict() for k, s in per_strip.items()}
    return data


def scorecard_markdown(scores: dict[str, BoxScore], per_strip: dict[str, BoxScore] | None = None,
                       meta: dict | None = None) -> str:
    """The text of ``scorecard.md``."""
    md = ["# Scorecard: transferred labels against 3-D boxes", ""]
    if meta:
        md += [f"- {k}: {v}" for k, v in meta.items()] + [""]
    if per_strip:
        md += [summary_table(per_strip, pooled=scores.get("original")), ""]
    md += [s.markdown(f"{k} labels" if len(scores) > 1 else "Pooled over every strip") for k, s in scores.items()]
    return "\n".join(md)


def summary_table(rows: dict[str, BoxScore], pooled: BoxScore | None = None) -> str:
    """One line per frame (strip): car IoU, car precision / recall, person IoU, coverage."""
    def line(name, s):
        car, person = s.classes.get("car", {}), s.classes.get("person", {})
        return (f"| {name} | {_pct(car.get('iou'))} | {_pct(car.get('precision'))} / {_pct(car.get('recall'))} | "
                f"{_pct(person.get('iou'))} | {_pct(person.get('precision'))} / {_pct(person.get('recall'))} | "
                f"{_pct(s.coverage)} | {car.get('truth_points', 0):,} / {person.get('truth_points', 0):,} |")
    out = ["| frame | car IoU % | car precision / recall % | person IoU % | person precision / recall % | "
           "coverage % | car / person points |", "|---|---:|---:|---:|---:|---:|---:|"]
    out += [line(k, s) for k, s in rows.items()]
    if pooled is not None:
        out.append(line("**pooled**", pooled))
    return "\n".join(out)
