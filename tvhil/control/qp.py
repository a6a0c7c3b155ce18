"""The allocator's two-variable box-constrained QP: its status codes and its exact active-set solver (no osqp).
Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum


class SolverCode(IntEnum):
    """Allocator solver status as sent on CAN (``TV_Status.SolverStatus``)."""

    SOLVED = 0
    SOLVED_INACCURATE = 1
    MAX_ITER = 2
    INFEASIBLE = 3        # l > u for some variable, or OSQP reports primal/dual infeasibility
    NAN_INPUT = 4         # a non-finite number in q, l or u: the solver was not called
    NOT_RUN = 5           # the allocator did not run this cycle (mode OFF / INACTIVE / DEGRADED)
    OTHER = 6             # any other OSQP outcome (non-convex, time limit, interrupted, unsolved)


@dataclass(frozen=True)
class BoxQPSolution:
    """Result of one solve: x1, x2 (problem units), the status code, iterations and the objective value."""

    x1: float
    x2: float
    code: SolverCode
    iterations: int
    objective: float


def objective(p11: float, p12: float, p22: float, q1: float, q2: float, x1: float, x2: float) -> float:
    """0.5 x^T P x + q^T x."""
    return 0.5 * (p11 * x1 * x1 + 2.0 * p12 * x1 * x2 + p22 * x2 * x2) + q1 * x1 + q2 * x2


def check_box(q1: float, q2: float, l1: float, l2: float, u1: float, u2: float) -> SolverCode | None:
    """``NAN_INPUT`` if any number is NaN (or q infinite), ``INFEASIBLE`` if l > u, else ``None`` (solvable).

    Infinite bounds are allowed (an unbounded side); NaN bounds are not.
    """
    if not (math.isfinite(q1) and math.isfinite(q2)):
        return SolverCode.NAN_INPUT
    if math.isnan(l1) or math.isnan(l2) or math.isnan(u1) or math.isnan(u2):
        return SolverCode.NAN_INPUT
    if l1 > u1 or l2 > u2:
        return SolverCode.INFEASIBLE
    return None


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def solve_box_qp_exact(
    p11: float, p12: float, p22: float, q1: float, q2: float, l1: float, l2: float, u1: float, u2: float
) -> BoxQPSolution:
    """Exact minimiser of the 2-variable box QP by active-set enumeration.

    Candidates: the unconstrained minimum (if inside the box), and for each edge x_i = l_i or x_i = u_i the 1-D
    minimiser over x_j clipped to [l_j, u_j] (clipping makes the corners candidates too). For a convex problem the
    minimum over the box is the unconstrained one if it is feasible, otherwise it lies on an edge, so the best edge
    candidate is exact. Non-finite input or l > u gives ``NAN_INPUT`` / ``INFEASIBLE`` with x = (nan, nan).

    Raises:
        ValueError: if P is not positive definite.
    """
    bad = check_box(q1, q2, l1, l2, u1, u2)
    if bad is not None:
        return BoxQPSolution(math.nan, math.nan, bad, 0, math.nan)
    det = p11 * p22 - p12 * p12
    if not (p11 > 0.0 and p22 > 0.0 and det > 0.0):
        raise ValueError(f"P = [[{p11}, {p12}], [{p12}, {p22}]] is not positive definite")
    # unconstrained: P x = -q
    x1 = (-q1 * p22 + q2 * p12) / det
    x2 = (-q2 * p11 + q1 * p12) / det
    if l1 <= x1 <= u1 and l2 <= x2 <= u2:
        return BoxQPSolution(x1, x2, SolverCode.SOLVED, 0, objective(p11, p12, p22, q1, q2, x1, x2))
    best_f = math.inf
    b1 = b2 = math.nan
    # edges x1 = fixed: minimise 0.5 p22 x2^2 + (p12 x1 + q2) x2
    for e1 in (l1, u1):
        if math.isfinite(e1):
            e2 = _clip(-(p12 * e1 + q2) / p22, l2, u2)
            f = objective(p11, p12, p22, q1, q2, e1, e2)
            if f < best_f:
                best_f, b1, b2 = f, e1, e2
    # edges x2 = fixed: minimise 0.5 p11 x1^2 + (p12 x2 + q1) x1
    for e2 in (l2, u2):
        if math.isfinite(e2):
            e1 = _clip(-(p12 * e2 + q1) / p11, l1, u1)
            f = objective(p11, p12, p22, q1, q2, e1, e2)
            if f < best_f:
                best_f, b1, b2 = f, e1, e2
    return BoxQPSolution(b1, b2, SolverCode.SOLVED, 0, best_f)
