"""The simulated car's anti-lock brakes (``[brakes] anti_lock``, :mod:`sim.antilock`): straight stops from 90 km/h
with 1 g asked for, the passive car (equal split, the driver's regeneration on the rear motors)."""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from sim.antilock import AntiLockBrakes, AntiLockConfig
from sim.maneuvers import Maneuver
from sim.schedule import Schedule
from tvhil.config.vehicle import default_vehicle_path, load_vehicle
from tvhil.errors import ConfigError
from tvhil.lab.batch import simulate

G = 9.81
T_BRAKE_S = 0.5


@lru_cache(maxsize=None)
def _stop(mu: float, anti_lock: bool) -> tuple[float, float]:
    """(mean deceleration / (mu g) while the car is above 3 m/s, the lowest wheel slip ratio meanwhile)."""
    p0 = load_vehicle()
    p = p0.with_overrides(brakes=dataclasses.replace(p0.brakes, anti_lock=anti_lock))
    man = Maneuver("straight-stop", 3.0, lambda t, st: 0.0, T_BRAKE_S, T_BRAKE_S,
                   decel_mps2=lambda t: G if t >= T_BRAKE_S else 0.0)
    tr = simulate(p, man, 25.0, None, mu=Schedule.const(mu)).trace
    braking = (tr["t_s"] > T_BRAKE_S + 0.3) & (tr["vx_mps"] > 3.0)
    kappa = np.stack([tr[f"kappa_{w}"][braking] for w in ("fl", "fr", "rl", "rr")])
    return float(-np.mean(tr["ax_mps2"][braking]) / (mu * G)), float(kappa.min())


@pytest.mark.parametrize("mu", [0.2, 0.5])
def test_on_a_slippery_road_no_wheel_locks_and_the_car_stops_sooner(mu: float) -> None:
    """Without ABS every wheel locks (slip -1) and the car slides at 0.8 mu g; with it the slip stays within a few
    tenths of the tyre's peak (0.155 mu; the modulation overshoots to -0.26 on ice) and the car decelerates at the
    road's grip."""
    decel_locked, kappa_locked = _stop(mu, False)
    decel_abs, kappa_abs = _stop(mu, True)
    assert kappa_locked < -0.99
    assert kappa_abs > -0.35
    assert decel_abs >= 0.95 and decel_abs >= 1.15 * decel_locked


def test_on_a_dry_road_it_brakes_harder_than_locked_front_wheels() -> None:
    """1 g asked for on mu 1: the front wheels lock without ABS (0.76 g); with it 0.87 g and no wheel past -0.15."""
    decel_locked, kappa_locked = _stop(1.0, False)
    decel_abs, kappa_abs = _stop(1.0, True)
    assert kappa_locked < -0.99 and kappa_abs > -0.15
    assert decel_abs > decel_locked + 0.05


def test_it_leaves_a_rolling_wheel_and_driving_torque_alone() -> None:
    """Below the release slip nothing is capped; positive motor torque is never touched; below its speed the ABS
    lets go."""
    abs_ = AntiLockBrakes(0.01)
    v = 20.0
    brakes, motors = abs_.step((v * 0.98,) * 4, (v,) * 4, (500.0, 500.0, 100.0, 100.0), (-300.0, 200.0))
    assert brakes == (500.0, 500.0, 100.0, 100.0) and motors == (-300.0, 200.0) and not any(abs_.active)
    # the rear-left wheel slips beyond the release threshold: its brake gives way first, then its regeneration
    slip = (v, v, v * (1.0 - 1.5 * AntiLockConfig().release_slip), v)
    brakes, motors = abs_.step(slip, (v,) * 4, (500.0, 500.0, 100.0, 100.0), (-300.0, 200.0))
    cap = (1.0 - AntiLockConfig().dump_fraction) * 400.0
    assert brakes[2] == 100.0 and motors[0] == pytest.approx(-(cap - 100.0)) and motors[1] == 200.0
    assert abs_.active == (False, False, True, False)
    brakes, motors = abs_.step((0.0,) * 4, (1.0,) * 4, (500.0, 500.0, 100.0, 100.0), (-300.0, 200.0))
    assert brakes == (500.0, 500.0, 100.0, 100.0) and not any(abs_.active)


def test_the_switch_is_validated(tmp_path: Path) -> None:
    """``[brakes] anti_lock`` takes a TOML boolean; anything else is an error that names the key."""
    text = default_vehicle_path().read_text().replace("anti_lock = true", 'anti_lock = "yes"')
    path = tmp_path / "car.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="brakes.anti_lock"):
        load_vehicle(path)
