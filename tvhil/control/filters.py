"""Small signal filters with a variable period, as compiled steps on small float arrays.
Design notes: docs/design/control.md."""

from __future__ import annotations

import math

import numpy as np

from tvhil.control.jit import jit

#: a filter's state: [output y, initialised (0/1), previous input (NaN: none yet)]
FILTER_Y, FILTER_INIT, FILTER_PREV = 0, 1, 2
FILTER_SIZE = 3


@jit
def filter_reset(f: np.ndarray) -> None:
    """Clear a filter state (``f``: a :data:`FILTER_SIZE` float array)."""
    f[FILTER_Y] = 0.0
    f[FILTER_INIT] = 0.0
    f[FILTER_PREV] = math.nan


@jit
def lowpass_step(f: np.ndarray, u: float, tau_s: float, dt_s: float) -> float:
    """First-order low-pass y += (1 - exp(-dt/tau)) (u - y), exact for an input held over the period; the first
    sample initialises; ``tau_s`` 0 passes the input through. Returns y (units of the signal)."""
    if f[FILTER_INIT] == 0.0:
        f[FILTER_Y] = u
        f[FILTER_INIT] = 1.0
    elif tau_s > 0.0:
        f[FILTER_Y] += (1.0 - math.exp(-dt_s / tau_s)) * (u - f[FILTER_Y])
    else:
        f[FILTER_Y] += u - f[FILTER_Y]
    y: float = f[FILTER_Y]
    return y


@jit
def derivative_step(f: np.ndarray, u: float, tau_s: float, dt_s: float) -> float:
    """Low-passed backward difference (u - u_prev) / dt, units of the signal per second (the first sample gives
    0)."""
    prev = f[FILTER_PREV]
    d = 0.0 if not math.isfinite(prev) else (u - prev) / dt_s
    f[FILTER_PREV] = u
    return lowpass_step(f, d, tau_s, dt_s)
