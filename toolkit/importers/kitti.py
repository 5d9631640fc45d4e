"""KITTI object ``training``/``testing`` directory -> one frames dataset (see :mod:`toolkit.importers`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import kitti
from ..progress import progress
from ._writer import KITTI_TRAIN_IDS, DatasetBuilder, frame_time, require_points


def box_in_velodyne(obj: kitti.KittiObject, calib: kitti.KittiCalib) -> tuple[np.ndarray, tuple, float]:
    """(gravity centre in Velodyne coordinates, (l, w, h), yaw about Velodyne +z) of a label_2 box."""
    h, w, l = obj.dimensions
    centre_rect = np.asarray(obj.location, dtype=np.float64) + np.array([0.0, -h / 2.0, 0.0])
    A = calib.R0_rect @ calib.Tr_velo_to_cam[:, :3]          # velodyne -> rect rotation (to ~1e-6)
    t = calib.R0_rect @ calib.Tr_velo_to_cam[:, 3]
    centre = np.linalg.solve(A, centre_rect - t)
    axis = np.linalg.solve(A, np.array([np.cos(obj.rotation_y), 0.0, -np.sin(obj.rotation_y)]))
    return centre, (l, w, h), float(np.arctan2(axis[1], axis[0]))


def _check_dir(root: Path) -> None:
    if not root.is_dir():
        raise InputError(root, "not a directory", "pass a KITTI object training/ or testing/ directory")
    missing = [d for d in ("velodyne", "calib", "image_2") if not (root / d).is_dir()]
    if missing:
        raise InputError(root, f"lacks {', '.join(d + '/' for d in missing)}",
                         "pass a KITTI object training/ or testing/ directory (velodyne/, calib/, image_2/)")


def import_kitti_object(root, out, overwrite: bool = False, name: str | None = None,
                        frames: list[str] | None = None, creation_date=None) -> Path:
    """Import every frame of a KITTI object directory (or the ``frames`` given) as one dataset."""
    root = Path(root)
    _check_dir(root)
    all_frames = kitti.frames(root)
    if frames:
        have = {f.frame: f for f in all_frames}
        unknown = [f for f in frames if f not in have]
        if unknown:
            raise InputError("--frames", f"no velodyne scan for frame(s) {', '.join(unknown[:5])}",
                             f"use frame names of {root / 'velodyne'}")
        all_frames = [have[f] for f in frames]
    if not all_frames:
        raise InputError(root / "velodyne", "no .bin scans", "pass a KITTI object directory with velodyne/NNNNNN.bin")
    with_boxes = (root / "label_2").is_dir()
    with DatasetBuilder(out, overwrite, name or root.name, creation_date) as b:
        for k, f in enumerate(progress(all_frames, desc="import kitti-object", unit="frame")):
            if not f.calib.is_file():
                raise InputError(f.calib, f"frame {f.frame} has a scan but no calibration",
                                 "restore calib/ for it, or remove its velodyne scan")
            if not f.image.is_file():
                raise InputError(f.image, f"frame {f.frame} has a scan but no image",
                                 "restore image_2/ for it, or remove its velodyne scan")
            size = kitti.image_size(f.image)
            calib = kitti.read_calib(f.calib, image_size=size)
            cam = b.camera("image_2", calib.camera, calib.pose)
            t = frame_time(k)
            cloud = require_points(kitti.read_velodyne(f.velodyne), f.velodyne)
            strip = b.add_strip(f.frame, cloud.with_fields(gps_time=np.full(len(cloud), t)))
            image = b.add_image(f.image, cam, t)
            if with_boxes:
                if not f.labels.is_file():
                    raise InputError(f.labels, f"frame {f.frame} has no label file while label_2/ exists",
                                     "restore it, or move label_2/ away to import without boxes")
                for obj in kitti.read_labels(f.labels):
                    tid = KITTI_TRAIN_IDS.get(obj.type)
                    if obj.type not in KITTI_TRAIN_IDS:
                        b.notes.append(f"{f.labels.name}: unknown type {obj.type!r} kept as an ignore box")
                    if obj.is_dontcare:
                        b.add_box(strip, obj.type, None, image=image, bbox2d=obj.box2d)
                        continue
                    centre, lwh, yaw = box_in_velodyne(obj, calib)
                    b.add_box(strip, obj.type, tid, centre, lwh, yaw, image, obj.box2d)
        return b.commit("frames", {"source": "kitti-object", "dir": str(root.resolve()), "frames": len(all_frames)},
                        with_boxes=with_boxes)
