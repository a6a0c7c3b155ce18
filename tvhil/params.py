"""Vehicle parameters: a typed, frozen set loaded and validated from TOML (SI units).

The default file ships as package data (``tvhil/data/vehicle.toml``); a user passes their own with ``--vehicle FILE``.
Every bad key ends in one :class:`~tvhil.errors.ConfigError` line that names the key and the file.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from importlib.resources import files
from pathlib import Path
from typing import Any

from tvhil.errors import ConfigError
from tvhil.tomlconf import Section, load_toml


@dataclass(frozen=True)
class MotorLimits:
    """One rear motor and inverter, expressed at the wheel.

    Attributes:
        peak_traction_torque_nm: largest positive (driving) wheel torque, N m.
        peak_regen_torque_nm: largest braking wheel torque, as a positive number, N m.
        power_limit_w: mechanical power limit |T * omega|, W.
        torque_rate_limit_nmps: largest |dT/dt|, N m/s.
        response_time_constant_s: first-order lag from command to applied torque, s.
    """

    peak_traction_torque_nm: float
    peak_regen_torque_nm: float
    power_limit_w: float
    torque_rate_limit_nmps: float
    response_time_constant_s: float


@dataclass(frozen=True)
class VehicleParams:
    """The 3-DOF model's parameters (NOTES.md "Parameters"), SI units.

    Axle cornering stiffnesses are per axle (each wheel has half). ``mu`` is the nominal friction coefficient; a
    simulation may override it along time.
    """

    name: str
    mass_kg: float
    yaw_inertia_kgm2: float
    wheelbase_m: float
    lf_m: float
    track_front_m: float
    track_rear_m: float
    cg_height_m: float
    width_m: float
    c_alpha_front_npr: float
    c_alpha_rear_npr: float
    rolling_radius_m: float
    mu: float
    air_density_kgpm3: float
    drag_coefficient: float
    frontal_area_m2: float
    aero_height_m: float
    rolling_resistance_coeff: float
    gravity_mps2: float
    steering_ratio: float
    max_steer_wheel_deg: float
    motor: MotorLimits

    @property
    def lr_m(self) -> float:
        """Distance from the centre of gravity to the rear axle, m."""
        return self.wheelbase_m - self.lf_m

    @property
    def understeer_gradient(self) -> float:
        """K = m (l_r C_ar - l_f C_af) / (L C_af C_ar), rad per m/s^2 (NOTES.md erratum 4: K > 0 is understeer)."""
        num = self.mass_kg * (self.lr_m * self.c_alpha_rear_npr - self.lf_m * self.c_alpha_front_npr)
        return num / (self.wheelbase_m * self.c_alpha_front_npr * self.c_alpha_rear_npr)

    @property
    def static_axle_loads_n(self) -> tuple[float, float]:
        """Static (flat road, at rest) front and rear axle loads, N."""
        w = self.mass_kg * self.gravity_mps2
        return w * self.lr_m / self.wheelbase_m, w * self.lf_m / self.wheelbase_m

    def with_overrides(self, **changes: Any) -> "VehicleParams":
        """A copy with some fields replaced (validated again)."""
        new = replace(self, **changes)
        _check_geometry(new, "overrides")
        return new

    def as_table(self) -> list[tuple[str, float | str, str]]:
        """(name, value, unit) rows for display."""
        units = _UNITS
        rows: list[tuple[str, float | str, str]] = []
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, MotorLimits):
                for mf in fields(value):
                    rows.append((f"motor.{mf.name}", getattr(value, mf.name), units.get(mf.name, "")))
            else:
                rows.append((f.name, value, units.get(f.name, "")))
        rows.append(("lr_m (derived)", self.lr_m, "m"))
        rows.append(("understeer_gradient (derived)", self.understeer_gradient, "rad/(m/s^2)"))
        return rows

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary (JSON-serialisable)."""
        d = asdict(self)
        d["lr_m"] = self.lr_m
        d["understeer_gradient_rad_per_mps2"] = self.understeer_gradient
        return d


_UNITS = {
    "mass_kg": "kg", "yaw_inertia_kgm2": "kg m^2", "wheelbase_m": "m", "lf_m": "m", "track_front_m": "m",
    "track_rear_m": "m", "cg_height_m": "m", "width_m": "m", "c_alpha_front_npr": "N/rad",
    "c_alpha_rear_npr": "N/rad", "rolling_radius_m": "m", "mu": "-", "air_density_kgpm3": "kg/m^3",
    "drag_coefficient": "-", "frontal_area_m2": "m^2", "aero_height_m": "m", "rolling_resistance_coeff": "-",
    "gravity_mps2": "m/s^2", "steering_ratio": "-", "max_steer_wheel_deg": "deg",
    "peak_traction_torque_nm": "N m", "peak_regen_torque_nm": "N m", "power_limit_w": "W",
    "torque_rate_limit_nmps": "N m/s", "response_time_constant_s": "s",
}


def default_vehicle_path() -> Path:
    """The shipped parameter file."""
    return Path(str(files("tvhil") / "data" / "vehicle.toml"))


def _check_geometry(p: VehicleParams, where: str) -> None:
    if not 0.0 < p.lf_m < p.wheelbase_m:
        raise ConfigError(f"{where}: key 'body.cg_to_front_axle_m' = {p.lf_m} must lie between 0 and the wheelbase {p.wheelbase_m}")


def load_vehicle(path: Path | str | None = None) -> VehicleParams:
    """Load and validate vehicle parameters from ``path`` (default: the shipped file)."""
    p = Path(path) if path is not None else default_vehicle_path()
    data = load_toml(p)
    root = Section(data, str(p))
    name = root.string("name", default=p.stem)
    body = root.table("body")
    tyre = root.table("tyre")
    res = root.table("resistance")
    steer = root.table("steering")
    mot = root.table("motor")
    params = VehicleParams(
        name=name,
        mass_kg=body.number("mass_kg", gt=0),
        yaw_inertia_kgm2=body.number("yaw_inertia_kgm2", gt=0),
        wheelbase_m=body.number("wheelbase_m", gt=0.5, lt=10),
        lf_m=body.number("cg_to_front_axle_m", gt=0),
        track_front_m=body.number("track_front_m", gt=0.3, lt=5),
        track_rear_m=body.number("track_rear_m", gt=0.3, lt=5),
        cg_height_m=body.number("cg_height_m", gt=0, lt=5),
        width_m=body.number("width_m", gt=0.3, lt=5),
        c_alpha_front_npr=tyre.number("cornering_stiffness_front_npr", gt=0),
        c_alpha_rear_npr=tyre.number("cornering_stiffness_rear_npr", gt=0),
        rolling_radius_m=tyre.number("rolling_radius_m", gt=0.05, lt=2),
        mu=tyre.number("mu", gt=0, le=2),
        air_density_kgpm3=res.number("air_density_kgpm3", gt=0, lt=5),
        drag_coefficient=res.number("drag_coefficient", ge=0, lt=3),
        frontal_area_m2=res.number("frontal_area_m2", ge=0, lt=20),
        aero_height_m=res.number("aero_height_m", ge=0, lt=5),
        rolling_resistance_coeff=res.number("rolling_resistance_coeff", ge=0, lt=0.5),
        gravity_mps2=res.number("gravity_mps2", gt=9.7, lt=9.9),
        steering_ratio=steer.number("steering_ratio", gt=1, lt=50),
        max_steer_wheel_deg=steer.number("max_steer_wheel_deg", gt=0, le=1440),
        motor=MotorLimits(
            peak_traction_torque_nm=mot.number("peak_traction_torque_nm", gt=0),
            peak_regen_torque_nm=mot.number("peak_regen_torque_nm", ge=0),
            power_limit_w=mot.number("power_limit_w", gt=0),
            torque_rate_limit_nmps=mot.number("torque_rate_limit_nmps", gt=0),
            response_time_constant_s=mot.number("response_time_constant_s", ge=0, lt=1),
        ),
    )
    for sec in (body, tyre, res, steer, mot, root):
        sec.finish()
    _check_geometry(params, str(p))
    if not math.isfinite(params.understeer_gradient):
        raise ConfigError(f"{p}: cornering stiffnesses give a non-finite understeer gradient")
    return params
