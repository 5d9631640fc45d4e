"""lt-cluster: k-means on the points' label histograms; a cluster id per point and a summary.

    lt-cluster --in transfer_out/ --out cluster_out/            # k = 32, as in the paper
    lt-cluster --in transfer_out/ --out cluster_out/ --k 16 --sample 100000 --seed 1

Writes the strips again (``<out>/<campaign>/<strip>.laz``) with a ``cluster`` field (65535 = no
votes), plus ``clusters.json`` (model and per-cluster mean histograms) and ``clusters.md``.
The stage is :func:`toolkit.cluster.run`.
"""

from __future__ import annotations

from toolkit import cluster
from toolkit.cluster import ClusterOptions
from toolkit.options import default_of
from toolkit.parallel import executor_from_args

from ._options import (add_chunk_size, add_execution_options, add_inputs, add_out, add_seed, make_parser,
                       options_from_args, positive_int, run_tool)


def build_parser():
    def d(name):
        return default_of(ClusterOptions, name)

    p = make_parser("lt-cluster", "Cluster the points' normalised label histograms with k-means (paper, fig. 4) "
                    "and write a cluster id per point plus a per-cluster summary.")
    add_inputs(p, help="LAS/LAZ strips with hist_* fields, or directories of them (lt-transfer output)")
    add_out(p, help="output directory (mirrors the input layout)")
    p.add_argument("--k", type=positive_int, default=d("k"), help="number of clusters")
    p.add_argument("--sample", type=positive_int, default=d("sample"),
                   help="voted histograms sampled to fit (MiniBatchKMeans above 50 000)")
    add_seed(p, default=d("seed"), help="random seed (sampling and k-means++)")
    p.add_argument("--n-init", type=positive_int, default=d("n_init"), help="k-means restarts")
    add_chunk_size(p, default=d("chunk_size"))
    add_execution_options(p)
    return p


def main(args) -> int:
    report = cluster.run(args.inputs, args.out, options_from_args(ClusterOptions, args),
                         executor=executor_from_args(args), overwrite=args.overwrite)
    print(report.summary_line())
    return 0


def run(argv=None) -> int:
    return run_tool(main, build_parser(), argv, "cluster")


if __name__ == "__main__":
    raise SystemExit(run())
