"""numba for the controller's numeric kernels: one readable source, compiled, or interpreted with
``NUMBA_DISABLE_JIT=1`` (the tests run both)."""

from __future__ import annotations

from typing import Any, Callable, TypeVar, cast

from numba import njit

_F = TypeVar("_F", bound=Callable[..., Any])


def jit(fn: _F) -> _F:
    """``numba.njit(cache=True)`` keeping the function's signature for the type checker; IEEE arithmetic as numpy's
    (``error_model="numpy"``: a division by zero gives inf/NaN, caught by the callers' checks, not an exception).
    The machine code is cached in a folder named by all the kernels' sources (:mod:`tvhil.numba_cache`: numba checks
    a cached kernel against its own file only): compiled once per install or change of any kernel's source."""
    return cast(_F, njit(cache=True, error_model="numpy")(fn))
