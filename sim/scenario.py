"""A run's scenario from command-line style options: vehicle, maneuver, speed and the mu/grade/wind schedules."""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.maneuvers import Maneuver, build_maneuver
from sim.schedule import Schedule
from sim.vehicle import SimulatedVehicle
from tvhil.errors import UsageError
from tvhil.params import VehicleParams


@dataclass
class Scenario:
    """What to simulate (SI units; grade in rad)."""

    params: VehicleParams
    maneuver: Maneuver
    speed_mps: float
    mu: Schedule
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
    ) -> "Scenario":
        """Parse and check the options (``--speed`` km/h, ``--mu``, ``--grade`` percent, ``--wind`` m/s)."""
        speed = speed_kph / 3.6
        if not speed > 0:
            raise UsageError("--speed must be > 0 km/h for a maneuver")
        mu_s = Schedule.parse(mu, "--mu")
        if not (0 < mu_s.min() and mu_s.max() <= 2):
            raise UsageError(f"--mu must lie in (0, 2], got {mu}")
        g = Schedule.parse(grade_pct, "--grade")
        if max(abs(g.min()), abs(g.max())) > 100:
            raise UsageError(f"--grade must lie in [-100, 100] percent, got {grade_pct}")
        grade = Schedule(list(zip(g.times, [math.atan(v / 100.0) for v in g.values])))
        wind = Schedule.parse(wind_mps, "--wind")
        man = build_maneuver(maneuver, params, speed)
        if duration_s is not None:
            if not duration_s > 0:
                raise UsageError("--duration must be > 0 s")
            man.duration_s = duration_s
        return cls(params, man, speed, mu_s, grade, wind)

    def vehicle(self, control_dt_s: float = 0.01, plant_dt_s: float = 0.001, record_every: int = 1) -> SimulatedVehicle:
        """A fresh simulated car for this scenario."""
        return SimulatedVehicle(
            self.params, self.maneuver, self.speed_mps, self.mu, self.grade, self.wind, plant_dt_s, control_dt_s,
            record_every,
        )
