"""Yaw-rate reference, the steady-state feedforward, the driver-input shaping filter and the activation hysteresis.
Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvhil.control.estimator import model_coefficients
from tvhil.config.vehicle import VehicleParams


class FirstOrderLowPass:
    """y' = (u - y) / tau, discretised exactly for a input held over the period: y += (1 - exp(-dt/tau)) (u - y)."""

    def __init__(self, tau_s: float, dt_s: float) -> None:
        self.alpha = 1.0 if tau_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_s)
        self.y = 0.0
        self.initialised = False

    def reset(self, value: float | None = None) -> None:
        """Forget the state; the next sample initialises it (or set it to ``value``)."""
        if value is None:
            self.initialised = False
            self.y = 0.0
        else:
            self.y = value
            self.initialised = True

    def step(self, u: float) -> float:
        """Filter one sample."""
        if not self.initialised:
            self.y = u
            self.initialised = True
        else:
            self.y += self.alpha * (u - self.y)
        return self.y


@dataclass(frozen=True)
class YawReference:
    """r_ref(vx, delta_f) and the matching steady state; SI units.

    Attributes:
        k_ref_rad_per_mps2: the target understeer gradient K_ref, rad/(m/s^2).
        friction_fraction: k in |r_ref| <= k mu g / vx.
    """

    params: VehicleParams
    k_ref_rad_per_mps2: float
    friction_fraction: float

    def gain(self, vx_mps: float) -> float:
        """Reference steady-state yaw gain r/delta = vx / (L + K_ref vx^2), 1/s."""
        return vx_mps / (self.params.wheelbase_m + self.k_ref_rad_per_mps2 * vx_mps * vx_mps)

    def r_max(self, vx_mps: float, mu: float) -> float:
        """Friction bound on the reference, k mu g / vx, rad/s (inf at vx = 0)."""
        if vx_mps <= 0.0:
            return math.inf
        return self.friction_fraction * mu * self.params.gravity_mps2 / vx_mps

    def reference(self, vx_mps: float, delta_f_rad: float, mu: float, r_cap_rps: float = math.inf) -> tuple[float, float, bool]:
        """(r_ref rad/s, the delta the feedforward uses rad, saturated?); ``r_cap_rps`` a further bound on |r_ref|
        (what the car is measured to achieve, see :func:`measured_yaw_cap`)."""
        g = self.gain(vx_mps)
        r = g * delta_f_rad
        rmax = min(self.r_max(vx_mps, mu), r_cap_rps)
        if abs(r) <= rmax:
            return r, delta_f_rad, False
        d_sat = rmax / g if g > 0.0 else 0.0
        return math.copysign(rmax, r), math.copysign(d_sat, delta_f_rad), True

    def steady_state(self, vx_mps: float, r_ref_rps: float, delta_rad: float) -> tuple[float, float]:
        """(vy_ss m/s, M_z,ff N m): the linear model's equilibrium with yaw rate ``r_ref_rps`` at ``delta_rad``."""
        a11, a12, a21, a22, _b2, e1, e2 = model_coefficients(self.params, vx_mps)
        vy = -(a12 * r_ref_rps + e1 * delta_rad) / a11
        mz = -self.params.yaw_inertia_kgm2 * (a21 * vy + a22 * r_ref_rps + e2 * delta_rad)
        return vy, mz


def measured_yaw_cap(vx_mps: float, ay_mps2: float, headroom_mps2: float) -> float:
    """The yaw rate the measured lateral acceleration supports with ``headroom_mps2`` above it, rad/s:
    max(0, (|a_y| + headroom) / vx); inf at vx <= 0 or an infinite headroom (no cap).

    In a steady turn r = a_y / vx; a yaw rate above it is a growing sideslip (beta_dot = a_y / vx - r < 0 in the
    turn's sense). While the tyres are saturated the road gives no more a_y than is measured, so a reference above
    this asks the car to slide; a positive headroom (the margin) leaves room for the transient and the a_y signal's
    noise, a negative one (:func:`sideslip_headroom`) brings a sideslip back."""
    if vx_mps <= 0.0 or math.isinf(headroom_mps2):
        return math.inf
    return max(0.0, (abs(ay_mps2) + headroom_mps2) / vx_mps)


def sideslip_headroom(vx_mps: float, excess_rad: float, gain_per_s: float) -> float:
    """The headroom (m/s^2, <= 0) under which an excess sideslip (rad, > 0) comes back: -gain x excess x vx.

    With beta_dot = a_y / vx - r, a car that tracks :func:`measured_yaw_cap` with it, |a_y| / vx - gain x excess,
    reduces its excess with the rate gain x excess (time constant 1 / gain). Used while the sideslip limiter acts on
    a car sliding out of the turn: the yaw-rate reference yields to the limiter instead of its feedback cancelling
    the limiter's moment."""
    return -gain_per_s * excess_rad * vx_mps


def cap_margin_share(outward_rad: float, limit_rad: float) -> float:
    """The share of the saturated cap's margin to keep at a sideslip ``outward_rad`` out of the turn from the steady
    state beta_ss (rad, signed: < 0 into the turn), against the sideslip limiter's allowance ``limit_rad`` (> 0):
    1 at beta_ss and into the turn, falling linearly to 0 at the limiter's bound and beyond.

    So the headroom is continuous where the limiter takes over: beyond the bound :func:`sideslip_headroom` yields
    from zero. With the full margin up to the bound the reference stepped by margin / vx there (1.3 deg/s at
    80 km/h), and on ice the car cycled through the bound: yaw rate +-1.5 deg/s, the yaw moment +-1.5 kN m, at
    2.2 Hz for as long as the turn lasted."""
    if limit_rad <= 0.0:
        return 1.0
    return min(1.0, max(0.0, 1.0 - outward_rad / limit_rad))


def released_headroom(prev_mps2: float, target_mps2: float, release_mps3: float, dt_s: float) -> float:
    """The headroom in force this cycle, m/s^2: ``target_mps2`` when it is no larger than the last cycle's
    ``prev_mps2`` (a cap tightens at once), else the last one raised by at most ``release_mps3`` x ``dt_s`` (an
    infinite target, no cap, is approached the same way; the caller drops the cap once it no longer binds).

    The cap itself follows the measured a_y at once; only the headroom above it is let go gradually. Switched off
    at once (the saturation's evidence expired, the sideslip back inside the limiter's bound), the reference stepped
    up by the margin and more; the car drove back to the limit, the evidence came back, and the reference stepped
    down: a cycle of ~1 Hz at 140 km/h on mu 0.5, the yaw rate swinging 7 to 9 deg/s."""
    if target_mps2 <= prev_mps2:
        return target_mps2
    return min(target_mps2, prev_mps2 + release_mps3 * dt_s)


class ActivationHysteresis:
    """Active once vx >= on_speed, inactive again once vx < off_speed (off < on)."""

    def __init__(self, on_speed_mps: float, off_speed_mps: float) -> None:
        self.on_speed_mps = on_speed_mps
        self.off_speed_mps = off_speed_mps
        self.active = False

    def reset(self) -> None:
        """Back to inactive."""
        self.active = False

    def update(self, vx_mps: float) -> bool:
        """The new state for speed ``vx_mps`` (NaN -> inactive)."""
        if self.active:
            self.active = vx_mps >= self.off_speed_mps
        else:
            self.active = vx_mps >= self.on_speed_mps
        return self.active
