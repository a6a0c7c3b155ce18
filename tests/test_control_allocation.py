"""The allocation QP: exact solver, OSQP adapter, constraints, fallbacks, priority, and silence of OSQP."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tvhil.control.allocation import AllocationWeights, TorqueAllocator
from tvhil.control.config import load_controller_config
from tvhil.control.loads import torque_bounds
from tvhil.control.qp import SolverCode, objective, solve_box_qp_exact
from tvhil.control.solver import OsqpBoxQP, OsqpSettings, osqp_status_to_code
from tvhil.config.vehicle import VehicleParams

TOL_NM = 0.5  # the design's bound on |T_osqp - T_exact|


def _weights() -> AllocationWeights:
    a = load_controller_config().allocation
    return AllocationWeights(a.w_mz, a.w_tsum, a.w_dt)


def _settings() -> OsqpSettings:
    o = load_controller_config().allocation.osqp
    return OsqpSettings(eps_abs=o.eps_abs, eps_rel=o.eps_rel, max_iter=o.max_iter, check_termination=o.check_termination,
                        rho=o.rho, adaptive_rho=True, adaptive_rho_interval=o.adaptive_rho_interval)


@pytest.fixture()
def alloc(params: VehicleParams) -> TorqueAllocator:
    return TorqueAllocator(params, _weights(), _settings())


# ----------------------------------------------------------------------------------------------- exact solver
def test_exact_solver_matches_dense_grid_search() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        m = rng.normal(size=(2, 2))
        pm = m @ m.T + 0.1 * np.eye(2)
        q = rng.normal(size=2) * 3
        lo = rng.uniform(-2, 0.5, 2)
        hi = lo + rng.uniform(0.0, 2.0, 2)
        s = solve_box_qp_exact(pm[0, 0], pm[0, 1], pm[1, 1], q[0], q[1], lo[0], lo[1], hi[0], hi[1])
        assert s.code is SolverCode.SOLVED
        assert lo[0] <= s.x1 <= hi[0] and lo[1] <= s.x2 <= hi[1]
        g1, g2 = np.meshgrid(np.linspace(lo[0], hi[0], 201), np.linspace(lo[1], hi[1], 201))
        f = 0.5 * (pm[0, 0] * g1**2 + 2 * pm[0, 1] * g1 * g2 + pm[1, 1] * g2**2) + q[0] * g1 + q[1] * g2
        assert s.objective <= float(f.min()) + 1e-12


def test_exact_solver_kkt_conditions() -> None:
    """Projected gradient is zero at the exact solution (first-order optimality on a box)."""
    rng = np.random.default_rng(4)
    for _ in range(500):
        m = rng.normal(size=(2, 2))
        pm = m @ m.T + 0.05 * np.eye(2)
        q = rng.normal(size=2) * 5
        lo = rng.uniform(-1, 0, 2)
        hi = rng.uniform(0, 1, 2)
        s = solve_box_qp_exact(pm[0, 0], pm[0, 1], pm[1, 1], q[0], q[1], lo[0], lo[1], hi[0], hi[1])
        x = np.array([s.x1, s.x2])
        g = pm @ x + q
        for i in range(2):
            if lo[i] < x[i] < hi[i]:
                assert abs(g[i]) < 1e-9
            elif x[i] == lo[i] and lo[i] < hi[i]:
                assert g[i] >= -1e-9
            elif x[i] == hi[i] and lo[i] < hi[i]:
                assert g[i] <= 1e-9


def test_exact_solver_rejects_bad_data() -> None:
    assert solve_box_qp_exact(2, 0, 2, math.nan, 0, -1, -1, 1, 1).code is SolverCode.NAN_INPUT
    assert solve_box_qp_exact(2, 0, 2, 0, 0, 1, -1, 0, 1).code is SolverCode.INFEASIBLE
    with pytest.raises(ValueError):
        solve_box_qp_exact(1, 2, 1, 0, 0, -1, -1, 1, 1)


# ------------------------------------------------------------------------------------------------- OSQP adapter
def test_osqp_status_mapping() -> None:
    import osqp

    s = osqp.SolverStatus
    assert osqp_status_to_code(s.OSQP_SOLVED) is SolverCode.SOLVED
    assert osqp_status_to_code(s.OSQP_SOLVED_INACCURATE) is SolverCode.SOLVED_INACCURATE
    assert osqp_status_to_code(s.OSQP_MAX_ITER_REACHED) is SolverCode.MAX_ITER
    assert osqp_status_to_code(s.OSQP_PRIMAL_INFEASIBLE) is SolverCode.INFEASIBLE
    assert osqp_status_to_code(s.OSQP_DUAL_INFEASIBLE) is SolverCode.INFEASIBLE
    assert osqp_status_to_code(s.OSQP_NON_CVX) is SolverCode.OTHER
    assert osqp_status_to_code(s.OSQP_UNSOLVED) is SolverCode.OTHER
    assert [c.value for c in SolverCode] == list(range(7))


def test_osqp_max_iter_is_reported() -> None:
    qp = OsqpBoxQP(2.0, -1.99, 2.0, OsqpSettings(eps_abs=1e-12, eps_rel=1e-12, max_iter=10, check_termination=1))
    s = qp.solve(1.0, -1.0, -10, -10, 0.3, 0.2)
    assert s.code in (SolverCode.MAX_ITER, SolverCode.SOLVED_INACCURATE)
    assert s.iterations == 10


def test_osqp_hessian_update_changes_solution() -> None:
    qp = OsqpBoxQP(2.0, 0.0, 2.0)
    a = qp.solve(-2.0, -2.0, -5, -5, 5, 5)
    assert a.x1 == pytest.approx(1.0, abs=1e-5)
    qp.update_hessian(4.0, 0.0, 4.0)
    b = qp.solve(-2.0, -2.0, -5, -5, 5, 5)
    assert b.x1 == pytest.approx(0.5, abs=1e-5)


def test_osqp_prints_nothing(capfd: pytest.CaptureFixture[str], params: VehicleParams) -> None:
    """Setup, weight updates and 2000 solves (inc. infeasible-looking and max-iter cases) write nothing to fd 1/2."""
    capfd.readouterr()
    al = TorqueAllocator(params, _weights(), _settings())
    rng = np.random.default_rng(0)
    last = (0.0, 0.0)
    for k in range(2000):
        if k % 500 == 0:
            al.set_mz_weight_gain(10.0 if (k // 500) % 2 else 1.0)
        hi = tuple(float(x) for x in rng.uniform(0, 1600, 2))
        lo = tuple(-float(x) for x in rng.uniform(0, 1000, 2))
        r = al.allocate(float(rng.uniform(-5000, 5000)), float(rng.uniform(-2000, 3200)), last, lo, hi)  # type: ignore[arg-type]
        last = (r.t_rl_nm, r.t_rr_nm)
    tight = OsqpBoxQP(2.0, -1.99, 2.0, OsqpSettings(max_iter=10, check_termination=1))
    tight.solve(1.0, -1.0, -10, -10, 0.3, 0.2)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


# ---------------------------------------------------------------------------------------------- the allocator
@settings(max_examples=300, derandomize=True, deadline=None)
@given(
    mz=st.floats(-8000, 8000),
    tsum=st.floats(-2500, 3500),
    vx=st.floats(3.0, 60.0),
    ay=st.floats(-10.0, 10.0),
    ax=st.floats(-8.0, 5.0),
    mu=st.floats(0.1, 1.2),
    last_rl=st.floats(-1000, 1600),
    last_rr=st.floats(-1000, 1600),
    fy_frac=st.floats(0.0, 1.2),
)
def test_allocator_satisfies_every_constraint_and_matches_exact(
    params: VehicleParams, mz: float, tsum: float, vx: float, ay: float, ax: float, mu: float,
    last_rl: float, last_rr: float, fy_frac: float,
) -> None:
    from tvhil.control.loads import normal_loads

    al = TorqueAllocator(params, _weights(), _settings())
    fz = normal_loads(params, vx, ax, ay)
    fy = (fy_frac * mu * fz[2], -fy_frac * mu * fz[3])
    last = (last_rl, last_rr)
    dt = 0.01
    b = torque_bounds(params, (vx, vx * 1.02), (fz[2], fz[3]), fy, mu, last, dt, 1.0, 0.85)
    res = al.allocate(mz, tsum, last, b.t_min, b.t_max)
    assert not res.fallback and res.code is SolverCode.SOLVED
    mot = params.motor
    step = mot.torque_rate_limit_nmps * dt
    for i, t in enumerate((res.t_rl_nm, res.t_rr_nm)):
        assert b.t_min[i] <= t <= b.t_max[i]
        assert -mot.peak_regen_torque_nm - 1e-9 <= t <= mot.peak_traction_torque_nm + 1e-9
        if not b.rate_reconciled[i]:
            assert abs(t) <= b.power[i] + 1e-9
            assert abs(t) <= b.friction[i] + 1e-9
        assert abs(t - last[i]) <= step + 1e-9
    assert res.raw_violation_nm < TOL_NM
    ex = al.solve_exact(mz, tsum, last, b.t_min, b.t_max)
    assert abs(res.t_rl_nm - ex.x1) < TOL_NM and abs(res.t_rr_nm - ex.x2) < TOL_NM


def test_allocator_matches_exact_on_a_sequence(alloc: TorqueAllocator) -> None:
    """Warm-started sequence of 3000 random problems (as in the loop): max difference < 0.5 N m, no fallback."""
    rng = np.random.default_rng(11)
    last = (0.0, 0.0)
    worst = 0.0
    for _ in range(3000):
        fr = rng.uniform(0, 1600, 2)
        lo = (max(-1000.0, -fr[0], last[0] - 200), max(-1000.0, -fr[1], last[1] - 200))
        hi = (min(1600.0, fr[0], last[0] + 200), min(1600.0, fr[1], last[1] + 200))
        if lo[0] > hi[0] or lo[1] > hi[1]:
            last = (0.0, 0.0)
            continue
        mz, ts = float(rng.uniform(-6000, 6000)), float(rng.uniform(-2000, 3200))
        r = alloc.allocate(mz, ts, last, lo, hi)
        e = alloc.solve_exact(mz, ts, last, lo, hi)
        assert not r.fallback
        worst = max(worst, abs(r.t_rl_nm - e.x1), abs(r.t_rr_nm - e.x2))
        last = (r.t_rl_nm, r.t_rr_nm)
    assert worst < TOL_NM


def test_unconstrained_allocation_is_the_split_formula(alloc: TorqueAllocator, params: VehicleParams) -> None:
    """Wide bounds, T_last already at the answer: T = T_sum/2 -+ (r_e/t_r) M_z (NOTES.md item 9)."""
    mz, ts = 1200.0, 800.0
    k = params.rolling_radius_m / params.track_rear_m
    want = (ts / 2 - k * mz, ts / 2 + k * mz)
    r = alloc.allocate(mz, ts, want, (-1000.0, -1000.0), (1600.0, 1600.0))
    assert r.t_rl_nm == pytest.approx(want[0], abs=0.05) and r.t_rr_nm == pytest.approx(want[1], abs=0.05)
    assert r.mz_nm == pytest.approx(mz, abs=0.1)


def test_yaw_moment_wins_when_both_cannot_be_had(alloc: TorqueAllocator, params: VehicleParams) -> None:
    """Friction leaves 700 N m per wheel; the driver asks 2000 N m total and the controller 1500 N m of M_z.

    Both need T_RR - T_RL = 619 N m and T_RL + T_RR = 2000 N m, i.e. T_RR = 1310 N m > 700: infeasible together.
    The yaw moment is met (within 1 %) and T_sum is what gives.
    """
    lo, hi = (-700.0, -700.0), (700.0, 700.0)
    mz, ts = 1500.0, 2000.0
    last = (100.0, 700.0)
    r = alloc.allocate(mz, ts, last, lo, hi)
    assert abs(r.mz_nm - mz) < 0.01 * mz
    assert r.tsum_nm < ts - 500.0
    assert r.t_rr_nm == pytest.approx(700.0, abs=0.5)
    e = alloc.solve_exact(mz, ts, last, lo, hi)
    assert abs(r.t_rl_nm - e.x1) < TOL_NM
    # the documented trade-off: M_z error = w_tsum / (w_mz c) x T_sum error on a saturated edge
    w = alloc.weights
    c = alloc.c
    assert (mz - r.mz_nm) == pytest.approx(w.w_tsum / (w.w_mz * c) * (ts - r.tsum_nm), rel=0.05)
    # with the limiter's priority gain the M_z error shrinks further
    alloc.set_mz_weight_gain(10.0)
    r2 = alloc.allocate(mz, ts, (r.t_rl_nm, r.t_rr_nm), lo, hi)
    assert abs(r2.mz_nm - mz) < abs(r.mz_nm - mz) / 5


def test_equal_weights_would_sacrifice_the_yaw_moment(params: VehicleParams) -> None:
    """Control experiment for the priority test: if w_mz c^2 were below w_tsum the total torque would win."""
    c = params.track_rear_m / (2 * params.rolling_radius_m)
    al = TorqueAllocator(params, AllocationWeights(0.01 / c**2, 1.0, 0.0), _settings())
    r = al.allocate(1500.0, 2000.0, (0.0, 0.0), (-700.0, -700.0), (700.0, 700.0))
    assert r.tsum_nm > 1390.0 and r.mz_nm < 300.0


def test_fallback_on_infeasible_bounds(alloc: TorqueAllocator) -> None:
    before = alloc.fallback_count
    r = alloc.allocate(1000.0, 600.0, (0.0, 0.0), (200.0, -500.0), (100.0, 500.0))
    assert r.fallback and r.code is SolverCode.INFEASIBLE
    assert alloc.fallback_count == before + 1
    # wheel 1's box is empty -> motor limits; wheel 2 -> clipped equal split
    assert r.t_rl_nm == pytest.approx(300.0) and r.t_rr_nm == pytest.approx(300.0)
    assert math.isfinite(r.t_rl_nm) and math.isfinite(r.t_rr_nm)


@pytest.mark.parametrize(
    "args",
    [
        (math.nan, 600.0, (0.0, 0.0), (-500.0, -500.0), (500.0, 500.0)),
        (1000.0, math.nan, (0.0, 0.0), (-500.0, -500.0), (500.0, 500.0)),
        (1000.0, 600.0, (math.nan, 0.0), (-500.0, -500.0), (500.0, 500.0)),
        (1000.0, 600.0, (0.0, 0.0), (math.nan, -500.0), (500.0, 500.0)),
        (1000.0, 600.0, (0.0, 0.0), (-500.0, -500.0), (500.0, math.inf * 0)),
        (math.inf, 600.0, (0.0, 0.0), (-500.0, -500.0), (500.0, 500.0)),
    ],
)
def test_fallback_on_nan_inputs(alloc: TorqueAllocator, params: VehicleParams, args: tuple) -> None:  # type: ignore[type-arg]
    r = alloc.allocate(*args)
    assert r.fallback and r.code is SolverCode.NAN_INPUT
    assert math.isfinite(r.t_rl_nm) and math.isfinite(r.t_rr_nm)
    mot = params.motor
    assert -mot.peak_regen_torque_nm <= r.t_rl_nm <= mot.peak_traction_torque_nm
    # the solver keeps working after a rejected problem
    ok = alloc.allocate(500.0, 600.0, (0.0, 0.0), (-500.0, -500.0), (500.0, 500.0))
    assert not ok.fallback


def test_fallback_on_max_iter(params: VehicleParams) -> None:
    al = TorqueAllocator(params, _weights(), OsqpSettings(eps_abs=1e-12, eps_rel=1e-12, max_iter=10, check_termination=1,
                                                           adaptive_rho=False))
    r = al.allocate(3000.0, 1000.0, (0.0, 0.0), (-700.0, -650.0), (650.0, 700.0))
    if r.code is SolverCode.MAX_ITER:
        assert r.fallback
        assert r.t_rl_nm == pytest.approx(500.0) and r.t_rr_nm == pytest.approx(500.0)
    else:  # OSQP reports the iterate as SOLVED_INACCURATE: accepted, clipped to the box
        assert r.code is SolverCode.SOLVED_INACCURATE and not r.fallback
        assert -700.0 <= r.t_rl_nm <= 650.0


def test_exact_backend_gives_the_same_answer(params: VehicleParams, alloc: TorqueAllocator) -> None:
    ex = TorqueAllocator(params, _weights(), backend="exact")
    a = alloc.allocate(2500.0, 1500.0, (300.0, 900.0), (-400.0, -300.0), (900.0, 1100.0))
    b = ex.allocate(2500.0, 1500.0, (300.0, 900.0), (-400.0, -300.0), (900.0, 1100.0))
    assert b.iterations == 0 and b.code is SolverCode.SOLVED
    assert abs(a.t_rl_nm - b.t_rl_nm) < TOL_NM and abs(a.t_rr_nm - b.t_rr_nm) < TOL_NM
    assert alloc.cost(a.t_rl_nm, a.t_rr_nm, 2500.0, 1500.0, (300.0, 900.0)) >= ex.cost(b.t_rl_nm, b.t_rr_nm, 2500.0, 1500.0, (300.0, 900.0)) - 1e-6
    with pytest.raises(ValueError):
        TorqueAllocator(params, _weights(), backend="cvxpy")


def test_scaled_objective_is_the_physical_one(alloc: TorqueAllocator) -> None:
    """The scaled QP is the physical objective up to a positive factor and a constant."""
    args = (1800.0, 900.0, (120.0, 640.0), (-1000.0, -1000.0), (1600.0, 1600.0))
    prob = alloc.scaled_problem(*args)
    ts = alloc.t_scale_nm
    pts = [(0.0, 0.0), (100.0, 500.0), (-300.0, 900.0), (800.0, -200.0)]
    phys = [alloc.cost(a, b, 1800.0, 900.0, (120.0, 640.0)) for a, b in pts]
    scal = [objective(prob[0], prob[1], prob[2], prob[3], prob[4], a / ts, b / ts) for a, b in pts]
    js = alloc.weights.w_mz * alloc.c**2 * ts**2
    for i in range(1, len(pts)):
        assert (phys[i] - phys[0]) / js == pytest.approx(scal[i] - scal[0], rel=1e-9, abs=1e-12)
