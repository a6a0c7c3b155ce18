"""Magic Formula 5.2 tyre, steady state, zero camber: pure- and combined-slip forces (N, rad), numba-compiled.
Design notes: docs/design/sim.md (equation sources, sign convention, deviations from MF 6.1)."""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, TypeVar, cast

import numpy as np
from numba import njit

from tvhil.config.tir import MF52_KEYS

__all__ = [
    "coefficient_array",
    "mf_fx0",
    "mf_fy0",
    "mf_combined",
    "cornering_stiffness_npr",
    "slip_stiffness_n",
    "peak_slip_ratio",
    "peak_slip_angle_rad",
]

_F = TypeVar("_F", bound=Callable[..., Any])


def _jit(fn: _F) -> _F:
    """``numba.njit(cache=True)`` keeping the function's signature for the type checker."""
    return cast(_F, njit(cache=True)(fn))


# Index of each coefficient in the array, in MF52_KEYS order (checked below and in tests/test_tyre.py).
(
    FNOMIN, UNLOADED_RADIUS,
    PCX1, PDX1, PDX2, PEX1, PEX2, PEX3, PEX4, PKX1, PKX2, PKX3, PHX1, PHX2, PVX1, PVX2,
    RBX1, RBX2, RCX1, REX1, REX2, RHX1,
    PCY1, PDY1, PDY2, PEY1, PEY2, PEY3, PKY1, PKY2, PHY1, PHY2, PVY1, PVY2,
    RBY1, RBY2, RBY3, RCY1, REY1, REY2, RHY1, RHY2, RVY1, RVY2, RVY4, RVY5, RVY6,
) = range(47)
if len(MF52_KEYS) != 47 or MF52_KEYS[PKY1] != "PKY1" or MF52_KEYS[RVY6] != "RVY6":
    raise ImportError("sim.tyre's coefficient indices do not match tvhil.config.tir.MF52_KEYS")

#: Guard against division by zero (the MF's epsilon): added to denominators that vanish only at zero load.
EPS = 1e-9


def coefficient_array(coeffs: Mapping[str, float]) -> np.ndarray:
    """The coefficients as a float64 array in :data:`~tvhil.config.tir.MF52_KEYS` order; a missing name is 0.0."""
    unknown = set(coeffs) - set(MF52_KEYS)
    if unknown:
        raise KeyError(f"not MF 5.2 coefficients tvhil uses: {', '.join(sorted(unknown))}")
    return np.array([float(coeffs.get(k, 0.0)) for k in MF52_KEYS], dtype=np.float64)


@_jit
def _dfz(c: np.ndarray, fz: float) -> float:
    """Normalised load change dfz = (Fz - Fz0) / Fz0 (4.E2a with LFZO = 1)."""
    fz0 = c[FNOMIN]
    return float((fz - fz0) / fz0)


@_jit
def _magic(b: float, cc: float, d: float, e: float, x: float) -> float:
    """The Magic Formula y = D sin(C atan(B x - E (B x - atan(B x))))."""
    bx = b * x
    return d * math.sin(cc * math.atan(bx - e * (bx - math.atan(bx))))


@_jit
def _weight(b: float, cc: float, e: float, x: float) -> float:
    """The cosine weighting shape cos(C atan(B x - E (B x - atan(B x)))) of the combined-slip G functions."""
    bx = b * x
    return math.cos(cc * math.atan(bx - e * (bx - math.atan(bx))))


@_jit
def slip_stiffness_n(c: np.ndarray, fz: float) -> float:
    """Longitudinal slip stiffness Kxk = Fz (PKX1 + PKX2 dfz) exp(PKX3 dfz), N per unit slip (4.E15)."""
    if fz <= 0.0:
        return 0.0
    dfz = _dfz(c, fz)
    return float(fz * (c[PKX1] + c[PKX2] * dfz) * math.exp(c[PKX3] * dfz))


@_jit
def _kya(c: np.ndarray, fz: float) -> float:
    """Cornering stiffness Kya = PKY1 Fz0 sin(2 atan(Fz / (PKY2 Fz0))), N/rad, the file's sign (4.E25, gamma 0)."""
    fz0 = c[FNOMIN]
    return float(c[PKY1] * fz0 * math.sin(2.0 * math.atan(fz / (c[PKY2] * fz0 + EPS))))


@_jit
def cornering_stiffness_npr(c: np.ndarray, fz: float) -> float:
    """Cornering stiffness |Kya| at alpha = 0 as a positive number, N/rad (0 at Fz <= 0)."""
    if fz <= 0.0:
        return 0.0
    return abs(_kya(c, fz))


@_jit
def mf_fx0(c: np.ndarray, fz: float, kappa: float, mu: float) -> float:
    """Pure longitudinal force Fx0, N, at load ``fz`` (N), slip ratio ``kappa`` and friction scale ``mu``."""
    if fz <= 0.0:
        return 0.0
    dfz = _dfz(c, fz)
    shx = c[PHX1] + c[PHX2] * dfz  # 4.E17
    kx = kappa + shx  # 4.E10
    cx = c[PCX1]  # 4.E11
    mux = (c[PDX1] + c[PDX2] * dfz) * mu  # 4.E13
    dx = mux * fz  # 4.E12
    sgn = 1.0 if kx > 0.0 else (-1.0 if kx < 0.0 else 0.0)
    ex = min((c[PEX1] + c[PEX2] * dfz + c[PEX3] * dfz * dfz) * (1.0 - c[PEX4] * sgn), 1.0)  # 4.E14
    kxk = slip_stiffness_n(c, fz)  # 4.E15
    bx = kxk / (cx * dx + EPS)  # 4.E16
    svx = fz * (c[PVX1] + c[PVX2] * dfz) * mu  # 4.E18
    return float(_magic(bx, cx, dx, ex, kx) + svx)  # 4.E9


@_jit
def _muy(c: np.ndarray, fz: float, mu: float) -> float:
    """Lateral friction coefficient muy = (PDY1 + PDY2 dfz) mu (4.E23, gamma 0)."""
    return float((c[PDY1] + c[PDY2] * _dfz(c, fz)) * mu)


@_jit
def mf_fy0(c: np.ndarray, fz: float, alpha: float, mu: float) -> float:
    """Pure lateral force Fy0, N, at load ``fz`` (N), slip angle ``alpha`` (rad) and friction scale ``mu``."""
    if fz <= 0.0:
        return 0.0
    dfz = _dfz(c, fz)
    shy = c[PHY1] + c[PHY2] * dfz  # 4.E27
    ay = alpha + shy  # 4.E20
    cy = c[PCY1]  # 4.E21
    dy = _muy(c, fz, mu) * fz  # 4.E22
    sgn = 1.0 if ay > 0.0 else (-1.0 if ay < 0.0 else 0.0)
    ey = min((c[PEY1] + c[PEY2] * dfz) * (1.0 - c[PEY3] * sgn), 1.0)  # 4.E24
    by = _kya(c, fz) / (cy * dy + EPS)  # 4.E26
    svy = fz * (c[PVY1] + c[PVY2] * dfz) * mu  # 4.E29
    return float(_magic(by, cy, dy, ey, ay) + svy)  # 4.E19


@_jit
def mf_combined(c: np.ndarray, fz: float, kappa: float, alpha: float, mu: float) -> tuple[float, float]:
    """Combined-slip forces (Fx, Fy), N: the pure-slip forces weighted by Gxa and Gyk plus SVyk (4.E50-4.E67)."""
    if fz <= 0.0:
        return 0.0, 0.0
    dfz = _dfz(c, fz)
    # longitudinal force, weighted by the slip angle
    shxa = c[RHX1]  # 4.E57
    alpha_s = alpha + shxa  # 4.E53
    bxa = c[RBX1] * math.cos(math.atan(c[RBX2] * kappa))  # 4.E54
    cxa = c[RCX1]  # 4.E55
    exa = min(c[REX1] + c[REX2] * dfz, 1.0)  # 4.E56
    gxa = _weight(bxa, cxa, exa, alpha_s) / _weight(bxa, cxa, exa, shxa)  # 4.E51-4.E52
    fx = gxa * mf_fx0(c, fz, kappa, mu)  # 4.E50
    # lateral force, weighted by the slip ratio, plus the slip-ratio-induced side force
    shyk = c[RHY1] + c[RHY2] * dfz  # 4.E65
    kappa_s = kappa + shyk  # 4.E61
    byk = c[RBY1] * math.cos(math.atan(c[RBY2] * (alpha - c[RBY3])))  # 4.E62
    cyk = c[RCY1]  # 4.E63
    eyk = min(c[REY1] + c[REY2] * dfz, 1.0)  # 4.E64
    gyk = _weight(byk, cyk, eyk, kappa_s) / _weight(byk, cyk, eyk, shyk)  # 4.E59-4.E60
    dvyk = _muy(c, fz, mu) * fz * (c[RVY1] + c[RVY2] * dfz) * math.cos(math.atan(c[RVY4] * alpha))  # 4.E67
    svyk = dvyk * math.sin(c[RVY5] * math.atan(c[RVY6] * kappa))  # 4.E66
    fy = gyk * mf_fy0(c, fz, alpha, mu) + svyk  # 4.E58
    return fx, fy


def _argmax_abs(f: Callable[[float], float], hi: float) -> float:
    """The x in [0, hi] maximising |f(x)|: a 401-point grid, then golden-section search around the best point."""
    xs = np.linspace(0.0, hi, 401)
    values = np.array([abs(f(float(x))) for x in xs])
    i = int(np.argmax(values))
    a, b = float(xs[max(i - 1, 0)]), float(xs[min(i + 1, len(xs) - 1)])
    g = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = abs(f(x1)), abs(f(x2))
    while b - a > 1e-10 * max(hi, 1.0):
        if f1 >= f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = abs(f(x1))
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = abs(f(x2))
    return (a + b) / 2.0


def peak_slip_ratio(c: np.ndarray, fz: float, mu: float = 1.0) -> float:
    """The driving slip ratio in [0, 1] at which |Fx0| peaks (load ``fz`` N, friction scale ``mu``)."""
    return _argmax_abs(lambda k: float(mf_fx0(c, fz, k, mu)), 1.0)


def peak_slip_angle_rad(c: np.ndarray, fz: float, mu: float = 1.0) -> float:
    """The slip angle in [0, 0.6] rad (0-34 deg) at which |Fy0| peaks (load ``fz`` N, friction scale ``mu``)."""
    return _argmax_abs(lambda a: float(mf_fy0(c, fz, a, mu)), 0.6)
