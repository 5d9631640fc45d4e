"""What every importer shares: the temporary dataset directory, deduplicated cameras, strips,
the image list, boxes and the manifest (see the package docstring for the layout)."""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np

from ..dataset import FRAME_SPACING, MANIFEST_NAME, open_dataset, write_image_list, write_manifest
from ..errors import InputError, OutputExistsError
from ..geometry import Camera, Pose
from ..io.atomic import TMP_PREFIX, write_text_atomic
from ..io.las import write_points
from ..records import PointCloud
from ..geometry.pose import orthonormal_pose

BOXES_FORMAT = "lt-boxes-1"

#: KITTI label_2 type -> Cityscapes trainId (None = ignore region).
KITTI_TRAIN_IDS: dict[str, int | None] = {
    "Car": 13, "Pedestrian": 11, "Person_sitting": 11,
    "Cyclist": None, "Van": None, "Truck": None, "Tram": None, "Misc": None, "DontCare": None,
}
#: nuScenes detection class -> Cityscapes trainId (None = ignore region).
NUSCENES_TRAIN_IDS: dict[str, int | None] = {
    "car": 13, "pedestrian": 11, "truck": 14, "bus": 15,
    "bicycle": None, "motorcycle": None, "trailer": None, "construction_vehicle": None,
    "traffic_cone": None, "barrier": None,
}


def frame_time(k: int) -> float:
    """The time of frame ``k`` of a frames campaign."""
    return float(k) * FRAME_SPACING


def require_points(cloud, path):
    """A scan with no points is a file cut short or a placeholder, not a frame to import."""
    if len(cloud) == 0:
        raise InputError(path, "scan holds no points (an empty file)",
                         "copy the scan again from the source, or remove this frame")
    return cloud


class DatasetBuilder:
    """Collects a dataset in a temporary directory beside ``out``; :meth:`commit` renames it."""

    def __init__(self, out, overwrite: bool = False, name: str | None = None, creation_date=None):
        self.out = Path(out)
        self.creation_date = creation_date      # LAS header date of every strip (None: LasWriter's default)
        if self.out.exists() and not overwrite:
            raise OutputExistsError(str(self.out))
        if self.out.exists() and not self.out.is_dir():
            raise InputError(self.out, "exists and is not a directory", "choose another --out")
        self.name = name or self.out.name
        self.tmp = self.out.parent / f"{TMP_PREFIX}{uuid.uuid4().hex[:8]}-{self.out.name}"
        self.tmp.mkdir(parents=True)
        (self.tmp / "strips").mkdir()
        (self.tmp / "labels").mkdir()
        self.cameras: dict[str, dict] = {}
        self._camera_keys: dict[tuple, str] = {}
        self.images: list[dict] = []
        self.strips: list[str] = []
        self.boxes: list[dict] = []
        self.points = 0
        self.notes: list[str] = []

    def __enter__(self) -> "DatasetBuilder":
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.tmp.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)

    # -- content ---------------------------------------------------------------------------------
    def camera(self, base: str, cam: Camera, pose: Pose) -> str:
        """The manifest name of a camera with this calibration (camera -> body pose), added once."""
        pose = orthonormal_pose(pose)
        table = {"width": int(cam.width), "height": int(cam.height), "fx": float(cam.fx), "fy": float(cam.fy),
                 "cx": float(cam.cx), "cy": float(cam.cy), "distortion": [float(d) for d in cam.distortion],
                 "lever_arm": [float(v) for v in pose.t], "rotation": [[float(v) for v in row] for row in pose.R]}
        key = (base, table["width"], table["height"]) + tuple(
            np.round(np.r_[[table[k] for k in ("fx", "fy", "cx", "cy")], table["distortion"],
                           table["lever_arm"], np.ravel(table["rotation"])], 9).tolist())
        if key not in self._camera_keys:
            n = sum(1 for k in self._camera_keys if k[0] == base)
            name = base if n == 0 else f"{base}_{n}"
            self._camera_keys[key] = name
            self.cameras[name] = table
        return self._camera_keys[key]

    def add_image(self, image: Path, camera: str, time: float) -> str:
        path = str(Path(image).resolve())
        self.images.append({"image": path, "camera": camera, "time": float(time)})
        return path

    def add_strip(self, stem: str, cloud: PointCloud) -> str:
        rel = f"strips/{stem}.laz"
        offset = np.floor([cloud["x"].min(), cloud["y"].min(), cloud["z"].min()]) if len(cloud) else np.zeros(3)
        write_points(self.tmp / rel, cloud, overwrite=False, offset=offset, creation_date=self.creation_date)
        self.strips.append(rel)
        self.points += len(cloud)
        return rel

    def add_box(self, strip: str, category: str, train_id, center=None, size=None, yaw=None, image=None,
                bbox2d=None) -> None:
        self.boxes.append({
            "strip": strip, "category": category, "train_id": train_id,
            "center": None if center is None else [float(v) for v in center],
            "size": None if size is None else [float(v) for v in size],
            "yaw": None if yaw is None else float(yaw),
            "image": image, "bbox2d": None if bbox2d is None else [float(v) for v in bbox2d]})

    # -- output ----------------------------------------------------------------------------------
    def commit(self, kind: str, source: dict, ground_truth: str | None = None, trajectory: str | None = None,
               with_boxes: bool = False, max_gap: float | None = None) -> Path:
        """Write images.csv, boxes.json, the manifest and import.json; validate; rename into place."""
        if not self.strips:
            raise InputError(source.get("dir", self.out), "no scans found", "point the importer at a directory with scans")
        campaign = {"name": self.name, "kind": kind}
        if trajectory is not None:
            campaign["trajectory"] = trajectory
            if max_gap is not None:
                campaign["max_gap"] = float(max_gap)
        if self.images:
            write_image_list(self.tmp / "images.csv", self.images)
            campaign["images"] = "images.csv"
        campaign["labels_dir"] = "labels"
        campaign["strips"] = list(self.strips)
        if ground_truth:
            campaign["ground_truth"] = ground_truth
        if with_boxes:
            write_text_atomic(self.tmp / "boxes.json", json.dumps({"format": BOXES_FORMAT, "boxes": self.boxes},
                                                                  indent=1) + "\n")
            campaign["boxes"] = "boxes.json"
        manifest = {"dataset": {"name": self.name, "format_version": 1, "label_set": "cityscapes"},
                    "cameras": self.cameras, "campaigns": [campaign]}
        write_manifest(self.tmp / MANIFEST_NAME, manifest)
        report = dict(source, name=self.name, kind=kind, strips=len(self.strips), points=self.points,
                      images=len(self.images), cameras=sorted(self.cameras), boxes=len(self.boxes) if with_boxes else None,
                      notes=self.notes)
        write_text_atomic(self.tmp / "import.json", json.dumps(report, indent=1) + "\n")
        open_dataset(self.tmp)   # the manifest we wrote must open (a bug of ours otherwise)
        old = None
        if self.out.exists():
            old = self.out.parent / f"{TMP_PREFIX}{uuid.uuid4().hex[:8]}-old-{self.out.name}"
            os.replace(self.out, old)
        os.replace(self.tmp, self.out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.out / MANIFEST_NAME


def read_boxes(path) -> list[dict]:
    """Read an ``lt-boxes-1`` file (see the package docstring) -> its list of box dicts."""
    from ..io.textfiles import load_json

    data = load_json(Path(path), "box file", "check the campaign's boxes path", "write lt-boxes-1 JSON")
    if not isinstance(data, dict) or data.get("format") != BOXES_FORMAT or not isinstance(data.get("boxes"), list):
        raise InputError(path, f"not an {BOXES_FORMAT} box file", "re-import the source with lt-import")
    return data["boxes"]
