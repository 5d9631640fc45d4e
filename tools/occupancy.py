"""lt-occupancy: in how many distinct campaigns was each point's voxel measured (v_count, v_norm).

    lt-occupancy --dataset sim/ --transforms aligned/transforms.json --out occ/
    lt-occupancy --in transfer_out/ --transforms aligned/transforms.json --out occ/ --workers 2
    lt-occupancy --in aligned/ --out occ/              # strips already aligned (lt-align --write-strips)

Writes ``<out>/<campaign>/<strip>.laz`` (the input strips with every field kept, plus ``v_count``
and ``v_norm = v_count / N``), ``occupancy_report.json`` and ``occupancy_report.md``. Voxels lie on
one fixed-origin grid (``--voxel-size``, ``--grid-origin``); the work streams by tiles
(``--tile-size``): memory is bounded by the points of one tile, and the result is the same for any
tile size. The stage is :func:`toolkit.occupancy.run`.
"""

from __future__ import annotations

from pathlib import Path

from toolkit import occupancy
from toolkit.errors import InputError
from toolkit.occupancy import OccupancyOptions
from toolkit.options import default_of
from toolkit.parallel import executor_from_args

from ._options import (add_chunk_size, add_dataset, add_execution_options, add_inputs, add_old_spelling, add_out,
                       make_parser, options_from_args, run_tool)


def _triple(text: str) -> tuple[float, float, float]:
    try:
        vals = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise InputError("--grid-origin", f"expected 'X,Y,Z' in metres, got {text!r}", "e.g. --grid-origin 0,0,0")
    return vals


def build_parser():
    def d(name):
        return default_of(OccupancyOptions, name)

    p = make_parser("lt-occupancy", "Count in how many distinct campaigns each 5 cm voxel was measured and "
                                    "write v_count and v_norm per point.")
    add_dataset(p, required=False, help="dataset manifest (dataset.toml or its directory)")
    add_inputs(p, required=False,
               help="strip directories laid out <dir>/<campaign>/<strip>.laz (raw, transferred or aligned)")
    add_out(p)
    p.add_argument("--transforms", type=Path, default=None,
                   help="transforms.json from lt-align: points are aligned on the fly before voxelising")
    p.add_argument("--voxel-size", type=float, default=d("voxel_size"), help="voxel edge [m]")
    add_old_spelling(p, "--voxel", "voxel_size", type=float)
    p.add_argument("--tile-size", type=float, default=d("tile_size"),
                   help="tile edge [m] (a multiple of --voxel-size); memory is bounded by one tile's points")
    p.add_argument("--grid-origin", type=_triple, default=d("grid_origin"), help="x,y,z of a voxel corner [m]")
    add_chunk_size(p, default=d("chunk_size"))
    add_execution_options(p)
    return p


def main(args) -> int:
    report = occupancy.run(args.inputs, args.out, options_from_args(OccupancyOptions, args),
                           dataset=args.dataset, transforms=args.transforms, executor=executor_from_args(args),
                           overwrite=args.overwrite)
    print(report.outputs["report"])
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "occupancy")


if __name__ == "__main__":
    raise SystemExit(run())
