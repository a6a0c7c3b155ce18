"""The stability envelope (tvhil/control/envelope.py) and traction control (tvhil/control/traction.py) as units:
the region's boundary, the stabilising moment's sign and latch, and the slip bound's engagement, sign and floor."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from tvhil.control.envelope import EnvelopeConfig, StabilityEnvelope
from tvhil.control.loads import torque_bounds
from tvhil.control.traction import TractionConfig, TractionControl
from tvhil.control.wheels import RearWheelObserver, RearWheelState
from tvhil.config.vehicle import VehicleParams

DT = 0.01
V = 22.0


def _hold(env: StabilityEnvelope, beta_deg: float, n: int, beta_dot_degps: float = 0.0) -> float:
    """n cycles at a fixed beta with a_y chosen so that beta_dot = a_y / v - r has the given value (r = 0.2)."""
    r = 0.2
    ay = (math.radians(beta_dot_degps) + r) * V
    w = 0.0
    for _ in range(n):
        w = env.step(V, math.radians(beta_deg), ay, r, DT)
    return w


def test_region_boundary_is_the_configured_sideslip_and_slope() -> None:
    """|B1 beta_dot + B2 beta| = 1 at beta = beta_bound with beta_dot = 0, and at beta = 0 with
    beta_dot = beta_bound / slope."""
    cfg = EnvelopeConfig()
    env = StabilityEnvelope(cfg)
    _hold(env, cfg.beta_bound_deg, 30)
    assert env.index == pytest.approx(1.0, rel=1e-6)
    env.reset()
    _hold(env, 0.0, 60, cfg.beta_bound_deg / cfg.slope_s)
    assert env.index == pytest.approx(1.0, rel=1e-3)


def test_inside_the_region_nothing_changes() -> None:
    env = StabilityEnvelope()
    assert _hold(env, 3.0, 50, 2.0) == 0.0 and not env.left
    assert env.blend(1234.0) == 1234.0


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_outside_the_moment_opposes_the_sideslip_and_latches(sign: float) -> None:
    """Beyond the bound the weight ramps to 1 and the moment has the sign of beta (it turns the heading towards the
    velocity); back inside, tracking returns only after hold_s below release_index, then at release_rate_per_s."""
    cfg = EnvelopeConfig()
    env = StabilityEnvelope(cfg)
    w = _hold(env, sign * 1.3 * cfg.beta_bound_deg, 30)
    assert w == 1.0 and env.left
    assert math.copysign(1.0, env.mz_stab_nm) == sign and env.blend(-sign * 1000.0) == pytest.approx(env.mz_stab_nm)
    n_hold = int(round(cfg.hold_s / DT))
    assert _hold(env, 0.0, n_hold - 2) == 1.0 and env.left     # inside, not yet long enough
    w0 = _hold(env, 0.0, 3)
    assert not env.left and w0 < 1.0
    w = _hold(env, 0.0, 10)
    assert w == pytest.approx(w0 - 10 * cfg.release_rate_per_s * DT, abs=1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_only_an_exit_out_of_the_turn_is_evidence_of_the_limit(sign: float) -> None:
    """Left on the side of beta < 0 in a left turn (sliding out of it): evidence for the friction estimate; the
    same exit in a right turn is into the turn (a low-speed turn-in's kinematic sideslip) and is not; straight
    ahead either side is. Inside the region never."""
    cfg = EnvelopeConfig()
    env = StabilityEnvelope(cfg)
    _hold(env, -sign * 1.3 * cfg.beta_bound_deg, 30)
    assert env.left
    assert env.left_out_of_turn(sign)
    assert not env.left_out_of_turn(-sign)
    assert env.left_out_of_turn(0.0)
    env.reset()
    _hold(env, -sign * 0.5 * cfg.beta_bound_deg, 30)
    assert not env.left_out_of_turn(sign) and not env.left_out_of_turn(0.0)


def test_off_below_its_speed() -> None:
    env = StabilityEnvelope()
    assert env.step(2.0, math.radians(30.0), 0.0, 0.5, DT) == 0.0 and env.index == 0.0


def _state(kappa: float, v: float = V, t_road: float = 800.0, wdot_mps2: float = 0.0) -> RearWheelState:
    slip = kappa * max(v, 2.0)
    return RearWheelState((v, v), (slip, slip), (kappa, kappa), (wdot_mps2, wdot_mps2), (t_road, t_road),
                          (t_road, t_road), (t_road, t_road))


def test_traction_releases_below_the_target_and_bounds_a_spinning_wheel(params: VehicleParams) -> None:
    tc = TractionControl(params)
    for _ in range(5):
        tc.step(_state(0.02), 0.0, (1.0, 1.0), DT)
    assert tc.hi_nm == (math.inf, math.inf) and tc.lo_nm == (-math.inf, -math.inf)
    for _ in range(30):   # the relaxed slip follows the wheel's within sigma / v = 11 ms at 80 km/h
        tc.step(_state(0.4), 0.0, (1.0, 1.0), DT)
    assert all(tc.engaged) and all(0.0 <= h < 800.0 for h in tc.hi_nm)   # less than the road takes: it slows
    assert tc.target == (TractionConfig().kappa_max, TractionConfig().kappa_max)


def test_a_wheel_accelerating_past_the_car_lowers_its_bound_by_the_feedback(params: VehicleParams) -> None:
    """The law's base torque is the road's less accel_feedback x J / r_e x (dw/dt - a_x): a wheel spinning up at
    20 m/s^2 while the car accelerates at 1 m/s^2 has its bound lowered by exactly that against a law without the
    feedback, and the same wheel decelerating to the car's rate is not lowered at all."""
    cfg = TractionConfig()
    k_inertia = params.wheels.driven_inertia_kgm2 / params.rolling_radius_m
    for wdot, want in ((20.0, cfg.accel_feedback * k_inertia * 19.0), (1.0, 0.0)):
        with_fb, without = TractionControl(params), TractionControl(params, replace(cfg, accel_feedback=0.0))
        for tc in (with_fb, without):   # one cycle: the road torque's low-pass starts at its first sample
            tc.step(_state(0.4, wdot_mps2=wdot), 1.0, (1.0, 1.0), DT)
        assert all(with_fb.engaged)
        for a, b in zip(with_fb.hi_nm, without.hi_nm):
            assert b - a == pytest.approx(want, abs=1e-9)


def test_traction_target_follows_each_sides_friction(params: VehicleParams) -> None:
    cfg = TractionConfig()
    tc = TractionControl(params)
    tc.step(_state(0.0), 0.0, (0.3, 1.0), DT)
    assert tc.target[0] == pytest.approx(cfg.peak_slip_per_mu * 0.3) and tc.target[1] == cfg.kappa_max


def test_traction_bounds_braking_symmetrically_and_never_crosses_zero(params: VehicleParams) -> None:
    tc = TractionControl(params)
    for _ in range(30):
        tc.step(_state(-0.5, t_road=-600.0), 0.0, (1.0, 1.0), DT)
    assert all(-600.0 < lo <= 0.0 for lo in tc.lo_nm) and tc.hi_nm == (math.inf, math.inf)
    for _ in range(100):
        tc.step(_state(3.0, t_road=50.0), 0.0, (1.0, 1.0), DT)
    assert tc.hi_nm == (0.0, 0.0)


def test_traction_off_never_bounds(params: VehicleParams) -> None:
    tc = TractionControl(params, enabled=False)
    tc.step(_state(2.0), 0.0, (0.2, 0.2), DT)
    assert tc.hi_nm == (math.inf, math.inf)


def test_the_bound_is_part_of_the_allocators_box(params: VehicleParams) -> None:
    b = torque_bounds(params, (20.0, 20.0), (4500.0, 4500.0), (0.0, 0.0), 1.0, (300.0, 300.0), DT, 1.0, 1.0,
                      (-math.inf, -math.inf), (250.0, math.inf))
    assert b.t_max[0] == 250.0 and b.t_max[1] > 250.0 and b.static_hi(0) == 250.0
    assert b.traction_hi == (250.0, math.inf)


def test_wheel_observer_slip_and_road_torque(params: VehicleParams) -> None:
    obs = RearWheelObserver(params, 0.05, 2.0)
    ws = (20.0, 20.0, 22.0, 20.0)
    st = obs.step(20.0, 0.0, ws, (0.0, 0.0), DT)
    assert st.kappa[0] == pytest.approx(0.1) and st.kappa[1] == pytest.approx(0.0)
    for _ in range(200):  # a held command: the applied torque reaches it through the motor's lag
        st = obs.step(20.0, 0.0, ws, (500.0, 500.0), DT)
    assert st.t_applied_nm[0] == pytest.approx(500.0, rel=1e-6) and st.t_road_nm[0] == pytest.approx(500.0, rel=1e-6)


def test_the_low_passed_road_torque_has_no_phantom_force_when_the_torque_pulses(params: VehicleParams) -> None:
    """A wheel on a road that takes a steady 400 N m while its command pulses between 0 and 800 N m every 50 ms
    (traction control's releases), the wheel's speed integrated from the motor model's applied torque:
    ``t_road_lp_nm`` (both sides of the balance through the same low-pass) reads the road's 400 N m to 1 N m, while
    ``t_road_nm`` (the applied torque unfiltered, the acceleration low-passed) reads forces that are not there."""
    obs = RearWheelObserver(params, 0.05, 2.0)
    j, re = params.wheels.driven_inertia_kgm2, params.rolling_radius_m
    k_m = 1.0 - math.exp(-DT / params.motor.response_time_constant_s)
    road_nm, w, t_app = 400.0, 20.0, 400.0
    for _ in range(50):   # settle at the road's torque: the motor model's lag and the filters start at rest
        obs.step(20.0, 0.0, (20.0, 20.0, w, w), (road_nm, road_nm), DT)
    raw_err, lp_err = 0.0, 0.0
    for k in range(300):
        cmd = 800.0 if (k // 5) % 2 == 0 else 0.0
        t_next = t_app + k_m * (cmd - t_app)
        w += DT * re / j * (0.5 * (t_app + t_next) - road_nm)   # the wheel: J dw/dt = T_applied - T_road
        t_app = t_next
        st = obs.step(20.0, 0.0, (20.0, 20.0, w, w), (cmd, cmd), DT)
        assert st.t_applied_nm[0] == pytest.approx(t_app, rel=1e-9)
        if k >= 50:
            raw_err = max(raw_err, abs(st.t_road_nm[0] - road_nm))
            lp_err = max(lp_err, abs(st.t_road_lp_nm[0] - road_nm))
    assert lp_err < 1.0 and raw_err > 100.0, (lp_err, raw_err)

