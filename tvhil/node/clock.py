"""Clocks that nodes take as arguments: wall time for real-time runs, a logical clock for lockstep.
Design notes: docs/design/node.md."""

from __future__ import annotations

import gc
import math
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Protocol


class Clock(Protocol):
    """Time source of a node, s."""

    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Block until ``now() >= t_s`` (a logical clock jumps there)."""
        ...


#: how long before its target :meth:`WallClock.sleep_until` stops sleeping and spins (a sleep overshoots by the
#: timer slack, 50 us for normal threads, 0 under SCHED_FIFO, plus the wake-up latency), s
SPIN_S = 0.0002
#: the longest single sleep of :meth:`WallClock.sleep_until`, s: a far target is slept towards in such steps
#: (``time.sleep`` overflows beyond ~9.2e9 s)
MAX_SLEEP_S = 1.0


class WallClock:
    """Monotonic wall time (``time.monotonic``), s since the clock was made."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Seconds since construction."""
        return time.monotonic() - self._t0

    def sleep_until(self, t_s: float) -> None:
        """Sleep until ``t_s``: a coarse sleep to :data:`SPIN_S` before it, then a spin that yields the CPU
        (``sleep(0)``) for sub-millisecond accuracy. (The spin used to start 1.5 ms early, which at 1 kHz is the
        whole period.) A far target is slept towards in steps of at most :data:`MAX_SLEEP_S`.

        Raises:
            ValueError: ``t_s`` is not a finite number (NaN would spin for ever, infinity sleep for ever).
        """
        if not math.isfinite(t_s):
            raise ValueError(f"cannot sleep until {t_s} s: not a finite time")
        while True:
            left = t_s - self.now()
            if left <= 0:
                return
            if left > SPIN_S:
                time.sleep(min(left - SPIN_S, MAX_SLEEP_S))
            else:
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


_freeze_lock = threading.Lock()
_freeze_depth = 0
_gc_was_enabled = True
#: a node's loop runs a young-generation collection every this many cycles, at a point of its cycle where it
#: waits anyway (see :func:`collect_young`)
COLLECT_EVERY_CYCLES = 100


@contextmanager
def frozen_heap() -> Iterator[None]:
    """Around a node's run loop: no garbage collection at moments the loop does not choose.

    On entry: one full collection, then every object alive goes to the collector's permanent generation
    (``gc.freeze``), so nothing during the loop traverses the start-up heap (imports, DBC, solver: a full
    collection of it takes 10-30 ms, a stall of many 1 kHz periods), and automatic collection is switched off (a
    young-generation collection, ~0.3 ms when it comes by itself every ~700 allocations, made a 1 kHz loop miss
    its deadline every 0.69 s). The loop calls :func:`collect_young` where it can afford it. On exit everything is
    as before. Nested and concurrent uses (both nodes in one process) restore when the last one ends.
    """
    global _freeze_depth, _gc_was_enabled
    with _freeze_lock:
        if _freeze_depth == 0:
            _gc_was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
        _freeze_depth += 1
    try:
        yield
    finally:
        with _freeze_lock:
            _freeze_depth -= 1
            if _freeze_depth == 0:
                gc.unfreeze()
                if _gc_was_enabled:
                    gc.enable()


def collect_young(cycle: int) -> None:
    """Every :data:`COLLECT_EVERY_CYCLES` cycles, collect the two young generations (objects made since the loop
    started; the start-up heap is frozen): tens of microseconds, at a moment the caller picks. A no-op when
    automatic collection is on (outside :func:`frozen_heap`)."""
    if cycle % COLLECT_EVERY_CYCLES == 0 and not gc.isenabled():
        gc.collect(1)


#: how long a lockstep node under a real-time scheduling policy polls for the other node's frames before it
#: blocks (see :func:`lockstep_spin_s`), s
LOCKSTEP_SPIN_S = 0.001


def realtime_policy() -> bool:
    """This process runs under SCHED_FIFO or SCHED_RR (e.g. started with ``chrt -f``)."""
    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):  # not Linux
        return False


def lockstep_spin_s(lockstep: bool) -> float:
    """How long a node polls (yielding the CPU between polls) before blocking on the bus, s.

    In lockstep each node waits on the other all the time, and a blocked process needs a wake-up (on a virtual
    machine 50-150 us, twice per cycle), so polling instead makes lockstep faster. Under SCHED_FIFO/RR
    (:func:`realtime_policy`) a poll that yields gives the CPU to the other node. Under the normal scheduler, on
    2 CPUs, polling too was measured again (2026-12-25, docs/speed.md): faster in 3 of 4 interleaved pairs, by 3-14 %
    at the median, less than the machine's own swing, for both CPUs held for the whole run; pinning each node to a
    CPU of its own gained nothing. So :data:`LOCKSTEP_SPIN_S` in lockstep under a real-time policy, else 0.
    Real-time runs never poll: they sleep between periods."""
    return LOCKSTEP_SPIN_S if lockstep and realtime_policy() else 0.0
