"""lt-align: align every campaign onto a reference campaign, tile by tile (ICP).

    lt-align --dataset sim/ --out aligned/                       # transforms.json + report
    lt-align --in transfer_out/ --out aligned/ --write-strips    # also aligned strips
    lt-occupancy --in transfer_out/ --transforms aligned/transforms.json --out occ/

Writes ``transforms.json`` (per campaign, per tile 4x4, p_ref = T p), ``align_report.json`` (per
tile fitness, inlier RMSE, convergence, constraint, the transform and why a tile was left
unaligned) and ``align_report.md``; with ``--write-strips`` the aligned strips as
``<out>/<campaign>/<strip>.laz`` with all their fields.
"""

from __future__ import annotations

from pathlib import Path

from toolkit.align import (AlignOptions, align_campaigns, check_every_campaign_aligned, collect_strips,
                           write_aligned_strip, write_report)
from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.parallel import executor_from_args
from toolkit.progress import log

from toolkit.io.lock import output_lock

from ._options import add_execution_options, make_parser, run_tool


def _pair(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in str(text).split(","))
    except ValueError:
        raise InputError("--tile-origin", f"expected 'X,Y' in metres, got {text!r}", "e.g. --tile-origin 0,0") from None
    return a, b


def build_parser():
    d = AlignOptions()
    p = make_parser("lt-align", "Align campaigns onto a reference campaign per spatial tile with ICP "
                                "(point-to-plane, Tukey kernel, coarse to fine).")
    p.add_argument("--dataset", type=Path, default=None, help="dataset manifest (dataset.toml or its directory)")
    p.add_argument("--in", dest="inputs", type=Path, nargs="+", default=None,
                   help="strip directories laid out <dir>/<campaign>/<strip>.laz (e.g. lt-transfer output)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--reference", default=None, help="campaign to align onto (default: the first)")
    p.add_argument("--tile-size", type=float, default=d.tile_size, help="tile edge [m]; one transform per tile")
    p.add_argument("--tile-origin", type=_pair, default=(0.0, 0.0), help="x,y of a tile corner [m]")
    p.add_argument("--support", type=float, default=None,
                   help="margin [m] around a tile whose samples also inform its transform (default: half a tile)")
    p.add_argument("--sample-voxel", type=float, default=d.sample_voxel, help="finest ICP scale [m]")
    p.add_argument("--max-offset", type=float, default=d.max_offset, help="largest offset searched for [m]")
    p.add_argument("--min-points", type=int, default=d.min_points, help="static samples needed per tile and campaign")
    p.add_argument("--min-fitness", type=float, default=d.min_fitness,
                   help="fraction of samples with a partner needed to accept a tile")
    p.add_argument("--min-planarity", type=float, default=d.min_planarity, help="planarity of samples used")
    p.add_argument("--min-constraint", type=float, default=d.min_constraint,
                   help="weakest direction's information share needed (rejects sliding along one plane)")
    p.add_argument("--label-field", default=d.label_field,
                   help="field whose dynamic classes are dropped: auto (label, else gt_label), none, or a name")
    p.add_argument("--max-source-samples", type=int, default=d.max_source_samples,
                   help="source samples ICP uses per tile (a fixed random subset beyond)")
    p.add_argument("--write-strips", action="store_true", help="also write the aligned strips")
    add_execution_options(p)
    return p


def main(args) -> int:
    if args.dataset is None and not args.inputs:
        raise InputError("--dataset/--in", "no input given", "pass --dataset DIR and/or --in DIR")
    with output_lock(args.out, "lt-align"):
        return _main(args)


def _main(args) -> int:
    out: Path = args.out
    for name in ("transforms.json", "align_report.json", "align_report.md"):
        check_writable(out / name, args.overwrite)
    strips, campaigns, _ = collect_strips(args.dataset, args.inputs)
    if args.write_strips:
        from toolkit.io.strips import output_path
        for s in strips:
            check_writable(output_path(out, Path(s.relative)), args.overwrite)
    opt = AlignOptions(tile_size=args.tile_size, sample_voxel=args.sample_voxel, max_offset=args.max_offset,
                       min_points=args.min_points, min_fitness=args.min_fitness, min_planarity=args.min_planarity,
                       min_constraint=args.min_constraint, label_field=args.label_field,
                       support=args.support, max_source_samples=args.max_source_samples)
    out.mkdir(parents=True, exist_ok=True)
    with executor_from_args(args) as ex:
        report = align_campaigns(strips, campaigns, args.reference, opt, out, ex, tuple(args.tile_origin))
        paths = write_report(report, out, overwrite=args.overwrite)
        for s in report.summaries:
            log.warning("%s: %d/%d tiles aligned, median shift %.4f m, rotation %.5f deg", s.campaign, s.aligned,
                        s.tiles, s.median_translation_m, s.median_rotation_deg)
        check_every_campaign_aligned(report, paths["report"])
        if args.write_strips:
            transforms = report.transforms()
            by_campaign = [transforms[s.campaign] for s in strips]
            ex.map(_write_one, list(zip(strips, by_campaign)), desc="write aligned strips", unit="strip",
                   out_dir=str(out), overwrite=args.overwrite)
    print(paths["transforms"])
    return 0


def _write_one(item, out_dir: str, overwrite: bool) -> str:
    strip, transforms = item
    return write_aligned_strip(strip, out_dir, transforms, overwrite)


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "align")


if __name__ == "__main__":
    raise SystemExit(run())
