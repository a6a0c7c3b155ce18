"""The maneuver stream of the MPC benchmark: the problems the controller solves in the maneuver suite.
Design notes: docs/design/lab.md."""

from __future__ import annotations

import time
from itertools import cycle

from tvhil.lab.evaluate import SUITE_MANEUVERS, SUITE_MU
from sim.scenario import Scenario
from sim.vehicle import SimulatedVehicle
from tvhil.lab.bench.mpc import Stream
from tvhil.control.controller import TorqueVectoringController
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput

#: speeds of the stream's rounds, km/h: the suite's 80, then 100
STREAM_SPEEDS_KPH = (80.0, 100.0)


def stream_runs(speeds_kph: tuple[float, ...] = STREAM_SPEEDS_KPH) -> list[tuple[str, float, float]]:
    """The (maneuver, mu, speed km/h) runs of one round of the stream, in order."""
    return [(m, mu, v) for v in speeds_kph for m in SUITE_MANEUVERS for mu in SUITE_MU]


def maneuver_stream(
    params: VehicleParams,
    controller: TorqueVectoringController,
    n_cycles: int,
    step_times_s: list[float] | None = None,
    speeds_kph: tuple[float, ...] = STREAM_SPEEDS_KPH,
) -> list[ControllerOutput]:
    """``n_cycles`` controller steps of the suite's runs (see the design notes); ``step_times_s`` collects the
    wall time of every ``step`` (s). Deterministic: the same outputs after the same ``controller.reset()``."""
    outs: list[ControllerOutput] = []
    for maneuver, mu, speed_kph in cycle(stream_runs(speeds_kph)):
        if len(outs) >= n_cycles:
            break
        sc = Scenario.from_options(params, maneuver, speed_kph, mu=f"{mu:g}")
        controller.reset()      # the prior friction of its configuration: it estimates the road's
        car = SimulatedVehicle(params, sc.maneuver, sc.speed_mps, sc.mu, sc.grade, sc.wind,
                               control_dt_s=controller.dt_s, record_every=1_000_000)
        while not car.done and len(outs) < n_cycles:
            inputs = car.sense()
            t0 = time.perf_counter()
            out = controller.step(inputs)
            if step_times_s is not None:
                step_times_s.append(time.perf_counter() - t0)
            car.advance(out.torque_rl_nm, out.torque_rr_nm, out.status)
            outs.append(out)
    return outs


def make_maneuver_stream(params: VehicleParams) -> Stream:
    """:func:`maneuver_stream` for ``params`` as a :data:`tvhil.lab.bench.mpc.Stream`."""

    def run(ctl: TorqueVectoringController, n: int, step_times_s: list[float]) -> list[ControllerOutput]:
        return maneuver_stream(params, ctl, n, step_times_s)

    return run
