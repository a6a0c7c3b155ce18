"""The MPC's QP itself: pattern and cost construction, the OSQP solution against dense exact solvers (SLSQP, a KKT
solve), the predicted states against the linear model simulated forward, the terminal cost (MPC = LQR when nothing
is active), the steering/reference/target vectors against the reused laws, and the sparse OSQP wrapper (status
codes, checks before OSQP, silence)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from tvhil.lab.bench.controller import LinearVehicle, sine_with_dwell
from tvhil.control.lqr import dlqr, solve_dare
from tvhil.control.mpc import MpcController, discrete_model, terminal_schedule
from tvhil.control.mpc_qp import S_R, S_VY, MpcQp, MpcStageData, MpcWeights
from tvhil.control.qp import SolverCode
from tvhil.control.solver import OsqpSettings, OsqpSparseQP
from tvhil.errors import SolverError
from tvhil.control.linear import discretize, linearize
from tvhil.config.vehicle import VehicleParams

scipy_optimize = pytest.importorskip("scipy.optimize")

Array = NDArray[np.float64]
TIGHT = OsqpSettings(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, check_termination=25, rho=0.1,
                     adaptive_rho=True, adaptive_rho_interval=25)


def _closed_loop(params: VehicleParams, horizon: int, amp_deg: float, t_end_s: float, tsum: float = 300.0,
                 mu: float | None = None) -> MpcController:
    """An MPC controller after a sine with dwell on the linear car up to ``t_end_s``: its QP holds a real cycle."""
    ctl = MpcController(params, horizon=horizon, mu=mu)
    car = LinearVehicle(params, 22.0, ctl.dt_s, seed=3)
    for k in range(int(round(t_end_s / ctl.dt_s))):
        sw = sine_with_dwell(k * ctl.dt_s - 0.2, math.radians(amp_deg))
        out = ctl.step(car.measure(k * ctl.dt_s, sw, tsum))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
    return ctl


def _solve_tight(qp: MpcQp) -> Array:
    sv = OsqpSparseQP((qp.px, qp.p_indices, qp.p_indptr), qp.q, (qp.ax, qp.a_indices, qp.a_indptr), qp.l, qp.u, TIGHT)
    sol = sv.solve(qp.q, qp.l, qp.u)
    assert sol.code is SolverCode.SOLVED
    return sol.x.copy()


def _slsqp(qp: MpcQp, z0: Array) -> Array:
    """The same QP by scipy's SLSQP (dense): equality rows l = u, inequality rows on their finite sides."""
    p, q, a, lo, up = qp.dense()
    eq = lo == up
    cons = [{"type": "eq", "fun": lambda z: a[eq] @ z - up[eq], "jac": lambda z: a[eq]}]
    hi_rows = ~eq & np.isfinite(up)
    lo_rows = ~eq & np.isfinite(lo)
    cons.append({"type": "ineq", "fun": lambda z: up[hi_rows] - a[hi_rows] @ z, "jac": lambda z: -a[hi_rows]})
    cons.append({"type": "ineq", "fun": lambda z: a[lo_rows] @ z - lo[lo_rows], "jac": lambda z: a[lo_rows]})
    sc = 1.0 / max(1.0, float(np.max(np.abs(p))))      # objective of order 1 for SLSQP's tolerances
    res = scipy_optimize.minimize(lambda z: sc * (0.5 * z @ p @ z + q @ z), z0, jac=lambda z: sc * (p @ z + q),
                                  method="SLSQP", constraints=cons, options={"ftol": 1e-13, "maxiter": 2000})
    assert res.success, res.message
    return np.asarray(res.x)


def _kkt_on_active_set(qp: MpcQp, z_guess: Array, tol: float = 1e-6) -> Array:
    """Exact optimum for the active set of ``z_guess``: the KKT system with the active rows as equalities; checks
    primal feasibility of every row and the sign of every multiplier (so the active set is the optimal one)."""
    p, q, a, lo, up = qp.dense()
    az = a @ z_guess
    at_lo = az - lo < tol
    at_up = up - az < tol
    act = at_lo | at_up
    e = a[act]
    rhs = np.where(at_up[act], up[act], lo[act])
    kkt = np.block([[p, e.T], [e, np.zeros((e.shape[0], e.shape[0]))]])
    sol = np.linalg.lstsq(kkt, np.concatenate([-q, rhs]), rcond=None)[0]
    z, lam = sol[: qp.n], sol[qp.n :]
    az = a @ z
    assert np.all(az >= lo - 1e-7) and np.all(az <= up + 1e-7)
    one_sided = (lo != up)[act]
    lam_scale = max(1.0, float(np.max(np.abs(lam)))) if len(lam) else 1.0
    # stationarity P z + q + A' lam = 0: lam >= 0 at an upper bound, <= 0 at a lower one
    assert np.all(lam[one_sided & at_up[act]] >= -1e-7 * lam_scale)
    assert np.all(lam[one_sided & at_lo[act] & ~at_up[act]] <= 1e-7 * lam_scale)
    return z


def _active_inequalities(qp: MpcQp, z: Array, tol: float = 1e-7) -> int:
    """Active inequality rows, not counting the slacks' sign rows (a zero slack sits on sigma >= 0)."""
    _, _, a, lo, up = qp.dense()
    az = a @ z
    ineq = lo != up
    ineq[qp.r_spos :] = False
    return int(np.sum(ineq & ((az - lo < tol) | (up - az < tol))))


# ---------------------------------------------------------------------------------------------- structure
def test_pattern_sizes_and_upper_triangle(params: VehicleParams) -> None:
    for n_h in (1, 4, 20):
        qp = MpcQp(n_h, 0.01, 1600.0, 2.4, MpcWeights(0.5, 0.02, 1000.0, 2000.0, 200.0, 0.01, 300.0))
        assert (qp.n, qp.m) == (5 * n_h, 10 * n_h - 2)
        cols = np.repeat(np.arange(qp.n), np.diff(qp.p_indptr))
        assert np.all(qp.p_indices <= cols)
        assert len(qp.ax) == len(qp.a_indices) and qp.a_indptr[-1] == len(qp.ax)
        assert sorted(qp.shift_x.tolist()) != list(range(qp.n)) or n_h == 1


def test_cost_matches_the_documented_terms(params: VehicleParams) -> None:
    """0.5 z'Pz + q'z equals the cost of the design notes (term by term, physical units) up to a constant."""
    ctl = _closed_loop(params, 6, 120.0, 1.3)
    qp, d = ctl.qp, ctl.data
    qp.fill(d)
    p, q, *_ = qp.dense()
    rng = np.random.default_rng(1)
    za, zb = rng.normal(size=qp.n), rng.normal(size=qp.n)
    za[qp.is_:] = np.abs(za[qp.is_:])
    zb[qp.is_:] = np.abs(zb[qp.is_:])
    osqp_form = (0.5 * za @ p @ za + q @ za) - (0.5 * zb @ p @ zb + q @ zb)
    physical = qp.cost_physical(za, d) - qp.cost_physical(zb, d)
    assert osqp_form == pytest.approx(physical, rel=1e-9)


def test_warm_start_shift_moves_every_block_one_step(params: VehicleParams) -> None:
    qp = MpcQp(5, 0.01, 1600.0, 2.4, MpcWeights(0.5, 0.02, 1000.0, 2000.0, 200.0, 0.01, 300.0))
    z = np.arange(qp.n, dtype=np.float64)
    zs = z[qp.shift_x]
    assert zs[qp.u_index(0, 1)] == z[qp.u_index(1, 1)] and zs[qp.u_index(4, 0)] == z[qp.u_index(4, 0)]
    assert zs[qp.x_index(1, 0)] == z[qp.x_index(2, 0)] and zs[qp.x_index(5, 1)] == z[qp.x_index(5, 1)]
    assert zs[qp.s_index(3)] == z[qp.s_index(4)]
    y = np.arange(qp.m, dtype=np.float64)
    ys = y[qp.shift_y]
    assert ys[qp.r_rate] == y[qp.r_rate + 2] and ys[qp.r_mz + 4] == y[qp.r_mz + 4]


# ---------------------------------------------------------------------------------------------- exact solvers
@pytest.mark.parametrize("amp_deg,t_end", [(200.0, 0.75), (200.0, 1.35), (120.0, 1.9)])
def test_osqp_equals_slsqp_on_real_cycles(params: VehicleParams, amp_deg: float, t_end: float) -> None:
    """Small N (5): OSQP (tight tolerances) = SLSQP on the same dense QP = the exact KKT solution on OSQP's active
    set (with the multiplier signs checked), on cycles with active bounds."""
    ctl = _closed_loop(params, 5, amp_deg, t_end)
    qp = ctl.qp
    z_osqp = _solve_tight(qp)
    z_slsqp = _slsqp(qp, z_osqp + 0.01)
    z_ref = _kkt_on_active_set(qp, z_osqp)
    assert _active_inequalities(qp, z_osqp) > 0          # bounds (rate, friction, ...) are active here
    ts = qp.ts
    np.testing.assert_allclose(qp.torques_nm(z_osqp), qp.torques_nm(z_ref), atol=1e-3)        # N m
    np.testing.assert_allclose(qp.states(z_osqp), qp.states(z_ref), atol=1e-7)
    np.testing.assert_allclose(qp.torques_nm(z_slsqp), qp.torques_nm(z_ref), atol=0.05)
    np.testing.assert_allclose(qp.states(z_slsqp), qp.states(z_ref), atol=1e-5)
    p, q, *_ = qp.dense()
    f = lambda z: 0.5 * z @ p @ z + q @ z  # noqa: E731
    assert f(z_osqp) == pytest.approx(f(z_ref), rel=1e-8, abs=1e-9)
    assert f(z_slsqp) == pytest.approx(f(z_ref), rel=1e-7, abs=1e-9)
    # the controller's own solve (default tolerances, warm started) is within its tolerance of the exact one
    np.testing.assert_allclose(qp.torques_nm(ctl._z), qp.torques_nm(z_ref), atol=5e-3 * ts)


def test_osqp_equals_kkt_solve_without_active_constraints(params: VehicleParams) -> None:
    """Gentle steering: no inequality is active (the slacks sit at zero), so the optimum solves the KKT system of
    the dynamics and sigma = 0 as equalities."""
    ctl = _closed_loop(params, 6, 20.0, 0.6)
    qp = ctl.qp
    z_osqp = _solve_tight(qp)
    assert _active_inequalities(qp, z_osqp, tol=1e-6) == 0
    p, q, a, lo, up = qp.dense()
    eq = lo == up
    eq[qp.r_spos :] = True          # sigma_k = 0 (l = 0 there)
    e = a[eq]
    kkt = np.block([[p, e.T], [e, np.zeros((e.shape[0], e.shape[0]))]])
    sol = np.linalg.solve(kkt, np.concatenate([-q, lo[eq]]))
    z_kkt = sol[: qp.n]
    np.testing.assert_allclose(qp.torques_nm(z_osqp), qp.torques_nm(z_kkt), atol=1e-4)
    np.testing.assert_allclose(qp.states(z_osqp), qp.states(z_kkt), atol=1e-8)
    az = a @ z_kkt
    assert np.all(az[~eq] > lo[~eq]) and np.all(az[~eq] < up[~eq])
    # the slack multipliers have the sign of a lower bound (the KKT point is the constrained optimum)
    lam = sol[qp.n :]
    assert np.all(lam[-qp.horizon :] <= 1e-9)


# ---------------------------------------------------------------------------------------------- the prediction
@pytest.mark.parametrize("tight", [True, False])
def test_predicted_states_reproduce_the_linear_model(params: VehicleParams, tight: bool) -> None:
    """Simulate x+ = Ad x + Bd c (T_RR - T_RL) + Ed delta + w (tvhil.control.linear.discretize, an independent ZOH) with the
    solution's torques from x0: it reproduces the QP's predicted states (exactly for a tight solve; within the
    accumulated primal tolerance for the controller's own solve)."""
    ctl = _closed_loop(params, 20, 150.0, 1.2)
    qp, d = ctl.qp, ctl.data
    z = _solve_tight(qp) if tight else ctl._z.copy()
    dm = discretize(linearize(params, d.vx_mps), ctl.dt_s)
    t = qp.torques_nm(z)
    x = d.x0.copy()
    sim = []
    for k in range(qp.horizon):
        x = dm.Ad @ x + dm.Bd[:, 0] * ctl.c * (t[k, 1] - t[k, 0]) + dm.Ed[:, 0] * d.delta[k] + d.w
        sim.append(x.copy())
    err = np.abs(np.asarray(sim) - qp.states(z))
    if tight:
        assert err[:, 0].max() < 1e-8 and err[:, 1].max() < 1e-9
    else:
        eps = ctl.config.mpc.osqp.eps_abs
        # each dynamics row may miss by ~eps (scaled units); the model propagates the misses (|Ad| ~ 1)
        assert err[:, 0].max() < 20 * qp.horizon * eps * S_VY
        assert err[:, 1].max() < 20 * qp.horizon * eps * S_R


def test_plan_meets_every_constraint_at_every_step(params: VehicleParams) -> None:
    """The controller's plan (all N steps) inside box, rate, |M_z| and sideslip rows, within the solver tolerance."""
    ctl = _closed_loop(params, 20, 200.0, 1.4)
    qp, d = ctl.qp, ctl.data
    z = ctl._z
    t = qp.torques_nm(z)
    tol = 20 * ctl.config.mpc.osqp.eps_abs * qp.ts   # N m
    assert np.all(t >= d.box_lo - tol) and np.all(t <= d.box_hi + tol)
    prev = np.vstack([d.t_last, t[:-1]])
    assert np.all(np.abs(t - prev) <= d.rate_step_nm + tol)
    assert np.all(np.abs(ctl.c * (t[:, 1] - t[:, 0])) <= d.mz_max_nm + ctl.c * tol)
    _, _, a, lo, up = qp.dense()
    az = a @ z
    assert np.all(az >= lo - 1e-3) and np.all(az <= up + 1e-3)


# ---------------------------------------------------------------------------------------------- terminal cost
@pytest.mark.parametrize("horizon", [2, 8, 25])
def test_unconstrained_mpc_is_the_lqr_of_its_terminal_cost(params: VehicleParams, horizon: int) -> None:
    """With P_f = the DARE solution of (Ad, Bd, Q, R), no active constraint and no torque-change cost, the first move
    is the infinite-horizon LQR's for every N: M_0 - M_ss = -K (x0 - x_ss)."""
    vx, dt = 25.0, 0.01
    w = MpcWeights(0.5, 0.02, 1000.0, 2000.0, 1e7, 0.01, 0.0)
    ad, bd, ed = discrete_model(params, vx, dt)
    a = np.array(ad).reshape(2, 2)
    b = np.array(bd).reshape(2, 1)
    pf = solve_dare(a, b, w.q_matrix(), w.r_matrix())
    k, _ = dlqr(a, b, w.q_matrix(), w.r_matrix())
    c = params.track_rear_m / (2.0 * params.rolling_radius_m)
    qp = MpcQp(horizon, dt, 1600.0, c, w)
    d = MpcStageData.zeros(horizon)
    d.ad[:], d.bd[:], d.ed[:], d.pf[:] = a, b[:, 0], np.array(ed), pf
    d.vx_mps = vx
    delta = 0.02
    r_ref = 0.25
    # equilibrium with r = r_ref: (I - Ad) x - Bd M = Ed delta
    m = np.column_stack([(np.eye(2) - a)[:, 0], -b[:, 0]])
    vy_ss, mz_ss = np.linalg.solve(m, np.array(ed) * delta - (np.eye(2) - a)[:, 1] * r_ref)
    d.delta[:], d.r_ref[:], d.vy_ss[:], d.mz_ss[:] = delta, r_ref, vy_ss, mz_ss
    d.beta_max[:] = 1.4
    d.x0[:] = [vy_ss - 0.3, r_ref + 0.05]
    d.box_lo[:], d.box_hi[:] = -1e6, 1e6
    d.rate_step_nm, d.mz_max_nm = 1e6, 1e7
    d.t_last[:] = [0.0, 0.0]
    qp.fill(d)
    z = _solve_tight(qp)
    assert _active_inequalities(qp, z, tol=1e-6) == 0
    t0 = qp.torques_nm(z)[0]
    mz0 = c * (t0[1] - t0[0])
    expect = mz_ss - float((k @ (d.x0 - np.array([vy_ss, r_ref])))[0])
    assert mz0 == pytest.approx(expect, rel=1e-4, abs=0.5)


def test_terminal_schedule_is_the_riccati_solution(params: VehicleParams) -> None:
    w = MpcWeights(0.5, 0.02, 1000.0, 2000.0, 200.0, 0.01, 300.0)
    sch = terminal_schedule(params, 0.01, w, (10.0, 20.0, 30.0))
    for v in (10.0, 20.0):
        dm = discretize(linearize(params, v), 0.01)
        x = solve_dare(dm.Ad, dm.Bd, w.q_matrix(), w.r_matrix())
        assert sch.gains_at(v) == pytest.approx((x[0, 0], x[0, 1], x[1, 1]), rel=1e-12)
        assert np.all(np.linalg.eigvalsh(x) > 0)
    mid = sch.gains_at(15.0)
    assert mid == pytest.approx(tuple(0.5 * (a + b) for a, b in zip(sch.gains[0], sch.gains[1])))


def test_discrete_model_is_the_exact_zoh(params: VehicleParams) -> None:
    for v in (3.0, 12.3, 40.0):
        ad, bd, ed = discrete_model(params, v, 0.01)
        dm = discretize(linearize(params, v), 0.01)
        np.testing.assert_allclose(np.array(ad).reshape(2, 2), dm.Ad, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(bd, dm.Bd[:, 0], rtol=1e-11, atol=1e-18)
        np.testing.assert_allclose(ed, dm.Ed[:, 0], rtol=1e-11, atol=1e-15)


# ---------------------------------------------------------------------------------------------- horizon vectors
@pytest.mark.parametrize("prediction,rate_radps", [("hold", 0.0), ("extrapolate", 2.0), ("extrapolate", 40.0)])
def test_horizon_references_follow_the_reused_laws(params: VehicleParams, prediction: str, rate_radps: float) -> None:
    """r_ref over the horizon = the reference law (YawReference.reference) on the steering filter iterated with the
    predicted steering; targets = the equilibrium (YawReference.steady_state when w = 0); the steering in the
    dynamics is clipped where the reference saturates (its delta_ff)."""
    ctl = _closed_loop(params, 12, 60.0, 0.5)
    ctl.config = ctl.config.with_overrides({"mpc.steer_prediction": prediction})
    assert ctl._inputs is not None
    ctl._inputs = dataclasses.replace(ctl._inputs, steer_wheel_rate_radps=rate_radps)
    ctl._w[:] = 0.0
    ctl._x_prev = None
    vx, delta = ctl.data.vx_mps, 0.03      # the model's speed (refreshed only beyond model_update_mps)
    bounds = ctl._last_bounds
    assert bounds is not None
    ctl._fill_stage(ctl.data, vx, (0.1, 0.2), delta, 300.0, bounds)
    d = ctl.data
    # the law as the LQR applies it this cycle: the friction estimate and the measured-a_y bound while saturated
    ref, mu, dt = ctl.reference, ctl._mu_eff, ctl.dt_s
    rate = rate_radps / params.steering_ratio if prediction == "extrapolate" else 0.0
    lim = math.radians(params.max_steer_wheel_deg) / params.steering_ratio
    t_ex = ctl.config.mpc.steer_extrapolation_s
    y = ctl._steer_filter.y
    for k in range(ctl.horizon):
        dk = max(-lim, min(lim, delta + rate * min(k * dt, t_ex)))
        dk1 = max(-lim, min(lim, delta + rate * min((k + 1) * dt, t_ex)))
        y += ctl._steer_filter.alpha * (dk1 - y)
        r, _, _ = ref.reference(vx, y, mu, ctl._r_cap)
        assert d.r_ref[k] == pytest.approx(r, rel=1e-12, abs=1e-15)
        _, d_ff, _ = ref.reference(vx, dk, mu, ctl._r_cap)
        assert d.delta[k] == pytest.approx(d_ff, rel=1e-12)
        vy_ss, mz_ss = ref.steady_state(vx, d.r_ref[k], d.delta[k])
        assert d.vy_ss[k] == pytest.approx(vy_ss, rel=1e-6, abs=1e-9)
        assert d.mz_ss[k] == pytest.approx(mz_ss, rel=1e-6, abs=1e-3)
        beta_b = abs(math.atan2(vy_ss, vx)) + math.radians(ctl.config.mpc.beta_limit_deg_per_mu) * mu
        assert d.beta_max[k] == pytest.approx(beta_b, rel=1e-6)


def test_step_zero_box_is_the_lqr_box_and_later_boxes_stay_reachable(params: VehicleParams) -> None:
    ctl = _closed_loop(params, 10, 200.0, 1.0)
    b = ctl._last_bounds
    assert b is not None
    d = ctl.data
    assert tuple(d.box_lo[0]) == b.t_min and tuple(d.box_hi[0]) == b.t_max
    step = d.rate_step_nm
    for k in range(ctl.horizon):
        reach_lo = d.t_last - (k + 1) * step
        reach_hi = d.t_last + (k + 1) * step
        assert np.all(np.maximum(d.box_lo[k], reach_lo) <= np.minimum(d.box_hi[k], reach_hi) + 1e-9)


# ---------------------------------------------------------------------------------------------- the OSQP wrapper
def _tiny(settings: OsqpSettings | None = None) -> OsqpSparseQP:
    """min 0.5 (x1^2 + x2^2) - x1 - x2  s.t.  x1 + x2 = 1 (row 0), -10 <= x_i <= 10 (rows 1, 2)."""
    p = (np.array([1.0, 0.0, 1.0]), np.array([0, 0, 1], dtype=np.int64), np.array([0, 1, 3], dtype=np.int64))
    a = (np.array([1.0, 1.0, 1.0, 1.0]), np.array([0, 1, 0, 2], dtype=np.int64), np.array([0, 2, 4], dtype=np.int64))
    return OsqpSparseQP(p, np.array([-1.0, -1.0]), a, np.array([1.0, -10.0, -10.0]), np.array([1.0, 10.0, 10.0]), settings)


def test_wrapper_solves_updates_values_and_keeps_the_pattern() -> None:
    sv = _tiny(TIGHT)
    q, lo, up = np.array([-1.0, -1.0]), np.array([1.0, -10.0, -10.0]), np.array([1.0, 10.0, 10.0])
    s = sv.solve(q, lo, up)
    assert s.code is SolverCode.SOLVED and s.x == pytest.approx([0.5, 0.5], abs=1e-8) and not s.setup_changed
    # P = diag(1, 3) via Px (the explicit zero stays in the pattern), A row 0 -> x1 + 2 x2 = 1 via Ax
    s = sv.solve(q, lo, up, px=np.array([1.0, 0.0, 3.0]), ax=np.array([1.0, 1.0, 2.0, 1.0]))
    assert s.setup_changed and s.code is SolverCode.SOLVED
    # KKT: x1 - 1 + l = 0, 3 x2 - 1 + 2 l = 0, x1 + 2 x2 = 1  ->  l = 2/7, x = (5/7, 1/7)
    assert s.x == pytest.approx([5 / 7, 1 / 7], abs=1e-7)
    assert s.objective == pytest.approx(-4 / 7, abs=1e-9)
    s = sv.solve(q, lo, up, x0=np.array([0.6, 0.2]), y0=np.zeros(3))
    assert s.code is SolverCode.SOLVED and s.x == pytest.approx([5 / 7, 1 / 7], abs=1e-7)


def test_wrapper_catches_bad_data_before_osqp() -> None:
    sv = _tiny()
    q, lo, up = np.array([-1.0, -1.0]), np.array([1.0, -10.0, -10.0]), np.array([1.0, 10.0, 10.0])
    good = sv.solve(q, lo, up)
    assert good.code is SolverCode.SOLVED
    assert sv.solve(np.array([math.nan, 0.0]), lo, up).code is SolverCode.NAN_INPUT
    assert sv.solve(q, np.array([1.0, math.nan, -10.0]), up).code is SolverCode.NAN_INPUT
    assert sv.solve(q, lo, up, px=np.array([1.0, math.inf, 1.0])).code is SolverCode.NAN_INPUT
    assert sv.solve(q, np.array([1.0, 11.0, -10.0]), up).code is SolverCode.INFEASIBLE
    bad = sv.solve(q, lo, up, ax=np.array([math.nan, 1.0, 1.0, 1.0]))
    assert bad.code is SolverCode.NAN_INPUT and np.all(np.isnan(bad.x))
    again = sv.solve(q, lo, up)                  # OSQP's data were never touched
    assert again.code is SolverCode.SOLVED and again.x == pytest.approx(good.x, abs=1e-4)
    with pytest.raises(ValueError):
        sv.solve(np.zeros(3), lo, up)


def test_wrapper_maps_osqp_failures_and_never_prints(capfd: pytest.CaptureFixture[str]) -> None:
    infeasible = _tiny()
    # x1 + x2 = 1 with x1, x2 <= 0: primal infeasible (passes l <= u, so OSQP decides)
    s = infeasible.solve(np.array([-1.0, -1.0]), np.array([1.0, -10.0, -10.0]), np.array([1.0, 0.0, 0.0]))
    assert s.code is SolverCode.INFEASIBLE and np.all(np.isnan(s.x))
    short = _tiny(OsqpSettings(eps_abs=1e-12, eps_rel=1e-12, max_iter=10, check_termination=1))
    s = short.solve(np.array([-1.0, -3.0]), np.array([1.0, -10.0, -10.0]), np.array([1.0, 10.0, 10.0]))
    assert s.code is SolverCode.MAX_ITER and s.iterations == 10
    with pytest.raises(SolverError):
        OsqpSparseQP((np.array([1.0, 1.0, 1.0]), np.array([0, 1, 1], dtype=np.int64), np.array([0, 2, 3], dtype=np.int64)),
                     np.zeros(2), (np.array([1.0]), np.array([0], dtype=np.int64), np.array([0, 1, 1], dtype=np.int64)),
                     np.zeros(1), np.ones(1))
    # a whole closed-loop run of the controller is silent too
    from tvhil.config.vehicle import load_vehicle

    _closed_loop(load_vehicle(), 20, 250.0, 2.5)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_direct_calls_give_the_public_wrappers_iterates(params: VehicleParams, monkeypatch: pytest.MonkeyPatch) -> None:
    """The adapter calls OSQP's compiled solver object directly (speed); the same cycles through osqp.OSQP's public
    update/warm_start/solve give the same iterates bit for bit (same C calls, same clamping of infinite bounds)."""
    import tvhil.control.solver as solver_mod

    def run(direct: bool) -> list[tuple[int, int, float, bytes]]:
        if not direct:
            monkeypatch.setattr(solver_mod, "_core_of", lambda s: None)
        ctl = MpcController(params, horizon=10)
        assert ctl.solver._core.fast is direct
        car = LinearVehicle(params, 22.0, ctl.dt_s, seed=5)
        rows = []
        for k in range(250):
            sw = sine_with_dwell(k * ctl.dt_s - 0.2, math.radians(180.0))
            out = ctl.step(car.measure(k * ctl.dt_s, sw, 300.0))
            car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
            st = out.status
            rows.append((int(st.solver_status), st.solver_iterations, out.torque_rl_nm, ctl.solver._x.tobytes()))
        monkeypatch.undo()
        return rows

    fast, public = run(True), run(False)
    assert sum(1 for r in fast if r[1] > 0) > 100     # the MPC really ran
    assert fast == public
