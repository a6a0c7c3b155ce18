"""Lateral Kalman filter (linear model, exact ZOH) and the speed cross-check; against the linear model with seeded
noise and against the nonlinear plant (sim/plant.py)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tests.doubles import ESTIMATES_OFF
from tvhil.control.config import load_controller_config
from tvhil.control.estimator import (
    KalmanNoise,
    LateralKalmanFilter,
    estimate_speed,
    front_wheel_speed,
    model_coefficients,
    zoh_2x2,
)
from tvhil.control.loads import normal_loads
from tvhil.control.linear import discretize, linearize
from tvhil.config.vehicle import VehicleParams


def _noise() -> KalmanNoise:
    e = load_controller_config().estimator
    return KalmanNoise(e.q_vy_m2ps3, e.q_r_rad2ps3, e.yaw_rate_std_rps, e.ay_std_mps2, e.vy0_std_mps, e.r0_std_rps)


@pytest.mark.parametrize("dt", [0.01, 0.001, 0.05])
@pytest.mark.parametrize("vx", [2.0, 3.0, 10.0, 30.0, 60.0])
def test_float_zoh_equals_linear_discretize(params: VehicleParams, vx: float, dt: float) -> None:
    a11, a12, a21, a22, b2, e1, e2 = model_coefficients(params, vx)
    lin = linearize(params, vx)
    assert np.allclose([[a11, a12], [a21, a22]], lin.A, rtol=1e-14)
    (d11, d12, d21, d22), (g11, g12, g21, g22) = zoh_2x2(a11, a12, a21, a22, dt)
    ref = discretize(lin, dt)
    assert np.allclose([[d11, d12], [d21, d22]], ref.Ad, rtol=1e-12, atol=1e-14)
    bd = np.array([g12 * b2, g22 * b2])
    ed = np.array([g11 * e1 + g12 * e2, g21 * e1 + g22 * e2])
    assert np.allclose(bd, ref.Bd[:, 0], rtol=1e-11, atol=1e-16)
    assert np.allclose(ed, ref.Ed[:, 0], rtol=1e-11, atol=1e-14)


def _simulate_linear(params: VehicleParams, noise: KalmanNoise, dt: float, n: int, seed: int, vx_of_k, amp: float = 1.0, process_noise: bool = True) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    """The linear model as the truth, with process noise of the filter's own Q and measurement noise of its R."""
    rng = np.random.default_rng(seed)
    x = np.zeros(2)
    out = {k: np.zeros(n) for k in ("vy", "r", "r_m", "ay_m", "delta", "mz", "vx")}
    for k in range(n):
        t = k * dt
        vx = vx_of_k(k)
        delta = amp * (0.03 * math.sin(2 * math.pi * 0.5 * t) + 0.015 * math.sin(2 * math.pi * 1.7 * t))
        mz = amp * 800.0 * math.sin(2 * math.pi * 0.3 * t)
        lin = linearize(params, vx)
        ay = float(lin.A[0, 0] * x[0] + (lin.A[0, 1] + vx) * x[1] + lin.E[0, 0] * delta)
        out["vy"][k], out["r"][k] = x
        out["r_m"][k] = x[1] + noise.yaw_rate_std_rps * rng.standard_normal()
        out["ay_m"][k] = ay + noise.ay_std_mps2 * rng.standard_normal()
        out["delta"][k], out["mz"][k], out["vx"][k] = delta, mz, vx
        d = discretize(lin, dt)
        w = rng.standard_normal(2) * np.sqrt([noise.q_vy * dt, noise.q_r * dt]) * float(process_noise)
        x = d.Ad @ x + d.Bd[:, 0] * mz + d.Ed[:, 0] * delta + w
    return out


def _run_filter(kf: LateralKalmanFilter, s: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    n = len(s["vy"])
    est = np.zeros(n)
    std = np.zeros(n)
    for k in range(n):
        kp = max(k - 1, 0)
        kf.step(float(s["vx"][k]), float(s["r_m"][k]), float(s["ay_m"][k]), float(s["delta"][k]),
                float(s["mz"][kp]) if k else 0.0, float(s["delta"][kp]) if k else 0.0)
        est[k] = kf.vy
        std[k] = kf.vy_std_mps
    return est, std


def test_kalman_filter_is_consistent_on_the_linear_model(params: VehicleParams) -> None:
    """Truth = the filter's own model and noise: the error statistics must match the filter's covariance.

    Bound: the RMS error over 50 s (after 1 s of convergence) lies within [0.8, 1.25] of the filter's predicted
    sigma. The error is correlated over ~0.2 s, so 50 s give ~250 independent samples and the RMS estimate has a
    relative standard deviation of ~4.5 %: the band is > 4 sigma wide on either side, and seeded.
    """
    noise = _noise()
    dt = 0.01
    s = _simulate_linear(params, noise, dt, 5100, seed=42, vx_of_k=lambda k: 20.0)
    kf = LateralKalmanFilter(params, noise, dt, 2.0, saturating=False)
    est, std = _run_filter(kf, s)
    err = (est - s["vy"])[100:]
    sig = float(np.sqrt(np.mean(std[100:] ** 2)))
    rms = float(np.sqrt(np.mean(err**2)))
    assert 0.8 * sig < rms < 1.25 * sig, (rms, sig)
    assert np.mean(np.abs(err) > 4 * sig) < 1e-3
    assert abs(float(np.mean(err))) < 0.2 * sig  # unbiased


def test_kalman_filter_tracks_through_a_speed_sweep(params: VehicleParams) -> None:
    """Accelerating 5 -> 35 m/s: the model is re-discretised every cycle; the error stays within 4 sigma."""
    noise = _noise()
    dt = 0.01
    n = 3000
    s = _simulate_linear(params, noise, dt, n, seed=7, vx_of_k=lambda k: 5.0 + 30.0 * k / n)
    kf = LateralKalmanFilter(params, noise, dt, 2.0, saturating=False)
    est, std = _run_filter(kf, s)
    err = (est - s["vy"])[100:]
    assert np.max(np.abs(err) / std[100:]) < 4.5
    assert float(np.sqrt(np.mean(err**2))) < 0.05


def test_saturating_filter_is_the_linear_filter_in_the_linear_range(params: VehicleParams) -> None:
    noise = _noise()
    dt = 0.01
    s = _simulate_linear(params, noise, dt, 800, seed=3, vx_of_k=lambda k: 25.0, amp=0.5, process_noise=False)
    assert np.max(np.abs(s["ay_m"])) > 1.5  # a real excitation, below the first tyre's knee
    lin = LateralKalmanFilter(params, noise, dt, 2.0, saturating=False)
    sat = LateralKalmanFilter(params, noise, dt, 2.0, saturating=True, saturation_accel_fraction=0.0)
    for k in range(800):
        ay = float(s["ay_m"][k])
        fz = normal_loads(params, 25.0, 0.0, ay)
        args = (25.0, float(s["r_m"][k]), ay, float(s["delta"][k]), float(s["mz"][k - 1]) if k else 0.0,
                float(s["delta"][k - 1]) if k else 0.0)
        a = lin.step(*args)
        b = sat.step(*args, fz, (300.0, 300.0), 1.0, abs(ay))
        assert not sat.saturated
        assert a[0] == pytest.approx(b[0], abs=1e-12) and a[1] == pytest.approx(b[1], abs=1e-12)
    assert lin.p11 == pytest.approx(sat.p11, rel=1e-10)


def test_low_speed_hold_is_kinematic(params: VehicleParams) -> None:
    kf = LateralKalmanFilter(params, _noise(), 0.01, 2.0)
    vy, r = kf.step(1.0, 0.2, 0.3, 0.1, 0.0, 0.0)
    assert vy == pytest.approx(1.0 * params.lr_m / params.wheelbase_m * math.tan(0.1))
    assert r == 0.2 and not kf.running


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")   # numpy's scalars, interpreted (inf x 0)
def test_an_infinite_speed_gives_nan_not_a_hang(params: VehicleParams) -> None:
    """The ZOH of an infinite matrix is NaN (its scaling loop would never end), and so is the filter's estimate."""
    ad, g = zoh_2x2(math.inf, 0.0, 0.0, 0.0, 0.01)
    assert all(math.isnan(v) for v in ad + g)
    kf = LateralKalmanFilter(params, _noise(), 0.01, 2.0)
    vy, r = kf.step(math.inf, 0.1, 0.0, 0.0, 0.0, 0.0)
    assert math.isnan(vy) and math.isnan(r) and kf.running


def test_front_wheel_speed_cross_check(params: VehicleParams) -> None:
    v, r, d = 20.0, 0.3, 0.05
    vy = -0.2
    tf2 = params.track_front_m / 2
    vyf = vy + r * params.lf_m
    ws = ((v - r * tf2) * math.cos(d) + vyf * math.sin(d), (v + r * tf2) * math.cos(d) + vyf * math.sin(d), v, v)
    vf = front_wheel_speed(ws, d, r, params.lf_m)
    assert vf == pytest.approx(v, abs=abs(vy * math.tan(d)) + 1e-9)
    ok = estimate_speed(v, ws, d, r, params.lf_m, 1.0, 0.15)
    assert ok.plausible and ok.vx_mps == v
    bad = estimate_speed(v + 5.0, ws, d, r, params.lf_m, 1.0, 0.15)
    assert not bad.plausible
    fallback = estimate_speed(math.nan, ws, d, r, params.lf_m, 1.0, 0.15)
    assert fallback.plausible and fallback.vx_mps == pytest.approx(vf)
    nothing = estimate_speed(math.nan, (math.nan,) * 4, d, r, params.lf_m, 1.0, 0.15)
    assert not nothing.plausible


# ------------------------------------------------------------------------------------------ the nonlinear plant
plant = pytest.importorskip("sim.plant", reason="the nonlinear plant (sim/plant.py) is not available")


class _Passive:
    """The TV controller with its switch off: equal split, but the estimator runs (open-loop estimator test)."""

    name = "passive-kf"

    def __init__(self, c) -> None:  # type: ignore[no-untyped-def]
        self.c = c

    def reset(self) -> None:
        self.c.reset()

    def step(self, u):  # type: ignore[no-untyped-def]
        return self.c.step(dataclasses.replace(u, tv_enable=False))


def _plant_run(params: VehicleParams, maneuver, kmh: float, passive: bool, mu: float = 1.0, saturating: bool = True):  # type: ignore[no-untyped-def]
    from tvhil.lab.batch import simulate
    from sim.schedule import Schedule
    from tvhil.control.controller import TorqueVectoringController

    # the Kalman filter alone (estimates and envelope off, the friction given): this module tests the filter
    cfg = load_controller_config(overrides={"estimator.saturating_tyres": saturating, **ESTIMATES_OFF})
    c = TorqueVectoringController(params, cfg, mu=mu)
    res = simulate(params, maneuver, kmh / 3.6, _Passive(c) if passive else c, mu=Schedule.const(mu), record_every=10)
    tr = res.trace
    ok = tr["vx_mps"] > 3.0
    return tr, ok


@pytest.mark.parametrize(
    "maneuver,kmh,passive",
    [("step-steer", 100, False), ("step-steer", 100, True), ("double-lane-change", 80, False),
     ("double-lane-change", 80, True), ("constant", 60, True)],
)
def test_tracks_the_plant_in_the_linear_range(seed_params: VehicleParams, maneuver: str, kmh: float, passive: bool) -> None:
    """|a_y| <= 6 m/s^2 (below the 0.63 g at which the first tyre saturates): |vy error| <= 0.03 m/s.

    Bound: in this range the plant differs from the filter's model only by the terms the linear model drops (cos of
    the steer angle on the front forces, atan slip, the front track moments): < 1 % of the lateral forces at
    |delta| < 0.05 rad, so a vy error of ~1 % of |vy| <= 0.5 m/s, plus the filter's lag in the fastest transient
    (the 400 deg/s step steer): 0.03 m/s.
    """
    params = seed_params  # the seed model: the bounds below are derived from its equations
    tr, ok = _plant_run(params, maneuver, kmh, passive)
    assert np.max(np.abs(tr["ay_mps2"][ok])) < 6.0
    err = (tr["vy_mps"] - tr["vy_est_mps"])[ok]
    assert np.max(np.abs(err)) <= 0.03


@pytest.mark.parametrize("kmh,passive,bound", [(80, False, 0.6), (120, False, 0.6), (80, True, 0.8), (120, True, 0.8)])
def test_tracks_the_plant_at_the_limit(seed_params: VehicleParams, kmh: float, passive: bool, bound: float) -> None:
    """FMVSS 126 sine with dwell (6.5 A): a_y at the friction limit; passive, the car spins (|beta| > 40 deg).

    Bound 0.6 m/s with TV (|beta| <= 8 deg), 0.8 m/s while spinning: with saturated tyres vy is only weakly
    observable, so the error is the integral of the model-vs-plant force mismatch (single-track slip angles, no cos
    delta on the front force: ~1 % of m g, 0.1 m/s^2) over the 2-4 s the tyres slide, plus the transition lag.
    """
    params = seed_params  # the seed model: the bounds below are derived from its equations
    tr, ok = _plant_run(params, "sine-with-dwell", kmh, passive)
    err = (tr["vy_mps"] - tr["vy_est_mps"])[ok]
    if passive:
        assert np.degrees(np.max(np.abs(tr["beta_rad"][ok]))) > 40.0
    assert np.max(np.abs(err)) <= bound


def test_linear_filter_fails_at_the_limit(seed_params: VehicleParams) -> None:
    """Why the shipped filter models saturation: the purely linear one is off by > 1.5 m/s in the same test."""
    params = seed_params  # the seed model: the bounds below are derived from its equations
    tr, ok = _plant_run(params, "sine-with-dwell", 80, False, saturating=False)
    err = (tr["vy_mps"] - tr["vy_est_mps"])[ok]
    assert np.max(np.abs(err)) > 1.5


def test_low_friction_with_the_right_mu(seed_params: VehicleParams) -> None:
    """mu = 0.5 road, mu = 0.5 assumed: sine with dwell, passive spin and TV, error <= 0.5 m/s."""
    params = seed_params  # the seed model: the bounds below are derived from its equations
    for passive in (False, True):
        tr, ok = _plant_run(params, "sine-with-dwell", 80, passive, mu=0.5)
        err = (tr["vy_mps"] - tr["vy_est_mps"])[ok]
        assert np.max(np.abs(err)) <= 0.5


def test_sideslip_estimate_on_the_real_car_at_the_limit(params: VehicleParams) -> None:
    """Issue 17's target, on the car as it lives (Magic Formula tyres, wheel spin, the default sensor errors, and a
    controller NOT told the road's mu: its configured 1.0 on a mu 0.3 road): sine with dwell at 80 km/h, sideslip
    estimate error below 1.5 deg RMS and 3 deg peak. The default controller with its estimates (friction, sideslip
    observer, envelope, traction control) meets it: 0.05 deg RMS, 0.12 deg peak (measured), and it keeps the car
    at 0.8 deg of sideslip, so this shows the estimate of a car held near the linear range, not of a slide
    (tests/test_sideslip_observer.py measures the observer in a slide)."""
    from tvhil.lab.batch import simulate
    from sim.schedule import Schedule
    from tvhil.control.controller import TorqueVectoringController

    c = TorqueVectoringController(params, mu=1.0)
    res = simulate(params, "sine-with-dwell", 80 / 3.6, c, mu=Schedule.const(0.3), record_every=10)
    tr = res.trace
    ok = tr["vx_mps"] > 3.0
    err = np.degrees(tr["beta_rad"] - tr["beta_est_rad"])[ok]
    assert float(np.sqrt(np.mean(err**2))) < 1.5 and float(np.max(np.abs(err))) < 3.0


def test_recovers_after_a_long_slide(params: VehicleParams) -> None:
    """No lock-up: 9 s of slowly increasing steer into a sustained limit slide (vy drifts while all tyres slide),
    then straight ahead: the estimate comes back to the plant within 0.05 m/s."""
    from sim.maneuvers import Maneuver

    deg = math.pi / 180

    def steer(t: float, _st: object) -> float:
        if t < 1.0:
            return 0.0
        if t < 10.0:
            return 13.5 * deg * (t - 1.0)
        return max(0.0, 121.5 * deg * (1.0 - (t - 10.0)))

    man = Maneuver("ramp-then-straight", 16.0, steer, 1.0, 11.0)
    tr, ok = _plant_run(params, man, 80, True)
    late = tr["t_s"] > 14.0
    err = (tr["vy_mps"] - tr["vy_est_mps"])[late]
    assert np.max(np.abs(err)) <= 0.05
