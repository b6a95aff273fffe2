"""Summary statistics of a sample, as the reports and benchmarks give them (numpy's linear percentiles).

    percentile(x, 99)                  a float; nan for an empty sample
    summary(x, 1e-3, (50, 99, 99.9))   {"n", "p50", "p99", "p99.9", "mean", "max"} of x * scale (None when empty)
    tick_stats(x, 1e-3)                {"median", "p99", "mean", "max"} of x * scale (None when empty)

Both compute on the sample as given (NaN included: filter first where a NaN means "no value").
"""

from __future__ import annotations

import numpy as np


def percentile(x, p: float) -> float:
    """The p-th percentile of x as a float (nan when x is empty)."""
    return float(np.percentile(np.asarray(x, float), p)) if len(x) else float("nan")


def summary(x, scale: float = 1.0, qs=(50, 99)) -> dict:
    """n, the qs percentiles ("p50", "p99", "p99.9", ...), mean and max of x * scale (scaled first); every
    value but n None when x is empty (JSON has no NaN)."""
    a = np.asarray(x, float) * scale
    keys = [f"p{q:g}" for q in qs]
    if a.size == 0:
        return {"n": 0, **{k: None for k in keys}, "mean": None, "max": None}
    p = np.percentile(a, qs)
    return {"n": int(a.size), **{k: float(v) for k, v in zip(keys, p)}, "mean": float(a.mean()), "max": float(a.max())}


def tick_stats(x, scale: float = 1.0) -> dict:
    """median, p99, mean, max of x (times scale), the benchmarks' and compare's tick-time form; None values when x
    is empty (JSON has no NaN)."""
    s = summary(x, scale)
    return {"median": s["p50"], "p99": s["p99"], "mean": s["mean"], "max": s["max"]}
