"""nuScenes keyframe (``calib.json``, ``boxes.json``, six images, one sweep) -> one frames dataset.

The layout is the plain-JSON export read by :mod:`toolkit.io.nuscenes`. The sweep is frame 0 of a
``kind = "frames"`` campaign in the LiDAR frame; each camera keeps its own calibration (its
``lidar2cam`` already holds the ego motion to its exposure), so all six images are at time 0.
Boxes (gravity centre, l w h, yaw about +z, LiDAR frame) are carried unchanged. nuScenes sweeps
hold the ego vehicle's own roof around the cameras; ``lt-transfer`` derives each camera's margin from
the sweep (``TransferOptions.ego_margin``), so no ``--camera-margin`` is needed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import nuscenes
from ..io.kitti import image_size
from ..io.textfiles import load_json
from ._writer import NUSCENES_TRAIN_IDS, DatasetBuilder, frame_time, require_points


def import_nuscenes(root, out, overwrite: bool = False, name: str | None = None, creation_date=None) -> Path:
    root = Path(root)
    calib_path = root / "calib.json"
    if not calib_path.is_file():
        raise InputError(root, "no calib.json", "pass a nuScenes keyframe directory (calib.json, boxes.json, images, sweep)")
    sweep = nuscenes.sweep_path(calib_path)
    if not sweep.is_file():
        raise InputError(sweep, "the LiDAR sweep named by calib.json is missing", "restore it beside calib.json")
    feats = load_json(calib_path, "calibration file").get("lidar", {}).get("num_pts_feats", 5)
    with DatasetBuilder(out, overwrite, name or root.name, creation_date) as b:
        # read every image's size first: a missing or unreadable image is one error line
        raw = nuscenes.read_calib(calib_path, image_size=(1, 1))
        sizes = {}
        for cam_name, cam in raw.items():
            if cam.image is None:
                raise InputError(f"{calib_path}: cameras.{cam_name}.file", "missing", "use an unmodified calib.json")
            sizes[cam_name] = image_size(cam.image)
        t = frame_time(0)
        cloud = require_points(nuscenes.read_sweep(sweep, features=int(feats)), sweep)
        stem = sweep.name.split(".")[0]
        strip = b.add_strip(stem, cloud.with_fields(gps_time=np.full(len(cloud), t)))
        for cam_name in raw:
            cam = nuscenes.read_calib(calib_path, image_size=sizes[cam_name])[cam_name]
            b.add_image(cam.image, b.camera(cam_name, cam.camera, cam.pose), t)
        boxes_path = root / "boxes.json"
        with_boxes = boxes_path.is_file()
        if with_boxes:
            for box in nuscenes.read_boxes(boxes_path):
                if box.label not in NUSCENES_TRAIN_IDS:
                    b.notes.append(f"boxes.json: unknown label {box.label!r} kept as an ignore box")
                b.add_box(strip, box.label, NUSCENES_TRAIN_IDS.get(box.label), box.center, box.size, box.yaw)
        b.notes.append("nuScenes sweeps hold the ego vehicle around the cameras: lt-transfer derives each camera's "
                       "margin from the sweep (--no-ego-margin to switch off)")
        return b.commit("frames", {"source": "nuscenes", "dir": str(root.resolve()), "frames": 1},
                        with_boxes=with_boxes)
