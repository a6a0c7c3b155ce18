"""Frames <-> typed records in SI units from dbc/tvhil.dbc, with E2E protection; the only module that imports
cantools. Design notes: docs/design/can.md."""

from __future__ import annotations

import math
import operator
from collections import Counter
from importlib import resources
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, Union

import cantools.database
from cantools.database.can import Database, Message, Signal
from cantools.database.errors import DecodeError, EncodeError, UnsupportedDatabaseFormatError
from cantools.database.errors import Error as CantoolsError

from tvhil.can.e2e import COUNTER_MODULO, E2ESender, E2EReceiver, E2EStatus, crc8_register, data_id_prefix, protect
from tvhil.errors import CodecError, DbcError

# --------------------------------------------------------------------------------------------------------------
# records


@dataclass(slots=True)
class SteeringFrame:
    """VEH_STEERING. steer_wheel_rad: steering-wheel angle, rad, positive left; steer_wheel_rate_radps: rad/s."""

    steer_wheel_rad: float
    steer_wheel_rate_radps: float


@dataclass(slots=True)
class SpeedFrame:
    """VEH_SPEED. vx_mps: vehicle longitudinal speed over ground, m/s (>= 0)."""

    vx_mps: float


@dataclass(slots=True)
class WheelSpeedsFrame:
    """VEH_WHEEL_SPEEDS. Wheel circumferential speeds, m/s (magnitudes, >= 0)."""

    fl_mps: float
    fr_mps: float
    rl_mps: float
    rr_mps: float


@dataclass(slots=True)
class ImuFrame:
    """VEH_IMU. yaw_rate_rps: rad/s, positive left; ax_mps2: m/s^2, positive forward; ay_mps2: m/s^2, positive left."""

    yaw_rate_rps: float
    ax_mps2: float
    ay_mps2: float


@dataclass(slots=True)
class DriverFrame:
    """VEH_DRIVER. torque_sum_nm: total rear torque request at the wheels, N m; tv_enable: TV switch."""

    torque_sum_nm: float
    tv_enable: bool


@dataclass(slots=True)
class MotorStatusFrame:
    """VEH_MOTOR_STATUS. Achieved wheel torques, N m; inverter fallback flag; wrapping count of rejected commands;
    wrapping count of the commands the inverters' own safety check refused, and the checks they failed since the
    previous frame (bit field: 1 = |M_z| bound, 2 = T_sum plausibility, 4 = rate limit)."""

    torque_rl_nm: float
    torque_rr_nm: float
    fallback: bool
    reject_count: int
    safety_count: int = 0
    safety_reason: int = 0


@dataclass(slots=True)
class TorqueCmdFrame:
    """TVC_TORQUE_CMD. Wheel torque commands, N m; echo_counter: the VEH_IMU counter this command answers."""

    torque_rl_nm: float
    torque_rr_nm: float
    echo_counter: int


@dataclass(slots=True)
class TvStatusFrame:
    """TVC_STATUS. mode: :class:`tvhil.signals.Mode`; faults: bit field of :class:`tvhil.signals.Fault`;
    mz_demand_nm: yaw moment demand, N m; solver_status, solver_iterations; step_time_s: controller step time, s."""

    mode: int
    faults: int
    mz_demand_nm: float
    solver_status: int
    solver_iterations: int
    step_time_s: float


Record = Union[
    SteeringFrame, SpeedFrame, WheelSpeedsFrame, ImuFrame, DriverFrame, MotorStatusFrame, TorqueCmdFrame,
    TvStatusFrame,
]


@dataclass(slots=True)
class DecodedFrame:
    """One received frame after the length, E2E and range checks.

    Attributes:
        name: DBC message name.
        arbitration_id: CAN identifier.
        record: the decoded signals in SI units; None when the CRC failed (the content is not trustworthy).
        counter: the frame's alive counter (0..15 as received).
        status: the E2E check result; use the data only if ``status.is_usable`` (or OK/OK_SOME_LOST only).
        t_s: receive time passed to :meth:`Codec.decode`, s.
        out_of_range: names of signals whose decoded value lies outside the DBC minimum/maximum.
    """

    name: str
    arbitration_id: int
    record: Record | None
    counter: int
    status: E2EStatus
    t_s: float
    out_of_range: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class MessageInfo:
    """DBC facts about one message, for listings and bus-load analysis (no cantools types).

    cycle_time_ms is the ``GenMsgCycleTime`` attribute (None when not periodic).
    """

    name: str
    frame_id: int
    is_extended_id: bool
    dlc: int
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    cycle_time_ms: int | None
    n_signals: int
    comment: str
    e2e_data_id: int | None


# --------------------------------------------------------------------------------------------------------------
# the mapping record field <-> DBC signal

Kind = Literal["float", "bool", "int"]

#: DBC unit -> (physical quantity, SI value of one unit)
UNITS: Final[dict[str, tuple[str, float]]] = {
    "deg": ("angle", math.pi / 180.0),
    "rad": ("angle", 1.0),
    "deg/s": ("angular rate", math.pi / 180.0),
    "rad/s": ("angular rate", 1.0),
    "km/h": ("speed", 1.0 / 3.6),
    "m/s": ("speed", 1.0),
    "m/s^2": ("acceleration", 1.0),
    "m/s2": ("acceleration", 1.0),
    "g": ("acceleration", 9.80665),
    "Nm": ("torque", 1.0),
    "N m": ("torque", 1.0),
    "N.m": ("torque", 1.0),
    "us": ("time", 1e-6),
    "ms": ("time", 1e-3),
    "s": ("time", 1.0),
    "-": ("dimensionless", 1.0),
    "": ("dimensionless", 1.0),
}


@dataclass(frozen=True, slots=True)
class _Field:
    attr: str
    signal: str
    quantity: str
    kind: Kind = "float"


#: record type -> (DBC message, fields in constructor order)
SCHEMA: Final[dict[type[Any], tuple[str, tuple[_Field, ...]]]] = {
    SteeringFrame: ("VEH_STEERING", (
        _Field("steer_wheel_rad", "STEER_WHEEL_ANGLE", "angle"),
        _Field("steer_wheel_rate_radps", "STEER_WHEEL_RATE", "angular rate"),
    )),
    SpeedFrame: ("VEH_SPEED", (
        _Field("vx_mps", "VEHICLE_SPEED", "speed"),
    )),
    WheelSpeedsFrame: ("VEH_WHEEL_SPEEDS", (
        _Field("fl_mps", "WHEEL_SPEED_FL", "speed"),
        _Field("fr_mps", "WHEEL_SPEED_FR", "speed"),
        _Field("rl_mps", "WHEEL_SPEED_RL", "speed"),
        _Field("rr_mps", "WHEEL_SPEED_RR", "speed"),
    )),
    ImuFrame: ("VEH_IMU", (
        _Field("yaw_rate_rps", "YAW_RATE", "angular rate"),
        _Field("ax_mps2", "ACCEL_X", "acceleration"),
        _Field("ay_mps2", "ACCEL_Y", "acceleration"),
    )),
    DriverFrame: ("VEH_DRIVER", (
        _Field("torque_sum_nm", "TORQUE_SUM_REQ", "torque"),
        _Field("tv_enable", "TV_ENABLE", "dimensionless", "bool"),
    )),
    MotorStatusFrame: ("VEH_MOTOR_STATUS", (
        _Field("torque_rl_nm", "TORQUE_RL_ACT", "torque"),
        _Field("torque_rr_nm", "TORQUE_RR_ACT", "torque"),
        _Field("fallback", "INVERTER_FALLBACK", "dimensionless", "bool"),
        _Field("reject_count", "INVERTER_REJECT_COUNT", "dimensionless", "int"),
        _Field("safety_count", "INVERTER_SAFETY_COUNT", "dimensionless", "int"),
        _Field("safety_reason", "INVERTER_SAFETY_REASON", "dimensionless", "int"),
    )),
    TorqueCmdFrame: ("TVC_TORQUE_CMD", (
        _Field("torque_rl_nm", "TORQUE_RL_CMD", "torque"),
        _Field("torque_rr_nm", "TORQUE_RR_CMD", "torque"),
        _Field("echo_counter", "ECHO_COUNTER", "dimensionless", "int"),
    )),
    TvStatusFrame: ("TVC_STATUS", (
        _Field("mode", "TV_MODE", "dimensionless", "int"),
        _Field("faults", "TV_FAULTS", "dimensionless", "int"),
        _Field("mz_demand_nm", "MZ_DEMAND", "torque"),
        _Field("solver_status", "SOLVER_STATUS", "dimensionless", "int"),
        _Field("solver_iterations", "SOLVER_ITER", "dimensionless", "int"),
        _Field("step_time_s", "STEP_TIME", "time"),
    )),
}

#: names of the messages tvhil needs, in ID order of the shipped DBC
MESSAGE_NAMES: Final = tuple(name for name, _ in SCHEMA.values())


def crc_signal(message: str) -> str:
    """Name of a message's E2E CRC signal."""
    return f"{message}_CRC"


def counter_signal(message: str) -> str:
    """Name of a message's E2E alive-counter signal."""
    return f"{message}_COUNTER"


# --------------------------------------------------------------------------------------------------------------
# bit-extraction plans compiled from cantools' Message/Signal objects


@dataclass(frozen=True, slots=True)
class SignalPlan:
    """Where and how one signal sits in the payload, taken from a cantools ``Signal``.

    For little-endian (Intel) signals ``shift`` is the LSB position in ``int.from_bytes(data, "little")``; for
    big-endian (Motorola) signals it is the LSB position in ``int.from_bytes(data, "big")``.
    """

    name: str
    shift: int
    length: int
    mask: int
    big_endian: bool
    signed: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str

    @classmethod
    def from_signal(cls, signal: Signal, message_length: int) -> SignalPlan:
        """Compile one cantools signal of a ``message_length``-byte message (integer signals only)."""
        if signal.is_float:
            raise ValueError(f"signal {signal.name} is an IEEE float; the fast path handles integer signals only")
        if signal.multiplexer_ids or signal.is_multiplexer:
            raise ValueError(f"signal {signal.name} is multiplexed; the fast path does not handle multiplexing")
        if signal.byte_order == "little_endian":
            shift = signal.start
            big = False
        else:
            # cantools' sequential bit number of the MSB (bit 0 = MSB of byte 0), as cantools.database.utils.start_bit
            msb = 8 * (signal.start // 8) + (7 - (signal.start % 8))
            shift = 8 * message_length - (msb + signal.length)
            big = True
        if shift < 0 or shift + signal.length > 8 * message_length:
            raise ValueError(f"signal {signal.name} does not fit in {message_length} bytes")
        return cls(
            name=signal.name, shift=shift, length=signal.length, mask=(1 << signal.length) - 1, big_endian=big,
            signed=signal.is_signed, scale=signal.scale, offset=signal.offset, minimum=signal.minimum,
            maximum=signal.maximum, unit=signal.unit or "",
        )

    def raw_range(self) -> tuple[int, int]:
        """Smallest and largest raw integer."""
        if self.signed:
            return -(1 << (self.length - 1)), (1 << (self.length - 1)) - 1
        return 0, self.mask

    def extract(self, little: int, big: int) -> int:
        """Raw integer of this signal from the payload read as little- and big-endian integers."""
        raw = ((big if self.big_endian else little) >> self.shift) & self.mask
        if self.signed and raw >> (self.length - 1):
            raw -= 1 << self.length
        return raw


def compile_plans(message: Message) -> tuple[SignalPlan, ...]:
    """Plans of every signal of a cantools message (ValueError if one cannot be compiled)."""
    return tuple(SignalPlan.from_signal(s, message.length) for s in message.signals)


def decode_raw_fast(plans: tuple[SignalPlan, ...], data: bytes) -> dict[str, float]:
    """Scaled values of every planned signal, as cantools ``decode_message(..., decode_choices=False)``."""
    little = int.from_bytes(data, "little")
    big = int.from_bytes(data, "big")
    return {p.name: p.extract(little, big) * p.scale + p.offset for p in plans}


def encode_raw_fast(plans: tuple[SignalPlan, ...], length: int, values: dict[str, float]) -> bytes:
    """Payload of scaled ``values`` (every planned signal), as cantools ``encode_message(..., strict=False)``."""
    little = 0
    big = 0
    for p in plans:
        raw = round((values[p.name] - p.offset) / p.scale) & p.mask
        if p.big_endian:
            big |= raw << p.shift
        else:
            little |= raw << p.shift
    return (little | int.from_bytes(big.to_bytes(length, "big"), "little")).to_bytes(length, "little")


_FLOAT, _BOOL, _INT = 0, 1, 2
_KIND_CODE: Final[dict[str, int]] = {"float": _FLOAT, "bool": _BOOL, "int": _INT}

# Hot-loop operands, flat tuples (tuple unpacking is much cheaper than attribute access):
#   decode: (big_endian, shift, mask, sign_bit, full_range, scale, offset, lo, hi, kind, si_per_unit, signal)
#   encode: (attr, big_endian, shift, mask, scale, offset, lo, hi, kind, unit_per_si)
# lo/hi are the DBC minimum/maximum widened by cantools' tolerance |scale| * 1e-6.
_DecOp = tuple[bool, int, int, int, int, float, float, float, float, int, float, str]
_EncOp = tuple[str, bool, int, int, float, float, float, float, int, float]


@dataclass(slots=True)
class _FieldPlan:
    attr: str
    plan: SignalPlan
    kind: Kind
    si_per_unit: float
    minimum: float
    maximum: float

    @property
    def tolerance(self) -> float:
        return abs(self.plan.scale) * 1e-6

    def dec_op(self) -> _DecOp:
        p = self.plan
        sign_bit = 1 << (p.length - 1) if p.signed else 0
        return (p.big_endian, p.shift, p.mask, sign_bit, 1 << p.length, p.scale, p.offset,
                self.minimum - self.tolerance, self.maximum + self.tolerance, _KIND_CODE[self.kind],
                self.si_per_unit, p.name)

    def enc_op(self) -> _EncOp:
        p = self.plan
        return (self.attr, p.big_endian, p.shift, p.mask, p.scale, p.offset, self.minimum - self.tolerance,
                self.maximum + self.tolerance, _KIND_CODE[self.kind], 1.0 / self.si_per_unit)


@dataclass(slots=True)
class _MessagePlan:
    name: str
    frame_id: int
    length: int
    record_type: type[Any]
    fields: tuple[_FieldPlan, ...]
    dec_ops: tuple[_DecOp, ...]
    enc_ops: tuple[_EncOp, ...]
    counter: SignalPlan
    crc_signal: str
    counter_signal: str
    data_id: int
    prefix: int
    cycle_time_ms: int
    any_big: bool
    message: Message
    #: the straight-line decoder and encoder generated from dec_ops / enc_ops (see _compile_plan_functions)
    decode_fn: Any = None
    encode_fn: Any = None


def _compile_plan_functions(plan: _MessagePlan, engineering: Any) -> None:
    """Generate ``plan.decode_fn(data) -> (record, out_of_range)`` and ``plan.encode_fn(record, counter, clip) ->
    payload``: the loop over ``dec_ops`` / ``enc_ops`` unrolled for this message, one statement per signal and no
    per-signal tuple unpacking or list building (it was a loop over the ops until issue 10). The same operations on the same constants (taken
    from the plan's ops as objects, not as text) in the same order, so the same results bit for bit; the tests
    compare both with cantools over random values and payloads."""
    env: dict[str, Any] = {"record_type": plan.record_type, "crc": crc8_register, "prefix": plan.prefix,
                           "eng": engineering, "plan": plan, "fields": plan.fields}
    src = ["def decode_fn(data):", "    little = int.from_bytes(data, 'little')"]
    if plan.any_big:
        src.append("    big = int.from_bytes(data, 'big')")
    args: list[str] = []
    for i, (be, shift, mask, sign_bit, full, scale, offset, lo, hi, kind, si, name) in enumerate(plan.dec_ops):
        env.update({f"sc{i}": scale, f"of{i}": offset, f"lo{i}": lo, f"hi{i}": hi, f"si{i}": si, f"nm{i}": name})
        src.append(f"    r{i} = ({'big' if be else 'little'} >> {shift}) & {mask}")
        if sign_bit:
            src.append(f"    if r{i} & {sign_bit}:")
            src.append(f"        r{i} -= {full}")
        src.append(f"    v{i} = r{i} * sc{i} + of{i}")
        args.append(f"v{i} * si{i}" if kind == _FLOAT else f"r{i} != 0" if kind == _BOOL else f"round(v{i})")
    src.append("    oor = ()")
    for i in range(len(plan.dec_ops)):
        src.append(f"    if not lo{i} <= v{i} <= hi{i}:")
        src.append(f"        oor += (nm{i},)")
    src.append(f"    return record_type({', '.join(args)}), oor")
    src += ["def encode_fn(record, counter, clip):", "    little = counter << 8", "    big = 0"]
    for i, (attr, be, shift, mask, scale, offset, lo, hi, kind, unit_per_si) in enumerate(plan.enc_ops):
        env.update({f"esc{i}": scale, f"eof{i}": offset, f"elo{i}": lo, f"ehi{i}": hi, f"eu{i}": unit_per_si})
        want = "float" if kind == _FLOAT else "int" if kind == _INT else "bool"
        fast = f"x * eu{i}" if kind == _FLOAT else "x" if kind == _INT else "1 if x else 0"
        src += [f"    x = record.{attr}",
                f"    if type(x) is {want}:",
                f"        v = {fast}",
                "    else:",
                f"        v = eng(plan, fields[{i}], x, clip)",
                f"    if not elo{i} <= v <= ehi{i}:",
                f"        v = eng(plan, fields[{i}], x, clip)",
                f"    {'big' if be else 'little'} |= (round((v - eof{i}) / esc{i}) & {mask}) << {shift}"]
    src += ["    if big:",
            f"        little |= int.from_bytes(big.to_bytes({plan.length}, 'big'), 'little')",
            f"    body = (little >> 8).to_bytes({plan.length - 1}, 'little')",
            "    return bytes((crc(body, prefix),)) + body"]
    exec(compile("\n".join(src), f"<tvhil.can.codec {plan.name}>", "exec"), env)
    plan.decode_fn = env["decode_fn"]
    plan.encode_fn = env["encode_fn"]


# --------------------------------------------------------------------------------------------------------------
# the codec


def load_database(dbc_path: Path | None = None, *, strict: bool = True) -> Database:
    """Parse a DBC with cantools; DbcError on failure.

    ``strict`` (default, tvhil's own DBC): overlapping or out-of-frame signals are errors. Production cars' DBCs
    (opendbc's and others) often have overlapping signals and load only with ``strict=False``.
    """
    path = Path(dbc_path) if dbc_path is not None else default_dbc_path()
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=strict)
    except FileNotFoundError:
        raise DbcError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DbcError(f"{path}: cannot read: {exc}") from None
    except UnsupportedDatabaseFormatError as exc:
        text = str(exc)
        text = text[len('DBC: "'):-1] if text.startswith('DBC: "') and text.endswith('"') else text
        raise DbcError(f"{path}: malformed DBC: {_one_line(text)}") from None
    except (CantoolsError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DbcError(f"{path}: malformed DBC: {_one_line(str(exc)) or type(exc).__name__}") from None
    if not isinstance(db, Database):
        raise DbcError(f"{path}: not a CAN database")
    return db


def default_dbc_path() -> Path:
    """The shipped ``tvhil.dbc`` (package ``tvhil.dbc``, source directory ``dbc/``)."""
    return Path(str(resources.files("tvhil.dbc") / "tvhil.dbc"))


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _message_info(m: Message) -> MessageInfo:
    data_id = _e2e_data_id(m)
    return MessageInfo(
        name=m.name, frame_id=m.frame_id, is_extended_id=m.is_extended_frame, dlc=m.length,
        senders=tuple(m.senders), receivers=tuple(sorted(m.receivers)), cycle_time_ms=m.cycle_time,
        n_signals=len(m.signals), comment=_one_line(m.comment or ""), e2e_data_id=data_id,
    )


def _e2e_data_id(m: Message) -> int | None:
    if m.dbc is None:
        return None
    attr = m.dbc.attributes.get("E2EDataId")
    if attr is None:
        return None
    try:
        return int(attr.value)
    except (TypeError, ValueError):
        return None


def read_message_info(dbc_path: Path | None = None) -> list[MessageInfo]:
    """Every message of any DBC (parsed strictly, no tvhil-specific checks), sorted by identifier."""
    db = load_database(dbc_path)
    return sorted((_message_info(m) for m in db.messages), key=lambda i: (i.is_extended_id, i.frame_id))


class Codec:
    """Encode typed records into frames and decode frames into records, per ``dbc/tvhil.dbc``.

    Args:
        dbc_path: the DBC (default: the shipped ``tvhil.dbc``).
        fast: use the compiled bit-extraction plans (default) instead of cantools' encode/decode.
        max_delta_counter: E2E receivers accept counter jumps up to this (OK_SOME_LOST above 1).
        timeout_cycles: E2E receiver timeout, in cycle times (``GenMsgCycleTime``) of each message.
        timeout_s: if given, the E2E timeout of every message, s (overrides ``timeout_cycles``).
        resync_frames: E2E receivers re-lock onto a new counter sequence after this many consecutive frames
            (:mod:`tvhil.can.e2e`).

    Attributes:
        path: the DBC file.
        db: the cantools database (reference; other modules should not need it).
        receivers: message name -> its :class:`~tvhil.can.e2e.E2EReceiver`.
        senders: message name -> its :class:`~tvhil.can.e2e.E2ESender` (used when ``encode`` gets no counter).
        unknown_ids: frames received per identifier that is not in the DBC (or is an extended identifier).
        length_errors: frames rejected per message because their length differs from the DBC's DLC.

    Raises:
        DbcError: the DBC does not parse or lacks a message, signal, attribute or layout tvhil relies on.
    """

    def __init__(
        self,
        dbc_path: Path | None = None,
        *,
        fast: bool = True,
        max_delta_counter: int = 2,
        timeout_cycles: float = 3.0,
        timeout_s: float | None = None,
        resync_frames: int = 2,
    ) -> None:
        self.path = Path(dbc_path) if dbc_path is not None else default_dbc_path()
        self.db = load_database(self.path)
        self.fast = fast
        self._by_type: dict[type[Any], _MessagePlan] = {}
        self._by_id: dict[int, _MessagePlan] = {}
        self._by_name: dict[str, _MessagePlan] = {}
        self.receivers: dict[str, E2EReceiver] = {}
        self.senders: dict[str, E2ESender] = {}
        self.unknown_ids: Counter[int] = Counter()
        self.length_errors: Counter[str] = Counter()
        self._e2e_settings: dict[str, tuple[int, int, float, int]] = {}
        data_ids: dict[int, str] = {}
        for record_type, (name, field_specs) in SCHEMA.items():
            plan = self._compile(record_type, name, field_specs)
            if plan.data_id in data_ids:
                raise DbcError(f"{self.path}: messages {data_ids[plan.data_id]} and {name} share E2EDataId "
                               f"{plan.data_id}")
            data_ids[plan.data_id] = name
            _compile_plan_functions(plan, self._engineering)
            self._by_type[record_type] = plan
            self._by_id[plan.frame_id] = plan
            self._by_name[name] = plan
            t_out = timeout_s if timeout_s is not None else timeout_cycles * plan.cycle_time_ms * 1e-3
            self._e2e_settings[name] = (plan.data_id, max_delta_counter, t_out, resync_frames)
        self.reset()

    def reset(self) -> None:
        """Forget all E2E state (every receiver back to INITIAL, every sender's counter to 0) and the counters of
        unknown identifiers and length errors: the codec as just constructed, without parsing the DBC again."""
        for name, (data_id, max_delta, t_out, resync) in self._e2e_settings.items():
            self.receivers[name] = E2EReceiver(data_id, max_delta_counter=max_delta, timeout_s=t_out,
                                               resync_frames=resync)
            self.senders[name] = E2ESender(data_id)
        self.unknown_ids.clear()
        self.length_errors.clear()

    # ---------------------------------------------------------------------------------------------- loading

    def _fail(self, text: str) -> DbcError:
        return DbcError(f"{self.path}: {text}")

    def _compile(self, record_type: type[Any], name: str, field_specs: tuple[_Field, ...]) -> _MessagePlan:
        try:
            m = self.db.get_message_by_name(name)
        except KeyError:
            raise self._fail(f"missing message {name}") from None
        if m.is_extended_frame or m.is_fd or m.length > 8:
            raise self._fail(f"message {name} must be a classical CAN frame with an 11-bit ID and DLC <= 8")
        if m.is_multiplexed() or m.is_container:
            raise self._fail(f"message {name} must not be multiplexed")
        signals = {s.name: s for s in m.signals}
        for sig_name in (crc_signal(name), counter_signal(name), *(f.signal for f in field_specs)):
            if sig_name not in signals:
                raise self._fail(f"missing signal {name}.{sig_name}")
        try:
            plans = {s.name: SignalPlan.from_signal(s, m.length) for s in m.signals}
        except ValueError as exc:
            raise self._fail(f"message {name}: {exc}") from None
        crc = plans[crc_signal(name)]
        counter = plans[counter_signal(name)]
        if crc.big_endian or crc.shift != 0 or crc.length != 8 or crc.signed or crc.scale != 1 or crc.offset != 0:
            raise self._fail(f"signal {name}.{crc.name} must be the unsigned byte 0 (start bit 0, 8 bits, Intel)")
        if (counter.big_endian or counter.shift != 8 or counter.length != 4 or counter.signed
                or counter.scale != 1 or counter.offset != 0):
            raise self._fail(f"signal {name}.{counter.name} must be the unsigned low nibble of byte 1 "
                             "(start bit 8, 4 bits, Intel)")
        data_id = _e2e_data_id(m)
        if data_id is None or not 0 < data_id <= 0xFFFF:
            raise self._fail(f"message {name} lacks a non-zero 16-bit E2EDataId attribute")
        if not m.cycle_time:
            raise self._fail(f"message {name} lacks its GenMsgCycleTime attribute")
        field_plans = []
        for spec in field_specs:
            p = plans[spec.signal]
            where = f"signal {name}.{p.name}"
            unit = UNITS.get(p.unit)
            if unit is None:
                raise self._fail(f"{where}: unknown unit {p.unit!r} (known: {', '.join(sorted(UNITS))})")
            if unit[0] != spec.quantity:
                raise self._fail(f"{where}: unit {p.unit!r} is a {unit[0]}, expected a {spec.quantity}")
            if p.minimum is None or p.maximum is None:
                raise self._fail(f"{where} lacks its minimum/maximum")
            raw_lo, raw_hi = p.raw_range()
            ends = sorted((raw_lo * p.scale + p.offset, raw_hi * p.scale + p.offset))
            tol = abs(p.scale) * 1e-6
            if p.minimum < ends[0] - tol or p.maximum > ends[1] + tol or p.minimum > p.maximum:
                raise self._fail(f"{where}: range [{p.minimum}, {p.maximum}] does not fit its {p.length}-bit "
                                 f"raw range [{ends[0]:g}, {ends[1]:g}]")
            field_plans.append(_FieldPlan(
                attr=spec.attr, plan=p, kind=spec.kind, si_per_unit=unit[1], minimum=p.minimum, maximum=p.maximum,
            ))
        covered = {crc.name, counter.name, *(f.signal for f in field_specs)}
        extra = sorted(set(signals) - covered)
        if extra:
            raise self._fail(f"message {name} has signals tvhil does not map: {', '.join(extra)}")
        return _MessagePlan(
            name=name, frame_id=m.frame_id, length=m.length, record_type=record_type, fields=tuple(field_plans),
            dec_ops=tuple(f.dec_op() for f in field_plans), enc_ops=tuple(f.enc_op() for f in field_plans),
            counter=counter, crc_signal=crc.name, counter_signal=counter.name, data_id=data_id,
            prefix=data_id_prefix(data_id), cycle_time_ms=int(m.cycle_time),
            any_big=any(f.plan.big_endian for f in field_plans), message=m,
        )

    # ---------------------------------------------------------------------------------------------- facts

    def message_info(self) -> list[MessageInfo]:
        """Every message of the DBC (including any tvhil does not use), sorted by identifier."""
        return sorted((_message_info(m) for m in self.db.messages), key=lambda i: (i.is_extended_id, i.frame_id))

    def frame_id(self, message: str | type[Any]) -> int:
        """CAN identifier of a message, by DBC name or record type."""
        plan = self._by_name.get(message) if isinstance(message, str) else self._by_type.get(message)
        if plan is None:
            raise CodecError(f"no tvhil message {message!r}")
        return plan.frame_id

    def si_limits(self, record_type: type[Any], attr: str) -> tuple[float, float, float]:
        """The DBC minimum, maximum and resolution (scale) of the signal behind field ``attr`` of ``record_type``,
        in SI units (e.g. ``si_limits(SpeedFrame, "vx_mps")``: VEH_SPEED.VEHICLE_SPEED's [0, 327] km/h in steps of
        0.01 km/h, in m/s)."""
        plan = self._by_type.get(record_type)
        fp = next((f for f in plan.fields if f.attr == attr), None) if plan is not None else None
        if fp is None:
            raise CodecError(f"no tvhil field {getattr(record_type, '__name__', record_type)}.{attr}")
        k = fp.si_per_unit
        return fp.minimum * k, fp.maximum * k, abs(fp.plan.scale) * k

    def name_of(self, arbitration_id: int) -> str | None:
        """DBC message name of an identifier (None when not a tvhil message)."""
        plan = self._by_id.get(arbitration_id)
        return None if plan is None else plan.name

    def reprotect(self, name: str, data: bytes, counter: int | None = None) -> bytes:
        """``data`` with the alive counter replaced (if given) and the E2E CRC recomputed (fault injection)."""
        plan = self._by_name[name]
        buf = bytearray(data)
        if counter is None:
            counter = buf[1] & 0x0F
        protect(buf, plan.data_id, counter % COUNTER_MODULO)
        return bytes(buf)

    def out_of_range_payload(self, name: str, data: bytes) -> bytes:
        """``data`` with its first physical signal set to the raw extreme beyond the DBC maximum (or minimum) and a
        valid CRC: a frame that passes E2E but carries an implausible value (fault injection)."""
        plan = self._by_name[name]
        for fp in plan.fields:
            sp = fp.plan
            lo_raw, hi_raw = sp.raw_range()
            for raw in (hi_raw, lo_raw):
                value = raw * sp.scale + sp.offset
                if (sp.maximum is not None and value > sp.maximum) or (sp.minimum is not None and value < sp.minimum):
                    as_int = int.from_bytes(data, "big" if sp.big_endian else "little")
                    as_int &= ~(sp.mask << sp.shift)
                    as_int |= (raw & sp.mask) << sp.shift
                    out = as_int.to_bytes(len(data), "big" if sp.big_endian else "little")
                    return self.reprotect(name, out)
        raise CodecError(f"{name}: no signal can carry a value outside its DBC range")

    def message_name(self, record_type: type[Any]) -> str:
        """DBC message name of a record type."""
        return self._by_type[record_type].name

    def check_timeouts(self, now_s: float) -> dict[str, E2EStatus]:
        """Run every receiver's timeout check at ``now_s`` (s); message name -> status."""
        return {name: rx.check(now_s) for name, rx in self.receivers.items()}

    def e2e_counts(self) -> dict[str, dict[str, int]]:
        """message name -> E2E status name -> frames (telemetry / reports)."""
        return {name: {s.name: n for s, n in rx.counts.items()} for name, rx in self.receivers.items()}

    # ---------------------------------------------------------------------------------------------- encode

    def encode(self, record: Record, counter: int | None = None, *, clip: bool = False) -> tuple[int, bytes]:
        """Frame of ``record``: (arbitration_id, payload) with the alive counter and the E2E CRC written.

        Args:
            record: one of the record types, SI units.
            counter: alive counter 0..14; None takes the next one from this codec's sender of that message.
            clip: clip out-of-range values to the DBC minimum/maximum (sensors) instead of raising.

        Raises:
            CodecError: unknown record type, counter outside 0..14, a non-finite value, or (``clip=False``) a
                value outside the DBC range; the message names the signal, value and range.
        """
        plan = self._by_type.get(type(record))
        if plan is None:
            raise CodecError(f"cannot encode {type(record).__name__}: not a tvhil record")
        if counter is None:
            counter = self.senders[plan.name].next_counter()
        elif not 0 <= counter < COUNTER_MODULO:
            raise CodecError(f"{plan.name}: alive counter {counter} outside 0..{COUNTER_MODULO - 1}")
        if self.fast:
            return plan.frame_id, plan.encode_fn(record, counter, clip)
        return plan.frame_id, self._encode_cantools(plan, record, counter, clip)

    @staticmethod
    def _engineering(plan: _MessagePlan, fp: _FieldPlan, x: Any, clip: bool) -> float:
        """Engineering value of one record field, range-checked (CodecError) or clipped to the DBC range."""
        p = fp.plan
        where = f"{plan.name}.{p.name}"
        if fp.kind == "float":
            try:
                v = float(x) * (1.0 / fp.si_per_unit)
            except (TypeError, ValueError):
                raise CodecError(f"{where}: {fp.attr}={x!r} is not a number") from None
            if not math.isfinite(v):
                raise CodecError(f"{where}: {fp.attr}={x!r} is not finite")
        elif fp.kind == "bool":
            v = 1.0 if x else 0.0
        else:
            try:
                v = float(operator.index(x))
            except TypeError:
                raise CodecError(f"{where}: {fp.attr}={x!r} is not an integer") from None
        tol = fp.tolerance
        if fp.minimum - tol <= v <= fp.maximum + tol:
            return v
        if not clip:
            raise CodecError(f"{where} = {v:g} {p.unit} ({fp.attr}={x!r}) outside the DBC range "
                             f"[{fp.minimum:g}, {fp.maximum:g}] {p.unit}")
        return fp.minimum if v < fp.minimum else fp.maximum

    def _encode_cantools(self, plan: _MessagePlan, record: Record, counter: int, clip: bool) -> bytes:
        values: dict[str, float] = {
            fp.plan.name: self._engineering(plan, fp, getattr(record, fp.attr), clip) for fp in plan.fields
        }
        values[plan.crc_signal] = 0
        values[plan.counter_signal] = counter
        try:
            data = bytearray(self.db.encode_message(plan.frame_id, values, strict=True))
        except EncodeError as exc:
            raise CodecError(f"{plan.name}: {_one_line(str(exc))}") from None
        data[0] = crc8_register(memoryview(data)[1:], plan.prefix)
        return bytes(data)

    # ---------------------------------------------------------------------------------------------- decode

    def decode(
        self, arbitration_id: int, data: bytes, t_s: float = 0.0, *, is_extended_id: bool = False,
    ) -> DecodedFrame | None:
        """Check and decode one received frame.

        Args:
            arbitration_id: CAN identifier.
            data: payload.
            t_s: receive time stamp, s (drives the E2E timeout/resynchronisation).
            is_extended_id: the frame has a 29-bit identifier (tvhil's frames are all 11-bit).

        Returns:
            None for an identifier not in the DBC (counted in ``unknown_ids``) or a payload whose length is not
            the DBC's DLC (counted in ``length_errors``); otherwise the :class:`DecodedFrame` with its E2E status
            (its ``record`` is None when the CRC failed). A frame with a value out of the DBC range
            (``out_of_range`` not empty) is refused: it leaves its receiver's E2E state as it was.
        """
        plan = None if is_extended_id else self._by_id.get(arbitration_id)
        if plan is None:
            self.unknown_ids[arbitration_id] += 1
            return None
        if len(data) != plan.length:
            self.length_errors[plan.name] += 1
            return None
        status = self.receivers[plan.name].receive(data, t_s)
        counter = data[1] & 0x0F
        if status is E2EStatus.WRONG_CRC:
            return DecodedFrame(plan.name, plan.frame_id, None, counter, status, t_s)
        if self.fast:
            record, oor = plan.decode_fn(data)
        else:
            record, oor = self._decode_cantools(plan, data)
        if oor:
            self.receivers[plan.name].revoke()
        return DecodedFrame(plan.name, plan.frame_id, record, counter, status, t_s, oor)

    def reject(self, frame: DecodedFrame) -> None:
        """The consumer refuses ``frame``, the last one :meth:`decode` returned for its message, for its content
        (an implausible command): its E2E receiver forgets it, so the next genuine frame is judged against the state
        from before it (:meth:`tvhil.can.e2e.E2EReceiver.revoke`)."""
        self.receivers[frame.name].revoke()

    def _decode_cantools(self, plan: _MessagePlan, data: bytes) -> tuple[Record, tuple[str, ...]]:
        try:
            values = self.db.decode_message(plan.frame_id, data, decode_choices=False)
        except DecodeError as exc:  # pragma: no cover - length is checked before
            raise CodecError(f"{plan.name}: {_one_line(str(exc))}") from None
        assert isinstance(values, dict)
        args: list[Any] = []
        oor: tuple[str, ...] = ()
        for fp in plan.fields:
            v = float(values[fp.plan.name])  # type: ignore[arg-type]
            if not fp.minimum - fp.tolerance <= v <= fp.maximum + fp.tolerance:
                oor += (fp.plan.name,)
            if fp.kind == "float":
                args.append(v * fp.si_per_unit)
            elif fp.kind == "bool":
                args.append(v != 0)
            else:
                args.append(round(v))
        return plan.record_type(*args), oor


# --------------------------------------------------------------------------------------------------------------
# another car's DBC (tvhil replay / tvhil run --map): decode chosen signals of chosen messages


@dataclass(frozen=True, slots=True)
class ForeignSignalInfo:
    """DBC facts about one signal of a foreign DBC (no cantools types).

    Attributes:
        name: signal name.
        unit: the DBC's unit text (often empty or unreliable in reverse-engineered DBCs).
        scale: physical value per raw count (one LSB), in ``unit``.
        offset: physical value of raw 0, in ``unit``.
        length: bits.
        fast: the compiled bit-extraction path handles it (integer, not multiplexed).
    """

    name: str
    unit: str
    scale: float
    offset: float
    length: int
    fast: bool


class MessageDecoder:
    """Decodes the chosen signals of one foreign message into physical values (scale and offset applied, the DBC's
    units), in the order asked for.

    Integer, non-multiplexed signals use the compiled plans of :class:`SignalPlan` (the same extraction our
    :class:`Codec` uses, checked against cantools in the tests); a message with any other requested signal (IEEE
    float, multiplexed) goes through cantools' ``decode_message`` and yields NaN for a signal absent from a frame.

    Attributes:
        name: DBC message name.
        frame_id: CAN identifier.
        is_extended_id: 29-bit identifier.
        length: the DBC's length, bytes. :meth:`decode` needs at least that many; extra bytes are ignored.
        signals: the decoded signals, in order.
        fast: the compiled path is used.
    """

    __slots__ = ("name", "frame_id", "is_extended_id", "length", "signals", "fast", "_ops", "_little", "_big", "_db")

    def __init__(self, db: Database, message: Message, signals: tuple[str, ...]) -> None:
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended_id: bool = bool(message.is_extended_frame)
        self.length: int = int(message.length)
        self.signals = signals
        self._db = db
        by_name = {s.name: s for s in message.signals}
        ops: list[tuple[bool, int, int, int, int, float, float]] = []
        fast = True
        for name in signals:
            try:
                p = SignalPlan.from_signal(by_name[name], self.length)
            except ValueError:
                fast = False
                break
            sign_bit = 1 << (p.length - 1) if p.signed else 0
            ops.append((p.big_endian, p.shift, p.mask, sign_bit, 1 << p.length, float(p.scale), float(p.offset)))
        self.fast = fast
        self._ops = tuple(ops)
        self._little = any(not op[0] for op in ops)
        self._big = any(op[0] for op in ops)

    def decode(self, data: bytes) -> list[float]:
        """Physical values of the chosen signals of one payload of at least :attr:`length` bytes."""
        if len(data) != self.length:
            data = data[: self.length]
        if not self.fast:
            return self._decode_cantools(data)
        little = int.from_bytes(data, "little") if self._little else 0
        big = int.from_bytes(data, "big") if self._big else 0
        out: list[float] = []
        for be, shift, mask, sign_bit, full, scale, offset in self._ops:
            raw = ((big if be else little) >> shift) & mask
            if raw & sign_bit:
                raw -= full
            out.append(raw * scale + offset)
        return out

    def _decode_cantools(self, data: bytes) -> list[float]:
        try:
            values = self._db.decode_message(self.frame_id, data, decode_choices=False)
        except (DecodeError, ValueError, KeyError, IndexError) as exc:
            raise CodecError(f"{self.name}: {_one_line(str(exc))}") from None
        assert isinstance(values, dict)
        return [float(values[s]) if s in values else math.nan for s in self.signals]  # type: ignore[arg-type]


class ForeignDecoder:
    """Another car's DBC, parsed by cantools (non-strict), for decoding a production car's traffic.

    Our :class:`Codec` is untouched by this: it stays the one codec of tvhil's own frames. The foreign DBC is only
    read; only the messages and signals that a signal map asks for are compiled (:meth:`decoder`), so a frame of any
    other identifier is skipped by a dictionary look-up before anything is decoded.

    Args:
        dbc_path: the DBC (``.dbc``; cantools' other formats ``.kcd``, ``.sym``, ``.arxml`` by suffix).
        strict: cantools' strict mode (overlapping signals are errors); off by default, as opendbc's DBCs need.

    Raises:
        DbcError: the file is missing or does not parse (one line naming the file).
    """

    def __init__(self, dbc_path: Path, *, strict: bool = False) -> None:
        self.path = Path(dbc_path)
        if self.path.suffix.lower() in ("", ".dbc"):
            self.db = load_database(self.path, strict=strict)
        else:
            self.db = _load_any_database(self.path, strict)
        self._by_name: dict[str, Message] = {m.name: m for m in self.db.messages}
        self._by_id: dict[tuple[int, bool], Message] = {
            (m.frame_id, bool(m.is_extended_frame)): m for m in self.db.messages
        }

    def message_names(self) -> list[str]:
        """Every message name in the DBC, sorted."""
        return sorted(self._by_name)

    def message_info(self, name: str) -> MessageInfo:
        """Facts about the message ``name`` (KeyError when absent)."""
        return _message_info(self._by_name[name])

    def find_message(self, ref: str | int, is_extended_id: bool = False) -> str | None:
        """The name of the message called ``ref`` (a name) or with identifier ``ref`` (an integer); None if absent."""
        if isinstance(ref, int):
            m = self._by_id.get((ref, is_extended_id))
            return None if m is None else str(m.name)
        return ref if ref in self._by_name else None

    def signals(self, message: str) -> list[ForeignSignalInfo]:
        """The signals of ``message``, in DBC order."""
        m = self._by_name[message]
        out = []
        for s in m.signals:
            try:
                SignalPlan.from_signal(s, m.length)
                fast = True
            except ValueError:
                fast = False
            out.append(ForeignSignalInfo(s.name, s.unit or "", float(s.scale), float(s.offset), int(s.length), fast))
        return out

    def decoder(self, message: str, signals: tuple[str, ...]) -> MessageDecoder:
        """A :class:`MessageDecoder` for ``signals`` of ``message`` (names checked by the caller)."""
        return MessageDecoder(self.db, self._by_name[message], signals)

    def cantools_decode(self, frame_id: int, data: bytes) -> dict[str, float]:
        """Every signal of one frame through cantools ``decode_message`` alone (the reference, for tests and the
        benchmark). Raises :class:`CodecError` when cantools cannot decode it."""
        try:
            values = self.db.decode_message(frame_id, data, decode_choices=False)
        except (DecodeError, ValueError, KeyError, IndexError) as exc:
            raise CodecError(f"0x{frame_id:X}: {_one_line(str(exc))}") from None
        assert isinstance(values, dict)
        return values  # type: ignore[return-value]

    def cantools_decoder(self) -> Any:
        """cantools' own bound ``decode_message`` (the side-by-side benchmark calls it directly)."""
        return self.db.decode_message


def _load_any_database(path: Path, strict: bool) -> Database:
    """A non-DBC database format that cantools reads (by suffix); DbcError on failure."""
    try:
        db = cantools.database.load_file(str(path), strict=strict)
    except FileNotFoundError:
        raise DbcError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DbcError(f"{path}: cannot read: {exc}") from None
    except (CantoolsError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DbcError(f"{path}: malformed database: {_one_line(str(exc)) or type(exc).__name__}") from None
    if not isinstance(db, Database):
        raise DbcError(f"{path}: not a CAN database")
    return db
