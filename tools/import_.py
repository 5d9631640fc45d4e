"""lt-import: turn a real data set into a dataset every lt-* tool reads.

    lt-import kitti-object kitti/training --out ds_kitti        # all frames, label_2 -> boxes.json
    lt-import kitti-odometry sequences/00 --out ds_seq00         # poses.txt -> one trajectory campaign
    lt-import kitti-odometry semantickitti_sample --calib calib_sequence00.txt --out ds_sk   # labels/ -> gt_label
    lt-import nuscenes nuscenes_sample --out ds_nus
    lt-segment --dataset ds_kitti --weights W.pth && lt-transfer --dataset ds_kitti --out transfer_out

Photos are referenced by absolute path (not copied); label images are made afterwards by
``lt-segment --dataset DATASET`` into ``DATASET/labels/``. The manifest layout, how single frames
are kept apart and the boxes file are described in :mod:`toolkit.importers`.
"""

from __future__ import annotations

from pathlib import Path

from toolkit.importers import import_kitti_object, import_kitti_odometry, import_nuscenes
from toolkit.progress import verbosity

from ._options import make_parser, run_tool

FORMATS = ("kitti-object", "kitti-odometry", "nuscenes")


def build_parser():
    p = make_parser("lt-import", "Import KITTI object frames, a KITTI odometry / SemanticKITTI sequence or a "
                                 "nuScenes keyframe as a dataset (dataset.toml, strips, image list, boxes).")
    p.add_argument("format", choices=FORMATS, help="the source layout")
    p.add_argument("source", type=Path, help="the source directory (KITTI training/testing, a sequence, a keyframe)")
    p.add_argument("--out", type=Path, required=True, help="the dataset directory to write")
    p.add_argument("--name", default=None, help="dataset and campaign name (default: the source directory's name)")
    p.add_argument("--frames", nargs="+", default=None, help="kitti-object: only these frames (e.g. 000000 000007)")
    p.add_argument("--calib", type=Path, default=None,
                   help="kitti-odometry: the calibration file (default SOURCE/calib.txt)")
    p.add_argument("--scans-per-strip", type=int, default=100,
                   help="kitti-odometry with poses: scans written into one strip")
    return p


def main(args) -> int:
    if args.format == "kitti-object":
        manifest = import_kitti_object(args.source, args.out, args.overwrite, args.name, args.frames)
    elif args.format == "kitti-odometry":
        manifest = import_kitti_odometry(args.source, args.out, args.overwrite, args.name, args.calib,
                                         args.scans_per_strip)
    else:
        manifest = import_nuscenes(args.source, args.out, args.overwrite, args.name)
    if verbosity() >= 0:
        print(f"wrote {manifest}; next: lt-segment --dataset {manifest.parent} (label images), then lt-transfer")
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "import")


if __name__ == "__main__":
    raise SystemExit(run())
