"""OSQP adapter, the only module that imports osqp: the allocator's box QP and the MPC's sparse QP, set up once.
Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from tvhil.control.config import OsqpConfig
from tvhil.control.qp import BoxQPSolution, SolverCode, check_box, objective
from tvhil.errors import SolverError

_S = osqp.SolverStatus

#: OSQP status -> the CAN status code (anything not listed is OTHER)
_STATUS_MAP: dict[int, SolverCode] = {
    int(_S.OSQP_SOLVED): SolverCode.SOLVED,
    int(_S.OSQP_SOLVED_INACCURATE): SolverCode.SOLVED_INACCURATE,
    int(_S.OSQP_MAX_ITER_REACHED): SolverCode.MAX_ITER,
    int(_S.OSQP_PRIMAL_INFEASIBLE): SolverCode.INFEASIBLE,
    int(_S.OSQP_PRIMAL_INFEASIBLE_INACCURATE): SolverCode.INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE): SolverCode.INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE_INACCURATE): SolverCode.INFEASIBLE,
}


def _setup_osqp(
    p_csc: sp.csc_matrix, q: NDArray[np.float64], a_csc: sp.csc_matrix, l: NDArray[np.float64],
    u: NDArray[np.float64], s: "OsqpSettings",
) -> osqp.OSQP:
    """A set-up OSQP instance: silent (``verbose=False``, polishing as ``s`` says, off by default), warm starting on.

    Raises:
        SolverError: if OSQP rejects the data.
    """
    solver = osqp.OSQP()
    try:
        solver.setup(
            p_csc, q, a_csc, l, u,
            verbose=False, polishing=s.polishing, warm_starting=True,
            eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
            check_termination=s.check_termination, rho=s.rho, adaptive_rho=s.adaptive_rho,
            adaptive_rho_interval=s.adaptive_rho_interval,
        )
    except Exception as exc:  # osqp raises ValueError/OSQPException/AssertionError on bad data
        raise SolverError(f"OSQP setup failed: {exc!r}") from exc
    return solver


#: OSQP's infinity (1e30): bounds beyond it are clamped to it before they reach the C code
_INFTY = float(osqp.constant("OSQP_INFTY"))


class _Core:
    """The per-cycle calls of one set-up OSQP instance, on its compiled solver object (see the design notes).

    ``solve`` returns the raw primal/dual iterates (views into OSQP's own buffers, valid until the next call) and
    the status, iteration count and objective of ``info``.
    """

    def __init__(self, solver: osqp.OSQP, m: int) -> None:
        self._py = solver
        self._ext: Any = _core_of(solver)
        self._l = np.zeros(m)
        self._u = np.zeros(m)

    @property
    def fast(self) -> bool:
        """True when the compiled solver object is called directly."""
        return self._ext is not None

    def update_vectors(self, q: NDArray[np.float64], l: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        """New q, l, u (same lengths as at setup)."""
        ext = self._ext
        if ext is None:
            self._py.update(q=q, l=l, u=u)
            return
        np.maximum(l, -_INFTY, out=self._l)
        np.minimum(u, _INFTY, out=self._u)
        if ext.update_data_vec(q, self._l, self._u) != 0:
            raise SolverError("OSQP update_data_vec failed")

    def update_matrices(self, px: NDArray[np.float64] | None, ax: NDArray[np.float64] | None) -> None:
        """New values of P (upper triangle) and/or A in the setup's pattern (refactorises the KKT system)."""
        ext = self._ext
        if ext is None:
            self._py.update(Px=px, Ax=ax)
            return
        if ext.update_data_mat(px, None, ax, None) != 0:
            raise SolverError("OSQP update_data_mat failed")

    def warm_start(self, x: NDArray[np.float64] | None, y: NDArray[np.float64] | None) -> None:
        """Start the next solve from (x, y) (either may be None: kept)."""
        if self._ext is None:
            self._py.warm_start(x=x, y=y)
        else:
            self._ext.warm_start(x, y)

    def solve(self) -> tuple[NDArray[np.float64], NDArray[np.float64], int, int, float]:
        """(x, y, OSQP status value, iterations, objective)."""
        ext = self._ext
        if ext is None:
            res = self._py.solve(raise_error=False)
            info = res.info
            return res.x, res.y, int(info.status_val), int(info.iter), float(info.obj_val)
        ext.solve()
        info = ext.info
        sol = ext.solution
        return sol.x, sol.y, int(info.status_val), int(info.iter), float(info.obj_val)


def _core_of(solver: osqp.OSQP) -> Any:
    """The compiled solver object of a set-up ``osqp.OSQP`` (osqp 1.x: ``_solver``), or None when it is not there
    or lacks one of the calls :class:`_Core` makes."""
    ext = getattr(solver, "_solver", None)
    needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info", "solution")
    if ext is None or not all(hasattr(ext, n) for n in needed):
        return None
    return ext


def osqp_status_to_code(status_val: int) -> SolverCode:
    """Map an OSQP ``info.status_val`` to the CAN solver status code."""
    return _STATUS_MAP.get(int(status_val), SolverCode.OTHER)


@dataclass(frozen=True)
class OsqpSettings:
    """The OSQP settings the allocator uses (see ``tvhil/data/controller.toml`` [allocation.osqp] for the reasons).

    Tolerances apply to the allocator's scaled problem (torques divided by the motor's peak torque).
    """

    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 500
    check_termination: int = 5
    rho: float = 0.1
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 0
    polishing: bool = False

    @classmethod
    def from_config(cls, cfg: OsqpConfig) -> "OsqpSettings":
        """The settings of a configuration table ([allocation.osqp], [mpc.osqp]): adaptive rho on, polishing off."""
        return cls(eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
                   check_termination=cfg.check_termination, rho=cfg.rho, adaptive_rho=True,
                   adaptive_rho_interval=cfg.adaptive_rho_interval)


class OsqpBoxQP:
    """A persistent OSQP instance for the 2-variable box QP (P given by its three upper-triangle entries)."""

    def __init__(self, p11: float, p12: float, p22: float, settings: OsqpSettings | None = None) -> None:
        self.settings = settings if settings is not None else OsqpSettings()
        self._p = (p11, p12, p22)
        # Upper triangle of P with an explicit (1, 2) entry even if it is 0, so Px updates keep the pattern:
        # CSC column 0: (0,0); column 1: (0,1), (1,1)  ->  data order [p11, p12, p22].
        p_csc = sp.csc_matrix(
            (np.array([p11, p12, p22]), np.array([0, 0, 1], dtype=np.int64), np.array([0, 1, 3], dtype=np.int64)),
            shape=(2, 2),
        )
        a_csc = sp.csc_matrix(
            (np.array([1.0, 1.0]), np.array([0, 1], dtype=np.int64), np.array([0, 1, 2], dtype=np.int64)),
            shape=(2, 2),
        )
        self._q = np.zeros(2)
        self._l = -np.ones(2)
        self._u = np.ones(2)
        self._px = np.zeros(3)
        self._solver = _setup_osqp(p_csc, self._q, a_csc, self._l, self._u, self.settings)
        self._core = _Core(self._solver, 2)

    @property
    def hessian(self) -> tuple[float, float, float]:
        """The current (p11, p12, p22)."""
        return self._p

    def update_hessian(self, p11: float, p12: float, p22: float) -> None:
        """Replace P's values (same pattern): call only when the weights change (it refactorises the KKT system)."""
        if (p11, p12, p22) == self._p:
            return
        self._px[0], self._px[1], self._px[2] = p11, p12, p22
        self._core.update_matrices(self._px, None)
        self._p = (p11, p12, p22)

    def solve(self, q1: float, q2: float, l1: float, l2: float, u1: float, u2: float) -> BoxQPSolution:
        """One update(q, l, u) + solve. Non-finite data or l > u is caught before OSQP is called.

        The returned x is the raw OSQP iterate (the caller clips it to the box); a status other than SOLVED or
        SOLVED_INACCURATE, or a non-finite x, is reported through ``code`` (x is then NaN).
        """
        bad = check_box(q1, q2, l1, l2, u1, u2)
        if bad is not None:
            return BoxQPSolution(math.nan, math.nan, bad, 0, math.nan)
        q, lo, up = self._q, self._l, self._u
        q[0], q[1] = q1, q2
        lo[0], lo[1] = l1, l2
        up[0], up[1] = u1, u2
        core = self._core
        core.update_vectors(q, lo, up)
        x, _, status, iters, _ = core.solve()
        code = osqp_status_to_code(status)
        x1, x2 = float(x[0]), float(x[1])
        if code in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE) and not (math.isfinite(x1) and math.isfinite(x2)):
            code = SolverCode.OTHER
        if code not in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE):
            return BoxQPSolution(math.nan, math.nan, code, iters, math.nan)
        p11, p12, p22 = self._p
        return BoxQPSolution(x1, x2, code, iters, objective(p11, p12, p22, q1, q2, x1, x2))


@dataclass(frozen=True)
class SparseQPSolution:
    """One solve of :class:`OsqpSparseQP`.

    Attributes:
        x: primal solution (problem units; NaN when ``code`` is not SOLVED/SOLVED_INACCURATE). A view of the
            wrapper's own buffer: it is overwritten by the next solve (copy it to keep it).
        y: dual solution (multipliers of ``l <= A x <= u``), same buffer semantics as ``x``.
        code: status code (:class:`~tvhil.control.qp.SolverCode`).
        iterations: ADMM iterations.
        objective: 0.5 x'Px + q'x at ``x`` (NaN on failure).
        setup_changed: this solve refactorised the KKT system (new P or A values).
    """

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    code: SolverCode
    iterations: int
    objective: float
    setup_changed: bool


class OsqpSparseQP:
    """A persistent OSQP instance for a general sparse QP with a fixed sparsity pattern::

        minimise 0.5 x'Px + q'x   subject to   l <= A x <= u

    P (upper triangle) and A are given once as CSC triplets (``data``, ``indices``, ``indptr``); explicit zeros in
    ``data`` are kept, so every entry that may ever become non-zero must be in the pattern. Each cycle
    :meth:`solve` takes new values only: ``q``, ``l``, ``u`` and optionally ``Px``/``Ax`` (the full data arrays in
    CSC order), and an optional warm start ``(x0, y0)`` (e.g. the shifted previous solution; without it OSQP starts
    from its previous solution). Never prints: ``verbose=False`` and polishing off (the one path of the C library
    that prints even with verbose off); ``tests/test_control_mpc_qp.py`` checks it with ``capfd``.

    Bad data is caught before OSQP sees it: a NaN anywhere (or an infinite q/Px/Ax entry) gives ``NAN_INPUT``, some
    ``l > u`` gives ``INFEASIBLE``; OSQP is then not called and its state (data and iterate) is unchanged.

    Raises:
        SolverError: if the setup fails (inconsistent shapes, non-convex P).
    """

    def __init__(
        self,
        p_csc: tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]],
        q: NDArray[np.float64],
        a_csc: tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]],
        l: NDArray[np.float64],
        u: NDArray[np.float64],
        settings: OsqpSettings | None = None,
    ) -> None:
        self.settings = settings if settings is not None else OsqpSettings()
        n = len(q)
        m = len(l)
        self.n = n
        self.m = m
        pd, pi, pp = p_csc
        ad, ai, ap = a_csc
        if len(pp) != n + 1 or len(ap) != n + 1 or len(u) != m:
            raise SolverError(f"OSQP setup: inconsistent shapes (n = {n}, m = {m}, P/A indptr {len(pp)}/{len(ap)})")
        if np.any(pi > np.repeat(np.arange(n), np.diff(pp))):
            raise SolverError("OSQP setup: P must be given as its upper triangle")
        # private copies: OSQP's Python layer keeps references to the arrays it is given
        self._p_data = np.array(pd, dtype=np.float64)
        self._a_data = np.array(ad, dtype=np.float64)
        p_mat = sp.csc_matrix((self._p_data.copy(), np.array(pi), np.array(pp)), shape=(n, n))
        a_mat = sp.csc_matrix((self._a_data.copy(), np.array(ai), np.array(ap)), shape=(m, n))
        self._x = np.full(n, math.nan)
        self._y = np.full(m, math.nan)
        self._ok_m = np.zeros(m, dtype=bool)      # scratch for the checks (no allocation per solve)
        self._ok_n = np.zeros(n, dtype=bool)
        self._setup_args = (p_mat, np.array(q, dtype=np.float64), a_mat, np.array(l, dtype=np.float64),
                            np.array(u, dtype=np.float64))
        self._setup()

    def _setup(self) -> None:
        """A fresh OSQP instance from the constructor's data, and its per-cycle calls."""
        p_mat, q, a_mat, l, u = self._setup_args
        solver = _setup_osqp(p_mat.copy(), q.copy(), a_mat.copy(), l.copy(), u.copy(), self.settings)
        if solver.m != self.m or solver.n != self.n:
            raise SolverError("OSQP setup: the solver changed the problem's shape")
        self._solver = solver
        self._core = _Core(solver, self.m)

    def reset(self) -> None:
        """Set the solver up again from the constructor's data: adaptive rho, the scaling and the stored (scaled)
        data carry state from solve to solve, so only a fresh setup makes a replayed problem sequence give the same
        iterates bit for bit. A full setup (~1 ms): not for the hot loop."""
        self._setup()
        np.copyto(self._p_data, self._setup_args[0].data)
        np.copyto(self._a_data, self._setup_args[2].data)

    @property
    def p_data(self) -> NDArray[np.float64]:
        """The current values of P (upper triangle, CSC order); read-only use."""
        return self._p_data

    @property
    def a_data(self) -> NDArray[np.float64]:
        """The current values of A (CSC order); read-only use."""
        return self._a_data

    def solve(
        self,
        q: NDArray[np.float64],
        l: NDArray[np.float64],
        u: NDArray[np.float64],
        px: NDArray[np.float64] | None = None,
        ax: NDArray[np.float64] | None = None,
        x0: NDArray[np.float64] | None = None,
        y0: NDArray[np.float64] | None = None,
    ) -> SparseQPSolution:
        """Update the values (``px``/``ax`` only when given: a new P or A refactorises the KKT system, so pass them
        only when they changed), warm-start from ``(x0, y0)`` when given, solve. See the class docstring for the
        checks done before OSQP is called."""
        bad = self._check(q, l, u, px, ax)
        if bad is not None:
            self._x.fill(math.nan)
            self._y.fill(math.nan)
            return SparseQPSolution(self._x, self._y, bad, 0, math.nan, False)
        core = self._core
        changed = px is not None or ax is not None
        core.update_vectors(q, l, u)
        if changed:
            if px is not None:
                np.copyto(self._p_data, px)
            if ax is not None:
                np.copyto(self._a_data, ax)
            core.update_matrices(self._p_data if px is not None else None, self._a_data if ax is not None else None)
        if x0 is not None or y0 is not None:
            core.warm_start(x0, y0)
        x, y, status, iters, obj = core.solve()
        code = osqp_status_to_code(status)
        if x is None or y is None:  # pragma: no cover - OSQP always returns arrays (NaN on failure)
            code = SolverCode.OTHER
        else:
            np.copyto(self._x, x)
            np.copyto(self._y, y)
        if code in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE) and not np.isfinite(self._x, out=self._ok_n).all():
            code = SolverCode.OTHER
        if code not in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE):
            self._x.fill(math.nan)
            return SparseQPSolution(self._x, self._y, code, iters, math.nan, changed)
        return SparseQPSolution(self._x, self._y, code, iters, obj, changed)

    def _check(
        self,
        q: NDArray[np.float64],
        l: NDArray[np.float64],
        u: NDArray[np.float64],
        px: NDArray[np.float64] | None,
        ax: NDArray[np.float64] | None,
    ) -> SolverCode | None:
        if len(q) != self.n or len(l) != self.m or len(u) != self.m:
            raise ValueError(f"OSQP update: q/l/u lengths {len(q)}/{len(l)}/{len(u)}, expected {self.n}/{self.m}")
        if px is not None and len(px) != len(self._p_data):
            raise ValueError(f"OSQP update: Px has {len(px)} values, the pattern {len(self._p_data)}")
        if ax is not None and len(ax) != len(self._a_data):
            raise ValueError(f"OSQP update: Ax has {len(ax)} values, the pattern {len(self._a_data)}")
        # sums are finite iff every entry is (barring overflow, impossible with O(1) scaled data); l <= u is
        # False for a NaN bound too, so one comparison covers both bound checks
        finite = math.isfinite(float(q.sum()))
        if px is not None:
            finite = finite and math.isfinite(float(px.sum()))
        if ax is not None:
            finite = finite and math.isfinite(float(ax.sum()))
        if not finite:
            return SolverCode.NAN_INPUT
        if not np.less_equal(l, u, out=self._ok_m).all():
            return SolverCode.NAN_INPUT if bool(np.any(np.isnan(l)) or np.any(np.isnan(u))) else SolverCode.INFEASIBLE
        return None
