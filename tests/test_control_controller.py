"""The torque-vectoring controller end to end: modes, hysteresis, status record, limiter, anti-windup, 1 kHz,
silence, and closed loops on the linear model and on the nonlinear plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from tvhil.control.base import Controller
from tvhil.lab.bench.controller import LinearVehicle, sine_with_dwell
from tvhil.control.config import load_controller_config
from tvhil.control.controller import TorqueVectoringController
from tvhil.control.qp import BoxQPSolution, SolverCode
from tvhil.control.linear import discretize, linearize
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import Fault, Mode, VehicleInputs


def _straight(v: float, **kw: object) -> VehicleInputs:
    base = VehicleInputs(vx_mps=v, wheel_speeds_mps=(v, v, v, v), torque_sum_nm=400.0)
    return dataclasses.replace(base, **kw)  # type: ignore[arg-type]


@pytest.fixture()
def ctl(params: VehicleParams) -> TorqueVectoringController:
    return TorqueVectoringController(params)


def test_is_a_controller(ctl: TorqueVectoringController) -> None:
    c: Controller = ctl
    assert c.name == "lqr"


def test_active_status_record_is_complete(params: VehicleParams) -> None:
    ctl = TorqueVectoringController(params)
    car = LinearVehicle(params, 20.0, ctl.dt_s, seed=1)
    out = None
    for k in range(150):
        sw = math.radians(40.0) if k > 20 else 0.0
        inp = car.measure(k * ctl.dt_s, sw, 500.0)
        out = ctl.step(inp)
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
    assert out is not None
    s = out.status
    assert s.mode is Mode.ACTIVE and s.faults == 0
    assert s.delta_rad == pytest.approx(math.radians(40.0) / params.steering_ratio)
    assert s.r_ref_rps > 0 and s.vy_est_mps != 0.0 and s.beta_est_rad != 0.0
    assert s.mz_ff_nm > 0 and s.mz_demand_nm == pytest.approx(s.mz_ff_nm + s.mz_fb_nm + s.extra["mz_beta_nm"])
    assert s.mz_achieved_nm == pytest.approx(s.mz_demand_nm, abs=5.0)
    assert s.mz_achieved_nm == pytest.approx(ctl.c * (out.torque_rr_nm - out.torque_rl_nm))
    assert all(f > 0 for f in s.fz_est_n) and sum(s.fz_est_n) == pytest.approx(params.mass_kg * params.gravity_mps2)
    assert s.fy_est_n[0] > 0  # left turn: lateral forces point left
    assert s.motor_bound_nm == (params.motor.peak_traction_torque_nm,) * 2
    assert all(b > 0 for b in s.power_bound_nm + s.friction_bound_nm)
    for i, t in enumerate((out.torque_rl_nm, out.torque_rr_nm)):
        assert s.t_min_nm[i] <= t <= s.t_max_nm[i]
    assert s.solver_status == SolverCode.SOLVED and s.solver_iterations > 0
    assert 0 < s.solve_time_s < 0.01 and s.step_time_s >= s.solve_time_s
    assert s.fallback_count == 0
    assert out.torque_rl_nm + out.torque_rr_nm == pytest.approx(500.0, abs=1.0)


def test_tv_switch_off_is_equal_split(ctl: TorqueVectoringController) -> None:
    out = ctl.step(_straight(20.0, tv_enable=False, torque_sum_nm=600.0))
    assert out.status.mode is Mode.OFF
    assert out.status.solver_status == SolverCode.NOT_RUN
    # rate limited from the last command (0, 0): 200 N m per 10 ms step, then exactly T_sum / 2
    for _ in range(3):
        out = ctl.step(_straight(20.0, tv_enable=False, torque_sum_nm=600.0))
    assert out.torque_rl_nm == out.torque_rr_nm == 300.0


def test_inactive_below_threshold_with_hysteresis(ctl: TorqueVectoringController) -> None:
    speeds = [1.0, 4.0, 4.9, 5.0, 6.0, 4.0, 3.1, 2.9, 4.5, 4.9, 5.1]
    want = ["I", "I", "I", "A", "A", "A", "A", "I", "I", "I", "A"]
    got = []
    for v in speeds:
        out = ctl.step(_straight(v))
        got.append("A" if out.status.mode is Mode.ACTIVE else "I" if out.status.mode is Mode.INACTIVE else "?")
        if out.status.mode is Mode.INACTIVE:
            assert out.status.solver_status == SolverCode.NOT_RUN
    assert got == want


def test_inactive_is_equal_split(ctl: TorqueVectoringController) -> None:
    for _ in range(5):
        out = ctl.step(_straight(2.0, steer_wheel_rad=3.0, yaw_rate_rps=0.5, torque_sum_nm=700.0))
    assert out.status.mode is Mode.INACTIVE
    assert out.torque_rl_nm == out.torque_rr_nm == 350.0


def test_invalid_inputs_degrade_and_ramp_the_moment_out(params: VehicleParams) -> None:
    ctl = TorqueVectoringController(params)
    car = LinearVehicle(params, 20.0, ctl.dt_s, seed=2)
    sw = math.radians(60.0)
    for k in range(100):
        out = ctl.step(car.measure(k * ctl.dt_s, sw, 400.0))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
    mz0 = out.status.mz_achieved_nm
    assert mz0 > 300.0
    ramp = load_controller_config().degraded.mz_ramp_nmps * ctl.dt_s
    prev = mz0
    for k in range(100, 200):
        out = ctl.step(dataclasses.replace(car.measure(k * ctl.dt_s, sw, 400.0), valid=False))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
        assert out.status.mode is Mode.DEGRADED
        mz = out.status.mz_achieved_nm
        assert mz <= prev + 1e-9 and prev - mz <= ramp + 1e-6
        prev = mz
    assert prev == pytest.approx(0.0, abs=1e-9)
    assert out.torque_rl_nm + out.torque_rr_nm == pytest.approx(400.0)
    # back to ACTIVE as soon as the inputs are valid
    out = ctl.step(car.measure(2.0, sw, 400.0))
    assert out.status.mode is Mode.ACTIVE


@pytest.mark.parametrize(
    "bad",
    [
        {"yaw_rate_rps": math.nan},
        {"ay_mps2": math.inf},
        {"steer_wheel_rad": 100.0},
        {"vx_mps": 20.0, "wheel_speeds_mps": (28.0, 28.0, 28.0, 28.0)},  # speed vs front wheels disagree
        {"torque_sum_nm": math.nan},
    ],
)
def test_implausible_inputs_set_the_range_fault(ctl: TorqueVectoringController, bad: dict[str, object]) -> None:
    for _ in range(3):
        ctl.step(_straight(20.0))
    out = ctl.step(_straight(20.0, **bad))
    assert out.status.mode is Mode.DEGRADED
    assert out.status.faults & (1 << Fault.INPUT_RANGE)
    assert math.isfinite(out.torque_rl_nm) and math.isfinite(out.torque_rr_nm)


def test_persistent_solver_failure_falls_back_and_faults(params: VehicleParams, monkeypatch: pytest.MonkeyPatch) -> None:
    ctl = TorqueVectoringController(params)
    for _ in range(5):
        ctl.step(_straight(20.0))
    qp = ctl.allocator._qp
    assert qp is not None
    monkeypatch.setattr(qp, "solve", lambda *a: BoxQPSolution(math.nan, math.nan, SolverCode.MAX_ITER, 500, math.nan))
    n_fault = int(round(load_controller_config().allocation.fault_after_s / ctl.dt_s))
    modes = []
    for k in range(n_fault + 2):
        out = ctl.step(_straight(20.0, torque_sum_nm=600.0))
        modes.append(out.status.mode)
        assert out.status.faults & (1 << Fault.SOLVER_FALLBACK)
        assert out.status.solver_status == SolverCode.MAX_ITER
        assert out.status.fallback_count == k + 1
    assert modes[n_fault - 2] is Mode.ACTIVE and modes[n_fault - 1] is Mode.FAULT and modes[-1] is Mode.FAULT
    assert out.torque_rl_nm == out.torque_rr_nm == 300.0  # the closed-form equal split
    monkeypatch.undo()
    out = ctl.step(_straight(20.0, torque_sum_nm=600.0))
    assert out.status.mode is Mode.ACTIVE and out.status.fallback_count == n_fault + 2


def test_stabilising_moment_sign_opposes_sideslip_growth(params: VehicleParams) -> None:
    """Linear model, 20 m/s, vy < 0 (beta < 0, the rear stepping out in a left turn): a yaw moment with the sign of
    beta makes |beta| smaller 0.3 s later than the opposite moment does."""
    d = discretize(linearize(params, 20.0), 0.01)
    res = {}
    for m in (-2000.0, 2000.0):
        x = np.array([-1.0, 0.3])
        for _ in range(30):
            x = d.Ad @ x + d.Bd[:, 0] * m
        res[m] = abs(x[0])
    assert res[-2000.0] < res[2000.0]


def test_sideslip_limiter_in_closed_loop(seed_params: VehicleParams) -> None:
    """Sine with dwell on the seed model's plant (linear tyre, ideal sensors): whenever the limiter acts its moment
    has the sign of beta, and the sideslip is held far below the passive car's. On the Magic Formula car with sensor
    errors the limiter never acts, as its sideslip estimate stays small: issue 17
    (tests/test_control_estimator.py::test_sideslip_estimate_on_the_real_car_at_the_limit)."""
    params = seed_params
    sim_vehicle = pytest.importorskip("sim.vehicle")
    from sim.maneuvers import build_maneuver

    ctl = TorqueVectoringController(params)
    man = build_maneuver("sine-with-dwell", params, 80 / 3.6)
    car = sim_vehicle.SimulatedVehicle(params, man, 80 / 3.6)
    active = 0
    beta_max = 0.0
    while not car.done:
        out = ctl.step(car.sense())
        car.advance(out.torque_rl_nm, out.torque_rr_nm, out.status)
        s = out.status
        beta_max = max(beta_max, abs(car.state.beta_rad))
        if s.mode is Mode.ACTIVE and s.extra.get("limiter_active", 0.0) > 0.0:
            active += 1
            assert math.copysign(1.0, s.extra["mz_beta_nm"]) == math.copysign(1.0, s.beta_est_rad)
            assert abs(s.beta_est_rad) > s.extra["beta_bound_rad"]
    assert active > 0
    assert math.degrees(beta_max) < 10.0


def _windup_run(params: VehicleParams, anti_windup: bool) -> tuple[float, float, float]:
    """Linear car at 20 m/s, 60 deg of steer for 3 s with mu assumed 0.1 (tiny friction bounds: the allocator
    saturates while the car yaws far above the friction-capped reference), then mu 1 and straight ahead.
    Returns (largest |k_int q| during saturation, |k_int q| at its end, time for |r| < 0.02 rad/s afterwards)."""
    ctl = TorqueVectoringController(params, mu=0.1)
    if not anti_windup:  # a plain clamped integrator, for comparison
        q_max = load_controller_config().yaw_moment.mz_max_nm
        ctl._anti_windup = lambda q, e, x, k: max(-q_max / k, min(q_max / k, q + ctl.dt_s * e))  # type: ignore[method-assign,assignment]
    car = LinearVehicle(params, 20.0, ctl.dt_s, seed=9)
    worst = 0.0
    sat = 0
    for k in range(300):
        sw = math.radians(60.0)
        out = ctl.step(car.measure(k * ctl.dt_s, sw, 0.0))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
        s = out.status
        sat += bool(s.faults & (1 << Fault.ALLOCATOR_SATURATED))
        worst = max(worst, abs(s.extra["integrator_rad"] * s.extra["k_int"]))
    assert sat > 250
    end = abs(s.extra["integrator_rad"] * s.extra["k_int"])
    ctl.set_mu(1.0)
    settle = math.inf
    for k in range(300, 600):
        out = ctl.step(car.measure(k * ctl.dt_s, 0.0, 0.0))
        car.step(out.torque_rl_nm, out.torque_rr_nm, 0.0)
        if abs(car.r) >= 0.02:
            settle = math.inf
        elif settle == math.inf:
            settle = (k - 300) * ctl.dt_s
    return worst, end, settle


def test_anti_windup_keeps_the_integrator_bounded(params: VehicleParams) -> None:
    """Conditional integration + back-calculation against a plain integrator (only the clamp |k_int q| <= mz_max):
    no windup, and the car settles sooner when the demand is reachable again."""
    mz_max = load_controller_config().yaw_moment.mz_max_nm
    aw = _windup_run(params, True)
    none = _windup_run(params, False)
    assert aw[0] <= mz_max + 1e-6 and none[0] <= mz_max + 1e-6
    assert none[1] > 0.9 * mz_max          # without anti-windup the integrator runs into the clamp
    assert aw[1] < 0.5 * none[1]
    assert aw[2] < none[2]


def test_set_mu_validates(ctl: TorqueVectoringController) -> None:
    ctl.set_mu(0.4)
    assert ctl.mu == 0.4
    with pytest.raises(Exception):
        ctl.set_mu(0.0)


def test_total_moment_is_clipped(params: VehicleParams) -> None:
    ctl = TorqueVectoringController(params)
    mz_max = load_controller_config().yaw_moment.mz_max_nm
    for _ in range(20):
        out = ctl.step(_straight(20.0, yaw_rate_rps=-1.0, ay_mps2=-2.0))
    s = out.status
    assert abs(s.extra["mz_unclipped_nm"]) > mz_max
    assert abs(s.mz_demand_nm) == pytest.approx(mz_max)
    assert s.faults & (1 << Fault.SAFETY_CLIP)


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_tracks_the_reference_on_the_linear_model(params: VehicleParams, dt: float) -> None:
    """Closed loop with the linear model (motor lag, sensor noise): a moderate sine with dwell (40 deg at 80 km/h,
    0.5 g) is tracked within 0.05 rad/s (peak r 0.33 rad/s), at 100 Hz and at 1 kHz."""
    ctl = TorqueVectoringController(params, dt_s=dt)
    car = LinearVehicle(params, 22.2, dt, seed=5)
    n = int(4.0 / dt)
    errs = []
    for k in range(n):
        t = k * dt
        sw = sine_with_dwell(t - 0.5, math.radians(40.0))
        out = ctl.step(car.measure(t, sw, 300.0))
        errs.append(car.r - out.status.r_ref_rps)
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
    e = np.abs(np.array(errs))
    assert e.max() < 0.05
    assert float(np.sqrt(np.mean(e**2))) < 0.015


def test_prints_nothing_in_the_loop(params: VehicleParams, capfd: pytest.CaptureFixture[str]) -> None:
    capfd.readouterr()
    ctl = TorqueVectoringController(params)
    car = LinearVehicle(params, 22.2, ctl.dt_s, seed=0)
    for k in range(2000):
        sw = sine_with_dwell((k % 400) * ctl.dt_s, math.radians(150.0))
        out = ctl.step(car.measure(k * ctl.dt_s, sw, 1500.0))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
    out_s, err_s = capfd.readouterr()
    assert out_s == "" and err_s == ""


def test_reset_forgets_everything(params: VehicleParams) -> None:
    ctl = TorqueVectoringController(params)
    for _ in range(30):
        ctl.step(_straight(20.0, yaw_rate_rps=0.2, ay_mps2=4.0, steer_wheel_rad=0.5))
    ctl.reset()
    assert ctl.last_command_nm == (0.0, 0.0) and ctl.fallback_count == 0 and ctl.kf.vy == 0.0
    out = ctl.step(_straight(20.0, tv_enable=False))
    assert out.status.mode is Mode.OFF


def test_fmvss126_sine_with_dwell_on_the_plant(params: VehicleParams) -> None:
    """6.5 A sine with dwell at 80 km/h, mu = 1 (nonlinear plant): passive the car spins out; with torque vectoring
    FMVSS 126 S5.2 holds: yaw rate 1.0 s after completion of steer <= 35 % of its first peak, 1.75 s after <= 20 %."""
    batch = pytest.importorskip("tvhil.lab.batch")
    from tvhil.control.base import EqualSplit

    out = {}
    for name, c in (("off", EqualSplit(params)), ("lqr", TorqueVectoringController(params))):
        res = batch.simulate(params, "sine-with-dwell", 80 / 3.6, c)
        tr = res.trace
        t, r = tr["t_s"], tr["r_rps"]
        t_cos = res.maneuver.steer_end_s
        first = t < res.maneuver.steer_start_s + 0.75 / 0.7
        peak = float(np.max(np.abs(r[first])))
        r1 = float(np.abs(np.interp(t_cos + 1.0, t, r)))
        r175 = float(np.abs(np.interp(t_cos + 1.75, t, r)))
        out[name] = (r1 / peak, r175 / peak, float(np.degrees(np.max(np.abs(tr["beta_rad"])))))
    assert out["off"][1] > 0.2 and out["off"][2] > 30.0
    assert out["lqr"][0] <= 0.35 and out["lqr"][1] <= 0.20 and out["lqr"][2] < 10.0


def test_a_gap_in_the_inputs_forgets_the_reference_cap(params: VehicleParams) -> None:
    """The yaw-rate cap (and its headroom, let go at a bounded rate) describe the last usable cycle, as the slide
    flags do: after a stretch of unusable inputs the first usable cycle's reference is the uncapped one, not one
    held at zero by a slide seen before the gap and released at 2 m/s^2 per second."""
    ctl = TorqueVectoringController(params)
    turn = _straight(20.0, steer_wheel_rad=math.radians(30.0), ay_mps2=2.0, yaw_rate_rps=0.1)
    for _ in range(150):
        ctl.step(turn)
    free = ctl.step(turn).status.r_ref_rps
    ctl._headroom = -3.0  # a slide's yield, as just before a sensor dropout
    for _ in range(100):  # 1 s of invalid inputs: DEGRADED
        assert ctl.step(dataclasses.replace(turn, valid=False)).status.mode is Mode.DEGRADED
    assert ctl.step(turn).status.r_ref_rps == pytest.approx(free, rel=1e-3)
