"""The controller's linear model: single-track lateral dynamics at a scheduled speed (x = [vy, r], u = M_z,
d = delta; numpy only). Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tvhil.control.jit import jit
from tvhil.config.vehicle import VehicleParams

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LinearModel:
    """A, B, E of the lateral model at ``vx_mps``."""

    vx_mps: float
    A: Array
    B: Array
    E: Array

    @property
    def eigenvalues(self) -> NDArray[np.complex128]:
        """Eigenvalues of A, 1/s."""
        return np.linalg.eigvals(self.A).astype(np.complex128)


def linearize(p: VehicleParams, vx_mps: float) -> LinearModel:
    """A, B, E at forward speed ``vx_mps`` (> 0)."""
    if not vx_mps > 0.0:
        raise ValueError(f"linearize needs vx > 0, got {vx_mps}")
    m, iz = p.mass_kg, p.yaw_inertia_kgm2
    lf, lr = p.lf_m, p.lr_m
    cf, cr = p.c_alpha_front_npr, p.c_alpha_rear_npr
    v = vx_mps
    a = np.array(
        [
            [-(cf + cr) / (m * v), -(lf * cf - lr * cr) / (m * v) - v],
            [-(lf * cf - lr * cr) / (iz * v), -(lf * lf * cf + lr * lr * cr) / (iz * v)],
        ]
    )
    b = np.array([[0.0], [1.0 / iz]])
    e = np.array([[cf / m], [lf * cf / iz]])
    return LinearModel(v, a, b, e)


def characteristic_speed(p: VehicleParams) -> float:
    """sqrt(L / K) for an understeering car (speed of the largest yaw-rate gain), m/s; ``inf`` if neutral."""
    k = p.understeer_gradient
    return math.sqrt(p.wheelbase_m / k) if k > 0 else math.inf


def critical_speed(p: VehicleParams) -> float:
    """sqrt(-L / K) for an oversteering car (above it the car is unstable), m/s; ``inf`` if understeering."""
    k = p.understeer_gradient
    return math.sqrt(-p.wheelbase_m / k) if k < 0 else math.inf


@jit
def _yaw_gain(wheelbase_m: float, k_rad_per_mps2: float, vx_mps: float) -> float:
    """vx / (L + K vx^2), 1/s."""
    gain: float = vx_mps / (wheelbase_m + k_rad_per_mps2 * vx_mps * vx_mps)
    return gain


def steady_state_yaw_gain(p: VehicleParams, vx_mps: float, k_rad_per_mps2: float | None = None) -> float:
    """Steady-state r/delta = vx / (L + K vx^2), 1/s (``K`` defaults to the car's own understeer gradient)."""
    k = p.understeer_gradient if k_rad_per_mps2 is None else k_rad_per_mps2
    return _yaw_gain(p.wheelbase_m, k, vx_mps)


@jit
def steady_state_yaw_gain_rec(vehicle: np.ndarray, vx_mps: float) -> float:
    """:func:`steady_state_yaw_gain` with the car's own understeer gradient, from its record
    (:func:`~tvhil.control.records.vehicle_record`), 1/s. The compiled estimators call this one."""
    P = vehicle[0]
    return _yaw_gain(P["wheelbase_m"], P["understeer_gradient"], vx_mps)


def expm(m: Array) -> Array:
    """Matrix exponential by scaling and squaring with a degree-13 Taylor sum (small matrices only)."""
    norm = float(np.max(np.sum(np.abs(m), axis=1))) if m.size else 0.0
    s = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = m / (2.0**s)
    n = m.shape[0]
    result = np.eye(n)
    term = np.eye(n)
    for k in range(1, 14):
        term = term @ scaled / k
        result = result + term
    for _ in range(s):
        result = result @ result
    return result


@dataclass(frozen=True)
class DiscreteModel:
    """Exact zero-order-hold discretisation x[k+1] = Ad x[k] + Bd u[k] + Ed d[k] at period ``dt_s``."""

    vx_mps: float
    dt_s: float
    Ad: Array
    Bd: Array
    Ed: Array


def discretize(model: LinearModel, dt_s: float) -> DiscreteModel:
    """Exact ZOH of (A, [B E]) via the exponential of the augmented matrix [[A, B, E], [0, 0, 0]] dt."""
    if not dt_s > 0.0:
        raise ValueError(f"discretize needs dt > 0, got {dt_s}")
    n = model.A.shape[0]
    nu = model.B.shape[1]
    nd = model.E.shape[1]
    big = np.zeros((n + nu + nd, n + nu + nd))
    big[:n, :n] = model.A
    big[:n, n : n + nu] = model.B
    big[:n, n + nu :] = model.E
    phi = expm(big * dt_s)
    return DiscreteModel(model.vx_mps, dt_s, phi[:n, :n], phi[:n, n : n + nu], phi[:n, n + nu :])
