"""Clocks that nodes take as arguments: wall time for real-time runs, a logical clock for lockstep.

A lockstep node must not let wall time into anything that shapes its output (E2E timeouts, freshness), or runs
would differ with machine load; it advances a :class:`LogicalClock` by one period per control cycle instead.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Time source of a node, s."""

    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block until ``now() >= t_s`` (a logical clock jumps there)."""
        ...


class WallClock:
    """Monotonic wall time (``time.monotonic``), s since the clock was made."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Seconds since construction."""
        return time.monotonic() - self._t0

    def sleep_until(self, t_s: float) -> None:
        """Sleep until ``t_s`` (coarse sleep, then a short spin for sub-millisecond accuracy)."""
        while True:
            left = t_s - self.now()
            if left <= 0:
                return
            if left > 0.002:
                time.sleep(left - 0.0015)
            elif left > 0.0002:
                time.sleep(0)


class LogicalClock:
    """Time that moves only when told: ``advance(dt)`` or ``sleep_until``. Deterministic."""

    def __init__(self, t0_s: float = 0.0) -> None:
        self._t = t0_s

    def now(self) -> float:
        """The logical time, s."""
        return self._t

    def advance(self, dt_s: float) -> None:
        """Move time forward by ``dt_s``."""
        self._t += dt_s

    def sleep_until(self, t_s: float) -> None:
        """Jump to ``t_s`` (never backwards)."""
        if t_s > self._t:
            self._t = t_s
