"""lt-info: summarise a dataset manifest or a LAS/LAZ file.

    lt-info sample_data/small/dataset.toml
    lt-info strip.laz --scan        # also read the points: time span, field ranges
    lt-info -q dataset.toml --deep  # no output: exit 0 if valid, 2 (one error line) if not
    lt-info velodyne/000000.bin     # a KITTI scan (float32 x y z r); *.pcd.bin: nuScenes (x y z i ring)

A manifest with problems prints every problem on stdout (``problem   KEY: MESSAGE``) and the
first one as the error line on stderr. GPS times that are NaN (some files store them so) are
counted by ``--scan`` and left out of the time span (``time none (1 non-finite)``).
"""

from __future__ import annotations

import json
from pathlib import Path

from toolkit.dataset import describe, describe_text
from toolkit.errors import ManifestError

from ._options import make_parser, run_tool


def build_parser():
    p = make_parser("lt-info", "Summarise a dataset manifest (dataset.toml or its directory) or a LAS/LAZ file.",
                    overwrite=False)
    p.add_argument("path", type=Path, help="dataset.toml, a dataset directory, a .las/.laz file or a .bin scan")
    p.add_argument("--bin-features", type=int, default=None,
                   help=".bin scans: float32 values per point (default: 5 for *.pcd.bin (nuScenes), else 4 (KITTI))")
    p.add_argument("--scan", action="store_true", help="read all points for time span and field ranges")
    p.add_argument("--deep", action="store_true", help="datasets: also check every image, label and exposure time")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    return p


def main(args) -> int:
    try:
        rep = describe(args.path, scan=args.scan, deep=args.deep, bin_features=args.bin_features)
    except ManifestError as exc:
        # The error line names the first problem; the full list goes to stdout, one per line.
        if not args.quiet:
            for key, message in exc.problems:
                print(f"problem   {key}: {message}")
        raise
    if args.quiet:
        return 0   # -q: a silent check; the exit status says whether the input is valid
    print(json.dumps(rep, indent=2, default=str) if args.json else describe_text(rep))
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "info")


if __name__ == "__main__":
    raise SystemExit(run())
