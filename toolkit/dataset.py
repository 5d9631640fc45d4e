"""The dataset model: a directory described by one TOML manifest.

Example ``dataset.toml`` (paths are relative to the manifest's directory)::

    [dataset]
    name = "my-street"
    format_version = 1
    label_set = "cityscapes"

    [crs]
    epsg = 25832                      # coordinates of strips and trajectories
    origin = [550000.0, 5800000.0, 0.0]   # local offset subtracted for float32 work

    [cameras.rear_left]
    width = 2452
    height = 2056
    fx = 2560.0
    fy = 2560.0
    cx = 1226.0
    cy = 1028.0
    distortion = [-0.12, 0.08, 0.0, 0.0, 0.0]   # OpenCV k1, k2, p1, p2, k3
    lever_arm = [-0.9, 0.6, 1.9]      # camera centre in the body frame [m]
    rotation = [[0, 0, -1], [-1, 0, 0], [0, 1, 0]]   # body_from_camera (3x3), or
    # rotation_quaternion = [x, y, z, w]              # the same as a quaternion
    time_offset = 0.0                 # [s] added to every exposure time of this camera

    [[campaigns]]
    name = "2017-03"
    trajectory = "2017-03/trajectory.csv"   # CSV (t,x,y,z,roll,pitch,yaw) or .tum
    images = "2017-03/images.csv"           # columns: image,camera,time[,label]
    labels_dir = "2017-03/labels"           # optional: label PNGs named like the images
    strips = ["2017-03/strip_000.laz", "2017-03/strip_001.laz"]
    ground_truth = "field:gt_label"         # optional: a field of the strips, or a directory
                                            # of LAS files with the strips' names
    boxes = "2017-03/boxes.json"            # optional: 3-D boxes as partial truth (lt-boxes-1,
                                            # see toolkit.importers)

Campaign kinds (``kind``, default ``"trajectory"``): a *trajectory* campaign is a mobile-mapping
run — strips in world coordinates, a body -> world trajectory, exposures at their times. A
*frames* campaign (``kind = "frames"``, written by ``lt-import`` for KITTI object frames, a
sequence without poses, a nuScenes keyframe) is a set of single LiDAR frames, each in its own
sensor coordinates: it has **no trajectory** (the key is refused; the body is the world, the pose
is the identity at every time), one strip per frame, and every point and exposure of frame ``k``
carries the time ``k * FRAME_SPACING`` (1000 s). ``lt-transfer``'s time window (default 10 s) is
therefore what keeps the frames apart — each frame's points get votes only from its own images
— and it refuses a window of ``FRAME_SPACING`` or more (or none) on such a campaign. Stages that
need a trajectory or several runs of one place (``lt-align``, ``lt-occupancy``) skip frames
campaigns with one line. ``[cameras]`` may be empty when no campaign lists images.

Frames: see :mod:`toolkit.geometry`. Body x forward, y left, z up; camera x right, y down,
z forward (OpenCV). ``rotation`` maps camera-frame vectors into the body frame.

:func:`open_dataset` validates everything it can without reading point data and raises one
:class:`~toolkit.errors.ManifestError` listing every problem with its manifest key.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError, ManifestError
from .io.names import missing_reason, name_problem, normalised
from .io.textfiles import load_json, load_toml
from .geometry import Camera, Pose, Trajectory
from .labels import LabelSet, get_label_set

MANIFEST_NAME = "dataset.toml"
FORMAT_VERSION = 1
CAMPAIGN_KEYS = frozenset({"name", "trajectory", "trajectory_format", "images", "labels_dir", "strips",
                           "ground_truth", "max_gap", "kind", "boxes"})
CAMPAIGN_KINDS = ("trajectory", "frames")
#: Seconds between consecutive frames of a ``kind = "frames"`` campaign (frame k at k * FRAME_SPACING).
FRAME_SPACING = 1000.0
IMAGE_LIST_COLUMNS = ("image", "camera", "time")


@dataclass(frozen=True)
class ImageRecord:
    """One exposure: the image file, the camera that took it and when."""

    path: Path
    camera: str
    time: float
    label_path: Path | None = None
    index: int = 0


@dataclass
class Campaign:
    index: int
    name: str
    root: Path
    trajectory_path: Path
    images_path: Path | None
    strips: list[Path]
    labels_dir: Path | None = None
    ground_truth: str | None = None
    trajectory_format: str | None = None
    max_gap: float = 1.0
    kind: str = "trajectory"
    boxes_path: Path | None = None

    @property
    def is_frames(self) -> bool:
        """True for a ``kind = "frames"`` campaign (single frames, no trajectory)."""
        return self.kind == "frames"

    @cached_property
    def trajectory(self) -> Trajectory:
        if self.is_frames:
            return static_trajectory(f"campaigns[{self.index}] (frames: identity pose)")
        return Trajectory.read(self.trajectory_path, self.trajectory_format, self.max_gap)

    @cached_property
    def images(self) -> list[ImageRecord]:
        if self.images_path is None:
            return []
        return read_image_list(self.images_path, self.root, self.labels_dir)

    def label_path_for(self, image: ImageRecord) -> Path:
        """Where the label image of ``image`` lives (explicit column, else labels_dir/<stem>.png)."""
        if image.label_path is not None:
            return image.label_path
        if self.labels_dir is None:
            raise InputError(f"campaigns[{self.index}]", f"no label image for {image.path.name}",
                             "add a 'label' column to the image list or set labels_dir (lt-segment writes there)")
        return self.labels_dir / (image_stem(image, f"campaigns[{self.index}].images row {image.index + 2}") + ".png")

    def ground_truth_path(self, strip: Path) -> Path | None:
        if not self.ground_truth or self.ground_truth.startswith("field:"):
            return None
        return self.root / self.ground_truth / strip.name

    @property
    def ground_truth_field(self) -> str | None:
        if self.ground_truth and self.ground_truth.startswith("field:"):
            return self.ground_truth.split(":", 1)[1]
        return None


@dataclass
class Dataset:
    path: Path                    # the manifest file
    name: str
    label_set: LabelSet
    epsg: int | None
    origin: np.ndarray
    cameras: dict[str, Camera]
    campaigns: list[Campaign]
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def root(self) -> Path:
        return self.path.parent

    def campaign(self, key) -> Campaign:
        for c in self.campaigns:
            if c.name == key or c.index == key:
                return c
        raise InputError(self.path, f"no campaign {key!r}", f"use one of {[c.name for c in self.campaigns]}")

    def check_files(self) -> list[tuple[str, str]]:
        """Deep check: strip headers are valid, every listed image and label exists, exposure
        times lie inside the trajectory."""
        from .io.las import LasSource   # header + chunk-table checks only, no points decoded

        problems = []
        for c in self.campaigns:
            for j, strip in enumerate(c.strips):
                try:
                    LasSource(strip)
                except InputError as exc:
                    problems.append((f"campaigns[{c.index}].strips[{j}]", f"{strip.name}: {exc.what}"))
            try:
                traj = c.trajectory
            except InputError as exc:
                problems.append((f"campaigns[{c.index}].trajectory", exc.what))
                traj = None
            try:
                images = c.images
            except InputError as exc:
                problems.append((f"campaigns[{c.index}].images", exc.what))
                continue
            for im in images:
                key = f"campaigns[{c.index}].images row {im.index + 2}"
                if not im.path.is_file():
                    problems.append((key, f"image {im.path} not found"))
                if im.label_path is not None and not im.label_path.is_file():
                    problems.append((key, f"label image {im.label_path} not found"))
                problems += self._label_problems(c, im, key)
                if im.camera not in self.cameras:
                    problems.append((key, f"camera {im.camera!r} is not defined under [cameras]"))
                elif traj is not None and not traj.covers(im.time + self.cameras[im.camera].time_offset)[0]:
                    problems.append((key, f"exposure time {im.time} s is outside the trajectory "
                                          f"({traj.start:.3f}..{traj.end:.3f} s)"))
        return problems


    def _label_problems(self, campaign: "Campaign", im: ImageRecord, key: str) -> list[tuple[str, str]]:
        """Deep check of one image's label PNG: it decodes, has the camera's size and valid trainIds
        (the same reader lt-transfer uses, so --deep passes only what the transfer accepts)."""
        from .io.images import read_label_image

        try:
            label = campaign.label_path_for(im)
        except InputError as exc:
            if im.label_path is None and campaign.labels_dir is None:
                return []      # no labels yet (lt-segment makes them)
            return [(key, exc.what)]
        if not label.is_file():
            return []          # a listed label that is missing is reported above; labels_dir fills up by lt-segment
        cam = self.cameras.get(im.camera)
        try:
            read_label_image(label, None if cam is None else (cam.width, cam.height), self.label_set)
        except InputError as exc:
            return [(key, f"{label.name}: {exc.what}")]
        return []
def static_trajectory(source: str = "frames") -> Trajectory:
    """The identity body -> world pose at every time a frames campaign can hold."""
    limit = 1e12
    return Trajectory(np.array([-limit, limit]), np.zeros((2, 3)), np.repeat(np.eye(3)[None], 2, axis=0),
                      max_gap=np.inf, source=source)


def check_frames_window(campaign: Campaign, time_window: float | None, option: str = "--time-window") -> None:
    """Refuse a transfer time window that would let one frame's images vote on another frame."""
    if campaign.is_frames and (time_window is None or not time_window < FRAME_SPACING):
        shown = "none" if time_window is None else f"{time_window:g} s"
        raise InputError(option, f"campaign {campaign.name!r} holds single frames {FRAME_SPACING:g} s apart; "
                         f"a time window of {shown} would mix their votes",
                         f"use a window below {FRAME_SPACING:g} s (the default 10 s keeps frames apart)")


def _optional_file(table: dict, name: str, key: str, root: Path, problems: list, expected: str) -> str | None:
    """An optional campaign key naming a file: its value, or None (absent, or not a string: a problem)."""
    value = table.get(name)
    if value is not None and not isinstance(value, str):
        problems.append((f"{key}.{name}", f"expected {expected}, got {value!r}"))
        return None
    if value is not None and not (root / value).is_file():
        problems.append((f"{key}.{name}", f"file {root / value} {missing_reason(root / value)}"))
    return value


def _vec(value, n: int, key: str, problems: list) -> np.ndarray | None:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        problems.append((key, f"expected {n} numbers, got {value!r}"))
        return None
    if arr.shape != (n,) or not np.isfinite(arr).all():
        problems.append((key, f"expected {n} finite numbers, got {value!r}"))
        return None
    return arr


def _camera(name: str, table: dict, problems: list) -> Camera | None:
    key = f"cameras.{name}"
    start = len(problems)
    vals = {}
    for k in ("width", "height"):
        v = table.get(k)
        if not isinstance(v, int) or v <= 0:
            problems.append((f"{key}.{k}", f"expected a positive integer, got {v!r}"))
        vals[k] = v
    for k in ("fx", "fy", "cx", "cy"):
        v = table.get(k)
        if not isinstance(v, (int, float)) or not np.isfinite(v):
            problems.append((f"{key}.{k}", f"expected a number, got {v!r}"))
        vals[k] = v
    for k in ("fx", "fy"):
        v = vals.get(k)
        if isinstance(v, (int, float)) and np.isfinite(v) and v <= 0:
            problems.append((f"{key}.{k}", f"focal length must be > 0, got {v!r}"))
    dist = table.get("distortion", [0.0] * 5)
    if isinstance(dist, (list, tuple)) and len(dist) != 5:
        problems.append((f"{key}.distortion", f"expected 5 OpenCV coefficients k1, k2, p1, p2, k3, got {len(dist)}"))
        dist_arr = None
    else:
        dist_arr = _vec(dist, 5, f"{key}.distortion", problems)
        if dist_arr is not None and distortion_problem(dist_arr):
            problems.append((f"{key}.distortion", distortion_problem(dist_arr)))
            dist_arr = None
    lever = _vec(table.get("lever_arm", [0.0, 0.0, 0.0]), 3, f"{key}.lever_arm", problems)
    R = None
    if "rotation" in table and "rotation_quaternion" in table:
        problems.append((key, "give either rotation or rotation_quaternion, not both"))
    elif "rotation_quaternion" in table:
        q = _vec(table["rotation_quaternion"], 4, f"{key}.rotation_quaternion", problems)
        if q is not None and not np.linalg.norm(q) > 1e-12:
            problems.append((f"{key}.rotation_quaternion", "is zero; give a unit quaternion [x, y, z, w]"))
        elif q is not None:
            R = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    else:
        try:
            R = np.asarray(table.get("rotation", np.eye(3).tolist()), dtype=np.float64)
        except (TypeError, ValueError):
            R = None
        if R is None or R.shape != (3, 3) or not np.isfinite(R).all():
            problems.append((f"{key}.rotation", "expected a 3x3 matrix (body_from_camera)"))
            R = None
        elif not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            problems.append((f"{key}.rotation", "is not a rotation matrix (orthonormal, det +1)"))
            R = None
    offset = table.get("time_offset", 0.0)
    if not isinstance(offset, (int, float)):
        problems.append((f"{key}.time_offset", f"expected seconds, got {offset!r}"))
    known = {"width", "height", "fx", "fy", "cx", "cy", "distortion", "lever_arm", "rotation",
             "rotation_quaternion", "time_offset", "model"}
    for k in table:
        if k not in known:
            problems.append((f"{key}.{k}", f"unknown key (known: {', '.join(sorted(known))})"))
    if len(problems) > start or R is None or lever is None or dist_arr is None:
        return None
    return Camera(name, int(vals["width"]), int(vals["height"]), float(vals["fx"]), float(vals["fy"]),
                  float(vals["cx"]), float(vals["cy"]), tuple(dist_arr), Pose(R, lever), float(offset))


#: Bounds of plausible OpenCV distortion coefficients (k1, k2, k3 radial; p1, p2 tangential).
MAX_RADIAL, MAX_TANGENTIAL = 1e3, 1.0


def distortion_problem(dist: np.ndarray) -> str | None:
    """Coefficients far outside any real lens (k1 = 1e30 sends every point off the image)."""
    k, p = np.abs(dist[[0, 1, 4]]), np.abs(dist[[2, 3]])
    if (k > MAX_RADIAL).any() or (p > MAX_TANGENTIAL).any():
        return (f"coefficients {dist.tolist()} are far outside any lens (|k1|, |k2|, |k3| <= {MAX_RADIAL:g}, "
                f"|p1|, |p2| <= {MAX_TANGENTIAL:g}); give the OpenCV k1, k2, p1, p2, k3 of the calibration")
    return None


def image_list_missing_columns(path: Path) -> list[str]:
    """Required columns the image list's header line lacks (reads only that line)."""
    with open(path, newline="", encoding="utf-8", errors="replace") as fh:
        header = next(csv.reader([fh.readline()]), [])
    return [c for c in IMAGE_LIST_COLUMNS if c not in [h.strip() for h in header]]


def read_image_list(path: Path, root: Path, labels_dir: Path | None = None) -> list[ImageRecord]:
    """Read an image list CSV: ``image,camera,time[,label]`` (paths relative to the manifest)."""
    if not path.is_file():
        raise InputError(path, "image list not found", "check the 'images' path in the manifest")
    out = []
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("image", "camera", "time") if c not in cols]
        if missing:
            raise InputError(path, f"header lacks columns {missing} (has {cols})",
                             "the first line must be image,camera,time[,label]")
        for i, row in enumerate(reader):
            try:
                t = float(row["time"])
            except (TypeError, ValueError):
                raise InputError(f"{path} row {i + 2}", f"time {row['time']!r} is not a number",
                                 "give the exposure time in seconds of the trajectory's clock") from None
            if not np.isfinite(t):
                raise InputError(f"{path} row {i + 2}", "time is not finite",
                                 "give the exposure time in seconds of the trajectory's clock")
            label = row.get("label") or None
            out.append(ImageRecord(root / row["image"], row["camera"], t,
                                   root / label if label else None, i))
    return out


def open_dataset(path, deep: bool = False) -> Dataset:
    """Open and validate a dataset manifest (a ``dataset.toml`` file or its directory)."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    raw = load_toml(path, "dataset manifest", f"pass a directory holding {MANIFEST_NAME} or the file itself",
                    "fix the manifest's syntax")
    root = path.parent
    problems: list[tuple[str, str]] = []
    meta = raw.get("dataset", {})
    if not isinstance(meta, dict):
        problems.append(("dataset", "must be a table"))
        meta = {}
    version = meta.get("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        problems.append(("dataset.format_version", f"this toolkit reads version {FORMAT_VERSION}, got {version!r}"))
    label_set = None
    try:
        label_set = get_label_set(meta.get("label_set", "cityscapes"))
    except InputError as exc:
        problems.append(("dataset.label_set", exc.what))
    crs = raw.get("crs", {})
    if not isinstance(crs, dict):
        problems.append(("crs", "must be a table with epsg and origin"))
        crs = {}
    epsg = crs.get("epsg")
    if epsg is not None and not isinstance(epsg, int):
        problems.append(("crs.epsg", f"expected an integer EPSG code, got {epsg!r}"))
    origin = _vec(crs.get("origin", [0.0, 0.0, 0.0]), 3, "crs.origin", problems)
    cameras = {}
    cam_tables = raw.get("cameras", {})
    if not isinstance(cam_tables, dict) or (not cam_tables and "cameras" not in raw):
        problems.append(("cameras", "no cameras defined; add a [cameras.NAME] table per camera (an empty "
                                    "[cameras] table for a dataset without images)"))
        cam_tables = {}
    for name, table in cam_tables.items():
        if not isinstance(table, dict):
            problems.append((f"cameras.{name}", "must be a table ([cameras.NAME] with width, height, fx, ...)"))
            continue
        cam = _camera(name, table, problems)
        if cam is not None:
            cameras[name] = cam
    campaigns = []
    tables = raw.get("campaigns", [])
    if not isinstance(tables, list) or not tables:
        problems.append(("campaigns", "no campaigns; add at least one [[campaigns]] table"))
        tables = []
    names = set()
    for i, table in enumerate(tables):
        key = f"campaigns[{i}]"
        if not isinstance(table, dict):
            problems.append((key, "must be a table ([[campaigns]] with name, trajectory, images, strips)"))
            continue
        for k in table:
            if k not in CAMPAIGN_KEYS:
                problems.append((f"{key}.{k}", f"unknown key (known: {', '.join(sorted(CAMPAIGN_KEYS))})"))
        name = str(table.get("name", f"campaign_{i}"))
        if name in names:
            problems.append((f"{key}.name", f"duplicate campaign name {name!r}"))
        names.add(name)
        kind = table.get("kind", "trajectory")
        if kind not in CAMPAIGN_KINDS:
            problems.append((f"{key}.kind", f"expected one of {', '.join(CAMPAIGN_KINDS)}, got {kind!r}"))
            kind = "trajectory"
        traj = table.get("trajectory")
        if kind == "frames":
            if traj is not None:
                problems.append((f"{key}.trajectory", "a frames campaign has no trajectory (each frame is in its "
                                 "own sensor coordinates); remove the key, or drop kind = \"frames\""))
            traj = None
        elif not isinstance(traj, str):
            problems.append((f"{key}.trajectory", "missing; name the campaign's trajectory file "
                             "(or mark single frames with kind = \"frames\")"))
        elif not (root / traj).is_file():
            problems.append((f"{key}.trajectory", f"file {root / traj} {missing_reason(root / traj)}"))
        boxes = _optional_file(table, "boxes", key, root, problems, "a path to a JSON box file")
        images = _optional_file(table, "images", key, root, problems, "a path")
        if images is not None and (root / images).is_file():
            missing = image_list_missing_columns(root / images)
            if missing:
                problems.append((f"{key}.images", f"{root / images} lacks column(s) {', '.join(missing)}; "
                                 "the first line must be image,camera,time[,label]"))
        strips = table.get("strips", [])
        if not isinstance(strips, list) or not strips:
            problems.append((f"{key}.strips", "no LiDAR strips listed"))
            strips = []
        for j, s in enumerate(strips):
            if not isinstance(s, str):
                problems.append((f"{key}.strips[{j}]", f"expected a path, got {s!r}"))
            elif not (root / s).is_file():
                problems.append((f"{key}.strips[{j}]", f"file {root / s} {missing_reason(root / s)}"))
        strips = [s for s in strips if isinstance(s, str)]
        labels_dir = table.get("labels_dir")
        if labels_dir is not None and not isinstance(labels_dir, str):
            problems.append((f"{key}.labels_dir", f"expected a path, got {labels_dir!r}"))
            labels_dir = None
        gt = table.get("ground_truth")
        if gt is not None and not str(gt).startswith("field:") and not (root / gt).is_dir():
            problems.append((f"{key}.ground_truth", f"directory {root / gt} not found (or use 'field:NAME')"))
        max_gap = table.get("max_gap", 1.0)
        if not isinstance(max_gap, (int, float)) or max_gap <= 0:
            problems.append((f"{key}.max_gap", f"expected a positive number of seconds, got {max_gap!r}"))
            max_gap = 1.0
        campaigns.append(Campaign(i, name, root, root / traj if isinstance(traj, str) else root,
                                  root / images if images else None, [root / s for s in strips],
                                  root / labels_dir if labels_dir else None, gt,
                                  table.get("trajectory_format"), float(max_gap), kind,
                                  root / boxes if isinstance(boxes, str) else None))
    if not cameras and not cam_tables and any(c.images_path is not None for c in campaigns):
        problems.append(("cameras", "no cameras defined but campaigns list images; add a [cameras.NAME] "
                         "table per camera"))
    problems += path_name_problems(raw)
    if problems:
        raise ManifestError(str(path), problems)
    ds = Dataset(path, str(meta.get("name", root.name)), label_set, epsg, origin, cameras, campaigns, raw)
    if deep:
        deep_problems = ds.check_files()
        if deep_problems:
            raise ManifestError(str(path), deep_problems)
    return ds


# -- names that become output paths (see toolkit.io.names) -------------------------------------

def image_stem(image: ImageRecord, where: str) -> str:
    """The stem of an image file, refused when it cannot be a file name (label PNGs are named by it)."""
    stem = image.path.stem
    problem = name_problem(stem)
    if problem:
        raise InputError(where, f"image stem {problem}; label images are named after it",
                         "rename the image to a plain file name")
    return stem


def path_name_problems(raw: dict) -> list[tuple[str, str]]:
    """Manifest names that would become unsafe or colliding output path components.

    Campaign names become output folders and strip stems output files (``<out>/<campaign>/<stem>.laz``);
    camera names appear in file names too. Each must be one plain path component, and no two
    campaigns (or two strips of one campaign) may map to the same output after normalisation.
    """
    problems: list[tuple[str, str]] = []
    cams = raw.get("cameras", {})
    if isinstance(cams, dict):
        for name in cams:
            problem = name_problem(name)
            if problem:
                problems.append((f"cameras.{name!r}", f"camera name {problem}; rename the camera table"))
    tables = raw.get("campaigns", [])
    if not isinstance(tables, list):
        return problems
    folders: dict[str, int] = {}
    for i, table in enumerate(tables):
        if not isinstance(table, dict):
            continue
        key = f"campaigns[{i}]"
        name = table.get("name", f"campaign_{i}")
        if not isinstance(name, (str, int)) or isinstance(name, bool):
            problems.append((f"{key}.name", f"expected a text name, got {name!r}"))
            continue
        name = str(name)
        problem = name_problem(name)
        if problem:
            problems.append((f"{key}.name", f"campaign name {problem}; it becomes an output folder "
                             "(use letters, digits, '-', '_', '.')"))
            continue
        folder = normalised(name)
        if folder in folders and name != str(tables[folders[folder]].get("name", f"campaign_{folders[folder]}")):
            # (an exact duplicate is reported by open_dataset already)
            problems.append((f"{key}.name", f"campaign name {name!r} names the same output folder as "
                             f"campaigns[{folders[folder]}]; give each campaign its own name"))
        folders.setdefault(folder, i)
        strips = table.get("strips", [])
        stems: dict[str, int] = {}
        for j, s in enumerate(strips if isinstance(strips, list) else []):
            if not isinstance(s, str):
                continue
            stem = Path(s).stem
            problem = name_problem(stem)
            if problem:
                problems.append((f"{key}.strips[{j}]", f"file name {problem}; rename the strip file"))
                continue
            k = normalised(stem)
            if k in stems:
                problems.append((f"{key}.strips[{j}]", f"{s!r} has the same file name as strips[{stems[k]}]: "
                                 f"both would be written to {name}/{stem}.laz; rename one, or list it in "
                                 "another campaign"))
            stems.setdefault(k, j)
    return problems


def camera_table(cam: Camera) -> dict:
    """The manifest table for a camera (inverse of the reader)."""
    return {
        "width": int(cam.width), "height": int(cam.height),
        "fx": float(cam.fx), "fy": float(cam.fy), "cx": float(cam.cx), "cy": float(cam.cy),
        "distortion": [float(d) for d in cam.distortion],
        "lever_arm": [float(v) for v in cam.mounting.t],
        "rotation": [[float(v) for v in row] for row in cam.mounting.R],
        "time_offset": float(cam.time_offset),
    }


def write_manifest(path, manifest: dict, overwrite: bool = False) -> Path:
    """Write a manifest dict as TOML (atomically)."""
    import tomli_w
    from .io.atomic import write_text_atomic

    path = Path(path)
    write_text_atomic(path, tomli_w.dumps(manifest), overwrite=overwrite)
    return path


def write_image_list(path, rows: list[dict], overwrite: bool = True) -> None:
    """Write an image list CSV (columns image,camera,time[,label])."""
    import io
    from .io.atomic import write_text_atomic

    cols = ["image", "camera", "time"] + (["label"] if any("label" in r for r in rows) else [])
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{r[k]:.9f}" if k == "time" else r.get(k, "")) for k in cols})
    write_text_atomic(path, buf.getvalue(), overwrite=overwrite)


def write_relocated_manifest(ds: "Dataset", out_dir, labels_dir: str = "labels") -> Path:
    """A manifest in ``out_dir`` for the dataset ``ds``, whose label images go to ``out_dir``.

    Everything the source lists is referenced back by absolute path (strips, trajectory, a ground
    truth directory); the files whose content names other files are rewritten under
    ``out_dir/<campaign>/``: the image list (photo paths absolute, the ``label`` column dropped) and
    the ``lt-boxes-1`` boxes (strip paths absolute, as the new manifest lists them). Each campaign's
    ``labels_dir`` becomes ``<labels_dir>/<campaign>`` inside ``out_dir``, so a segmentation run on the
    returned manifest writes nothing into the source dataset. Returns the manifest's path
    (``out_dir/dataset.toml``); every file is written atomically.
    """
    import json

    import tomli_w
    from .io.atomic import write_text_atomic

    out_dir = Path(out_dir)
    raw = json.loads(json.dumps(ds.raw))
    for i, table in enumerate(raw["campaigns"]):
        campaign = ds.campaigns[i]
        if "trajectory" in table:
            table["trajectory"] = str((ds.root / table["trajectory"]).resolve())
        if "boxes" in table:
            # lt-boxes-1 names strips exactly as the manifest lists them: rewrite them for this one
            data = load_json(campaign.boxes_path, "boxes file", "restore it or rerun lt-import")
            for box in data.get("boxes", []):
                box["strip"] = str((ds.root / box["strip"]).resolve())
            boxes = out_dir / campaign.name / "boxes.json"
            write_text_atomic(boxes, json.dumps(data, indent=1) + "\n")
            table["boxes"] = str(boxes.relative_to(out_dir))
        if "images" in table:
            # Image paths in the list are relative to the source manifest: list them absolutely.
            rows = [{"image": str(im.path.resolve()), "camera": im.camera, "time": im.time} for im in campaign.images]
            listed = out_dir / campaign.name / "images.csv"
            write_image_list(listed, rows)
            table["images"] = str(listed.relative_to(out_dir))
        table["strips"] = [str((ds.root / s).resolve()) for s in table["strips"]]
        if table.get("ground_truth") and not str(table["ground_truth"]).startswith("field:"):
            table["ground_truth"] = str((ds.root / table["ground_truth"]).resolve())
        table["labels_dir"] = f"{labels_dir}/{campaign.name}"
    manifest = out_dir / MANIFEST_NAME
    write_text_atomic(manifest, tomli_w.dumps(raw))
    return manifest


# -- lt-info: what a dataset, a LAS/LAZ file or a raw scan holds ------------------------------------

def _fmt_bounds(lo, hi) -> str:
    return "  ".join(f"{a:.3f}..{b:.3f}" for a, b in zip(lo, hi))


def las_report(path: Path, scan: bool) -> dict:
    """A LAS/LAZ file's header summary (``scan``: also read the points: time span, field ranges)."""
    from .io.las import LasSource

    s = LasSource(path).summary(scan=scan)
    out = {
        "file": s.path, "version": s.version, "point_format": s.point_format, "points": s.point_count,
        "compressed": s.compressed, "bounds_min": s.bounds_min, "bounds_max": s.bounds_max,
        "scales": s.scales, "offsets": s.offsets, "crs": s.crs, "vlrs": s.vlr_count,
        "standard_fields": list(s.standard_fields), "extra_fields": list(s.extra_fields),
    }
    if scan:
        out["time_span"] = s.time_span
        out["non_finite_times"] = s.non_finite_times
        out["field_ranges"] = {k: list(v) for k, v in s.field_ranges.items()}
    return out


def bin_report(path: Path, features: int | None) -> dict:
    """A raw float32 scan: KITTI velodyne (x, y, z, reflectance) or nuScenes (x, y, z, intensity, ring)."""
    from .io import kitti, nuscenes

    if features is None:
        features = 5 if path.name.lower().endswith(".pcd.bin") else 4
    if features == 4:
        cloud, kind = kitti.read_velodyne(path), "KITTI velodyne (x, y, z, reflectance)"
    elif 3 <= features <= 5:
        cloud, kind = nuscenes.read_sweep(path, features), f"float32 x {features} (nuScenes layout)"
    else:
        raise InputError("--bin-features", f"must be 3, 4 or 5, got {features}", "give the float32 values per point")
    xyz = cloud.xyz
    ranges = {k: [float(cloud[k].min()), float(cloud[k].max())] for k in cloud.field_names
              if k not in ("gps_time", "strip_id", "campaign_id") and len(cloud)}
    return {"file": str(path), "format": kind, "features": features, "points": len(cloud), "bytes": path.stat().st_size,
            "bounds_min": xyz.min(axis=0).tolist() if len(cloud) else None,
            "bounds_max": xyz.max(axis=0).tolist() if len(cloud) else None, "field_ranges": ranges}


def dataset_report(path: Path, deep: bool) -> dict:
    """A dataset's summary: cameras, and per campaign strips, points, bytes, trajectory, images."""
    from .io.las import LasSource

    ds = open_dataset(path, deep=deep)
    campaigns = []
    for c in ds.campaigns:
        traj = c.trajectory
        images = c.images
        sizes = [p.stat().st_size for p in c.strips]
        points = sum(LasSource(p).point_count for p in c.strips)
        campaigns.append({
            "name": c.name, "strips": len(c.strips), "points": points, "bytes": sum(sizes),
            "kind": c.kind,
            "trajectory": None if c.is_frames else {"samples": len(traj), "start": traj.start, "end": traj.end,
                                                    "rate_hz": (len(traj) - 1) / (traj.end - traj.start)},
            "boxes": str(c.boxes_path) if c.boxes_path else None,
            "images": len(images), "cameras": sorted({im.camera for im in images}),
            "ground_truth": c.ground_truth,
        })
    return {
        "manifest": str(ds.path), "name": ds.name, "label_set": ds.label_set.name, "epsg": ds.epsg,
        "origin": ds.origin.tolist(),
        "cameras": {n: {"size": [c.width, c.height], "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
                        "distortion": list(c.distortion), "lever_arm": c.mounting.t.tolist()}
                    for n, c in ds.cameras.items()},
        "campaigns": campaigns,
    }


def describe_text(rep: dict) -> str:
    """The text lt-info prints for a :func:`describe` result (no trailing newline)."""
    lines: list[str] = []
    if "features" in rep:
        lines.append(f"file      {rep['file']}")
        lines.append(f"format    {rep['format']}, {rep['bytes']:,} bytes")
        lines.append(f"points    {rep['points']:,}")
        if rep["bounds_min"] is not None:
            lines.append(f"bounds    {_fmt_bounds(rep['bounds_min'], rep['bounds_max'])}")
        for k, (lo, hi) in rep["field_ranges"].items():
            lines.append(f"  {k:<20} {lo:g} .. {hi:g}")
        return "\n".join(lines)
    if "manifest" in rep:
        lines.append(f"dataset   {rep['name']}  ({rep['manifest']})")
        lines.append(f"labels    {rep['label_set']}   crs EPSG:{rep['epsg']}   origin {rep['origin']}")
        for n, c in rep["cameras"].items():
            lines.append(f"camera    {n}: {c['size'][0]}x{c['size'][1]} f=({c['fx']:.1f},{c['fy']:.1f}) "
                         f"c=({c['cx']:.1f},{c['cy']:.1f}) dist={c['distortion']} lever={c['lever_arm']}")
        for c in rep["campaigns"]:
            t = c["trajectory"]
            motion = (f"trajectory {t['samples']} samples {t['start']:.3f}..{t['end']:.3f} s at {t['rate_hz']:.0f} Hz"
                      if t else "single frames (no trajectory)")
            boxes = f"; boxes: {c['boxes']}" if c["boxes"] else ""
            lines.append(f"campaign  {c['name']}: {c['strips']} strips, {c['points']:,} points, "
                         f"{c['bytes'] / 1e6:.1f} MB; {c['images']} images ({', '.join(c['cameras'])}); {motion}; "
                         f"ground truth: {c['ground_truth'] or 'none'}{boxes}")
        return "\n".join(lines)
    lines.append(f"file      {rep['file']}")
    compressed = "LAZ (compressed)" if rep["compressed"] else "uncompressed"
    lines.append(f"format    LAS {rep['version']}, point format {rep['point_format']}, "
                 f"{compressed}, {rep['vlrs']} VLRs, crs {rep['crs'] or 'unknown'}")
    lines.append(f"points    {rep['points']:,}")
    lines.append(f"bounds    {_fmt_bounds(rep['bounds_min'], rep['bounds_max'])}")
    lines.append(f"scale     {rep['scales']}  offset {rep['offsets']}")
    lines.append(f"fields    {', '.join(rep['standard_fields'])}")
    if rep["extra_fields"]:
        lines.append(f"extra     {', '.join(rep['extra_fields'])}")
    if "time_span" in rep:
        ts = rep["time_span"]
        lines.append(f"time      {'%.6f..%.6f s' % tuple(ts) if ts else 'none'}"
                     + (f"  ({rep['non_finite_times']} non-finite)" if rep["non_finite_times"] else ""))
        for k, (lo, hi) in rep["field_ranges"].items():
            lines.append(f"  {k:<20} {lo:g} .. {hi:g}")
    return "\n".join(lines)


def describe(path, scan: bool = False, deep: bool = False, bin_features: int | None = None) -> dict:
    """What ``lt-info`` reports about ``path``: a dataset (its directory or ``dataset.toml``; ``deep``:
    also check every image, label and exposure time), a LAS/LAZ file (``scan``: read all points) or a
    raw ``.bin`` scan (KITTI, or nuScenes for ``*.pcd.bin``; ``bin_features`` float32 values per point).
    A dataset with problems raises :class:`~toolkit.errors.ManifestError` listing all of them."""
    path = Path(path)
    if path.is_dir() or path.suffix.lower() == ".toml":
        return dataset_report(path, deep)
    if path.suffix.lower() in (".las", ".laz"):
        return las_report(path, scan)
    if path.suffix.lower() == ".bin" and path.is_file():
        return bin_report(path, bin_features)
    if not path.exists():
        raise InputError(path, "not found", "pass a dataset directory, dataset.toml, a LAS/LAZ file or a .bin scan")
    raise InputError(path, f"unknown file type {path.suffix!r}",
                     "pass a dataset directory, dataset.toml, .las/.laz or a .bin scan")
