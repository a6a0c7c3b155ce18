"""Maneuver KPIs from time series (numpy only): yaw-rate tracking, sideslip, FMVSS 126, step steer, understeer,
torque smoothness; SI in, the unit in each key out. Design notes: docs/design/lab.md."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tvhil.control.reference import FirstOrderLowPass, YawReference
from tvhil.config.vehicle import VehicleParams

Array = NDArray[np.float64]

#: FMVSS 126 S5.2: yaw rate 1.0 s / 1.75 s after completion of steer at most 35 % / 20 % of the peak
FMVSS_RATIO_1S = 0.35
FMVSS_RATIO_175S = 0.20
#: FMVSS 126 S5.3: lateral displacement at 1.07 s after the beginning of steer at least 1.83 m (GVWR <= 3,500 kg)
FMVSS_LATERAL_M = 1.83


def reference_yaw_rate(
    params: VehicleParams, t_s: Array, delta_rad: Array, vx_mps: Array, mu: float,
    k_ref_ratio: float = 0.5, friction_fraction: float = 0.85, tau_s: float = 0.05,
) -> Array:
    """r_ref along the run (the controller's reference law on the measured inputs), rad/s: sample by sample what
    :meth:`YawReference.reference` gives for the low-passed road-wheel angle at max(vx, 0.1 m/s), on whole arrays
    (the same floating-point operations in the same order, so the same numbers)."""
    ref = YawReference(params, k_ref_ratio * params.understeer_gradient, friction_fraction)
    dt = float(t_s[1] - t_s[0]) if len(t_s) > 1 else 0.01
    lp = FirstOrderLowPass(tau_s, dt)
    d = np.array([lp.step(u) for u in np.asarray(delta_rad, dtype=np.float64).tolist()], dtype=np.float64)
    vx = np.asarray(vx_mps, dtype=np.float64)
    vx = np.where(0.1 > vx, 0.1, vx)  # max(vx, 0.1), NaN kept
    r = ref.gain(vx) * d  # type: ignore[arg-type]  # gain() is plain arithmetic: elementwise on arrays
    r_max = friction_fraction * mu * params.gravity_mps2 / vx  # YawReference.r_max (vx > 0 here)
    return np.where(np.abs(r) <= r_max, r, np.copysign(r_max, r))


def _at(t: Array, y: Array, when: float) -> float:
    return float(np.interp(when, t, y))


def rms(x: Array) -> float:
    """Root mean square."""
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def fmvss126(t_s: Array, r_rps: Array, y_m: Array, steer_start_s: float, steer_end_s: float, direction: float) -> dict[str, Any]:
    """FMVSS 126 sine-with-dwell criteria.

    The peak is the largest yaw rate after the steering reversal, in the direction of the second half-wave (the
    standard's "first local peak yaw rate produced by a reversal of the steering wheel"); the ratios are the yaw
    rate 1.0 s and 1.75 s after completion of steer over that peak (signed: negative when the car swings back
    past zero). The lateral displacement is the CG's motion perpendicular to the initial heading at 1.07 s after
    the beginning of steer, in the direction of the initial steer.
    """
    win = (t_s >= steer_start_s) & (t_s <= steer_end_s + 1.0)
    rev = -direction * r_rps
    i_peak = int(np.argmax(np.where(win, rev, -np.inf)))
    peak = float(rev[i_peak])
    r1 = -direction * _at(t_s, r_rps, steer_end_s + 1.0)
    r175 = -direction * _at(t_s, r_rps, steer_end_s + 1.75)
    ratio1 = r1 / peak if peak > 0 else math.inf
    ratio175 = r175 / peak if peak > 0 else math.inf
    lat = direction * (_at(t_s, y_m, steer_start_s + 1.07) - _at(t_s, y_m, steer_start_s))
    return {
        "peak_yaw_rate_degps": math.degrees(peak),
        "ratio_1s": ratio1,
        "ratio_1_75s": ratio175,
        "lateral_displacement_m": lat,
        "pass_stability": bool(ratio1 <= FMVSS_RATIO_1S and ratio175 <= FMVSS_RATIO_175S),
        "pass_responsiveness": bool(lat >= FMVSS_LATERAL_M),
    }


def step_response(t_s: Array, r_rps: Array, steer_sw: Array, steer_start_s: float) -> dict[str, float]:
    """ISO 7401 step: yaw-rate response time (50 % steer to 90 % of the final yaw rate), overshoot (%), final r."""
    sw_final = float(steer_sw[-1])
    r_final = float(np.mean(r_rps[-100:]))
    if sw_final == 0 or r_final == 0:
        return {"response_time_s": math.nan, "overshoot_pct": math.nan, "final_yaw_rate_degps": math.degrees(r_final)}
    t50 = float(t_s[np.argmax(np.abs(steer_sw) >= 0.5 * abs(sw_final))])
    after = t_s >= steer_start_s
    reached = np.abs(r_rps) >= 0.9 * abs(r_final)
    i90 = int(np.argmax(after & reached))
    overshoot = (float(np.max(np.abs(r_rps[after]))) / abs(r_final) - 1.0) * 100.0
    return {
        "response_time_s": float(t_s[i90]) - t50,
        "overshoot_pct": max(overshoot, 0.0),
        "final_yaw_rate_degps": math.degrees(r_final),
    }


def understeer_from_ramp(params: VehicleParams, delta_rad: Array, r_rps: Array, vx_mps: Array, ay_mps2: Array,
                         ay_max_mps2: float = 4.0) -> dict[str, float]:
    """Understeer gradient from a slowly increasing steer: slope of delta - L r / vx over a_y in the linear range
    (0.5 .. ``ay_max`` m/s^2), rad/(m/s^2) and deg/g; also the largest a_y reached."""
    sel = (np.abs(ay_mps2) > 0.5) & (np.abs(ay_mps2) < ay_max_mps2) & (vx_mps > 1.0)
    if np.count_nonzero(sel) < 10:
        return {"understeer_gradient_deg_per_g": math.nan, "max_lateral_accel_mps2": float(np.max(np.abs(ay_mps2)))}
    y = delta_rad[sel] - params.wheelbase_m * r_rps[sel] / vx_mps[sel]
    k = float(np.polyfit(ay_mps2[sel], y, 1)[0])
    return {
        "understeer_gradient_rad_per_mps2": k,
        "understeer_gradient_deg_per_g": math.degrees(k) * params.gravity_mps2,
        "max_lateral_accel_mps2": float(np.max(np.abs(ay_mps2))),
    }


def torque_smoothness(t_cmd_rl: Array, t_cmd_rr: Array, dt_s: float) -> float:
    """Torque-change energy: sum over control cycles of (dT_RL^2 + dT_RR^2), (N m)^2 (commands at 1 kHz are held
    over each cycle, so only the changes count)."""
    d1 = np.diff(t_cmd_rl)
    d2 = np.diff(t_cmd_rr)
    return float(np.sum(d1 * d1 + d2 * d2))


#: |mu_est - mu| below which the friction estimate counts as converged
MU_CONVERGED = 0.1


def friction_estimate(t_s: Array, mu_est: Array, mu_true: Array, start_s: float) -> dict[str, Any]:
    """How the controller's friction estimate followed the road's (the lower side's on split mu), dimensionless.

    From ``start_s`` (the maneuver's steer start) or the last change of the true mu after it: ``convergence_s``,
    the time to the first cycle with |mu_est - mu| < MU_CONVERGED (None if never); ``mean_error``, the mean
    |mu_est - mu| after that; ``max_over``, the largest mu_est - mu after ``start_s`` (an estimate above the road's
    is the unsafe side); ``final``, the last estimate. NaN samples (the controller did not estimate) are ignored.
    """
    ok = np.isfinite(mu_est) & (t_s >= start_s)
    if not ok.any():
        return {"convergence_s": None, "mean_error": None, "max_over": None, "final": None}
    changes = np.nonzero(np.abs(np.diff(mu_true)) > 1e-9)[0]
    t0 = start_s
    for i in changes:
        if t_s[i + 1] > t0:
            t0 = float(t_s[i + 1])
    err = mu_est - mu_true
    after = ok & (t_s >= t0)
    hit = np.nonzero(after & (np.abs(err) < MU_CONVERGED))[0]
    conv = round(float(t_s[hit[0]]) - t0, 6) if len(hit) else None  # to the microsecond (the trace step is 1 ms)
    mean = float(np.mean(np.abs(err[hit[0]:][ok[hit[0]:]]))) if len(hit) else None
    return {
        "convergence_s": conv,
        "mean_error": mean,
        "max_over": float(np.max(err[ok])),
        "final": float(mu_est[ok][-1]),
    }
