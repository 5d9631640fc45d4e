"""lt-occupancy: in how many distinct campaigns was each point's voxel measured (v_count, v_norm).

    lt-occupancy --dataset sim/ --transforms aligned/transforms.json --out occ/
    lt-occupancy --in transfer_out/ --transforms aligned/transforms.json --out occ/ --workers 2
    lt-occupancy --in aligned/ --out occ/              # strips already aligned (lt-align --write-strips)

Writes ``<out>/<campaign>/<strip>.laz`` (the input strips with every field kept, plus ``v_count``
and ``v_norm = v_count / N``), ``occupancy_report.json`` and ``occupancy_report.md``. Voxels lie on
one fixed-origin grid (``--voxel``, ``--grid-origin``); the work streams by tiles (``--tile-size``):
memory is bounded by the points of one tile, and the result is the same for any tile size.
"""

from __future__ import annotations

from pathlib import Path

from toolkit.align import FAR_APART_M, campaign_extents, check_common_frame, collect_strips, load_transforms
from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.io.strips import output_path
from toolkit.occupancy.stage import (DEFAULT_TILE, DEFAULT_VOXEL, OccupancyOptions, compute_occupancy,
                                     write_occupancy_report)
from toolkit.parallel import executor_from_args
from toolkit.progress import log

from toolkit.io.lock import output_lock

from ._options import add_execution_options, make_parser, run_tool


def _triple(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise InputError("--grid-origin", f"expected 'X,Y,Z' in metres, got {text!r}", "e.g. --grid-origin 0,0,0")
    return vals


def build_parser():
    p = make_parser("lt-occupancy", "Count in how many distinct campaigns each 5 cm voxel was measured and "
                                    "write v_count and v_norm per point.")
    p.add_argument("--dataset", type=Path, default=None, help="dataset manifest (dataset.toml or its directory)")
    p.add_argument("--in", dest="inputs", type=Path, nargs="+", default=None,
                   help="strip directories laid out <dir>/<campaign>/<strip>.laz (raw, transferred or aligned)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--transforms", type=Path, default=None,
                   help="transforms.json from lt-align: points are aligned on the fly before voxelising")
    p.add_argument("--voxel", type=float, default=DEFAULT_VOXEL, help="voxel edge [m]")
    p.add_argument("--tile-size", type=float, default=DEFAULT_TILE,
                   help="tile edge [m] (a multiple of --voxel); memory is bounded by one tile's points")
    p.add_argument("--grid-origin", type=_triple, default=(0.0, 0.0, 0.0), help="x,y,z of a voxel corner [m]")
    add_execution_options(p)
    return p


def main(args) -> int:
    if args.dataset is None and not args.inputs:
        raise InputError("--dataset/--in", "no input given", "pass --dataset DIR and/or --in DIR")
    with output_lock(args.out, "lt-occupancy"):
        return _main(args)


def _main(args) -> int:
    if args.dataset is None and not args.inputs:
        raise InputError("--dataset/--in", "no input given", "pass --dataset DIR and/or --in DIR")
    opt = OccupancyOptions(args.voxel, args.tile_size, tuple(args.grid_origin))
    opt.grid
    strips, campaigns, epsg = collect_strips(args.dataset, args.inputs)
    for name in ("occupancy_report.json", "occupancy_report.md"):
        check_writable(args.out / name, args.overwrite)
    for s in strips:
        check_writable(output_path(args.out, Path(s.relative)), args.overwrite)
    extents = campaign_extents(strips, campaigns)
    check_common_frame(extents, campaigns[0], FAR_APART_M)
    transforms, aligned_with = None, None
    if args.transforms is not None:
        reference, transforms = load_transforms(args.transforms)
        missing = [c for c in campaigns if c not in transforms]
        if missing:
            raise InputError(args.transforms, f"no transforms for campaign(s) {missing}",
                             "run lt-align over the same campaigns")
        aligned_with = f"{args.transforms} (onto {reference})"
    args.out.mkdir(parents=True, exist_ok=True)
    with executor_from_args(args) as ex:
        report = compute_occupancy(strips, campaigns, args.out, opt, ex, transforms, aligned_with,
                                   overwrite=args.overwrite, epsg=epsg)
    paths = write_occupancy_report(report, args.out, overwrite=True)
    log.warning("%d points in %d tiles over %d campaigns; largest tile %d points (%.0f MiB)", report.points,
                len(report.tiles), report.n_campaigns, report.max_tile_points, report.max_tile_peak_bytes / 2**20)
    print(paths["report"])
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "occupancy")


if __name__ == "__main__":
    raise SystemExit(run())
