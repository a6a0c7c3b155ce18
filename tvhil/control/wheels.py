"""The rear wheels as the controller measures them: slip ratio, wheel acceleration, the torque the motor applies
(its first-order lag on the command) and the torque the road takes (SI units, N m at the wheel).

Per rear wheel i (0 = left, 1 = right), from the ESC reference speed vx (the undriven front wheels' mean) and the
yaw rate r:

    v_i      = vx -+ r t_r / 2                        the wheel's free-rolling speed (its hub's speed), m/s
    kappa_i  = (w_i - v_i) / max(|v_i|, v_floor)       slip ratio (w_i the wheel's circumferential speed)
    T_app,i  = the command through the motor's torque / power limit and its first-order lag (response_time_constant_s)
    T_road,i = T_app,i - J dw_i/dt / r_e               the torque the tyre transmits (J the driven inertia at the wheel)

Shared by the friction estimator (slip against the driven torque) and traction control (slip bound).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvhil.control.filters import Derivative
from tvhil.control.loads import power_bound
from tvhil.params import VehicleParams


@dataclass(frozen=True)
class RearWheelState:
    """One cycle of :class:`RearWheelObserver` (left, right)."""

    v_ref_mps: tuple[float, float]
    slip_speed_mps: tuple[float, float]
    kappa: tuple[float, float]
    wdot_mps2: tuple[float, float]
    t_applied_nm: tuple[float, float]
    t_road_nm: tuple[float, float]


class RearWheelObserver:
    """See the module docstring. ``rate_filter_tau_s``: low-pass of dw/dt, s; ``slip_speed_floor_mps``: the slip
    ratio's denominator floor, m/s."""

    def __init__(self, params: VehicleParams, rate_filter_tau_s: float, slip_speed_floor_mps: float) -> None:
        self.params = params
        self.slip_speed_floor_mps = slip_speed_floor_mps
        self._wdot = (Derivative(rate_filter_tau_s), Derivative(rate_filter_tau_s))
        self.reset()

    def reset(self) -> None:
        """Forget the filters and the motor model (torque 0)."""
        for d in self._wdot:
            d.reset()
        self._t_app = (0.0, 0.0)

    def step(self, vx_mps: float, r_rps: float, wheel_speeds_mps: tuple[float, float, float, float],
             t_cmd_nm: tuple[float, float], dt_s: float) -> RearWheelState:
        """One cycle: the commands applied over the period just measured (N m), the four wheel speeds (m/s)."""
        p = self.params
        mot = p.motor
        tau_m = mot.response_time_constant_s
        k_m = 1.0 - math.exp(-dt_s / tau_m) if tau_m > 0.0 else 1.0
        re = p.rolling_radius_m
        j = p.wheels.driven_inertia_kgm2
        half_t = 0.5 * p.track_rear_m
        v_ref, slip, kap, wdot, t_app, t_road = [], [], [], [], [], []
        for i in range(2):
            w = wheel_speeds_mps[2 + i]
            # the motor's own limits (torque, power P / |omega| with omega floored at 1 rad/s), then its lag
            pw = power_bound(p, w, 1.0)
            cmd = min(max(t_cmd_nm[i], max(-mot.peak_regen_torque_nm, -pw)), min(mot.peak_traction_torque_nm, pw))
            ta = self._t_app[i] + k_m * (cmd - self._t_app[i])
            v_i = vx_mps - r_rps * half_t if i == 0 else vx_mps + r_rps * half_t
            wd = self._wdot[i].step(w, dt_s)
            s = w - v_i
            v_ref.append(v_i)
            slip.append(s)
            kap.append(s / max(abs(v_i), self.slip_speed_floor_mps))
            wdot.append(wd)
            t_app.append(ta)
            t_road.append(ta - j * wd / re)
        self._t_app = (t_app[0], t_app[1])
        return RearWheelState((v_ref[0], v_ref[1]), (slip[0], slip[1]), (kap[0], kap[1]), (wdot[0], wdot[1]),
                              (t_app[0], t_app[1]), (t_road[0], t_road[1]))
