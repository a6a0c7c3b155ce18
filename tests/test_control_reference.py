"""Yaw-rate reference, feedforward, shaping filter, activation hysteresis; loads and torque bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tvhil.control.loads import friction_bound, lateral_forces, normal_loads, power_bound, slip_angles, torque_bounds
from tvhil.control.reference import ActivationHysteresis, FirstOrderLowPass, YawReference
from tvhil.control.reference import cap_margin_share, measured_yaw_cap, released_headroom, sideslip_headroom
from tvhil.control.linear import linearize, steady_state_yaw_gain
from tvhil.config.vehicle import VehicleParams


@pytest.fixture()
def ref(params: VehicleParams) -> YawReference:
    return YawReference(params, 0.5 * params.understeer_gradient, 0.85)


def test_reference_gain_is_the_target_understeer(params: VehicleParams, ref: YawReference) -> None:
    for v in (5.0, 20.0, 40.0):
        assert ref.gain(v) == pytest.approx(steady_state_yaw_gain(params, v, 0.5 * params.understeer_gradient))
        assert ref.gain(v) > steady_state_yaw_gain(params, v)  # less understeer than the car


def test_reference_saturates_at_the_friction_limit(params: VehicleParams, ref: YawReference) -> None:
    g = params.gravity_mps2
    for mu in (1.0, 0.5, 0.2):
        for v in (8.0, 20.0, 35.0):
            for delta in np.linspace(-0.3, 0.3, 61):
                r, d_ff, sat = ref.reference(v, float(delta), mu)
                assert abs(r) <= 0.85 * mu * g / v + 1e-12
                assert abs(v * r) <= 0.85 * mu * g + 1e-9  # steady-state a_y ceiling
                if sat:
                    assert abs(r) == pytest.approx(0.85 * mu * g / v)
                    assert abs(d_ff) < abs(delta) and ref.gain(v) * abs(d_ff) == pytest.approx(abs(r))
                else:
                    assert r == pytest.approx(ref.gain(v) * delta) and d_ff == delta
                assert math.copysign(1.0, r) == math.copysign(1.0, delta) or r == 0.0
    # large steer at 30 m/s on mu = 0.3 is saturated
    r, _, sat = ref.reference(30.0, 0.1, 0.3)
    assert sat and r == pytest.approx(0.85 * 0.3 * g / 30.0)


def test_feedforward_is_the_linear_steady_state(params: VehicleParams, ref: YawReference) -> None:
    """A x_ss + B M_ff + E delta = 0 with x_ss = [vy_ss, r_ref]: the linear car yaws at r_ref in steady state."""
    for v in (6.0, 15.0, 30.0, 55.0):
        delta = 0.02
        r_ref, d, _ = ref.reference(v, delta, 1.0)
        vy, mz = ref.steady_state(v, r_ref, d)
        lin = linearize(params, v)
        x = np.array([vy, r_ref])
        res = lin.A @ x + lin.B[:, 0] * mz + lin.E[:, 0] * d
        assert np.allclose(res, 0.0, atol=1e-10)
    # zero when the reference equals the car's own steady state
    v, delta = 20.0, 0.01
    r_car = steady_state_yaw_gain(params, v) * delta
    _, mz0 = ref.steady_state(v, r_car, delta)
    assert abs(mz0) < 1e-6
    # documented magnitude: (K - K_ref) L C_af C_ar / (C_af + C_ar) per m/s^2 of a_y
    cf, cr = params.c_alpha_front_npr, params.c_alpha_rear_npr
    per_ay = 0.5 * params.understeer_gradient * params.wheelbase_m * cf * cr / (cf + cr)
    r, d, _ = ref.reference(25.0, 0.01, 1.0)
    _, mz = ref.steady_state(25.0, r, d)
    assert mz == pytest.approx(per_ay * 25.0 * r, rel=1e-9)


def test_first_order_filter_step_and_time_constant() -> None:
    f = FirstOrderLowPass(0.05, 0.01)
    f.step(0.0)
    ys = [f.step(1.0) for _ in range(5)]
    assert ys[4] == pytest.approx(1.0 - math.exp(-0.05 / 0.05), rel=1e-12)  # 5 steps = 1 tau
    assert all(a < b for a, b in zip(ys, ys[1:]))
    g = FirstOrderLowPass(0.05, 0.001)
    g.step(0.0)
    for _ in range(50):
        y = g.step(1.0)
    assert y == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)  # same tau at 1 kHz
    h = FirstOrderLowPass(0.0, 0.01)
    assert h.step(3.0) == 3.0 and h.step(-2.0) == -2.0


def test_activation_hysteresis() -> None:
    h = ActivationHysteresis(5.0, 3.0)
    seq = [0.0, 4.0, 4.99, 5.0, 4.0, 3.0, 2.99, 4.0, 4.99, 6.0, math.nan, 6.0]
    got = [h.update(v) for v in seq]
    assert got == [False, False, False, True, True, True, False, False, False, True, False, True]


# ------------------------------------------------------------------------------------------------------- loads
def test_static_loads_and_errata(params: VehicleParams) -> None:
    fz = normal_loads(params, 0.0, 0.0, 0.0)
    m, g = params.mass_kg, params.gravity_mps2
    f, r = params.static_axle_loads_n
    assert sum(fz) == pytest.approx(m * g)
    assert fz[2] == pytest.approx(r / 2) and fz[3] == pytest.approx(r / 2)  # erratum 2: rear from F_zr / 2
    assert fz[0] == pytest.approx(f / 2)


def test_lateral_load_transfer_is_physical(params: VehicleParams) -> None:
    """Erratum 3: each wheel changes by M_x,axle / t, the left-right difference is 2 M_x,axle / t; left loses in a
    left turn (a_y > 0); the total moment balance sum (F_z,right - F_z,left) t/2 = h m a_y holds."""
    ay = 5.0
    fz = normal_loads(params, 0.0, 0.0, ay)
    mx = params.cg_height_m * params.mass_kg * ay
    L = params.wheelbase_m
    mxf, mxr = mx * params.lr_m / L, mx * params.lf_m / L
    assert fz[1] - fz[0] == pytest.approx(2 * mxf / params.track_front_m)
    assert fz[3] - fz[2] == pytest.approx(2 * mxr / params.track_rear_m)
    assert fz[0] < fz[1] and fz[2] < fz[3]
    moment = (fz[1] - fz[0]) * params.track_front_m / 2 + (fz[3] - fz[2]) * params.track_rear_m / 2
    assert moment == pytest.approx(mx)
    assert sum(fz) == pytest.approx(params.mass_kg * params.gravity_mps2)


def test_longitudinal_transfer_and_wheel_lift(params: VehicleParams) -> None:
    acc = normal_loads(params, 0.0, 3.0, 0.0)
    base = normal_loads(params, 0.0, 0.0, 0.0)
    assert acc[2] > base[2] and acc[0] < base[0]  # accelerating loads the rear
    lift = normal_loads(params, 0.0, 0.0, 25.0)
    assert lift[0] == 0.0 and lift[2] == 0.0 and min(lift) >= 0.0
    assert sum(lift) == pytest.approx(params.mass_kg * params.gravity_mps2)


def test_slip_angles_and_lateral_forces(params: VehicleParams) -> None:
    a = slip_angles(params, 20.0, 0.0, 0.0, 0.05)
    assert a[0] == pytest.approx(-0.05) and a[2] == 0.0
    fz = normal_loads(params, 20.0, 0.0, 0.0)
    fy = lateral_forces(params, a, fz, 1.0)
    assert fy[0] == pytest.approx(0.5 * params.c_alpha_front_npr * 0.05)  # left-pointing force for left steer
    big = lateral_forces(params, slip_angles(params, 20.0, -3.0, 0.0, 0.0), fz, 0.8)
    assert big[2] == pytest.approx(0.8 * fz[2]) and big[3] == pytest.approx(0.8 * fz[3])  # saturated at mu F_z


def test_power_and_friction_bounds(params: VehicleParams) -> None:
    re = params.rolling_radius_m
    assert power_bound(params, 30.0, 1.0) == pytest.approx(params.motor.power_limit_w * re / 30.0)
    assert power_bound(params, 0.0, 1.0) == params.motor.power_limit_w  # guard omega -> 0
    assert power_bound(params, math.nan, 1.0) == params.motor.power_limit_w
    assert friction_bound(params, 4000.0, 0.0, 1.0) == pytest.approx(4000.0 * re)
    assert friction_bound(params, 4000.0, 3000.0, 1.0) == pytest.approx(re * math.sqrt(4000.0**2 - 3000.0**2))
    assert friction_bound(params, 4000.0, 5000.0, 1.0) == 0.0  # clipped sqrt argument
    kept = friction_bound(params, 4000.0, 5000.0, 1.0, lateral_budget=0.85)
    assert kept == pytest.approx(re * 4000.0 * math.sqrt(1 - 0.85**2))


def test_torque_bounds_intersection_and_rate_reconciliation(params: VehicleParams) -> None:
    mot = params.motor
    b = torque_bounds(params, (20.0, 20.0), (4500.0, 4500.0), (0.0, 0.0), 1.0, (0.0, 0.0), 0.01, 1.0)
    step = mot.torque_rate_limit_nmps * 0.01
    assert b.t_min == (-step, -step) and b.t_max == (step, step)
    b2 = torque_bounds(params, (40.0, 40.0), (4500.0, 4500.0), (0.0, 0.0), 1.0, (1000.0, -900.0), 0.01, 1.0)
    pw = mot.power_limit_w * params.rolling_radius_m / 40.0
    assert b2.t_max[0] == pytest.approx(min(pw, 1000.0 + step))
    assert b2.t_min[1] == pytest.approx(max(-mot.peak_regen_torque_nm, -pw, -900.0 - step))
    # friction collapses below the last command by more than one rate step: the rate limit wins
    b3 = torque_bounds(params, (20.0, 20.0), (600.0, 4500.0), (0.0, 0.0), 1.0, (1500.0, 0.0), 0.01, 1.0)
    assert b3.rate_reconciled == (True, False)
    assert b3.t_min[0] == b3.t_max[0] == pytest.approx(1500.0 - step)
    for lo, hi in zip(b3.t_min, b3.t_max):
        assert lo <= hi


def test_the_measured_caps_follow_the_kinematics() -> None:
    """beta_dot = a_y / vx - r: the saturated cap leaves (|a_y| + margin) / vx, the sideslip's headroom takes
    gain x excess off a_y / vx (so tracking it brings the excess back at that rate) and the cap never goes below
    zero; no speed or an infinite headroom, no cap."""
    assert measured_yaw_cap(10.0, -4.0, 0.5) == pytest.approx(0.45)
    head = sideslip_headroom(10.0, math.radians(2.0), 2.0)
    assert measured_yaw_cap(10.0, -4.0, head) == pytest.approx(0.4 - 2.0 * math.radians(2.0))
    assert measured_yaw_cap(10.0, 0.1, sideslip_headroom(10.0, 0.5, 2.0)) == 0.0
    assert math.isinf(measured_yaw_cap(0.0, 4.0, head)) and math.isinf(measured_yaw_cap(-1.0, 4.0, 0.5))
    assert math.isinf(measured_yaw_cap(10.0, 4.0, math.inf))


def test_the_saturated_cap_is_continuous_where_the_reference_yields_to_the_limiter() -> None:
    """While saturated the headroom above the measured a_y is the margin x share inside the limiter's bound and
    the sideslip's (negative) headroom beyond it, as the controller combines them. With the share (1 at beta_ss,
    0 at the bound) the two meet at zero: across the bound the cap moves by no more than its slope (margin /
    (vx lim), and the yield's gain) times the sideslip's step; with the full margin it stepped by margin / vx. At
    80 km/h on mu 0.39: 1.3 deg/s."""
    vx, ay, margin, gain = 22.2, 2.75, 0.5, 2.0
    lim = math.radians(2.0) * 0.39
    step = 1e-5
    outward = np.arange(-lim, 2.0 * lim, step)

    def cap(o: float, share: float) -> float:
        head = margin * share
        if o > lim:
            head = min(head, sideslip_headroom(vx, o - lim, gain))
        return measured_yaw_cap(vx, ay, head)

    caps = np.array([cap(o, cap_margin_share(o, lim)) for o in outward])
    slope = max(margin / (vx * lim), gain)
    assert np.max(np.abs(np.diff(caps))) <= slope * step * 1.01
    assert cap_margin_share(-0.01, lim) == 1.0 and cap_margin_share(0.0, lim) == 1.0
    assert cap_margin_share(lim, lim) == 0.0 and cap_margin_share(3.0 * lim, lim) == 0.0
    assert cap_margin_share(0.5 * lim, lim) == pytest.approx(0.5)
    assert cap(lim, 1.0) - cap(lim + step, 1.0) == pytest.approx(margin / vx, rel=1e-3)  # the full margin's step


def test_the_headroom_tightens_at_once_and_is_let_go_at_the_release_rate() -> None:
    """A lower headroom is taken at once; a higher one, or none (inf), is approached at release x dt per cycle."""
    assert released_headroom(0.5, -0.3, 2.0, 0.01) == -0.3
    assert released_headroom(-0.3, 0.5, 2.0, 0.01) == pytest.approx(-0.28)
    assert released_headroom(0.49, 0.5, 2.0, 0.01) == 0.5
    h = 0.0
    for _ in range(50):
        h = released_headroom(h, math.inf, 2.0, 0.01)
    assert h == pytest.approx(1.0)  # 0.5 s at 2 m/s^3
    assert math.isinf(released_headroom(math.inf, math.inf, 2.0, 0.01))
