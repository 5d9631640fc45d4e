"""lt-bench: measure every stage against a baseline in the same run; print JSON.

    lt-bench                                   # this help (the full run takes long: ask for it)
    lt-bench --all                             # all cases, 3 repeats each, medians, 1 thread per case
    lt-bench --cases laz_io dask_workers --repeats 5 --out bench.json    # also bench.md beside it
    lt-bench --scale 0.1 --repeats 1           # a quick look (smaller workloads)
    lt-bench --combine a.json b.json --out all.json   # one table + projection from runs made apart

Each case times our implementation and a baseline in the same process (the machine may be
busy: compare ratios). Rates are per core (numba and torch run with ``--threads`` threads;
Open3D and LightGBM's own predict use their defaults unless the case says otherwise). The
``projection`` block extrapolates one campaign (``--points``, ``--images``) to ``--cores``.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

from toolkit import __version__
from toolkit.bench import CASES, Measurement, case_key, projected_campaign_hours, run_cases
from toolkit.io.atomic import check_writable, write_text_atomic
from toolkit.progress import log

from ._options import make_parser, run_tool

# viz depends on toolkit, never the reverse: its case is added here, by the tool.
TOOL_CASES = CASES + [("tools.bench", "bench_render")]


def bench_render(scale: float = 1.0) -> Measurement:
    """Rendering 1 M coloured points at 640 x 480: numba splat vs Open3D's legacy visualizer (when it runs)."""
    from viz.render import benchmark_backends

    r = benchmark_backends(n_points=max(10_000, int(1_000_000 * scale)), repeats=1)
    b = r["backends"]
    splat = b.get("splat", {}).get("points_per_s")
    base_name = next((n for n in ("open3d", "filament") if "points_per_s" in b.get(n, {})), None)
    return Measurement("render", "points/s", float(splat or 0.0),
                       float(b[base_name]["points_per_s"]) if base_name else None,
                       f"{base_name} backend" if base_name else "", extra={"backends": b, "size": r["size"]})


def build_parser():
    p = make_parser("lt-bench", "Benchmark each stage against a baseline measured in the same run (JSON on stdout).")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--all", action="store_true",
                       help="run every case (lt-bench without arguments only prints this help)")
    which.add_argument("--cases", nargs="*", default=None,
                       help="case names (default: all): " + ", ".join(case_key(f) for _, f in TOOL_CASES))
    p.add_argument("--repeats", type=int, default=3, help="runs per case (medians reported)")
    p.add_argument("--scale", type=float, default=1.0, help="workload size factor")
    p.add_argument("--threads", type=int, default=1, help="numba / torch threads per case (1: per-core rates)")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here (and a Markdown table beside it)")
    p.add_argument("--cores", type=int, default=16, help="cores of the machine the campaign projection is for")
    p.add_argument("--points", type=float, default=1e9, help="points of the projected campaign")
    p.add_argument("--images", type=float, default=1e4, help="images of the projected campaign")
    p.add_argument("--views-per-point", type=float, default=None,
                   help="votes per point for the projection (default: measured on the transfer_vs_naive case's "
                        "street, else by the dask_workers job)")
    p.add_argument("--combine", type=Path, nargs="+", default=None, metavar="JSON",
                   help="earlier lt-bench outputs whose cases join this report (a case measured again replaces "
                        "the saved one; later files replace earlier ones); without --cases nothing new is run")
    return p


def saved_cases(paths) -> list[dict]:
    """The cases of earlier lt-bench JSON outputs, one per case name (the last file naming it wins)."""
    from toolkit.errors import InputError
    from toolkit.io.textfiles import load_json

    by_name: dict[str, dict] = {}
    for path in paths:
        rep = load_json(path, "lt-bench output", "pass a JSON file lt-bench --out wrote")
        cases = rep.get("cases") if isinstance(rep, dict) else None
        if not isinstance(cases, list) or not all(isinstance(c, dict) and "case" in c for c in cases):
            raise InputError(str(path), "is not an lt-bench output (no list of cases)",
                             "pass a JSON file lt-bench --out wrote")
        for c in cases:
            by_name[c["case"]] = dict(c, source=str(path))
    return list(by_name.values())


def combine(saved: list[dict], measured: list[dict]) -> list[dict]:
    """Saved cases with those measured now in their place (same case name), in the saved order."""
    now = {c["case"]: c for c in measured}
    merged = [now.pop(c["case"], c) for c in saved]
    return merged + [c for c in measured if c["case"] in now]


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.3e}"


def markdown(report: dict) -> str:
    lines = ["# lt-bench" + ("" if report.get("complete", True) else " (partial: run still going or interrupted)"), "",
             f"toolkit {report['toolkit']}, {report['machine']['cores_seen']} cores seen, "
             f"load average {report['machine']['load_average']}, {report['threads']} thread(s) per case", ""]
    if report.get("combined_from"):
        lines += ["Cases combined from " + ", ".join(report["combined_from"]) + " (each file's own load and "
                  "repeats; a case measured in this run replaces a saved one)", ""]
    lines += ["| case | unit | ours | baseline | ratio | goal | met |", "|---|---|---:|---:|---:|---|---|"]
    for r in report["cases"]:
        if r.get("status") != "ok":
            lines.append(f"| {r['case']} | {r['status']} | | | | | |")
            continue
        lines.append(f"| {r['case']} | {r['unit']} | {_fmt(r['ours'])} | {_fmt(r['baseline'])} "
                     f"({r['baseline_name']}) | {_fmt(r['ratio'])} | {r['goal']} | {_fmt(r.get('goal_met'))} |")
    pr = report["projection"]
    lines += ["", f"Projected campaign ({pr['assumptions']['points']:.0e} points, {pr['assumptions']['images']:.0e} "
              f"images, {pr['assumptions']['views_per_point']:.2f} views per point) on {pr['assumptions']['cores']} "
              f"cores: **{pr['hours_on_cores']:.2f} h** ({pr['core_hours']:.1f} core-hours).", "",
              "| part | core-seconds | from |", "|---|---:|---|"]
    lines += [f"| {k} | {v:,.0f} | {pr['rates'][k]} |" for k, v in pr["core_seconds"].items()]
    lines += [f"| {m.split(':')[0]} | missing | {m.split(': ', 1)[-1]} |" for m in pr.get("missing", [])]
    a = pr["assumptions"]
    lines += ["", "Assumptions:", "",
              f"- views per point {a['views_per_point']:.2f}: {a['views_per_point_source']}; measured: "
              + (", ".join(f"{k} {v:.2f}" for k, v in a.get("views_per_point_measured", {}).items()) or "none"),
              "- segmentation: " + (", ".join(f"{k} {v}" for k, v in a.get("segmentation", {}).items()) or "–"),
              f"- LAZ passes: {a['laz_reads']} reads + {a['laz_writes']} writes of every point ("
              + ", ".join(f"{k} {v['reads']}+{v['writes']}" for k, v in a.get("laz_passes", {}).items()) + ")",
              f"- LAS passes (uncompressed intermediates): {a.get('las_reads', 0)} reads + {a.get('las_writes', 0)} "
              "writes (" + ", ".join(f"{k} {v['reads']}+{v['writes']}" for k, v in a.get("las_passes", {}).items()) + ")",
              f"- {a.get('rates', '')}; {a['scaling']}",
              "- not included: " + "; ".join(a.get("not_included", []))]
    return "\n".join(lines) + "\n"


def main(args) -> int:
    if args.out is not None:
        check_writable(args.out, args.overwrite)
        check_writable(args.out.with_suffix(".md"), args.overwrite)
    known = {case_key(f) for _, f in TOOL_CASES} | {f for _, f in TOOL_CASES}
    unknown = [c for c in args.cases or [] if c not in known]
    if unknown:
        from toolkit.errors import InputError
        raise InputError("--cases", f"unknown case(s) {unknown}",
                         "use some of " + ", ".join(case_key(f) for _, f in TOOL_CASES))
    machine = {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
               "cores_seen": os.cpu_count()}

    def report(results: list[dict], complete: bool) -> dict:
        load = [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None
        return {"toolkit": __version__, "machine": machine | {"load_average": load},
                "threads": max(1, args.threads), "repeats": max(1, args.repeats), "scale": args.scale,
                "complete": complete, "cases": results,
                "projection": projected_campaign_hours(results, points=args.points, images=args.images,
                                                       views_per_point=args.views_per_point, cores=args.cores)}

    def save(rep: dict) -> None:
        text = json.dumps(rep, indent=2, default=float)
        write_text_atomic(args.out, text + "\n", overwrite=True)
        write_text_atomic(args.out.with_suffix(".md"), markdown(rep), overwrite=True)

    saved = saved_cases(args.combine) if args.combine else []

    def partial(results: list[dict]) -> None:
        last = results[-1]
        if last.get("status") == "ok":
            log.warning("%s: ours %.4g %s, baseline %s, ratio %s (%.0f s)", last["case"], last["ours"], last["unit"],
                        _fmt(last["baseline"]), _fmt(last["ratio"]), last["seconds"])
        else:
            log.warning("%s: %s", last["case"], last["status"])
        if args.out is not None:
            save(report(combine(saved, results), complete=False))

    if args.combine and args.cases is None:
        measured = []
    else:
        measured = run_cases(args.cases, repeats=max(1, args.repeats), scale=args.scale, cases=TOOL_CASES,
                             threads=max(1, args.threads), on_result=partial)
    results = combine(saved, measured)
    final = report(results, complete=True)
    if saved:
        final["combined_from"] = [str(p) for p in args.combine]
    print(json.dumps(final, indent=2, default=float))
    if args.out is not None:
        save(final)
    return 0


def run(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    if not argv:                          # the full run takes the better part of an hour: never by accident
        parser.print_help()
        return 0
    return run_tool(main, parser, argv, "bench")


if __name__ == "__main__":
    raise SystemExit(run())
