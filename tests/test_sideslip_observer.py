"""Sideslip observer (tvhil/control/sideslip.py) on the Magic Formula car with the production sensor errors (issue 17,
item 3): fed each 10 ms cycle from the same measured inputs as the controller that drives the car, compared with the
plant's true sideslip at the time the inputs are sampled.

The driving controller runs with its online estimates off (``[estimation]``: friction, sideslip observer, envelope;
on by default since issue 17): it keeps assuming mu 1.0, so on a low-mu road it slides as the issue's case asks,
and its status vy is the lateral Kalman filter's alone, the observer's model input and the figure it is compared
with (with the estimates on, the status vy is the controller's own observer and the LQR no longer slides: sine with
dwell on mu 0.3 peaks at 0.8 deg). Traction control (``estimation.traction``, on by default) stays on, its slip
bounds from the assumed mu 1.0: it changes how the LQR slides (the figures below are with it; with it off they are
those measured before it, e.g. LQR sine with dwell on mu 0.3: 0.74 / 1.84 deg, the car past 80 deg).

Alignment: ``tvhil.lab.batch.simulate`` records a trace row at the *end* of each control cycle (row k: t = (k + 1) dt), the
controller's inputs of cycle i are sampled at t_i = i dt; so the truth for cycle i is row i - 1 (checked below).
Errors are counted over the cycles with a true vx > 3 m/s (as the issue's target). Deterministic: the sensor noise
is seeded by the vehicle file.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tvhil.control.config import load_controller_config
from tvhil.control.sideslip import SideslipObserver, SideslipObserverConfig
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput, VehicleInputs

pytest.importorskip("tvhil.lab.batch", reason="the simulated car (sim/) is not available")

DT = 0.01
#: the controller that does not know the road: no online estimates, its vy the Kalman filter's
ESTIMATES_OFF = {"estimation.friction": False, "estimation.sideslip_observer": False, "estimation.envelope": False}


class _Observed:
    """Drives the car with ``inner`` (the LQR, or the TV controller with its switch off: the passive equal split
    with the Kalman filter still running) and runs the observer on the same inputs each cycle."""

    def __init__(self, params: VehicleParams, inner: object, passive: bool) -> None:
        self.params = params
        self.inner = inner
        self.passive = passive
        self.name = "observed"
        self.obs = SideslipObserver(params)
        self.rows: list[tuple[float, float, float, float]] = []

    def reset(self) -> None:
        self.inner.reset()  # type: ignore[attr-defined]
        self.obs.reset()
        self.rows = []

    def step(self, u: VehicleInputs) -> ControllerOutput:
        out: ControllerOutput = self.inner.step(dataclasses.replace(u, tv_enable=False) if self.passive else u)  # type: ignore[attr-defined]
        vy_kf = out.status.vy_est_mps
        delta = u.steer_wheel_rad / self.params.steering_ratio
        self.obs.step(u.vx_mps, u.yaw_rate_rps, u.ay_mps2, u.ax_mps2, delta, vy_kf, 1.0, DT)
        beta_kf = math.atan2(vy_kf, u.vx_mps) if u.vx_mps > 0.0 else 0.0
        self.rows.append((u.t_s, self.obs.beta_rad, beta_kf, self.obs.nonlinearity))
        return out


def _errors(params: VehicleParams, maneuver: str, kmh: float, mu: str, ctrl: str) -> dict[str, float]:
    """RMS and peak sideslip errors, deg, of the observer and of the Kalman filter."""
    from tvhil.lab.batch import simulate
    from sim.schedule import RoadFriction
    from tvhil.control.controller import TorqueVectoringController

    cfg = load_controller_config(overrides=ESTIMATES_OFF)
    w = _Observed(params, TorqueVectoringController(params, cfg, mu=1.0), passive=(ctrl == "off"))
    res = simulate(params, maneuver, kmh / 3.6, w, mu=RoadFriction.parse(mu, "mu"), record_every=10)
    tr = res.trace
    rows = np.array(w.rows)
    t_in = rows[:, 0]
    n = min(len(rows) - 1, len(tr["t_s"]))
    truth_t = np.asarray(tr["t_s"])[:n]
    assert np.allclose(truth_t, t_in[1:n + 1], atol=1e-9)  # row i-1 is the state at cycle i's sampling time
    beta = np.asarray(tr["beta_rad"])[:n]
    ok = np.asarray(tr["vx_mps"])[:n] > 3.0
    e_obs = np.degrees(rows[1:n + 1, 1] - beta)[ok]
    e_kf = np.degrees(rows[1:n + 1, 2] - beta)[ok]
    assert np.all(np.isfinite(rows[:, 1]))
    return {
        "rms": float(np.sqrt(np.mean(e_obs**2))), "peak": float(np.max(np.abs(e_obs))),
        "kf_rms": float(np.sqrt(np.mean(e_kf**2))), "kf_peak": float(np.max(np.abs(e_kf))),
        "true_peak": float(np.degrees(np.max(np.abs(beta[ok])))),
    }


@pytest.mark.parametrize("ctrl", ["off", "lqr"])
def test_sine_with_dwell_on_a_road_the_controller_does_not_know(params: VehicleParams, ctrl: str) -> None:
    """Issue 17's target: sine with dwell at 80 km/h on mu 0.3, the controller (and its Kalman filter) assuming
    mu 1.0, default sensor errors: < 1.5 deg RMS and < 3 deg peak. Measured: passive 0.06 / 0.11 (the car peaks at
    26 deg), LQR 0.31 / 0.91 (it spins to 65 deg; 1.11 / 2.52 before the model-error indicator); the Kalman filter
    10.8 / 25.0 and 32.5 / 64.8."""
    e = _errors(params, "sine-with-dwell", 80, "0.3", ctrl)
    assert e["true_peak"] > 20.0  # a real slide
    assert e["rms"] < 1.5 and e["peak"] < 3.0, e


@pytest.mark.parametrize("maneuver,kmh,ctrl", [
    ("step-steer", 100, "off"), ("step-steer", 100, "lqr"),
    ("double-lane-change", 80, "off"), ("double-lane-change", 80, "lqr"),
])
def test_linear_range_is_no_worse_than_the_kalman_filter(params: VehicleParams, maneuver: str, kmh: float, ctrl: str) -> None:
    """Dry road (mu 1, as assumed): <= 0.5 deg RMS (the issue's bound) and within 0.02 deg of the Kalman filter's
    RMS (measured: 0.07 / 0.17 / 0.06 / 0.03 against the filter's 0.07 / 0.22 / 0.10 / 0.15)."""
    e = _errors(params, maneuver, kmh, "1.0", ctrl)
    assert e["rms"] <= 0.5, e
    assert e["rms"] <= e["kf_rms"] + 0.02, e


@pytest.mark.parametrize("maneuver,mu,ctrl,rms_max", [
    ("sine-with-dwell", "1.0", "off", 1.0), ("sine-with-dwell", "1.0", "lqr", 0.5),
    ("sine-with-dwell", "0.5", "off", 1.5), ("sine-with-dwell", "0.5", "lqr", 1.5),
    ("ramp-steer", "1.0", "off", 1.5), ("ramp-steer", "1.0", "lqr", 1.5),
    ("ramp-steer", "0.5", "off", 1.5), ("ramp-steer", "0.5", "lqr", 3.0),
    ("sine-with-dwell", "0:1.0,2.5:1.0,2.51:0.3", "off", 1.0), ("sine-with-dwell", "0:1.0,2.5:1.0,2.51:0.3", "lqr", 1.0),
    ("sine-with-dwell", "0.3/1.0", "off", 1.0), ("sine-with-dwell", "0.3/1.0", "lqr", 1.0),
])
def test_reported_cases(params: VehicleParams, maneuver: str, mu: str, ctrl: str, rms_max: float) -> None:
    """The issue's other cases at 80 km/h (measured RMS / peak, deg, observer vs Kalman filter):
    sine with dwell mu 1: 0.09/0.18 vs 22.9/52.8 passive, 0.09/0.22 vs 1.00/2.28 LQR; mu 0.5: 0.12/0.49 vs
    28.1/67.5, 0.13/0.34 vs 12.9/23.8; ramp mu 1: 1.08/1.66 vs 1.20/1.69, 1.47/2.12 vs 1.75/2.99; ramp mu 0.5:
    1.28/1.89 vs 2.85/4.95, 1.44/2.81 vs 34.1/79.7 (2.58/6.10 before the model-error indicator); mu step 1.0 -> 0.3
    at 2.5 s (a step over 10 ms; 0.29/1.07 vs 32.1/83.1 and 0.23/0.84 vs 29.9/68.6 on the ramp it was before 2026-12-25):
    0.31/1.09 vs 31.0/82.9, 0.06/0.17 vs 20.5/48.0; split mu 0.3/1.0: 0.25/0.86 vs 31.3/81.2, 0.09/0.21
    vs 10.1/17.1.
    Bounds: the measured figure rounded up, and never worse than the filter."""
    e = _errors(params, maneuver, 80, mu, ctrl)
    assert e["rms"] <= rms_max, e
    assert e["rms"] <= e["kf_rms"], e


@pytest.mark.parametrize("ctrl", ["off", "lqr"])
def test_adverse_gyro_offset(params: VehicleParams, ctrl: str) -> None:
    """The default offsets (a_y +0.1 m/s^2, gyro +0.3 deg/s) nearly cancel in a_y - r vx at 80 km/h (drift
    -0.015 m/s^2), which would flatter an integrator: with the gyro offset reversed they add (0.22 m/s^2) and the
    target still holds: measured 0.32 / 0.59 deg passive, 0.88 / 2.02 deg LQR (the car to 67.5 deg; 1.69 / 3.61
    before the model-error indicator let the slide's kinematics past the drift correction)."""
    sp = params.sensors
    assert sp is not None
    adverse = dataclasses.replace(params, sensors=dataclasses.replace(sp, yaw_rate=dataclasses.replace(sp.yaw_rate, bias=-abs(sp.yaw_rate.bias))))
    e = _errors(adverse, "sine-with-dwell", 80, "0.3", ctrl)
    assert e["rms"] < 1.5 and e["peak"] < 3.0, e


# ------------------------------------------------------------------------------------------------ unit behaviour
def test_low_speed_holds_the_kinematic_value(params: VehicleParams) -> None:
    ob = SideslipObserver(params)
    vy = ob.step(2.0, 0.3, 0.5, 0.0, 0.1, 5.0, 1.0, DT)
    assert vy == pytest.approx(2.0 * params.lr_m / params.wheelbase_m * math.tan(0.1))
    assert ob.low_speed and ob.nonlinearity == 0.0


def test_straight_driving_learns_the_drift_and_follows_the_model(params: VehicleParams) -> None:
    """Straight at 25 m/s with a_y reading 0.2 m/s^2 and the gyro 0: the drift is learned, vy stays at the model."""
    ob = SideslipObserver(params)
    for _ in range(300):
        ob.step(25.0, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0, DT)
    assert ob.straight
    assert ob.drift_mps2 == pytest.approx(0.2, abs=0.01)
    assert abs(ob.vy_mps) < 0.01


def test_a_slide_is_integrated_not_dragged_to_the_model(params: VehicleParams) -> None:
    """A lateral acceleration the linear model cannot explain (full steer, little a_y, big yaw rate): lambda goes to
    1 and vy follows the kinematics, the model (stuck at 0) pulls at most max_correction_nl_mps2."""
    cfg = SideslipObserverConfig()
    ob = SideslipObserver(params, cfg)
    for _ in range(100):
        ob.step(20.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, DT)
    vy_kin = 0.0
    for _ in range(100):
        ob.step(20.0, 0.6, 2.0, 0.0, 0.1, 0.0, 1.0, DT)
        vy_kin += (2.0 - 0.6 * 20.0) * DT
    assert ob.nonlinearity == 1.0
    assert abs(ob.vy_mps - vy_kin) < 1.0 * cfg.max_correction_nl_mps2 + 0.5  # vx drifts with r vy: the bound's 0.5
    assert ob.vy_mps < -7.0


def test_everything_is_finite_for_any_input(params: VehicleParams) -> None:
    rng = np.random.default_rng(0)
    ob = SideslipObserver(params)
    specials = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e300, 1e-300]
    for k in range(5000):
        if k % 7 == 0:
            args = [float(rng.choice(specials)) for _ in range(8)]
        else:
            args = [float(x) for x in rng.normal(0.0, [30.0, 1.0, 10.0, 10.0, 0.3, 5.0, 0.5, 0.01])]
        mu = None if k % 3 else float(rng.choice([0.3, 1.0, math.nan, 0.0, -1.0]))
        vy = ob.step(*args, mu_est=mu)
        assert math.isfinite(vy) and math.isfinite(ob.beta_rad) and math.isfinite(ob.vx_mps)
        assert math.isfinite(ob.beta_dot_rps) and math.isfinite(ob.drift_correction_mps)
        assert 0.0 <= ob.nonlinearity <= 1.0


def test_sideways_slide_and_reversal_keep_integrating(params: VehicleParams) -> None:
    """A car spinning with its wheels reading 0 (vx through zero, backwards): no low-speed hold while |(vx, vy)| is
    large; beta passes 90 deg."""
    ob = SideslipObserver(params)
    for _ in range(50):
        ob.step(20.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, DT)
    for _ in range(200):  # yawing at 1 rad/s with no lateral force: the velocity vector stays put, the body turns
        ob.step(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, DT)
    assert not ob.low_speed
    assert math.hypot(ob.vx_mps, ob.vy_mps) == pytest.approx(20.0, rel=0.05)
    assert ob.vx_mps < 0.0 and abs(ob.beta_rad) > math.pi / 2


@pytest.mark.parametrize("indicator", [True, False])
def test_a_slow_steady_slide_at_low_speed_is_seen(params: VehicleParams, indicator: bool) -> None:
    """40 km/h, a steady turn whose yaw rate is what the steering asks (so the yaw-rate test reads nothing) but
    0.5 m/s^2 more than the lateral acceleration carries: kinematically vy falls by 0.5 m/s per second (beta by
    2.6 deg/s), while the model's vy stays at its steady value. The rate tests see only 0.5 m/s^2, below their
    thresholds; the model-error indicator integrates it (after the 1 s window 0.32 m/s = 1.6 deg, lambda rising),
    and within 3 s the estimate has taken at least half of the 1.5 m/s the kinematics say (the torque-vectored
    ramp steer at 40 km/h: both axles saturating together, the yaw rate held on its reference). Without the
    indicator (its thresholds out of reach) the estimate stays within 0.1 m/s of the model."""
    cfg = SideslipObserverConfig() if indicator else SideslipObserverConfig(model_error_lo_rad=1.0, model_error_hi_rad=1.5)
    ob = SideslipObserver(params, cfg)
    v, r = 40.0 / 3.6, 0.4
    delta = r * (params.wheelbase_m + params.understeer_gradient * v * v) / v
    vy_model = 0.3
    for _ in range(100):  # settle in the turn, no slide
        ob.step(v, r, r * v, 0.0, delta, vy_model, 1.0, DT)
    vy0 = ob.vy_mps
    for _ in range(300):
        ob.step(v, r, r * v - 0.5, 0.0, delta, vy_model, 1.0, DT)
    moved = vy0 - ob.vy_mps
    if indicator:
        assert moved >= 0.75 and ob.nonlinearity > 0.5, (moved, ob.indicators)
    else:
        assert abs(ob.vy_mps - vy_model) < 0.1, (moved, ob.indicators)


def _slide_from_a_steady_turn(ob: SideslipObserver, params: VehicleParams, v: float, r: float, slide_mps2: float,
                              steps: int) -> tuple[float, bool]:
    """1 s of a steady turn at ``v`` m/s and ``r`` rad/s whose model vy is 0.3 m/s, then ``steps`` cycles whose
    lateral acceleration is ``slide_mps2`` below r v (kinematically vy falls by that per second, the model's vy stays
    put); returns how far the estimate moved, m/s, and whether ``sliding`` was ever set."""
    delta = r * (params.wheelbase_m + params.understeer_gradient * v * v) / v
    for _ in range(100):
        ob.step(v, r, r * v, 0.0, delta, 0.3, 1.0, DT)
    vy0 = ob.vy_mps
    seen = False
    for _ in range(steps):
        ob.step(v, r, r * v - slide_mps2, 0.0, delta, 0.3, 1.0, DT)
        seen = seen or ob.sliding
    return vy0 - ob.vy_mps, seen


@pytest.mark.parametrize("thresholds", ["shipped", "before"])
def test_a_slow_steady_slide_at_high_speed_is_seen(params: VehicleParams, thresholds: str) -> None:
    """90 km/h, a turn at 0.2 rad/s sliding at 0.6 m/s^2 (1.4 deg/s of sideslip: the step steer on mu 0.5 with the
    heavy car on soft tyres, whose true sideslip reached 7.9 deg): the leaky 1 s window holds 1.4 deg of model error,
    above the shipped 0.75 deg ramp start; in 4 s the estimate takes at least a third of the 2.4 m/s the kinematics
    say. With the thresholds before (1.5 / 3.0 deg) the window never reached the ramp and the estimate moved under
    0.1 m/s."""
    cfg = SideslipObserverConfig() if thresholds == "shipped" else SideslipObserverConfig(
        model_error_lo_rad=math.radians(1.5), model_error_hi_rad=math.radians(3.0), model_error_floor_mps=0.0)
    moved, seen = _slide_from_a_steady_turn(SideslipObserver(params, cfg), params, 25.0, 0.2, 0.6, 400)
    if thresholds == "shipped":
        assert moved >= 0.8 and seen, moved
    else:
        assert moved < 0.1 and not seen, moved


@pytest.mark.parametrize("floor_mps", [0.15, 0.0])
def test_an_accelerometer_offset_is_no_slide_at_low_speed(params: VehicleParams, floor_mps: float) -> None:
    """20 km/h, a turn with an unlearned 0.1 m/s^2 lateral-accelerometer offset (what drift learning leaves at
    worst): the window holds 0.1 m/s, 1.0 deg as an angle at this speed, above the 0.75 deg ramp start; the
    0.15 m/s floor keeps it from reading a slide (which the friction estimate would take as limit evidence).
    Without the floor it does."""
    cfg = SideslipObserverConfig(model_error_floor_mps=floor_mps)
    _, seen = _slide_from_a_steady_turn(SideslipObserver(params, cfg), params, 20.0 / 3.6, 0.3, 0.1, 400)
    assert seen is (floor_mps == 0.0)


@pytest.mark.parametrize("case", ["held", "steering", "reversed", "weak"])
def test_a_slide_is_limit_evidence_only_in_a_held_turn(params: VehicleParams, case: str) -> None:
    """The slow slide above (outward: vy falling in a left turn): after the persistence time it is evidence that the
    tyres are at their limit (sliding_out) only while the driver holds the wheel, the slide points out of the turn
    the car is in and that turn carries at least slide_min_ay_mps2; ``sliding`` (the indicator alone) says so in
    every variant."""
    ob = SideslipObserver(params)
    v, r = 40.0 / 3.6, 0.4
    delta = r * (params.wheelbase_m + params.understeer_gradient * v * v) / v
    for _ in range(100):
        ob.step(v, r, r * v, 0.0, delta, 0.3, 1.0, DT)
    flags = []
    for k in range(300):
        # steering: a triangle at 0.5 rad/s at the wheel (400 deg/s at the steering wheel), 0.05 rad peak to peak
        d = delta + (0.5 * DT * abs((k % 20) - 10) - 0.025 if case == "steering" else 0.0)
        if case == "reversed":   # the same kinematic slide rate (-0.5 m/s^2), the lateral acceleration pointing right
            ob.step(v, 0.0, -0.5, 0.0, delta, 0.3, 1.0, DT)
        elif case == "weak":     # a turn carrying 0.6 m/s^2 only
            ob.step(v, 0.1, 0.1 * v - 0.5, 0.0, delta / 4.0, 0.3, 1.0, DT)
        else:
            ob.step(v, r, r * v - 0.5, 0.0, d, 0.3, 1.0, DT)
        flags.append((ob.sliding, ob.sliding_out))
    assert any(s for s, _ in flags)
    share_out = sum(o for _, o in flags) / len(flags)
    # (the low-passed steering rate passes through zero at the triangle's corners for a cycle or two)
    assert share_out > 0.5 if case == "held" else share_out < (0.2 if case == "steering" else 1e-9), share_out


def test_a_non_finite_input_holds_the_state_for_one_cycle(params: VehicleParams) -> None:
    """A NaN measurement (or dt <= 0) returns the last estimate and changes nothing: ``held`` says so for that cycle;
    the next finite cycle continues as if the held one had not happened."""
    ob, ref = SideslipObserver(params), SideslipObserver(params)
    for k in range(60):
        args = (20.0, 0.2, 4.0, 0.1, 0.03, 0.2 + 0.001 * k, 1.0, DT)
        ob.step(*args, mu_est=0.8)
        ref.step(*args, mu_est=0.8)
    before = (ob.vy_mps, ob.vx_mps, ob.nonlinearity, ob.indicators, ob.model_error_mps, ob.drift_mps2)
    for bad in ((math.nan, 0.2, 4.0, 0.1, 0.03, 0.2, 1.0, DT), (20.0, 0.2, 4.0, 0.1, 0.03, 0.2, 1.0, 0.0),
                (20.0, 0.2, 4.0, 0.1, 0.03, 0.2, math.inf, DT)):
        assert ob.step(*bad) == before[0]
        assert ob.held
        assert (ob.vy_mps, ob.vx_mps, ob.nonlinearity, ob.indicators, ob.model_error_mps, ob.drift_mps2) == before
    args = (20.0, 0.2, 4.0, 0.1, 0.03, 0.3, 1.0, DT)
    assert ob.step(*args, mu_est=0.8) == ref.step(*args, mu_est=0.8)
    assert not ob.held and ob.indicators == ref.indicators


def test_outputs_are_python_numbers(params: VehicleParams) -> None:
    """The estimates and flags are plain floats and bools (the state is a numpy record underneath)."""
    ob = SideslipObserver(params)
    assert type(ob.step(20.0, 0.2, 4.0, 0.1, 0.03, 0.2, 1.0, DT, mu_est=0.5)) is float
    for name in ("vy_mps", "vx_mps", "beta_rad", "beta_dot_rps", "drift_correction_mps", "drift_mps2", "nonlinearity",
                 "model_error_mps", "ay_residual_mps2"):
        assert type(getattr(ob, name)) is float, name
    for name in ("sliding", "sliding_out", "straight", "low_speed", "held"):
        assert type(getattr(ob, name)) is bool, name
    assert all(type(x) is float for x in ob.indicators)


def test_a_new_config_takes_effect(params: VehicleParams) -> None:
    """Assigning ``config`` changes what the next step uses (the step reads the tuning's record)."""
    ob = SideslipObserver(params)
    ob.config = SideslipObserverConfig(min_speed_mps=30.0)
    ob.step(20.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, DT)
    assert ob.low_speed
