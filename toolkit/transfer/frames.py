"""Single LiDAR frames with calibrated cameras (KITTI, nuScenes) as a dataset ``lt-transfer`` reads.

A frame has no trajectory: its points and camera poses are in the sensor's own frame. Written as
a dataset, that frame is the world and the body, the trajectory is the identity over [-0.5, 0.5] s,
every point and every exposure has time 0, and each camera's mounting is its camera -> LiDAR
pose, so ``lt-transfer`` runs on the real frames unchanged.

Example::

    f = kitti.frames("kitti_object/training")[0]
    cal = kitti.read_calib(f.calib)
    write_frame_dataset("ds", kitti.read_velodyne(f.velodyne),
                        [("image_2", cal.camera, cal.pose, "labels/000000.png", f.image)])
    # then: lt-transfer --dataset ds --out out
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from ..geometry import Camera, Trajectory
from ..geometry.pose import nearest_rotation
from ..io.las import write_points
from ..records import PointCloud


def write_frame_dataset(root, points: PointCloud, cameras, name: str = "frame") -> Path:
    """Write one frame as a dataset: ``cameras`` = [(name, Camera, Pose camera->lidar, label PNG, image or None)].

    The label PNGs are copied into ``labels/``; an image that is None is replaced by the label PNG
    (the transfer reads only labels). Returns the manifest path.
    """
    import tomli_w

    root = Path(root)
    (root / "labels").mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    pc = points.with_fields(gps_time=np.zeros(len(points)))
    offset = np.floor([pc["x"].min(), pc["y"].min(), pc["z"].min()]) if len(pc) else np.zeros(3)
    write_points(root / "strip_000.laz", pc, overwrite=True, offset=offset)
    Trajectory(np.array([-0.5, 0.0, 0.5]), np.zeros((3, 3)), np.repeat(np.eye(3)[None], 3, axis=0)).write_csv(
        root / "trajectory.csv")
    rows = ["image,camera,time"]
    table = {}
    for cam_name, cam, pose, label_png, image in cameras:
        stem = cam_name
        shutil.copyfile(label_png, root / "labels" / f"{stem}.png")
        src = Path(image) if image is not None else Path(label_png)
        img = root / "images" / f"{stem}{src.suffix}"
        shutil.copyfile(src, img)
        rows.append(f"images/{img.name},{cam_name},0.0")
        cam: Camera
        table[cam_name] = {"width": cam.width, "height": cam.height, "fx": float(cam.fx), "fy": float(cam.fy),
                           "cx": float(cam.cx), "cy": float(cam.cy), "distortion": [float(d) for d in cam.distortion],
                           "lever_arm": np.asarray(pose.t, dtype=float).tolist(),
                           "rotation": nearest_rotation(pose.R).tolist()}
    (root / "images.csv").write_text("\n".join(rows) + "\n")
    manifest = {"dataset": {"name": name, "format_version": 1, "label_set": "cityscapes"},
                "cameras": table,
                "campaigns": [{"name": name, "trajectory": "trajectory.csv", "images": "images.csv",
                               "labels_dir": "labels", "strips": ["strip_000.laz"]}]}
    (root / "dataset.toml").write_text(tomli_w.dumps(manifest))
    return root / "dataset.toml"
