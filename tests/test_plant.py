"""Physics of the design document's plant (the seed model: linear tyre, friction ellipse, no wheel-spin freedom,
``[tyre] model = "linear"``): loads, steady cornering, resistances, friction ellipse, torque vectoring, motors, and
every deviation from the design document (sim/MODEL.md). The Magic Formula car's physics: tests/test_plant_mf.py."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from tvhil.lab.batch import simulate
from sim.maneuvers import constant
from sim.motor import MotorModel, torque_limits_nm
from sim.plant import V_SLIP_MIN_MPS, Environment, Plant, PlantState
from sim.plant_kernel import VX
from tvhil.control.linear import steady_state_yaw_gain
from tvhil.config.vehicle import VehicleParams


@pytest.fixture()
def params(seed_params: VehicleParams) -> VehicleParams:
    """Every test of this file runs the seed model."""
    return seed_params


@pytest.fixture()
def plant(params: VehicleParams) -> Plant:
    return Plant(params)


# ----------------------------------------------------------------------------------------------- normal loads
@pytest.mark.parametrize("grade", [0.0, 0.05, -0.08])
def test_static_loads_sum_and_axle_split(plant: Plant, params: VehicleParams, grade: float) -> None:
    """At rest, sum F_z = m g cos(theta) and the axle split follows item 6 (grade moves load to the rear)."""
    m, g, h, L = params.mass_kg, params.gravity_mps2, params.cg_height_m, params.wheelbase_m
    fz = plant.normal_loads(0.0, 0.0, 0.0, grade, 0.0)
    assert sum(fz) == pytest.approx(m * g * math.cos(grade), rel=1e-12)
    fzf = (params.lr_m * m * g * math.cos(grade) - h * m * g * math.sin(grade)) / L
    assert fz[0] + fz[1] == pytest.approx(fzf, rel=1e-12)
    # erratum 2: the rear wheels start from F_zr / 2 (not F_zf / 2)
    assert fz[2] == pytest.approx(0.5 * (m * g * math.cos(grade) - fzf), rel=1e-12)
    assert fz[0] == pytest.approx(fz[1]) and fz[2] == pytest.approx(fz[3])


def test_lateral_load_transfer_is_physical(plant: Plant, params: VehicleParams) -> None:
    """Erratum 3: in a left turn (a_y > 0) the right wheels gain load; F_z,R - F_z,L = 2 M_x,axle / t per axle,
    and the roll moment balance sum (F_z,R - F_z,L) t/2 = h m a_y holds."""
    ay = 6.0
    fz = plant.normal_loads(0.0, ay, 20.0, 0.0, 0.0)
    mx = params.cg_height_m * params.mass_kg * ay
    mxf = mx * params.lr_m / params.wheelbase_m
    mxr = mx * params.lf_m / params.wheelbase_m
    assert fz[1] > fz[0] and fz[3] > fz[2]
    assert fz[1] - fz[0] == pytest.approx(2 * mxf / params.track_front_m, rel=1e-12)
    assert fz[3] - fz[2] == pytest.approx(2 * mxr / params.track_rear_m, rel=1e-12)
    roll = (fz[1] - fz[0]) * params.track_front_m / 2 + (fz[3] - fz[2]) * params.track_rear_m / 2
    assert roll == pytest.approx(mx, rel=1e-12)


def test_steady_turn_right_wheels_gain_load(params: VehicleParams) -> None:
    """In a simulated steady left turn the plant's own loads show the transfer 2 M_x/t with a_y = vx r."""
    res = simulate(params, constant(params, 20.0), 20.0)
    tr = res.trace
    i = -1
    ay = tr["ay_mps2"][i]
    assert ay == pytest.approx(tr["vx_mps"][i] * tr["r_rps"][i], rel=2e-3)  # steady: dvy/dt ~ 0
    # the loads of a step come from the previous step's accelerations (one-step lag, MODEL.md)
    mxf = params.cg_height_m * params.mass_kg * tr["ay_mps2"][i - 1] * params.lr_m / params.wheelbase_m
    assert tr["fz_fr_n"][i] - tr["fz_fl_n"][i] == pytest.approx(2 * mxf / params.track_front_m, rel=1e-9)


def test_longitudinal_transfer_uses_cg_acceleration(plant: Plant, params: VehicleParams) -> None:
    """Deviation D4: the plant feeds a_x = dvx/dt - vy r (the CG's acceleration) into the axle loads, and the
    pitch balance F_zf L = l_r m g - h m a_x - h_a F_aero holds with it."""
    st = plant.initial_state(25.0)
    env = Environment()
    for _ in range(3000):
        plant.step(st, 0.03, 300.0, 300.0, env)
    dvx = plant.derivatives(st, env)[0]
    assert abs(st.vy * st.r) > 0.01  # the centripetal term matters in this state
    assert st.ax == pytest.approx(dvx - st.vy * st.r, abs=2e-3)
    fz = plant.normal_loads(st.ax, st.ay, st.vx, 0.0, 0.0)
    m, g, h = params.mass_kg, params.gravity_mps2, params.cg_height_m
    pitch = params.lr_m * m * g - h * m * st.ax - params.aero_height_m * plant.aero_drag_n(st.vx, 0.0)
    assert (fz[0] + fz[1]) * params.wheelbase_m == pytest.approx(pitch, rel=1e-12)


def test_algebraic_loop_one_step_lag(plant: Plant) -> None:
    """The loads used over a step are those of the previous step's mean CG accelerations (MODEL.md)."""
    st = plant.initial_state(20.0)
    env = Environment()
    for _ in range(100):
        plant.step(st, 0.02, 500.0, 500.0, env)
    ax_prev, ay_prev = st.ax, st.ay
    expected = plant.normal_loads(ax_prev, ay_prev, st.vx, 0.0, 0.0)
    plant.step(st, 0.02, 500.0, 500.0, env)
    assert st.fz == pytest.approx(expected, rel=1e-12)
    assert ax_prev > 0  # 1000 N m of drive accelerates the car


# ------------------------------------------------------------------------------------------- steady cornering
@pytest.mark.parametrize("vx", [12.0, 22.0, 33.0])
def test_steady_state_yaw_gain(params: VehicleParams, vx: float) -> None:
    """At small steer (0.1 g) the plant's steady r/delta equals vx/(L + K vx^2) within 1 %.

    Residual sources, all far below 1 %: atan vs linear slip (alpha < 0.5 deg: 3e-5 relative), cos(delta)
    (1e-4), lateral load transfer (no effect: linear tyres are load-independent below saturation), the
    speed driver's residual speed error (checked: measured vx used in the formula).
    """
    amp_deg = math.degrees(params.steering_ratio * 0.1 * 9.81 * (params.wheelbase_m + params.understeer_gradient * vx**2) / vx**2)
    res = simulate(params, constant(params, vx, amplitude_deg=amp_deg, duration_s=10.0), vx)
    tr = res.trace
    r = tr["r_rps"][-1]
    delta = tr["delta_rad"][-1]
    v = tr["vx_mps"][-1]
    assert abs(tr["r_rps"][-1] - tr["r_rps"][-500]) < 1e-4 * abs(r)  # settled
    assert r / delta == pytest.approx(steady_state_yaw_gain(params, v), rel=0.01)
    # understeer: the gain is below the neutral-steer gain vx / L
    assert r / delta < v / params.wheelbase_m


# ------------------------------------------------------------------------------------------------ resistances
def test_coast_down_follows_aero_and_rolling_resistance(params: VehicleParams, plant: Plant) -> None:
    """Flat road, no torque: m dv/dt = -(0.5 rho Cd A v^2 + f m g); closed form v(t) = sqrt(a/b) tan(atan(v0
    sqrt(b/a)) - sqrt(a b) t) with a = f g, b = 0.5 rho Cd A / m. RK4 at 1 ms has error ~1e-12; tolerance 1e-6
    covers the tanh fade of rolling resistance (tanh(v/0.1) = 1 - 1e-80 at v > 10 m/s)."""
    st = plant.initial_state(30.0)
    env = Environment()
    a = params.rolling_resistance_coeff * params.gravity_mps2
    b = 0.5 * params.air_density_kgpm3 * params.drag_coefficient * params.frontal_area_m2 / params.mass_kg
    for _ in range(20000):
        plant.step(st, 0.0, 0.0, 0.0, env)
    t = 20.0
    v_exact = math.sqrt(a / b) * math.tan(math.atan(30.0 * math.sqrt(b / a)) - math.sqrt(a * b) * t)
    assert st.vx == pytest.approx(v_exact, rel=1e-6)
    assert st.vy == 0.0 and st.r == 0.0


def test_head_wind_adds_drag(plant: Plant) -> None:
    """Aero drag uses the air speed vx + V_wind: a 10 m/s head wind at 20 m/s is the drag of 30 m/s."""
    assert plant.aero_drag_n(20.0, 10.0) == pytest.approx(plant.aero_drag_n(30.0, 0.0))
    assert plant.aero_drag_n(5.0, -10.0) < 0  # tail wind faster than the car pushes it


def test_grade_accelerates_downhill(params: VehicleParams, plant: Plant) -> None:
    """On a downhill grade (theta < 0) with no torque: dvx/dt = -g sin(theta) - (F_aero + f m g cos theta)/m."""
    theta = -0.1
    env = Environment(grade_rad=theta)
    vx = 15.0
    fz = plant.normal_loads(0.0, 0.0, vx, theta, 0.0)
    dvx = plant.derivatives(plant.state_at(vx, fz=fz), env)[0]
    m, g = params.mass_kg, params.gravity_mps2
    expected = -g * math.sin(theta) - (plant.aero_drag_n(vx, 0.0) + params.rolling_resistance_coeff * m * g * math.cos(theta)) / m
    assert dvx == pytest.approx(expected, rel=1e-12)
    assert dvx > 0


# --------------------------------------------------------------------------------------------- friction ellipse
def test_no_tyre_force_exceeds_mu_fz(params: VehicleParams, plant: Plant) -> None:
    """Over 5,000 random states (seeded), every wheel's |(Fx, Fy)| <= mu F_z (to float rounding)."""
    rng = random.Random(1234)
    for _ in range(5000):
        vx = rng.uniform(0.0, 60.0)
        vy = rng.uniform(-8.0, 8.0)
        r = rng.uniform(-2.0, 2.0)
        delta = rng.uniform(-0.6, 0.6)
        mu = rng.uniform(0.1, 1.2)
        fz = plant.normal_loads(rng.uniform(-12, 12), rng.uniform(-12, 12), vx, rng.uniform(-0.2, 0.2), 0.0)
        t_rl, t_rr = rng.uniform(-3000, 3000), rng.uniform(-3000, 3000)
        fx, fy, _ = plant.tyre_forces(plant.state_at(vx, vy, r, delta, t_rl, t_rr, fz), Environment.uniform(mu))
        for i in range(4):
            assert math.hypot(fx[i], fy[i]) <= mu * fz[i] * (1 + 1e-12) + 1e-9


# --------------------------------------------------------------------------------------------- torque vectoring
def test_torque_difference_gives_yaw_moment(params: VehicleParams, plant: Plant) -> None:
    """Equal rear torques give no rear yaw moment; a difference dT gives M_z = t_r dT / (2 r_e) (item 9)."""
    vx = 20.0
    fz = plant.normal_loads(0.0, 0.0, vx, 0.0, 0.0)
    env = Environment()
    base = plant.derivatives(plant.state_at(vx, 0.0, 0.0, 0.0, 400.0, 400.0, fz), env)
    assert base[2] == 0.0 and base[1] == 0.0
    dT = 300.0
    d = plant.derivatives(plant.state_at(vx, 0.0, 0.0, 0.0, 400.0 - dT / 2, 400.0 + dT / 2, fz), env)
    mz = params.track_rear_m * dT / (2 * params.rolling_radius_m)
    assert d[2] * params.yaw_inertia_kgm2 == pytest.approx(mz, rel=1e-12)
    assert d[0] == pytest.approx(base[0], rel=1e-12)  # same total drive force


# ------------------------------------------------------------------------------- document errata 5 and 6, 7
def test_front_lateral_force_enters_with_plus_cos_delta(params: VehicleParams, plant: Plant) -> None:
    """Errata 5 and 6: the body-frame sums use +(F_yFL + F_yFR) cos(delta) and the track moments of the front
    forces; a left steer pushes the car left and yaws it left, and at a large steer angle the yaw moment equals
    the full sum over wheels of x_i F_y,i - y_i F_x,i."""
    vx, delta = 15.0, 0.35
    fz = plant.normal_loads(0.0, 0.0, vx, 0.0, 0.0)
    env = Environment()
    d = plant.derivatives(plant.state_at(vx, 0.0, 0.0, delta, fz=fz), env)
    assert d[1] > 0 and d[2] > 0
    fx, fy, _ = plant.tyre_forces(plant.state_at(vx, 0.0, 0.0, delta, fz=fz), Environment())
    c, s = math.cos(delta), math.sin(delta)
    hw = params.track_front_m / 2
    body = [(fx[i] * c - fy[i] * s, fx[i] * s + fy[i] * c) for i in (0, 1)]
    mz = params.lf_m * (body[0][1] + body[1][1]) - hw * body[0][0] + hw * body[1][0]
    assert d[2] * params.yaw_inertia_kgm2 == pytest.approx(mz, rel=1e-12)
    simplified = params.lf_m * (fy[0] + fy[1])  # the document's small-angle form
    assert abs(mz - simplified) > 0.05 * abs(mz)


def test_low_speed_is_finite(plant: Plant) -> None:
    """Erratum 7: at and near standstill the slip denominator is floored at V_SLIP_MIN (1 m/s) and rolling
    resistance fades in, so nothing is singular and a parked car does not creep."""
    st = plant.initial_state(0.0)
    env = Environment()
    for _ in range(2000):
        plant.step(st, 0.3, 0.0, 0.0, env)
    assert all(math.isfinite(v) for v in (st.vx, st.vy, st.r))
    assert abs(st.vx) < 1e-9 and abs(st.r) < 1e-9
    fz = plant.normal_loads(0.0, 0.0, 0.0, 0.0, 0.0)
    _, fy, alpha = plant.tyre_forces(plant.state_at(0.0, 0.5, fz=fz), Environment())
    assert alpha[2] == pytest.approx(math.atan(0.5 / V_SLIP_MIN_MPS))


# ----------------------------------------------------------------------------------------------------- motors
def test_motor_lag_rate_and_limits(params: VehicleParams) -> None:
    """First-order lag (63 % after tau with no rate limit binding), rate limit, torque and power limits."""
    lim = params.motor
    dt = 0.001
    m = MotorModel(lim, dt)
    # a small step: lag only (rate limit 20 N m per ms is not reached by 100 N m * (1 - e^-dt/tau))
    t = 0.0
    n = int(round(lim.response_time_constant_s / dt))
    for _ in range(n):
        t = m.update(t, 100.0, 10.0)
    assert t == pytest.approx(100.0 * (1 - math.exp(-1.0)), rel=1e-9)
    # a big step: the rate limit binds
    t = 0.0
    t1 = m.update(t, 1500.0, 10.0)
    assert t1 == pytest.approx(lim.torque_rate_limit_nmps * dt)
    # torque limits
    for _ in range(2000):
        t = m.update(t, 5000.0, 10.0)
    assert t == pytest.approx(lim.peak_traction_torque_nm, rel=1e-6)
    # power limit at speed: omega = 100 rad/s -> |T| <= 1200 N m
    lo, hi = torque_limits_nm(lim, 100.0)
    assert hi == pytest.approx(lim.power_limit_w / 100.0) and lo == pytest.approx(-lim.peak_regen_torque_nm)
    lo, hi = torque_limits_nm(lim, 150.0)
    assert lo == pytest.approx(-lim.power_limit_w / 150.0)
    assert m.update(hi, 5000.0, 150.0) <= hi + 1e-9
    assert m.update(100.0, float("nan"), 10.0) == 100.0


def test_pose_integrates_heading(params: VehicleParams) -> None:
    """X, Y, heading: a straight run keeps Y = 0 and heading 0; a steady turn's heading rate equals r."""
    res = simulate(params, constant(params, 15.0), 15.0)
    tr = res.trace
    i0 = np.searchsorted(tr["t_s"], 0.9)
    assert abs(tr["y_m"][i0]) < 1e-9 and tr["x_m"][i0] == pytest.approx(15.0 * 0.9, rel=2e-2)
    dpsi = np.gradient(tr["psi_rad"], tr["t_s"])
    assert dpsi[-10] == pytest.approx(tr["r_rps"][-10], rel=1e-4)


def test_state_copy_is_independent() -> None:
    st = PlantState(10.0)
    c = st.copy()
    c.xv[VX] = 3.0
    assert st.vx == 10.0 and c.vx == 3.0
