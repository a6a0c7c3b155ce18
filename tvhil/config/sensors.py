"""Sensor error parameters of the simulated car (noise, bias, quantisation, delay per signal), read from the
vehicle TOML's [sensors] and converted to SI. Design notes: docs/design/config.md."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Mapping

from tvhil.tomlconf import Section

_KPH = 1.0 / 3.6
_DEG = math.pi / 180.0


@dataclass(frozen=True)
class SignalError:
    """The error model of one sensed signal, in the signal's SI unit.

    measured = quantise(true(t - delay_cycles * dt) + bias + N(0, noise_std^2)), quantise(x) = round(x / q) * q.

    Attributes:
        noise_std: standard deviation of the white Gaussian noise added every control cycle, signal unit
            (rad, rad/s, m/s or m/s^2).
        bias: constant offset, signal unit.
        quantum: resolution of the output (0 = none), signal unit.
        delay_cycles: transport delay, whole control cycles (>= 0).
    """

    noise_std: float = 0.0
    bias: float = 0.0
    quantum: float = 0.0
    delay_cycles: int = 0

    def __post_init__(self) -> None:
        for name in ("noise_std", "bias", "quantum"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"SignalError.{name} = {v!r} must be finite")
        if self.noise_std < 0 or self.quantum < 0:
            raise ValueError("SignalError.noise_std and .quantum must be >= 0")
        if isinstance(self.delay_cycles, bool) or not isinstance(self.delay_cycles, int) or self.delay_cycles < 0:
            raise ValueError(f"SignalError.delay_cycles = {self.delay_cycles!r} must be an integer >= 0")

    @property
    def is_ideal(self) -> bool:
        """No noise, no bias, no quantisation, no delay."""
        return self.noise_std == 0.0 and self.bias == 0.0 and self.quantum == 0.0 and self.delay_cycles == 0


@dataclass(frozen=True)
class SensorParams:
    """One :class:`SignalError` per sensed signal of :class:`~tvhil.signals.VehicleInputs`, SI units.

    Attributes:
        steer_wheel: steering-wheel angle, rad.
        steer_wheel_rate: steering-wheel rate, rad/s.
        vehicle_speed: vehicle (reference) speed, m/s.
        wheel_speed: each of the four wheel speeds, m/s (same model, independent noise per wheel).
        yaw_rate: yaw rate, rad/s.
        ax: longitudinal acceleration, m/s^2.
        ay: lateral acceleration, m/s^2.
        seed: default seed of the noise generator (a run may override it).
    """

    steer_wheel: SignalError = SignalError()
    steer_wheel_rate: SignalError = SignalError()
    vehicle_speed: SignalError = SignalError()
    wheel_speed: SignalError = SignalError()
    yaw_rate: SignalError = SignalError()
    ax: SignalError = SignalError()
    ay: SignalError = SignalError()
    seed: int = 1

    @classmethod
    def ideal(cls) -> "SensorParams":
        """Perfect sensors: every signal passes unchanged."""
        return cls()

    @property
    def is_ideal(self) -> bool:
        """Every signal is ideal (the seed does not matter then)."""
        return all(e.is_ideal for e in self.signals().values())

    def signals(self) -> dict[str, SignalError]:
        """The signal errors by name, in declaration order."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "seed"}

    def with_noise_scale(self, factor: float) -> "SensorParams":
        """A copy with every ``noise_std`` multiplied by ``factor`` (>= 0); bias, quantum and delay kept."""
        if not (math.isfinite(factor) and factor >= 0):
            raise ValueError(f"noise scale {factor!r} must be finite and >= 0")
        scaled = {k: replace(e, noise_std=e.noise_std * factor) for k, e in self.signals().items()}
        return _build(self.seed, scaled)


@dataclass(frozen=True)
class _Spec:
    """TOML form of one signal: key unit suffix, factor to SI, validation bounds in the TOML unit."""

    unit: str
    to_si: float
    noise_max: float
    bias_max: float
    quantum_max: float


# bounds are generous plausibility limits (an order of magnitude beyond any automotive sensor), not data-sheet values
_SPECS: Mapping[str, _Spec] = {
    "steer_wheel": _Spec("deg", _DEG, 90.0, 90.0, 45.0),
    "steer_wheel_rate": _Spec("degps", _DEG, 500.0, 500.0, 100.0),
    "vehicle_speed": _Spec("kph", _KPH, 50.0, 50.0, 10.0),
    "wheel_speed": _Spec("kph", _KPH, 50.0, 50.0, 10.0),
    "yaw_rate": _Spec("degps", _DEG, 50.0, 50.0, 10.0),
    "ax": _Spec("mps2", 1.0, 10.0, 10.0, 5.0),
    "ay": _Spec("mps2", 1.0, 10.0, 10.0, 5.0),
}
_MAX_DELAY_CYCLES = 100

# The shipped defaults in TOML units: (noise_std, bias, quantum, delay_cycles). Identical to the [sensors] table of
# tvhil/data/vehicle.toml, which cites the source of every number.
_DEFAULTS_TOML: Mapping[str, tuple[float, float, float, int]] = {
    "steer_wheel": (0.05, 1.0, 0.1, 1),
    "steer_wheel_rate": (2.0, 0.0, 4.0, 1),
    "vehicle_speed": (0.05, 0.0, 0.01, 1),
    "wheel_speed": (0.1, 0.0, 0.0075, 1),
    "yaw_rate": (0.1, 0.3, 0.01, 1),
    "ax": (0.01, 0.1, 0.03125, 1),
    "ay": (0.01, 0.1, 0.0981, 1),
}
_DEFAULT_SEED = 1


def _signal_error(spec: _Spec, noise: float, bias: float, quantum: float, delay: int) -> SignalError:
    k = spec.to_si
    return SignalError(noise_std=noise * k, bias=bias * k, quantum=quantum * k, delay_cycles=delay)


def load_sensor_params(section: Section) -> SensorParams:
    """Read and validate a ``[sensors]`` table (engineer units in the key names) into SI :class:`SensorParams`.

    ``section`` is the ``[sensors]`` table itself (e.g. ``root.table("sensors", required=False)``). Each signal is a
    sub-table ``[sensors.<signal>]`` with ``noise_std_<unit>`` (>= 0), ``bias_<unit>`` (signed), ``quantum_<unit>``
    (>= 0, 0 = none) and ``delay_cycles`` (integer >= 0); ``seed`` (integer >= 0) sits in ``[sensors]``. Missing
    sub-tables and keys take the defaults; a bad value or an unknown key raises
    :class:`~tvhil.errors.ConfigError` naming it (``finish()`` is called on every table read).
    """
    seed = section.integer("seed", default=_DEFAULT_SEED, ge=0, le=2**63 - 1)
    values: dict[str, SignalError] = {}
    subs: list[Section] = []
    for name, spec in _SPECS.items():
        d_noise, d_bias, d_q, d_delay = _DEFAULTS_TOML[name]
        sub = section.table(name, required=False)
        u = spec.unit
        noise = sub.number(f"noise_std_{u}", default=d_noise, ge=0.0, le=spec.noise_max)
        bias = sub.number(f"bias_{u}", default=d_bias, ge=-spec.bias_max, le=spec.bias_max)
        quantum = sub.number(f"quantum_{u}", default=d_q, ge=0.0, le=spec.quantum_max)
        delay = sub.integer("delay_cycles", default=d_delay, ge=0, le=_MAX_DELAY_CYCLES)
        values[name] = _signal_error(spec, noise, bias, quantum, delay)
        subs.append(sub)
    for sub in subs:
        sub.finish()
    section.finish()
    return _build(seed, values)


def _build(seed: int, v: Mapping[str, SignalError]) -> SensorParams:
    return SensorParams(
        steer_wheel=v["steer_wheel"], steer_wheel_rate=v["steer_wheel_rate"], vehicle_speed=v["vehicle_speed"],
        wheel_speed=v["wheel_speed"], yaw_rate=v["yaw_rate"], ax=v["ax"], ay=v["ay"], seed=seed,
    )


DEFAULT_SENSORS: SensorParams = _build(
    _DEFAULT_SEED, {name: _signal_error(_SPECS[name], *_DEFAULTS_TOML[name]) for name in _SPECS}
)
"""The shipped defaults (a production car's ESC sensor cluster), SI units; equal to ``load_sensor_params`` of an
empty ``[sensors]`` table."""
