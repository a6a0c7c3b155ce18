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


def measured_yaw_cap(vx_mps: float, ay_mps2: float, margin_mps2: float) -> float:
    """The yaw rate the measured lateral acceleration supports, (|a_y| + margin) / vx, rad/s (inf at vx <= 0).

    In a steady turn r = a_y / vx; a yaw rate above it is a growing sideslip (beta_dot = a_y / vx - r < 0 in the
    turn's sense). While the tyres are saturated the road gives no more a_y than is measured, so a reference above
    this asks the car to slide; the margin leaves room for the transient and the a_y signal's noise."""
    if vx_mps <= 0.0:
        return math.inf
    return (abs(ay_mps2) + margin_mps2) / vx_mps


def sideslip_yaw_cap(vx_mps: float, ay_mps2: float, excess_rad: float, gain_per_s: float) -> float:
    """The yaw rate that brings an excess sideslip back, max(0, |a_y| / vx - gain x excess), rad/s (inf at vx <= 0).

    With beta_dot = a_y / vx - r, a car that tracks this yaw rate reduces its sideslip excess (rad, > 0) with the
    rate gain x excess (time constant 1 / gain). Used while the sideslip limiter acts on a car sliding out of the
    turn: the yaw-rate reference yields to the limiter instead of its feedback cancelling the limiter's moment."""
    if vx_mps <= 0.0:
        return math.inf
    return max(0.0, abs(ay_mps2) / vx_mps - gain_per_s * excess_rad)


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
