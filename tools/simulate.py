"""lt-simulate: write a simulated mobile-mapping dataset with exact ground truth.

    lt-simulate --preset tiny --seed 1 --out /tmp/tiny
    lt-simulate --preset small --seed 7 --out sample_data/small --noise none,label_policy=0.7
    lt-simulate --preset benchmark --campaigns 4 --out bench/ --noise all,capture_time=off
    lt-simulate --preset small --realistic --out sim/          # façade relief, furniture, hedges, rough ground
    lt-simulate --preset small --realism ../shared/data/semantickitti_sample --out realism/   # vs real scans
    lt-simulate --preset small --realistic --realism ../shared/data/semantickitti_sample --out realism_after/

``--realism REAL_DIR`` writes no dataset: it scans ``--realism-seconds`` of one campaign of the
preset's street (shortened to ``--realism-length`` metres) and compares its shape features with
the labelled real scans in REAL_DIR (SemanticKITTI layout): realism.json / .md / .png in --out
(see toolkit/realism.py). ``--realism-scanner velodyne`` (the default) scans the simulated
street with an HDL-64E-style rotating sensor, as the real scans were; ``profile`` with the
preset's own two profile scanners.

``--noise`` items (comma-separated, applied left to right on the defaults): ``none``, ``all``,
``NAME=VALUE``, ``NAME=on``, ``NAME=off``; names: confusion, boundary, small_objects, spill,
small_pixels, label_policy, occlusion, capture_time, boresight, time_offset, trajectory, range,
georef; groups: segmenter, calibration. See toolkit/simulate/noise.py for what each does.
"""

from __future__ import annotations

import json
from pathlib import Path

from toolkit import simulate
from toolkit.errors import InputError
from toolkit.options import default_of
from toolkit.simulate import PRESETS, SimulateOptions

from ._options import add_out, make_parser, options_from_args, run_tool


def _default(name):
    return default_of(SimulateOptions, name)


def build_parser():
    p = make_parser("lt-simulate", "Simulate mobile-mapping campaigns (strips, trajectory, images, label images, "
                    "ground truth) over one procedural street and write them as a dataset directory.")
    p.add_argument("--preset", choices=sorted(PRESETS), default=_default("preset"), help="size of the simulation")
    p.add_argument("--seed", type=int, default=_default("seed"),
                   help="random seed; the same seed gives byte-identical files")
    add_out(p, help="dataset directory to write (must be empty or new)")
    p.add_argument("--campaigns", type=int, default=_default("campaigns"), help="number of campaigns (None: the preset's)")
    p.add_argument("--noise", default=_default("noise"),
                   help="noise sources, e.g. 'none', 'all', 'none,label_policy=0.7', 'capture_time=off,boundary=3'")
    p.add_argument("--workers", type=int, default=_default("workers"),
                   help="processes for strips and image batches (0: one per core, at most 4; tiny: 1); any number "
                        "gives the same files")
    p.add_argument("--realistic", action="store_true",
                   help="add the detail real streets have: façade relief, street furniture, opaque hedges and bushes "
                        "with relief (front hedges along the sidewalk), bumpy gardens, a cambered road with the kerb "
                        "above its gutter, 2 cm range noise, mixed points at depth edges")
    p.add_argument("--realism", type=Path, default=None, metavar="REAL_DIR",
                   help="compare the street's geometry with labelled real scans (SemanticKITTI layout) instead of "
                        "writing a dataset; the report goes to --out")
    p.add_argument("--realism-seconds", type=float, default=8.0, help="--realism: seconds of one campaign scanned")
    p.add_argument("--realism-length", type=float, default=120.0, help="--realism: street length [m] (0: the preset's)")
    p.add_argument("--realism-scanner", choices=("velodyne", "profile"), default="velodyne",
                   help="--realism: how the simulated street is scanned: velodyne = an HDL-64E-style rotating sweep "
                        "a second (the real scans' sensor), profile = the preset's two profile scanners")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def main(args) -> int:
    options = options_from_args(SimulateOptions, args)
    if args.realism is not None:
        return _realism(args, simulate.sim_config(options))
    report = simulate.run(args.out, options, overwrite=args.overwrite)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    elif not args.quiet:
        print(report.summary_line())
    return 0


def _realism(args, cfg) -> int:
    from toolkit.realism import mean_ks, realism_report, short_config
    if not args.realism.is_dir():
        raise InputError("--realism", f"{args.realism} is not a directory", "pass a SemanticKITTI-style directory")
    if args.realism_seconds <= 0:
        raise InputError("--realism-seconds", f"{args.realism_seconds} is not positive", "use e.g. 8")
    if args.realism_length:
        cfg = short_config(cfg, args.realism_length)
    r = realism_report(args.realism, args.out, cfg, args.seed, args.realism_seconds, overwrite=args.overwrite,
                       scanner=args.realism_scanner)
    t = r["transfer"]
    if args.json:
        print(json.dumps(r, indent=1))
    elif not args.quiet:
        rr = t.get("real_to_real", {}).get("mean_iou", float("nan"))
        print(f"{cfg.name} ({args.realism_scanner}): sim->real mIoU {100 * t['sim_to_real']['mean_iou']:.1f} %, "
              f"real->real {100 * rr:.1f} % (means over the real scans), "
              f"mean KS {mean_ks(r):.3f}; report {r['written'][1]}")
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "simulate")


if __name__ == "__main__":
    raise SystemExit(run())
