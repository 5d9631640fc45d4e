import numpy as np

from toolkit.parallel import Executor


def _square_sum(seed: int) -> float:
    return float((np.random.default_rng(seed).normal(size=1000) ** 2).sum())


def test_sync_and_local_cluster_give_identical_results_in_order():
    seeds = list(range(6))
    with Executor("sync") as ex:
        one = ex.map(_square_sum, seeds)
    with Executor("local", workers=2) as ex:
        two = ex.map(_square_sum, seeds)
        assert ex.dashboard_link is not None
    assert one == two
    assert one == [_square_sum(s) for s in seeds]


def _pid(_) -> int:
    import os
    return os.getpid()


def test_nested_withs_share_one_cluster_until_the_outermost_ends():
    """Stages that each open the executor they are given (``with ex:``) run on one cluster: the
    same worker processes answer inside both, and the cluster stops with the outermost ``with``."""
    ex = Executor("local", workers=2)
    with ex:
        outer = set(ex.map(_pid, range(8)))
        with ex:                      # what a stage does with the pipeline's executor
            inner = set(ex.map(_pid, range(8)))
        assert ex.client is not None  # the inner exit did not stop it
        again = set(ex.map(_pid, range(8)))
    assert ex.client is None
    assert inner <= outer | again and again <= outer | inner and len(outer | inner | again) <= 2


def test_a_lazy_executor_starts_its_cluster_at_the_first_map_only():
    import os
    ex = Executor("local", workers=2, lazy=True)
    with ex:
        assert ex.client is None      # nothing mapped: no cluster (a rerun with every stage up to date)
        pids = set(ex.map(_pid, range(4)))
        assert ex.client is not None and os.getpid() not in pids
        with ex:
            assert set(ex.map(_pid, range(4))) <= pids | set(ex.map(_pid, range(4)))
    assert ex.client is None
    with Executor("sync", lazy=True) as sync:   # in-process stays in-process
        assert sync.map(_pid, [0]) == [os.getpid()]
