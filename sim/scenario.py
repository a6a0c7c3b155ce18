"""A run's scenario from command-line style options: vehicle, maneuver, speed, the road's friction (left/right,
along time or distance) and the grade and wind schedules."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sim import PLANT_DT_S
from sim.maneuvers import Maneuver, build_maneuver
from sim.schedule import RoadFriction, Schedule
from tvhil.config import bounds
from tvhil.errors import UsageError
from tvhil.config.vehicle import VehicleParams

if TYPE_CHECKING:  # parsing a scenario does not load the plant
    from sim.vehicle import SimulatedVehicle
    from tvhil.telemetry.trace import Trace


@dataclass
class Scenario:
    """What to simulate (SI units; grade in rad).

    Attributes:
        speed_mps: the ``--speed``: initial and target speed, m/s (a maneuver with ``start_speed_mps`` starts at
            that speed instead and the driver aims at this one: see :attr:`initial_speed_mps`).
        mu: friction under the left and right wheels; ``mu.min()`` is the lowest anywhere (the controller's
            assumed friction by default).
    """

    params: VehicleParams
    maneuver: Maneuver
    speed_mps: float
    mu: RoadFriction
    grade: Schedule
    wind: Schedule

    @classmethod
    def from_options(
        cls,
        params: VehicleParams,
        maneuver: str,
        speed_kph: float,
        mu: str = "1.0",
        grade_pct: str = "0",
        wind_mps: str = "0",
        duration_s: float | None = None,
        record_every: int = 1,
    ) -> "Scenario":
        """Parse and check the options against :mod:`tvhil.config.bounds` (``--speed`` km/h within the DBC's VEH_SPEED
        range, ``--mu`` as :meth:`RoadFriction.parse`, ``--grade`` percent, ``--wind`` m/s, ``--duration`` s, and
        ``--record-every`` plant steps: at most the run's number of steps, so that the trace has a row); a bad one
        is a :class:`UsageError` naming the option and the value."""
        why = bounds.speed_kph().problem(speed_kph)
        if why is not None:
            raise UsageError(f"{bounds.named('--speed', f'{speed_kph:g}')}: {why}")
        speed = speed_kph / 3.6
        road = RoadFriction.parse(mu, "--mu")
        g = Schedule.parse(grade_pct, "--grade", bounds.GRADE_PCT)
        grade = Schedule(list(zip(g.times, [math.atan(v / 100.0) for v in g.values])))
        wind = Schedule.parse(wind_mps, "--wind", bounds.WIND_MPS)
        man = build_maneuver(maneuver, params, speed)
        if duration_s is not None:
            why = bounds.DURATION_S.problem(duration_s)
            if why is not None:
                raise UsageError(f"{bounds.named('--duration', f'{duration_s:g}')}: {why}")
            man.duration_s = duration_s
        steps = int(round(man.duration_s / PLANT_DT_S))
        if steps < 1:
            raise UsageError(f"{bounds.named('--duration', f'{man.duration_s:g}')}: shorter than the plant's "
                             f"{PLANT_DT_S * 1e3:g} ms step")
        if record_every > steps:
            raise UsageError(f"--record-every {record_every}: must be at most the run's {steps:,} plant steps "
                             f"({man.duration_s:g} s at {1e-3 / PLANT_DT_S:g} kHz), or the trace has no row")
        return cls(params, man, speed, road, grade, wind)

    def vehicle(self, control_dt_s: float = 0.01, plant_dt_s: float = PLANT_DT_S, record_every: int = 1,
                trace: Trace | None = None) -> SimulatedVehicle:
        """A fresh simulated car for this scenario (``trace``: see :class:`~sim.vehicle.SimulatedVehicle`)."""
        from sim.vehicle import SimulatedVehicle

        return SimulatedVehicle(
            self.params, self.maneuver, self.speed_mps, self.mu, self.grade, self.wind, plant_dt_s, control_dt_s,
            record_every, trace=trace,
        )

    @property
    def initial_speed_mps(self) -> float:
        """Speed at t = 0, m/s: the maneuver's ``start_speed_mps`` (launch: 0) or else the ``--speed``."""
        s = self.maneuver.start_speed_mps
        return self.speed_mps if s is None else s
