"""Math for the compiled kernels that gives CPython's numbers bit for bit where numba's differs (hypot).
Design notes: docs/design/control.md."""

from __future__ import annotations

import math

from tvhil.control.jit import jit

_VELTKAMP = 134217729.0  # 2**27 + 1: splits a double into a 26-bit upper and a 27-bit lower part
_TWO_TO_MINUS_1024 = 5.562684646268003e-309  # below it frexp's exponent is < -1023: 2**-exponent overflows




@jit
def _veltkamp_split(x: float) -> tuple[float, float]:
    """x = hi + lo exactly, hi with the upper 26 bits of x's mantissa (so hi * hi and hi * lo are exact)."""
    t = x * _VELTKAMP
    hi = t - (t - x)
    return hi, x - hi


@jit
def _compensated_add(total: float, lost: float, x: float) -> tuple[float, float]:
    """``total + x`` and ``lost`` plus what that addition rounded off (|total| >= |x|: Neumaier's summation)."""
    new_total = total + x
    return new_total, lost + ((total - new_total) + x)


@jit
def py_hypot(x: float, y: float) -> float:
    """sqrt(x^2 + y^2) as CPython 3.11's ``math.hypot`` computes it, bit for bit (units of x and y).

    CPython's ``vector_norm`` (Modules/mathmodule.c, 3.11): a lossless power-of-two scaling, squares split exactly
    (Veltkamp-Dekker), a compensated sum and a differential correction of the square root, operation by operation.
    numba's ``math.hypot`` is libm's, which differs from it in the last bit for about 0.6 % of inputs. (CPython 3.12
    changed the algorithm: re-check this against ``math.hypot`` on a new interpreter.)
    """
    ax = abs(x)
    ay = abs(y)
    if math.isinf(ax) or math.isinf(ay):
        return math.inf
    if math.isnan(ax) or math.isnan(ay):
        return math.nan
    big = max(ax, ay)
    if big == 0.0:
        return 0.0
    csum = 1.0  # 1 + the sum of squares (so that |csum| >= every addend); what its additions lost in frac1..3
    frac1 = 0.0
    if big < _TWO_TO_MINUS_1024:  # the power-of-two scale would overflow: divided by the largest instead
        for v in (ax, ay):
            q = v / big
            csum, frac1 = _compensated_add(csum, frac1, q * q)
        tiny: float = big * math.sqrt(csum - 1.0 + frac1)
        return tiny
    scale = math.ldexp(1.0, -math.frexp(big)[1])  # big * scale in [0.5, 1)
    frac2 = 0.0
    frac3 = 0.0
    for v in (ax, ay):
        hi, lo = _veltkamp_split(v * scale)
        csum, frac1 = _compensated_add(csum, frac1, hi * hi)
        csum, frac2 = _compensated_add(csum, frac2, 2.0 * hi * lo)
        frac3 += lo * lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2 + frac3))
    # the differential correction h + (sum - h^2) / (2 h), sum - h^2 as exactly
    hi, lo = _veltkamp_split(h)
    csum, frac1 = _compensated_add(csum, frac1, -hi * hi)
    csum, frac2 = _compensated_add(csum, frac2, -2.0 * hi * lo)
    csum, frac3 = _compensated_add(csum, frac3, -lo * lo)
    residual = csum - 1.0 + (frac1 + frac2 + frac3)
    norm: float = (h + residual / (2.0 * h)) / scale
    return norm
