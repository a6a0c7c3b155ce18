"""One rear motor and inverter at the wheel: torque and power limits, rate limit, first-order lag (N m, rad/s, s).
Design notes: docs/design/sim.md."""

from __future__ import annotations

import math

from numba import njit

from tvhil.config.vehicle import MotorLimits

#: wheel speed below which the power limit is not applied (the torque limit binds first), rad/s
OMEGA_MIN_RPS = 1.0


def torque_limits_nm(limits: MotorLimits, omega_rps: float) -> tuple[float, float]:
    """(lowest, highest) wheel torque the motor can deliver at wheel speed ``omega_rps``, N m."""
    lo = -limits.peak_regen_torque_nm
    hi = limits.peak_traction_torque_nm
    w = abs(omega_rps)
    if w > OMEGA_MIN_RPS:
        p = limits.power_limit_w / w
        if p < hi:
            hi = p
        if -p > lo:
            lo = -p
    return lo, hi


@njit(cache=True)
def motor_update(
    applied_nm: float, command_nm: float, omega_rps: float, lo_nm: float, hi_nm: float, power_w: float,
    lag_alpha: float, max_step_nm: float,
) -> float:
    """Applied torque after one step, N m, from the previous applied torque and the command.

    ``lo_nm``/``hi_nm``: torque limits (-regen, traction); ``power_w``: |T omega| limit above OMEGA_MIN_RPS;
    ``lag_alpha`` = 1 - exp(-dt/tau); ``max_step_nm``: rate limit times dt. A NaN command holds the torque (the
    inverter ignores it); the present limit is enforced at once (e.g. the power limit falling as speed rises).
    """
    if command_nm != command_nm:
        command_nm = applied_nm
    lo = lo_nm
    hi = hi_nm
    w = abs(omega_rps)
    if w > OMEGA_MIN_RPS:
        pw = power_w / w
        if pw < hi:
            hi = pw
        if -pw > lo:
            lo = -pw
    target = hi if command_nm > hi else lo if command_nm < lo else command_nm
    change = (target - applied_nm) * lag_alpha
    if change > max_step_nm:
        change = max_step_nm
    elif change < -max_step_nm:
        change = -max_step_nm
    out = applied_nm + change
    return hi if out > hi else lo if out < lo else out


class MotorModel:
    """Discrete motor response at a fixed step ``dt_s``."""

    def __init__(self, limits: MotorLimits, dt_s: float) -> None:
        self.limits = limits
        self.dt_s = dt_s
        tau = limits.response_time_constant_s
        #: 1 - exp(-dt/tau): the exact first-order lag over one step
        self.lag_alpha = 1.0 - math.exp(-dt_s / tau) if tau > 0 else 1.0
        #: largest change per step, N m
        self.max_step_nm = limits.torque_rate_limit_nmps * dt_s

    def update(self, applied_nm: float, command_nm: float, omega_rps: float) -> float:
        """Applied torque after one step, given the previous applied torque and the command. N m."""
        lim = self.limits
        return float(motor_update(applied_nm, command_nm, omega_rps, -lim.peak_regen_torque_nm,
                                  lim.peak_traction_torque_nm, lim.power_limit_w, self.lag_alpha, self.max_step_nm))
