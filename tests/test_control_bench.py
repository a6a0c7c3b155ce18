"""The benchmark functions (figures are reported by ``tvhil bench``; timing targets are not asserted here)."""

from __future__ import annotations

import math

from tvhil.lab.bench.controller import bench_allocation, bench_controller, run_all, sine_with_dwell
from tvhil.config.vehicle import VehicleParams


def test_sine_with_dwell_shape() -> None:
    a = 1.0
    assert sine_with_dwell(-0.1, a) == 0.0
    assert sine_with_dwell(0.25 / 0.7, a) == 1.0 or abs(sine_with_dwell(0.25 / 0.7, a) - 1.0) < 1e-12
    assert sine_with_dwell(0.75 / 0.7 + 0.25, a) == -a  # dwell
    assert sine_with_dwell(1.0 / 0.7 + 0.5 + 0.01, a) == 0.0


def test_bench_functions_return_their_figures(params: VehicleParams) -> None:
    al = bench_allocation(params, n_cycles=600)
    for key in ("osqp_solve_p50_us", "osqp_solve_p99_us", "osqp_allocate_p99_us", "exact_solve_p50_us",
                "exact_solve_p99_us", "time_ratio_solve_p50", "max_torque_diff_nm"):
        assert math.isfinite(al[key]) and al[key] >= 0.0
    assert al["problems"] > 300 and al["fallbacks"] == 0
    assert al["max_torque_diff_nm"] < 0.5
    ct = bench_controller(params, n_cycles=600)
    assert ct["cycles"] == 600 and ct["fallbacks"] == 0 and ct["step_p99_us"] >= ct["step_p50_us"] > 0
    quick = run_all(quick=True, n_cycles=300)
    assert set(quick) == {"allocation", "controller", "targets_us"}
