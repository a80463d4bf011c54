"""The benchmark's one percentile definition (numpy.percentile's default, linear interpolation) and the summary
of a sample that every report uses."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

DIGITS = 3
QUANTILES = (50, 90, 99)


def distribution(values: Iterable[float]) -> dict[str, float]:
    """n, p50 / p90 / p99 (numpy.percentile, linear), mean and max of a sample, rounded to 0.001; zeros for an
    empty one."""
    data = np.fromiter(values, dtype=float)
    if data.size == 0:
        return {"n": 0, "p50": 0.0, "p90": 0.0, "p99": 0.0, "mean": 0.0, "max": 0.0}
    p50, p90, p99 = (round(float(x), DIGITS) for x in np.percentile(data, QUANTILES))
    return {
        "n": int(data.size),
        "p50": p50,
        "p90": p90,
        "p99": p99,
        "mean": round(float(data.mean()), DIGITS),
        "max": round(float(data.max()), DIGITS),
    }
