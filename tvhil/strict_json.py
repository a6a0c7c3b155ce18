"""Strict JSON out: NaN and the infinities, which JSON does not have (``json.dumps`` writes them as the non-standard
``NaN``/``Infinity`` that other readers refuse), are written as ``null``. Every JSON file and line tvhil writes goes
through :func:`dumps`."""

from __future__ import annotations

import json
import math
import numbers
from typing import Any


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (also numpy's) inside dicts, lists and tuples replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, numbers.Real) and not isinstance(obj, numbers.Integral):  # numpy's float32, ...
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite_or_none` of ``obj`` with ``allow_nan=False`` (keyword arguments as
    ``json.dumps``'s, e.g. ``indent``, ``default=str`` for paths)."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)
