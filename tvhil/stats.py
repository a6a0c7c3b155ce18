"""Small statistics shared by reports: percentiles of latency and step-time samples, exact from a list of samples
or from a bounded :class:`LogHistogram` (what the nodes keep over runs of any length)."""

from __future__ import annotations

import math
from array import array
from typing import Iterable, Sequence

_log = math.log

#: relative resolution of :class:`LogHistogram`'s percentiles (1 %)
RESOLUTION = 0.01


class LogHistogram:
    """Counts of positive samples in log-spaced bins: memory fixed at construction, whatever the number of samples.

    Bin ``i >= 1`` holds ``[lo * g**(i-1), lo * g**i)`` with ``g = (1 + resolution)**2``; a percentile is reported
    as its bin's geometric centre clamped to the exact ``min`` and ``max``, so it is within ``resolution`` (relative)
    of the exact nearest-rank percentile of the samples (:func:`percentiles` on the list). Samples below ``lo``
    (zero and negative ones too) share bin 0 and samples at or above ``hi`` the last bin: a percentile falling there
    is reported as ``min`` or ``max`` (exact at the ends, not within ``resolution`` in between). The count, the sum,
    the exact ``min``, ``max`` and the most recent sample (``last``) are kept too. Unit-free: the samples' unit is
    the caller's (the car keeps seconds with ``lo = 1e-7``, the controller microseconds with ``lo = 0.1``).
    ``append`` costs about one ``math.log``; ``len()`` is the number of samples.
    """

    __slots__ = ("lo", "hi", "resolution", "count", "total", "min", "max", "last", "_k", "_inv_lo", "_nbins",
                 "_counts")

    def __init__(self, lo: float, hi: float, resolution: float = RESOLUTION) -> None:
        if not (0.0 < lo < hi) or not (0.0 < resolution < 1.0):
            raise ValueError(f"need 0 < lo < hi and 0 < resolution < 1 (got lo={lo}, hi={hi}, resolution={resolution})")
        self.lo, self.hi, self.resolution = lo, hi, resolution
        self._k = 1.0 / (2.0 * math.log1p(resolution))  # bins per e-fold: 1 / ln g
        self._inv_lo = 1.0 / lo
        self._nbins = math.ceil(math.log(hi / lo) * self._k)  # regular bins 1.._nbins, overflow _nbins + 1
        self._counts = array("q", bytes(8 * (self._nbins + 2)))
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf
        self.last = math.nan

    @property
    def nbytes(self) -> int:
        """Memory of the bin counts, bytes (constant)."""
        return self._counts.itemsize * len(self._counts)

    def append(self, x: float) -> None:
        """Count one sample."""
        self.count += 1
        self.total += x
        self.last = x
        if x > self.max:
            self.max = x
        if x < self.min:
            self.min = x
        y = x * self._inv_lo
        if y < 1.0:
            self._counts[0] += 1
        else:
            i = int(_log(y) * self._k) + 1
            self._counts[i if i <= self._nbins else self._nbins + 1] += 1

    def extend(self, xs: Iterable[float]) -> None:
        """Count every sample of ``xs``."""
        for x in xs:
            self.append(x)

    def merge(self, other: LogHistogram) -> None:
        """Add ``other``'s samples (same ``lo``, ``hi`` and resolution); ``last`` becomes ``other``'s if it has any."""
        if (other.lo, other.hi, other.resolution) != (self.lo, self.hi, self.resolution):
            raise ValueError("histograms with different bins cannot be merged")
        for i, c in enumerate(other._counts):
            self._counts[i] += c
        self.count += other.count
        self.total += other.total
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)
        if other.count:
            self.last = other.last

    def clear(self) -> None:
        """Forget every sample."""
        for i in range(len(self._counts)):
            self._counts[i] = 0
        self.count = 0
        self.total = 0.0
        self.min, self.max, self.last = math.inf, -math.inf, math.nan

    def __len__(self) -> int:
        return self.count

    def quantile(self, q: float) -> float:
        """The nearest-rank ``q`` quantile (0 <= q <= 1) within the resolution (see the class); NaN when empty."""
        if self.count == 0:
            return math.nan
        rank = min(self.count - 1, max(0, math.ceil(q * self.count) - 1))  # 0-based, as :func:`percentiles`
        if rank == self.count - 1:
            return self.max
        seen = 0
        for i, c in enumerate(self._counts):
            seen += c
            if seen > rank:
                break
        if i == 0:
            return self.min
        if i > self._nbins:
            return self.max
        centre = self.lo * math.exp((i - 0.5) / self._k)
        return min(max(centre, self.min), self.max)


def percentiles(samples: Sequence[float] | LogHistogram, scale: float = 1.0) -> dict[str, float]:
    """p50, p99 and max of ``samples`` times ``scale`` (nearest-rank percentiles; from a :class:`LogHistogram`
    within its resolution, its max exact); NaN when empty."""
    if isinstance(samples, LogHistogram):
        if samples.count == 0:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
        return {"p50": samples.quantile(0.50) * scale, "p99": samples.quantile(0.99) * scale,
                "max": samples.max * scale, "n": samples.count}
    if not samples:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    xs = sorted(samples)
    n = len(xs)

    def rank(q: float) -> float:
        return xs[min(n - 1, max(0, math.ceil(q * n) - 1))] * scale

    return {"p50": rank(0.50), "p99": rank(0.99), "max": xs[-1] * scale, "n": n}


def latency_histogram() -> LogHistogram:
    """The car's round-trip latency histogram: seconds, 0.1 us .. 100 s at 1 %."""
    return LogHistogram(1e-7, 100.0)


def step_time_histogram() -> LogHistogram:
    """The controller's step-time histogram: microseconds, 0.1 us .. 100 s at 1 %."""
    return LogHistogram(0.1, 1e8)
