"""When the yaw-rate feedback acts: a deadband with hysteresis and a ramp, so a straight drive makes no yaw moment
and engaging makes no step (rad/s, s). Design notes: docs/design/control.md."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EngagementConfig:
    """Thresholds of :class:`FeedbackEngagement` (on above, off below: the hysteresis).

    Attributes:
        error_on_rps / error_off_rps: |yaw-rate error| that engages / may release, rad/s.
        r_ref_on_rps / r_ref_off_rps: |yaw-rate reference| (the driver turning) that engages / may release, rad/s.
        release_s: both below their off thresholds this long releases, s.
        ramp_s: the feedback's weight moves between 0 and 1 in this time, s.
        leak_tau_s: time constant of the integrator bleeding to zero while released, s.
    """

    error_on_rps: float
    error_off_rps: float
    r_ref_on_rps: float
    r_ref_off_rps: float
    release_s: float
    ramp_s: float
    leak_tau_s: float


class FeedbackEngagement:
    """The yaw-rate feedback's weight in [0, 1], one :meth:`step` per control cycle of ``dt_s`` seconds."""

    def __init__(self, config: EngagementConfig, dt_s: float) -> None:
        self.config = config
        self.dt_s = dt_s
        self.reset()

    def reset(self) -> None:
        """Released, weight 0."""
        self.engaged = False
        self.weight = 0.0
        self._quiet_s = 0.0

    def step(self, error_rps: float, r_ref_rps: float, limiter_active: bool) -> float:
        """Update from this cycle's yaw-rate error, reference and limiter; returns the feedback weight."""
        c = self.config
        e = abs(error_rps)
        rr = abs(r_ref_rps)
        if e > c.error_on_rps or rr > c.r_ref_on_rps or limiter_active:
            self.engaged = True
            self._quiet_s = 0.0
        elif self.engaged:
            if e < c.error_off_rps and rr < c.r_ref_off_rps:
                self._quiet_s += self.dt_s
                if self._quiet_s >= c.release_s:
                    self.engaged = False
            else:
                self._quiet_s = 0.0
        step = self.dt_s / c.ramp_s if c.ramp_s > 0.0 else 1.0
        target = 1.0 if self.engaged else 0.0
        if self.weight < target:
            self.weight = min(target, self.weight + step)
        elif self.weight > target:
            self.weight = max(target, self.weight - step)
        return self.weight

    def leak(self, integral: float) -> float:
        """The integrator's value after one cycle: unchanged while engaged, bled towards zero while released."""
        if self.engaged:
            return integral
        return integral * (1.0 - self.dt_s / (self.config.leak_tau_s + self.dt_s))
