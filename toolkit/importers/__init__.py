"""``lt-import``: real data formats -> one dataset every tool reads.

* :func:`~.kitti.import_kitti_object` — a KITTI object ``training``/``testing`` directory
  (``velodyne/``, ``calib/``, ``image_2/``, optional ``label_2/``): one dataset, all frames.
* :func:`~.odometry.import_kitti_odometry` — a KITTI odometry / SemanticKITTI sequence
  (``velodyne/``, ``image_2/`` when present, ``calib.txt``, ``times.txt``, ``poses.txt`` when
  present, SemanticKITTI ``labels/`` when present).
* :func:`~.nuscenes.import_nuscenes` — a nuScenes keyframe in the plain-JSON layout of
  ``../shared/data/nuscenes_sample`` (``calib.json``, ``boxes.json``, six images, one sweep).

Layout written (``--out DATASET``)::

    DATASET/dataset.toml       the manifest (toolkit.dataset)
    DATASET/strips/NAME.laz    one strip per frame (frames), or per --scans-per-strip scans (trajectory)
    DATASET/trajectory.csv     only for a sequence with poses.txt (body = Velodyne)
    DATASET/images.csv         image,camera,time — image paths are ABSOLUTE paths of the source photos
    DATASET/labels/            empty; ``lt-segment --dataset DATASET`` writes labels/<image stem>.png
    DATASET/boxes.json         3-D boxes when the source has them (lt-boxes-1, below)
    DATASET/import.json        what was imported from where, counts, notes

Photos are **referenced, not copied**: ``images.csv`` holds the absolute path of every source
image, so the dataset stays small and the source must stay where it is (move it, and re-import).
Label images do not exist after an import; the campaign's ``labels_dir = "labels"`` tells
``lt-segment`` where to write them, and ``lt-transfer`` runs once they are there. The image size
of every camera is read from its images' headers, never assumed.

Frames and how they are kept apart
----------------------------------
Single frames (KITTI object, a sequence without poses, a nuScenes keyframe) become ONE campaign
with ``kind = "frames"`` (see :mod:`toolkit.dataset`): no trajectory (the identity pose: each
frame's points stay in its own sensor coordinates), one strip per frame, and every point and
exposure of frame ``k`` at time ``k * FRAME_SPACING`` (1000 s). ``lt-transfer`` gives an image
votes only on points within its time window (default 10 s) and refuses a window of 1000 s or
more on a frames campaign, so a frame's points are voted on by its own images only; the ray
tracer's occluders come from the same window, so they too are the frame's own points. Cameras
are deduplicated per distinct calibration (intrinsics, image size and mounting): KITTI object
frames come from several drives (fx 707.0 vs 721.5 px), each distinct calibration is a camera
``image_2``, ``image_2_1``, ``image_2_2``... and each image row names its frame's camera.

A sequence **with** ``poses.txt`` (and ``times.txt``) is a real campaign: the trajectory is the
Velodyne pose of every scan (KITTI's camera-0 poses conjugated by ``Tr``; the world is the first
scan's Velodyne frame, z up), points are written in world coordinates at their scan's time, and
every image votes on the scans within the time window, as for a mobile-mapping run.

Boxes: ``boxes.json`` (contract ``lt-boxes-1``)
-------------------------------------------------
The campaign key ``boxes = "boxes.json"`` names a JSON file::

    {"format": "lt-boxes-1",
     "boxes": [{"strip": "strips/000001.laz",   # exactly as listed in the campaign's strips
                "category": "Car",               # the source's class name (Car, DontCare, car, ...)
                "train_id": 13,                  # Cityscapes trainId, or null = an ignore region
                "center": [x, y, z],             # GRAVITY centre, in the strip's own point coordinates
                "size": [length, width, height],
                "yaw": 0.12,                     # rad about +z of the strip frame; length along +x at 0
                "image": "/abs/.../000001.png",  # the image (as in images.csv) the box was drawn in, or null
                "bbox2d": [x1, y1, x2, y2]}]}    # pixels in that image, or null

KITTI ``label_2`` rows give the BOTTOM centre in rectified camera-0 coordinates and
``rotation_y`` about camera y: the importer lifts the centre by h/2 (camera -y), maps it into the
Velodyne frame (``Tr_velo_to_cam``, ``R0_rect`` inverted) and turns the length axis
``(cos ry, 0, -sin ry)`` the same way for the yaw. (The Velodyne z axis and camera -y differ by
well under 1 degree, so the box stays upright to that accuracy.) Class mapping
(:data:`KITTI_TRAIN_IDS`, :data:`NUSCENES_TRAIN_IDS`): KITTI Car -> 13 car, Pedestrian and
Person_sitting -> 11 person, Cyclist -> null (rider and bicycle in one box), Van, Truck, Tram,
Misc -> null (Cityscapes calls a small van a car and a big one a truck: undecidable), DontCare
-> null with ``bbox2d`` only (``center``, ``size``, ``yaw`` null). nuScenes (boxes already in the
LiDAR frame with gravity centres): car -> 13, pedestrian -> 11, truck -> 14, bus -> 15; bicycle
and motorcycle -> null (their boxes hold the rider when ridden: nuScenes has no rider box),
trailer, construction_vehicle, traffic_cone, barrier -> null (no Cityscapes class they all fall
in).

Every error is an :class:`~toolkit.errors.InputError` (one line with a fix). The dataset is
written into a temporary directory beside ``--out`` and renamed at the end, so a failed import
leaves nothing (or the previous dataset) under the final name.
"""

from __future__ import annotations

from ._writer import BOXES_FORMAT, KITTI_TRAIN_IDS, NUSCENES_TRAIN_IDS, read_boxes
from .kitti import import_kitti_object
from .nuscenes import import_nuscenes
from .odometry import import_kitti_odometry
from .stage import FORMATS, ImportOptions, ImportReport, run

__all__ = ["BOXES_FORMAT", "FORMATS", "ImportOptions", "ImportReport", "KITTI_TRAIN_IDS", "NUSCENES_TRAIN_IDS",
           "import_kitti_object", "import_kitti_odometry", "import_nuscenes", "read_boxes", "run"]
