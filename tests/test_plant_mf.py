"""Physics of the Magic Formula car (the default plant): small-slip linear model, understeer, the tyre's peak,
energy balance, wheel spin, split mu, standstill, and the compiled kernel against the interpreted one.

Each tolerance says where it comes from. Tyre-level checks (the formula itself): tests/test_tyre.py.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from tvhil.lab.batch import simulate
from sim.maneuvers import Maneuver, ramp_steer
from sim.plant import Environment, Plant
from sim.plant_kernel import R, VY
from sim.schedule import RoadFriction
from sim.tyre import coefficient_array, cornering_stiffness_npr, mf_fy0, peak_slip_angle_rad, peak_slip_ratio
from tvhil.control.linear import linearize
from tvhil.config.vehicle import VehicleParams
from tvhil.config.sensors import SensorParams

G = 9.81


@pytest.fixture(scope="module")
def car(params: VehicleParams) -> VehicleParams:
    """The default Magic Formula car with ideal sensors (these tests check the plant, not the sensors)."""
    assert params.tyre.model == "magic_formula"
    return replace(params, sensors=SensorParams.ideal())


def _straight(duration_s: float, torque_nm: float | None = None, start_mps: float | None = None,
              decel_mps2: float | None = None, steer_rad: float = 0.0, name: str = "straight") -> Maneuver:
    """A maneuver with constant steering, an optional open-loop torque or deceleration request."""
    return Maneuver(
        name, duration_s, lambda _t, _st: steer_rad, 0.0, 0.0, start_speed_mps=start_mps,
        torque_demand_nm=(lambda _t: torque_nm) if torque_nm is not None else None,
        decel_mps2=(lambda _t: decel_mps2) if decel_mps2 is not None else None,
    )


# ------------------------------------------------------------------------------------- small-slip linear model
def _lateral(plant: Plant, vx: float, vy: float, r: float, delta: float) -> np.ndarray:
    st = plant.state_at(vx, vy, r, delta)
    d = plant.derivatives(st, Environment())
    return np.array([d[VY], d[R]])


@pytest.mark.parametrize("vx", [10.0, 20.0, 35.0])
def test_small_slip_jacobian_matches_linearize(car: VehicleParams, vx: float) -> None:
    """At small slip (relaxed slips at their steady values) the Magic Formula car's lateral/yaw Jacobian equals
    ``tvhil model linearize``'s A and E within 3 %: the tyre set's cornering stiffness at the static loads is the
    vehicle's C_alpha (tests/test_tyre.py, 1 %), and what remains is the slope of the formula at its small
    horizontal shifts S_Hy (mirrored left/right) and cos(delta) (h = 1e-4 rad: 1e-8)."""
    plant = Plant(car)
    lm = linearize(car, vx)
    h = 1e-4
    a_num = np.column_stack([
        (_lateral(plant, vx, h, 0.0, 0.0) - _lateral(plant, vx, -h, 0.0, 0.0)) / (2 * h),
        (_lateral(plant, vx, 0.0, h, 0.0) - _lateral(plant, vx, 0.0, -h, 0.0)) / (2 * h),
    ])
    e_num = (_lateral(plant, vx, 0.0, 0.0, h) - _lateral(plant, vx, 0.0, 0.0, -h)) / (2 * h)
    np.testing.assert_allclose(a_num[:, 0], lm.A[:, 0], rtol=0.03)
    np.testing.assert_allclose(a_num[1, 1], lm.A[1, 1], rtol=0.03)
    # A(1,2) = -(l_f C_f - l_r C_r)/(m vx) - vx is dominated by -vx; compare its tyre part
    tyre_part_num = a_num[0, 1] + vx
    tyre_part = lm.A[0, 1] + vx
    assert tyre_part_num == pytest.approx(tyre_part, rel=0.03)
    np.testing.assert_allclose(e_num, lm.E[:, 0], rtol=0.03)


def test_torque_difference_gives_its_yaw_moment_through_the_wheels(car: VehicleParams) -> None:
    """Item 9 through the wheel-spin freedom: a steady rear torque difference dT gives the rear yaw moment
    t_r dT / (2 r_e) once the wheels have settled (their inertia matters only in transients): within 1 %, the
    rolling-resistance share of the wheels' forces being below 0.5 %."""
    plant = Plant(car)
    st = plant.initial_state(20.0)
    env = Environment()
    dT = 300.0
    for _ in range(1500):
        plant.step(st, 0.0, 250.0 - dT / 2, 250.0 + dT / 2, env)
    plant.record_forces(st, env)
    mz = car.track_rear_m * dT / (2 * car.rolling_radius_m)
    assert st.mz_rear_nm == pytest.approx(mz, rel=0.01)


# --------------------------------------------------------------------------------- understeer and the peak
@pytest.fixture(scope="module")
def ramp(car: VehicleParams) -> dict[str, np.ndarray]:
    """ISO 4138 constant-speed ramp steer at 100 km/h, 13.5 deg/s, equal split."""
    v = 100 / 3.6
    res = simulate(car, ramp_steer(car, v, duration_s=12.0), v, record_every=10)
    tr = res.trace
    return {c: tr[c] for c in tr.columns}


def test_understeer_gradient_from_ramp_steer_matches_k(car: VehicleParams, ramp: dict[str, np.ndarray]) -> None:
    """ISO 4138: at constant speed delta = L / R + K a_y with R = v^2 / a_y, so d delta / d a_y = L / v^2 + K.
    Fitted below 2 m/s^2 (0.2 g), K matches the vehicle's K = m (l_r C_r - l_f C_f) / (L C_f C_r) within 15 %:
    the cornering stiffness matches C_alpha within 1 % at the static loads, but the lateral load transfer
    (12 % of a front wheel's load at 2 m/s^2) lowers each axle's sum through the formula's load sensitivity,
    and the ramp is not perfectly quasi-static (13.5 deg/s)."""
    ay = ramp["ay_mps2"]
    delta = ramp["delta_rad"]
    v = ramp["vx_mps"]
    sel = (ay > 0.5) & (ay < 2.0)
    assert sel.sum() > 20
    slope = np.polyfit(ay[sel], delta[sel], 1)[0]
    k_fit = slope - car.wheelbase_m / float(np.mean(v[sel])) ** 2
    assert k_fit == pytest.approx(car.understeer_gradient, rel=0.15)
    assert k_fit > 0  # understeer


def test_ramp_steer_reaches_the_tyres_peak_not_a_cap(car: VehicleParams, ramp: dict[str, np.ndarray]) -> None:
    """The car's lateral acceleration grows to the tyres' own peak: the maximum a_y lies within 10 % of the four
    tyres' peak lateral forces at the static loads over m (the formula's peak friction PDY1 + PDY2 dfz, lowered by
    the load transfer), and the front slip angle there is past the linear tyre's 3-4 deg cap, near the
    formula's peak slip angle."""
    cf = coefficient_array(car.tyre.front)
    cr = coefficient_array(car.tyre.rear)
    fzf, fzr = (f / 2 for f in car.static_axle_loads_n)
    a_f = peak_slip_angle_rad(cf, fzf)
    a_r = peak_slip_angle_rad(cr, fzr)
    peak = 2 * (abs(mf_fy0(cf, fzf, a_f, 1.0)) + abs(mf_fy0(cr, fzr, a_r, 1.0))) / car.mass_kg
    ay = ramp["ay_mps2"]
    i = int(np.argmax(ay))
    assert ay[i] == pytest.approx(peak, rel=0.10)
    alpha_f = abs(ramp["alpha_fl_rad"][i] + ramp["alpha_fr_rad"][i]) / 2
    assert math.degrees(alpha_f) > 4.0
    assert math.degrees(a_f) > 5.0  # the tyre itself peaks well beyond the linear model's saturation


# ------------------------------------------------------------------------------------------------- energy
@pytest.mark.parametrize("case", ["launch-mu1", "launch-mu0.3", "brake-in-turn"])
def test_energy_balance(car: VehicleParams, case: str) -> None:
    """Motor work = kinetic energy change (body and wheels) + slip losses + resistances + friction brakes, within
    1 % of the motor work (the ledger's integrals share the RK4 step, so the balance is exact to the integration
    error, about 1e-6 here)."""
    from sim.maneuvers import brake_in_turn
    from sim.vehicle import SimulatedVehicle

    if case == "brake-in-turn":
        man = brake_in_turn(car, 60 / 3.6)
        car_run = SimulatedVehicle(car, man, 60 / 3.6, record_every=1000)
    else:
        mu = 1.0 if case == "launch-mu1" else 0.3
        man = _straight(4.0, torque_nm=2 * car.motor.peak_traction_torque_nm, start_mps=0.0)
        car_run = SimulatedVehicle(car, man, 40.0, mu=RoadFriction.uniform(mu), record_every=1000)
    ke0 = car_run.plant.kinetic_energy_j(car_run.state)
    while not car_run.done:
        car_run.sense()
        car_run.advance(car_run.torque_sum_nm / 2, car_run.torque_sum_nm / 2)
    st = car_run.state
    e = st.energy_j
    dke = car_run.plant.kinetic_energy_j(st) - ke0
    rhs = dke + e["slip"] + e["resistances"] + e["brakes"]
    scale = max(abs(e["motor"]), abs(dke), 1.0)
    assert abs(e["motor"] - rhs) < 0.01 * scale
    assert e["slip"] > 0 and e["resistances"] > 0
    if case == "brake-in-turn":
        assert e["brakes"] > 0


# ----------------------------------------------------------------------------------------- wheel spin, split mu
def test_torque_beyond_grip_spins_the_wheels(car: VehicleParams) -> None:
    """Launch on mu 0.3 with full torque (1.6 kN m a wheel against about 0.3 x 4.6 kN x 0.33 m = 0.45 kN m of
    grip): the rear slip ratio runs far beyond the tyre's peak slip (above 3 times it over the last 2 s), the
    front wheels roll (|kappa| < 0.01), and the wheel speeds on the bus show the spin."""
    man = _straight(4.0, torque_nm=2 * car.motor.peak_traction_torque_nm, start_mps=0.0)
    res = simulate(car, man, 40.0, mu=RoadFriction.uniform(0.3), record_every=10)
    tr = res.trace
    late = tr["t_s"] > 2.0
    peak = peak_slip_ratio(coefficient_array(car.tyre.rear), car.static_axle_loads_n[1] / 2, 0.3)
    assert np.min(tr["kappa_rl"][late]) > 3 * peak
    assert np.max(np.abs(tr["kappa_fl"][late])) < 0.01
    assert tr["omega_rl_rps"][-1] * car.rolling_radius_m > 1.5 * tr["vx_mps"][-1]
    # the car accelerates at about what mu 0.3 on the rear axle allows, not what the motors ask for
    ax = float(np.mean(tr["ax_mps2"][late]))
    assert 0.3 * G * 0.3 < ax < 0.3 * G * 0.7


def test_split_mu_launch_yaws_the_passive_car_toward_the_low_mu_side(car: VehicleParams) -> None:
    """Equal torques on split mu (left 0.2, right 1.0): the right wheel puts down about five times the left
    wheel's force, so the yaw moment (t_r / 2)(F_xRR - F_xRL) > 0 turns the car LEFT, toward the low-mu side.
    (The issue text says "toward the high-mu side"; that holds for split-mu braking, where the high-mu side's
    larger braking force pulls that side back. See sim/MODEL.md.)"""
    man = _straight(3.0, torque_nm=2 * car.motor.peak_traction_torque_nm, start_mps=0.0)
    res = simulate(car, man, 40.0, mu=RoadFriction.parse("0.2/1.0", "--mu"), record_every=10)
    tr = res.trace
    assert tr["psi_rad"][-1] > math.radians(2.0)
    assert np.mean(tr["fx_rr_n"][10:]) > 3 * np.mean(tr["fx_rl_n"][10:])


# ------------------------------------------------------------------------------------------------ low speed
def test_car_at_rest_holds_under_a_small_negative_torque(car: VehicleParams) -> None:
    """A parked car with -50 N m on each rear motor stays where it is: regeneration holds a wheel at rest and
    never drives it backwards (no creep: under 1 mm in 5 s)."""
    plant = Plant(car)
    st = plant.initial_state(0.0)
    env = Environment()
    for _ in range(5000):
        plant.step(st, 0.0, -50.0, -50.0, env)
    assert abs(st.x) < 1e-3 and abs(st.vx) < 1e-4
    assert all(math.isfinite(v) for v in st.xv)


def test_a_stop_from_speed_ends_at_zero_not_in_reverse(car: VehicleParams) -> None:
    """Braking at 0.5 g from 15 m/s to a stop and holding: the car stops and stays. What moves it back after the
    stop is only the braked tyres' longitudinal deflection springing back (sigma_x |kappa| = 0.25 m x 0.05 at the
    rear: about 1 cm; under 2 cm allowed); after that no creep (the decaying spring-back stays within 1 mm over the
    last 2 s) and zero speed."""
    man = _straight(6.0, start_mps=15.0, decel_mps2=0.5 * G)
    res = simulate(car, man, 15.0, record_every=10)
    tr = res.trace
    x = tr["x_m"]
    i_stop = int(np.argmax(x))
    assert tr["t_s"][i_stop] < 4.0  # 15 m/s at 0.5 g: 3.1 s
    assert x[i_stop] - x[-1] < 0.02
    last = tr["t_s"] > 4.0
    assert np.ptp(x[last]) < 1e-3
    assert abs(tr["vx_mps"][-1]) < 1e-3
    assert np.all(np.isfinite(tr["kappa_rl"]))


@pytest.mark.parametrize("speed_mps", [0.0, 0.3, 2.0])
def test_crawling_at_full_lock_stays_finite(car: VehicleParams, speed_mps: float) -> None:
    """Standstill and crawling with the steering at full lock (540 deg at the wheel, 38.6 deg at the road) and
    a small drive torque: no NaN, no reverse creep, and the car turns at its geometric yaw rate once rolling."""
    lock = math.radians(car.max_steer_wheel_deg)
    man = _straight(6.0, torque_nm=150.0 if speed_mps > 0 else None, start_mps=speed_mps, steer_rad=lock)
    res = simulate(car, man, max(speed_mps, 0.01), record_every=10)
    tr = res.trace
    for c in ("vx_mps", "vy_mps", "r_rps", "omega_rl_rps", "kappa_rl", "alpha_fl_rad"):
        assert np.all(np.isfinite(tr[c])), c
    assert tr["vx_mps"].min() > -0.01
    if speed_mps > 0.5:
        delta = tr["delta_rad"][-1]
        r_geo = tr["vx_mps"][-1] * math.tan(delta) / car.wheelbase_m
        assert tr["r_rps"][-1] == pytest.approx(r_geo, rel=0.15)


# ---------------------------------------------------------------------------------- compiled and interpreted
_SNIPPET = """
import json, numpy as np
from dataclasses import replace
from tvhil.lab.batch import simulate
from sim.schedule import RoadFriction
from tvhil.config.vehicle import load_vehicle
from tvhil.config.sensors import SensorParams
p = replace(load_vehicle(), sensors=SensorParams.ideal())
res = simulate(p, "sine-with-dwell", 80 / 3.6, mu=RoadFriction.parse("0.5/0.9", "mu"), record_every=100)
tr = res.trace
print(json.dumps({c: tr[c].tolist() for c in ("vx_mps", "vy_mps", "r_rps", "omega_rl_rps", "kappa_rr", "fy_fl_n")}))
"""


def test_compiled_kernel_equals_the_interpreted_source() -> None:
    """The plant compiled by numba and the same source run by the interpreter (NUMBA_DISABLE_JIT=1) give the same
    run to 1e-9 relative (LLVM may contract a * b + c into one rounding; nothing else differs)."""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", _SNIPPET], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    interpreted = json.loads(out.stdout)
    compiled_out = subprocess.run([sys.executable, "-c", _SNIPPET], capture_output=True, text=True, timeout=600)
    assert compiled_out.returncode == 0, compiled_out.stderr[-2000:]
    compiled = json.loads(compiled_out.stdout)
    for c, values in interpreted.items():
        np.testing.assert_allclose(compiled[c], values, rtol=1e-9, atol=1e-9, err_msg=c)


def test_kernel_is_compiled_in_process() -> None:
    """The tests' own process runs the compiled kernel unless NUMBA_DISABLE_JIT is set."""
    from sim import plant_kernel

    compiled = hasattr(plant_kernel.step, "signatures")
    assert compiled == (os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0"))


def test_cornering_stiffness_of_the_default_set_is_the_vehicles(car: VehicleParams) -> None:
    """The shipped tyre's cornering stiffness at the static wheel loads is the vehicle file's per-axle C_alpha / 2
    within 3 % (the issue's bound), so the controller's linear design holds at small slip."""
    fzf, fzr = (f / 2 for f in car.static_axle_loads_n)
    kf = cornering_stiffness_npr(coefficient_array(car.tyre.front), fzf)
    kr = cornering_stiffness_npr(coefficient_array(car.tyre.rear), fzr)
    assert kf == pytest.approx(car.c_alpha_front_npr / 2, rel=0.03)
    assert kr == pytest.approx(car.c_alpha_rear_npr / 2, rel=0.03)


@pytest.mark.parametrize("kmh", [50.0, 80.0, 120.0])
def test_brake_in_turn_holds_its_circle_then_brakes_at_0_4_g(car: VehicleParams, kmh: float) -> None:
    """ISO 7975 on the Magic Formula car: the path follower settles the 0.5 g circle before the brakes (mean a_y over
    the last second within 0.45-0.55 g: the follower's feed-forward is the linear steady state, its feedback the
    rest), the driver's 0.4 g request gives 0.4 g within 0.05 g (the resistances add, the front wheels' slip
    takes a little), and the passive car with the brake balance kept (70 % front, regen on the rear within its 30 %)
    stays stable: |beta| < 5 deg."""
    from sim.maneuvers import brake_in_turn

    v = kmh / 3.6
    man = brake_in_turn(car, v)
    tr = simulate(car, man, v, record_every=10).trace
    t = tr["t_s"]
    t_brake = float(man.info["t_brake_s"])
    circle = (t > t_brake - 1.0) & (t < t_brake)
    assert 0.45 * G < float(np.mean(tr["ay_mps2"][circle])) < 0.55 * G
    braking = (t > t_brake + 0.3) & (t < t_brake + 1.0) & (tr["vx_mps"] > 1.0)
    assert float(np.mean(-tr["ax_mps2"][braking])) == pytest.approx(0.4 * G, abs=0.05 * G)
    assert np.degrees(np.max(np.abs(tr["beta_rad"]))) < 5.0


def test_a_diverging_state_is_a_model_error_not_a_traceback_further_on(params: VehicleParams) -> None:
    """A state that leaves the finite numbers (parameters that make the model diverge) stops the car at once
    with one :class:`~tvhil.errors.ModelError` naming the time, instead of NaN reaching the sensors (whose
    quantisation raised a bare ValueError) or the trace."""
    from sim.plant_kernel import VX
    from sim.scenario import Scenario
    from tvhil.errors import ModelError, TvhilError

    car = Scenario.from_options(params, "constant", 80.0, duration_s=1.0).vehicle()
    car.advance(50.0, 50.0)
    rows = car.trace.count
    car.state.xv[VX] = math.nan
    with pytest.raises(ModelError, match=r"not finite after t = 0\.020 s \(vx nan m/s") as exc:
        car.advance(50.0, 50.0)
    assert isinstance(exc.value, TvhilError) and car.trace.count == rows  # no NaN row recorded
