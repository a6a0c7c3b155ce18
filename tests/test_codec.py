"""Codec: records <-> frames, against cantools as the reference."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Any

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tvhil.can.codec import (
    MESSAGE_NAMES,
    SCHEMA,
    UNITS,
    Codec,
    DecodedFrame,
    DriverFrame,
    ImuFrame,
    SignalPlan,
    SteeringFrame,
    TorqueCmdFrame,
    TvStatusFrame,
    WheelSpeedsFrame,
    compile_plans,
    decode_raw_fast,
    default_dbc_path,
    encode_raw_fast,
    load_database,
)
from tvhil.can.e2e import E2EStatus, protect
from tvhil.lab.bench.codec import benchmark_codec, sample_record
from tvhil.errors import CodecError, DbcError
from tvhil.signals import Mode

DB = load_database()  # cantools, strict
RECORD_TYPES = list(SCHEMA)


# ------------------------------------------------------------------------------------------------------ helpers

def _field_specs(record_type: type[Any]) -> list[tuple[str, Any, str, float, float, float]]:
    """(attr, kind, signal, SI minimum, SI maximum, SI half LSB) of every field, from the DBC."""
    name, specs = SCHEMA[record_type]
    msg = DB.get_message_by_name(name)
    out = []
    for spec in specs:
        sig = msg.get_signal_by_name(spec.signal)
        si = UNITS[sig.unit or ""][1]
        out.append((spec.attr, spec.kind, spec.signal, sig.minimum * si, sig.maximum * si, abs(sig.scale) * si / 2))
    return out


def _neutral(kind: str, lo: float, hi: float) -> Any:
    if kind == "bool":
        return False
    value = min(max(0.0, lo), hi)
    return int(value) if kind == "int" else value


def _limit(kind: str, value: float) -> Any:
    if kind == "bool":
        return bool(value)
    return int(round(value)) if kind == "int" else value


def _assert_close(record_type: type[Any], sent: Any, got: Any) -> None:
    assert type(got) is record_type
    for attr, kind, signal, _, _, half_lsb in _field_specs(record_type):
        a, b = getattr(sent, attr), getattr(got, attr)
        if kind == "float":
            assert abs(a - b) <= half_lsb * (1 + 1e-9) + 1e-12, (signal, a, b)
        else:
            assert a == b, (signal, a, b)
            assert type(b) is (bool if kind == "bool" else int)


def _records_at_limits() -> list[Any]:
    """For every message and field: the field at its DBC minimum, maximum and zero, the others neutral."""
    out = []
    for rt in RECORD_TYPES:
        specs = _field_specs(rt)
        base = {attr: _neutral(kind, lo, hi) for attr, kind, _, lo, hi, _ in specs}
        for attr, kind, _, lo, hi, _ in specs:
            for value in {lo, hi, min(max(0.0, lo), hi)}:
                out.append(rt(**{**base, attr: _limit(kind, value)}))
    return out


def _record_strategy(record_type: type[Any]) -> st.SearchStrategy[Any]:
    parts: dict[str, st.SearchStrategy[Any]] = {}
    for attr, kind, _, lo, hi, _ in _field_specs(record_type):
        if kind == "bool":
            parts[attr] = st.booleans()
        elif kind == "int":
            parts[attr] = st.integers(int(lo), int(hi))
        else:
            parts[attr] = st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    return st.builds(record_type, **parts)


ANY_RECORD = st.one_of(*[_record_strategy(rt) for rt in RECORD_TYPES])


def _dbc_variant(tmp_path: Path, old: str, new: str) -> Path:
    text = default_dbc_path().read_text(encoding="cp1252")
    assert old in text, old
    path = tmp_path / "variant.dbc"
    path.write_text(text.replace(old, new), encoding="cp1252")
    return path


# ------------------------------------------------------------------------------------------------------ loading

def test_codec_loads_every_message() -> None:
    codec = Codec()
    assert {i.name for i in codec.message_info()} == set(MESSAGE_NAMES)
    assert codec.frame_id("TVC_TORQUE_CMD") == 0x0A0
    assert codec.frame_id(ImuFrame) == 0x150
    assert codec.message_name(SteeringFrame) == "VEH_STEERING"
    assert codec.receivers["VEH_IMU"].timeout_s == pytest.approx(0.03)   # 3 x GenMsgCycleTime 10 ms
    assert codec.receivers["VEH_IMU"].data_id == 0x4150


@pytest.mark.parametrize(("old", "new", "message"), [
    ("BO_ 336 VEH_IMU:", "BO_ 336 VEH_IMX:", "missing message VEH_IMU"),
    (" SG_ YAW_RATE :", " SG_ YAW_RATX :", "missing signal VEH_IMU.YAW_RATE"),
    ('BA_ "E2EDataId" BO_ 336 16720;', "", "VEH_IMU lacks a non-zero 16-bit E2EDataId"),
    ('BA_ "E2EDataId" BO_ 336 16720;', 'BA_ "E2EDataId" BO_ 336 16704;', "share E2EDataId 16704"),
    ('[-300|300] "deg/s"', '[-300|300] "furlong"', "unknown unit 'furlong'"),
    ('[-780|780] "deg"', '[-780|780] "km/h"', "unit 'km/h' is a speed, expected a angle"),
    ("STEER_WHEEL_ANGLE : 12|16@1- (0.1,0) [-780|780]", "STEER_WHEEL_ANGLE : 12|16@1- (0.01,0) [-780|780]",
     "does not fit its 16-bit raw range"),
    (" SG_ VEH_IMU_COUNTER : 8|4@1+", " SG_ VEH_IMU_COUNTER : 52|4@1+", "low nibble of byte 1"),
    ("BO_ 336 VEH_IMU: 7 VEHICLE", "BO_ 336 VEH_IMU: 7 VEHICLE\n SG_ SPARE : 52|4@1+ (1,0) [0|15] \"-\" TVC",
     "signals tvhil does not map: SPARE"),
    ('BA_ "GenMsgCycleTime" BO_ 336 10;', 'BA_ "GenMsgCycleTime" BO_ 336 0;', "lacks its GenMsgCycleTime"),
    ("VERSION", "GARBAGE\nVERSION", "malformed DBC: Invalid syntax at line 1"),
    ("ACCEL_Y : 40|12@1-", "ACCEL_Y : 36|12@1-", "malformed DBC: The signals"),
])
def test_bad_dbc_is_one_line_dbc_error(tmp_path: Path, old: str, new: str, message: str) -> None:
    path = _dbc_variant(tmp_path, old, new)
    with pytest.raises(DbcError) as info:
        Codec(path)
    text = str(info.value)
    assert message in text
    assert text.startswith(str(path))
    assert "\n" not in text


def test_missing_dbc_file(tmp_path: Path) -> None:
    with pytest.raises(DbcError, match="no such file"):
        Codec(tmp_path / "nope.dbc")


# ------------------------------------------------------------------------------------------------------ encode/decode

@pytest.mark.parametrize("fast", [True, False], ids=["fast", "cantools"])
def test_round_trip_at_signal_limits(fast: bool) -> None:
    codec = Codec(fast=fast)
    reference = Codec(fast=not fast)
    for i, record in enumerate(_records_at_limits()):
        frame_id, data = codec.encode(record, i % 15)
        assert (frame_id, data) == reference.encode(record, i % 15)
        decoded = codec.decode(frame_id, data)
        assert decoded is not None
        assert decoded.status.is_usable and decoded.out_of_range == ()
        _assert_close(type(record), record, decoded.record)


#: one codec of each kind for the property tests, reset per example (parsing the DBC takes ~30 ms)
_FAST, _REF = Codec(fast=True), Codec(fast=False)


def _fresh() -> tuple[Codec, Codec]:
    _FAST.reset()
    _REF.reset()
    return _FAST, _REF


def test_reset_is_a_fresh_codec() -> None:
    used = Codec()
    rec = used.decode(*used.encode(ImuFrame(0.1, 0.2, 0.3), 3), 0.0)
    assert rec is not None and rec.status is E2EStatus.INITIAL
    used.decode(0x7FF, b"\x00", 0.0)                      # an unknown identifier
    used.reset()
    fresh = Codec()
    assert not used.unknown_ids and used.receivers.keys() == fresh.receivers.keys()
    for codec in (used, fresh):  # the same counter again is INITIAL for both, not REPEATED
        d = codec.decode(*codec.encode(ImuFrame(0.1, 0.2, 0.3), 3), 0.0)
        assert d is not None and d.status is E2EStatus.INITIAL
    assert used.encode(ImuFrame(0.1, 0.2, 0.3)) == fresh.encode(ImuFrame(0.1, 0.2, 0.3))  # sender counters


@settings(max_examples=400, deadline=None)
@given(ANY_RECORD, st.integers(0, 14))
def test_round_trip_random_values_and_fast_equals_cantools(record: Any, counter: int) -> None:
    fast, ref = _fresh()
    frame_id, data = fast.encode(record, counter)
    assert ref.encode(record, counter) == (frame_id, data)
    # cantools' own decode of our bytes is within half an LSB of what was sent
    msg = DB.get_message_by_frame_id(frame_id)
    values = DB.decode_message(frame_id, data, decode_choices=False)
    assert values[f"{msg.name}_COUNTER"] == counter
    for decoded in (fast.decode(frame_id, data), ref.decode(frame_id, data)):
        assert decoded is not None and decoded.counter == counter
        assert decoded.status is E2EStatus.INITIAL
        _assert_close(type(record), record, decoded.record)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MESSAGE_NAMES), st.data())
def test_fast_decode_equals_cantools_on_random_payloads(name: str, data: st.DataObject) -> None:
    msg = DB.get_message_by_name(name)
    payload = bytearray(data.draw(st.binary(min_size=msg.length, max_size=msg.length)))
    assert decode_raw_fast(compile_plans(msg), bytes(payload)) == DB.decode_message(
        msg.frame_id, bytes(payload), decode_choices=False)
    # the whole codec, fast vs cantools, on the same frame made E2E-valid
    protect(payload, msg.dbc.attributes["E2EDataId"].value, data.draw(st.integers(0, 14)))
    fast, ref = _fresh()
    a = fast.decode(msg.frame_id, bytes(payload), 1.0)
    b = ref.decode(msg.frame_id, bytes(payload), 1.0)
    assert a == b and a is not None and a.record is not None


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MESSAGE_NAMES), st.data())
def test_fast_raw_encode_equals_cantools(name: str, data: st.DataObject) -> None:
    msg = DB.get_message_by_name(name)
    values = {s.name: data.draw(st.integers(*SignalPlan.from_signal(s, msg.length).raw_range())) * s.scale + s.offset
              for s in msg.signals}
    assert encode_raw_fast(compile_plans(msg), msg.length, values) == DB.encode_message(
        msg.frame_id, values, strict=False)


MOTOROLA_DBC = """VERSION ""
BU_: A
BO_ 100 MIX: 8 A
 SG_ BE1 : 7|12@0- (0.5,-3) [-1027|1020.5] "" A
 SG_ LE1 : 8|4@1+ (1,0) [0|15] "" A
 SG_ BE2 : 23|16@0+ (0.01,2) [2|657.35] "" A
 SG_ LE2 : 32|13@1- (1,0) [-4096|4095] "" A
 SG_ LE3 : 45|3@1+ (1,0) [0|7] "" A
 SG_ BE3 : 50|9@0+ (1,0) [0|511] "" A
 SG_ LE4 : 51|5@1- (2,1) [-31|31] "" A
"""


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=8, max_size=8), st.data())
def test_plans_handle_motorola_signals_like_cantools(payload: bytes, data: st.DataObject) -> None:
    db = cantools.database.load_string(MOTOROLA_DBC, database_format="dbc", strict=True)
    msg = db.get_message_by_name("MIX")
    plans = compile_plans(msg)
    assert decode_raw_fast(plans, payload) == db.decode_message(100, payload, decode_choices=False)
    values = {p.name: data.draw(st.integers(*p.raw_range())) * p.scale + p.offset for p in plans}
    assert encode_raw_fast(plans, 8, values) == db.encode_message(100, values, strict=False)


def test_units_follow_the_dbc() -> None:
    codec = Codec()
    _, data = codec.encode(SteeringFrame(math.radians(90.0), math.radians(-100.0)), 0)
    values = DB.decode_message(0x110, data)
    assert values["STEER_WHEEL_ANGLE"] == pytest.approx(90.0)
    assert values["STEER_WHEEL_RATE"] == pytest.approx(-100.0)
    _, data = codec.encode(WheelSpeedsFrame(10.0, 20.0, 30.0, 40.0), 0)
    assert DB.decode_message(0x130, data)["WHEEL_SPEED_RR"] == pytest.approx(144.0)
    _, data = codec.encode(TvStatusFrame(Mode.ACTIVE, 0b100001, -250.0, 3, 17, 1.234e-3), 0)
    values = DB.decode_message(0x300, data)
    assert str(values["TV_MODE"]) == "ACTIVE" and values["SOLVER_STATUS"] == "INFEASIBLE"
    assert values["STEP_TIME"] == 1234 and values["TV_FAULTS"] == 0b100001


def test_numpy_and_int_inputs_encode_like_floats() -> None:
    codec = Codec()
    a = codec.encode(ImuFrame(0.25, -1.5, 3.0), 1)
    assert codec.encode(ImuFrame(np.float64(0.25), np.float32(-1.5), 3), 1) == a  # type: ignore[arg-type]
    assert codec.encode(DriverFrame(800, np.bool_(True)), 1) == codec.encode(DriverFrame(800.0, True), 1)  # type: ignore[arg-type]


@pytest.mark.parametrize("fast", [True, False], ids=["fast", "cantools"])
def test_out_of_range_raises_or_clips(fast: bool) -> None:
    codec = Codec(fast=fast)
    with pytest.raises(CodecError) as info:
        codec.encode(SteeringFrame(math.radians(800.0), 0.0), 0)
    text = str(info.value)
    assert "VEH_STEERING.STEER_WHEEL_ANGLE = 800 deg" in text and "[-780, 780]" in text
    _, data = codec.encode(SteeringFrame(math.radians(800.0), math.radians(-5000.0)), 0, clip=True)
    values = DB.decode_message(0x110, data)
    assert values["STEER_WHEEL_ANGLE"] == pytest.approx(780.0) and values["STEER_WHEEL_RATE"] == -2000
    with pytest.raises(CodecError, match="TORQUE_CMD.ECHO_COUNTER"):
        codec.encode(TorqueCmdFrame(0.0, 0.0, 15), 0)
    with pytest.raises(CodecError, match="not an integer"):
        codec.encode(TorqueCmdFrame(0.0, 0.0, 2.5), 0)  # type: ignore[arg-type]
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(CodecError, match="not finite"):
            codec.encode(ImuFrame(bad, 0.0, 0.0), 0, clip=True)


def test_counter_validation_and_sender() -> None:
    codec = Codec()
    with pytest.raises(CodecError, match="alive counter 15"):
        codec.encode(ImuFrame(0.0, 0.0, 0.0), 15)
    with pytest.raises(CodecError, match="not a tvhil record"):
        codec.encode(object(), 0)  # type: ignore[arg-type]
    counters = [codec.encode(ImuFrame(0.0, 0.0, 0.0))[1][1] & 0x0F for _ in range(16)]
    assert counters == [*range(15), 0]
    assert codec.encode(SteeringFrame(0.0, 0.0))[1][1] & 0x0F == 0  # one sender per message


def test_e2e_statuses_through_the_codec() -> None:
    tx, rx = Codec(), Codec()
    frames = [tx.encode(ImuFrame(0.1, 0.2, 0.3)) for _ in range(6)]
    statuses = []
    for i in (0, 1, 1, 3, 5):
        decoded = rx.decode(*frames[i], t_s=0.01 * i)
        assert decoded is not None
        statuses.append(decoded.status)
    assert statuses == [E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.REPEATED, E2EStatus.OK_SOME_LOST,
                        E2EStatus.OK_SOME_LOST]
    frame_id, data = frames[5]
    corrupt = bytes([data[0], data[1], data[2] ^ 0x40, *data[3:]])
    decoded = rx.decode(frame_id, corrupt, 0.06)
    assert decoded == DecodedFrame("VEH_IMU", 0x150, None, 5, E2EStatus.WRONG_CRC, 0.06)
    assert rx.check_timeouts(0.2)["VEH_IMU"] is E2EStatus.NO_NEW_DATA
    counts = rx.e2e_counts()["VEH_IMU"]
    assert counts["OK"] == 1 and counts["WRONG_CRC"] == 1 and counts["NO_NEW_DATA"] == 1


def test_wrong_length_and_unknown_ids_are_counted() -> None:
    codec = Codec()
    frame_id, data = codec.encode(ImuFrame(0.0, 0.0, 0.0), 0)
    assert codec.decode(frame_id, data[:-1]) is None
    assert codec.decode(frame_id, data + b"\x00") is None
    assert codec.length_errors == {"VEH_IMU": 2}
    assert codec.decode(0x7FF, data) is None
    assert codec.decode(0x7FF, b"") is None
    assert codec.decode(frame_id, data, is_extended_id=True) is None
    assert codec.unknown_ids == {0x7FF: 2, frame_id: 1}
    assert codec.receivers["VEH_IMU"].counts[E2EStatus.INITIAL] == 0  # rejected frames never reach E2E
    decoded = codec.decode(frame_id, data)
    assert decoded is not None and decoded.status is E2EStatus.INITIAL


def test_decoded_values_outside_the_dbc_range_are_flagged() -> None:
    msg = DB.get_message_by_name("VEH_STEERING")
    payload = bytearray(DB.encode_message(msg.frame_id, {
        "VEH_STEERING_CRC": 0, "VEH_STEERING_COUNTER": 0, "STEER_WHEEL_ANGLE": 780.1, "STEER_WHEEL_RATE": 0,
    }, strict=False))
    protect(payload, 0x4110, 0)
    for fast in (True, False):
        decoded = Codec(fast=fast).decode(msg.frame_id, bytes(payload))
        assert decoded is not None and decoded.out_of_range == ("STEER_WHEEL_ANGLE",)
        assert isinstance(decoded.record, SteeringFrame)
        assert decoded.record.steer_wheel_rad == pytest.approx(math.radians(780.1))


@pytest.mark.parametrize("fast", [True, False])
def test_refused_frames_leave_the_e2e_state(fast: bool) -> None:
    """Issue 19 item 5: a forged frame with a valid CRC and the next counter, out of range (refused by the codec)
    or in range but refused by the consumer (Codec.reject), does not move the E2E state: the genuine frame with
    that counter, right after it, is OK, not REPEATED."""
    tx, rx = Codec(fast=fast), Codec(fast=fast)
    cmd = TorqueCmdFrame(100.0, 120.0, 3)
    fid, data = tx.encode(cmd, 0)
    assert rx.decode(fid, data, 0.0).status is E2EStatus.INITIAL  # type: ignore[union-attr]
    for k in range(1, 5):
        genuine = tx.encode(cmd, k)[1]
        oor = tx.out_of_range_payload("TVC_TORQUE_CMD", genuine)
        d = rx.decode(fid, oor, 0.01 * k)
        assert d is not None and d.status is E2EStatus.OK and d.out_of_range == ("TORQUE_RL_CMD",)
        forged = rx.decode(fid, tx.encode(TorqueCmdFrame(1400.0, -900.0, 3), k)[1], 0.01 * k)
        assert forged is not None and forged.status is E2EStatus.OK and forged.out_of_range == ()
        rx.reject(forged)
        d = rx.decode(fid, genuine, 0.01 * k + 0.001)
        assert d is not None and d.status is E2EStatus.OK, k
    assert rx.receivers["TVC_TORQUE_CMD"].revoked == 8


def test_benchmark_reports_every_message() -> None:
    result = benchmark_codec(n=20)
    assert set(result) == {*MESSAGE_NAMES, "mean"}
    keys = {"encode_fast_us", "encode_cantools_us", "cantools_encode_message_us", "decode_fast_us",
            "decode_cantools_us", "cantools_decode_message_us"}
    for row in result.values():
        assert set(row) == keys and all(v > 0 for v in row.values())


def test_sample_records_cover_every_type() -> None:
    for rt in RECORD_TYPES:
        record = sample_record(rt)
        assert type(record) is rt
        assert [f.name for f in fields(rt)] == [f.attr for f in SCHEMA[rt][1]]
