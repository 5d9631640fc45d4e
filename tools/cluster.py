"""lt-cluster: k-means on the points' label histograms; a cluster id per point and a summary.

    lt-cluster --in transfer_out/ --out cluster_out/            # k = 32, as in the paper
    lt-cluster --in transfer_out/ --out cluster_out/ --k 16 --sample 100000 --seed 1

Writes the strips again (``<out>/<campaign>/<strip>.laz``) with a ``cluster`` field (65535 = no
votes), plus ``clusters.json`` (model and per-cluster mean histograms) and ``clusters.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from toolkit.cluster import HistogramKMeans, cluster_strip, sample_strip, summarize, write_report
from toolkit.errors import InputError
from toolkit.io.atomic import check_writable
from toolkit.io.las import LasSource
from toolkit.io.lock import output_lock
from toolkit.io.strips import find_strips, output_path
from toolkit.parallel import executor_from_args
from toolkit.progress import log

from ._options import add_execution_options, make_parser, positive_int, run_tool


def build_parser():
    p = make_parser("lt-cluster", "Cluster the points' normalised label histograms with k-means (paper, fig. 4) "
                    "and write a cluster id per point plus a per-cluster summary.")
    p.add_argument("--in", dest="inputs", nargs="+", required=True,
                   help="LAS/LAZ strips with hist_* fields, or directories of them (lt-transfer output)")
    p.add_argument("--out", dest="out_dir", required=True, help="output directory (mirrors the input layout)")
    p.add_argument("--k", type=positive_int, default=32, help="number of clusters")
    p.add_argument("--sample", type=positive_int, default=200_000,
                   help="voted histograms sampled to fit (MiniBatchKMeans above 50 000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (sampling and k-means++)")
    p.add_argument("--n-init", type=positive_int, default=3, help="k-means restarts")
    p.add_argument("--chunk-size", type=positive_int, default=1_000_000, help="points per chunk when streaming a strip")
    add_execution_options(p)
    return p


def main(args) -> int:
    strips = find_strips(args.inputs)
    with output_lock(args.out_dir, "lt-cluster"):
        return _main(args, strips)


def _main(args, strips) -> int:
    out_dir = Path(args.out_dir)
    jobs = [(str(src), str(output_path(out_dir, rel))) for rel, src in strips]
    for _, dst in jobs:                       # refuse before any work, not half way through
        check_writable(dst, args.overwrite)
    for name in ("clusters.json", "clusters.md"):
        check_writable(out_dir / name, args.overwrite)
    # Each strip contributes to the fitting sample in proportion to its size.
    sizes = [LasSource(src).point_count for src, _ in jobs]
    total = max(sum(sizes), 1)
    rate = min(1.0, 1.5 * args.sample / total)   # a margin: not every point has votes
    seeds = np.random.SeedSequence(args.seed).generate_state(len(jobs))
    with executor_from_args(args) as ex:
        parts = ex.map(_sample, list(zip([s for s, _ in jobs], [int(s) for s in seeds])),
                       desc="sampling", unit="strip", rate=rate, chunk_size=args.chunk_size)
        sample = np.concatenate(parts) if parts else np.zeros((0, 20), np.uint16)
        if len(sample) == 0:
            raise InputError(", ".join(map(str, args.inputs)), "no point has any label vote",
                             "run lt-transfer first (or check that images saw the strips)")
        km = HistogramKMeans(args.k, max_sample=args.sample, n_init=args.n_init, random_state=args.seed)
        km.fit(sample)
        log.info("fitted %d clusters (%s) on %d histograms", args.k, km.algorithm_, km.n_samples_fit_)
        results = ex.map(cluster_strip, jobs, desc="clustering", unit="strip", model=km.to_dict(),
                         overwrite=args.overwrite, chunk_size=args.chunk_size)
    summaries = summarize(results)
    js, md = write_report(out_dir, km, summaries, results, overwrite=args.overwrite)
    n = sum(r["points"] for r in results)
    print(f"clustered {n:,} points of {len(jobs)} strip(s) into {args.k} clusters ({km.algorithm_} k-means "
          f"on {km.n_samples_fit_:,} histograms); summary: {md}")
    return 0


def _sample(item, rate: float, chunk_size: int):
    path, seed = item
    return sample_strip(path, rate, seed, chunk_size)


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "cluster")


if __name__ == "__main__":
    raise SystemExit(run())
