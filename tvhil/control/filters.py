"""Small signal filters with a variable period (the estimators are called with the measured cycle time)."""

from __future__ import annotations

import math


class LowPass:
    """First-order low-pass y += (1 - exp(-dt/tau)) (u - y), exact for an input held over the period; the first
    sample initialises. Units of the signal; ``tau_s`` 0 passes the input through."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.y = 0.0
        self.init = False

    def reset(self) -> None:
        self.y = 0.0
        self.init = False

    def step(self, u: float, dt_s: float) -> float:
        if not self.init:
            self.y = u
            self.init = True
        else:
            self.y += (1.0 - math.exp(-dt_s / self.tau_s)) * (u - self.y) if self.tau_s > 0.0 else u - self.y
        return self.y


class Derivative:
    """Low-passed backward difference of a signal, units of the signal per second (the first sample gives 0)."""

    def __init__(self, tau_s: float) -> None:
        self.lp = LowPass(tau_s)
        self.prev = math.nan

    def reset(self) -> None:
        self.lp.reset()
        self.prev = math.nan

    def step(self, u: float, dt_s: float) -> float:
        d = 0.0 if not math.isfinite(self.prev) else (u - self.prev) / dt_s
        self.prev = u
        return self.lp.step(d, dt_s)
