"""Online tyre-road friction estimation (mu) from what a production car measures.
Design notes: docs/design/control.md."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from tvhil.control.exact_math import py_hypot
from tvhil.control.filters import (
    FILTER_SIZE,
    derivative_step,
    filter_reset,
    lowpass_step,
)
from tvhil.control.jit import jit
from tvhil.control.loads import normal_loads_rec
from tvhil.control.records import config_record, state_record, vehicle_record
from tvhil.control.wheels import REAR_WHEEL_DTYPE, rear_wheels_step, reset_rear_wheels
from tvhil.control.linear import steady_state_yaw_gain_rec
from tvhil.config.vehicle import VehicleParams


@dataclass(frozen=True)
class FrictionEstimatorConfig:
    """Tuning of :class:`FrictionEstimator`; every default says where it comes from. SI units.

    Attributes:
        mu_min / mu_max: bounds of every estimate: 0.1 (polished ice 0.05-0.1, Wong "Theory of Ground Vehicles"
            tab. 1.3; below it no traction controller can act) and 1.2 (the best dry asphalt with a sports tyre).
        accel_margin_mps2: taken off |a| before it counts as a lower bound: the IMU's residual bias of 0.1 m/s^2 per
            axis (``[sensors.ax/ay] bias_mps2``) on both axes plus half the 0.098 m/s^2 a_y quantum, rounded up.
        peak_long_per_mu: the tyre's longitudinal peak per unit mu, 1.1 (PDX1 = 1.09 of the controller's tyre data
            ``tvhil/data/tyre_mf52.tir``; Burckhardt's dry-asphalt curve peaks at 1.17): the largest |a|/g per mu,
            so the divisor of the lower bound.
        peak_lat_per_mu: the tyre's lateral peak per unit mu, 0.93 (PDY1 = 0.94 of the same set, less its load
            sensitivity at the axle loads): what |F_y|/F_z reaches at the peak.
        shape_lat / shape_long: Magic Formula shape factors C of the inversion, 1.47 and 1.56 (PCY1, PCX1 of the same
            set; Pacejka "Tyre and Vehicle Dynamics" ch. 4 gives 1.3 and 1.65 as typical).
        slip_stiffness_per_load: longitudinal slip stiffness per unit load C_kappa / F_z, 19.5 (PKX1 = 19.7 of the
            set at the rear load; Gustafsson 1997 measured slip slopes of 20-40 on asphalt).
        q_use: the inversion is used only where the force is at most this fraction of the linear force at the same
            slip: 0.75 is 80 % of the peak on the Magic Formula shape (below it the fraction is ill-conditioned and
            a 10 % force error moves the estimate by more than 0.2).
        q_use_car: the car-level test (a_y against the linear steady state of the low-passed steering) counts
            only below 0.6: its "curve" mixes both axles and the transient lag, so it is kept for the clear case
            (the driver steers for 1.7 x the lateral acceleration the car gives: 90 % of the peak on the curve).
        q_plough: the car-level test below this for ``lateral_persist_s`` (the driver has steered for twice the
            lateral acceleration the car gives for 0.2 s): the car ploughs at its limit, so its utilisation is a
            reading of the peak as when it has left the stability envelope (``limit_fraction``). 0.5 is 99 % of the
            peak on the Magic Formula shape (C = 1.47). Without it, the lateral candidates' highest reading of the
            run, taken at the plough's onset, held the estimate at 0.45 on mu 0.3 through a whole ramp steer once
            torque vectoring kept the car from sliding.
        plough_max_steer_rate_radps: ... and only while the driver holds the wheel, |d delta_f / dt| at most this,
            rad/s at the road wheel (0.1: 80 deg/s at the steering wheel; the ramp steer turns it at 1.3 deg/s at the
            wheel). After a sine with dwell's reversal the car's a_y lags the steering by its response time, and
            the lag read as a plough at a low utilisation took the estimate on mu 0.5 down to 0.32.
        steer_response_tau_s: low-pass of the steering for that test, 0.15 s (the lateral-acceleration response
            time of a saloon at 80 km/h, ISO 7401 step steer: 0.1-0.2 s), so a fast steer is not a saturation.
        spin_slip: |kappa| beyond which a driven wheel spins (far past the peak): 0.3, about twice the peak slip of
            the tyre data on dry asphalt (0.16) and six times on ice.
        sliding_ratio: sliding force / peak force at a spinning wheel, 0.75 (the tyre data give 0.70-0.77 at kappa
            1-2 on mu 1 and 0.66-0.68 on mu 0.3; Burckhardt's curves 0.65-0.7 on asphalt and snow): slightly high,
            so a spin never drives the estimate below the truth by more than ~10 %.
        slip_speed_min_mps: a wheel slip counts only if its slip speed exceeds this: 0.3 m/s, ten times the
            wheel-speed noise (0.1 km/h = 0.028 m/s) and larger than the yaw-rate/track mismatch of a tight turn.
        slip_speed_floor_mps: denominator floor of the slip ratio at low speed, 2 m/s (slip ratio ill-defined at
            standstill; any launch spin exceeds it at once).
        min_speed_lat_mps: below it the lateral test is off, 5 m/s (the controller's activation speed; slip
            angles and L r / vx are ill-conditioned at walking pace).
        min_ay_mps2: the lateral test needs |a_y| above 1.0 m/s^2 (10 x the sensor bias; below it the axle forces are
            too small for their ratio to mean anything).
        min_excess_rad: the slip-angle excess must exceed 0.006 rad (0.35 deg; the steering-angle bias of 1 deg at
            the wheel over the 14:1 ratio is 0.07 deg, the yaw-rate bias adds L 0.3 deg/s / vx = 0.04 deg at 80 km/h,
            the relaxation lag of 0.6 m at 22 m/s 27 ms of slip; 5x those).
        fall_tau_s: time constant of a decrease, 0.1 s (95 % of the way in 0.3 s: the 0.2-0.5 s safety target).
        rise_rate_per_s: largest rise rate under the lower bound, 0.5 /s (1.4 s from 0.3 back to 1.0: slow, so
            one noisy sample cannot undo a saturation; only sustained utilisation can).
        hold_s: time after the last saturation before the estimate returns to the prior, 3 s (longer than any
            maneuver's gap between saturations: the sine with dwell's dwell and reversal are 1.9 s).
        return_rate_per_s: return rate to the prior without excitation, 0.05 /s (14 s from 0.3 to 1.0: a road
            changes over hundreds of metres, not within a maneuver).
        filter_tau_s: low-pass of a_x, a_y, r before use, 0.03 s (removes the 100 Hz quantisation noise and the
            one-cycle delay differences, and keeps the estimate within the 0.1 s fall constant).
        rate_filter_tau_s: low-pass of the differentiated yaw rate and wheel speeds, 0.05 s (derivative noise of
            the 0.01 deg/s yaw quantum and the 0.1 km/h wheel noise becomes < 0.3 rad/s^2 / < 1 m/s^2).
        confidence_tau_s: decay time of the confidence after the last saturation, 3 s (as ``hold_s``).
        lateral_persist_s: the lateral (axle and car) candidates count only after they have been found in every
            cycle for this long, and then as the highest value of that run, 0.2 s. A transient fakes a slip deficit:
            the tyres' forces lag their slip by the relaxation length over the speed (0.6 m / 22 m/s = 27 ms) and
            the yaw inertia's share of the axle forces comes from a differentiated, filtered yaw rate; on a dry road
            such a deficit lasts < 0.15 s in the step steer, the sine with dwell and the lane change and pulled the
            estimate to 0.4-0.5. A real saturation lasts as long as the driver asks for more than the road gives
            (>= 0.3 s in every maneuver of the suite on mu 0.3-0.5), and the stability envelope
            (``limit_evidence``) covers a slide that starts faster.
        wheel_persist_s: a rear wheel's slip-curve or spin candidate counts only after it has been found in every
            cycle for this long, and then as the highest of its readings over that time, 0.12 s: the road torque
            behind it is low-passed with ``rate_filter_tau_s`` (0.05 s) and has settled to within 10 % of a change
            after 2.3 of those (0.115 s), so an older reading is the wheel's force and not the filter's memory of the
            spin-up. Shorter than the lateral time because traction control holds a wheel just past its peak in
            pulses: on a launch onto a step to mu 0.3 the wheels slip past the peak for 0.13-0.18 s at a time
            (0.4-0.7 s apart), and with 0.2 s the estimate stayed at 1.0 (0.47 once the road torque was filtered
            alike on both sides). Traction control's torque pulses at walking pace wind the carcass up to a
            kinematic slip of 0.3-0.7 for < 0.1 s while the patch slips 0.1-0.25: shorter than this.
        limit_fraction: the share of the peak the tyres deliver when the car has left the stability envelope
            (``limit_evidence``): 0.9. The envelope's boundary lies at 4.5 deg of steady sideslip, a rear slip angle
            of 6-8 deg, at or just past the Magic Formula's peak (6-9 deg; the force 5-10 % below it beyond); so the
            utilisation then is 90-100 % of mu and mu ~ utilisation / (peak per mu x 0.9), at most 10 % high.
        q_strong: a slip-curve reading this far below linear (the force half the linear force at its slip: 97 % of
            the peak on the Magic Formula shape) says at once that the tyres are at their limit
            (:attr:`FrictionEstimator.saturated_recently`), before it is persistent: a transient on a dry road or
            a linear car reads 0.63-0.75 at worst (relaxation and the filtered yaw acceleration).
        saturated_window_s: :attr:`FrictionEstimator.saturated_recently` holds this long after the last strong
            reading or spin, or the last persistent candidate, s (0.5: the reference's measured-a_y bound stays on through a sine with dwell's reversal).
    """

    mu_min: float = 0.1
    mu_max: float = 1.2
    accel_margin_mps2: float = 0.3
    peak_long_per_mu: float = 1.1
    peak_lat_per_mu: float = 0.93
    shape_lat: float = 1.47
    shape_long: float = 1.56
    slip_stiffness_per_load: float = 19.5
    q_use: float = 0.75
    q_use_car: float = 0.6
    q_plough: float = 0.5
    plough_max_steer_rate_radps: float = 0.1
    steer_response_tau_s: float = 0.15
    spin_slip: float = 0.3
    sliding_ratio: float = 0.75
    slip_speed_min_mps: float = 0.3
    slip_speed_floor_mps: float = 2.0
    min_speed_lat_mps: float = 5.0
    min_ay_mps2: float = 1.0
    min_excess_rad: float = 0.006
    fall_tau_s: float = 0.1
    rise_rate_per_s: float = 0.5
    hold_s: float = 3.0
    return_rate_per_s: float = 0.05
    filter_tau_s: float = 0.03
    rate_filter_tau_s: float = 0.05
    confidence_tau_s: float = 3.0
    lateral_persist_s: float = 0.2
    wheel_persist_s: float = 0.12
    limit_fraction: float = 0.9
    q_strong: float = 0.5
    saturated_window_s: float = 0.5


@dataclass(frozen=True)
class FrictionDiagnostics:
    """One cycle's internals of :class:`FrictionEstimator` (SI units, mu values dimensionless; NaN = not computed).

    Attributes:
        utilisation: |a|/g of the tyre forces (filtered), -.
        lower_bound: the utilisation lower bound on mu, -.
        excess_rad: measured minus linear-tyre slip-angle difference, signed with a_y (> 0 front saturating), rad.
        q_lateral: force / linear force of the saturating axle, -.
        mu_lateral: the lateral (axle) candidate, -.
        slip_rl / slip_rr: rear slip ratios, -.
        f_rl / f_rr: rear F_x / F_z, -.
        mu_rl / mu_rr: the rear wheels' candidates, -.
        saturated: a candidate was found this cycle (the tyres are near or past their peak).
        spin_left / spin_right: that rear wheel spins (|kappa| >= spin_slip).
        mu_car / mu_left / mu_right: the three estimates, -.
    """

    utilisation: float = 0.0
    lower_bound: float = 0.0
    excess_rad: float = math.nan
    q_lateral: float = math.nan
    mu_lateral: float = math.nan
    slip_rl: float = 0.0
    slip_rr: float = 0.0
    f_rl: float = 0.0
    f_rr: float = 0.0
    mu_rl: float = math.nan
    mu_rr: float = math.nan
    saturated: bool = False
    spin_left: bool = False
    spin_right: bool = False
    mu_car: float = 1.0
    mu_left: float = 1.0
    mu_right: float = 1.0


@jit
def peak_fraction(q: float, shape: float) -> float:
    """Fraction of the peak force in use, f/f_peak, from q = force / (linear force at the same slip), -.

    Curve f/f_peak = sin(C atan x) (the Magic Formula with E = 0), linear part C x, so q = sin(C atan x) / (C x),
    decreasing from 1 at x = 0 to q_peak = 1/(C tan(pi/(2C))) at the peak. q >= 1 -> 0 (linear, no information);
    q <= q_peak -> 1 (at or past the peak). Bisection, 40 iterations (x to 1e-12 relative).
    """
    if not (q < 1.0):
        return 0.0
    x_pk = math.tan(math.pi / (2.0 * shape))
    if q <= math.sin(shape * math.atan(x_pk)) / (shape * x_pk):
        return 1.0
    lo, hi = 0.0, x_pk
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        qm = math.sin(shape * math.atan(mid)) / (shape * mid) if mid > 0.0 else 1.0
        if qm > q:
            lo = mid
        else:
            hi = mid
    frac: float = math.sin(shape * math.atan(0.5 * (lo + hi)))
    return frac


# ---------------------------------------------------------------------------------------------- the state record
#: the shortest control period the wheels' persistence windows are sized for, s (a tenth of the fastest period tvhil
#: runs, 1 ms; at shorter periods a window holds its last (size - 2) samples, less than hold_s)
MIN_PERIOD_S = 1e-4
#: the windows' largest size, samples (a hold of 1 s at MIN_PERIOD_S)
MAX_WINDOW_SAMPLES = 10002


def window_capacity(hold_s: float) -> int:
    """Samples a persistence window of ``hold_s`` (s) needs at periods of at least :data:`MIN_PERIOD_S`: the
    ``hold_s / MIN_PERIOD_S`` periods it spans, plus its two ends, within [2, :data:`MAX_WINDOW_SAMPLES`] (so a
    window holds all its samples while the periods over it average at least hold_s / (size - 2): 0.1 ms for the
    default ``wheel_persist_s`` of 0.12 s in 1,202 samples; the controller's period is 10 ms, 1 ms at the fastest)."""
    if not math.isfinite(hold_s):
        return MAX_WINDOW_SAMPLES
    return min(max(math.ceil(max(hold_s, 0.0) / MIN_PERIOD_S) + 2, 2), MAX_WINDOW_SAMPLES)


@functools.cache
def friction_state_dtype(window_samples: int) -> np.dtype:
    """The estimator's state record (SI units, mu dimensionless), with persistence windows of ``window_samples``.
    One dtype object per size: numba's dispatcher finds a record's compiled type fast only for a dtype object it
    has seen (an equal new one costs it microseconds per call)."""
    return np.dtype([
        # filters (tvhil.control.filters states)
        ("ax_filter", np.float64, (FILTER_SIZE,)),
        ("ay_filter", np.float64, (FILTER_SIZE,)),
        ("r_filter", np.float64, (FILTER_SIZE,)),
        ("delta_filter", np.float64, (FILTER_SIZE,)),          # the steering, low-passed with steer_response_tau_s
        ("rdot_filter", np.float64, (FILTER_SIZE,)),           # yaw acceleration, rad/s^2
        ("steer_rate_filter", np.float64, (FILTER_SIZE,)),     # rate of the low-passed road-wheel angle, rad/s
        ("wheels", REAR_WHEEL_DTYPE),                          # the rear wheels' observer
        # the estimates and their clocks
        ("mu0", np.float64),                                   # the prior
        ("mu_car", np.float64),
        ("mu_left", np.float64),
        ("mu_right", np.float64),
        ("since_saturated_s", np.float64),                     # since the last candidate (inf: never)
        ("since_raw_s", np.float64),                           # since the last candidate or raw evidence
        ("plough_s", np.float64),                              # how long the car has ploughed
        # persistence: the lateral candidate's run and its highest reading
        ("lateral_run_s", np.float64),
        ("lateral_run_max", np.float64),
        # ... and each rear wheel's (0 left, 1 right) run with its last hold_s of readings: a ring buffer of
        # (run time at the sample, candidate), the oldest at window_start
        ("wheel_run_s", np.float64, (2,)),
        ("wheel_window_time_s", np.float64, (2, window_samples)),
        ("wheel_window_value", np.float64, (2, window_samples)),
        ("wheel_window_start", np.int64, (2,)),
        ("wheel_window_len", np.int64, (2,)),
        # the last cycle's internals (FrictionDiagnostics)
        ("utilisation", np.float64),
        ("lower_bound", np.float64),
        ("excess_rad", np.float64),
        ("q_lateral", np.float64),
        ("mu_lateral", np.float64),
        ("slip", np.float64, (2,)),                            # rear slip ratios (RL, RR)
        ("force_per_load", np.float64, (2,)),                  # rear F_x / F_z
        ("mu_wheel", np.float64, (2,)),                        # the rear wheels' candidates after persistence
        ("saturated", np.bool_),
        ("spin_left", np.bool_),
        ("spin_right", np.bool_),
    ])


#: what :func:`friction_step` returns, in this order: the estimates (-), the clocks the properties need (s), the
#: utilisation and its lower bound (-)
FRICTION_OUTPUTS = ("mu_est", "mu_car", "mu_left", "mu_right", "since_saturated_s", "since_raw_s", "utilisation",
                    "lower_bound")
FrictionOutputs = tuple[float, float, float, float, float, float, float, float]


@jit
def friction_outputs(state: np.ndarray) -> FrictionOutputs:
    """The state record's outputs (:data:`FRICTION_OUTPUTS`), Python floats also when interpreted."""
    S = state[0]
    mu_car, mu_left, mu_right = float(S["mu_car"]), float(S["mu_left"]), float(S["mu_right"])
    return (min(mu_car, mu_left, mu_right), mu_car, mu_left, mu_right, float(S["since_saturated_s"]),
            float(S["since_raw_s"]), float(S["utilisation"]), float(S["lower_bound"]))


# ---------------------------------------------------------------------------------------------- the kernel's parts
@jit
def _persistent_run_max(S: np.void, cand: float, dt_s: float, hold_s: float) -> float:
    """The lateral candidate's persistence: NaN until it has been found (finite) in every cycle for ``hold_s``,
    then the highest value of the run (the least severe reading of the evidence); NaN = not found this cycle.

    At a dry road's limit (ramp steer mu 1) the axle test reads for seconds, and a window followed its low readings
    to 0.86: so the run's highest."""
    if not math.isfinite(cand):
        if S["lateral_run_s"] != 0.0:
            S["lateral_run_s"] = 0.0
            S["lateral_run_max"] = -math.inf
        return math.nan
    S["lateral_run_s"] = S["lateral_run_s"] + dt_s
    best = max(S["lateral_run_max"], cand)
    S["lateral_run_max"] = best
    return best if S["lateral_run_s"] >= hold_s - 1e-9 else math.nan


@jit
def _persistent_window_max(S: np.void, wheel: int, cand: float, dt_s: float, hold_s: float) -> float:
    """A rear wheel's (0 left, 1 right) candidate's persistence: NaN until it has been found in every cycle for
    ``hold_s``, then the highest of its readings in the last ``hold_s`` (the samples at run times within hold_s
    + 1e-9 of the newest); NaN = not found this cycle.

    A spin-up's first readings are inflated by the wheel's inertia (1.1 on a 0.3 road) and would hold for the rest of
    the spin: so a window. Its ring buffer (:func:`window_capacity`) holds every sample of a window while the
    periods average at least :data:`MIN_PERIOD_S`; at shorter ones the oldest sample beyond its size goes (the
    window then spans its size's last samples, less than ``hold_s``)."""
    times = S["wheel_window_time_s"][wheel]
    values = S["wheel_window_value"][wheel]
    if not math.isfinite(cand):
        if S["wheel_run_s"][wheel] != 0.0:
            S["wheel_run_s"][wheel] = 0.0
            S["wheel_window_start"][wheel] = 0
            S["wheel_window_len"][wheel] = 0
        return math.nan
    run_s = S["wheel_run_s"][wheel] + dt_s
    S["wheel_run_s"][wheel] = run_s
    size = len(times)
    start = S["wheel_window_start"][wheel]
    n = S["wheel_window_len"][wheel]
    while n > 0 and times[start] < run_s - hold_s - 1e-9:   # the samples older than the window
        start = (start + 1) % size
        n -= 1
    if n == size:                                          # full: the oldest goes
        start = (start + 1) % size
        n -= 1
    newest = (start + n) % size
    times[newest] = run_s
    values[newest] = cand
    n += 1
    S["wheel_window_start"][wheel] = start
    S["wheel_window_len"][wheel] = n
    best = -math.inf
    for k in range(n):
        best = max(best, values[(start + k) % size])
    return best if run_s >= hold_s - 1e-9 else math.nan


@jit
def _rear_wheel_candidate(C: np.void, slip_speed_mps: float, kappa: float, f: float, fy_rear_per_load: float,
                          ay_mps2: float, r_rps: float, vx_mps: float) -> tuple[float, bool]:
    """A rear wheel's slip-curve candidate (NaN: none) and whether it spins, from its slip speed (m/s), slip ratio
    and F_x / F_z ``f`` (method 3 of the design notes); ``fy_rear_per_load`` its share of the rear axle's side
    force per load."""
    if abs(slip_speed_mps) < C["slip_speed_min_mps"] or f * kappa <= 0.0:
        return math.nan, False
    if abs(kappa) >= C["spin_slip"]:
        # spinning: the sliding force, combined with the wheel's share of the rear axle's side force
        f_comb = py_hypot(f, fy_rear_per_load)
        return f_comb / (C["peak_long_per_mu"] * C["sliding_ratio"]), True
    if abs(ay_mps2) < C["min_ay_mps2"] and abs(r_rps * vx_mps) < C["min_ay_mps2"]:
        # the slip-curve inversion holds for pure longitudinal slip only (side slip lowers the slip stiffness
        # through the combined-slip weighting): no lateral acceleration and no yaw (a_y passes through zero in a
        # steering reversal while the tyres still slip sideways)
        q = f / (C["slip_stiffness_per_load"] * kappa)
        if q < C["q_use"]:
            frac = peak_fraction(max(q, 0.0), C["shape_long"])
            if frac > 0.0:
                return abs(f) / (C["peak_long_per_mu"] * frac), False
    return math.nan, False


@jit
def _updated_estimate(C: np.void, S: np.void, mu: float, cand: float, bound: float, k_fall: float, rise: float,
                      dt_s: float) -> float:
    """One estimate's update (4./5. of the design notes): a candidate pulls it down, never below the proven
    lower bound ``bound``; the bound above it pushes it up at most by ``rise``; with no candidate for ``hold_s`` it
    returns to the prior. Within [mu_min, mu_max]."""
    if math.isfinite(cand) and max(cand, bound) < mu:
        mu += k_fall * (max(cand, bound, C["mu_min"]) - mu)
    elif bound > mu:
        mu = min(bound, mu + rise)
    elif S["since_saturated_s"] > C["hold_s"] and mu < S["mu0"]:
        mu = min(S["mu0"], mu + C["return_rate_per_s"] * dt_s)
    limited: float = min(max(mu, C["mu_min"]), C["mu_max"])
    return limited


# ---------------------------------------------------------------------------------------------- the kernel
@jit
def friction_step(
    vehicle: np.ndarray, config: np.ndarray, state: np.ndarray, vx_mps: float, r_rps: float, ax_mps2: float,
    ay_mps2: float, delta_rad: float, w_fl_mps: float, w_fr_mps: float, w_rl_mps: float, w_rr_mps: float,
    t_rl_nm: float, t_rr_nm: float, dt_s: float, limit_evidence: bool,
) -> FrictionOutputs:
    """One cycle of :class:`FrictionEstimator` on its records (in place); returns the outputs
    (:data:`FRICTION_OUTPUTS`).

    ``vehicle``: the car's record (:func:`~tvhil.control.records.vehicle_record`); ``config``: the tuning's
    (:class:`FrictionEstimatorConfig` through :func:`~tvhil.control.records.config_record`); ``state``: the
    estimator's (:func:`friction_state_dtype`). The measurements as :meth:`FrictionEstimator.step` takes them (the
    four wheel speeds FL, FR, RL, RR one by one).
    """
    P = vehicle[0]
    C = config[0]
    S = state[0]
    finite = (math.isfinite(vx_mps) and math.isfinite(r_rps) and math.isfinite(ax_mps2) and math.isfinite(ay_mps2)
              and math.isfinite(delta_rad) and math.isfinite(t_rl_nm) and math.isfinite(t_rr_nm)
              and math.isfinite(w_fl_mps) and math.isfinite(w_fr_mps) and math.isfinite(w_rl_mps)
              and math.isfinite(w_rr_mps))
    if not (dt_s > 0.0) or not finite:  # the estimate holds; the hold timers run
        if dt_s > 0.0:
            S["since_saturated_s"] = S["since_saturated_s"] + dt_s
            S["since_raw_s"] = S["since_raw_s"] + dt_s
        return friction_outputs(state)
    g = P["gravity_mps2"]
    m = P["mass_kg"]
    # ---- filtered measurements
    ax = lowpass_step(S["ax_filter"], ax_mps2, C["filter_tau_s"], dt_s)
    ay = lowpass_step(S["ay_filter"], ay_mps2, C["filter_tau_s"], dt_s)
    r = lowpass_step(S["r_filter"], r_rps, C["filter_tau_s"], dt_s)
    rdot = derivative_step(S["rdot_filter"], r_rps, C["rate_filter_tau_s"], dt_s)
    delta_f = lowpass_step(S["delta_filter"], delta_rad, C["steer_response_tau_s"], dt_s)
    steer_rate = derivative_step(S["steer_rate_filter"], delta_f, 0.0, dt_s)
    vx = vx_mps
    # the rear wheels: slip against the filtered yaw rate's hub speeds, the applied (motor lag) and the road's torque
    W = S["wheels"]
    rear_wheels_step(vehicle, W, C["rate_filter_tau_s"], C["slip_speed_floor_mps"], vx, r, w_rl_mps, w_rr_mps,
                     t_rl_nm, t_rr_nm, dt_s)
    f_aero = 0.5 * P["air_density_kgpm3"] * P["drag_coefficient"] * P["frontal_area_m2"] * vx * abs(vx)
    ax_tyre = ax + f_aero / m
    fz_fl, fz_fr, fz_rl, fz_rr = normal_loads_rec(vehicle, max(vx, 0.0), ax, ay)

    # ---- 1. utilisation lower bound
    a_abs = py_hypot(ax_tyre, ay)
    util = a_abs / g
    # the tyres' peak per unit mu in the direction of |a|: the friction ellipse of the two peaks
    if a_abs > 0.0:
        cx, sy = ax_tyre / a_abs, ay / a_abs
        c_dir = 1.0 / py_hypot(cx / C["peak_long_per_mu"], sy / C["peak_lat_per_mu"])
    else:
        c_dir = C["peak_long_per_mu"]
    lb = max(a_abs - C["accel_margin_mps2"], 0.0) / (g * c_dir)
    S["utilisation"] = util
    S["lower_bound"] = lb

    # ---- 3. (first) rear wheels: slip against the driven torque
    re = P["rolling_radius_m"]
    fy_rear_per_load = abs(m * ay * P["lf_m"] / P["wheelbase_m"]) / max(fz_rl + fz_rr, 1.0)
    half_t = 0.5 * P["track_rear_m"]
    f_rl = W["t_road_lp_nm"][0] / re / max(fz_rl, 1.0)
    f_rr = W["t_road_lp_nm"][1] / re / max(fz_rr, 1.0)
    cand_rl, spin_left = _rear_wheel_candidate(C, W["slip_speed_mps"][0], W["kappa"][0], f_rl, fy_rear_per_load,
                                               ay, r, vx)
    cand_rr, spin_right = _rear_wheel_candidate(C, W["slip_speed_mps"][1], W["kappa"][1], f_rr, fy_rear_per_load,
                                                ay, r, vx)

    # ---- 2. (second) lateral: axle saturation from the beta-free slip-angle difference
    excess = math.nan
    q_lat = math.nan
    mu_lat = math.nan
    q_min = math.inf
    plough = False
    if vx >= C["min_speed_lat_mps"] and abs(ay) >= C["min_ay_mps2"]:
        L = P["wheelbase_m"]
        iz = P["yaw_inertia_kgm2"]
        # the rear drive forces' yaw moment (torque vectoring) M_z = (t_r/2)(F_x,RR - F_x,RL), from the road torque
        # without the wheels' low-pass, in step with a_y and the yaw acceleration beside it (with the low-passed one
        # the LQR's lane change on mu 0.5 no longer converged, 0.87 at the end, and a dry sine with dwell read 0.89)
        mz = half_t * (W["t_road_nm"][1] - W["t_road_nm"][0]) / re
        fyf = (m * ay * P["lr_m"] + iz * rdot - mz) / L
        fyr = (m * ay * P["lf_m"] - iz * rdot + mz) / L
        cf, cr = P["c_alpha_front_npr"], P["c_alpha_rear_npr"]
        d_meas = delta_rad - L * r / vx          # alpha_f - alpha_r, measured (kinematic)
        d_lin = fyf / cf - fyr / cr              # the same with linear tyres
        s = 1.0 if ay > 0.0 else -1.0
        excess = s * (d_meas - d_lin)
        fzf, fzr = fz_fl + fz_fr, fz_rl + fz_rr
        f_axle = math.nan                        # the saturating axle's |F| / F_z
        if excess > C["min_excess_rad"]:
            # front saturating, rear taken as linear: alpha_f = d_meas + F_yr / C_r
            alpha = s * (d_meas + fyr / cr)
            lin = cf * alpha
            q_lat = s * fyf / lin if lin > 0.0 else 0.0
            f_axle = abs(fyf) / max(fzf, 1.0)
        elif excess < -C["min_excess_rad"]:
            # rear saturating, front linear: alpha_r = F_yf / C_f - d_meas; combined with the drive force
            alpha = s * (fyf / cf - d_meas)
            lin = cr * alpha
            q_lat = s * fyr / lin if lin > 0.0 else 0.0
            fxr = (W["t_applied_nm"][0] + W["t_applied_nm"][1]) / P["rolling_radius_m"]
            f_axle = py_hypot(fyr, fxr) / max(fzr, 1.0)
        if math.isfinite(q_lat):
            q_min = q_lat
        if math.isfinite(q_lat) and q_lat < C["q_use"]:
            frac = peak_fraction(max(q_lat, 0.0), C["shape_lat"])
            if frac > 0.0:
                mu_lat = f_axle / (C["peak_lat_per_mu"] * frac)
        # the car below the steady state the driver steers for (both axles saturated together, e.g. a neutral car
        # under torque vectoring): q = a_y / a_y,lin(delta_f)
        ay_lin = vx * steady_state_yaw_gain_rec(vehicle, vx) * delta_f
        q_ss = ay / ay_lin if ay * ay_lin > 0.0 else math.nan
        plough = (math.isfinite(q_ss) and q_ss < C["q_plough"]
                  and abs(steer_rate) <= C["plough_max_steer_rate_radps"])
        if math.isfinite(q_ss) and q_ss < C["q_use_car"]:
            q_min = min(q_min, q_ss)
            frac = peak_fraction(q_ss, C["shape_lat"])
            if frac > 0.0:
                cand_ss = util / (C["peak_lat_per_mu"] * frac)
                mu_lat = cand_ss if not math.isfinite(mu_lat) else min(mu_lat, cand_ss)

    # persistence: a slip-curve candidate counts only after it held for its time, as its highest reading (the run's
    # for the lateral ones, the last wheel_persist_s for a wheel's); the raw evidence says at once that the tyres are near
    # their limit (saturated_recently)
    raw = (math.isfinite(mu_lat) and q_min < C["q_strong"]) or spin_left or spin_right
    mu_lat = _persistent_run_max(S, mu_lat, dt_s, C["lateral_persist_s"])
    # a spin too (wheel_persist_s): traction control's torque pulses at walking pace wind the carcass up to a
    # kinematic slip of 0.3-0.7 for < 0.1 s while the patch slips 0.1-0.25, and read as a spin at a low force
    cand_rl = _persistent_window_max(S, 0, cand_rl, dt_s, C["wheel_persist_s"])
    cand_rr = _persistent_window_max(S, 1, cand_rr, dt_s, C["wheel_persist_s"])
    # the envelope: outside it the tyres deliver about their peak; so does a car that has ploughed for the
    # persistence time
    S["plough_s"] = S["plough_s"] + dt_s if plough else 0.0
    if (limit_evidence or S["plough_s"] >= C["lateral_persist_s"]) and vx >= C["min_speed_lat_mps"]:
        cand_env = util / (c_dir * C["limit_fraction"])
        mu_lat = cand_env if not math.isfinite(mu_lat) else min(mu_lat, cand_env)
    # ---- 4./5. update
    saturated = math.isfinite(mu_lat) or math.isfinite(cand_rl) or math.isfinite(cand_rr)
    S["since_saturated_s"] = 0.0 if saturated else S["since_saturated_s"] + dt_s
    S["since_raw_s"] = 0.0 if (raw or saturated) else S["since_raw_s"] + dt_s
    k_fall = 1.0 - math.exp(-dt_s / C["fall_tau_s"])
    rise = C["rise_rate_per_s"] * dt_s
    # the car's estimate: lateral candidate, and a spinning axle's mean (both rear wheels)
    car_cand = mu_lat
    if spin_left and spin_right and math.isfinite(cand_rl) and math.isfinite(cand_rr):
        axle = 0.5 * (cand_rl + cand_rr)
        car_cand = min(car_cand, axle) if math.isfinite(car_cand) else axle
    S["mu_car"] = _updated_estimate(C, S, S["mu_car"], car_cand, lb, k_fall, rise, dt_s)
    # the sides: their own wheel's candidate; their lower bound is their own force (a side's share of |a| is not
    # known on split mu)
    S["mu_left"] = _updated_estimate(C, S, S["mu_left"], cand_rl, abs(f_rl) / C["peak_long_per_mu"], k_fall, rise,
                                     dt_s)
    S["mu_right"] = _updated_estimate(C, S, S["mu_right"], cand_rr, abs(f_rr) / C["peak_long_per_mu"], k_fall,
                                      rise, dt_s)

    S["excess_rad"] = excess
    S["q_lateral"] = q_lat
    S["mu_lateral"] = mu_lat
    S["slip"][0] = W["kappa"][0]
    S["slip"][1] = W["kappa"][1]
    S["force_per_load"][0] = f_rl
    S["force_per_load"][1] = f_rr
    S["mu_wheel"][0] = cand_rl
    S["mu_wheel"][1] = cand_rr
    S["saturated"] = saturated
    S["spin_left"] = spin_left
    S["spin_right"] = spin_right
    return friction_outputs(state)


# ---------------------------------------------------------------------------------------------- the class
class FrictionEstimator:
    """Tyre-road friction estimate from the measured motion (see the design notes).

    Args:
        params: the controller's vehicle parameters (mass, geometry, C_alpha, wheels, motor lag).
        config: tuning (default: :class:`FrictionEstimatorConfig`).
        mu0: the prior, the configured dry-road friction, -.
    """

    def __init__(self, params: VehicleParams, config: FrictionEstimatorConfig | None = None, mu0: float = 1.0) -> None:
        self._params = params
        self._config = config if config is not None else FrictionEstimatorConfig()
        self._vehicle = vehicle_record(params)
        self._tuning = config_record(self.config)
        dtype = friction_state_dtype(window_capacity(self.config.wheel_persist_s))
        self._state = state_record(dtype)
        self._s = self._state[0]   # a view of the record, for the Python side
        self._diag: FrictionDiagnostics | None = None
        # compile (or load the cached machine code) now, on a scratch record, not in the first control cycle
        friction_step(self._vehicle, self._tuning, state_record(dtype), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                      0.0, 0.0, 0.01, False)
        self.reset(mu0)

    @property
    def params(self) -> VehicleParams:
        """The car's parameters. Fixed at construction: the compiled step reads their record."""
        return self._params

    @property
    def config(self) -> FrictionEstimatorConfig:
        """The tuning. Fixed at construction: the compiled step reads its record and the state is sized from it
        (build a new estimator to change it)."""
        return self._config

    # ------------------------------------------------------------------ state
    @property
    def mu0(self) -> float:
        """The prior, -."""
        return float(self._s["mu0"])

    @mu0.setter
    def mu0(self, value: float) -> None:
        self._s["mu0"] = value

    def reset(self, mu0: float | None = None) -> None:
        """Forget everything; start every estimate at the prior ``mu0`` (default: the last prior), -."""
        c = self.config
        if mu0 is not None:
            if not (math.isfinite(mu0) and mu0 > 0.0):
                raise ValueError(f"friction prior mu0 = {mu0!r} must be finite and > 0")
            self.mu0 = min(max(mu0, c.mu_min), c.mu_max)
        S = self._s
        for name in ("ax_filter", "ay_filter", "r_filter", "delta_filter", "rdot_filter", "steer_rate_filter"):
            filter_reset(S[name])
        reset_rear_wheels(S["wheels"])
        S["mu_car"] = S["mu_left"] = S["mu_right"] = S["mu0"]
        S["since_saturated_s"] = S["since_raw_s"] = math.inf
        S["plough_s"] = 0.0
        S["lateral_run_s"], S["lateral_run_max"] = 0.0, -math.inf
        for name in ("wheel_run_s", "wheel_window_time_s", "wheel_window_value", "wheel_window_start",
                     "wheel_window_len"):
            S[name] = 0
        # the internals before the first cycle: FrictionDiagnostics' defaults at the prior
        S["utilisation"] = S["lower_bound"] = 0.0
        S["excess_rad"] = S["q_lateral"] = S["mu_lateral"] = math.nan
        S["slip"] = S["force_per_load"] = 0.0
        S["mu_wheel"] = math.nan
        S["saturated"] = S["spin_left"] = S["spin_right"] = False
        self._take(friction_outputs(self._state))
        self._diag = None

    def _take(self, outputs: FrictionOutputs) -> None:
        """Keep the kernel's outputs (:data:`FRICTION_OUTPUTS`) for the properties."""
        (self._mu_est, self._mu_car, self._mu_left, self._mu_right, self._since_saturated_s, self._since_raw_s,
         self._utilisation, self._lower_bound) = outputs

    # ------------------------------------------------------------------ outputs
    @property
    def mu_est(self) -> float:
        """The friction estimate the controller should use: the lower of the car's and the two sides', -."""
        return self._mu_est

    @property
    def mu_left(self) -> float:
        """Left side's estimate (the car's estimate capped by the left rear wheel's own), -."""
        return min(self._mu_car, self._mu_left)

    @property
    def mu_right(self) -> float:
        """Right side's estimate (the car's estimate capped by the right rear wheel's own), -."""
        return min(self._mu_car, self._mu_right)

    @property
    def saturated_recently(self) -> bool:
        """A persistent candidate, a strong slip-curve reading (``q_strong``) or a spinning wheel within the last
        ``saturated_window_s``: the tyres are at or near their limit."""
        return self._since_raw_s <= self.config.saturated_window_s

    @property
    def utilisation(self) -> float:
        """Friction in use, |a|/g of the tyre forces (filtered, before the margin), -."""
        return self._utilisation

    @property
    def confidence(self) -> float:
        """How excited the estimate is, 0..1: 1 while the tyres are saturated, decaying with ``confidence_tau_s``
        after; at least the lower bound over the estimate (the share of the estimate the car has proven); 0 when the
        car never came near the limit (the estimate is then only the prior)."""
        c = self.config
        since = self._since_saturated_s
        sat = math.exp(-since / c.confidence_tau_s) if math.isfinite(since) else 0.0
        proven = min(max(self._lower_bound / self._mu_est, 0.0), 1.0)
        return max(sat, proven)

    @property
    def diagnostics(self) -> FrictionDiagnostics:
        """The last cycle's internals (built from the state record when asked for, once per cycle)."""
        if self._diag is None:
            S = self._s
            self._diag = FrictionDiagnostics(
                utilisation=float(S["utilisation"]), lower_bound=float(S["lower_bound"]),
                excess_rad=float(S["excess_rad"]), q_lateral=float(S["q_lateral"]),
                mu_lateral=float(S["mu_lateral"]), slip_rl=float(S["slip"][0]), slip_rr=float(S["slip"][1]),
                f_rl=float(S["force_per_load"][0]), f_rr=float(S["force_per_load"][1]),
                mu_rl=float(S["mu_wheel"][0]), mu_rr=float(S["mu_wheel"][1]), saturated=bool(S["saturated"]),
                spin_left=bool(S["spin_left"]), spin_right=bool(S["spin_right"]),
                mu_car=float(S["mu_car"]), mu_left=float(S["mu_left"]), mu_right=float(S["mu_right"]),
            )
        return self._diag

    # ------------------------------------------------------------------ the step
    def step(
        self,
        vx_mps: float,
        r_rps: float,
        ax_mps2: float,
        ay_mps2: float,
        delta_rad: float,
        wheel_speeds_mps: tuple[float, float, float, float],
        t_rl_nm: float,
        t_rr_nm: float,
        dt_s: float,
        limit_evidence: bool = False,
    ) -> float:
        """One cycle; returns ``mu_est`` (-).

        Args:
            vx_mps: vehicle speed (the undriven front wheels' mean), m/s.
            r_rps: yaw rate, rad/s, positive left.
            ax_mps2 / ay_mps2: IMU accelerations, m/s^2.
            delta_rad: road-wheel angle (steering-wheel angle / steering ratio), rad.
            wheel_speeds_mps: FL, FR, RL, RR circumferential speeds, m/s.
            t_rl_nm / t_rr_nm: the rear torques commanded last cycle (applied over the period just measured),
                N m at the wheel.
            dt_s: time since the previous call, s (> 0).
            limit_evidence: the car is outside its stability envelope (:mod:`tvhil.control.envelope`) or the
                sideslip observer has seen it slide out of a held turn (``SideslipObserver.sliding_out``): the tyres
                are at their limit, so the utilisation is a candidate (``limit_fraction``).

        A non-finite input skips the cycle (the estimate holds; the hold timer runs).
        """
        w_fl, w_fr, w_rl, w_rr = wheel_speeds_mps
        self._diag = None
        self._take(friction_step(self._vehicle, self._tuning, self._state, vx_mps, r_rps, ax_mps2, ay_mps2, delta_rad,
                                 w_fl, w_fr, w_rl, w_rr, t_rl_nm, t_rr_nm, dt_s, bool(limit_evidence)))
        return self._mu_est
