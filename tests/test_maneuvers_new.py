"""The launch and brake-in-turn maneuvers and the longitudinal driver (regen first, then friction brakes)."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import pytest

from sim.drivers import (
    BRAKE_FRONT_SHARE,
    STANDSTILL_MPS,
    LongitudinalDemand,
    LongitudinalDriver,
    SpeedDriver,
    brake_split,
)
from sim.maneuvers import MANEUVERS, CircleFollower, build_maneuver, steer_wheel_for_ay
from sim.scenario import Scenario
from tvhil.errors import UsageError
from tvhil.config.vehicle import VehicleParams

V80 = 80.0 / 3.6


def _state(x: float = 0.0, y: float = 0.0, psi: float = 0.0, vx: float = V80, vy: float = 0.0, r: float = 0.0) -> Any:
    """A stand-in for the plant state: only what the drivers read (pose m/rad, velocities m/s, yaw rate rad/s)."""
    return SimpleNamespace(x=x, y=y, psi=psi, vx=vx, vy=vy, r=r)


def _on_circle(radius: float, angle: float, v: float = V80) -> Any:
    """CG on the left-hand circle of ``radius`` around (0, R), ``angle`` rad travelled from the origin, heading
    along the tangent and turning at v / R."""
    return _state(radius * math.sin(angle), radius * (1.0 - math.cos(angle)), angle, v, 0.0, v / radius)


# ------------------------------------------------------------------------------------------------- registry
def test_new_maneuvers_are_registered_and_listed() -> None:
    assert {"launch", "brake-in-turn"} <= set(MANEUVERS)
    with pytest.raises(UsageError) as exc:
        build_maneuver("slalom", None, V80)  # type: ignore[arg-type]
    assert "launch" in str(exc.value) and "brake-in-turn" in str(exc.value)


def test_old_maneuvers_keep_speed_hold(params: VehicleParams) -> None:
    for name in ("constant", "step-steer", "sine-with-dwell", "ramp-steer", "double-lane-change"):
        m = build_maneuver(name, params, V80)
        assert m.start_speed_mps is None and m.torque_demand_nm is None and m.decel_mps2 is None
        assert m.steer_hold_from_s is None


# ------------------------------------------------------------------------------------------------- launch
def test_launch(params: VehicleParams) -> None:
    m = build_maneuver("launch", params, 100.0 / 3.6)
    assert m.start_speed_mps == 0.0 and m.duration_s == 5.0
    assert all(m.steer(t, _state(vx=v)) == 0.0 for t, v in [(0.0, 0.0), (1.0, 5.0), (4.9, 25.0)])
    assert m.torque_demand_nm is not None
    full = 2.0 * params.motor.peak_traction_torque_nm
    assert m.torque_demand_nm(0.2) == 0.0 and m.torque_demand_nm(0.5) == full and m.torque_demand_nm(4.0) == full
    assert m.steer_start_s == 0.5 and m.info["target_kph"] == pytest.approx(100.0)
    sc = Scenario.from_options(params, "launch", 100.0)
    assert sc.initial_speed_mps == 0.0 and sc.speed_mps == pytest.approx(100.0 / 3.6)
    assert Scenario.from_options(params, "step-steer", 60.0).initial_speed_mps == pytest.approx(60.0 / 3.6)


def test_launch_driver_full_torque_until_target_then_holds(params: VehicleParams) -> None:
    m = build_maneuver("launch", params, 20.0)
    drv = LongitudinalDriver(params, 20.0, torque_demand_nm=m.torque_demand_nm, decel_mps2=m.decel_mps2)
    full = 2.0 * params.motor.peak_traction_torque_nm
    assert drv.demand(0.1, 0.0, 0.01) == LongitudinalDemand(0.0, (0.0, 0.0, 0.0, 0.0))
    assert drv.demand(0.6, 0.5, 0.01) == LongitudinalDemand(full, (0.0, 0.0, 0.0, 0.0))
    assert drv.demand(3.0, 19.9, 0.01).torque_sum_nm == full
    held = drv.demand(3.1, 20.0, 0.01)  # target reached: speed hold (road loads only at zero error)
    assert held.torque_sum_nm == pytest.approx(drv.road_load_n(20.0, 0.0) * params.rolling_radius_m)
    assert drv.demand(3.2, 19.5, 0.01).torque_sum_nm < full  # and it stays in speed hold


# ------------------------------------------------------------------------------------------------- brake in turn
def test_brake_in_turn_definition(params: VehicleParams) -> None:
    m = build_maneuver("brake-in-turn", params, V80)
    g = params.gravity_mps2
    radius = V80**2 / (0.5 * g)
    assert m.info["radius_m"] == pytest.approx(radius)
    assert 95.0 < radius < 105.0  # ISO 7975's 100 m circle at 80 km/h
    assert m.info["ay_g"] == 0.5 and m.info["decel_g"] == 0.4
    t_brake = m.info["t_brake_s"]
    assert m.steer_start_s == t_brake == m.steer_hold_from_s and m.duration_s >= t_brake + 2.0
    assert m.decel_mps2 is not None and m.torque_demand_nm is None and m.start_speed_mps is None
    assert m.decel_mps2(0.0) == 0.0 and m.decel_mps2(t_brake - 0.01) == 0.0
    assert m.decel_mps2(t_brake) == pytest.approx(0.4 * g) and m.decel_mps2(m.duration_s) == pytest.approx(0.4 * g)
    assert m.info["steer_ff_deg"] == pytest.approx(math.degrees(steer_wheel_for_ay(params, V80, 0.5 * g)))


def test_brake_in_turn_steering_is_closed_loop_then_held(params: VehicleParams) -> None:
    m = build_maneuver("brake-in-turn", params, V80)
    radius, t_brake = m.info["radius_m"], m.info["t_brake_s"]
    ff = math.radians(m.info["steer_ff_deg"])
    # on the circle, along its tangent: close to the feed-forward (the linear steady state)
    on = m.steer(0.0, _on_circle(radius, 0.0))
    assert on == pytest.approx(ff, rel=0.1)
    # outside the circle the driver steers more to the left, inside less
    assert m.steer(0.001, _state(y=-1.0)) > on > m.steer(0.002, _state(y=1.0))
    # the integral of a steady radial error grows the angle
    t, sw = 0.0, []
    for k in range(300):
        t = 0.01 * k + 0.01
        sw.append(m.steer(t, _state(y=-0.5)))
    assert sw[-1] > sw[0]
    # from t_brake the wheel is held at its value at t_brake, whatever the car does
    at_brake = m.steer(t_brake, _on_circle(radius, V80 * t_brake / radius))
    for tt, st in [(t_brake + 0.001, _state(y=-5.0)), (t_brake + 1.0, _state(y=20.0, vx=10.0)), (6.9, _state())]:
        assert m.steer(tt, st) == at_brake


def test_circle_follower_restarts_when_time_goes_back(params: VehicleParams) -> None:
    f = CircleFollower(params, 100.0, 0.03, hold_from_s=1.0)
    first = [f(0.01 * k, _state(y=-0.5)) for k in range(150)]
    again = [f(0.01 * k, _state(y=-0.5)) for k in range(150)]
    assert first == again


def test_brake_in_turn_needs_a_real_circle(params: VehicleParams) -> None:
    with pytest.raises(UsageError, match="--speed"):
        build_maneuver("brake-in-turn", params, 3.0)


# ------------------------------------------------------------------------------------------------- driver
def test_brake_split() -> None:
    fl, fr, rl, rr = brake_split(1000.0)
    assert (fl, fr, rl, rr) == pytest.approx((350.0, 350.0, 150.0, 150.0))
    assert BRAKE_FRONT_SHARE == 0.7
    assert brake_split(-5.0) == (0.0, 0.0, 0.0, 0.0)
    assert sum(brake_split(800.0, 0.6)[:2]) == pytest.approx(480.0)


def test_speed_hold_matches_speed_driver(params: VehicleParams) -> None:
    old = SpeedDriver(params, V80)
    new = LongitudinalDriver(params, V80)
    for k, vx in enumerate([V80, V80 - 0.5, V80 - 0.2, V80 + 0.3, V80 + 0.1]):
        d = new.demand(0.01 * k, vx, 0.01, 0.02)
        assert d.torque_sum_nm == pytest.approx(old.torque_sum_nm(0.01 * k, vx, 0.01, 0.02))
        assert d.brake_nm == (0.0, 0.0, 0.0, 0.0)


def _expected_split(params: VehicleParams, total_nm: float) -> tuple[float, tuple[float, float, float, float]]:
    """The brake balance kept: front friction brakes take BRAKE_FRONT_SHARE of a braking torque, the rear share
    goes to regen first (down to the motors' limit) and the rest of it to the rear friction brakes."""
    brake = -total_nm
    rear = (1 - BRAKE_FRONT_SHARE) * brake
    regen = min(rear, 2.0 * params.motor.peak_regen_torque_nm)
    f = 0.5 * BRAKE_FRONT_SHARE * brake
    r = 0.5 * (rear - regen)
    return -regen, (f, f, r, r)


def test_speed_hold_brakes_with_the_balance(params: VehicleParams) -> None:
    regen = 2.0 * params.motor.peak_regen_torque_nm
    drv = LongitudinalDriver(params, 10.0)
    d = drv.demand(0.0, 30.0, 0.01)
    assert -regen - 1e-9 <= d.torque_sum_nm < 0.0
    assert sum(d.brake_nm) > 0.0
    assert d.brake_nm[0] == d.brake_nm[1] and d.brake_nm[2] == d.brake_nm[3]
    total = d.torque_sum_nm - sum(d.brake_nm)
    assert sum(d.brake_nm[:2]) == pytest.approx(BRAKE_FRONT_SHARE * -total)
    # the old driver stops at the regen limit
    assert SpeedDriver(params, 10.0).torque_sum_nm(0.0, 30.0, 0.01) == pytest.approx(-regen)


@pytest.mark.parametrize("decel_g", [0.1, 0.4, 0.8])
def test_decel_request_keeps_the_brake_balance_regen_first_on_the_rear(params: VehicleParams, decel_g: float) -> None:
    a = decel_g * params.gravity_mps2
    drv = LongitudinalDriver(params, V80, decel_mps2=lambda t: a if t >= 1.0 else 0.0)
    r_e = params.rolling_radius_m
    regen = 2.0 * params.motor.peak_regen_torque_nm
    assert drv.demand(0.5, V80, 0.01).brake_nm == (0.0, 0.0, 0.0, 0.0)
    d = drv.demand(1.0, V80, 0.01, 0.0)
    total = (drv.road_load_n(V80, 0.0) - params.mass_kg * a) * r_e  # wheel torque for the request, N m
    assert d.torque_sum_nm >= -regen - 1e-9 and min(d.brake_nm) >= 0.0
    assert d.torque_sum_nm - sum(d.brake_nm) == pytest.approx(total)  # motors + brakes give the whole request
    t_sum, brakes = _expected_split(params, total)
    assert d.torque_sum_nm == pytest.approx(t_sum)
    assert d.brake_nm == pytest.approx(brakes)


def test_decel_at_standstill_holds_on_the_brakes(params: VehicleParams) -> None:
    a = 0.4 * params.gravity_mps2
    drv = LongitudinalDriver(params, V80, decel_mps2=lambda t: a)
    d = drv.demand(5.0, 0.5 * STANDSTILL_MPS, 0.01)
    assert d.torque_sum_nm == 0.0
    assert sum(d.brake_nm) == pytest.approx(params.mass_kg * a * params.rolling_radius_m)


def test_coasting_releases_everything(params: VehicleParams) -> None:
    drv = LongitudinalDriver(params, V80, coast_from_s=1.0)
    assert drv.demand(1.0, V80 + 5.0, 0.01) == LongitudinalDemand(0.0, (0.0, 0.0, 0.0, 0.0))
