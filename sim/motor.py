"""One rear motor and inverter, at the wheel: torque and power limits, rate limit, first-order lag.

The command is limited to [-regen, traction] and to |T| <= P / |omega| (omega = wheel speed / r_e); the applied
torque then follows it with the first-order lag ``tau`` (exact discretisation over the step) whose change per step
is capped by the rate limit. Units: N m, rad/s, s.
"""

from __future__ import annotations

import math

from tvhil.params import MotorLimits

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


class MotorModel:
    """Discrete motor response at a fixed step ``dt_s``."""

    def __init__(self, limits: MotorLimits, dt_s: float) -> None:
        self.limits = limits
        self.dt_s = dt_s
        tau = limits.response_time_constant_s
        self._alpha = 1.0 - math.exp(-dt_s / tau) if tau > 0 else 1.0
        self._max_step = limits.torque_rate_limit_nmps * dt_s
        # the limits as plain floats (read twice per plant step)
        self._lo = -limits.peak_regen_torque_nm
        self._hi = limits.peak_traction_torque_nm
        self._power_w = limits.power_limit_w

    def update(self, applied_nm: float, command_nm: float, omega_rps: float) -> float:
        """Applied torque after one step, given the previous applied torque and the command. N m."""
        if command_nm != command_nm:  # NaN command: hold (the inverter ignores it)
            command_nm = applied_nm
        lo = self._lo
        hi = self._hi
        w = omega_rps if omega_rps > 0.0 else -omega_rps
        if w > OMEGA_MIN_RPS:  # the power limit (as torque_limits_nm, inlined: this runs twice per plant step)
            pw = self._power_w / w
            if pw < hi:
                hi = pw
            if -pw > lo:
                lo = -pw
        target = hi if command_nm > hi else lo if command_nm < lo else command_nm
        change = (target - applied_nm) * self._alpha
        m = self._max_step
        if change > m:
            change = m
        elif change < -m:
            change = -m
        out = applied_nm + change
        # the inverter enforces the present limit at once (e.g. the power limit falling as speed rises)
        return hi if out > hi else lo if out < lo else out
