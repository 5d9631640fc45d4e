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

from toolkit import importers
from toolkit.importers import FORMATS, ImportOptions
from toolkit.options import default_of
from toolkit.progress import verbosity

from ._options import add_out, make_parser, options_from_args, run_tool


def build_parser():
    p = make_parser("lt-import", "Import KITTI object frames, a KITTI odometry / SemanticKITTI sequence or a "
                                 "nuScenes keyframe as a dataset (dataset.toml, strips, image list, boxes).")
    p.add_argument("format", choices=FORMATS, help="the source layout")
    p.add_argument("source", type=Path, help="the source directory (KITTI training/testing, a sequence, a keyframe)")
    add_out(p, help="the dataset directory to write")
    p.add_argument("--name", default=None, help="dataset and campaign name (default: the source directory's name)")
    p.add_argument("--frames", nargs="+", default=None, help="kitti-object: only these frames (e.g. 000000 000007)")
    p.add_argument("--calib", type=Path, default=None,
                   help="kitti-odometry: the calibration file (default SOURCE/calib.txt)")
    p.add_argument("--scans-per-strip", type=int, default=default_of(ImportOptions, "scans_per_strip"),
                   help="kitti-odometry with poses: scans written into one strip")
    return p


def main(args) -> int:
    report = importers.run(args.format, args.source, args.out, options_from_args(ImportOptions, args),
                           overwrite=args.overwrite)
    if verbosity() >= 0:
        print(report.summary_line())
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "import")


if __name__ == "__main__":
    raise SystemExit(run())
