"""The stability envelope: a region of the (beta, beta-dot) phase plane outside which the controller gives up
yaw-rate tracking for stabilisation (issue 17, item 4).

Region
------
The sideslip phase plane of a car at the limit has a stable region around the origin bounded by two nearly
parallel lines: trajectories starting beyond them diverge (the car spins) unless a yaw moment brings them back.
Inagaki, Kushiro and Yamamoto, "Analysis on vehicle stability in critical cornering using phase-plane method"
(AVEC 1994) drew the plane and proposed the lines as a stability judgement; He, Crolla, Levesley and Manning,
"Coordination of active steering, driveline, and braking for integrated vehicle dynamics control" (Proc. IMechE
Part D 220, 2006) give them in the form used here::

    |B1 beta_dot + B2 beta| <= 1        (beta in rad, beta_dot in rad/s)

with B1 = 2.49 s, B2 = 9.55 /rad for their car: a steady sideslip bound of 1/B2 = 6.0 deg and a slope
B1/B2 = 0.26 s, the time over which a sideslip rate carries the car to the line. The same form is the
sideslip-rate/sideslip "stability index" of many later controllers (e.g. Zhang, Wang et al., "Phase-plane
stability region and control of a four-wheel independently driven vehicle", and the review of Chindamo et al.
2018 cited in :mod:`tvhil.control.sideslip`).

Tuning for this car (``[envelope]`` in the controller file): the slope is kept (0.26 s; it is the car's sideslip
time scale at speed, m v / (C_f + C_r) x 2 = 0.26 s at 80 km/h here) and the steady bound is set to
``beta_bound_deg`` = 4.5 deg, below the acceptance limit of 6 deg of peak sideslip with room for the 0.26 s the
stabilising moment needs: the index of the controlled car stays below 0.93 with it in every dry-road maneuver of the
suite (the sine with dwell 0.70 of He's region: 3.1 deg at 7.6 deg/s), and the passive car leaves it in every spin.
The region does not scale with the friction estimate: on a road the estimate overrates, it is exactly the net
that must hold (the usable sideslip shrinks with mu, so a fixed bound is the conservative one).

Reaction
--------
With s = B1 beta_dot + B2 beta, the weight of stabilisation w ramps from 0 at |s| = 1 to 1 at |s| = 1 +
``ramp_width`` and the yaw moment becomes (1 - w) M_track + w M_stab, M_stab = ``gain_nm`` s: a moment of the sign
of beta (it turns the heading towards the velocity) that also damps beta_dot, i.e. a PD on beta with the region's
own time constant. Once left, the region is "left" until |s| has been back below ``release_index`` for ``hold_s``
(the ESC latch; a slide does not end in one cycle), and the weight falls at ``release_rate_per_s``.

beta_dot is the kinematic sideslip rate, beta_dot = a_y / v - r (measured lateral acceleration and yaw rate; no tyre
model and no friction), low-passed with ``rate_filter_tau_s``; beta is the sideslip observer's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class EnvelopeConfig:
    """Tuning of :class:`StabilityEnvelope` (SI units; see the module docstring for the sources).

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
    """One :meth:`step` per control cycle; see the module docstring."""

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
