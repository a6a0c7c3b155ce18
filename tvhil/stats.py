"""Small statistics shared by reports (percentiles of latency and step-time samples)."""

from __future__ import annotations

import math
from typing import Sequence


def percentiles(samples: Sequence[float], scale: float = 1.0) -> dict[str, float]:
    """p50, p99 and max of ``samples`` times ``scale`` (nearest-rank percentiles); NaN when empty."""
    if not samples:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    xs = sorted(samples)
    n = len(xs)

    def rank(q: float) -> float:
        return xs[min(n - 1, max(0, math.ceil(q * n) - 1))] * scale

    return {"p50": rank(0.50), "p99": rank(0.99), "max": xs[-1] * scale, "n": n}
