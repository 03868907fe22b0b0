"""The warm throughput of benchmarks/scale_out.py leaves out each worker's first (cold) scoring."""
from datetime import datetime, timedelta

from benchmarks.scale_out import steady_rate


def _finishes(n_workers: int, n: int, cold_s: float, warm_s: float) -> list:
    """Completion times of ``n`` queued scorings on ``n_workers`` workers that start together: the
    first task of each worker takes ``cold_s``, every later one ``warm_s``."""
    t0, out, free = datetime(2026, 1, 1), [], [0.0] * n_workers
    for k in range(n):
        w = min(range(n_workers), key=free.__getitem__)
        free[w] += cold_s if k < n_workers else warm_s
        out.append(t0 + timedelta(seconds=free[w]))
    return out


def test_the_warm_rate_is_the_per_worker_rate_times_the_workers_whatever_the_cold_start():
    for workers in (1, 2, 3):
        for cold in (0.25, 2.0, 10.0):
            n = 40 * workers  # whole rounds: every worker ends its last task together
            got = steady_rate(_finishes(workers, n, cold, 0.25), workers)
            assert abs(got["scores_per_s"] - workers / 0.25) < 1e-6 * workers / 0.25
            assert got["counted"] == n - workers
            # the cold span counts the start; its rate falls short of the warm one by the cold start's share
            span = (max(_finishes(workers, n, cold, 0.25)) - datetime(2026, 1, 1)).total_seconds()
            if cold > 0.25:
                assert n / span < 0.99 * got["scores_per_s"]
    assert steady_rate(_finishes(2, 2, 2.0, 0.25), 2) == {"scores_per_s": None, "counted": 0, "span_s": None}
