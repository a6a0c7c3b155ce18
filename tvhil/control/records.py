"""Named records for the controller's compiled kernels: the vehicle's numbers, a tuning's numbers and an
estimator's state, each a one-element numpy structured array that numba compiles field access on.

A kernel reads ``P["mass_kg"]`` and writes ``S["mu_car"] = ...`` on ``P = vehicle[0]``, ``S = state[0]``: one
readable source for the compiled code and the interpreted one (``NUMBA_DISABLE_JIT=1``, where the same item
access works on numpy's records). A structured array passes into a compiled function in about a microsecond; a
named tuple of the same thirty numbers takes three.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from tvhil.params import VehicleParams

#: the vehicle's numbers the controller's kernels use, SI units, named as on :class:`~tvhil.params.VehicleParams`
#: (``motor_``, ``wheels_`` prefix the nested groups)
VEHICLE_FIELDS = (
    "mass_kg", "yaw_inertia_kgm2", "wheelbase_m", "lf_m", "lr_m", "track_front_m", "track_rear_m", "cg_height_m",
    "c_alpha_front_npr", "c_alpha_rear_npr", "rolling_radius_m", "air_density_kgpm3", "drag_coefficient",
    "frontal_area_m2", "aero_height_m", "gravity_mps2", "steering_ratio", "understeer_gradient",
    "motor_peak_traction_torque_nm", "motor_peak_regen_torque_nm", "motor_power_limit_w",
    "motor_torque_rate_limit_nmps", "motor_response_time_constant_s", "wheels_driven_inertia_kgm2",
)
VEHICLE_DTYPE = np.dtype([(name, np.float64) for name in VEHICLE_FIELDS])

_vehicle_cache: dict[int, tuple[VehicleParams, np.ndarray]] = {}


def vehicle_record(p: VehicleParams) -> np.ndarray:
    """The one-element record of ``p``'s numbers (:data:`VEHICLE_FIELDS`), built once per parameter set."""
    hit = _vehicle_cache.get(id(p))
    if hit is not None and hit[0] is p:
        return hit[1]
    rec = np.zeros(1, VEHICLE_DTYPE)
    for name in VEHICLE_FIELDS:
        group, _, attr = name.partition("_")
        if group in ("motor", "wheels") and not hasattr(p, name):
            rec[0][name] = float(getattr(getattr(p, group), attr))
        else:
            rec[0][name] = float(getattr(p, name))
    rec.setflags(write=False)
    if len(_vehicle_cache) > 64:  # parameter sets are few; a sweep's per-case sets must not pile up
        _vehicle_cache.clear()
    _vehicle_cache[id(p)] = (p, rec)
    return rec


def config_record(config: Any) -> np.ndarray:
    """A frozen dataclass of numbers (a tuning) as a one-element read-only record with the same field names."""
    names = [f.name for f in dataclasses.fields(config)]
    rec = np.zeros(1, np.dtype([(n, np.float64) for n in names]))
    for n in names:
        rec[0][n] = float(getattr(config, n))
    rec.setflags(write=False)
    return rec


def state_record(dtype: np.dtype) -> np.ndarray:
    """A zeroed one-element state record of ``dtype`` (the estimator's ``reset`` fills it)."""
    return np.zeros(1, dtype)
