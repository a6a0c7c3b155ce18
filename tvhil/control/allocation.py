"""Torque allocation: the rear wheel torques (N m) that best deliver the yaw moment first and the driver's total
torque second, within per-wheel bounds (OSQP). Design notes: docs/design/control.md."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from tvhil.control.qp import BoxQPSolution, SolverCode, solve_box_qp_exact
from tvhil.control.solver import OsqpBoxQP, OsqpSettings
from tvhil.config.vehicle import VehicleParams


@dataclass(frozen=True)
class AllocationWeights:
    """Objective weights, (N m)^-2: ``w_mz`` on the yaw-moment error, ``w_tsum`` on the total-torque error,
    ``w_dt`` on the change from the last command (per wheel)."""

    w_mz: float
    w_tsum: float
    w_dt: float


@dataclass(frozen=True)
class AllocationResult:
    """One allocation.

    Attributes:
        t_rl_nm, t_rr_nm: the command, N m (always inside the box where the box is valid).
        mz_nm: the yaw moment of the command, c (T_RR - T_RL), N m.
        tsum_nm: T_RL + T_RR, N m.
        code: solver status code (:class:`~tvhil.control.qp.SolverCode`).
        iterations: OSQP iterations (0 for the exact solver and the fallback).
        solve_time_s: wall time of update + solve, s.
        fallback: the closed-form fallback was used.
        raw_violation_nm: the solver's largest bound violation before clipping, N m.
    """

    t_rl_nm: float
    t_rr_nm: float
    mz_nm: float
    tsum_nm: float
    code: SolverCode
    iterations: int
    solve_time_s: float
    fallback: bool
    raw_violation_nm: float


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class TorqueAllocator:
    """The allocation QP solved by OSQP (``backend="osqp"``) or by the exact active-set solver (``"exact"``).

    The OSQP problem is set up once here; :meth:`allocate` only updates q, l, u (and P when the weights change).
    """

    def __init__(
        self,
        params: VehicleParams,
        weights: AllocationWeights,
        settings: OsqpSettings | None = None,
        backend: str = "osqp",
    ) -> None:
        if backend not in ("osqp", "exact"):
            raise ValueError(f"unknown allocator backend {backend!r}")
        self.params = params
        self.backend = backend
        self.c = params.track_rear_m / (2.0 * params.rolling_radius_m)
        self.t_scale_nm = params.motor.peak_traction_torque_nm
        self._base = weights
        self._mz_gain = 1.0
        self.weights = weights
        self._rho_t = 0.0
        self._rho_d = 0.0
        p11, p12, p22 = self._hessian(weights)
        self._qp = OsqpBoxQP(p11, p12, p22, settings) if backend == "osqp" else None
        self.fallback_count = 0

    def _hessian(self, w: AllocationWeights) -> tuple[float, float, float]:
        js = w.w_mz * self.c * self.c
        self._rho_t = w.w_tsum / js
        self._rho_d = w.w_dt / js
        d = 2.0 * (1.0 + self._rho_t + self._rho_d)
        return d, 2.0 * (-1.0 + self._rho_t), d

    @property
    def hessian(self) -> tuple[float, float, float]:
        """(p11, p12, p22) of the scaled problem."""
        return self._hessian(self.weights)

    def set_mz_weight_gain(self, gain: float) -> None:
        """Multiply w_mz by ``gain`` (>= 1; 1 restores the configured weights). Updates OSQP's P only on change."""
        if gain == self._mz_gain:
            return
        self._mz_gain = gain
        b = self._base
        self.weights = AllocationWeights(b.w_mz * gain, b.w_tsum, b.w_dt)
        p11, p12, p22 = self._hessian(self.weights)
        if self._qp is not None:
            self._qp.update_hessian(p11, p12, p22)

    def scaled_problem(
        self, mz_demand_nm: float, tsum_nm: float, t_last_nm: tuple[float, float],
        t_min_nm: tuple[float, float], t_max_nm: tuple[float, float],
    ) -> tuple[float, float, float, float, float, float, float, float, float]:
        """(p11, p12, p22, q1, q2, l1, l2, u1, u2) of the scaled QP (x = T / T_s)."""
        p11, p12, p22 = self._hessian(self.weights)
        ts = self.t_scale_nm
        m = mz_demand_nm / (self.c * ts)
        s = tsum_nm / ts
        rt, rd = self._rho_t, self._rho_d
        q1 = 2.0 * m - 2.0 * rt * s - 2.0 * rd * t_last_nm[0] / ts
        q2 = -2.0 * m - 2.0 * rt * s - 2.0 * rd * t_last_nm[1] / ts
        return p11, p12, p22, q1, q2, t_min_nm[0] / ts, t_min_nm[1] / ts, t_max_nm[0] / ts, t_max_nm[1] / ts

    def cost(self, t_rl_nm: float, t_rr_nm: float, mz_demand_nm: float, tsum_nm: float, t_last_nm: tuple[float, float]) -> float:
        """The unscaled objective at T, in the weights' units (dimensionless)."""
        w = self.weights
        em = self.c * (t_rr_nm - t_rl_nm) - mz_demand_nm
        es = t_rl_nm + t_rr_nm - tsum_nm
        d1, d2 = t_rl_nm - t_last_nm[0], t_rr_nm - t_last_nm[1]
        return w.w_mz * em * em + w.w_tsum * es * es + w.w_dt * (d1 * d1 + d2 * d2)

    def solve_exact(
        self, mz_demand_nm: float, tsum_nm: float, t_last_nm: tuple[float, float],
        t_min_nm: tuple[float, float], t_max_nm: tuple[float, float],
    ) -> BoxQPSolution:
        """The exact solution of the same problem, in N m (x1 = T_RL, x2 = T_RR)."""
        s = solve_box_qp_exact(*self.scaled_problem(mz_demand_nm, tsum_nm, t_last_nm, t_min_nm, t_max_nm))
        ts = self.t_scale_nm
        return BoxQPSolution(s.x1 * ts, s.x2 * ts, s.code, s.iterations, s.objective)

    def fallback(
        self, tsum_nm: float, t_last_nm: tuple[float, float], t_min_nm: tuple[float, float], t_max_nm: tuple[float, float]
    ) -> tuple[float, float]:
        """Equal split T_sum/2 clipped to the box; where the box is empty or not finite, to the motor limits.

        A non-finite T_sum is replaced by the last command's sum (or 0). Always returns finite torques.
        """
        mot = self.params.motor
        if not math.isfinite(tsum_nm):
            last = t_last_nm[0] + t_last_nm[1]
            tsum_nm = last if math.isfinite(last) else 0.0
        half = 0.5 * tsum_nm
        out: list[float] = []
        for i in range(2):
            lo, hi = t_min_nm[i], t_max_nm[i]
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                lo, hi = -mot.peak_regen_torque_nm, mot.peak_traction_torque_nm
            out.append(_clip(half, lo, hi))
        return out[0], out[1]

    def allocate(
        self, mz_demand_nm: float, tsum_nm: float, t_last_nm: tuple[float, float],
        t_min_nm: tuple[float, float], t_max_nm: tuple[float, float],
    ) -> AllocationResult:
        """Solve one cycle's allocation (see the design notes); falls back on any failure."""
        t0 = time.perf_counter_ns()
        prob = self.scaled_problem(mz_demand_nm, tsum_nm, t_last_nm, t_min_nm, t_max_nm)
        if self._qp is not None:
            sol = self._qp.solve(*prob[3:])
        else:
            sol = solve_box_qp_exact(*prob)
        elapsed = (time.perf_counter_ns() - t0) * 1e-9
        ts = self.t_scale_nm
        c = self.c
        if sol.code in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE):
            x1, x2 = sol.x1 * ts, sol.x2 * ts
            viol = max(t_min_nm[0] - x1, x1 - t_max_nm[0], t_min_nm[1] - x2, x2 - t_max_nm[1], 0.0)
            t1 = _clip(x1, t_min_nm[0], t_max_nm[0])
            t2 = _clip(x2, t_min_nm[1], t_max_nm[1])
            return AllocationResult(t1, t2, c * (t2 - t1), t1 + t2, sol.code, sol.iterations, elapsed, False, viol)
        self.fallback_count += 1
        t1, t2 = self.fallback(tsum_nm, t_last_nm, t_min_nm, t_max_nm)
        return AllocationResult(t1, t2, c * (t2 - t1), t1 + t2, sol.code, sol.iterations, elapsed, True, 0.0)
