"""lt-align: align every campaign onto a reference campaign, tile by tile (ICP).

    lt-align --dataset sim/ --out aligned/                       # transforms.json + report
    lt-align --in transfer_out/ --out aligned/ --write-strips    # also aligned strips
    lt-occupancy --in transfer_out/ --transforms aligned/transforms.json --out occ/

Writes ``transforms.json`` (per campaign, per tile 4x4, p_ref = T p), ``align_report.json`` (per
tile fitness, inlier RMSE, convergence, constraint, the transform and why a tile was left
unaligned) and ``align_report.md``; with ``--write-strips`` the aligned strips as
``<out>/<campaign>/<strip>.laz`` with all their fields. The stage is :func:`toolkit.align.run`.
"""

from __future__ import annotations


from toolkit import align
from toolkit.align import AlignOptions
from toolkit.errors import InputError
from toolkit.options import default_of
from toolkit.parallel import executor_from_args

from ._options import (add_chunk_size, add_dataset, add_execution_options, add_inputs, add_old_spelling, add_out,
                       make_parser, options_from_args, run_tool)


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in str(text).split(","))
    except ValueError:
        raise InputError("--grid-origin", f"expected 'X,Y' in metres, got {text!r}", "e.g. --grid-origin 0,0") from None
    return a, b


def build_parser():
    def d(name):
        return default_of(AlignOptions, name)

    p = make_parser("lt-align", "Align campaigns onto a reference campaign per spatial tile with ICP "
                                "(point-to-plane, Tukey kernel, coarse to fine).")
    add_dataset(p, required=False, help="dataset manifest (dataset.toml or its directory)")
    add_inputs(p, required=False,
               help="strip directories laid out <dir>/<campaign>/<strip>.laz (e.g. lt-transfer output)")
    add_out(p)
    p.add_argument("--reference", default=d("reference"), help="campaign to align onto; empty: the first")
    p.add_argument("--tile-size", type=float, default=d("tile_size"), help="tile edge [m]; one transform per tile")
    p.add_argument("--grid-origin", type=_pair, default=d("grid_origin"), help="x,y of a tile corner [m]")
    add_old_spelling(p, "--tile-origin", "grid_origin", type=_pair)
    p.add_argument("--support", type=float, default=d("support"),
                   help="margin [m] around a tile whose samples also inform its transform (not given: half a tile)")
    p.add_argument("--sample-voxel", type=float, default=d("sample_voxel"), help="finest ICP scale [m]")
    p.add_argument("--max-offset", type=float, default=d("max_offset"), help="largest offset searched for [m]")
    p.add_argument("--min-points", type=int, default=d("min_points"),
                   help="static samples needed per tile and campaign")
    p.add_argument("--min-fitness", type=float, default=d("min_fitness"),
                   help="fraction of samples with a partner needed to accept a tile")
    p.add_argument("--min-planarity", type=float, default=d("min_planarity"), help="planarity of samples used")
    p.add_argument("--min-constraint", type=float, default=d("min_constraint"),
                   help="weakest direction's information share needed (rejects sliding along one plane)")
    p.add_argument("--label-field", default=d("label_field"),
                   help="field whose dynamic classes are dropped: auto (label, else gt_label), none, or a name")
    p.add_argument("--max-source-samples", type=int, default=d("max_source_samples"),
                   help="source samples ICP uses per tile (a fixed random subset beyond)")
    p.add_argument("--write-strips", action="store_true", help="also write the aligned strips")
    add_chunk_size(p, default=d("chunk_size"))
    add_execution_options(p)
    return p


def main(args) -> int:
    report = align.run(args.inputs, args.out, options_from_args(AlignOptions, args), dataset=args.dataset,
                       executor=executor_from_args(args), overwrite=args.overwrite)
    print(report.outputs["transforms"])
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "align")


if __name__ == "__main__":
    raise SystemExit(run())
