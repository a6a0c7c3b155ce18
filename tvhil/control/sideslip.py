"""Sideslip observer that stays right at the limit: model-based vy in the linear range, kinematic integration near
and beyond it. Design notes: docs/design/control.md (method, steps 1-5, sources)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tvhil.control.exact_math import py_hypot
from tvhil.control.filters import FILTER_SIZE, FILTER_Y, derivative_step, filter_reset
from tvhil.control.jit import jit
from tvhil.control.records import config_record, state_record, state_view, vehicle_record
from tvhil.control.linear import steady_state_yaw_gain_rec
from tvhil.config.vehicle import VehicleParams


@dataclass(frozen=True)
class SideslipObserverConfig:
    """Tuning of :class:`SideslipObserver`; every default with its reason (SI units).

    Attributes:
        min_speed_mps: below this (measured speed and estimated |(vx, vy)|) the observer holds the no-slip
            kinematic vy, m/s. 3 m/s: the issue's low-speed bound; the linear model's 1/vx terms are singular below
            ~2 m/s (the Kalman filter's own hold) and the evaluation counts only vx > 3 m/s.
        tau_linear_s: drift-correction time constant in the linear range, s. 0.15 s: a little longer than the
            lateral time constant of the model (1/|A11| = m vx/(C_af + C_ar) = 0.13 s at 80 km/h), so the model's
            lag is smoothed by the kinematics while the integrator's drift (<= 0.3 m/s^2) costs <= 0.05 m/s.
        tau_nonlinear_s: drift-correction time constant at the limit, s. 10 s: five times a sine-with-dwell slide
            (2 s), so the wrong model moves vy by < 20 % of their difference; the issue asks for "long".
        max_correction_nl_mps2: cap of the correction rate |d vy_corr/dt| at the limit, m/s^2 (interpolated to no
            cap in the linear range). 0.3 m/s^2: the largest drift the correction exists for: 0.1 m/s^2 a_y offset
            + 0.3 deg/s gyro offset x 30 m/s = 0.26 m/s^2 (vehicle.toml [sensors]) or 1.7 deg of road bank.
        residual_lo_mps2 / residual_hi_mps2: the tyre-force residual |a_y - a_y,lin| at which lambda starts / is
            1, m/s^2. 0.8 / 2.0: the Magic Formula car stays under 0.8 m/s^2 through the dry-road double lane
            change and the step steer (the tyre's curvature below the knee, slip relaxation 0.6 m, the a_y
            signal's 0.098 m/s^2 quantum); at 2 m/s^2 the tyres deliver 25-70 % less than linear (a 0.3-0.8 g
            limit), i.e. they are past their peak.
        rate_lo_mps2 / rate_hi_mps2: the rate mismatch at which lambda starts / is 1, m/s^2. 1.0 / 3.0: the model's
            lateral acceleration error in a dry-road transient stays below 1 m/s^2; 3 m/s^2 is 1 deg of beta every
            0.13 s at 80 km/h, beyond any linear-range disagreement.
        rate_filter_tau_s: low-pass of the two rates before their difference, s. 0.05 s: removes the a_y
            quantum's (0.098 m/s^2) and the differenced vy_model's noise; short against a 0.7 Hz sine.
        residual_filter_tau_s: low-pass of the tyre-force residual, s. 0.03 s: three cycles, against the a_y
            quantum; the residual must rise within the first 0.1 s of a slide.
        yaw_dev_lo / yaw_dev_hi: the yaw-rate deviation |r - r_lin| / max(|r_lin|, yaw_dev_floor) at which lambda
            starts / is 1, r_lin the linear model's steady-state yaw rate vx delta / (L + K vx^2) lagged by
            ``yaw_lag_s`` (the ESC's classic under/oversteer test; it is what sees a *steady* limit, where a_y = r vx
            and the two measures above read zero). 0.35 / 0.7: torque vectoring to K_ref = 0.5 K raises r above the
            passive r_lin by 15-21 % at 80-100 km/h, and the first-order lag misses the yaw transient by < 15 %.
        yaw_dev_floor_rps: denominator floor, rad/s. 0.05 rad/s: ten times the gyro offset, so driving straight
            reads < 0.1.
        yaw_lag_s: lag of r_lin, s. 0.15 s: the car's yaw response time at 80-100 km/h.
        util_lo / util_hi: friction utilisation |a|/(mu_est g) at which lambda starts / is 1 (only with a
            ``mu_est``). 0.55 / 0.8: the Magic Formula tyre leaves its linear range at 60-70 % of its peak force,
            and the friction estimate, once it has found the road, reads the utilisation at the limit as 0.8-0.9
            of itself (its estimate is the peak; the car holds 85 % of it in a steady turn); at 0.7 / 0.9 a car
            held at that limit kept lambda near 0.5 and the model pulled a slow slide (1.2 deg/s, 40 km/h ramp
            steer on mu 0.3) out of the estimate: 5 deg estimated against 13 deg true.
        release_hold_s: lambda does not decay for this long after its last rise, s. 0.3 s: two lateral time
            constants of the car, so one quiet cycle in a slide (a zero crossing of the residual during a
            reversal) does not let the wrong model in.
        release_tau_s: then lambda decays with this time constant, s. 0.5 s: the car back in its linear range
            returns to the model within ~1.5 s (the straight-and-steady bleed is faster when it applies).
        straight_max_steer_rad: |delta| (road wheel) below this counts as straight, rad. 0.01 rad = 8 deg at the
            steering wheel (ratio 14), above the 1 deg steering-sensor offset.
        straight_max_yaw_rate_rps: |r| below this counts as straight, rad/s. 0.03 rad/s = 1.7 deg/s (ten times the
            gyro offset, a 0.7 km radius at 80 km/h).
        straight_max_ay_mps2: |a_y| below this counts as straight, m/s^2. 0.5 m/s^2 = 0.05 g (five times the
            accelerometer offset): with so little lateral force the tyres cannot be sliding.
        straight_max_rate_mps2: |a_y - r vx| below this counts as steady, m/s^2. 0.5 m/s^2: the kinematics say vy
            is not changing.
        straight_settle_s: all of it for at least this long, s. 0.3 s: the car's lateral transient has settled.
        straight_tau_s: the bleed's time constant, s. 0.3 s.
        drift_learn_tau_s: while straight and steady the car's true a_y - r vx is zero, so the measured value is the
            integrator's drift (a_y offset - vx x gyro offset + bank); it is learned with this time constant, s,
            and subtracted from the kinematic rate everywhere. 0.5 s: learned to 75 % within the first second of a
            straight run, yet averaging over 50 cycles of the a_y signal's 0.098 m/s^2 quantum.
        drift_max_mps2: bound of the learned drift, m/s^2. 0.5 m/s^2: 0.1 m/s^2 a_y offset + 0.3 deg/s x 40 m/s
            + 1 deg of bank is 0.48 m/s^2; anything beyond is a sensor fault, not an offset.
        model_error_window_s: leak time constant of the model-error integral e (indicator e.), s. 1.0 s: a slide of
            1.5 deg/s shows 1.5 deg within it, while a residual accelerometer offset of 0.1 m/s^2 (what drift
            learning leaves at worst) adds at most 0.1 m/s = 0.5 deg at 40 km/h.
        model_error_lo_rad / model_error_hi_rad: |e| / vx at which lambda starts / is 1, rad. 0.75 / 2.0 deg: the
            leaky window holds a steady slide of rho deg/s at rho deg, so the ramp starts on slides faster than
            0.75 deg/s. At 1.5 / 3.0 deg (before) a step steer at 90 km/h on mu 0.5 with the heavy car on soft
            tyres slid at 1.2-1.5 deg/s for 4 s with e at 1.4-1.55 deg, the estimate stayed at 1 deg and the true
            sideslip reached 7.9 deg; the unknown-mu sweep passed 1243 of 1296 cases, 1265 with these and the floor.
        model_error_floor_mps: ... and |e| at least this, m/s (the ramp moves up by the difference): 0.15 m/s, 1.5x
            what a residual accelerometer offset of 0.1 m/s^2 adds over the window, so that offset cannot start the
            ramp at any speed (as an angle the bound alone would let it below 27 km/h).
        slide_min_ay_mps2: :attr:`SideslipObserver.sliding_out` needs |a_y| at least this, m/s^2. 1.0: the friction
            estimate's own floor for its lateral test (10 x the accelerometer's bias); mu 0.2 still gives 1.7.
        slide_persist_s: :attr:`SideslipObserver.sliding_out` needs indicator e. on for at least this long, s. 0.2 s,
            the friction estimate's own persistence: a slide of the ramp steer lasts seconds (0.3 s left the ramp
            steer on split mu at 80 km/h at 6.2 deg).
        slide_max_steer_rate_radps: ... and the driver holding the wheel: the low-passed road-wheel angle's rate at
            most this, rad/s. 0.1 (80 deg/s at the steering wheel; a ramp steer turns it at 1.3 deg/s at the wheel):
            in a dry-road sine with dwell at 40 km/h the model's error after the reversal, with a_y still building
            up, read as a slide at a low utilisation and took the friction estimate to 0.66-0.13.
        vx_tau_linear_s / vx_tau_nonlinear_s: correction of the kinematic vx to the measured speed in the linear
            range / at the limit, s. 0.05 s: the wheel speeds are right (free-rolling front wheels); 1.5 s: in a
            slide they read up to 3 m/s high, the integration of a_x (0.1 m/s^2 offset) drifts < 0.2 m/s in 2 s.
        slide_beta_lo_rad / slide_beta_hi_rad: |beta| at which the wheel speeds start / stop being trusted for vx
            (together with lambda), rad. 4 / 8 deg: the front wheels' slip angle is ~|beta| when the steering is
            straight, and the free-rolling wheel's longitudinal force capacity is gone past the lateral peak (6-9
            deg for this tyre).
        front_wheel_speed: the measured speed is the undriven front wheels' mean (the ESC reference speed of a
            rear-drive car, MODEL.md D11): remove (vy + r l_f) sin(delta) and divide by cos(delta).
        max_speed_mps: bound of |vx| and |vy| estimates, m/s (a finite answer for any input).
    """

    min_speed_mps: float = 3.0
    tau_linear_s: float = 0.15
    tau_nonlinear_s: float = 20.0
    max_correction_nl_mps2: float = 0.2
    residual_lo_mps2: float = 0.8
    residual_hi_mps2: float = 2.0
    rate_lo_mps2: float = 1.0
    rate_hi_mps2: float = 3.0
    rate_filter_tau_s: float = 0.05
    residual_filter_tau_s: float = 0.03
    yaw_dev_lo: float = 0.35
    yaw_dev_hi: float = 0.7
    yaw_dev_floor_rps: float = 0.05
    yaw_lag_s: float = 0.15
    util_lo: float = 0.55
    util_hi: float = 0.8
    release_hold_s: float = 0.3
    release_tau_s: float = 0.5
    straight_max_steer_rad: float = 0.01
    straight_max_yaw_rate_rps: float = 0.03
    straight_max_ay_mps2: float = 0.5
    straight_max_rate_mps2: float = 0.5
    straight_settle_s: float = 0.3
    straight_tau_s: float = 0.3
    drift_learn_tau_s: float = 0.5
    drift_max_mps2: float = 0.5
    vx_tau_linear_s: float = 0.05
    vx_tau_nonlinear_s: float = 5.0
    model_error_window_s: float = 1.0
    model_error_lo_rad: float = math.radians(0.75)
    model_error_hi_rad: float = math.radians(2.0)
    model_error_floor_mps: float = 0.15
    slide_min_ay_mps2: float = 1.0
    slide_persist_s: float = 0.2
    slide_max_steer_rate_radps: float = 0.1
    slide_beta_lo_rad: float = math.radians(4.0)
    slide_beta_hi_rad: float = math.radians(8.0)
    front_wheel_speed: bool = True
    max_speed_mps: float = 100.0


#: The observer's state, one record (:func:`~tvhil.control.records.state_record`; SI units). :func:`observer_reset`
#: fills it, :func:`observer_step` advances it, the properties of :class:`SideslipObserver` read it.
STATE_DTYPE = np.dtype([
    ("vx_mps", np.float64),                     # the estimates at the CG, body axes
    ("vy_mps", np.float64),
    ("vy_linear_mps", np.float64),              # the linear single-track model's vy, driven by the measured r
    ("residual_filtered_mps2", np.float64),     # indicator a.: low-passed |a_y - a_y,lin|
    ("kin_rate_filtered_mps2", np.float64),     # indicator b.: low-passed a_y - r vx - drift
    ("model_rate_filtered_mps2", np.float64),   # indicator b.: low-passed d(vy_model)/dt
    ("vy_model_prev_mps", np.float64),          # the last step's model vy (NaN: none, no model rate yet)
    ("r_linear_filtered_rps", np.float64),      # indicator c.: the linear steady-state yaw rate, lagged
    ("model_error_mps", np.float64),            # indicator e.: the kinematic change of vy minus the model's, leaky
    ("n_residual", np.float64),                 # the last step's five indicator ramps, each in [0, 1]
    ("n_rate", np.float64),
    ("n_yaw", np.float64),
    ("n_util", np.float64),
    ("n_model_error", np.float64),
    ("nonlinearity", np.float64),               # lambda, the latched largest indicator
    ("since_rise_s", np.float64),               # time since lambda last rose (inf: never since the last clear)
    ("slide_s", np.float64),                    # how long indicator e. has read a slide
    ("straight_s", np.float64),                 # how long the car has been straight and steady
    ("drift_mps2", np.float64),                 # the learned drift of a_y - r vx
    ("correction_mps", np.float64),             # the last step's pull of vy towards the model
    ("beta_dot_rps", np.float64),               # the last step's kinematic sideslip rate
    ("ay_last_mps2", np.float64),               # the last step's (clipped) lateral acceleration
    ("steer_rate", np.float64, (FILTER_SIZE,)),  # the low-passed road-wheel angle rate (filters.derivative_step)
    ("initialised", np.bool_),                  # a step above the low-speed bound has started the estimates
    ("straight", np.bool_),                     # the straight-and-steady bleed was active in the last step
    ("low_speed", np.bool_),                    # the last step held the no-slip value
    ("held", np.bool_),                         # the last step's inputs were not finite: nothing changed
], align=True)


@jit
def _ramp(x: float, lo: float, hi: float) -> float:
    """0 at or below ``lo``, 1 at or above ``hi``, linear between (dimensionless)."""
    if x <= lo:
        return 0.0
    if x >= hi:
        return 1.0
    ramp: float = (x - lo) / (hi - lo)
    return ramp


@jit
def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


@jit
def _alpha(dt_s: float, tau_s: float) -> float:
    """Exact first-order low-pass gain 1 - exp(-dt/tau) (1 for tau <= 0)."""
    return 1.0 if tau_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_s)


@jit
def _clear_indicators(state: np.ndarray) -> None:
    """Every indicator, filter of the indicators and latch cleared (``state``: a :data:`STATE_DTYPE` record); the
    estimates, the learned drift and the steering-rate filter kept."""
    S = state[0]
    S["residual_filtered_mps2"] = 0.0
    S["kin_rate_filtered_mps2"] = 0.0
    S["model_rate_filtered_mps2"] = 0.0
    S["vy_model_prev_mps"] = math.nan
    S["r_linear_filtered_rps"] = 0.0
    S["model_error_mps"] = 0.0
    S["n_residual"] = 0.0
    S["n_rate"] = 0.0
    S["n_yaw"] = 0.0
    S["n_util"] = 0.0
    S["n_model_error"] = 0.0
    S["nonlinearity"] = 0.0
    S["since_rise_s"] = math.inf
    S["slide_s"] = 0.0
    S["straight_s"] = 0.0
    S["straight"] = False
    S["low_speed"] = True
    S["correction_mps"] = 0.0
    S["beta_dot_rps"] = 0.0


@jit
def observer_reset(state: np.ndarray) -> None:
    """Forget everything (``state``: a :data:`STATE_DTYPE` record): the next step starts from the measured speed
    and the model's (or the no-slip) vy."""
    _clear_indicators(state)
    S = state[0]
    S["vx_mps"] = 0.0
    S["vy_mps"] = 0.0
    S["vy_linear_mps"] = 0.0
    S["initialised"] = False
    S["drift_mps2"] = 0.0
    S["ay_last_mps2"] = 0.0
    filter_reset(S["steer_rate"])
    S["held"] = False


@jit
def _hold_no_slip(state: np.ndarray, v_meas: float, vy_noslip: float) -> None:
    """Low speed: the estimates at the measured speed and the no-slip vy, every indicator and latch cleared (the
    learned drift and the steering-rate filter kept)."""
    _clear_indicators(state)
    S = state[0]
    S["vx_mps"] = v_meas
    S["vy_mps"] = vy_noslip
    S["vy_linear_mps"] = vy_noslip
    S["initialised"] = True


@jit
def observer_step(
    vehicle: np.ndarray,
    config: np.ndarray,
    state: np.ndarray,
    vx_mps: float,
    r_rps: float,
    ay_mps2: float,
    ax_mps2: float,
    delta_rad: float,
    vy_model_mps: float,
    model_confidence: float,
    dt_s: float,
    mu_est: float,
) -> float:
    """One control cycle of the observer (the design notes' steps 1-5) on its records: ``vehicle`` the car's
    (:func:`~tvhil.control.records.vehicle_record`), ``config`` the tuning's (:class:`SideslipObserverConfig` as
    :func:`~tvhil.control.records.config_record`), ``state`` a :data:`STATE_DTYPE` record, advanced in place.

    The measurements as :meth:`SideslipObserver.step` takes them (SI units); ``mu_est`` NaN: no friction estimate.
    Returns the vy estimate, m/s (the state's ``vy_mps``); an input not finite, or ``dt_s <= 0``, holds the state.
    """
    P = vehicle[0]
    C = config[0]
    S = state[0]
    S["held"] = False
    finite = (math.isfinite(vx_mps) and math.isfinite(r_rps) and math.isfinite(ay_mps2) and math.isfinite(ax_mps2)
              and math.isfinite(delta_rad) and math.isfinite(vy_model_mps) and math.isfinite(model_confidence)
              and math.isfinite(dt_s))
    if not finite or not dt_s > 0.0:
        S["held"] = True
        vy_held: float = S["vy_mps"]
        return vy_held
    dt = min(dt_s, 1.0)
    conf = _clip(model_confidence, 0.0, 1.0)
    vmax = C["max_speed_mps"]
    v_meas = _clip(abs(vx_mps), 0.0, vmax)
    vy_model = _clip(vy_model_mps, -vmax, vmax)
    delta = _clip(delta_rad, -1.2, 1.2)
    r = _clip(r_rps, -10.0, 10.0)
    ay = _clip(ay_mps2, -50.0, 50.0)
    ax = _clip(ax_mps2, -50.0, 50.0)
    S["ay_last_mps2"] = ay
    derivative_step(S["steer_rate"], delta, C["rate_filter_tau_s"], dt)
    vy_noslip: float = v_meas * (P["lr_m"] / P["wheelbase_m"]) * math.tan(delta)

    # ---- low speed: hold the no-slip kinematic value
    speed_est = py_hypot(S["vx_mps"], S["vy_mps"]) if S["initialised"] else 0.0
    if v_meas < C["min_speed_mps"] and speed_est < C["min_speed_mps"]:
        _hold_no_slip(state, v_meas, vy_noslip)
        return vy_noslip
    if not S["initialised"]:
        # first step above the low-speed bound: start from the measurement and the model
        S["vx_mps"] = v_meas
        vy_start = vy_model if conf > 0.0 else vy_noslip
        S["vy_mps"] = vy_start
        S["vy_linear_mps"] = vy_start
        S["initialised"] = True
    S["low_speed"] = False
    model_ok = v_meas >= C["min_speed_mps"]  # the model (and the measured speed) describe the car

    # ---- 1. kinematic prediction (velocity vector rotated by -r dt, plus the accelerations)
    vx = S["vx_mps"]
    vy = S["vy_mps"]
    drift = S["drift_mps2"]  # (learned in step 4, after its use here)
    c, s = math.cos(r * dt), math.sin(r * dt)
    kin_rate = ay - r * vx
    vx_p = c * vx + s * vy + ax * dt
    vy_p = -s * vx + c * vy + (ay - drift) * dt
    v2 = vx * vx + vy * vy
    S["beta_dot_rps"] = (vx * ay - vy * ax) / v2 - r if v2 > 1e-6 else 0.0

    # ---- 2. nonlinearity measures
    n_res = n_rate = n_util = n_yaw = n_err = 0.0
    if model_ok:
        # a. linear single-track lateral model driven by the measured yaw rate (exact scalar ZOH)
        v = v_meas
        m, c_front, c_rear = P["mass_kg"], P["c_alpha_front_npr"], P["c_alpha_rear_npr"]
        c_sum_per_m = (c_front + c_rear) / m
        c_moment_per_m = (P["lf_m"] * c_front - P["lr_m"] * c_rear) / m
        a11 = -c_sum_per_m / v
        a12 = -c_moment_per_m / v - v
        e1 = c_front / m
        ea = math.exp(a11 * dt)
        u = a12 * r + e1 * delta
        vy_lin = S["vy_linear_mps"]
        ay_lin = a11 * vy_lin + (a12 + v) * r + e1 * delta
        S["vy_linear_mps"] = ea * vy_lin + (ea - 1.0) / a11 * u
        res = abs(ay - ay_lin)
        res_f = S["residual_filtered_mps2"]
        res_f += _alpha(dt, C["residual_filter_tau_s"]) * (res - res_f)
        S["residual_filtered_mps2"] = res_f
        n_res = _ramp(res_f, C["residual_lo_mps2"], C["residual_hi_mps2"])
        # b. kinematic rate against the model's rate
        ar = _alpha(dt, C["rate_filter_tau_s"])
        vy_model_prev = S["vy_model_prev_mps"]
        model_rate = 0.0 if math.isnan(vy_model_prev) else (vy_model - vy_model_prev) / dt
        S["vy_model_prev_mps"] = vy_model
        # e. the model's sideslip error over the window: b. integrated with a leak, as an angle
        err = S["model_error_mps"] + (kin_rate - drift - model_rate) * dt
        err *= math.exp(-dt / C["model_error_window_s"])
        S["model_error_mps"] = err
        err_lo = max(C["model_error_lo_rad"] * v, C["model_error_floor_mps"])
        n_err = _ramp(abs(err), err_lo, err_lo + (C["model_error_hi_rad"] - C["model_error_lo_rad"]) * v)
        kin_rate_f = S["kin_rate_filtered_mps2"]
        kin_rate_f += ar * (kin_rate - drift - kin_rate_f)
        S["kin_rate_filtered_mps2"] = kin_rate_f
        model_rate_f = S["model_rate_filtered_mps2"]
        model_rate_f += ar * (model_rate - model_rate_f)
        S["model_rate_filtered_mps2"] = model_rate_f
        n_rate = _ramp(abs(kin_rate_f - model_rate_f), C["rate_lo_mps2"], C["rate_hi_mps2"])
        # c. yaw-rate deviation from the linear steady state (lagged)
        r_lin = steady_state_yaw_gain_rec(vehicle, v) * delta
        r_lin_f = S["r_linear_filtered_rps"]
        r_lin_f += _alpha(dt, C["yaw_lag_s"]) * (r_lin - r_lin_f)
        S["r_linear_filtered_rps"] = r_lin_f
        dev = abs(r - r_lin_f) / max(abs(r_lin_f), C["yaw_dev_floor_rps"])
        n_yaw = _ramp(dev, C["yaw_dev_lo"], C["yaw_dev_hi"])
    else:
        S["vy_linear_mps"] = vy_noslip
        S["vy_model_prev_mps"] = math.nan
        S["model_error_mps"] = 0.0
    if math.isfinite(mu_est) and mu_est > 0.0:
        # d. friction utilisation
        util = py_hypot(ax, ay) / (min(mu_est, 2.0) * P["gravity_mps2"])
        n_util = _ramp(util, C["util_lo"], C["util_hi"])
    S["n_residual"] = n_res
    S["n_rate"] = n_rate
    S["n_util"] = n_util
    S["n_yaw"] = n_yaw
    S["n_model_error"] = n_err
    S["slide_s"] = S["slide_s"] + dt if n_err > 0.0 else 0.0
    # lambda: rises at once, decays after release_hold_s with release_tau_s
    target = max(n_res, n_rate, n_util, n_yaw, n_err)
    lam_before = S["nonlinearity"]
    if target >= lam_before:
        if target > lam_before:
            S["since_rise_s"] = 0.0
        S["nonlinearity"] = target
    else:
        S["since_rise_s"] += dt
        if S["since_rise_s"] > C["release_hold_s"]:
            S["nonlinearity"] = max(target, lam_before - _alpha(dt, C["release_tau_s"]) * (lam_before - target))
    lam = S["nonlinearity"]

    # ---- 4. straight and steady (evaluated before the correction; clears the latch)
    straight_now = (
        model_ok
        and abs(delta) < C["straight_max_steer_rad"]
        and abs(r) < C["straight_max_yaw_rate_rps"]
        and abs(ay) < C["straight_max_ay_mps2"]
        and abs(kin_rate) < C["straight_max_rate_mps2"]
    )
    S["straight_s"] = S["straight_s"] + dt if straight_now else 0.0
    straight = S["straight_s"] >= C["straight_settle_s"]
    S["straight"] = straight
    if straight:
        learned = drift + _alpha(dt, C["drift_learn_tau_s"]) * (kin_rate - drift)
        S["drift_mps2"] = _clip(learned, -C["drift_max_mps2"], C["drift_max_mps2"])

    # ---- 3. drift correction towards the model
    corr = 0.0
    if model_ok and conf > 0.0:
        tau = C["tau_linear_s"] * (C["tau_nonlinear_s"] / C["tau_linear_s"]) ** lam
        corr = conf * _alpha(dt, tau) * (vy_model - vy_p)
        if lam > 0.0:
            # the cap fades in with lambda: none at 0, max_correction_nl at 1
            cap = C["max_correction_nl_mps2"] * dt / lam
            corr = _clip(corr, -cap, cap)
        # what indicator e. reads is a slide, not drift (the window holds less than 0.5 deg of the drift
        # learning leaves): the correction, whose cap is as large as a slow slide's rate, gives way to it
        corr *= 1.0 - n_err
    vy_new = vy_p + corr
    share = n_err - lam_before
    if share > 0.0:
        # the slide indicator e. reads what the kinematics added over the window and the model missed; where it
        # is the news (the estimate was closer to the model than it says, lambda before this step below it) and
        # says more slip than the estimate (in the same sense), the estimate takes that share of it. Once the
        # estimate integrates the kinematics itself (lambda near 1) it is the better of the two: the window's
        # leak makes e lag a reversal
        shadow = vy_model + S["model_error_mps"]
        if abs(shadow - vy_model) > abs(vy_new - vy_model) and (shadow - vy_model) * (vy_new - vy_model) >= 0.0:
            inject = share * (shadow - vy_new)
            vy_new += inject
            corr += inject
    if straight:
        target_vy = conf * vy_model + (1.0 - conf) * S["vy_linear_mps"]
        bleed = _alpha(dt, C["straight_tau_s"]) * (target_vy - vy_new)
        vy_new += bleed
        corr += bleed
        S["nonlinearity"] = 0.0
        S["since_rise_s"] = math.inf
        S["model_error_mps"] = 0.0
        S["n_model_error"] = 0.0
        S["slide_s"] = 0.0
    S["correction_mps"] = corr

    # ---- 5. vx: kinematic, corrected to the measured speed while the wheels can be trusted
    if model_ok:
        if C["front_wheel_speed"] != 0.0:
            cd = math.cos(delta)
            v_w = (v_meas - (vy_new + r * P["lf_m"]) * math.sin(delta)) / cd if cd > 0.1 else v_meas
        else:
            v_w = v_meas
        beta_abs = abs(math.atan2(vy_new, abs(vx_p))) if (vx_p != 0.0 or vy_new != 0.0) else 0.0
        slide = max(lam, _ramp(beta_abs, C["slide_beta_lo_rad"], C["slide_beta_hi_rad"]))
        tau_vx = C["vx_tau_linear_s"] * (C["vx_tau_nonlinear_s"] / C["vx_tau_linear_s"]) ** slide
        target_vx = math.copysign(v_w, vx_p) if vx_p < 0.0 and slide > 0.5 else v_w
        vx_new = vx_p + _alpha(dt, tau_vx) * (target_vx - vx_p)
    else:
        vx_new = vx_p  # wheels near zero while the car slides: kinematics only
    S["vx_mps"] = _clip(vx_new, -vmax, vmax)
    vy_out = _clip(vy_new, -vmax, vmax)
    S["vy_mps"] = vy_out
    return vy_out


class SideslipObserver:
    """Lateral (and longitudinal) velocity at the CG from the kinematics, drift-corrected by the model-based vy.

    See the design notes for the method and its sources. One :meth:`step` per control cycle; the state after a
    step is the estimate at the time the measurements describe. The numbers live in three records (the car's, the
    tuning's and the state, :data:`STATE_DTYPE`) that the compiled :func:`observer_step` works on.
    """

    def __init__(self, params: VehicleParams, config: SideslipObserverConfig | None = None) -> None:
        self.params = params
        self.config = config if config is not None else SideslipObserverConfig()
        self._state = state_record(STATE_DTYPE)
        self._view = state_view(self._state)  # the same memory: the properties read it
        # numba: compiled (or loaded from its cache) here on a scratch state, never in a control cycle
        scratch = state_record(STATE_DTYPE)
        observer_reset(scratch)
        observer_step(self._vehicle, self._tuning, scratch, 10.0, 0.1, 1.0, 0.0, 0.01, 0.0, 1.0, 0.01, 1.0)
        self.reset()

    @property
    def params(self) -> VehicleParams:
        """The car's parameters (their record, :func:`~tvhil.control.records.vehicle_record`, is what the step
        reads)."""
        return self._params

    @params.setter
    def params(self, params: VehicleParams) -> None:
        self._params = params
        self._vehicle = vehicle_record(params)

    @property
    def config(self) -> SideslipObserverConfig:
        """The tuning (its record, :func:`~tvhil.control.records.config_record`, is what the step reads)."""
        return self._config

    @config.setter
    def config(self, config: SideslipObserverConfig) -> None:
        self._config = config
        self._tuning = config_record(config)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: the next step starts from the measured speed and the model's (or no-slip) vy."""
        observer_reset(self._state)

    # ------------------------------------------------------------------ outputs
    @property
    def vy_mps(self) -> float:
        """Lateral velocity estimate at the CG, body axes (y left), m/s."""
        return float(self._view.vy_mps)

    @property
    def vx_mps(self) -> float:
        """Longitudinal velocity estimate at the CG, body axes, m/s (negative: the car travels backwards)."""
        return float(self._view.vx_mps)

    @property
    def beta_rad(self) -> float:
        """Sideslip angle atan2(vy, vx) at the CG, rad, in (-pi, pi] (0 at standstill)."""
        vx, vy = float(self._view.vx_mps), float(self._view.vy_mps)
        if vx == 0.0 and vy == 0.0:
            return 0.0
        return math.atan2(vy, vx)

    @property
    def beta_dot_rps(self) -> float:
        """Kinematic sideslip rate of the last step, (vx a_y - vy a_x)/(vx^2 + vy^2) - r, rad/s (0 at low speed)."""
        return float(self._view.beta_dot_rps)

    @property
    def drift_correction_mps(self) -> float:
        """The last step's correction of vy towards the model (drift correction plus straight bleed), m/s.

        Divided by dt it is the correction rate (m/s^2); in a slide it is what the model is allowed to pull.
        """
        return float(self._view.correction_mps)

    @property
    def drift_mps2(self) -> float:
        """The learned drift of the kinematic rate (a_y - r vx measured while the car cannot be sliding), m/s^2."""
        return float(self._view.drift_mps2)

    @property
    def nonlinearity(self) -> float:
        """lambda in [0, 1]: 0 the model's range, 1 at or beyond the limit (the drift correction's schedule)."""
        return float(self._view.nonlinearity)

    @property
    def indicators(self) -> tuple[float, float, float, float, float]:
        """The last step's five nonlinearity ramps (tyre-force residual, rate mismatch, yaw-rate deviation,
        friction utilisation, the model's sideslip error over the window), each in [0, 1] before the latch."""
        s = self._view
        return (float(s.n_residual), float(s.n_rate), float(s.n_yaw), float(s.n_util),
                float(s.n_model_error))

    @property
    def sliding(self) -> bool:
        """Indicator e. read a slide in the last step: the kinematics added more sideslip over the window than the
        model can explain (more than ``model_error_lo_rad``), so the tyres are at their limit."""
        return bool(self._view.n_model_error > 0.0)

    @property
    def sliding_out(self) -> bool:
        """:attr:`sliding` for at least ``slide_persist_s``, the slide pointing out of the turn the car is in (the
        window's vy against the lateral acceleration's sense), that turn carrying at least ``slide_min_ay_mps2`` and
        the steering held (``slide_max_steer_rate_radps``): the tyres are at their limit *now*.

        A violent transient at low speed (the tyres' relaxation lag, 55 ms at 40 km/h) makes the model briefly wrong
        by more than the threshold without any slide; after a reversal the window still holds the last turn's slide
        while a_y has changed sign or passes through zero, and the utilisation then says nothing about the road's
        grip."""
        s = self._view
        ay = float(s.ay_last_mps2)
        cfg = self._config
        steer_rate = float(s.steer_rate[FILTER_Y])  # the low-passed road-wheel angle rate of the last step, rad/s
        return (float(s.slide_s) >= cfg.slide_persist_s and float(s.model_error_mps) * ay < 0.0
                and abs(ay) >= cfg.slide_min_ay_mps2 and abs(steer_rate) <= cfg.slide_max_steer_rate_radps)

    @property
    def model_error_mps(self) -> float:
        """The kinematic change of vy minus the model's over the leak window (indicator e.), m/s."""
        return float(self._view.model_error_mps)

    @property
    def ay_residual_mps2(self) -> float:
        """Filtered |a_y - a_y,lin|: measured lateral acceleration against linear tyres at the measured r, m/s^2."""
        return float(self._view.residual_filtered_mps2)

    @property
    def straight(self) -> bool:
        """The straight-and-steady bleed was active in the last step."""
        return bool(self._view.straight)

    @property
    def low_speed(self) -> bool:
        """The last step held the no-slip kinematic value (low speed)."""
        return bool(self._view.low_speed)

    @property
    def held(self) -> bool:
        """The last step's inputs were not finite (or dt <= 0): the state was held."""
        return bool(self._view.held)

    # ------------------------------------------------------------------ the step
    def step(
        self,
        vx_mps: float,
        r_rps: float,
        ay_mps2: float,
        ax_mps2: float,
        delta_rad: float,
        vy_model_mps: float,
        model_confidence: float,
        dt_s: float,
        mu_est: float | None = None,
    ) -> float:
        """One control cycle; returns the vy estimate, m/s (body y axis, left positive, at the CG).

        Args:
            vx_mps: measured speed, m/s (the ESC reference speed: with ``front_wheel_speed`` the undriven front
                wheels' mean circumferential speed, a magnitude >= 0).
            r_rps: measured yaw rate, rad/s, positive left.
            ay_mps2: measured lateral acceleration at the CG, m/s^2, positive left.
            ax_mps2: measured longitudinal acceleration at the CG, m/s^2.
            delta_rad: road-wheel angle (steering-wheel angle / steering ratio), rad.
            vy_model_mps: the model-based vy (the lateral Kalman filter's), m/s.
            model_confidence: trust in ``vy_model_mps``, clipped to [0, 1]: 1 = as far as the observer's own
                nonlinearity measure allows (the normal case), 0 = ignore the model (e.g. the filter is not
                running or its inputs were implausible); it scales the drift correction's rate. With 0 the straight
                bleed goes to the linear steady state's vy instead.
            dt_s: time since the last step, s.
            mu_est: optional friction estimate (0 < mu <= 2); adds the utilisation |a| / (mu_est g) to the
                nonlinearity measure. None: not used.

        Returns:
            The vy estimate, m/s (also :attr:`vy_mps`); the state is unchanged if an input is not finite.
        """
        vy = observer_step(self._vehicle, self._tuning, self._state, vx_mps, r_rps, ay_mps2, ax_mps2, delta_rad,
                           vy_model_mps, model_confidence, dt_s, math.nan if mu_est is None else float(mu_est))
        return float(vy)
