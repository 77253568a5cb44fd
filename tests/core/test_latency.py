"""twinloop.latency: the reference's percentile rule and a batch's mean, P90 and P99."""

import math

import numpy as np

from twinloop.latency import latency_stats, percentile_rank


def test_percentile_rank_reference_rule():
    values = np.arange(1.0, 11.0)
    assert percentile_rank(values, 0.9) == 10.0  # int(10*0.9) = 9 -> 10
    assert percentile_rank(values, 0.99) == 10.0  # int(9.9) = 9
    assert percentile_rank(values, 0.5) == 6.0  # index 5
    assert percentile_rank(values, 0.0) == 1.0
    assert percentile_rank(values, 1.0) == 10.0  # clamped to n-1
    assert percentile_rank(np.array([7.0, 3.0, 9.0, 1.0, 5.0]), 0.5) == 5.0  # sorted 1,3,5,7,9; index 2
    assert percentile_rank(np.array([7.0, 3.0, 9.0, 1.0, 5.0]), 0.9) == 9.0  # index 4
    assert percentile_rank(np.array([4.2]), 0.99) == 4.2
    assert math.isnan(percentile_rank(np.array([]), 0.9))


def test_latency_stats_are_the_mean_and_the_rules_percentiles():
    values = np.arange(1.0, 101.0)
    assert latency_stats(values) == {"mean": 50.5, "p90": 91.0, "p99": 100.0}
    empty = latency_stats(np.array([]))
    assert all(math.isnan(v) for v in empty.values())
