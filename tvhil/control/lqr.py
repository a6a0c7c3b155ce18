"""Gain-scheduled LQR yaw-moment feedback: the discrete Riccati equation (numpy only) and the speed schedule.
Design notes: docs/design/control.md."""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tvhil.errors import SolverError
from tvhil.control.linear import discretize, linearize
from tvhil.config.vehicle import VehicleParams

Array = NDArray[np.float64]


def solve_dare(a: Array, b: Array, q: Array, r: Array, *, tol: float = 1e-13, max_iter: int = 60) -> Array:
    """Stabilising solution X of X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q by the doubling algorithm.

    Iteration (A_0 = A, G_0 = B R^-1 B', H_0 = Q; W = I + G_k H_k)::

        A_{k+1} = A_k W^-1 A_k,  G_{k+1} = G_k + A_k W^-1 G_k A_k',  H_{k+1} = H_k + A_k' H_k W^-1 A_k  -> H_k -> X

    Raises:
        SolverError: if the iteration does not converge (e.g. (A, B) not stabilisable) or the residual is large.
    """
    n = a.shape[0]
    eye = np.eye(n)
    ak = a.astype(np.float64).copy()
    gk = b @ np.linalg.solve(r, b.T)
    hk = q.astype(np.float64).copy()
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(max_iter):
            w = eye + gk @ hk
            try:
                v1 = np.linalg.solve(w, ak)        # W^-1 A_k
                v2 = np.linalg.solve(w, gk)        # W^-1 G_k
            except np.linalg.LinAlgError:
                raise SolverError("discrete Riccati equation: singular doubling step") from None
            h_next = hk + ak.T @ hk @ v1
            gk = gk + ak @ v2 @ ak.T
            ak = ak @ v1
            h_next = 0.5 * (h_next + h_next.T)
            if not np.all(np.isfinite(h_next)):
                raise SolverError("discrete Riccati equation: doubling iteration diverged (not stabilisable?)")
            done = float(np.max(np.abs(h_next - hk))) <= tol * max(1.0, float(np.max(np.abs(h_next))))
            hk = h_next
            if done:
                break
        else:
            raise SolverError("discrete Riccati equation: doubling iteration did not converge")
    x = hk
    btx = b.T @ x
    resid = a.T @ x @ a - a.T @ x @ b @ np.linalg.solve(r + btx @ b, btx @ a) + q - x
    if not np.all(np.isfinite(x)) or float(np.max(np.abs(resid))) > 1e-8 * max(1.0, float(np.max(np.abs(x)))):
        raise SolverError("discrete Riccati equation: solution has a large residual")
    return x


def dlqr(a: Array, b: Array, q: Array, r: Array) -> tuple[Array, Array]:
    """Discrete LQR: (K, X) with u = -K x minimising sum x'Qx + u'Ru."""
    x = solve_dare(a, b, q, r)
    k: Array = np.asarray(np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a), dtype=np.float64)
    return k, x


@dataclass(frozen=True)
class LqrWeights:
    """Bryson-rule weights: the error that costs as much as ``mz_scale_nm`` of yaw moment.

    Q = diag(1/vy_err_mps^2, 1/r_err_rps^2, 1/int_err_rad^2), R = 1/mz_scale_nm^2.
    """

    vy_err_mps: float
    r_err_rps: float
    int_err_rad: float
    mz_scale_nm: float

    def q_matrix(self) -> Array:
        """Q, 3 x 3."""
        return np.diag([self.vy_err_mps**-2, self.r_err_rps**-2, self.int_err_rad**-2])

    def r_matrix(self) -> Array:
        """R, 1 x 1."""
        return np.array([[self.mz_scale_nm**-2]])


def augmented_model(p: VehicleParams, vx_mps: float, dt_s: float) -> tuple[Array, Array]:
    """(Az, Bz) of the augmented error model at ``vx_mps`` (see the design notes)."""
    dm = discretize(linearize(p, vx_mps), dt_s)
    az = np.zeros((3, 3))
    az[:2, :2] = dm.Ad
    az[2, 1] = dt_s
    az[2, 2] = 1.0
    bz = np.zeros((3, 1))
    bz[:2, :] = dm.Bd
    return az, bz


@dataclass(frozen=True)
class LqrSchedule:
    """LQR gains on a speed grid, interpolated linearly (clamped at the grid ends).

    Attributes:
        vx_grid_mps: ascending grid speeds, m/s.
        gains: per grid speed (k_vy N m/(m/s), k_r N m/(rad/s), k_int N m/rad).
        dt_s: the control period the gains were designed for, s.
    """

    vx_grid_mps: tuple[float, ...]
    gains: tuple[tuple[float, float, float], ...]
    dt_s: float

    def gains_at(self, vx_mps: float) -> tuple[float, float, float]:
        """(k_vy, k_r, k_int) at ``vx_mps`` by linear interpolation between grid points (floats, no numpy)."""
        g = self.vx_grid_mps
        if vx_mps <= g[0]:
            return self.gains[0]
        if vx_mps >= g[-1]:
            return self.gains[-1]
        i = bisect.bisect_right(g, vx_mps) - 1
        w = (vx_mps - g[i]) / (g[i + 1] - g[i])
        a, b = self.gains[i], self.gains[i + 1]
        return (a[0] + w * (b[0] - a[0]), a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))


def speed_grid(vx_min_mps: float, vx_max_mps: float, step_mps: float) -> tuple[float, ...]:
    """vx_min, vx_min + step, ..., vx_max (the last point is vx_max exactly)."""
    n = max(1, int(round((vx_max_mps - vx_min_mps) / step_mps)))
    return tuple(float(v) for v in np.linspace(vx_min_mps, vx_max_mps, n + 1))


#: schedules already solved, by (vehicle, period, weights, grid): a sweep builds thousands of controllers for a few
#: cars (39 Riccati solves, 26 ms each time); a schedule is immutable, so controllers share it
_SCHEDULES: dict[str, LqrSchedule] = {}
_SCHEDULES_MAX = 32


def build_schedule(p: VehicleParams, dt_s: float, weights: LqrWeights, grid_mps: tuple[float, ...]) -> LqrSchedule:
    """Solve the LQR at every grid speed (or return the schedule already solved for the same arguments).

    Raises:
        SolverError: if a Riccati equation fails at some speed (the message names it).
    """
    key = repr((p, dt_s, weights, tuple(grid_mps)))
    hit = _SCHEDULES.get(key)
    if hit is not None:
        return hit
    sched = _solve_schedule(p, dt_s, weights, grid_mps)
    if len(_SCHEDULES) >= _SCHEDULES_MAX:
        _SCHEDULES.pop(next(iter(_SCHEDULES)))
    _SCHEDULES[key] = sched
    return sched


def _solve_schedule(p: VehicleParams, dt_s: float, weights: LqrWeights, grid_mps: tuple[float, ...]) -> LqrSchedule:
    q, r = weights.q_matrix(), weights.r_matrix()
    gains: list[tuple[float, float, float]] = []
    for v in grid_mps:
        az, bz = augmented_model(p, v, dt_s)
        try:
            k, _ = dlqr(az, bz, q, r)
        except SolverError as exc:
            raise SolverError(f"LQR at vx = {v:g} m/s: {exc}") from None
        gains.append((float(k[0, 0]), float(k[0, 1]), float(k[0, 2])))
    return LqrSchedule(tuple(grid_mps), tuple(gains), dt_s)


def closed_loop_eigenvalues(p: VehicleParams, vx_mps: float, dt_s: float, gains: tuple[float, float, float]) -> NDArray[np.complex128]:
    """Eigenvalues of Az - Bz K at ``vx_mps`` with the given gains (frozen-speed analysis)."""
    az, bz = augmented_model(p, vx_mps, dt_s)
    k = np.array([gains])
    return np.linalg.eigvals(az - bz @ k).astype(np.complex128)
