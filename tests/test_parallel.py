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
