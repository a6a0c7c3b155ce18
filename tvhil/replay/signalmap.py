"""Signal maps: which signals of another car's DBC are the controller's inputs (`tvhil replay`, `tvhil run --map`).
Design notes: docs/design/replay.md (the map format)."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any, Final, Mapping

from tvhil.can.codec import ForeignDecoder
from tvhil.errors import ConfigError, UsageError
from tvhil.config.vehicle import BOUNDS as VEHICLE_BOUNDS, VehicleParams
from tvhil.tomlconf import Section, load_toml

#: unit text -> (quantity, SI value of one unit)
MAP_UNITS: Final[dict[str, tuple[str, float]]] = {
    "deg": ("angle", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "deg/s": ("angular rate", math.pi / 180.0),
    "rad/s": ("angular rate", 1.0),
    "rpm": ("angular rate", 2.0 * math.pi / 60.0),
    "km/h": ("speed", 1.0 / 3.6),
    "kph": ("speed", 1.0 / 3.6),
    "m/s": ("speed", 1.0),
    "mph": ("speed", 0.44704),
    "m/s^2": ("acceleration", 1.0),
    "m/s2": ("acceleration", 1.0),
    "g": ("acceleration", 9.80665),
    "N m": ("torque", 1.0),
    "Nm": ("torque", 1.0),
    "N.m": ("torque", 1.0),
    "": ("dimensionless", 1.0),
    "-": ("dimensionless", 1.0),
}

#: other spellings DBCs use, after :func:`_norm` (lower case, no spaces) -> the MAP_UNITS key
UNIT_ALIASES: Final[dict[str, str]] = {
    "degree": "deg", "degrees": "deg", "°": "deg", "grad": "deg",
    "radian": "rad", "radians": "rad",
    "°/s": "deg/s", "deg/sec": "deg/s", "degree/s": "deg/s", "degrees/s": "deg/s", "dps": "deg/s",
    "rad/sec": "rad/s", "1/min": "rpm", "u/min": "rpm", "rev/min": "rpm",
    "kmh": "km/h", "km/hr": "km/h", "kmph": "km/h", "kph": "km/h",
    "m/sec": "m/s", "m/s²": "m/s^2", "m/s/s": "m/s^2", "m/sec^2": "m/s^2", "m/s**2": "m/s^2",
    "nm": "N m", "n.m": "N m", "n*m": "N m",
}


def _norm(unit: str) -> str:
    return unit.strip().lower().replace(" ", "")


def lookup_unit(text: str) -> tuple[str, tuple[str, float]] | None:
    """The known unit a text (a map's or a DBC's) means: (its MAP_UNITS key, (quantity, SI per unit)), or None."""
    if text in MAP_UNITS:
        return text, MAP_UNITS[text]
    key = _norm(text)
    for k, v in MAP_UNITS.items():
        if _norm(k) == key:
            return k, v
    alias = UNIT_ALIASES.get(key)
    return (alias, MAP_UNITS[alias]) if alias is not None else None


#: SI unit of each quantity (for messages)
SI_UNIT: Final[dict[str, str]] = {
    "angle": "rad", "angular rate": "rad/s", "speed": "m/s", "acceleration": "m/s^2", "torque": "N m",
    "dimensionless": "",
}


@dataclass(frozen=True)
class InputDef:
    """One controller input a map can provide.

    Attributes:
        quantity: physical quantity (a key of :data:`SI_UNIT`).
        required: the map must give it (a signal or a constant).
        default: what it is when the map does not give it (documentation).
        meaning: sign convention and meaning (documentation).
    """

    quantity: str
    required: bool
    default: str
    meaning: str


#: the inputs a map may give, in the order of the CSV and the docs
INPUTS: Final[dict[str, InputDef]] = {
    "steer_wheel_angle": InputDef("angle", True, "-", "steering-WHEEL angle, positive left (counter-clockwise)"),
    "steer_wheel_rate": InputDef("angular rate", False, "0 rad/s", "steering-wheel rate, positive left"),
    "vehicle_speed": InputDef("speed", True, "-", "vehicle speed over ground, >= 0"),
    "wheel_speed_fl": InputDef("speed", False, "the vehicle speed", "front-left wheel speed"),
    "wheel_speed_fr": InputDef("speed", False, "the vehicle speed", "front-right wheel speed"),
    "wheel_speed_rl": InputDef("speed", False, "the vehicle speed", "rear-left wheel speed"),
    "wheel_speed_rr": InputDef("speed", False, "the vehicle speed", "rear-right wheel speed"),
    "yaw_rate": InputDef("angular rate", True, "-", "yaw rate, positive left (counter-clockwise seen from above)"),
    "ax": InputDef("acceleration", False, "0 m/s^2", "longitudinal acceleration, positive forward"),
    "ay": InputDef("acceleration", True, "-", "lateral acceleration, positive left"),
    "torque_sum": InputDef("torque", False, "0 N m", "driver's total rear torque request T_sum at the wheels"),
    "tv_enable": InputDef("dimensionless", False, "true", "torque-vectoring switch: true when the value is not 0"),
}

#: [vehicle] key (as in vehicle.toml) -> (VehicleParams field, lower bound, upper bound)
VEHICLE_KEYS: Final[dict[str, tuple[str, float, float]]] = {
    "steering_ratio": ("steering_ratio", 1.0, 50.0),
    "wheelbase_m": ("wheelbase_m", 0.5, 10.0),
    "cg_to_front_axle_m": ("lf_m", 0.0, 10.0),
    "track_front_m": ("track_front_m", 0.3, 5.0),
    "track_rear_m": ("track_rear_m", 0.3, 5.0),
    "mass_kg": ("mass_kg", *VEHICLE_BOUNDS["mass_kg"]),
    "yaw_inertia_kgm2": ("yaw_inertia_kgm2", *VEHICLE_BOUNDS["yaw_inertia_kgm2"]),
    "cornering_stiffness_front_npr": ("c_alpha_front_npr", *VEHICLE_BOUNDS["cornering_stiffness_front_npr"]),
    "cornering_stiffness_rear_npr": ("c_alpha_rear_npr", *VEHICLE_BOUNDS["cornering_stiffness_rear_npr"]),
    "rolling_radius_m": ("rolling_radius_m", 0.05, 2.0),
    "max_steer_wheel_deg": ("max_steer_wheel_deg", 0.0, 1440.0),
}


@dataclass(frozen=True)
class InputSpec:
    """How one controller input is obtained (SI out).

    ``value_SI = sign * (scale * sum(signals) + offset) * si_per_unit`` where the signals are the DBC's physical
    values (its own scale and offset applied), in ``unit``; or ``constant`` (SI) when the car does not send it.

    Attributes:
        name: the input (a key of :data:`INPUTS`).
        message: DBC message name, None for a constant.
        signals: DBC signals summed.
        unit: the unit the DBC values are in.
        si_per_unit: SI value of one ``unit``.
        scale, offset, sign: the map's correction (offset in ``unit``).
        channel: only frames seen on this channel count (None: any).
        constant: the SI value of a constant input, else None.
        stale_after_s: this input's staleness limit, s (None: the map's ``[control] stale_after_s``).
        calibrate_offset: (steering-wheel angle only) replay first finds the angle the log reads while the car
            drives straight and takes it off (:func:`tvhil.replay.log_replay.calibrate_steer_offset`).
    """

    name: str
    message: str | None
    signals: tuple[str, ...]
    unit: str
    si_per_unit: float
    scale: float = 1.0
    offset: float = 0.0
    sign: float = 1.0
    channel: str | None = None
    constant: float | None = None
    stale_after_s: float | None = None
    calibrate_offset: bool = False

    @property
    def factor(self) -> float:
        """SI value per unit of the summed DBC values."""
        return self.sign * self.scale * self.si_per_unit

    @property
    def bias(self) -> float:
        """SI value added after scaling."""
        return self.sign * self.offset * self.si_per_unit


@dataclass(frozen=True)
class SignalMap:
    """A loaded, validated signal map (see the design notes).

    Attributes:
        path: the map file.
        name: its ``name``.
        decoder: the car's DBC.
        inputs: the inputs given by the map (absent ones take the defaults of :data:`INPUTS`).
        trigger: the message whose frames trigger a cycle, or None for a fixed period of log time.
        trigger_channel: the trigger's channel filter.
        period_s: the control period, s (the controller's dt; the trigger's nominal period).
        trigger_timeout_s: a cycle runs anyway when no trigger came for this long, s.
        stale_after_s: an input message older than this is missing, s (counted in cycles:
            ``max(1, round(stale_after_s / period_s))``).
        max_gap_s: offline, no cycles are run inside a silence of the log longer than this, s.
        vehicle: VehicleParams field -> value, the recorded car's overrides.
    """

    path: Path
    name: str
    decoder: ForeignDecoder
    inputs: Mapping[str, InputSpec]
    trigger: str | None
    trigger_channel: str | None
    period_s: float
    trigger_timeout_s: float
    stale_after_s: float
    max_gap_s: float
    vehicle: Mapping[str, float] = field(default_factory=dict)

    def messages(self) -> list[str]:
        """The DBC messages the map needs (inputs and trigger), sorted."""
        names = {s.message for s in self.inputs.values() if s.message is not None}
        if self.trigger is not None:
            names.add(self.trigger)
        return sorted(names)

    def with_channel(self, channel: str | None) -> "SignalMap":
        """A copy whose every input and trigger is filtered to ``channel`` (None or "any": no filter): the CLI's
        ``--channel`` over the map's."""
        ch = None if channel in (None, "", "any") else channel
        from dataclasses import replace

        return replace(self, trigger_channel=ch,
                       inputs={k: replace(v, channel=ch) for k, v in self.inputs.items()})

    def stale_cycles(self, input_name: str | None = None) -> int:
        """How many control cycles an input (default: any without its own limit) may go without a new frame before
        it counts as missing."""
        spec = self.inputs.get(input_name) if input_name is not None else None
        limit = spec.stale_after_s if spec is not None and spec.stale_after_s is not None else self.stale_after_s
        return max(1, int(round(limit / self.period_s)))

    def vehicle_params(self, base: VehicleParams) -> VehicleParams:
        """``base`` with this map's [vehicle] overrides. A new wheelbase without ``cg_to_front_axle_m`` keeps the
        base car's weight split (l_f scales with the wheelbase)."""
        if not self.vehicle:
            return base
        changes: dict[str, Any] = dict(self.vehicle)
        if "wheelbase_m" in changes and "lf_m" not in changes:
            changes["lf_m"] = base.lf_m * changes["wheelbase_m"] / base.wheelbase_m
        wheelbase = float(changes.get("wheelbase_m", base.wheelbase_m))
        lf = float(changes.get("lf_m", base.lf_m))
        if not 0.0 < lf < wheelbase:
            raise ConfigError(f"{self.path} [vehicle]: cg_to_front_axle_m = {lf:g} must lie between 0 and the "
                              f"wheelbase {wheelbase:g} m")
        changes["name"] = f"{self.name} (map {self.path.name} over {base.name})"
        try:
            return base.with_overrides(**changes)
        except ConfigError as exc:
            raise ConfigError(f"{self.path} [vehicle]: {exc}") from None


# ------------------------------------------------------------------------------------------------------ finding maps


def maps_dir() -> Path:
    """The folder of the shipped maps (package data ``tvhil/replay/maps``)."""
    return Path(str(files("tvhil.replay") / "maps"))


def shipped_maps() -> list[str]:
    """Names of the shipped maps (``--map NAME`` finds ``tvhil/replay/maps/NAME.toml``)."""
    d = maps_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def resolve_map_path(ref: str | Path) -> Path:
    """The map file named by ``--map``: a path, or the name of a shipped map.

    Raises:
        ConfigError: neither a file nor a shipped map (the message lists the shipped ones).
    """
    p = Path(ref)
    if p.is_file():
        return p
    text = str(ref)
    if "/" not in text and "\\" not in text:
        shipped = maps_dir() / (text if text.endswith(".toml") else f"{text}.toml")
        if shipped.is_file():
            return shipped
    known = ", ".join(shipped_maps()) or "none"
    raise ConfigError(f"{ref}: no such signal map file (shipped maps, usable by name: {known})")


# ------------------------------------------------------------------------------------------------------ loading


def _close(name: str, candidates: list[str]) -> str:
    close = difflib.get_close_matches(name, candidates, n=3, cutoff=0.5)
    if not close:
        close = difflib.get_close_matches(name.upper(), [c.upper() for c in candidates], n=3, cutoff=0.4)
        by_upper = {c.upper(): c for c in candidates}
        close = [by_upper[c] for c in close]
    return ", ".join(close) if close else "none"


def _message_ref(sec: Section, where: str, decoder: ForeignDecoder, key: str = "message") -> str:
    raw = sec.raw(key)
    extended = sec.boolean("extended", default=False) if key == "message" else False
    if isinstance(raw, bool) or not isinstance(raw, (str, int)):
        raise ConfigError(f"{where}: key '{key}' must be a message name or an integer CAN identifier, got {raw!r}")
    if isinstance(raw, str) and raw.lower().startswith("0x"):
        try:  # "0x0AA": a hexadecimal identifier written as a string (TOML also takes 0x0AA unquoted)
            raw = int(raw, 16)
        except ValueError:
            raise ConfigError(f"{where}: key '{key}' = {raw!r} is not a hexadecimal identifier") from None
    if isinstance(raw, int) and not 0 <= raw <= (0x1FFFFFFF if extended else 0x7FF):
        top = "0x1FFFFFFF, extended" if extended else "0x7FF" + ("; extended = true for 29-bit ones" if key == "message"
                                                                else "; a 29-bit trigger by the message's name")
        raise ConfigError(f"{where}: key '{key}' = {raw} is not a CAN identifier (0 .. {top})")
    name = decoder.find_message(raw, extended)
    if name is not None:
        return name
    dbc = decoder.path.name
    if isinstance(raw, int):
        raise ConfigError(f"{where}: no message with identifier 0x{raw:X}{' (extended)' if extended else ''} in "
                          f"{dbc}")
    raise ConfigError(f"{where}: message '{raw}' is not in {dbc} (closest: {_close(raw, decoder.message_names())})")


def _signal_list(sec: Section, where: str) -> list[str] | None:
    one = sec.raw("signal")
    many = sec.raw("signals")
    if one is not None and many is not None:
        raise ConfigError(f"{where}: give 'signal' or 'signals', not both")
    if one is not None:
        if not isinstance(one, str) or not one:
            raise ConfigError(f"{where}: key 'signal' must be a signal name, got {one!r}")
        return [one]
    if many is not None:
        if not isinstance(many, list) or not many or not all(isinstance(s, str) and s for s in many):
            raise ConfigError(f"{where}: key 'signals' must be a non-empty list of signal names, got {many!r}")
        return list(many)
    return None


def _angular_ok(name: str) -> bool:
    """Inputs that may come as an angular rate: wheel speeds (times the rolling radius)."""
    return name.startswith("wheel_speed_")


def _known_units(name: str, quantity: str) -> str:
    units = [u for u, (q, _) in MAP_UNITS.items() if q == quantity]
    if _angular_ok(name):
        units += [u for u, (q, _) in MAP_UNITS.items() if q == "angular rate"]
    return ", ".join(repr(u) for u in units)


def _unit(name: str, text: str, quantity: str, where: str, what: str, radius_m: float | None = None) -> float:
    """SI value of one ``text`` for input ``name``; an angular rate for a wheel speed times ``radius_m``."""
    found = lookup_unit(text)
    if found is None:
        raise ConfigError(f"{where}: {what} {text!r} is not a unit tvhil knows for {name} (a {quantity}: "
                          f"{_known_units(name, quantity)})")
    q, si = found[1]
    if q == quantity:
        return si
    if quantity == "speed" and q == "angular rate" and _angular_ok(name):
        if radius_m is None:
            raise ConfigError(f"{where}: {what} {text!r} is an angular rate: a wheel speed in it needs the rolling "
                              "radius; set [vehicle] rolling_radius_m or this input's radius_m")
        return si * radius_m
    hint = (" (a wheel speed may be angular: rad/s, rpm, converted with the rolling radius)"
            if _angular_ok(name) else "")
    raise ConfigError(f"{where}: {what} {text!r} is a {q}, but {name} is a {quantity} "
                      f"({_known_units(name, quantity)}){hint}")


def _input(name: str, sec: Section, where: str, decoder: ForeignDecoder, default_channel: str | None,
           vehicle_radius_m: float | None = None) -> InputSpec:
    d = INPUTS[name]
    constant_raw = sec.raw("constant")
    signals = _signal_list(sec, where)
    has_message = sec.raw("message") is not None
    unit_raw = sec.raw("unit")
    if unit_raw is not None and not isinstance(unit_raw, str):
        raise ConfigError(f"{where}: key 'unit' must be a string, got {unit_raw!r}")
    if constant_raw is not None:
        if signals is not None or has_message:
            raise ConfigError(f"{where}: a 'constant' input takes no 'message' or 'signal(s)'")
        unit = unit_raw if unit_raw is not None else SI_UNIT[d.quantity]
        si = _unit(name, unit, d.quantity, where, "unit")
        if d.quantity == "dimensionless":
            if not isinstance(constant_raw, bool):
                raise ConfigError(f"{where}: key 'constant' must be true or false, got {constant_raw!r}")
            value = 1.0 if constant_raw else 0.0
        else:
            if isinstance(constant_raw, bool) or not isinstance(constant_raw, (int, float)) \
                    or not math.isfinite(float(constant_raw)):
                raise ConfigError(f"{where}: key 'constant' must be a finite number, got {constant_raw!r}")
            value = float(constant_raw) * si
        sec.finish()
        return InputSpec(name, None, (), unit, si, constant=value)
    if not has_message or signals is None:
        raise ConfigError(f"{where}: give 'message' and 'signal' (or 'signals'), or a 'constant'")
    message = _message_ref(sec, where, decoder)
    infos = {s.name: s for s in decoder.signals(message)}
    for s in signals:
        if s not in infos:
            elsewhere = [m for m in decoder.message_names() if any(i.name == s for i in decoder.signals(m))]
            hint = f"; {s} is in {', '.join(elsewhere[:4])}" if elsewhere else ""
            raise ConfigError(f"{where}: signal '{s}' is not in message {message} of {decoder.path.name} "
                              f"(closest: {_close(s, list(infos))}{hint})")
    if len(set(signals)) != len(signals):
        raise ConfigError(f"{where}: a signal is listed twice in 'signals'")
    radius = vehicle_radius_m
    if sec.raw("radius_m") is not None:
        if not _angular_ok(name):
            raise ConfigError(f"{where}: key 'radius_m' is for wheel speeds sent as angular rates only")
        radius = sec.number("radius_m", gt=0.05, le=2.0)
    override = sec.boolean("override_dbc_unit", default=False)
    dbc_unit = infos[signals[0]].unit
    dbc_known = lookup_unit(dbc_unit) if dbc_unit else None
    dbc_fits = dbc_known is not None and (dbc_known[1][0] == d.quantity
                                          or (_angular_ok(name) and dbc_known[1][0] == "angular rate"))
    if unit_raw is None:
        if override:
            raise ConfigError(f"{where}: 'override_dbc_unit' needs the 'unit' the signal really has")
        if not dbc_fits:
            raise ConfigError(f"{where}: missing key 'unit': the DBC gives {message}.{signals[0]} the unit "
                              f"{dbc_unit!r}, not a {d.quantity} tvhil knows; say what the value is in "
                              f"(e.g. unit = \"{SI_UNIT[d.quantity] or '-'}\")")
        unit = dbc_unit
    else:
        unit = unit_raw
    si = _unit(name, unit, d.quantity, where, "unit", radius)
    if unit_raw is not None and dbc_known is not None and not override:
        # the map's unit is the signal's as the car sends it: it must agree with the DBC's where that is known
        try:
            si_dbc = _unit(name, dbc_unit, d.quantity, where, "the DBC's unit", radius)
        except ConfigError:
            si_dbc = math.nan
        if not (math.isfinite(si_dbc) and math.isclose(si_dbc, si, rel_tol=1e-9)):
            ratio = f": {si / si_dbc:.4g} x the DBC's" if math.isfinite(si_dbc) and si_dbc else ""
            raise ConfigError(f"{where}: key 'unit' = {unit_raw!r} disagrees with the DBC, which gives "
                              f"{message}.{signals[0]} the unit {dbc_unit!r}{ratio}; 'unit' is the unit of the "
                              "signal as the car sends it: leave it out to use the DBC's, or set "
                              "override_dbc_unit = true if the DBC is wrong")
    scale = sec.number("scale", default=1.0)
    if scale == 0.0:
        raise ConfigError(f"{where}: key 'scale' must not be 0")
    offset = sec.number("offset", default=0.0)
    sign = sec.number("sign", default=1.0)
    if sign not in (1.0, -1.0):
        raise ConfigError(f"{where}: key 'sign' = {sign:g} must be 1 or -1")
    channel = sec.raw("channel")
    if channel is not None and not isinstance(channel, str):
        raise ConfigError(f"{where}: key 'channel' must be a string, got {channel!r}")
    stale = sec.number("stale_after_s", gt=0.0, le=60.0) if sec.raw("stale_after_s") is not None else None
    calibrate = sec.boolean("calibrate_offset", default=False)
    if calibrate and name != "steer_wheel_angle":
        raise ConfigError(f"{where}: key 'calibrate_offset' is for steer_wheel_angle only")
    sec.finish()
    return InputSpec(name, message, tuple(signals), unit, si, scale, offset, sign,
                     channel if channel is not None else default_channel, stale_after_s=stale,
                     calibrate_offset=calibrate)


def load_signal_map(map_ref: str | Path, dbc: Path | None = None) -> SignalMap:
    """Load and validate the map ``map_ref`` (a path or a shipped map's name) against the DBC ``dbc`` (default: the
    map's own ``dbc`` key, relative to the map file).

    Raises:
        ConfigError: a bad map (naming the file, the key, and for DBC names the closest ones).
        UsageError: no DBC given anywhere.
        DbcError: the DBC is missing or does not parse.
    """
    path = resolve_map_path(map_ref)
    root = Section(load_toml(path), str(path))
    name = root.string("name", default=path.stem)
    dbc_key = root.raw("dbc")
    if dbc is None:
        if dbc_key is None:
            raise UsageError(f"{path}: which DBC? give --dbc FILE (the map names none in its 'dbc' key)")
        if not isinstance(dbc_key, str):
            raise ConfigError(f"{path}: key 'dbc' must be a path, got {dbc_key!r}")
        dbc = (path.parent / dbc_key) if not Path(dbc_key).is_absolute() else Path(dbc_key)
    elif dbc_key is not None and not isinstance(dbc_key, str):
        raise ConfigError(f"{path}: key 'dbc' must be a path, got {dbc_key!r}")
    decoder = ForeignDecoder(dbc)
    default_channel = root.raw("channel")
    if default_channel is not None and not isinstance(default_channel, str):
        raise ConfigError(f"{path}: key 'channel' must be a string, got {default_channel!r}")

    ctl = root.table("control", required=False)
    where_ctl = f"{path} [control]"
    trigger: str | None = None
    if ctl.raw("trigger") is not None:
        trigger = _message_ref(ctl, where_ctl, decoder, key="trigger")
    period = ctl.number("period_s", default=0.01, gt=0.0, le=1.0)
    timeout = ctl.number("trigger_timeout_s", default=3.0 * period, gt=0.0, le=10.0)
    if timeout < period:
        raise ConfigError(f"{where_ctl}: key 'trigger_timeout_s' = {timeout:g} is shorter than period_s = {period:g}")
    stale = ctl.number("stale_after_s", default=0.1, gt=0.0, le=60.0)
    max_gap = ctl.number("max_gap_s", default=1.0, gt=0.0, le=3600.0)
    ctl.finish()

    veh = root.table("vehicle", required=False)
    vehicle: dict[str, float] = {}
    for key, (fld, lo, hi) in VEHICLE_KEYS.items():
        if veh.raw(key) is not None:
            vehicle[fld] = veh.number(key, gt=lo, le=hi)
    veh.finish()

    ins = root.table("inputs")
    inputs: dict[str, InputSpec] = {}
    for key in INPUTS:
        if ins.raw(key) is None:
            continue
        sub = ins.table(key)
        inputs[key] = _input(key, sub, f"{path} [inputs.{key}]", decoder, default_channel,
                             vehicle.get("rolling_radius_m"))
    ins.finish()
    root.finish()
    missing = [k for k, d in INPUTS.items() if d.required and k not in inputs]
    if missing:
        raise ConfigError(f"{path}: [inputs] lacks {', '.join(missing)} (required; give a message and signal, or a "
                          "constant)")
    return SignalMap(
        path=path, name=name, decoder=decoder, inputs=inputs, trigger=trigger,
        trigger_channel=default_channel if isinstance(default_channel, str) else None, period_s=period,
        trigger_timeout_s=timeout, stale_after_s=stale, max_gap_s=max_gap, vehicle=vehicle,
    )
