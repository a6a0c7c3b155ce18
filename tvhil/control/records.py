"""Named records (one-element numpy structured arrays) for the compiled kernels: vehicle, tuning, state.
Design notes: docs/design/control.md."""

from __future__ import annotations

import ctypes
import dataclasses
from typing import Any

import numpy as np

from tvhil.config.vehicle import VehicleParams

#: the vehicle's numbers the controller's kernels use, SI units, named as on :class:`~tvhil.config.vehicle.VehicleParams`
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


_config_dtypes: dict[type, np.dtype] = {}


def config_record(config: Any) -> np.ndarray:
    """A frozen dataclass of numbers (a tuning) as a one-element read-only record with the same field names.

    Every record of one dataclass type shares one dtype object: numba finds a compiled function for its arguments'
    types by dtype, quickly only for the very same object (an equal new dtype costs a field-by-field comparison on
    every call, 2.5 us for 38 fields)."""
    dtype = _config_dtypes.get(type(config))
    if dtype is None:
        dtype = np.dtype([(f.name, np.float64) for f in dataclasses.fields(config)])
        _config_dtypes[type(config)] = dtype
    rec = np.zeros(1, dtype)
    for n in dtype.names or ():
        rec[0][n] = float(getattr(config, n))
    rec.setflags(write=False)
    return rec


def state_record(dtype: np.dtype) -> np.ndarray:
    """A zeroed one-element state record of ``dtype`` (the estimator's ``reset`` fills it)."""
    return np.zeros(1, dtype)


_view_types: dict[np.dtype, type[ctypes.Structure]] = {}


def _ctype(field: np.dtype) -> Any:
    """The ctypes type of a record field (float64, int64, bool, or a fixed-size sub-array of them)."""
    base = {np.dtype(np.float64): ctypes.c_double, np.dtype(np.int64): ctypes.c_int64,
            np.dtype(np.bool_): ctypes.c_bool}[field.base]
    return base * field.shape[0] if field.shape else base


def state_view(state: np.ndarray) -> Any:
    """The one-element record ``state`` seen as a ctypes structure over the same memory, for the estimators'
    properties: its attributes are Python floats and bools, read in some 60 ns (a numpy record's field item takes
    400 ns, which would eat much of what compiling a step saves). The record's dtype must be built with
    ``align=True`` (C layout); the layout is checked once per dtype."""
    dtype = state.dtype
    view_type = _view_types.get(dtype)
    if view_type is None:
        assert dtype.names is not None and dtype.fields is not None
        fields = [(name, _ctype(dtype.fields[name][0])) for name in dtype.names]
        view_type = type("StateView", (ctypes.Structure,), {"_fields_": fields})
        if ctypes.sizeof(view_type) != dtype.itemsize or any(
                getattr(view_type, name).offset != dtype.fields[name][1] for name in dtype.names):
            raise TypeError(f"state dtype {dtype} has no C layout (build it with align=True)")
        _view_types[dtype] = view_type
    return view_type.from_buffer(state.data)
