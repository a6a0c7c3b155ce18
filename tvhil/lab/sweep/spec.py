"""Sweep specifications (`tvhil sweep SPEC.toml`): axes, draws, noise, faults, KPIs and gates, validated and
expanded into cases with stable ids. Design notes: docs/design/lab.md (the spec format)."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from tvhil.config import bounds
from tvhil.errors import ConfigError, TvhilError
from tvhil.tomlconf import Section, load_toml

#: bumped when a change of the simulation or the KPIs makes old results incomparable (part of every case id)
SWEEP_VERSION = 1
#: refuse specs with more cases than this
MAX_CASES = 1_000_000
#: refuse a range axis with more values than this
MAX_AXIS_VALUES = 100_000
#: a case's maneuver duration, s ([sweep] duration_s and the duration_s axis): a case's trace is held in memory
DURATION_S = bounds.Range(0.0, 600.0, "s", "a case's trace is held in memory", lo_open=True)

CONTROLLER_NAMES = ("off", "lqr", "mpc")


# ------------------------------------------------------------------------------------------------- KPIs
@dataclass(frozen=True)
class KpiInfo:
    """A KPI column: unit, the maneuver it exists for (None: every maneuver), which direction is worse
    (``"high"``, ``"low"`` or None when neither is) and its type (``"float"``, ``"int"``, ``"bool"``)."""

    unit: str
    maneuver: str | None = None
    worse: str | None = "high"
    kind: str = "float"
    doc: str = ""


#: every KPI a sweep can collect (names as in :func:`tvhil.lab.evaluate.trace_kpis`, nested tables joined by dots)
KPIS: dict[str, KpiInfo] = {
    "yaw_rate_rms_error_degps": KpiInfo("deg/s", doc="RMS of r - r_ref over the steering window"),
    "peak_sideslip_deg": KpiInfo("deg", doc="largest |beta|"),
    "peak_lateral_accel_mps2": KpiInfo("m/s^2", worse=None, doc="largest |a_y|"),
    "final_speed_kph": KpiInfo("km/h", worse=None, doc="speed at the end"),
    "torque_change_energy_nm2": KpiInfo("(N m)^2", doc="sum of squared per-cycle torque-command changes"),
    "solver_fallbacks": KpiInfo("count", kind="int", doc="allocation solver fallbacks"),
    "peak_yaw_moment_nm": KpiInfo("N m", worse=None, doc="largest |M_z| of the rear motors (achieved)"),
    "degraded_fraction": KpiInfo("-", doc="fraction of the run in mode DEGRADED"),
    "dropout_fraction": KpiInfo("-", worse=None, doc="fraction of control cycles whose inputs were dropped"),
    "fmvss126.peak_yaw_rate_degps": KpiInfo("deg/s", "sine-with-dwell", None),
    "fmvss126.ratio_1s": KpiInfo("-", "sine-with-dwell", doc="yaw rate 1.0 s after completion of steer / peak"),
    "fmvss126.ratio_1_75s": KpiInfo("-", "sine-with-dwell", doc="yaw rate 1.75 s after completion of steer / peak"),
    "fmvss126.lateral_displacement_m": KpiInfo("m", "sine-with-dwell", "low", doc="at 1.07 s after beginning of steer"),
    "fmvss126.pass_stability": KpiInfo("-", "sine-with-dwell", "low", "bool", "ratios <= 0.35 / 0.20"),
    "fmvss126.pass_responsiveness": KpiInfo("-", "sine-with-dwell", "low", "bool", "lateral displacement >= 1.83 m"),
    "step.response_time_s": KpiInfo("s", "step-steer", doc="50 % steer to 90 % of the final yaw rate"),
    "step.overshoot_pct": KpiInfo("%", "step-steer"),
    "step.final_yaw_rate_degps": KpiInfo("deg/s", "step-steer", None),
    "ramp.understeer_gradient_rad_per_mps2": KpiInfo("rad/(m/s^2)", "ramp-steer", None),
    "ramp.understeer_gradient_deg_per_g": KpiInfo("deg/g", "ramp-steer", None),
    "ramp.max_lateral_accel_mps2": KpiInfo("m/s^2", "ramp-steer", "low"),
    "mu_estimate.convergence_s": KpiInfo("s", doc="the friction estimate within 0.1 of the road's (after the steer "
                                                  "start or the last change of mu)"),
    "mu_estimate.mean_error": KpiInfo("-", doc="mean |mu_est - mu| after convergence"),
    "mu_estimate.max_over": KpiInfo("-", doc="largest mu_est - mu (the unsafe side)"),
    "passive.peak_sideslip_deg": KpiInfo("deg", worse=None, doc="the passive car's (equal split) largest |beta| in "
                                                                "the same case ([sweep] compare_passive)"),
    "sideslip_vs_passive_ok": KpiInfo("-", None, "low", "bool", "peak sideslip no larger than the passive car's "
                                                                "wherever that exceeds 3 deg ([sweep] compare_passive)"),
}

#: KPIs that exist only with ``[sweep] compare_passive = true`` (the passive car run beside each case)
PASSIVE_KPIS = ("passive.peak_sideslip_deg", "sideslip_vs_passive_ok")
#: the passive car's sideslip beyond which the controlled car must do no worse, deg (issue 17's acceptance)
PASSIVE_SIDESLIP_DEG = 3.0


def kpi_applies(kpi: str, maneuver: str) -> bool:
    """The KPI exists for runs of ``maneuver``."""
    m = KPIS[kpi].maneuver
    return m is None or m == maneuver


# ------------------------------------------------------------------------------------------------- axes
@dataclass(frozen=True)
class AxisInfo:
    """A built-in axis: value type (``"num"``, ``"str"``, ``"mu"``: a number or a road-friction string as
    ``--mu``, see :meth:`sim.schedule.RoadFriction.parse`), default,
    unit and a check that returns an error text for a bad value (None when it is fine)."""

    kind: str
    default: Any
    unit: str
    doc: str
    check: Callable[[Any], str | None] = field(default=lambda v: None, compare=False)


def _factor(v: Any) -> str | None:
    return None if 0.05 <= v <= 10.0 else "must be a relative factor in [0.05, 10]"


def _mu_number(v: float) -> str | None:
    return bounds.MU.problem(v)


#: the built-in axes, in the order of the results table's parameter columns
AXES: dict[str, AxisInfo] = {
    "maneuver": AxisInfo("str", "sine-with-dwell", "", "maneuver name (as for `tvhil simulate`)"),
    "speed_kph": AxisInfo("num", 80.0, "km/h", "initial and target speed", lambda v: bounds.speed_kph().problem(v)),
    "mu": AxisInfo("mu", 1.0, "-", "road friction as --mu: a number, a schedule 't:mu,...' or 'x:s:mu,...' "
                   "(along the path, m), or LEFT/RIGHT of those (split mu)"),
    "controller": AxisInfo("str", "lqr", "", "off | lqr | mpc"),
    "controller_mu": AxisInfo("num", None, "-", "test option: the controller's prior friction (default: its "
                              "configuration's; it estimates the road's online)",
                              _mu_number),
    "mass": AxisInfo("num", 1.0, "x", "mass factor (yaw inertia scaled with it: same radius of gyration)", _factor),
    "yaw_inertia": AxisInfo("num", 1.0, "x", "further yaw-inertia factor", _factor),
    "tyre_stiffness": AxisInfo("num", 1.0, "x", "cornering-stiffness factor, both axles", _factor),
    "cg_height": AxisInfo("num", 1.0, "x", "CG-height factor", _factor),
    "grade_pct": AxisInfo("num", 0.0, "%", "road grade", bounds.GRADE_PCT.problem),
    "wind_mps": AxisInfo("num", 0.0, "m/s", "head wind", bounds.WIND_MPS.problem),
    "duration_s": AxisInfo("num", None, "s", "maneuver duration (default: [sweep] duration_s, else the maneuver's)",
                           DURATION_S.problem),
    "noise_scale": AxisInfo("num", 1.0, "x", "factor on every [noise] sigma",
                            lambda v: None if 0 <= v <= 100 else "must lie in [0, 100]"),
    "dropout": AxisInfo("num", None, "-", "fraction of control cycles with dropped inputs (default: [faults] dropout)",
                        lambda v: None if 0 <= v < 1 else "must lie in [0, 1)"),
}

#: dotted controller keys that the sweep sets itself
_RESERVED_CONTROLLER_KEYS = {
    "reference.mu": "use the 'controller_mu' axis (the controller's assumed friction is set per case)",
    "dt_s": "the batch control period is fixed at 0.01 s",
}


@dataclass(frozen=True)
class Axis:
    """One swept parameter and its values, in spec order."""

    name: str
    values: tuple[Any, ...]

    @property
    def is_controller_key(self) -> bool:
        """A dotted controller-configuration key (``lqr.r_err_rps``) rather than a built-in axis."""
        return self.name not in AXES


# ------------------------------------------------------------------------------------------------- models
@dataclass(frozen=True)
class NoiseSpec:
    """Gaussian sensor noise added to the controller's inputs each control cycle (one sigma; 0 = none).

    Attributes:
        yaw_rate_degps: yaw rate, deg/s.
        ay_mps2: lateral acceleration, m/s^2.
        ax_mps2: longitudinal acceleration, m/s^2.
        steer_wheel_deg: steering-wheel angle, deg.
        speed_kph: vehicle speed signal, km/h.
        wheel_speed_kph: each wheel speed (independently), km/h.
    """

    yaw_rate_degps: float = 0.0
    ay_mps2: float = 0.0
    ax_mps2: float = 0.0
    steer_wheel_deg: float = 0.0
    speed_kph: float = 0.0
    wheel_speed_kph: float = 0.0

    @property
    def any(self) -> bool:
        """Some sigma is non-zero."""
        return any(getattr(self, k) > 0 for k in self.__dataclass_fields__)


@dataclass(frozen=True)
class FaultSpec:
    """Seeded input dropouts (the batch-mode stand-in for lost or rejected CAN frames).

    Attributes:
        dropout: long-run fraction of control cycles whose inputs are dropped, in [0, 1).
        burst_cycles: each dropout lasts this many consecutive cycles.
        start_s, end_s: dropouts start only inside this window, s.
        mode: ``"invalid"``: a dropped cycle reaches the controller as the last delivered inputs with
            ``valid=False`` (its DEGRADED path: M_z ramped to zero); ``"hold"``: as the CAN controller node, the
            first ``hold_cycles`` consecutive dropped cycles repeat the last command without calling the
            controller, later ones reach it with ``valid=False``.
        hold_cycles: see ``mode``.
    """

    dropout: float = 0.0
    burst_cycles: int = 1
    start_s: float = 0.0
    end_s: float = math.inf
    mode: str = "invalid"
    hold_cycles: int = 2


GATE_OPS: dict[str, Callable[[Any, Any], bool]] = {
    "<=": lambda a, b: bool(a <= b),
    ">=": lambda a, b: bool(a >= b),
    "==": lambda a, b: bool(a == b),
    "!=": lambda a, b: bool(a != b),
    "<": lambda a, b: bool(a < b),
    ">": lambda a, b: bool(a > b),
}
_GATE_RE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_.]*)\s*(<=|>=|==|!=|<|>)\s*(\S+)\s*$")


@dataclass(frozen=True)
class Gate:
    """A pass/fail check ``KPI OP VALUE`` on the cases where the KPI exists and ``where`` matches."""

    text: str
    kpi: str
    op: str
    value: float | bool
    where: tuple[tuple[str, tuple[Any, ...]], ...] = ()

    def applies(self, params: Mapping[str, Any]) -> bool:
        """The gate concerns a case with these parameters."""
        if not kpi_applies(self.kpi, str(params["maneuver"])):
            return False
        return all(params.get(k) in vals for k, vals in self.where)

    def passes(self, value: Any) -> bool:
        """The KPI value passes (a missing or NaN value fails)."""
        if value is None or (isinstance(value, float) and math.isnan(value)):
            return False
        return GATE_OPS[self.op](value, self.value)

    @property
    def label(self) -> str:
        """The check and its condition, for reports."""
        if not self.where:
            return self.text
        cond = ", ".join(f"{k} in {list(v)}" if len(v) > 1 else f"{k} = {v[0]}" for k, v in self.where)
        return f"{self.text} (where {cond})"


# ------------------------------------------------------------------------------------------------- spec
@dataclass(frozen=True)
class CaseSpec:
    """One case: its position in the spec, Monte Carlo draw, effective parameters, noise seed and id."""

    index: int
    draw: int
    params: dict[str, Any]
    seed: int
    case_id: str


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep specification (see the design notes)."""

    name: str
    source: str
    seed: int
    draws: int
    duration_s: float | None
    axes: tuple[Axis, ...]
    noise: NoiseSpec
    faults: FaultSpec
    kpis: tuple[str, ...]
    gates: tuple[Gate, ...]
    vehicle_path: Path | None = None
    controller_config_path: Path | None = None
    controller_knows_vehicle: bool = False
    common_random_numbers: bool = True
    compare_passive: bool = False

    @property
    def controller_keys(self) -> tuple[str, ...]:
        """The dotted controller keys among the axes."""
        return tuple(a.name for a in self.axes if a.is_controller_key)

    @property
    def param_columns(self) -> list[str]:
        """Parameter columns of the results table: every built-in axis, then the controller keys."""
        return list(AXES) + list(self.controller_keys)

    @property
    def grid_size(self) -> int:
        """Grid points (cases per draw)."""
        n = 1
        for a in self.axes:
            n *= len(a.values)
        return n

    @property
    def n_cases(self) -> int:
        """Cases: grid points times draws."""
        return self.grid_size * self.draws

    def axis(self, name: str) -> Axis | None:
        """The axis called ``name`` (None when not swept)."""
        return next((a for a in self.axes if a.name == name), None)

    def quick(self) -> "SweepSpec":
        """A smoke version: the first and last value of every axis, one draw."""
        axes = tuple(Axis(a.name, tuple(dict.fromkeys((a.values[0], a.values[-1])))) for a in self.axes)
        return replace(self, name=f"{self.name}-quick", axes=axes, draws=1)

    def case_params(self, combo: Sequence[Any]) -> dict[str, Any]:
        """Effective parameters of one grid point (``combo``: one value per axis, in axis order)."""
        given = {a.name: v for a, v in zip(self.axes, combo)}
        params: dict[str, Any] = {}
        for name, info in AXES.items():
            params[name] = given.get(name, info.default)
        if params["duration_s"] is None:
            params["duration_s"] = self.duration_s
        if params["dropout"] is None:
            params["dropout"] = self.faults.dropout
        for key in self.controller_keys:
            params[key] = given[key]
        return params

    def cases(self, fingerprint: str = "") -> list[CaseSpec]:
        """Every case in a stable order (grid in axis order, draws innermost); ``fingerprint`` (of the base
        vehicle, controller configuration and noise/fault models) enters every id."""
        out: list[CaseSpec] = []
        value_lists = [a.values for a in self.axes]
        index = 0
        for combo in itertools.product(*value_lists):
            params = self.case_params(combo)
            pjson = canonical_json(params)
            for draw in range(self.draws):
                seed_src = f"{self.seed}:{draw}" if self.common_random_numbers else f"{self.seed}:{draw}:{pjson}"
                seed = derive_seed(seed_src)
                cid = hashlib.sha256(
                    f"v{SWEEP_VERSION}|{fingerprint}|{pjson}|{draw}|{seed}".encode()
                ).hexdigest()[:16]
                out.append(CaseSpec(index, draw, params, seed, cid))
                index += 1
        return out


def canonical_json(obj: Any) -> str:
    """Stable JSON text (sorted keys, repr floats) for hashing."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def derive_seed(text: str) -> int:
    """A 63-bit seed from ``text`` (sha256; independent of the process, platform and Python hash seed; fits a
    signed 64-bit column)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") & ((1 << 63) - 1)


def mu_min(mu: float | str, what: str = "mu") -> float:
    """The lowest friction, either side, of a mu axis value (a number or a road-friction string as ``--mu``);
    a bad string raises :class:`~tvhil.errors.UsageError` starting with ``what``."""
    if isinstance(mu, str):
        from sim.schedule import RoadFriction

        return RoadFriction.parse(mu, what).min()
    return float(mu)


# ------------------------------------------------------------------------------------------------- parsing
def load_spec(path: Path | str) -> SweepSpec:
    """Load and validate the sweep spec at ``path``; every error is a :class:`ConfigError` naming the key."""
    p = Path(path)
    data = load_toml(p)
    return parse_spec(data, str(p), base_dir=p.parent, default_name=p.stem)


def parse_spec(data: Mapping[str, Any], where: str, base_dir: Path | None = None, default_name: str = "sweep") -> SweepSpec:
    """Validate a spec given as a parsed TOML mapping; ``where`` names it in errors, relative paths are taken from
    ``base_dir``."""
    base = base_dir or Path(".")
    root = Section(data, where)
    sw = root.table("sweep", required=False)
    name = sw.string("name", default=default_name)
    if not re.fullmatch(r"[A-Za-z0-9_.+-]+", name):
        raise ConfigError(f"{where}: key 'sweep.name' = {name!r} must be a file-name friendly word ([A-Za-z0-9_.+-])")
    seed = sw.integer("seed", default=0, ge=0)
    draws = sw.integer("draws", default=1, ge=1, le=100000)
    dur_raw = sw.raw("duration_s")
    duration = None if dur_raw is None else sw.number("duration_s", gt=DURATION_S.lo, le=DURATION_S.hi)
    vehicle = _path(sw, "vehicle", base, where)
    ctrl_cfg = _path(sw, "controller_config", base, where)
    knows = sw.boolean("controller_knows_vehicle", default=False)
    crn = sw.boolean("common_random_numbers", default=True)
    compare = sw.boolean("compare_passive", default=False)
    sw.finish()

    noise = _parse_noise(root.table("noise", required=False))
    faults = _parse_faults(root.table("faults", required=False))
    axes = _parse_axes(root.table("axes", required=False), where, ctrl_cfg)
    kp = root.table("kpis", required=False)
    collect_raw = kp.raw("collect")
    gate_texts = kp.raw("gates")
    gates: list[Gate] = []
    if gate_texts is not None:
        if not isinstance(gate_texts, list) or not all(isinstance(g, str) for g in gate_texts):
            raise ConfigError(f"{where}: key 'kpis.gates' must be a list of strings like \"yaw_rate_rms_error_degps < 3.0\"")
        for i, g in enumerate(gate_texts):
            gates.append(parse_gate(g, f"{where}: key 'kpis.gates[{i}]'"))
    kp.finish()
    gate_tables = root.raw("gate")
    if gate_tables is not None:
        if not isinstance(gate_tables, list) or not all(isinstance(g, dict) for g in gate_tables):
            raise ConfigError(f"{where}: key 'gate' must be an array of tables ([[gate]] with check = \"...\")")
        for i, g in enumerate(gate_tables):
            gates.append(_parse_gate_table(g, where, i, axes))
    root.finish()

    if collect_raw is None:  # every KPI that exists for a swept maneuver
        man_ax = next((a for a in axes if a.name == "maneuver"), None)
        mans = set(man_ax.values) if man_ax is not None else {AXES["maneuver"].default}
        collect = [k for k, info in KPIS.items() if (info.maneuver is None or info.maneuver in mans)
                   and (compare or k not in PASSIVE_KPIS)]
    else:
        if not isinstance(collect_raw, list) or not all(isinstance(k, str) for k in collect_raw):
            raise ConfigError(f"{where}: key 'kpis.collect' must be a list of KPI names")
        for i, k in enumerate(collect_raw):
            if k not in KPIS:
                raise ConfigError(f"{where}: key 'kpis.collect[{i}]': unknown KPI '{k}' (known: {', '.join(KPIS)})")
        collect = list(dict.fromkeys(collect_raw))
    for g in gates:  # a gated KPI is always collected
        if g.kpi not in collect:
            collect.append(g.kpi)
    if not compare:
        for k in collect:
            if k in PASSIVE_KPIS:
                raise ConfigError(f"{where}: KPI '{k}' needs the passive car beside each case: set "
                                  "[sweep] compare_passive = true")

    spec = SweepSpec(
        name=name, source=where, seed=seed, draws=draws, duration_s=duration, axes=tuple(axes), noise=noise,
        faults=faults, kpis=tuple(collect), gates=tuple(gates), vehicle_path=vehicle, controller_config_path=ctrl_cfg,
        controller_knows_vehicle=knows, common_random_numbers=crn, compare_passive=compare,
    )
    if spec.n_cases > MAX_CASES:
        raise ConfigError(f"{where}: {spec.n_cases} cases (grid {spec.grid_size} x {draws} draws) exceed {MAX_CASES}")
    _check_gate_values(spec, where, len(spec.gates) - len(gate_tables or []))
    return spec


def _check_gate_values(spec: SweepSpec, where: str, first_table: int) -> None:
    """Every value of a ``[[gate]] where`` must be one its axis takes (a swept axis' values; an axis not swept has
    one value in every case: its default, or [sweep] duration_s, [faults] dropout), or the gate would apply to no
    case and pass in silence. ``first_table``: the index in ``spec.gates`` of the first ``[[gate]]`` table."""
    first = spec.case_params([a.values[0] for a in spec.axes])
    for index, gate in enumerate(spec.gates):
        gate_no = index - first_table
        for k, vals in gate.where:
            axis = spec.axis(k)
            values = axis.values if axis is not None else (first[k],)
            for x in vals:
                if not any(_same_value(x, v) for v in values):
                    have = (", ".join(repr(y) for y in values) if axis is not None
                            else f"not swept: {first[k]!r} in every case")
                    raise ConfigError(f"{where}: key 'gate[{gate_no}].where.{k}' = {x!r} is not one of the axis' "
                                      f"values ({have})")


def _same_value(x: object, v: object) -> bool:
    """``x == v``, with a boolean equal only to a boolean (in Python True == 1 and False == 0.0)."""
    return isinstance(x, bool) == isinstance(v, bool) and x == v


def _path(sec: Section, key: str, base: Path, where: str) -> Path | None:
    raw = sec.raw(key)
    if raw is None:
        return None
    if not isinstance(raw, str) or not raw:
        raise ConfigError(f"{where}: key 'sweep.{key}' must be a file path (string)")
    p = Path(raw)
    p = p if p.is_absolute() else base / p
    if p.is_dir():
        raise ConfigError(f"{where}: key 'sweep.{key}': {p} is a folder, not a file")
    if not p.is_file():
        raise ConfigError(f"{where}: key 'sweep.{key}': file not found: {p}")
    return p


def _parse_noise(sec: Section) -> NoiseSpec:
    vals = {k: sec.number(k, default=0.0, ge=0.0, le=1e3) for k in NoiseSpec.__dataclass_fields__}
    sec.finish()
    return NoiseSpec(**vals)


def _parse_faults(sec: Section) -> FaultSpec:
    dropout = sec.number("dropout", default=0.0, ge=0.0, lt=1.0)
    burst = sec.integer("burst_cycles", default=1, ge=1, le=100000)
    start = sec.number("start_s", default=0.0, ge=0.0)
    end_raw = sec.raw("end_s")
    end = math.inf if end_raw is None else sec.number("end_s", gt=start)
    mode = sec.string("mode", default="invalid", choices=("invalid", "hold"))
    hold = sec.integer("hold_cycles", default=2, ge=0, le=1000)
    sec.finish()
    return FaultSpec(dropout, burst, start, end, mode, hold)


def _parse_axes(sec: Section, where: str, controller_config: Path | None) -> list[Axis]:
    axes: list[Axis] = []
    for name in sec.keys():
        key = f"axes.{name}" if "." not in name else f'axes."{name}"'
        raw = sec.raw(name)
        if name in AXES:
            info = AXES[name]
            values = _axis_values(raw, key, where, info.kind)
            for v in values:
                _check_value(name, info, v, key, where)
        elif "." in name:
            if name in _RESERVED_CONTROLLER_KEYS:
                raise ConfigError(f"{where}: key '{key}': {_RESERVED_CONTROLLER_KEYS[name]}")
            values = _axis_values(raw, key, where, "any")
            _check_controller_key(name, values, key, where, controller_config)
        else:
            raise ConfigError(
                f"{where}: unknown axis '{key}' (known: {', '.join(AXES)}; or a dotted controller key such as "
                f"\"lqr.r_err_rps\")"
            )
        if len(set(map(canonical_json, values))) != len(values):
            raise ConfigError(f"{where}: key '{key}' repeats a value")
        axes.append(Axis(name, tuple(values)))
    sec.finish()
    return axes


def _axis_values(raw: Any, key: str, where: str, kind: str) -> list[Any]:
    if isinstance(raw, dict):
        if kind == "str":
            raise ConfigError(f"{where}: key '{key}' takes a list of names, not a range")
        return _range(raw, key, where)
    values = raw if isinstance(raw, list) else [raw]
    if not values:
        raise ConfigError(f"{where}: key '{key}' is an empty list")
    out: list[Any] = []
    for i, v in enumerate(values):
        k = f"{key}[{i}]"
        if isinstance(v, (dict, list)):
            raise ConfigError(f"{where}: key '{k}' must be a single value, got {type(v).__name__}")
        if kind == "num":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}: key '{k}' must be a finite number, got {v!r}")
            v = float(v)
        elif kind == "mu":
            if isinstance(v, bool) or not isinstance(v, (int, float, str)):
                raise ConfigError(f"{where}: key '{k}' must be a number or a road-friction string such as "
                                  f"'0:1.0,3:0.3' or '0.2/1.0', got {v!r}")
            v = float(v) if not isinstance(v, str) else v
        elif kind == "str" and not isinstance(v, str):
            raise ConfigError(f"{where}: key '{k}' must be a string, got {v!r}")
        out.append(v)
    return out


def _range(raw: Mapping[str, Any], key: str, where: str) -> list[Any]:
    sec = Section(raw, where, prefix=f"{key}.")
    start = sec.number("start")
    stop = sec.number("stop")
    has_step = sec.raw("step") is not None
    has_num = sec.raw("num") is not None
    sec.finish()
    if has_step == has_num:
        raise ConfigError(f"{where}: key '{key}': a range takes 'start', 'stop' and one of 'step' or 'num'")
    if stop < start:
        raise ConfigError(f"{where}: key '{key}.stop' = {stop:g} is below '{key}.start' = {start:g}")
    ints = all(isinstance(raw.get(k), int) and not isinstance(raw.get(k), bool) for k in ("start", "stop", "step"))
    if has_step:
        step = sec.number("step", gt=0.0)
        count = (stop - start) / step + 1.0  # inf for a span or a step at the ends of the floats
        if not count <= MAX_AXIS_VALUES:
            many = f"{count:.3g}" if math.isfinite(count) else "too many"
            raise ConfigError(f"{where}: key '{key}.step' = {step:g} gives {many} values from {start:g} to {stop:g} "
                              f"(at most {MAX_AXIS_VALUES})")
        n = int(math.floor(count - 1.0 + 1e-9)) + 1
        vals = [start + k * step for k in range(n)]
        if ints:
            return [int(round(v)) for v in vals]
    else:
        n = sec.integer("num", ge=1, le=MAX_AXIS_VALUES)
        if n == 1 and stop != start:
            raise ConfigError(f"{where}: key '{key}.num' = 1 needs start == stop")
        vals = [start + (stop - start) * k / (n - 1) for k in range(n)] if n > 1 else [start]
    return [float(f"{v:.12g}") for v in vals]


def _check_value(name: str, info: AxisInfo, v: Any, key: str, where: str) -> None:
    err: str | None
    if name == "maneuver":
        from sim.maneuvers import MANEUVERS

        err = None if v in MANEUVERS else f"is not a maneuver (known: {', '.join(MANEUVERS)})"
    elif name == "controller":
        err = None if v in CONTROLLER_NAMES else f"is not a controller (known: {', '.join(CONTROLLER_NAMES)})"
        if err is None and v == "mpc":
            try:
                import tvhil.control.mpc  # noqa: F401
            except ImportError:
                err = "is not available in this build (tvhil.control.mpc is missing)"
    elif name == "mu":
        if isinstance(v, str):
            try:  # RoadFriction.parse checks the form and that every mu lies in (0, 2]
                mu_min(v, f"{where}: key '{key}'")
            except TvhilError as exc:
                raise ConfigError(str(exc)) from None
            err = None
        else:
            err = _mu_number(v)
    else:
        err = info.check(v)
    if err is not None:
        raise ConfigError(f"{where}: key '{key}' = {v!r} {err}")


def _check_controller_key(name: str, values: Iterable[Any], key: str, where: str, config: Path | None) -> None:
    from tvhil.control.config import load_controller_config

    base = load_controller_config(config)
    for v in values:
        try:
            base.with_overrides({name: v})
        except ConfigError as exc:
            msg = str(exc)
            if f"unknown key '{name}'" in msg:
                raise ConfigError(f"{where}: unknown controller key '{key}' (not in the controller configuration)") from None
            raise ConfigError(f"{where}: key '{key}' = {v!r}: {msg}") from None


def parse_gate(text: str, where: str) -> Gate:
    """``KPI OP VALUE`` (OP one of < <= > >= == !=; VALUE a number or true/false), e.g.
    ``yaw_rate_rms_error_degps < 3.0`` or ``fmvss126.pass_stability == true``."""
    m = _GATE_RE.match(text)
    if m is None:
        raise ConfigError(f"{where}: bad gate syntax {text!r} (expected 'KPI OP VALUE', OP one of < <= > >= == !=)")
    kpi, op, val_s = m.groups()
    if kpi not in KPIS:
        raise ConfigError(f"{where}: gate {text!r}: unknown KPI '{kpi}' (known: {', '.join(KPIS)})")
    info = KPIS[kpi]
    value: float | bool
    if val_s.lower() in ("true", "false"):
        value = val_s.lower() == "true"
        if info.kind != "bool":
            raise ConfigError(f"{where}: gate {text!r}: KPI '{kpi}' is a number, compare it with a number")
        if op not in ("==", "!="):
            raise ConfigError(f"{where}: gate {text!r}: a true/false KPI takes == or !=")
    else:
        try:
            value = float(val_s)
        except ValueError:
            raise ConfigError(f"{where}: bad gate syntax {text!r}: value {val_s!r} is not a number or true/false") from None
        if not math.isfinite(value):
            raise ConfigError(f"{where}: gate {text!r}: the value must be finite")
        if info.kind == "bool":
            raise ConfigError(f"{where}: gate {text!r}: KPI '{kpi}' is true/false, compare it with == true or == false")
    return Gate(text.strip(), kpi, op, value)


def _parse_gate_table(raw: Mapping[str, Any], where: str, i: int, axes: Sequence[Axis]) -> Gate:
    sec = Section(raw, where, prefix=f"gate[{i}].")
    sec.raw("check")
    where_raw = sec.raw("where")
    sec.finish()  # a typo first, then a missing key
    text = sec.string("check")
    gate = parse_gate(text, f"{where}: key 'gate[{i}].check'")
    if where_raw is None:
        return gate
    if not isinstance(where_raw, dict):
        raise ConfigError(f"{where}: key 'gate[{i}].where' must be a table {{ axis = value or [values] }}")
    swept = {a.name for a in axes}
    conds: list[tuple[str, tuple[Any, ...]]] = []
    for k, v in where_raw.items():
        if k not in AXES and k not in swept:
            raise ConfigError(f"{where}: key 'gate[{i}].where.{k}': unknown axis (known: {', '.join(AXES)} and the swept keys)")
        vals = v if isinstance(v, list) else [v]
        conds.append((k, tuple(vals)))
    return replace(gate, where=tuple(conds))
