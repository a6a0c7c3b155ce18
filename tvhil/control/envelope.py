"""The stability envelope: a region of the (beta, beta-dot) phase plane outside which the controller gives up
yaw-rate tracking for stabilisation. Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EnvelopeConfig:
    """Tuning of :class:`StabilityEnvelope` (SI units; see the design notes for the sources).

    Attributes:
        beta_bound_deg: steady sideslip bound 1/B2, deg (4.5).
        slope_s: B1/B2, the sideslip rate's lever, s (0.26, He et al. 2006).
        ramp_width: |s| from 1 to 1 + this moves the weight of stabilisation from 0 to 1 (0.25: the weight is full
            at 5.6 deg of steady sideslip).
        gain_nm: the stabilising moment per unit of s, N m (4000: the yaw-moment limit at |s| = 1, so the blend is
            continuous and the full moment is reached where the weight is).
        release_index: |s| below which the car counts as back inside (0.7).
        hold_s: it must stay inside for this long before tracking returns, s (0.3).
        release_rate_per_s: rate at which the weight falls after that, 1/s (2: 0.5 s from full to none).
        rate_filter_tau_s: low-pass of beta_dot, s (0.03: the a_y quantum 0.098 m/s^2 / 22 m/s = 0.26 deg/s of noise
            per sample, against the region's 23 deg/s scale).
        min_speed_mps: below it the envelope is off (beta is ill-defined), m/s (5).
    """

    beta_bound_deg: float = 4.5
    slope_s: float = 0.26
    ramp_width: float = 0.25
    gain_nm: float = 4000.0
    release_index: float = 0.7
    hold_s: float = 0.3
    release_rate_per_s: float = 2.0
    rate_filter_tau_s: float = 0.03
    min_speed_mps: float = 5.0


class StabilityEnvelope:
    """One :meth:`step` per control cycle; see the design notes."""

    def __init__(self, config: EnvelopeConfig | None = None) -> None:
        self.config = config if config is not None else EnvelopeConfig()
        c = self.config
        self.b2_per_rad = 1.0 / math.radians(c.beta_bound_deg)
        self.b1_s = c.slope_s * self.b2_per_rad
        self.reset()

    def reset(self) -> None:
        """Inside, no weight, no filter state."""
        self.index = 0.0
        self.weight = 0.0
        self.outside = False
        self.beta_dot_rps = 0.0
        self.mz_stab_nm = 0.0
        self._inside_s = 0.0
        self._rate_init = False

    @property
    def left(self) -> bool:
        """The car has left the region and not yet settled back (stabilisation in charge, at some weight)."""
        return self.outside

    def left_out_of_turn(self, turn_sense: float) -> bool:
        """:attr:`left`, on the side out of the turn: the index's sign (the stabilising moment's) against
        ``turn_sense`` (+1 a left turn, -1 a right one, 0 straight: either side). The friction estimate takes only
        this as evidence of the road's limit: a car that leaves the region into its turn (a low-speed turn-in, where
        the kinematic sideslip l_r r / v_x points into the turn and grows) has not reached the road's grip."""
        return self.outside and self.mz_stab_nm * turn_sense <= 0.0

    def step(self, vx_mps: float, beta_rad: float, ay_mps2: float, r_rps: float, dt_s: float) -> float:
        """One cycle: measured speed (m/s), estimated sideslip (rad), lateral acceleration (m/s^2), yaw rate
        (rad/s), period (s). Returns the weight of stabilisation in [0, 1]; :attr:`mz_stab_nm` is the moment."""
        c = self.config
        if not (vx_mps >= c.min_speed_mps) or not all(math.isfinite(v) for v in (beta_rad, ay_mps2, r_rps)):
            self.reset()
            return 0.0
        rate = ay_mps2 / vx_mps - r_rps
        if not self._rate_init:
            self.beta_dot_rps = rate
            self._rate_init = True
        else:
            self.beta_dot_rps += (1.0 - math.exp(-dt_s / c.rate_filter_tau_s)) * (rate - self.beta_dot_rps)
        s = self.b1_s * self.beta_dot_rps + self.b2_per_rad * beta_rad
        self.index = abs(s)
        self.mz_stab_nm = c.gain_nm * s
        w_now = min(max((self.index - 1.0) / c.ramp_width, 0.0), 1.0)
        if self.index > 1.0:
            self.outside = True
            self._inside_s = 0.0
        elif self.outside:
            self._inside_s = self._inside_s + dt_s if self.index < c.release_index else 0.0
            if self._inside_s >= c.hold_s:
                self.outside = False
        if w_now >= self.weight:
            self.weight = w_now
        elif not self.outside:
            self.weight = max(w_now, self.weight - c.release_rate_per_s * dt_s)
        return self.weight

    def blend(self, mz_track_nm: float) -> float:
        """The yaw moment with the envelope: (1 - w) M_track + w M_stab, N m."""
        w = self.weight
        return mz_track_nm if w <= 0.0 else (1.0 - w) * mz_track_nm + w * self.mz_stab_nm
