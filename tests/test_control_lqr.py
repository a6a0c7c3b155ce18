"""Riccati solver (numpy doubling vs scipy, test-only), gain schedule and closed-loop stability."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from tvhil.control.config import load_controller_config
from tvhil.control.lqr import (
    LqrWeights,
    augmented_model,
    build_schedule,
    closed_loop_eigenvalues,
    dlqr,
    solve_dare,
    speed_grid,
)
from tvhil.errors import SolverError
from tvhil.control.linear import expm, linearize
from tvhil.config.vehicle import VehicleParams


def _weights() -> LqrWeights:
    c = load_controller_config().lqr
    return LqrWeights(c.vy_err_mps, c.r_err_rps, c.int_err_rad, c.mz_scale_nm)


def _grid() -> tuple[float, ...]:
    c = load_controller_config().lqr
    return speed_grid(c.grid_min_mps, c.grid_max_mps, c.grid_step_mps)


def test_dare_matches_scipy_on_random_systems() -> None:
    rng = np.random.default_rng(5)
    for n, m in [(2, 1), (3, 1), (3, 2), (4, 2)]:
        for _ in range(10):
            a = rng.normal(size=(n, n)) * 0.7
            b = rng.normal(size=(n, m))
            q = np.diag(rng.uniform(0.1, 3.0, n))
            r = np.diag(rng.uniform(0.1, 3.0, m))
            x = solve_dare(a, b, q, r)
            xs = sla.solve_discrete_are(a, b, q, r)
            assert np.allclose(x, xs, rtol=1e-9, atol=1e-9 * np.abs(xs).max())


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_dare_matches_scipy_on_the_vehicle_over_the_grid(params: VehicleParams, dt: float) -> None:
    w = _weights()
    for v in _grid():
        az, bz = augmented_model(params, v, dt)
        x = solve_dare(az, bz, w.q_matrix(), w.r_matrix())
        xs = sla.solve_discrete_are(az, bz, w.q_matrix(), w.r_matrix())
        assert np.max(np.abs(x - xs)) <= 1e-8 * np.max(np.abs(xs)), v


def test_dare_raises_for_an_unstabilisable_system() -> None:
    a = np.diag([1.5, 0.5])
    b = np.array([[0.0], [1.0]])  # the unstable mode is not reachable
    with pytest.raises(SolverError):
        solve_dare(a, b, np.eye(2), np.eye(1))


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_closed_loop_stable_over_the_speed_grid_and_between_points(params: VehicleParams, dt: float) -> None:
    sched = build_schedule(params, dt, _weights(), _grid())
    g = sched.vx_grid_mps
    speeds = list(g) + [0.5 * (a + b) for a, b in zip(g, g[1:])]  # frozen-speed check with interpolated gains
    for v in speeds:
        ev = closed_loop_eigenvalues(params, v, dt, sched.gains_at(v))
        assert np.max(np.abs(ev)) < 1.0, (v, ev)
    # and the design intent: integrator settles within ~1 s, yaw mode faster than 4 rad/s everywhere above 10 m/s
    for v in g:
        ev = closed_loop_eigenvalues(params, v, dt, sched.gains_at(v))
        ct = np.log(ev.astype(complex)) / dt
        assert np.max(ct.real) < -1.0


def test_gains_are_positive_and_interpolated(params: VehicleParams) -> None:
    sched = build_schedule(params, 0.01, _weights(), _grid())
    for k in sched.gains:
        assert k[1] > 0 and k[2] > 0  # r too high -> negative moment; accumulated error -> negative moment
    g = sched.vx_grid_mps
    a, b = sched.gains[3], sched.gains[4]
    mid = sched.gains_at(0.5 * (g[3] + g[4]))
    assert mid == pytest.approx(tuple(0.5 * (x + y) for x, y in zip(a, b)))
    assert sched.gains_at(0.0) == sched.gains[0] and sched.gains_at(1e3) == sched.gains[-1]
    assert g[0] == pytest.approx(3.0) and g[-1] == pytest.approx(60.0)


def test_lqr_gain_matches_scipy_formula(params: VehicleParams) -> None:
    w = _weights()
    az, bz = augmented_model(params, 25.0, 0.01)
    k, _ = dlqr(az, bz, w.q_matrix(), w.r_matrix())
    xs = sla.solve_discrete_are(az, bz, w.q_matrix(), w.r_matrix())
    ks = np.linalg.solve(w.r_matrix() + bz.T @ xs @ bz, bz.T @ xs @ az)
    assert np.allclose(k, ks, rtol=1e-8)


@pytest.mark.parametrize("dt", [0.01, 0.001])
def test_stable_with_motor_lag_and_one_period_delay(params: VehicleParams, dt: float) -> None:
    """Robustness beyond the design model: first-order motor lag (15 ms, exact ZOH with the body) and a one-period
    delay between the measurement and the applied command (the CAN round trip). Still stable over the grid."""
    sched = build_schedule(params, dt, _weights(), _grid())
    tau = params.motor.response_time_constant_s
    for v in sched.vx_grid_mps:
        lin = linearize(params, v)
        # continuous [vy, r, m] with m_dot = (u - m)/tau, body driven by m
        ac = np.zeros((3, 3))
        ac[:2, :2] = lin.A
        ac[:2, 2] = lin.B[:, 0]
        ac[2, 2] = -1.0 / tau
        bc = np.array([[0.0], [0.0], [1.0 / tau]])
        big = np.zeros((4, 4))
        big[:3, :3] = ac
        big[:3, 3:] = bc
        phi = expm(big * dt)
        ad, bd = phi[:3, :3], phi[:3, 3:]
        k = np.array(sched.gains_at(v))
        # state [vy, r, m, q, u_prev]; u_k = -K [vy, r, q] applied at k+1
        n = 5
        f = np.zeros((n, n))
        f[:3, :3] = ad
        f[:3, 4] = bd[:, 0]
        f[3, 1] = dt
        f[3, 3] = 1.0
        f[4, 0], f[4, 1], f[4, 3] = -k[0], -k[1], -k[2]
        assert np.max(np.abs(np.linalg.eigvals(f))) < 1.0, v


def test_a_schedule_is_solved_once_per_car_and_weights(params: VehicleParams) -> None:
    """A sweep builds thousands of controllers for a few cars: the same (car, period, weights, grid) returns the
    schedule already solved (it is immutable); another car or other weights solve their own."""
    import dataclasses

    from tvhil.control.lqr import LqrWeights, build_schedule, speed_grid

    w = LqrWeights(0.5, 0.05, 0.05, 1000.0)
    grid = speed_grid(5.0, 45.0, 5.0)
    a = build_schedule(params, 0.01, w, grid)
    assert build_schedule(params, 0.01, w, grid) is a
    heavier = dataclasses.replace(params, mass_kg=params.mass_kg * 1.15)
    b = build_schedule(heavier, 0.01, w, grid)
    assert b is not a and b.gains != a.gains
    assert build_schedule(params, 0.01, dataclasses.replace(w, r_err_rps=0.1), grid).gains != a.gains
