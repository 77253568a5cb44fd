"""Latency statistics by the reference's rule (the paper's Table I), numpy only: the report, the twin's
predictions and whoever else summarises latencies use these."""

from __future__ import annotations

import math

import numpy as np


def percentile_rank(values: np.ndarray, q: float) -> float:
    """Percentile by the reference's rule: element ``int(n*q)`` of the ascending-sorted values.

    No interpolation; the index is clamped to ``n-1`` (so q=1 gives the maximum) and NaN is returned for
    empty input. ``q`` is a fraction in [0, 1]. This is the rule used for the paper's Table I P90/P99.
    """
    arr = np.sort(np.asarray(values, dtype=np.float64).ravel())
    n = arr.size
    if n == 0:
        return math.nan
    return float(arr[min(int(n * q), n - 1)])


def latency_stats(latencies: np.ndarray) -> dict[str, float]:
    """Mean, P90 and P99 (the reference's percentile rule) of finite latencies; NaN where there are none."""
    mean = float(np.mean(latencies)) if latencies.size else math.nan
    return {"mean": mean, "p90": percentile_rank(latencies, 0.90), "p99": percentile_rank(latencies, 0.99)}
