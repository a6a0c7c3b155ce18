"""OSQP adapter: the only module of tvhil that imports :mod:`osqp`.

It solves the allocator's 2-variable box QP (see :mod:`tvhil.control.qp`)::

    minimise 0.5 x^T P x + q^T x   subject to   l <= I x <= u

The problem is set up once (``osqp.OSQP().setup(P, q, A=I, l, u, ...)``); each cycle only ``update(q, l, u)`` is
called, and ``update(Px=...)`` only when the weights change. Warm starting is on (the previous solution and
multipliers start the next solve). ``verbose=False`` and ``polishing=False``: polishing is not needed for the
accuracy target (checked against the exact solver in the tests and the benchmark) and keeping it off removes the
one code path that can print from inside the C library; ``tests/test_control_solver.py`` checks with ``capfd`` that
nothing reaches stdout/stderr in the loop.

``scipy.sparse`` is imported only because ``OSQP.setup`` takes CSC matrices; scipy is a hard dependency of osqp
itself (``osqp.interface`` imports it), so this adds nothing to the install.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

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
        s = self.settings
        self._solver = osqp.OSQP()
        try:
            self._solver.setup(
                p_csc, self._q, a_csc, self._l, self._u,
                verbose=False, polishing=s.polishing, warm_starting=True,
                eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
                check_termination=s.check_termination, rho=s.rho, adaptive_rho=s.adaptive_rho,
                adaptive_rho_interval=s.adaptive_rho_interval,
            )
        except Exception as exc:  # osqp raises ValueError/OSQPException/AssertionError on bad data
            raise SolverError(f"OSQP setup failed: {exc!r}") from exc

    @property
    def hessian(self) -> tuple[float, float, float]:
        """The current (p11, p12, p22)."""
        return self._p

    def update_hessian(self, p11: float, p12: float, p22: float) -> None:
        """Replace P's values (same pattern): call only when the weights change (it refactorises the KKT system)."""
        if (p11, p12, p22) == self._p:
            return
        self._px[0], self._px[1], self._px[2] = p11, p12, p22
        self._solver.update(Px=self._px)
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
        self._solver.update(q=q, l=lo, u=up)
        res = self._solver.solve(raise_error=False)
        info = res.info
        code = osqp_status_to_code(info.status_val)
        x = res.x
        x1, x2 = float(x[0]), float(x[1])
        if code in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE) and not (math.isfinite(x1) and math.isfinite(x2)):
            code = SolverCode.OTHER
        if code not in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE):
            return BoxQPSolution(math.nan, math.nan, code, int(info.iter), math.nan)
        p11, p12, p22 = self._p
        return BoxQPSolution(x1, x2, code, int(info.iter), objective(p11, p12, p22, q1, q2, x1, x2))
