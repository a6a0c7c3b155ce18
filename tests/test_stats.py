"""The bounded percentile histogram of :mod:`tvhil.stats` against numpy's exact percentiles."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from tvhil.stats import RESOLUTION, LogHistogram, latency_histogram, percentiles, step_time_histogram


def _nearest_rank(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q * 100.0, method="inverted_cdf"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_match_numpy_within_the_stated_resolution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    # round-trip latencies in s: a log-normal body around 150 us and a tail of late cycles up to 30 ms
    x = np.concatenate([rng.lognormal(math.log(150e-6), 0.3, 20_000), rng.uniform(1e-3, 30e-3, 150)])
    rng.shuffle(x)
    h = latency_histogram()
    h.extend(x.tolist())
    assert len(h) == h.count == len(x) and h.max == x.max() and h.min == x.min() and h.last == x[-1]
    assert h.total == pytest.approx(float(x.sum()), rel=1e-12)
    for q in (0.0, 0.01, 0.25, 0.5, 0.9, 0.99, 0.999, 1.0):
        exact = _nearest_rank(x, q)
        assert abs(h.quantile(q) / exact - 1.0) <= RESOLUTION, q
    exact_pc = percentiles(x.tolist(), 1e6)
    hist_pc = percentiles(h, 1e6)
    assert hist_pc["n"] == exact_pc["n"] and hist_pc["max"] == exact_pc["max"]
    for k in ("p50", "p99"):
        assert abs(hist_pc[k] / exact_pc[k] - 1.0) <= RESOLUTION


def test_the_resolution_bound_is_tight_but_holds_at_every_bin_edge() -> None:
    """Worst cases: samples at the low edge and just below the high edge of bins."""
    h = step_time_histogram()
    g = (1.0 + RESOLUTION) ** 2
    worst = 0.0
    for j in range(100, 1000, 37):
        for x in (0.1 * g ** j * (1 + 1e-9), 0.1 * g ** (j + 1) * (1 - 1e-9)):
            h.clear()
            h.extend([x, 10 * x, 0.1 * x])  # the median is x, away from the exact min and max
            worst = max(worst, abs(h.quantile(0.5) / x - 1.0))
    assert 0.99 * RESOLUTION < worst <= RESOLUTION


def test_memory_does_not_grow_with_the_count() -> None:
    h = latency_histogram()
    size = h.nbytes
    assert size < 20_000  # about 8 kB for 9 decades at 1 %
    h.extend([1e-4] * 1000)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        rng = np.random.default_rng(0)
        for x in rng.lognormal(math.log(1e-4), 1.0, 200_000).tolist():
            h.append(x)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert h.nbytes == size and h.count == 201_000
    assert grown < 10_000  # an array('d') would have grown by 1.6 MB


def test_out_of_range_samples_empty_merge_and_clear() -> None:
    h = LogHistogram(1.0, 100.0)
    assert math.isnan(h.quantile(0.5)) and math.isnan(percentiles(h)["p99"]) and percentiles(h)["n"] == 0
    h.extend([0.0, -1.0, 0.5, 50.0, 1e6])
    assert h.quantile(0.0) == -1.0 and h.quantile(1.0) == 1e6  # the exact ends
    assert h.quantile(0.5) == -1.0  # below lo: reported as the exact min (stated in the docstring)
    assert h.quantile(0.8) == pytest.approx(50.0, rel=RESOLUTION)
    other = LogHistogram(1.0, 100.0)
    other.extend([2.0, 3.0])
    h.merge(other)
    assert h.count == 7 and h.last == 3.0 and h.max == 1e6
    with pytest.raises(ValueError):
        h.merge(LogHistogram(1.0, 10.0))
    h.clear()
    assert len(h) == 0 and math.isnan(h.quantile(0.5)) and h.max == -math.inf
    with pytest.raises(ValueError):
        LogHistogram(0.0, 1.0)


@pytest.mark.parametrize("report", ["car", "controller"])
def test_the_nodes_latency_and_step_times_do_not_grow_with_the_run(report: str) -> None:
    """Issue 19 item 2: an hour at 1 kHz is 3.6 M cycles; the car's round-trip latencies and the controller's step
    times are counted in bounded histograms, not kept (an array of them grew 8 bytes a cycle)."""
    from sim.vehicle_node import VehicleNodeReport
    from tvhil.node.controller_node import ControllerNodeReport

    rec = VehicleNodeReport().latency_s if report == "car" else ControllerNodeReport().step_time_us
    unit = 1e-6 if report == "car" else 1.0  # s and us
    rng = np.random.default_rng(3)
    xs = (rng.lognormal(math.log(200.0), 0.5, 100_000) * unit).tolist()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for x in xs:
            rec.append(x)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 10_000 and len(rec) == 100_000
    exact, got = percentiles(xs), percentiles(rec)
    assert got["max"] == exact["max"] and got["n"] == exact["n"]
    assert abs(got["p99"] / exact["p99"] - 1.0) <= RESOLUTION and abs(got["p50"] / exact["p50"] - 1.0) <= RESOLUTION
