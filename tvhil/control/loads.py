"""Wheel normal loads, lateral tyre forces and the per-wheel torque bounds of the allocator (SI units, floats).
Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tvhil.control.jit import jit
from tvhil.control.records import vehicle_record
from tvhil.config.vehicle import VehicleParams


@jit
def normal_loads_rec(vehicle: np.ndarray, vx_mps: float, ax_mps2: float,
                     ay_mps2: float) -> tuple[float, float, float, float]:
    """(F_zFL, F_zFR, F_zRL, F_zRR), N (see the design notes); ``vehicle`` the car's record
    (:func:`~tvhil.control.records.vehicle_record`). The compiled estimators call this one."""
    P = vehicle[0]
    m, g, h, L = P["mass_kg"], P["gravity_mps2"], P["cg_height_m"], P["wheelbase_m"]
    f_aero = 0.5 * P["air_density_kgpm3"] * P["drag_coefficient"] * P["frontal_area_m2"] * vx_mps * vx_mps
    fzf = (P["lr_m"] * m * g - h * m * ax_mps2 - P["aero_height_m"] * f_aero) / L
    fzf = min(max(fzf, 0.0), m * g)
    fzr = m * g - fzf
    mx = h * m * ay_mps2
    dzf = mx * P["lr_m"] / L / P["track_front_m"]
    dzr = mx * P["lf_m"] / L / P["track_rear_m"]
    hf, hr = 0.5 * fzf, 0.5 * fzr
    dzf = min(max(dzf, -hf), hf)
    dzr = min(max(dzr, -hr), hr)
    return hf - dzf, hf + dzf, hr - dzr, hr + dzr


def normal_loads(p: VehicleParams, vx_mps: float, ax_mps2: float, ay_mps2: float) -> tuple[float, float, float, float]:
    """(F_zFL, F_zFR, F_zRL, F_zRR), N (see the design notes)."""
    return normal_loads_rec(vehicle_record(p), vx_mps, ax_mps2, ay_mps2)


@jit
def slip_angles_rec(vehicle: np.ndarray, vx_mps: float, vy_mps: float, r_rps: float,
                    delta_rad: float) -> tuple[float, float, float, float]:
    """:func:`slip_angles` on the car's record, rad (FL, FR, RL, RR)."""
    P = vehicle[0]
    lf, lr = P["lf_m"], P["lr_m"]
    tf2, tr2 = 0.5 * P["track_front_m"], 0.5 * P["track_rear_m"]
    c, s = math.cos(delta_rad), math.sin(delta_rad)
    vyf = vy_mps + r_rps * lf
    vyr = vy_mps - r_rps * lr
    alphas = [0.0, 0.0, 0.0, 0.0]
    for i in range(4):
        half_track = tf2 if i < 2 else tr2
        vxi = vx_mps - r_rps * half_track if i % 2 == 0 else vx_mps + r_rps * half_track
        vyi = vyf if i < 2 else vyr
        if i < 2:  # the front wheels steer delta
            vxw, vyw = vxi * c + vyi * s, -vxi * s + vyi * c
        else:
            vxw, vyw = vxi, vyi
        alphas[i] = math.atan2(vyw, vxw) if vxw > 0.0 else 0.0
    return alphas[0], alphas[1], alphas[2], alphas[3]


def slip_angles(
    p: VehicleParams, vx_mps: float, vy_mps: float, r_rps: float, delta_rad: float
) -> tuple[float, float, float, float]:
    """alpha_i = atan2(v_y', v_x') per wheel (FL, FR, RL, RR), rad (NOTES.md items 1-3; front wheels steer delta)."""
    return slip_angles_rec(vehicle_record(p), vx_mps, vy_mps, r_rps, delta_rad)


@jit
def lateral_forces_rec(vehicle: np.ndarray, alphas: tuple[float, float, float, float],
                       fz: tuple[float, float, float, float], mu: float) -> tuple[float, float, float, float]:
    """:func:`lateral_forces` on the car's record, N (FL, FR, RL, RR)."""
    P = vehicle[0]
    cf2, cr2 = 0.5 * P["c_alpha_front_npr"], 0.5 * P["c_alpha_rear_npr"]
    forces = [0.0, 0.0, 0.0, 0.0]
    for i in range(4):
        f = -(cf2 if i < 2 else cr2) * alphas[i]
        lim = mu * fz[i]
        forces[i] = min(max(f, -lim), lim)
    return forces[0], forces[1], forces[2], forces[3]


def lateral_forces(
    p: VehicleParams, alphas: tuple[float, float, float, float], fz: tuple[float, float, float, float], mu: float
) -> tuple[float, float, float, float]:
    """F_y,i = -(C_axle/2) alpha_i saturated at +-mu F_z,i, N (wheel frame)."""
    return lateral_forces_rec(vehicle_record(p), alphas, fz, float(mu))


@dataclass(frozen=True)
class WheelBounds:
    """Per rear wheel (RL, RR) torque limits, N m at the wheel.

    Attributes:
        motor_lo / motor_hi: the motor's regen (negative) and traction limits.
        power: P / omega (a symmetric magnitude).
        friction: r_e sqrt((mu F_z)^2 - F_y^2) (a symmetric magnitude).
        rate_lo / rate_hi: T_last -+ rate dt.
        t_min / t_max: the final box (intersection; see :func:`torque_bounds` for the empty case).
        rate_reconciled: per wheel, True where the static box and the rate box did not intersect.
        traction_lo / traction_hi: traction control's slip bounds (:mod:`tvhil.control.traction`; +-inf when
            released), part of the static box.
    """

    motor_lo: tuple[float, float]
    motor_hi: tuple[float, float]
    power: tuple[float, float]
    friction: tuple[float, float]
    rate_lo: tuple[float, float]
    rate_hi: tuple[float, float]
    t_min: tuple[float, float]
    t_max: tuple[float, float]
    rate_reconciled: tuple[bool, bool]
    traction_lo: tuple[float, float] = (-math.inf, -math.inf)
    traction_hi: tuple[float, float] = (math.inf, math.inf)

    def static_lo(self, i: int) -> float:
        """Wheel ``i``'s static lower bound (motor, power, friction, traction), N m: the box without the rate."""
        return max(self.motor_lo[i], -self.power[i], -self.friction[i], self.traction_lo[i])

    def static_hi(self, i: int) -> float:
        """Wheel ``i``'s static upper bound (motor, power, friction, traction), N m."""
        return min(self.motor_hi[i], self.power[i], self.friction[i], self.traction_hi[i])


@jit
def power_bound_rec(vehicle: np.ndarray, wheel_speed_mps: float, omega_min_radps: float) -> float:
    """P / max(|omega|, omega_min), N m; a non-finite wheel speed counts as 0 (the motor limit then rules);
    ``vehicle`` the car's record. The compiled estimators call this one."""
    P = vehicle[0]
    w = abs(wheel_speed_mps) / P["rolling_radius_m"] if math.isfinite(wheel_speed_mps) else 0.0
    bound: float = P["motor_power_limit_w"] / max(w, omega_min_radps)
    return bound


def power_bound(p: VehicleParams, wheel_speed_mps: float, omega_min_radps: float) -> float:
    """P / max(|omega|, omega_min), N m; a non-finite wheel speed counts as 0 (the motor limit then rules)."""
    return power_bound_rec(vehicle_record(p), wheel_speed_mps, omega_min_radps)


@jit
def friction_bound_rec(vehicle: np.ndarray, fz_n: float, fy_n: float, mu: float, lateral_budget: float) -> float:
    """:func:`friction_bound` on the car's record, N m."""
    cap = mu * fz_n
    lim = lateral_budget * cap
    fy = lim if fy_n > lim else -lim if fy_n < -lim else fy_n
    bound: float = vehicle[0]["rolling_radius_m"] * math.sqrt(max(cap * cap - fy * fy, 0.0))
    return bound


def friction_bound(p: VehicleParams, fz_n: float, fy_n: float, mu: float, lateral_budget: float = 1.0) -> float:
    """r_e sqrt(max((mu F_z)^2 - F_y^2, 0)) with |F_y| counted at most ``lateral_budget`` mu F_z, N m.

    With ``lateral_budget`` = k < 1 a wheel always keeps r_e mu F_z sqrt(1 - k^2) of longitudinal capacity: once the
    estimated lateral force exceeds k mu F_z the car already slides beyond what the reference asks for (the
    reference caps a_y at k mu g), and rotating the saturated force vector to use that capacity costs at most
    (1 - k) mu F_z of lateral force while the torque difference it allows is what brings the car back.
    """
    return friction_bound_rec(vehicle_record(p), fz_n, fy_n, mu, lateral_budget)


@jit
def _torque_box(
    vehicle: np.ndarray, w_rl_mps: float, w_rr_mps: float, fz_rl_n: float, fz_rr_n: float, fy_rl_n: float,
    fy_rr_n: float, mu: float, t_last_rl_nm: float, t_last_rr_nm: float, dt_s: float, omega_min_radps: float,
    lateral_budget: float, traction_lo_rl_nm: float, traction_lo_rr_nm: float, traction_hi_rl_nm: float,
    traction_hi_rr_nm: float,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float, bool, bool]:
    """:func:`torque_bounds`' numbers per rear wheel (RL, RR): power, friction, rate low / high, box low / high
    (N m) and whether the rate limit won (each quantity's two wheels in turn)."""
    P = vehicle[0]
    step = P["motor_torque_rate_limit_nmps"] * dt_s
    regen, traction = P["motor_peak_regen_torque_nm"], P["motor_peak_traction_torque_nm"]
    out = np.empty(12)
    rec = [False, False]
    for i in range(2):
        w = w_rl_mps if i == 0 else w_rr_mps
        pb = power_bound_rec(vehicle, w, omega_min_radps)
        fb = friction_bound_rec(vehicle, fz_rl_n if i == 0 else fz_rr_n, fy_rl_n if i == 0 else fy_rr_n, mu,
                                lateral_budget)
        lo_s = max(-regen, -pb, -fb, traction_lo_rl_nm if i == 0 else traction_lo_rr_nm)
        hi_s = min(traction, pb, fb, traction_hi_rl_nm if i == 0 else traction_hi_rr_nm)
        t_last = t_last_rl_nm if i == 0 else t_last_rr_nm
        lo_r, hi_r = t_last - step, t_last + step
        lo, hi = max(lo_s, lo_r), min(hi_s, hi_r)
        if lo > hi:  # the static box moved out of the rate box's reach: the rate limit wins
            rec[i] = True
            lo = hi = hi_r if hi_r < lo_s else lo_r
        out[i], out[2 + i], out[4 + i], out[6 + i], out[8 + i], out[10 + i] = pb, fb, lo_r, hi_r, lo, hi
    return (float(out[0]), float(out[1]), float(out[2]), float(out[3]), float(out[4]), float(out[5]),
            float(out[6]), float(out[7]), float(out[8]), float(out[9]), float(out[10]), float(out[11]),
            rec[0], rec[1])


def torque_bounds(
    p: VehicleParams,
    rear_wheel_speeds_mps: tuple[float, float],
    fz_rear_n: tuple[float, float],
    fy_rear_n: tuple[float, float],
    mu: float,
    t_last_nm: tuple[float, float],
    dt_s: float,
    omega_min_radps: float,
    lateral_budget: float = 1.0,
    traction_lo_nm: tuple[float, float] = (-math.inf, -math.inf),
    traction_hi_nm: tuple[float, float] = (math.inf, math.inf),
) -> WheelBounds:
    """The allocator's box per rear wheel: [max(lower bounds), min(upper bounds)].

    The static box (motor, power, friction, traction control's slip bounds ``traction_lo_nm`` / ``traction_hi_nm``,
    which contain 0 by construction) always contains 0. If the rate box around the last command does not
    reach it (the friction bound fell faster than the motor can follow), the rate limit wins: the box collapses to
    the reachable point nearest the static box (T_last -+ rate dt), flagged in ``rate_reconciled``. The motor cannot
    move faster anyway, and a command it cannot follow would make the achieved-moment bookkeeping wrong.
    """
    (pw_l, pw_r, fr_l, fr_r, rlo_l, rlo_r, rhi_l, rhi_r, lo_l, lo_r, hi_l, hi_r, rec_l, rec_r) = _torque_box(
        vehicle_record(p), rear_wheel_speeds_mps[0], rear_wheel_speeds_mps[1], fz_rear_n[0], fz_rear_n[1],
        fy_rear_n[0], fy_rear_n[1], mu, t_last_nm[0], t_last_nm[1], dt_s, omega_min_radps, lateral_budget,
        traction_lo_nm[0], traction_lo_nm[1], traction_hi_nm[0], traction_hi_nm[1])
    mot = p.motor
    return WheelBounds(
        motor_lo=(-mot.peak_regen_torque_nm, -mot.peak_regen_torque_nm),
        motor_hi=(mot.peak_traction_torque_nm, mot.peak_traction_torque_nm),
        power=(pw_l, pw_r),
        friction=(fr_l, fr_r),
        rate_lo=(rlo_l, rlo_r),
        rate_hi=(rhi_l, rhi_r),
        t_min=(lo_l, lo_r),
        t_max=(hi_l, hi_r),
        rate_reconciled=(rec_l, rec_r),
        traction_lo=traction_lo_nm,
        traction_hi=traction_hi_nm,
    )
