"""lt-bench: measure every stage against a baseline in the same run; print JSON.

    lt-bench                      # all cases, 3 repeats each, medians
    lt-bench --cases laz_io dask_workers --repeats 5 --out bench.json
"""

from __future__ import annotations

import json
import platform
from pathlib import Path

from toolkit import __version__
from toolkit.bench import CASES, projected_campaign_hours, run_cases
from toolkit.io.atomic import check_writable, write_text_atomic

from ._options import make_parser, run_tool


def build_parser():
    p = make_parser("lt-bench", "Benchmark each stage against a baseline measured in the same run (JSON on stdout).")
    p.add_argument("--cases", nargs="*", default=None,
                   help="case names (default: all): " + ", ".join(f.removeprefix("bench_") for _, f in CASES))
    p.add_argument("--repeats", type=int, default=3, help="runs per case (medians reported)")
    p.add_argument("--scale", type=float, default=1.0, help="workload size factor")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    p.add_argument("--cores", type=int, default=16, help="cores of the machine the campaign projection is for")
    return p


def main(args) -> int:
    if args.out is not None:
        check_writable(args.out, args.overwrite)
    results = run_cases(args.cases, repeats=max(1, args.repeats), scale=args.scale)
    report = {
        "toolkit": __version__, "machine": {"python": platform.python_version(), "cpu": platform.processor(),
                                            "cores_seen": __import__("os").cpu_count()},
        "cases": results,
        "projection": projected_campaign_hours(results, cores=args.cores),
    }
    text = json.dumps(report, indent=2, default=float)
    print(text)
    if args.out is not None:
        write_text_atomic(args.out, text, overwrite=args.overwrite)
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "bench")


if __name__ == "__main__":
    raise SystemExit(run())
