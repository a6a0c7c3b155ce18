"""``tvhil bench`` section "plant": the plant alone (simulated s per wall s, Magic Formula against the linear tyre)
and a batch maneuver."""

from __future__ import annotations

import time
from typing import Any


def run(quick: bool) -> dict[str, Any]:
    """Plant alone (the default Magic Formula car with wheel spin at 1 kHz, one kernel call per 10 ms control
    period as the simulated car makes them, no recording; best and median of repeated runs), the same with one
    call per step, and a recorded sine with dwell at 1 kHz (simulated s per wall s). The first call compiles the
    kernel (or loads numba's cache); it is timed apart as ``first_call_s``."""
    import numpy as np

    from dataclasses import replace

    from tvhil.lab.batch import simulate
    from sim.plant import Environment, Plant
    from tvhil.config.vehicle import TyreParams, load_vehicle

    p = load_vehicle()
    n_periods = 300 if quick else 2000
    env = Environment()
    plant = Plant(p, 0.001)
    t0 = time.perf_counter()
    plant.step(plant.initial_state(22.2), 0.0, 0.0, 0.0, env)
    first_call = time.perf_counter() - t0
    deltas = [np.full(10, 0.02), np.full(10, -0.02)]

    def timed_runs(pl: Plant) -> list[float]:
        walls = []
        for _ in range(3 if quick else 7):  # repeated: this machine's other load only slows a run down
            st = pl.initial_state(22.2)
            t0 = time.perf_counter()
            for k in range(n_periods):
                pl.run(st, deltas[(k // 100) % 2], 300.0, 320.0, env)
            walls.append(time.perf_counter() - t0)
        return walls

    walls = timed_runs(plant)
    linear = Plant(replace(p, tyre=TyreParams("linear")), 0.001)
    linear.step(linear.initial_state(22.2), 0.0, 0.0, 0.0, env)
    linear_wall = min(timed_runs(linear))
    n = 10 * n_periods
    wall = min(walls)
    plant_rt = n * 0.001 / wall
    st = plant.initial_state(22.2)
    n1 = n // 4
    t0 = time.perf_counter()
    for k in range(n1):
        plant.step(st, 0.02 if k % 2000 < 1000 else -0.02, 300.0, 320.0, env)
    per_step_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = simulate(p, "sine-with-dwell", 80 / 3.6)
    sim_wall = time.perf_counter() - t0
    sim_s = res.maneuver.duration_s
    return {
        "plant_alone_x_realtime": plant_rt,
        "plant_alone_x_realtime_median": n * 0.001 / sorted(walls)[len(walls) // 2],
        "plant_step_us": wall / n * 1e6,
        "plant_one_call_per_step_us": per_step_wall / n1 * 1e6,
        "linear_tyre_plant_x_realtime": n * 0.001 / linear_wall,
        "magic_formula_cost_over_linear": wall / linear_wall,
        "first_call_s": first_call,
        "tyre_model": p.tyre.model,
        "batch_sine_with_dwell_sim_s": sim_s,
        "batch_sine_with_dwell_wall_s": sim_wall,
        "batch_x_realtime": sim_s / sim_wall,
        "target": "plant alone >= 100x real time with the Magic Formula and wheel spin (issue 16); 10 s maneuver < 1 s",
    }
