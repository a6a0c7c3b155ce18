"""Vehicle parameters: a typed, frozen set loaded and validated from TOML (SI units).
Design notes: docs/design/config.md."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from importlib.resources import files
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from tvhil.errors import ConfigError
from tvhil.tomlconf import Section, load_toml

if TYPE_CHECKING:
    from tvhil.config.sensors import SensorParams

#: tyre models of ``[tyre] model``: the Magic Formula 5.2 (default) and the design document's linear tyre
TYRE_MODELS = ("magic_formula", "linear")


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
class TyreParams:
    """The tyre model of the plant.

    Attributes:
        model: ``"magic_formula"`` (MF 5.2 steady state with first-order slip relaxation, wheel spin) or
            ``"linear"`` (the design document's linear tyre with a friction ellipse and no wheel-spin freedom).
        front / rear: MF 5.2 coefficients by their TNO ``.tir`` names for the front and rear tyres (a missing
            coefficient is 0); empty for the linear model.
        source: where the coefficients come from (the ``.tir`` file and the per-axle overrides).
        relaxation_length_long_m / relaxation_length_lat_m: first-order relaxation lengths of the slip ratio and
            the slip angle, m.
        ignored: sections and coefficients of the ``.tir`` file that tvhil does not use (listed once).
    """

    model: str
    front: Mapping[str, float] = field(default_factory=dict)
    rear: Mapping[str, float] = field(default_factory=dict)
    source: str = ""
    relaxation_length_long_m: float = 0.25
    relaxation_length_lat_m: float = 0.6
    ignored: tuple[str, ...] = ()


@dataclass(frozen=True)
class WheelParams:
    """Rotating parts, per wheel.

    Attributes:
        inertia_front_kgm2: front wheel, tyre, hub and brake disc about the axle, kg m^2.
        inertia_rear_kgm2: rear wheel, tyre, hub and brake disc (without the motor), kg m^2.
        gear_ratio: rear motor reduction (motor speed / wheel speed), -.
        rotor_inertia_kgm2: one rear motor's rotor, at the motor shaft, kg m^2 (seen at the wheel times the
            gear ratio squared).
    """

    inertia_front_kgm2: float
    inertia_rear_kgm2: float
    gear_ratio: float
    rotor_inertia_kgm2: float

    @property
    def driven_inertia_kgm2(self) -> float:
        """A rear wheel with its motor and reduction, at the wheel, kg m^2."""
        return self.inertia_rear_kgm2 + self.rotor_inertia_kgm2 * self.gear_ratio * self.gear_ratio


@dataclass(frozen=True)
class BrakeParams:
    """Friction brakes, per wheel.

    Attributes:
        max_torque_front_nm / max_torque_rear_nm: largest brake torque of one front / rear wheel, N m.
        front_share: share of the friction brake torque on the front axle (brake balance), -.
        anti_lock: the car's anti-lock brakes (:mod:`sim.antilock`) release a wheel's braking torque once its slip
            passes the tyre's peak and build it up again; False: a wheel locks once its brake torque exceeds what
            the road takes.
    """

    max_torque_front_nm: float
    max_torque_rear_nm: float
    front_share: float
    anti_lock: bool = True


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
    tyre: TyreParams = field(default_factory=lambda: TyreParams("linear"))
    wheels: WheelParams = field(default_factory=lambda: WheelParams(1.0, 1.1, 9.0, 0.03))
    brakes: BrakeParams = field(default_factory=lambda: BrakeParams(2500.0, 1200.0, 0.7))
    sensors: "SensorParams | None" = None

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
            if f.name in ("tyre", "sensors"):
                continue
            if is_dataclass(value):
                for mf in fields(value):
                    rows.append((f"{f.name}.{mf.name}", getattr(value, mf.name), units.get(mf.name, "")))
            else:
                rows.append((f.name, value, units.get(f.name, "")))
        t = self.tyre
        rows.append(("tyre.model", t.model, ""))
        if t.model == "magic_formula":
            rows.append(("tyre.source", t.source, ""))
            rows.append(("tyre.relaxation_length_long_m", t.relaxation_length_long_m, "m"))
            rows.append(("tyre.relaxation_length_lat_m", t.relaxation_length_lat_m, "m"))
        rows.append(("sensors", "ideal" if self.sensors is None or self.sensors.is_ideal else "production ESC set", ""))
        rows.append(("lr_m (derived)", self.lr_m, "m"))
        rows.append(("understeer_gradient (derived)", self.understeer_gradient, "rad/(m/s^2)"))
        return rows

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary (JSON-serialisable)."""
        d = asdict(self)
        d["tyre"]["front"] = dict(self.tyre.front)
        d["tyre"]["rear"] = dict(self.tyre.rear)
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
    "torque_rate_limit_nmps": "N m/s", "response_time_constant_s": "s", "inertia_front_kgm2": "kg m^2",
    "inertia_rear_kgm2": "kg m^2", "gear_ratio": "-", "rotor_inertia_kgm2": "kg m^2", "max_torque_front_nm": "N m",
    "max_torque_rear_nm": "N m", "front_share": "-",
}


def default_vehicle_path() -> Path:
    """The shipped parameter file."""
    return Path(str(files("tvhil") / "data" / "vehicle.toml"))


def _check_geometry(p: VehicleParams, where: str) -> None:
    if not 0.0 < p.lf_m < p.wheelbase_m:
        raise ConfigError(f"{where}: key 'body.cg_to_front_axle_m' = {p.lf_m} must lie between 0 and the wheelbase {p.wheelbase_m}")


def _load_tyre(tyre: Section, base: Path, where: str) -> TyreParams:
    """The ``[tyre]`` table's model: ``model``, ``tir`` (relative to the vehicle file), ``[tyre.coefficients]``
    over the ``.tir`` set, then ``[tyre.front]`` / ``[tyre.rear]`` per axle, and the relaxation lengths."""
    model = tyre.string("model", default="magic_formula", choices=TYRE_MODELS)
    tir_name = tyre.raw("tir")
    inline = tyre.table("coefficients", required=False)
    front_t = tyre.table("front", required=False)
    rear_t = tyre.table("rear", required=False)
    sigma_x = tyre.number("relaxation_length_long_m", default=0.25, gt=0.005, lt=2.0)
    sigma_y = tyre.number("relaxation_length_lat_m", default=0.6, gt=0.005, lt=3.0)
    if model == "linear":
        for sec in (inline, front_t, rear_t):
            sec.raw_all()
        return TyreParams("linear", relaxation_length_long_m=sigma_x, relaxation_length_lat_m=sigma_y)
    from tvhil.config.tir import check_drivable, coefficients_from_table, read_tir

    coeffs: dict[str, float] = {}
    ignored: tuple[str, ...] = ()
    sources = []
    if tir_name is not None:
        if not isinstance(tir_name, str):
            raise ConfigError(f"{where}: key 'tyre.tir' must be a file name string")
        tir_path = Path(tir_name) if Path(tir_name).is_absolute() else base / tir_name
        if not Path(tir_name).is_absolute() and not tir_path.exists() and (default_vehicle_path().parent / tir_name).exists():
            tir_path = default_vehicle_path().parent / tir_name  # a shipped set, named by a copied vehicle file
        if not tir_path.exists():
            raise ConfigError(f"{where}: key 'tyre.tir' = {tir_name!r}: file not found ({tir_path})")
        tir = read_tir(tir_path)
        coeffs.update(tir.coefficients)
        ignored = tir.ignored
        sources.append(tir_name)
    coeffs.update(coefficients_from_table(inline.raw_all(), f"{where} [tyre.coefficients]"))
    if not coeffs:
        raise ConfigError(f"{where}: [tyre] model 'magic_formula' needs 'tir' or a [tyre.coefficients] table")
    front = {**coeffs, **coefficients_from_table(front_t.raw_all(), f"{where} [tyre.front]")}
    rear = {**coeffs, **coefficients_from_table(rear_t.raw_all(), f"{where} [tyre.rear]")}
    for axle, c in (("front", front), ("rear", rear)):
        check_drivable(c, f"{where}: the {axle} tyre")
    over = [k for k, sec in (("front", front_t), ("rear", rear_t)) if sec.keys()]
    if over:
        sources.append("per-axle overrides: " + ", ".join(over))
    return TyreParams(model, front, rear, "; ".join(sources) or "inline", sigma_x, sigma_y, ignored)


#: (lower (excluded), upper) bound of a vehicle file's key that has no tighter one of its own (SI units: kg, kg m^2,
#: N/rad per axle, N m per motor, W, N m/s), shared with a replay map's [vehicle] section
BOUNDS: dict[str, tuple[float, float]] = {
    "mass_kg": (50.0, 1e5),                       # a motorcycle's mass .. 100 t
    "yaw_inertia_kgm2": (10.0, 1e6),
    "cornering_stiffness_front_npr": (1e3, 1e7),  # per axle: a car's is ~1e5 N/rad
    "cornering_stiffness_rear_npr": (1e3, 1e7),
    "peak_traction_torque_nm": (0.0, 2e4),        # per driven wheel, after the gear (as the brakes' bound)
    "power_limit_w": (0.0, 5e6),
    "torque_rate_limit_nmps": (0.0, 1e7),
}


def _bounded(sec: Section, key: str) -> float:
    """``sec``'s number ``key`` within :data:`BOUNDS`."""
    lo, hi = BOUNDS[key]
    return sec.number(key, gt=lo, le=hi)


def with_tyre_file(params: VehicleParams, path: Path | str, *, drivable: bool = True) -> VehicleParams:
    """``params`` with the Magic Formula set of the ``.tir`` file ``path`` on all four wheels (``--tyre``).

    Raises:
        ConfigError: the file is unreadable or malformed, or (``drivable``) its set cannot carry a car
            (:func:`tvhil.config.tir.check_drivable`).
    """
    from tvhil.config.tir import check_drivable, read_tir

    tir = read_tir(Path(path))
    if drivable:
        check_drivable(tir.coefficients, str(path))
    t = params.tyre
    tyre = TyreParams("magic_formula", dict(tir.coefficients), dict(tir.coefficients), str(path),
                      t.relaxation_length_long_m, t.relaxation_length_lat_m, tir.ignored)
    return replace(params, tyre=tyre)


def load_vehicle(path: Path | str | None = None) -> VehicleParams:
    """Load and validate vehicle parameters from ``path`` (default: the shipped file)."""
    from tvhil.config.sensors import load_sensor_params

    p = Path(path) if path is not None else default_vehicle_path()
    data = load_toml(p)
    root = Section(data, str(p))
    name = root.string("name", default=p.stem)
    body = root.table("body")
    tyre = root.table("tyre")
    res = root.table("resistance")
    steer = root.table("steering")
    mot = root.table("motor")
    wh = root.table("wheels", required=False)
    br = root.table("brakes", required=False)
    tyre_model = _load_tyre(tyre, p.parent, str(p))
    sensors = load_sensor_params(root.table("sensors", required=False))
    params = VehicleParams(
        name=name,
        mass_kg=_bounded(body, "mass_kg"),
        yaw_inertia_kgm2=_bounded(body, "yaw_inertia_kgm2"),
        wheelbase_m=body.number("wheelbase_m", gt=0.5, lt=10),
        lf_m=body.number("cg_to_front_axle_m", gt=0),
        track_front_m=body.number("track_front_m", gt=0.3, lt=5),
        track_rear_m=body.number("track_rear_m", gt=0.3, lt=5),
        cg_height_m=body.number("cg_height_m", gt=0, lt=5),
        width_m=body.number("width_m", gt=0.3, lt=5),
        c_alpha_front_npr=_bounded(tyre, "cornering_stiffness_front_npr"),
        c_alpha_rear_npr=_bounded(tyre, "cornering_stiffness_rear_npr"),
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
            peak_traction_torque_nm=_bounded(mot, "peak_traction_torque_nm"),
            peak_regen_torque_nm=mot.number("peak_regen_torque_nm", ge=0, le=BOUNDS["peak_traction_torque_nm"][1]),
            power_limit_w=_bounded(mot, "power_limit_w"),
            torque_rate_limit_nmps=_bounded(mot, "torque_rate_limit_nmps"),
            response_time_constant_s=mot.number("response_time_constant_s", ge=0, lt=1),
        ),
        tyre=tyre_model,
        wheels=WheelParams(
            inertia_front_kgm2=wh.number("inertia_front_kgm2", default=1.0, gt=0.05, lt=50),
            inertia_rear_kgm2=wh.number("inertia_rear_kgm2", default=1.1, gt=0.05, lt=50),
            gear_ratio=mot.number("gear_ratio", default=9.0, gt=0, lt=50),
            rotor_inertia_kgm2=mot.number("rotor_inertia_kgm2", default=0.03, ge=0, lt=5),
        ),
        brakes=BrakeParams(
            max_torque_front_nm=br.number("max_torque_front_nm", default=2500.0, ge=0, lt=20000),
            max_torque_rear_nm=br.number("max_torque_rear_nm", default=1200.0, ge=0, lt=20000),
            front_share=br.number("front_share", default=0.7, ge=0, le=1),
            anti_lock=br.boolean("anti_lock", default=True),
        ),
        sensors=sensors,
    )
    for sec in (body, tyre, res, steer, mot, wh, br, root):
        sec.finish()
    _check_geometry(params, str(p))
    if not math.isfinite(params.understeer_gradient):
        raise ConfigError(f"{p}: cornering stiffnesses give a non-finite understeer gradient")
    return params
