"""The DBC (single source of truth), the bus-load computation and the ``tvhil dbc`` / ``tvhil vcan`` commands."""

from __future__ import annotations

import argparse
import subprocess
from collections.abc import Sequence
from pathlib import Path

import cantools
import canmatrix.formats
import pytest

from tvhil.can.busload import STANDARD_BITRATES, bus_load, frame_bits_worst_case
from tvhil.cli import main
from tvhil.can.codec import MESSAGE_NAMES, Codec, default_dbc_path, load_database, read_message_info
from tvhil.commands import vcan
from tvhil.errors import BusError
from tvhil.signals import Fault, Mode

DBC = default_dbc_path()
DB = load_database(DBC)  # cantools, strict

#: signal -> (unit, coarsest allowed resolution, range that must be covered)
REQUIRED = {
    "STEER_WHEEL_ANGLE": ("deg", 0.1, -780, 780),
    "STEER_WHEEL_RATE": ("deg/s", 1, -2000, 2000),
    "VEHICLE_SPEED": ("km/h", 0.01, 0, 327),
    **{f"WHEEL_SPEED_{w}": ("km/h", 0.1, 0, 300) for w in ("FL", "FR", "RL", "RR")},
    "YAW_RATE": ("deg/s", 0.01, -300, 300),
    "ACCEL_X": ("m/s^2", 0.01, -20, 20),
    "ACCEL_Y": ("m/s^2", 0.01, -20, 20),
    "TORQUE_SUM_REQ": ("Nm", 1, -4000, 4000),
    "TV_ENABLE": ("-", 1, 0, 1),
    "TORQUE_RL_ACT": ("Nm", 0.5, -3000, 3000),
    "TORQUE_RR_ACT": ("Nm", 0.5, -3000, 3000),
    "INVERTER_FALLBACK": ("-", 1, 0, 1),
    "INVERTER_REJECT_COUNT": ("-", 1, 0, 255),
    "INVERTER_SAFETY_COUNT": ("-", 1, 0, 255),
    "INVERTER_SAFETY_REASON": ("-", 1, 0, 7),
    "TORQUE_RL_CMD": ("Nm", 0.1, -3000, 3000),
    "TORQUE_RR_CMD": ("Nm", 0.1, -3000, 3000),
    "ECHO_COUNTER": ("-", 1, 0, 14),
    "TV_MODE": ("-", 1, 0, 4),
    "TV_FAULTS": ("-", 1, 0, 255),
    "MZ_DEMAND": ("Nm", 1, -10000, 10000),
    "SOLVER_STATUS": ("-", 1, 0, 6),
    "SOLVER_ITER": ("-", 1, 0, 255),
    "STEP_TIME": ("us", 1, 0, 4095),
}


def test_cantools_strict_load_and_names() -> None:
    direct = cantools.database.load_file(str(DBC), database_format="dbc", strict=True)
    assert isinstance(direct, cantools.database.can.Database) and len(direct.messages) == len(DB.messages)
    assert {m.name for m in DB.messages} == set(MESSAGE_NAMES)
    assert [n.name for n in DB.nodes] == ["VEHICLE", "TVC"]
    for m in DB.messages:
        assert m.senders == (["TVC"] if m.name.startswith("TVC_") else ["VEHICLE"])
        assert not m.is_extended_frame and not m.is_fd and m.frame_id <= 0x7FF and m.length <= 8


def test_every_signal_documented_and_every_message_periodic() -> None:
    for m in DB.messages:
        assert m.comment, m.name
        assert m.cycle_time == 10, m.name
        for s in m.signals:
            where = f"{m.name}.{s.name}"
            assert s.unit, where
            assert s.minimum is not None and s.maximum is not None, where
            assert s.comment, where
            assert s.byte_order == "little_endian", where
            assert not s.is_float, where


def test_required_signals_resolution_and_range() -> None:
    signals = {s.name: s for m in DB.messages for s in m.signals}
    for name, (unit, resolution, lo, hi) in REQUIRED.items():
        s = signals[name]
        assert s.unit == unit, name
        assert abs(s.scale) <= resolution + 1e-12, name
        assert s.minimum <= lo and s.maximum >= hi, name
        raw_lo, raw_hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
        assert raw_lo * s.scale + s.offset <= s.minimum and raw_hi * s.scale + s.offset >= s.maximum, name
    assert signals["STEER_WHEEL_ANGLE"].is_signed and signals["YAW_RATE"].is_signed
    assert signals["TV_ENABLE"].length == 1 and signals["INVERTER_FALLBACK"].length == 1
    assert signals["ECHO_COUNTER"].length == 4 and signals["TV_MODE"].length == 3
    assert signals["TV_FAULTS"].length == 8 and signals["SOLVER_STATUS"].length == 4
    assert signals["INVERTER_SAFETY_REASON"].length == 3  # sim.inverter_safety.Violation: MZ 1, TSUM 2, RATE 4


def test_e2e_layout_and_data_ids() -> None:
    data_ids = set()
    for m in DB.messages:
        crc = m.get_signal_by_name(f"{m.name}_CRC")
        counter = m.get_signal_by_name(f"{m.name}_COUNTER")
        assert (crc.start, crc.length, crc.is_signed) == (0, 8, False), m.name
        assert (counter.start, counter.length, counter.is_signed, counter.maximum) == (8, 4, False, 14), m.name
        data_ids.add(m.dbc.attributes["E2EDataId"].value)
    assert len(data_ids) == len(DB.messages) and 0 not in data_ids


def test_identifier_priorities() -> None:
    ids = {m.name: m.frame_id for m in DB.messages}
    assert ids["TVC_TORQUE_CMD"] == min(ids.values())
    assert ids["TVC_STATUS"] == max(ids.values())
    vehicle = [m for m in DB.messages if m.senders == ["VEHICLE"]]
    assert max(vehicle, key=lambda m: m.frame_id).name == "VEH_IMU"  # the cycle trigger arbitrates last


def test_value_tables_match_the_code() -> None:
    def choices(msg: str, sig: str) -> dict[int, str]:
        s = DB.get_message_by_name(msg).get_signal_by_name(sig)
        return {int(k): str(v) for k, v in (s.choices or {}).items()}

    assert choices("TVC_STATUS", "TV_MODE") == {m.value: m.name for m in Mode}
    assert choices("TVC_STATUS", "SOLVER_STATUS") == {
        0: "SOLVED", 1: "SOLVED_INACCURATE", 2: "MAX_ITER", 3: "INFEASIBLE", 4: "NAN_INPUT", 5: "NOT_RUN", 6: "OTHER"}
    assert choices("VEH_DRIVER", "TV_ENABLE") == {0: "OFF", 1: "ON"}
    assert max(Fault) < DB.get_message_by_name("TVC_STATUS").get_signal_by_name("TV_FAULTS").length


def test_canmatrix_reads_the_same_database() -> None:
    cm = canmatrix.formats.loadp_flat(str(DBC))
    assert {f.name for f in cm.frames} == set(MESSAGE_NAMES)
    for frame in cm.frames:
        ref = DB.get_message_by_name(frame.name)
        assert frame.arbitration_id.id == ref.frame_id and not frame.arbitration_id.extended
        assert frame.size == ref.length
        assert int(frame.cycle_time) == 10
        assert int(frame.attributes["E2EDataId"]) == ref.dbc.attributes["E2EDataId"].value
        assert {s.name for s in frame.signals} == {s.name for s in ref.signals}
        for s in frame.signals:
            r = ref.get_signal_by_name(s.name)
            assert float(s.min) == pytest.approx(r.minimum) and float(s.max) == pytest.approx(r.maximum)
            assert s.unit == r.unit and s.comment


# ------------------------------------------------------------------------------------------------------ bus load

def test_worst_case_frame_bits() -> None:
    assert [frame_bits_worst_case(n) for n in (0, 1, 4, 8)] == [55, 65, 95, 135]
    assert frame_bits_worst_case(8, extended=True) == 160
    with pytest.raises(ValueError):
        frame_bits_worst_case(9)


def test_bus_load_below_40_percent_at_500k() -> None:
    load = bus_load(read_message_info(DBC), 500_000)
    assert load.total_pct < 40.0
    assert load.total_pct == pytest.approx(100 * 100 * sum(frame_bits_worst_case(m.length) for m in DB.messages)
                                           / 500_000)
    assert load.smallest_standard_bitrate() in STANDARD_BITRATES


def test_bus_load_overrides() -> None:
    infos = read_message_info(DBC)
    base = bus_load(infos, 500_000)
    fast = bus_load(infos, 500_000, {"TVC_STATUS": 100.0}, default_rate_hz=1000.0)
    status = next(r for r in fast.rows if r.name == "TVC_STATUS")
    assert status.rate_hz == 100.0
    assert fast.total_bits_per_s == pytest.approx(10 * base.total_bits_per_s - 9 * status.bits_per_s)
    assert fast.smallest_standard_bitrate() is None  # 1 kHz does not fit classical CAN at 40 %
    assert fast.min_bitrate(40.0) == pytest.approx(fast.total_bits_per_s / 0.4)


def test_tvhil_dbc_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dbc"]) == 0
    out = capsys.readouterr().out
    assert "0x0A0  TVC_TORQUE_CMD" in out and "VEH_IMU" in out
    assert "worst-case load 18.8 % at 500 kbit/s: within the 40 % limit" in out
    assert main(["dbc", "--rate-hz", "1000", "--check"]) == 1
    assert "EXCEEDS" in capsys.readouterr().out
    assert main(["dbc", "--bitrate", "1000000", "--rate-hz", "VEH_IMU=1000"]) == 0
    assert "at 1 Mbit/s" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["dbc", "--rate-hz", "NOPE=3"], ["dbc", "--rate-hz", "x"],
                                  ["dbc", "--bitrate", "0"], ["dbc", "--limit", "0"]])
def test_tvhil_dbc_usage_errors(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("tvhil: error:") and err.count("\n") == 1


def test_tvhil_dbc_bad_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.dbc"
    bad.write_text(DBC.read_text(encoding="cp1252").replace("BO_ 336 VEH_IMU:", "BO_ 336 VEH_IMX:"),
                   encoding="cp1252")
    assert main(["dbc", "--dbc", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err == f"tvhil: error: {bad}: missing message VEH_IMU\n"
    bad.write_text("BO_ what\n")
    assert main(["dbc", "--dbc", str(bad)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_codec_message_info_matches_cantools() -> None:
    infos = Codec().message_info()
    assert [i.frame_id for i in infos] == sorted(m.frame_id for m in DB.messages)
    imu = next(i for i in infos if i.name == "VEH_IMU")
    assert (imu.dlc, imu.cycle_time_ms, imu.senders, imu.receivers, imu.n_signals) == (7, 10, ("VEHICLE",),
                                                                                       ("TVC",), 5)


# ------------------------------------------------------------------------------------------------------ tvhil vcan

def test_tvhil_vcan_prints_commands(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["vcan", "up"]) == 0
    assert capsys.readouterr().out.splitlines() == [
        "sudo modprobe vcan", "sudo ip link add dev vcan0 type vcan", "sudo ip link set up vcan0"]
    assert main(["vcan", "down", "--channel", "vcan3"]) == 0
    assert capsys.readouterr().out == "sudo ip link delete dev vcan3\n"
    assert main(["vcan", "up", "--channel", "bad name;rm"]) == 2


def test_tvhil_vcan_run_reports_failure_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    ran: list[list[str]] = []

    def runner(cmd: Sequence[str]) -> subprocess.CompletedProcess[str]:
        ran.append(list(cmd))
        ok = cmd[-2:] == ["modprobe", "vcan"]
        return subprocess.CompletedProcess(list(cmd), 0 if ok else 2, "", "" if ok else
                                           "Error: Unknown device type.\n")

    args = argparse.Namespace(action="up", channel="vcan0", run=True)
    with pytest.raises(BusError) as info:
        vcan.run(args, runner)
    assert len(ran) == 2  # stops at the first failure
    assert "ip link add dev vcan0 type vcan` failed (exit 2): Error: Unknown device type." in str(info.value)
    assert "\n" not in str(info.value)

    def missing(cmd: Sequence[str]) -> subprocess.CompletedProcess[str]:
        raise FileNotFoundError(2, "No such file or directory")

    with pytest.raises(BusError, match="could not run: No such file or directory"):
        vcan.run(args, missing)


def test_tvhil_vcan_run_exit_status(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    def fake_run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
        return subprocess.CompletedProcess(cmd, 1, "", "modprobe: FATAL: Module vcan not found.\n")

    monkeypatch.setattr(vcan.subprocess, "run", fake_run)
    assert main(["vcan", "up", "--run"]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Module vcan not found" in err
