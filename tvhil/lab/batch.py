"""Batch simulation without CAN: the simulated car and a controller called directly, in lockstep.
Design notes: docs/design/lab.md."""

from __future__ import annotations

from dataclasses import dataclass

from sim import PLANT_DT_S
from sim.maneuvers import Maneuver, build_maneuver
from sim.schedule import RoadFriction, Schedule
from sim.vehicle import SimulatedVehicle
from tvhil.control.base import Controller, EqualSplit
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.trace import Trace


@dataclass
class SimResult:
    """A finished run: its trace (one row per recorded plant step) and the maneuver it ran."""

    trace: Trace
    maneuver: Maneuver
    controller: str
    speed_mps: float


def simulate(
    params: VehicleParams,
    maneuver: str | Maneuver,
    speed_mps: float,
    controller: Controller | None = None,
    mu: RoadFriction | Schedule | None = None,
    grade: Schedule | None = None,
    wind: Schedule | None = None,
    plant_dt_s: float = PLANT_DT_S,
    control_dt_s: float = 0.01,
    record_every: int = 1,
    sensor_seed: int | None = None,
) -> SimResult:
    """Run ``maneuver`` at ``speed_mps`` with ``controller`` (default: the equal split) and return the trace.
    ``sensor_seed``: the seed of the car's sensor noise (default: the vehicle file's ``[sensors] seed``)."""
    man = build_maneuver(maneuver, params, speed_mps) if isinstance(maneuver, str) else maneuver
    ctrl = controller if controller is not None else EqualSplit(params)
    ctrl.reset()
    car = SimulatedVehicle(params, man, speed_mps, mu, grade, wind, plant_dt_s, control_dt_s, record_every,
                           sensor_seed=sensor_seed)
    while not car.done:
        inputs = car.sense()
        out = ctrl.step(inputs)
        car.advance(out.torque_rl_nm, out.torque_rr_nm, out.status)
    return SimResult(car.trace, man, ctrl.name, speed_mps)
