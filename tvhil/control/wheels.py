"""The rear wheels as the controller measures them: slip ratio, wheel acceleration, applied and road torque
(SI units, N m at the wheel). Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tvhil.control.filters import FILTER_INIT, FILTER_SIZE, derivative_step, filter_reset, lowpass_step
from tvhil.control.jit import jit
from tvhil.control.loads import power_bound_rec
from tvhil.control.records import state_record, vehicle_record
from tvhil.config.vehicle import VehicleParams

#: the rear wheels' state (index 0 = left, 1 = right): the motor model and the filters, and the last cycle's
#: outputs (those of :class:`RearWheelState`), SI units
REAR_WHEEL_DTYPE = np.dtype([
    ("wdot_filter", np.float64, (2, FILTER_SIZE)),   # the wheel speeds' low-passed differentiators
    ("t_applied_nm", np.float64, (2,)),              # the motor model's torque (its lag's state), N m
    ("v_ref_mps", np.float64, (2,)),                 # free-rolling (hub) speed, m/s
    ("slip_speed_mps", np.float64, (2,)),            # w - v_ref, m/s
    ("kappa", np.float64, (2,)),                     # slip ratio, -
    ("wdot_mps2", np.float64, (2,)),                 # filtered wheel acceleration, m/s^2
    ("t_road_nm", np.float64, (2,)),                 # torque the road takes, N m
    ("t_applied_filter", np.float64, (2, FILTER_SIZE)),  # the applied torque through the wheel speeds' low-pass
    ("t_road_lp_nm", np.float64, (2,)),              # ... and the road's torque with both sides filtered alike, N m
])


@dataclass(frozen=True)
class RearWheelState:
    """One cycle of :class:`RearWheelObserver` (left, right)."""

    v_ref_mps: tuple[float, float]
    slip_speed_mps: tuple[float, float]
    kappa: tuple[float, float]
    wdot_mps2: tuple[float, float]
    t_applied_nm: tuple[float, float]
    t_road_nm: tuple[float, float]
    t_road_lp_nm: tuple[float, float]


def reset_rear_wheels(wheels: np.void) -> None:
    """Forget the filters and the motor model (torque 0) of a :data:`REAR_WHEEL_DTYPE` record (in place)."""
    for i in range(2):
        filter_reset(wheels["wdot_filter"][i])
        filter_reset(wheels["t_applied_filter"][i])
    for name in ("t_applied_nm", "v_ref_mps", "slip_speed_mps", "kappa", "wdot_mps2", "t_road_nm", "t_road_lp_nm"):
        wheels[name][:] = 0.0


@jit
def rear_wheels_step(vehicle: np.ndarray, wheels: np.void, rate_filter_tau_s: float, slip_speed_floor_mps: float,
                     vx_mps: float, r_rps: float, w_rl_mps: float, w_rr_mps: float, t_cmd_rl_nm: float,
                     t_cmd_rr_nm: float, dt_s: float) -> None:
    """One cycle on the record ``wheels`` (:data:`REAR_WHEEL_DTYPE`, in place: the outputs land in its fields).

    ``vehicle``: the car's record (:func:`~tvhil.control.records.vehicle_record`); ``rate_filter_tau_s``: low-pass
    of dw/dt, s; ``slip_speed_floor_mps``: the slip ratio's denominator floor, m/s; vx, r: the reference speed (m/s)
    and yaw rate (rad/s); the rear wheels' circumferential speeds, m/s; the commands applied over the period just
    measured, N m; ``dt_s`` the period, s.
    """
    P = vehicle[0]
    tau_m = P["motor_response_time_constant_s"]
    k_m = 1.0 - math.exp(-dt_s / tau_m) if tau_m > 0.0 else 1.0
    re = P["rolling_radius_m"]
    j = P["wheels_driven_inertia_kgm2"]
    half_t = 0.5 * P["track_rear_m"]
    for i in range(2):
        w = w_rl_mps if i == 0 else w_rr_mps
        t_cmd = t_cmd_rl_nm if i == 0 else t_cmd_rr_nm
        # the motor's own limits (torque, power P / |omega| with omega floored at 1 rad/s), then its lag
        pw = power_bound_rec(vehicle, w, 1.0)
        cmd = min(max(t_cmd, max(-P["motor_peak_regen_torque_nm"], -pw)), min(P["motor_peak_traction_torque_nm"], pw))
        t_app = wheels["t_applied_nm"][i] + k_m * (cmd - wheels["t_applied_nm"][i])
        v_i = vx_mps - r_rps * half_t if i == 0 else vx_mps + r_rps * half_t
        wdot = derivative_step(wheels["wdot_filter"][i], w, rate_filter_tau_s, dt_s)
        slip = w - v_i
        wheels["v_ref_mps"][i] = v_i
        wheels["slip_speed_mps"][i] = slip
        wheels["kappa"][i] = slip / max(abs(v_i), slip_speed_floor_mps)
        wheels["wdot_mps2"][i] = wdot
        t_inertia = j * wdot / re                # the torque that accelerates the wheel, N m
        # the same balance with the torque through the low-pass the speeds' difference went through (the torque's
        # mean over the period drove that difference): the road's torque low-passed, without the spikes a lag on one
        # side only makes while the torque changes fast (a spin-up, traction control's release)
        t_filter = wheels["t_applied_filter"][i]
        t_mean = 0.5 * (wheels["t_applied_nm"][i] + t_app) if t_filter[FILTER_INIT] != 0.0 else t_app
        wheels["t_road_lp_nm"][i] = lowpass_step(t_filter, t_mean, rate_filter_tau_s, dt_s) - t_inertia
        wheels["t_applied_nm"][i] = t_app
        wheels["t_road_nm"][i] = t_app - t_inertia


@jit
def _observer_step(vehicle: np.ndarray, state: np.ndarray, rate_filter_tau_s: float, slip_speed_floor_mps: float,
                   vx_mps: float, r_rps: float, w_rl_mps: float, w_rr_mps: float, t_cmd_rl_nm: float,
                   t_cmd_rr_nm: float, dt_s: float) -> tuple[float, float, float, float, float, float, float,
                                                             float, float, float, float, float, float, float]:
    """:func:`rear_wheels_step` on ``state[0]``; returns its outputs, (left, right) of each of :class:`RearWheelState`'s
    fields in turn (Python floats also when interpreted)."""
    W = state[0]
    rear_wheels_step(vehicle, W, rate_filter_tau_s, slip_speed_floor_mps, vx_mps, r_rps, w_rl_mps, w_rr_mps,
                     t_cmd_rl_nm, t_cmd_rr_nm, dt_s)
    return (float(W["v_ref_mps"][0]), float(W["v_ref_mps"][1]), float(W["slip_speed_mps"][0]),
            float(W["slip_speed_mps"][1]), float(W["kappa"][0]), float(W["kappa"][1]), float(W["wdot_mps2"][0]),
            float(W["wdot_mps2"][1]), float(W["t_applied_nm"][0]), float(W["t_applied_nm"][1]),
            float(W["t_road_nm"][0]), float(W["t_road_nm"][1]), float(W["t_road_lp_nm"][0]),
            float(W["t_road_lp_nm"][1]))


class RearWheelObserver:
    """See the design notes. ``rate_filter_tau_s``: low-pass of dw/dt, s; ``slip_speed_floor_mps``: the slip
    ratio's denominator floor, m/s."""

    def __init__(self, params: VehicleParams, rate_filter_tau_s: float, slip_speed_floor_mps: float) -> None:
        self.params = params
        self.rate_filter_tau_s = rate_filter_tau_s
        self.slip_speed_floor_mps = slip_speed_floor_mps
        self._vehicle = vehicle_record(params)
        self._state = state_record(REAR_WHEEL_DTYPE)
        # compile (or load the cached machine code) now, on a scratch record, not in the first control cycle
        _observer_step(self._vehicle, state_record(REAR_WHEEL_DTYPE), rate_filter_tau_s, slip_speed_floor_mps, 0.0, 0.0,
                       0.0, 0.0, 0.0, 0.0, 0.01)
        self.reset()

    def reset(self) -> None:
        """Forget the filters and the motor model (torque 0)."""
        reset_rear_wheels(self._state[0])

    def step(self, vx_mps: float, r_rps: float, wheel_speeds_mps: tuple[float, float, float, float],
             t_cmd_nm: tuple[float, float], dt_s: float) -> RearWheelState:
        """One cycle: the commands applied over the period just measured (N m), the four wheel speeds (m/s)."""
        (v_l, v_r, s_l, s_r, k_l, k_r, wd_l, wd_r, ta_l, ta_r, tr_l, tr_r, lp_l, lp_r) = _observer_step(
            self._vehicle, self._state, self.rate_filter_tau_s, self.slip_speed_floor_mps, vx_mps, r_rps,
            wheel_speeds_mps[2], wheel_speeds_mps[3], t_cmd_nm[0], t_cmd_nm[1], dt_s)
        return RearWheelState((v_l, v_r), (s_l, s_r), (k_l, k_r), (wd_l, wd_r), (ta_l, ta_r), (tr_l, tr_r),
                              (lp_l, lp_r))
