"""numba for the controller's numeric kernels: one readable source, compiled, or interpreted with
``NUMBA_DISABLE_JIT=1`` (the tests run both)."""

from __future__ import annotations

from typing import Any, Callable, TypeVar, cast

from numba import njit

_F = TypeVar("_F", bound=Callable[..., Any])


def jit(fn: _F) -> _F:
    """``numba.njit(cache=True)`` keeping the function's signature for the type checker; IEEE arithmetic as numpy's
    (``error_model="numpy"``: a division by zero gives inf/NaN, caught by the callers' checks, not an exception).
    The machine code is cached beside the source (``__pycache__``): compiled once per install or source change."""
    return cast(_F, njit(cache=True, error_model="numpy")(fn))
