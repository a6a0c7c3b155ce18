"""``tvhil replay`` and ``tvhil run --map``: a production car's recorded traffic decoded through its own DBC and a
signal map, the controller run open loop on it, offline and live.

The real sample (a 2017 Toyota RAV4, 60 s, comma2k19) is read from ``../shared/data/real-logs/`` and never copied;
tests that need it skip when it is absent. The bad-input tests use a small synthetic car written here.
"""

from __future__ import annotations

import csv
import json
import math
import shlex
import sys
from pathlib import Path

import cantools
import numpy as np
import pytest

from tests.netns import require_netns, run_in_netns
from tvhil.cli import main
from tvhil.can.codec import Codec, ForeignDecoder, TorqueCmdFrame, TvStatusFrame
from tvhil.can.e2e import E2EStatus
from tvhil.config.vehicle import load_vehicle
from tvhil.lab.bench.replay import replay_benchmark
from tvhil.replay.log_replay import CSV_COLUMNS, prepare, run_replay
from tvhil.replay.signalmap import load_signal_map
from tvhil.can.transport import Frame, LogSource, write_log

RAV4_DIR = "data/real-logs/toyota_rav4_2017"
RAV4_LOG = "rav4_2017_comma2k19_seg40_bus0.log"
RAV4_DBC = "toyota_new_mc_pt_generated.dbc"
RAV4_TRUTH = "ground_truth_processed_log.csv"
MAP = "toyota_rav4_2017"
STEER_ID, KIN_ID, WHEELS_ID = 0x25, 0x24, 0xAA
CMD_ID, STATUS_ID = 0x0A0, 0x300


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def rav4(shared_dir: Path) -> Path:
    """The RAV4 sample's folder (skip when it is not there)."""
    d = shared_dir / RAV4_DIR
    if not all((d / f).is_file() for f in (RAV4_LOG, RAV4_DBC, RAV4_TRUTH)):
        pytest.skip(f"the real RAV4 log is not at {d}")
    return d


@pytest.fixture(scope="module")
def rav4_frames(rav4: Path) -> list[Frame]:
    return list(LogSource(rav4 / RAV4_LOG))


@pytest.fixture(scope="module")
def replayed(rav4: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """One offline replay of the whole RAV4 log through the CLI: its summary, CSV rows and command log."""
    out = tmp_path_factory.mktemp("rav4")
    cmds, table, summary = out / "cmds.log", out / "cycles.csv", out / "summary.json"
    assert main(["replay", str(rav4 / RAV4_LOG), "--dbc", str(rav4 / RAV4_DBC), "--map", MAP, "--out", str(cmds),
                 "--csv", str(table), "--summary-json", str(summary)]) == 0
    with open(table, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {"rows": rows, "cmds": cmds, "summary": json.loads(summary.read_text())}


def _truth(rav4: Path) -> list[dict[str, float]]:
    with open(rav4 / RAV4_TRUTH, newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _col(rows: list[dict[str, str]], key: str) -> np.ndarray:
    return np.array([float(r[key]) for r in rows])


# ------------------------------------------------------------------------------------------------ decoding


def test_candump_reader_equals_python_can(rav4: Path, rav4_frames: list[Frame]) -> None:
    """The fast candump parser yields exactly python-can's frames (53,800 of them)."""
    import can

    from tvhil.can.transport import _to_frame

    ref = [_to_frame(m) for m in can.LogReader(rav4 / RAV4_LOG)]
    assert len(rav4_frames) == len(ref) == 53_800
    assert rav4_frames == ref


#: candump lines the plain-line pattern takes, lines it must leave to the general parser, and malformed ones
_CANDUMP_LINES = [
    "(1436509052.249713) can0 123#0011223344556677 R\n", "(1.5) can0 123#0011 T\n", "(1.5) vcan1 7FF# r\n",
    "(1.5) can0 7ff#ab t\n", "(2.0) can0 1ABCDEF0#DEADBEEF\n", "(2.0) can0 00000123#00 R\n", "(2.0) 1 0AA#0102\n",
    "(2.25) can0 123#0011 R   \n", "(2.5)  can0 123#0011 R\n", "(2.5)\tcan0\t123#0011\tR\n", "  (2.5) can0 123#00 R\n",
    "(3.0) can0 0x1F#00 R\n", "(3.0) can0 1_F#00 R\n", "(3e0) can0 123#00 R\n", "(+3.0) can0 123#00 R\n", "(3) can0 123#00\n",
    "(3.0) can0 20000080#0000080000000000 R\n", "(3.0) can0 123#R R\n", "(3.0) can0 123##1122 R\n", "(3.0) can0 123#R\n",
    "(4.0) can0 123#001 R\n", "(4.0) can0 123#001122334455667788 R\n", "(4.0) can0 123#zz R\n", "(4.0) can0 123#0011 X\n",
    "(inf) can0 123#00 R\n", "(nan) can0 123#00 R\n", "(4.0) can0 1234567890#00 R\n", "(4.0) can0 123#00 R extra\n",
    "\n", "garbage\n", "(5.0) can0 123#0011 R\n",
]


def test_candump_plain_line_pattern_changes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The pattern that takes nearly every candump line is only a short cut: frames, malformed lines (counted and
    quoted) and error frames are what the general parser gives for the same lines; and ``stamped(ids)`` gives the
    same time stamps and counts, with None for the identifiers outside ``ids``."""
    from tvhil.can import transport

    log = tmp_path / "lines.log"
    log.write_text("".join(_CANDUMP_LINES))

    def read() -> tuple[list[Frame], int, list[str], int, list[tuple[float, Frame | None]]]:
        src = LogSource(log)
        frames = list(src)
        filtered = LogSource(log)
        stamped = list(filtered.stamped({0x123}))
        assert (filtered.frames, filtered.skipped, filtered.examples) == (src.frames, src.skipped, src.examples)
        return frames, src.skipped, src.examples, src.error_frames, stamped

    fast = read()
    assert transport._CANDUMP_PLAIN.fullmatch(_CANDUMP_LINES[0]) is not None
    monkeypatch.setattr(transport, "_CANDUMP_PLAIN", __import__("re").compile(r"(?!)"))  # never matches
    general = read()
    assert fast == general
    frames, skipped, _, error_frames, stamped = fast
    assert len(frames) == 20 and skipped == 8 and error_frames == 2
    assert [t for t, _ in stamped] == [f.timestamp_s for f in frames]
    assert [f for _, f in stamped] == [f if f.arbitration_id == 0x123 else None for f in frames]


def test_foreign_decoder_equals_cantools_on_every_frame(rav4: Path, rav4_frames: list[Frame]) -> None:
    """The compiled extraction gives cantools' decode_message values, exactly, for every signal of every frame of
    the drive whose message the DBC knows (big-endian Toyota layouts included)."""
    dec = ForeignDecoder(rav4 / RAV4_DBC)
    decoders = {}
    for name in dec.message_names():
        info = dec.message_info(name)
        sigs = tuple(s.name for s in dec.signals(name))
        decoders[info.frame_id] = (dec.decoder(name, sigs), sigs)
    checked = 0
    for f in rav4_frames:
        entry = decoders.get(f.arbitration_id)
        if entry is None or len(f.data) < entry[0].length:
            continue
        d, sigs = entry
        ref = dec.cantools_decode(f.arbitration_id, f.data)
        assert d.decode(f.data) == [ref[s] for s in sigs], f"0x{f.arbitration_id:X} {f.data.hex()}"
        checked += 1
    assert checked > 30_000


def test_decoded_steering_and_speed_match_ground_truth(rav4: Path, rav4_frames: list[Frame],
                                                       replayed: dict[str, object]) -> None:
    """Steering-wheel angle and speed decoded by the map equal comma's own decoded values within one LSB.

    Alignment, found by inspecting both files: the ground truth has one row per STEER_ANGLE_SENSOR frame, and its
    ``t_s`` is exactly that frame's time stamp in the log (same clock, same 6 decimals); its speed and wheel-speed
    columns come from the WHEEL_SPEEDS frame of the same index, which follows it by 0 to 21 ms (``speed_mps`` is
    the mean of the four wheel speeds, as openpilot's vEgoRaw). The replay runs one cycle per WHEEL_SPEEDS frame
    (the map's trigger), stamped with its time; the steering it uses is the last STEER_ANGLE_SENSOR frame before it
    in the log, found here by file order and looked up in the truth by its time stamp.
    """
    truth = _truth(rav4)
    rows = replayed["rows"]
    assert isinstance(rows, list)
    steer_t = [f.timestamp_s for f in rav4_frames if f.arbitration_id == STEER_ID]
    wheel_t = [f.timestamp_s for f in rav4_frames if f.arbitration_id == WHEELS_ID]
    assert len(truth) == len(steer_t) == len(wheel_t) == len(rows) == 4974
    assert [r["t_s"] for r in truth] == steer_t  # the truth's clock is the log's
    assert all(0.0 <= w - s < 0.025 for w, s in zip(wheel_t, steer_t))  # same index: the group's wheel frame
    # the steering frame each cycle saw: the last one before its trigger, in file order
    last_steer: list[int] = []
    k = -1
    for f in rav4_frames:
        if f.arbitration_id == STEER_ID:
            k += 1
        elif f.arbitration_id == WHEELS_ID:
            last_steer.append(k)
    steer_lsb_deg = 0.1     # STEER_FRACTION (STEER_ANGLE is 1.5 deg)
    speed_lsb_mps = 0.01 / 3.6  # WHEEL_SPEED_xx, 0.01 km/h
    worst_steer = worst_speed = 0.0
    for i, row in enumerate(rows):
        assert float(row["t_s"]) == wheel_t[i]
        j = last_steer[i]
        assert j >= 0
        worst_steer = max(worst_steer, abs(math.degrees(float(row["steer_wheel_rad"])) - truth[j]["steering_angle_deg"]))
        worst_speed = max(worst_speed, abs(float(row["vx_mps"]) - truth[i]["speed_mps"]))
        for col, key in (("ws_fl_mps", "ws_fl_mps"), ("ws_fr_mps", "ws_fr_mps"), ("ws_rl_mps", "ws_rl_mps"),
                         ("ws_rr_mps", "ws_rr_mps")):
            assert abs(float(row[col]) - truth[i][key]) <= speed_lsb_mps
    assert worst_steer <= steer_lsb_deg
    assert worst_speed <= speed_lsb_mps
    # and the drive is not trivial: the steering moved over several LSBs, the speed over 40 km/h
    steer = _col(rows, "steer_wheel_rad")
    assert math.degrees(steer.max() - steer.min()) > 5.0
    assert _col(rows, "vx_mps").max() - _col(rows, "vx_mps").min() > 40 / 3.6


def test_replay_runs_the_controller_on_every_cycle(replayed: dict[str, object]) -> None:
    """The 60 s replay runs the LQR controller on all 4,974 cycles (one per WHEEL_SPEEDS frame, none missing) and
    writes one TVC_TORQUE_CMD and one TVC_STATUS per cycle, encoded by our codec, stamped with the trigger's time."""
    s = replayed["summary"]
    rows = replayed["rows"]
    assert isinstance(s, dict) and isinstance(rows, list)
    assert s["frames"] == 53_800 and abs(s["log_s"] - 59.99) < 0.01
    assert s["cycles"] == s["triggered"] == 4974 and s["missed"] == 0
    assert s["modes"] == {"ACTIVE": 4974} and s["degraded_events"] == 0 and s["held_cycles"] == 0
    assert s["source"]["decoded"] == {"KINEMATICS": 4974, "STEER_ANGLE_SENSOR": 4974, "WHEEL_SPEEDS": 4974}
    assert s["source"]["skipped_by_id"] == 53_800 - 3 * 4974
    assert s["malformed"] == 0 and s["error"] is None and not s["warnings"]
    assert list(rows[0]) == list(CSV_COLUMNS)
    assert all(r["valid"] == "1" and r["mode_name"] == "ACTIVE" and int(r["solver_iterations"]) > 0 for r in rows)
    mz = _col(rows, "mz_demand_nm")
    # the controller answers the drive: its reference follows the steering; its yaw moment stays off on this
    # straight drive (test_a_straight_real_drive_gets_no_yaw_moment)
    assert np.all(np.isfinite(mz)) and np.ptp(_col(rows, "r_ref_rps")) > math.radians(1.0)
    codec = Codec()
    frames = list(LogSource(replayed["cmds"]))  # type: ignore[arg-type]
    cmds = [f for f in frames if f.arbitration_id == CMD_ID]
    stats = [f for f in frames if f.arbitration_id == STATUS_ID]
    assert len(cmds) == len(stats) == 4974 and len(frames) == 2 * 4974
    for f, row in zip(cmds, rows):
        assert f.timestamp_s == pytest.approx(float(row["t_s"]), abs=1e-6)
        d = codec.decode(f.arbitration_id, f.data, f.timestamp_s)
        assert d is not None and d.status in (E2EStatus.OK, E2EStatus.INITIAL)
        assert isinstance(d.record, TorqueCmdFrame)
        assert d.record.torque_rl_nm == pytest.approx(float(row["t_rl_nm"]), abs=0.051)
        assert d.record.torque_rr_nm == pytest.approx(float(row["t_rr_nm"]), abs=0.051)
    for f in stats:
        d = codec.decode(f.arbitration_id, f.data, f.timestamp_s)
        assert d is not None and isinstance(d.record, TvStatusFrame) and d.record.mode == 2


def test_yaw_rate_is_consistent_with_the_bicycle_model(rav4: Path, replayed: dict[str, object]) -> None:
    """Sanity check of the map's signs and units: the car's own yaw rate follows the steady-state bicycle model
    r = vx delta / (L + K vx^2), delta = steering-wheel angle / ratio (the map's RAV4 parameters), and the lateral
    acceleration follows vx r.

    Measured on this drive: correlation 0.78 per sample, least-squares gain 0.88 (intercept -0.37 deg/s: the yaw
    sensor's zero offset). Thresholds: correlation > 0.6 and gain 0.5..2. What they catch: a sign error in the
    steering or the yaw rate gives -0.78; a deg/rad mix-up in either scales the gain by 57 (or 1/57); a decoy
    signal that never moves gives no correlation. What keeps it below 1: the yaw rate's 0.244 deg/s LSB is about its
    standard deviation on this nearly straight drive (0.25 deg/s), the sensor lags the steering by ~60-100 ms and
    the steady-state formula ignores the yaw transient. For a_y (its own sign flipped by the map: ACCEL_Y is
    positive right) the noise is larger (road camber, body roll, 0.036 m/s^2 LSB), so both sides are averaged over
    80 cycles (~1 s): correlation 0.87 measured, > 0.7 required, gain 0.5..2 (1.08 measured).
    """
    rows = replayed["rows"]
    assert isinstance(rows, list)
    smap = load_signal_map(MAP, rav4 / RAV4_DBC)
    p = smap.vehicle_params(load_vehicle())
    sw, vx, r, ay = (_col(rows, k) for k in ("steer_wheel_rad", "vx_mps", "yaw_rate_rps", "ay_mps2"))
    r_model = vx * (sw / p.steering_ratio) / (p.wheelbase_m + p.understeer_gradient * vx**2)
    corr = np.corrcoef(r, r_model)[0, 1]
    gain = np.polyfit(r_model, r, 1)[0]
    assert corr > 0.6, corr
    assert 0.5 < gain < 2.0, gain

    def smooth(x: np.ndarray) -> np.ndarray:
        return np.convolve(x, np.ones(80) / 80, mode="valid")

    corr_ay = np.corrcoef(smooth(ay), smooth(vx * r))[0, 1]
    gain_ay = np.polyfit(smooth(vx * r), smooth(ay), 1)[0]
    assert corr_ay > 0.7, corr_ay
    assert 0.5 < gain_ay < 2.0, gain_ay


def test_decoy_signal_is_flagged(rav4: Path, tmp_path: Path) -> None:
    """A map that takes the decoy STEER_ANGLE of STEER_TORQUE_SENSOR (0x260, always 0) replays, with a warning."""
    text = (Path(__file__).resolve().parents[1] / "tvhil/replay/maps/toyota_rav4_2017.toml").read_text()
    text = text.replace('message = "STEER_ANGLE_SENSOR"\nsignals = ["STEER_ANGLE", "STEER_FRACTION"]',
                        'message = "STEER_TORQUE_SENSOR"\nsignal = "STEER_ANGLE"')
    decoy = tmp_path / "decoy.toml"
    decoy.write_text(text)
    res = run_replay(rav4 / RAV4_LOG, prepare(rav4 / RAV4_DBC, decoy, controller="off"))
    assert any("steer_wheel_angle never changed" in w for w in res.warnings())


# ------------------------------------------------------------------------------------------------ live swap-in


def test_live_run_on_the_played_log_equals_offline_replay(rav4: Path, rav4_frames: list[Frame],
                                                          tmp_path: Path) -> None:
    """``tvhil run --dbc --map`` on a bus where python-can's own player plays the log (udp_multicast, both processes
    in one private network namespace) sends the commands the offline replay computes for the same frames.

    How cycles align: one cycle per trigger (WHEEL_SPEEDS) frame, in order, plus a cycle on each missing trigger
    (none expected, but a stalled player makes one). The controller joins while the player already plays, so the
    first frames are lost, and its state (filters, Kalman estimate, integrator) depends on its history; so the
    offline side replays exactly the frames the live controller received, which its ``--log`` records with their
    receive time stamps. Those frames must be the played log's, in its order and unaltered (a loaded machine may
    drop a few from the receiving socket; without losses they are one contiguous run and replay as that run of
    the log does). The offline replay of them gives every live command byte for byte (counters, echo, CRC),
    missing-trigger cycles included: both decide them by the same rule on the same time stamps. Status
    frames are equal except for the measured step time. After the player ends the live controller keeps cycling on
    the missing trigger until SIGTERM, then sends its last command: those come after the compared ones.
    """
    require_netns()
    excerpt = tmp_path / "excerpt.log"
    t0 = rav4_frames[0].timestamp_s
    played = [f for f in rav4_frames if f.timestamp_s - t0 < 12.0]
    write_log(excerpt, played)
    live, summary = tmp_path / "live.log", tmp_path / "live.json"
    group = "239.74.7.1"
    py = shlex.quote(sys.executable)
    script = f"""
{py} -m tvhil.cli run --interface udp_multicast --channel {group} --dbc {shlex.quote(str(rav4 / RAV4_DBC))} \\
    --map {MAP} --log {shlex.quote(str(live))} --realtime --summary-json {shlex.quote(str(summary))} \\
    > {shlex.quote(str(tmp_path / 'run.out'))} 2> {shlex.quote(str(tmp_path / 'run.err'))} &
ctrl=$!
{py} -m can.player -i udp_multicast -c {group} {shlex.quote(str(excerpt))} > /dev/null
player=$?
kill -TERM $ctrl
wait $ctrl
controller=$?
echo "player=$player controller=$controller"
[ $player -eq 0 ] && [ $controller -eq 0 ]
"""
    proc = run_in_netns(["sh", "-c", script], timeout_s=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr + (tmp_path / "run.err").read_text()
    frames = list(LogSource(live))
    rx = [f for f in frames if f.is_rx]
    tx = [f for f in frames if not f.is_rx]
    assert rx, "the controller received nothing"
    key = [(f.arbitration_id, f.data) for f in played]
    got = [(f.arbitration_id, f.data) for f in rx]
    n0 = min(20, len(got))
    start = next((k for k in range(len(key) - n0 + 1) if key[k:k + n0] == got[:n0]), None)
    assert start is not None, "the received frames are not in the played log"
    # in order and unaltered; a loaded machine may overflow the receiving socket's buffer and lose some (the
    # comparison below holds whatever was lost: it replays what was received)
    k, lost = start, 0
    for item in got:
        while k < len(key) and key[k] != item:
            k, lost = k + 1, lost + 1
        assert k < len(key), "a received frame is not in the played log in that order"
        k += 1
    assert lost <= 0.1 * len(got), f"{lost} of {len(got) + lost} frames lost after the controller joined"
    triggers = sum(1 for f in rx if f.arbitration_id == WHEELS_ID)
    assert triggers > 200, f"only {triggers} cycles overlap (the controller joined late)"
    received = tmp_path / "received.log"
    write_log(received, rx)
    off_out = tmp_path / "offline_cmds.log"
    assert main(["replay", str(received), "--dbc", str(rav4 / RAV4_DBC), "--map", MAP, "--out", str(off_out),
                 "--summary-json", str(tmp_path / "offline.json")]) == 0
    off = list(LogSource(off_out))
    off_cmd = [f.data for f in off if f.arbitration_id == CMD_ID]
    live_cmd = [f.data for f in tx if f.arbitration_id == CMD_ID]
    offline = json.loads((tmp_path / "offline.json").read_text())
    assert offline["triggered"] == triggers and len(off_cmd) == triggers + offline["missed"]
    assert len(live_cmd) > len(off_cmd)  # then the cycles after the player stopped, and the last command
    print(f"live swap-in: {len(got)} frames received, {lost} lost, {triggers} triggers, {offline['missed']} missed")
    assert live_cmd[:len(off_cmd)] == off_cmd
    codec = Codec()

    def status(data: bytes) -> tuple[int, int, float, int, int]:
        d = codec.decode(STATUS_ID, data)
        assert d is not None and isinstance(d.record, TvStatusFrame)
        r = d.record
        return (r.mode, r.faults, r.mz_demand_nm, r.solver_status, r.solver_iterations)

    off_st = [status(f.data) for f in off if f.arbitration_id == STATUS_ID]
    live_st = [status(f.data) for f in tx if f.arbitration_id == STATUS_ID][:len(off_st)]
    assert live_st == off_st
    s = json.loads(summary.read_text())
    assert s["triggered_cycles"] == triggers and s["map"]["decoded"]["WHEEL_SPEEDS"] == triggers
    # and the frames it received are the log's: their offline replay equals that of the same run of the log
    # itself (its own time stamps), cycle for cycle, unless the player stalled past a trigger timeout
    if offline["missed"] == 0 and lost == 0:
        same = tmp_path / "same_frames.log"
        write_log(same, played[start:start + len(got)])
        same_out = tmp_path / "same_cmds.log"
        assert main(["replay", str(same), "--dbc", str(rav4 / RAV4_DBC), "--map", MAP, "--out", str(same_out)]) == 0
        assert _cmds(same_out) == off_cmd


# ------------------------------------------------------------------------------------------------ tvhil's own DBC


def test_replay_of_a_demo_log_reproduces_the_recorded_commands(tmp_path: Path) -> None:
    """Without --dbc/--map a log of tvhil's own DBC goes through Codec and CarState: replaying what ``tvhil demo``
    recorded gives the recorded controller's TVC_TORQUE_CMD frames, byte for byte."""
    rec = tmp_path / "demo.log"
    assert main(["demo", "step-steer", "--duration", "1", "--controller", "lqr", "--log", str(rec)]) == 0
    out, table = tmp_path / "replayed.log", tmp_path / "replayed.csv"
    assert main(["replay", str(rec), "--out", str(out), "--csv", str(table), "--controller-mu", "1.0"]) == 0
    recorded = [f.data for f in LogSource(rec) if f.arbitration_id == CMD_ID]
    replayed = [f.data for f in LogSource(out) if f.arbitration_id == CMD_ID]
    assert len(replayed) >= 100
    assert recorded[:len(replayed)] == replayed


def test_channel_without_a_map_filters_tvhils_own_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--channel`` without ``--map`` was ignored although --help says "use frames of this channel only": a log of
    tvhil's own DBC with every frame on can1 and a copy on can0 replays with ``--channel can1`` (or ``1``) as the
    can1 frames alone, and the summary counts the can0 frames dropped."""
    from dataclasses import replace

    rec = tmp_path / "demo.log"
    assert main(["demo", "step-steer", "--duration", "0.3", "--controller", "off", "--log", str(rec)]) == 0
    frames = list(LogSource(rec))
    alone, both = tmp_path / "can1.log", tmp_path / "both.log"
    write_log(alone, [replace(f, channel="can1") for f in frames])
    write_log(both, [g for f in frames for g in (replace(f, channel="can1"), replace(f, channel="can0"))])
    capsys.readouterr()

    def replayed(log: Path, *extra: str) -> tuple[int, dict[str, int]]:
        summary = tmp_path / "s.json"
        assert main(["replay", str(log), "--controller", "off", "--summary-json", str(summary), *extra]) == 0
        data = json.loads(summary.read_text())
        return int(data["cycles"]), data["source"].get("filtered_by_channel", {})

    reference, dropped = replayed(alone)
    assert reference > 0 and dropped == {}
    assert replayed(alone, "--channel", "can1") == replayed(alone, "--channel", "1") == (reference, {})
    assert replayed(alone, "--channel", "can0") == (0, {"can1": len(frames)})
    assert replayed(both, "--channel", "can1") == (reference, {"can0": len(frames)})
    assert f"channel filter dropped: {len(frames):,} frames on can0" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------------ a small car

MINI_DBC = """VERSION ""

NS_ :

BS_:

BU_: CAR

BO_ 256 STEER: 8 CAR
 SG_ ANGLE : 0|16@1- (0.1,0) [-800|800] "deg" Vector__XXX
 SG_ RATE : 16|16@1- (1,0) [-2000|2000] "deg/s" Vector__XXX

BO_ 257 MOTION: 8 CAR
 SG_ SPEED : 0|16@1+ (0.01,0) [0|300] "km/h" Vector__XXX
 SG_ YAW : 16|16@1- (0.01,0) [-100|100] "deg/s" Vector__XXX
 SG_ AY : 32|16@1- (0.001,0) [-30|30] "m/s^2" Vector__XXX

BO_ 300 OTHER: 2 CAR
 SG_ X : 0|16@1+ (1,0) [0|65535] "" Vector__XXX
"""

MINI_MAP = """name = "mini car"

[control]
trigger = "MOTION"
period_s = 0.01
trigger_timeout_s = 0.03
stale_after_s = 0.05

[vehicle]
steering_ratio = 15.0

[inputs.steer_wheel_angle]
message = "STEER"
signal = "ANGLE"
unit = "deg"

[inputs.vehicle_speed]
message = "MOTION"
signal = "SPEED"
unit = "km/h"

[inputs.yaw_rate]
message = "MOTION"
signal = "YAW"
unit = "deg/s"

[inputs.ay]
message = "MOTION"
signal = "AY"
unit = "m/s^2"
"""

N_MINI = 300


def _mini_frames(dbc: Path, n: int = N_MINI, hole: tuple[float, float] | None = None) -> list[Frame]:
    """n cycles at 100 Hz: STEER, OTHER, then MOTION 1 ms later; a gentle sine steer at 72 km/h. ``hole``: no
    MOTION frames in that time window (s)."""
    db = ForeignDecoder(dbc).db
    out: list[Frame] = []
    L = load_vehicle().wheelbase_m
    for k in range(n):
        t = 100.0 + 0.01 * k
        swa = 30.0 * math.sin(2 * math.pi * 0.5 * 0.01 * k)
        v = 20.0
        r = v * math.radians(swa) / 15.0 / L
        out.append(Frame(t, 256, bytes(db.encode_message("STEER", {"ANGLE": round(swa, 1), "RATE": 0})),
                         channel="can0"))
        out.append(Frame(t + 0.0002, 300, bytes(db.encode_message("OTHER", {"X": k})), channel="can0"))
        if hole is not None and hole[0] <= t + 0.001 < hole[1]:
            continue
        out.append(Frame(t + 0.001, 257, bytes(db.encode_message(
            "MOTION", {"SPEED": v * 3.6, "YAW": round(math.degrees(r), 2), "AY": round(v * r, 3)})), channel="can0"))
    return out


@pytest.fixture
def mini(tmp_path: Path) -> dict[str, Path]:
    dbc = tmp_path / "mini.dbc"
    dbc.write_text(MINI_DBC)
    smap = tmp_path / "mini.toml"
    smap.write_text(MINI_MAP)
    log = tmp_path / "mini.log"
    write_log(log, _mini_frames(dbc))
    return {"dbc": dbc, "map": smap, "log": log, "dir": tmp_path}


def _replay(mini: dict[str, Path], log: Path, *extra: str, tag: str = "out") -> tuple[int, Path, Path]:
    d = mini["dir"]
    out, table = d / f"{tag}_cmds.log", d / f"{tag}_cycles.csv"
    rc = main(["replay", str(log), "--dbc", str(mini["dbc"]), "--map", str(mini["map"]), "--out", str(out),
               "--csv", str(table), "--controller", "off", *extra])
    return rc, out, table


def _rows(table: Path) -> list[dict[str, str]]:
    with open(table, newline="") as fh:
        return list(csv.DictReader(fh))


def _cmds(log: Path) -> list[bytes]:
    return [f.data for f in LogSource(log) if f.arbitration_id == CMD_ID]


def test_mini_car_replays(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, table = _replay(mini, mini["log"])
    assert rc == 0
    rows = _rows(table)
    assert len(rows) == N_MINI and len(_cmds(out)) == N_MINI
    assert all(r["valid"] == "1" for r in rows[1:])
    text = capsys.readouterr()
    assert "cycles 300 (300 triggered by MOTION" in text.out and "\r" not in text.err  # no progress bar: not a tty


def test_garbage_lines_are_counted_and_skipped(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """Garbage lines anywhere (text, a bad identifier, binary junk, an odd number of hex digits, more than 8
    bytes) are counted, quoted and skipped; the frames around them replay exactly as without them."""
    _, clean_out, _ = _replay(mini, mini["log"], tag="clean")
    lines = mini["log"].read_text().splitlines(keepends=True)
    junk = ["hello world\n", "(100.5) can0 XYZ#00\n", "\x00\x01\x02\xff binary\n", "(100.6) can0 101#0\n",
            "(100.7) can0 101#000000000000000000\n"]
    bad = mini["dir"] / "garbage.log"
    with open(bad, "w", encoding="utf-8", errors="surrogateescape") as fh:
        fh.write(junk[0])
        for i, line in enumerate(lines):
            fh.write(line)
            if i % 200 == 100:
                fh.write(junk[(i // 200) % len(junk)])
        fh.write(junk[-1])
    rc, out, table = _replay(mini, bad, tag="garbage")
    assert rc == 0
    text = capsys.readouterr().out
    assert "malformed entries skipped" in text and "line 1 'hello world'" in text
    assert _cmds(out) == _cmds(clean_out)
    assert len(_rows(table)) == N_MINI


@pytest.mark.parametrize("cut_digits,kind", [(3, "malformed"), (4, "short")])
def test_truncated_text_log_keeps_everything_before(mini: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                                    cut_digits: int, kind: str) -> None:
    """A log cut in the middle of a MOTION line: the partial line is malformed (odd hex digits) or a frame
    shorter than the DBC length; everything before it is replayed and written."""
    text = mini["log"].read_text()
    lines = text.splitlines(keepends=True)
    k = next(i for i in range(len(lines) // 2, len(lines)) if " 101#" in lines[i])
    cut = lines[k].index("#") + 1 + cut_digits
    bad = mini["dir"] / "cut.log"
    bad.write_text("".join(lines[:k]) + lines[k][:cut])
    rc, out, table = _replay(mini, bad, tag="cut")
    assert rc == 0
    done = sum(1 for line in lines[:k] if " 101#" in line)
    assert len(_rows(table)) == done == len(_cmds(out))
    summary = capsys.readouterr().out
    if kind == "malformed":
        assert "1 malformed entries skipped" in summary and "odd number of hex digits" in summary
    else:
        assert "1 frames shorter than the DBC length skipped (MOTION 1)" in summary


@pytest.mark.parametrize("keep, why", [(2, "too few for a frame"), (-6, "DLC 8 but 2 data bytes")])
def test_truncated_trc_log_counts_the_cut_line(mini: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                               keep: int, why: str) -> None:
    """A .trc cut in a MOTION line replayed with exit 0 and only python-can's 'Failed to parse message' on stderr
    (or the cut data bytes taken as a short frame): the line is now counted as malformed, as in the other formats,
    and everything before it is replayed."""
    trc = mini["dir"] / "mini.trc"
    write_log(trc, _mini_frames(mini["dbc"]))
    lines = trc.read_text().splitlines(keepends=True)
    k = next(i for i in range(len(lines) // 2, len(lines)) if " 0101 " in lines[i])
    cols = lines[k].split()
    cut_line = " ".join(cols[:keep]) if keep > 0 else " ".join(cols[:len(cols) + keep])
    cut = mini["dir"] / "cut.trc"
    cut.write_text("".join(lines[:k]) + cut_line)
    rc, out, table = _replay(mini, cut, tag="cut")
    assert rc == 0
    done = sum(1 for line in lines[:k] if " 0101 " in line)
    assert len(_rows(table)) == done == len(_cmds(out))
    captured = capsys.readouterr()
    assert "1 malformed entries skipped" in captured.out and why in captured.out
    assert "Failed to parse" not in captured.err


def test_short_frames_are_counted_and_skipped(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    frames = _mini_frames(mini["dbc"])
    for i in (10, 20, 30):  # three STEER frames with 4 of their 8 bytes
        assert frames[3 * i].arbitration_id == 256
        frames[3 * i] = Frame(frames[3 * i].timestamp_s, 256, frames[3 * i].data[:4], channel="can0")
    short = mini["dir"] / "short.log"
    write_log(short, frames)
    rc, _, table = _replay(mini, short, tag="short")
    assert rc == 0
    assert len(_rows(table)) == N_MINI
    assert "3 frames shorter than the DBC length skipped (STEER 3)" in capsys.readouterr().out


def test_truncated_binary_log_keeps_everything_before(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """A BLF cut in half: python-can reads up to the cut and stops quietly; the header's file size tells it was
    cut. What came before is replayed and written (outputs flushed and closed); one error line, exit status 2."""
    blf = mini["dir"] / "mini.blf"
    write_log(blf, _mini_frames(mini["dbc"]))
    data = blf.read_bytes()
    cut = mini["dir"] / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    rc, out, table = _replay(mini, cut, tag="blf")
    assert rc == 2
    rows = _rows(table)
    assert 0 < len(rows) < N_MINI and len(_cmds(out)) == len(rows)
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1 and "truncated CAN log" in captured.err
    assert "were replayed and written" in captured.err and "stopped early" in captured.out


def test_other_formats_read_alike(mini: dict[str, Path]) -> None:
    """The same frames as .asc, .blf, .trc, .csv and .log.gz replay to the same commands as the candump log."""
    _, ref, _ = _replay(mini, mini["log"], tag="ref")
    frames = list(LogSource(mini["log"]))
    for suffix in (".asc", ".blf", ".trc", ".csv", ".log.gz"):
        path = mini["dir"] / f"mini{suffix}"
        write_log(path, frames)
        rc, out, _ = _replay(mini, path, tag=suffix.strip("."))
        assert rc == 0, suffix
        assert _cmds(out) == _cmds(ref), suffix


def _restamp(lines: list[str], stamps: dict[int, str]) -> str:
    """candump lines with the time stamps of the lines numbered in ``stamps`` (0-based) replaced."""
    return "".join(f"({stamps[i]}){line[line.index(')') + 1:]}" if i in stamps else line for i, line in enumerate(lines))


def test_non_finite_time_stamps_are_skipped_and_never_paced(mini: dict[str, Path], monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Frames stamped nan (the first line too) and inf are malformed: counted, quoted and skipped, so the replay
    equals that of the log without those lines; under ``--realtime`` the pacing only ever waits for finite log
    times (inf used to raise OverflowError in the wall clock, nan to make it spin for ever). The wall clock's
    sleep is replaced by a recorder: nothing here waits."""
    from tvhil.node.clock import WallClock

    lines = mini["log"].read_text().splitlines(keepends=True)[:60]
    bad = {0: "nan", 10: "inf", 31: "nan"}
    stamped, clean = mini["dir"] / "stamps.log", mini["dir"] / "clean.log"
    stamped.write_text(_restamp(lines, bad))
    clean.write_text("".join(line for i, line in enumerate(lines) if i not in bad))
    targets: list[float] = []
    monkeypatch.setattr(WallClock, "sleep_until", lambda self, t: targets.append(t))
    rc, out, table = _replay(mini, stamped, "--realtime", tag="stamps")
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "3 malformed entries skipped" in text and "time stamp nan is not a finite number" in text, text
    assert len(targets) == len(lines) - len(bad) and all(math.isfinite(t) for t in targets) and targets[0] == 0.0
    rc, ref_out, ref_table = _replay(mini, clean, tag="clean")
    assert rc == 0 and _cmds(out) == _cmds(ref_out)

    def decided(rows: list[dict[str, str]]) -> list[dict[str, str]]:  # without the step's measured wall time
        return [{k: v for k, v in r.items() if k != "step_time_s"} for r in rows]

    assert decided(_rows(table)) == decided(_rows(ref_table))


def test_wall_clock_refuses_non_finite_targets_and_sleeps_far_ones_in_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """``sleep_until(nan)`` would spin for ever and ``sleep_until(inf)`` overflow ``time.sleep``: both are a
    ValueError; a far target (1e12 s: beyond time.sleep's range) is slept towards in steps of at most MAX_SLEEP_S
    (a fake monotonic clock that the fake sleep advances: nothing waits)."""
    import tvhil.node.clock as clock_mod

    now = [0.0]
    slept: list[float] = []

    def fake_sleep(s: float) -> None:
        slept.append(s)
        assert len(slept) < 10_000, "sleep_until spins for ever"
        now[0] += s if s > 0 else 1e-6
        if len(slept) > 5:  # enough steps seen: jump to the target
            now[0] = 2e12

    monkeypatch.setattr(clock_mod.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(clock_mod.time, "sleep", fake_sleep)
    c = clock_mod.WallClock()
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="not a finite time"):
            c.sleep_until(bad)
    assert slept == []
    c.sleep_until(1e12)
    assert slept and max(slept) <= clock_mod.MAX_SLEEP_S


def test_period_trigger_runs_on_a_log_time_grid(mini: dict[str, Path]) -> None:
    """Without a trigger message: one cycle every period_s of log time, on a grid from the first frame."""
    m = mini["map"].read_text().replace('trigger = "MOTION"\n', "").replace("period_s = 0.01", "period_s = 0.02")
    mini["map"].write_text(m)
    rc, _, table = _replay(mini, mini["log"], tag="period")
    assert rc == 0
    t = _col(_rows(table), "t_s")
    assert len(t) == int((N_MINI * 0.01) / 0.02) - 1
    assert np.allclose(np.diff(t), 0.02) and t[0] == pytest.approx(100.02)


def test_missing_trigger_runs_cycles_and_enters_the_safe_state(mini: dict[str, Path]) -> None:
    """No MOTION frame for 0.3 s: cycles run on the log's clock after trigger_timeout_s, the inputs go stale, the
    safe state is entered once, and left after 10 good cycles."""
    holed = mini["dir"] / "hole.log"
    write_log(holed, _mini_frames(mini["dbc"], hole=(101.0, 101.3)))
    res = run_replay(holed, prepare(mini["dbc"], mini["map"], controller="off"), out_csv=mini["dir"] / "hole.csv")
    assert res.missed == 28  # 101.0 - 0.009 + 0.03 .. 101.3: every 10 ms
    assert res.degraded_events == 1
    modes = [r["mode_name"] for r in _rows(mini["dir"] / "hole.csv")]
    assert "DEGRADED" in modes and modes[-1] == "OFF"  # --controller off: equal split once recovered


# ------------------------------------------------------------------------------------------------ bad input: one line


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("tvhil: error: ") and err.count("\n") == 1 and "Traceback" not in err
    return err


def test_unknown_suffix_and_missing_file(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    odd = mini["dir"] / "mini.xyz"
    odd.write_text("x")
    err = _error(capsys, ["replay", str(odd), "--dbc", str(mini["dbc"]), "--map", str(mini["map"])])
    assert "unknown CAN log format '.xyz'" in err and ".asc" in err and ".blf" in err
    err = _error(capsys, ["replay", str(mini["dir"] / "none.log")])
    assert "no such file" in err


def test_dbc_that_does_not_parse(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    bad = mini["dir"] / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 256 STEER: 8 CAR\n SG_ ANGLE : 0|16@1- (0.1,0 [-800|800] "deg" X\n')
    err = _error(capsys, ["replay", str(mini["log"]), "--dbc", str(bad), "--map", str(mini["map"])])
    assert "bad.dbc: malformed DBC" in err
    err = _error(capsys, ["replay", str(mini["log"]), "--dbc", str(mini["dir"] / "nope.dbc"), "--map", str(mini["map"])])
    assert "nope.dbc: no such file" in err


@pytest.mark.parametrize("old,new,expect", [
    ('signal = "SPEED"', 'signal = "SPEDD"', "signal 'SPEDD' is not in message MOTION of mini.dbc (closest: SPEED"),
    ('message = "STEER"', 'message = "STEAR"', "message 'STEAR' is not in mini.dbc (closest: STEER"),
    ('signal = "ANGLE"', 'signal = "YAW"', "signal 'YAW' is not in message STEER of mini.dbc (closest: "),
    ('trigger = "MOTION"', 'trigger = "MOTOIN"', "[control]: message 'MOTOIN' is not in mini.dbc (closest: MOTION"),
    ('signal = "YAW"\nunit = "deg/s"', 'signal = "YAW"\nunit = "km/h"', "'km/h' is a speed, but yaw_rate is a"),
    ('signal = "AY"', 'sgnal = "AY"', "give 'message' and 'signal'"),
    ('unit = "m/s^2"', 'unit = "m/s^2"\nsign = 1\nscael = 2', "unknown key 'inputs.ay.scael'"),
    ("[inputs.ay]", "[inputs.lateral]", "unknown key 'inputs.lateral'"),
    ("stale_after_s = 0.05", "stale_after_s = -1", "key 'control.stale_after_s' = -1 is not physical"),
    ("steering_ratio = 15.0", "steering_rato = 15.0", "unknown key 'vehicle.steering_rato'"),
    ('trigger = "MOTION"', "trigger = -5", "key 'trigger' = -5 is not a CAN identifier (0 .. 0x7FF"),  # said 0x-5
    ("steering_ratio = 15.0", "steering_ratio = 15.0\nmass_kg = 20", "'vehicle.mass_kg' = 20 is not physical (must "
                                                                     "be > 50 and <= 100000)"),  # as the vehicle file's
])
def test_bad_map_is_one_line_naming_it(mini: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                       old: str, new: str, expect: str) -> None:
    text = mini["map"].read_text()
    assert old in text
    mini["map"].write_text(text.replace(old, new, 1))
    err = _error(capsys, ["replay", str(mini["log"]), "--dbc", str(mini["dbc"]), "--map", str(mini["map"])])
    assert expect in err and "mini.toml" in err


def test_map_needs_a_dbc_and_dbc_needs_a_map(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    err = _error(capsys, ["replay", str(mini["log"]), "--dbc", str(mini["dbc"])])
    assert "--dbc needs --map" in err
    err = _error(capsys, ["replay", str(mini["log"]), "--map", str(mini["map"])])
    assert "give --dbc FILE" in err
    err = _error(capsys, ["replay", str(mini["log"]), "--dbc", str(mini["dbc"]), "--map", "no_such_car"])
    assert "no such signal map file" in err and "toyota_rav4_2017" in err
    # a map naming its DBC next to it needs no --dbc
    mini["map"].write_text('dbc = "mini.dbc"\n' + mini["map"].read_text())
    assert main(["replay", str(mini["log"]), "--map", str(mini["map"]), "--controller", "off"]) == 0


def test_run_refuses_a_car_that_uses_our_identifiers(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """Live, tvhil's command identifiers must be free on the car's bus."""
    clash = mini["dir"] / "clash.dbc"
    clash.write_text(MINI_DBC + '\nBO_ 160 BRAKES: 8 CAR\n SG_ P : 0|8@1+ (1,0) [0|255] "" Vector__XXX\n')
    err = _error(capsys, ["run", "--interface", "virtual", "--channel", "clash", "--dbc", str(clash),
                          "--map", str(mini["map"]), "--duration", "0"])
    assert "0x0A0 (BRAKES)" in err


def test_progress_bar_draws_and_erases() -> None:
    import io

    from tvhil.commands.replay import _ProgressBar
    from tvhil.replay.log_replay import ReplayProgress

    buf = io.StringIO()
    bar = _ProgressBar(buf)
    bar(ReplayProgress(1024, 1.5, 0.5, 0.1))
    assert "\rreplay [" in buf.getvalue() and " 50% 1,024 frames" in buf.getvalue()
    bar(ReplayProgress(2048, 3.0, 1.0, 0.2, done=True))
    assert buf.getvalue().endswith("\r\033[K")


def test_replay_benchmark_reports_its_figures(rav4: Path, rav4_frames: list[Frame]) -> None:
    """The bench section runs and reports the figures beside their targets (timing is judged by `tvhil bench`)."""
    b = replay_benchmark(quick=True, data_dir=rav4)
    assert b["log_frames"] == 53_800 and b["cycles"] == 4974
    assert b["decode_frames_mapped"] == 3 * 4974
    for k in ("replay_wall_s", "replay_cpu_s", "decode_mapped_s", "decode_cantools_s",
              "decode_ratio_mapped_over_cantools", "startup_included_ratio", "startup_included_replay_wall_s",
              "startup_included_bare_wall_s", "startup_included_cpu_ratio"):
        assert b[k] > 0
    # the bare reference decoded every frame whose identifier the DBC knows (an honest baseline, not a cut-down one)
    db = cantools.database.load_file(str(rav4 / RAV4_DBC), strict=False)
    known = {m.frame_id for m in db.messages}
    assert b["startup_included_bare_decoded_frames"] == sum(f.arbitration_id in known for f in rav4_frames)
    assert b["startup_included_runs"] == 3


def test_replay_telemetry_on_the_log_time_line(mini: dict[str, Path]) -> None:
    """``--rerun save=FILE.rrd``: the replay loop's scalars (replay/inputs, replay/outputs) land on ``log_time``."""
    pytest.importorskip("rerun")
    from tvhil.telemetry.recording import read_rrd

    rrd = mini["dir"] / "replay.rrd"
    rc, _, _ = _replay(mini, mini["log"], "--rerun", f"save={rrd}", tag="rrd")
    assert rc == 0
    entities = read_rrd(rrd).entities
    for name in ("replay/inputs/steer_wheel_rad", "replay/inputs/yaw_rate_rps", "replay/outputs/mz_demand_nm",
                 "replay/outputs/t_rl_nm"):
        assert name in entities and "log_time" in entities[name].times, name
        assert entities[name].rows == N_MINI


def test_a_file_that_is_not_a_log_at_all(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """A text file named .log that holds no frame at all: one error after its first 100 lines, not 10^6 warnings."""
    fake = mini["dir"] / "notes.log"
    fake.write_text("".join(f"note {i}: nothing to see here\n" for i in range(1000)))
    err = _error(capsys, ["replay", str(fake), "--dbc", str(mini["dbc"]), "--map", str(mini["map"])])
    assert "not a .log CAN log: none of its first 100 entries is a frame" in err


def _modules_after(code: str) -> set[str]:
    """The modules a fresh interpreter holds after running ``code`` (this checkout's tvhil first on its path)."""
    import os
    import subprocess

    import tvhil

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(tvhil.__file__).resolve().parents[1]),
                                                    env.get("PYTHONPATH")) if p)
    code += "\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    return set(json.loads(proc.stdout.splitlines()[-1]))


def _packages(modules: set[str], *names: str) -> list[str]:
    """The ones of ``names`` (packages or modules) that ``modules`` holds, or any module below them."""
    return sorted(n for n in names if any(m == n or m.startswith(n + ".") for m in modules))


#: never on the replay path: the simulator, telemetry (unless --rerun asks for it), plotting, Arrow
_NOT_ON_THE_REPLAY_PATH = ("sim", "rerun", "matplotlib", "pyarrow", "tvhil.telemetry.rerun_sink",
                           "tvhil.telemetry.logger_process", "tvhil.telemetry.recording")
#: the other commands' modules
_OTHER_COMMANDS = tuple(f"tvhil.commands.{c}" for c in ("simulate", "model", "dbc", "vcan", "sim", "run",
                                                         "run_mapped", "demo", "bench", "eval", "sweep"))


def test_replay_imports_only_what_it_uses(mini: dict[str, Path]) -> None:
    """Issue 18, item 9: ``tvhil replay`` imports what the replay uses and nothing else. Parsing its command line
    (every option at its default) imports no replay machinery at all (no python-can, cantools, numpy, numba, OSQP:
    ``tvhil replay --help`` and a bad option are instant); a whole replay (the default lqr controller, CSV and
    command log written) imports neither the simulator nor Rerun, matplotlib, pyarrow or tvhil's telemetry module,
    nor any other command's module; with ``--controller off`` not even numpy, numba, OSQP or scipy (the control
    law's). Behaviour only: how long anything takes is ``tvhil bench``'s business."""
    parsed = _modules_after(
        "from tvhil.cli import build_parser\n"
        f"args = build_parser('replay').parse_args(['replay', {str(mini['log'])!r}, '--dbc', {str(mini['dbc'])!r}, "
        f"'--map', {str(mini['map'])!r}, '--csv', 'cycles.csv', '--out', 'cmds.log'])\n"
        "assert args.func is not None and not args.rerun.enabled\n"
    )
    assert "tvhil.commands.replay" in parsed
    assert _packages(parsed, *_NOT_ON_THE_REPLAY_PATH, *_OTHER_COMMANDS) == []
    assert _packages(parsed, "tvhil.replay.log_replay", "tvhil.control.controller", "can", "cantools", "numpy", "numba", "osqp",
                     "scipy") == []
    out = mini["dir"] / "imports"
    out.mkdir(exist_ok=True)
    ran = _modules_after(
        "from tvhil.cli import main\n"
        f"rc = main(['replay', {str(mini['log'])!r}, '--dbc', {str(mini['dbc'])!r}, '--map', {str(mini['map'])!r}, "
        f"'--csv', {str(out / 'cycles.csv')!r}, '--out', {str(out / 'cmds.log')!r}])\n"
        "assert rc == 0, rc\n"
    )
    assert {"tvhil.replay.log_replay", "tvhil.control.controller", "cantools"} <= ran  # it did replay, with the lqr controller
    assert _packages(ran, *_NOT_ON_THE_REPLAY_PATH, *_OTHER_COMMANDS) == []
    # without a control law (equal split) none of the controller's libraries either
    plain = _modules_after(
        "from tvhil.cli import main\n"
        f"rc = main(['replay', {str(mini['log'])!r}, '--dbc', {str(mini['dbc'])!r}, '--map', {str(mini['map'])!r}, "
        f"'--controller', 'off', '--csv', {str(out / 'off.csv')!r}])\n"
        "assert rc == 0, rc\n"
    )
    assert "tvhil.replay.log_replay" in plain
    assert _packages(plain, *_NOT_ON_THE_REPLAY_PATH, *_OTHER_COMMANDS, "tvhil.control.controller", "numpy", "numba",
                     "osqp", "scipy") == []


def test_replay_and_mapped_run_never_import_the_simulator(mini: dict[str, Path]) -> None:
    """The replay path is controller side: it runs without the simulator package ever being imported."""
    code = (
        "from tvhil.cli import main\n"
        f"rc = main(['replay', {str(mini['log'])!r}, '--dbc', {str(mini['dbc'])!r}, '--map', {str(mini['map'])!r}])\n"
        "assert rc == 0, rc\n"
    )
    assert _packages(_modules_after(code), "sim") == []


@pytest.mark.parametrize("controller", ["lqr", "mpc"])
def test_a_straight_real_drive_gets_no_yaw_moment(rav4: Path, replayed: dict[str, object], tmp_path: Path,
                                                  controller: str) -> None:
    """Issue 17, item 6, on the shipped RAV4 drive (steering within 5 deg of the centre throughout: a straight road
    with gentle curves): the measured yaw rate sits 0.35 deg/s from the reference on average (the sensors' offsets,
    the road's curvature, another car than the controller's model). The learned offsets and torque vectoring's
    deadband keep the yaw moment off: no cycle at the yaw-moment limit, median |M_z| under 300 N m. (Before them,
    M_z sat at +4000 N m in 76 % of the cycles with the LQR, 46 % with the MPC.)"""
    from tvhil.control.config import load_controller_config

    if controller == "lqr":
        rows = replayed["rows"]
    else:
        table = tmp_path / "cycles.csv"
        assert main(["replay", str(rav4 / RAV4_LOG), "--dbc", str(rav4 / RAV4_DBC), "--map", MAP, "--controller",
                     controller, "--csv", str(table)]) == 0
        with open(table, newline="") as fh:
            rows = list(csv.DictReader(fh))
    mz_max = load_controller_config().yaw_moment.mz_max_nm
    assert isinstance(rows, list)
    straight = [r for r in rows if abs(math.degrees(float(r["steer_wheel_rad"]))) < 5.0 and r["mode_name"] == "ACTIVE"]
    assert len(straight) > 0.9 * len(rows)
    mz = sorted(abs(float(r["mz_achieved_nm"])) for r in straight)
    assert max(mz) < 0.99 * mz_max
    assert mz[len(mz) // 2] < 300.0
    assert max(abs(float(r["mz_demand_nm"])) for r in straight) < 0.99 * mz_max


# ------------------------------------------------------------------------------------------------ bad files
def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("tvhil: error: ") and "Traceback" not in err[0], err
    return err[0]


@pytest.mark.parametrize("damage, needle", [
    ("truncated", "truncated: the compressed stream ends early"),
    ("not-gzip", "not a gzip file"),
    ("corrupt-end", "truncated"),
])
def test_a_damaged_compressed_log_is_one_line_and_keeps_what_it_read(
        mini: dict[str, Path], capsys: pytest.CaptureFixture[str], damage: str, needle: str) -> None:
    """A .log.gz cut in half, one that is not gzip at all, and one whose stream end is overwritten: exit 2, one line
    naming the file, the problem and how far it got; the CSV and the command log are complete up to there."""
    import gzip

    raw = mini["log"].read_bytes()
    gz = gzip.compress(raw)
    data = {"truncated": gz[: len(gz) // 2], "not-gzip": raw[:2000],
            "corrupt-end": gz[:-20] + b"\x00" * 12 + gz[-8:]}[damage]
    log = mini["dir"] / f"{damage}.log.gz"
    log.write_bytes(data)
    rc, out, table = _replay(mini, log, tag=damage)
    line = _one_error_line(capsys)
    assert rc == 2 and str(log) in line and needle in line and "frames read" in line
    if damage == "not-gzip":     # not readable up to a first frame: refused before any output was opened
        assert not table.exists() and not out.exists()
        return
    rows = _rows(table)          # the CSV was completed and closed: it parses to the last row written
    assert 0 < len(rows) < N_MINI and len(_cmds(out)) == len(rows)


@pytest.mark.parametrize("content, needle", [
    ("", "no CAN frame in it (an empty file)"),
    ("hello\nnot a frame at all\n12345\n", "no CAN frame in it: 3 malformed entries"),
])
def test_a_log_without_frames_is_an_error(mini: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                          content: str, needle: str) -> None:
    log = mini["dir"] / "nothing.log"
    log.write_text(content)
    rc, _, _ = _replay(mini, log)
    assert rc == 2 and needle in _one_error_line(capsys)


@pytest.mark.parametrize("name, content", [("garbage.blf", bytes(range(256)) * 12), ("empty.log", b""),
                                           ("notgzip.log.gz", b"(1.0) can0 101#00\n")])
def test_an_unreadable_log_leaves_existing_outputs_untouched(mini: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                                             name: str, content: bytes) -> None:
    """A log that is not readable up to a first frame (garbage, empty, not gzip) is refused before --out, --csv
    and --summary-json are opened: the files already there keep their contents (they used to be replaced by empty
    ones before the error)."""
    log = mini["dir"] / name
    log.write_bytes(content)
    outs = [mini["dir"] / n for n in ("keep.log", "keep.csv", "keep.json")]
    for p in outs:
        p.write_text("KEEP\n")
    rc = main(["replay", str(log), "--out", str(outs[0]), "--csv", str(outs[1]), "--summary-json", str(outs[2])])
    line = _one_error_line(capsys)
    assert rc == 2 and str(log) in line
    assert [p.read_text() for p in outs] == ["KEEP\n"] * 3


@pytest.mark.parametrize("outputs, needle", [
    (["--out", "{d}/same.log", "--csv", "{d}/same.log"], "--csv {d}/same.log is also the output of --out"),
    (["--csv", "{d}/x.csv", "--summary-json", "{d}/x.csv"], "--summary-json {d}/x.csv is also the output of --csv"),
    (["--out", "{log}"], "--out {log} is the input of LOG"),
    (["--summary-json", "{map}"], "--summary-json {map} is the input of --map"),
])
def test_two_outputs_naming_one_file_or_an_input_are_refused(mini: dict[str, Path], capsys: pytest.CaptureFixture[str],
                                                             outputs: list[str], needle: str) -> None:
    """``--out same.log --csv same.log`` exited 0 with one output overwriting the other; an output naming an input
    (the log, the map) would overwrite it. One line naming both options; the files there are untouched."""
    d = mini["dir"]
    keep = d / "same.log"
    keep.write_text("KEEP\n")
    subst = {"{d}": str(d), "{log}": str(mini["log"]), "{map}": str(mini["map"])}

    def fill(text: str) -> str:
        for k, v in subst.items():
            text = text.replace(k, v)
        return text

    before = {p: p.read_bytes() for p in d.iterdir() if p.is_file()}
    rc = main(["replay", str(mini["log"]), "--dbc", str(mini["dbc"]), "--map", str(mini["map"]),
               *[fill(o) for o in outputs]])
    assert rc == 2 and fill(needle) in _one_error_line(capsys)
    assert {p: p.read_bytes() for p in d.iterdir() if p.is_file()} == before


def test_tyre_option_is_read_as_by_run(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """``--tyre`` was parsed and never read: a missing file exited 0. It is now loaded onto the vehicle as ``tvhil
    run`` does (a missing or malformed file is one error line naming it; the shipped one replays)."""
    from tvhil.config.vehicle import default_vehicle_path

    missing = mini["dir"] / "nonexistent.tir"
    assert main(["replay", str(mini["log"]), "--dbc", str(mini["dbc"]), "--map", str(mini["map"]),
                 "--tyre", str(missing)]) == 2
    assert _one_error_line(capsys) == f"tvhil: error: {missing}: file not found"
    bad = mini["dir"] / "bad.tir"
    bad.write_text("[MODEL]\nFNOMIN = 1e999\n")
    assert main(["replay", str(mini["log"]), "--dbc", str(mini["dbc"]), "--map", str(mini["map"]),
                 "--tyre", str(bad)]) == 2
    assert str(bad) in _one_error_line(capsys)
    shipped = default_vehicle_path().parent / "tyre_mf52.tir"
    rc, _, table = _replay(mini, mini["log"], "--tyre", str(shipped))
    assert rc == 0 and len(_rows(table)) == N_MINI


def test_a_folder_is_not_a_log(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    folder = mini["dir"] / "folder.log"
    folder.mkdir()
    assert main(["replay", str(folder)]) == 2
    assert "folder.log: is a folder, not a CAN log file" in _one_error_line(capsys)


def test_a_log_without_its_trigger_frame_is_an_error(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """Every frame but the map's trigger (MOTION): nothing can be replayed; the line says which trigger and how many
    frames were read."""
    log = mini["dir"] / "no_motion.log"
    write_log(log, [f for f in _mini_frames(mini["dbc"]) if f.arbitration_id != 257])
    rc, _, _ = _replay(mini, log)
    line = _one_error_line(capsys)
    assert rc == 2 and "no trigger frame: MOTION never appeared in its 600 frames" in line
    assert "replayed and written" not in line


def test_fuzzed_compressed_logs_never_raise(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """40 seeded damages of a .log.gz (a cut anywhere, a run of flipped bytes anywhere): every replay ends with exit
    status 0 or 2, and at most one error line, never a traceback."""
    import gzip

    gz = gzip.compress(mini["log"].read_bytes())
    rng = np.random.default_rng(18)
    for k in range(40):
        data = bytearray(gz)
        if k % 2:
            data = data[: int(rng.integers(1, len(data)))]
        else:
            at = int(rng.integers(0, len(data) - 8))
            data[at:at + 8] = bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        log = mini["dir"] / f"fuzz{k}.log.gz"
        log.write_bytes(bytes(data))
        rc, _, _ = _replay(mini, log, tag=f"fuzz{k}")
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert rc in (0, 2) and len(err) <= 1 and not any("Traceback" in e for e in err), (k, rc, err)


# ------------------------------------------------------------------------------------------------ per-input timing
def _steer_hole_log(mini: dict[str, Path]) -> Path:
    """The mini drive with no STEER frame for 0.3 s (t 101.0 .. 101.3 s)."""
    log = mini["dir"] / "steer_hole.log"
    write_log(log, [f for f in _mini_frames(mini["dbc"])
                    if not (f.arbitration_id == 256 and 101.0 <= f.timestamp_s < 101.3)])
    return log


def test_the_summary_says_which_input_went_stale_and_its_longest_gap(
        mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    log = _steer_hole_log(mini)
    summary = mini["dir"] / "s.json"
    rc, _, table = _replay(mini, log, "--summary-json", str(summary))
    assert rc == 0
    timing = json.loads(summary.read_text())["source"]["inputs"]
    steer, yaw = timing["steer_wheel_angle"], timing["yaw_rate"]
    assert steer["longest_gap_s"] == pytest.approx(0.31, abs=0.002) and steer["frames"] == N_MINI - 30
    # [control] stale_after_s 0.05 s = 5 cycles: the 31 cycles of the hole past the 5th are stale
    assert steer["stale_cycles"] == 26 and yaw["stale_cycles"] == 0 and yaw["longest_gap_s"] == pytest.approx(0.01)
    assert sum(r["valid"] == "0" for r in _rows(table)) >= 26
    assert "steer_wheel_angle 270 frames, longest gap 0.310 s, STALE in 26 cycles (limit 0.05 s)" in capsys.readouterr().out


def test_an_inputs_own_stale_limit_overrides_the_maps(mini: dict[str, Path]) -> None:
    """A message the car sends slowly (here a 0.3 s hole) gets its own stale_after_s: no cycle is stale."""
    mini["map"].write_text(MINI_MAP.replace('signal = "ANGLE"\n', 'signal = "ANGLE"\nstale_after_s = 0.5\n'))
    summary = mini["dir"] / "s2.json"
    rc, _, table = _replay(mini, _steer_hole_log(mini), "--summary-json", str(summary))
    assert rc == 0
    timing = json.loads(summary.read_text())["source"]["inputs"]
    assert timing["steer_wheel_angle"]["stale_cycles"] == 0 and timing["steer_wheel_angle"]["stale_after_s"] == 0.5
    assert all(r["valid"] == "1" for r in _rows(table)[1:])


# ------------------------------------------------------------------------------------------------ channels
def test_channel_names_and_numbers_match_across_formats() -> None:
    from tvhil.replay.mapped import channel_matches

    assert channel_matches("can1", "can1") and channel_matches("can1", 1) and channel_matches("1", "can1")
    assert channel_matches("can0", 0) and not channel_matches("can1", 0) and not channel_matches("can1", "vcan1")
    assert not channel_matches("can1", "can") and not channel_matches("can1", None)


def test_channel_option_overrides_the_maps_and_the_summary_counts_the_dropped(
        mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """A map for channel can1 on a log recorded on can0 replays nothing and says why; --channel can0 (or any, or the
    number 0) replays it."""
    mini["map"].write_text('channel = "can1"\n' + MINI_MAP)
    rc, _, _ = _replay(mini, mini["log"], tag="wrong")
    out = capsys.readouterr()
    assert rc == 2 and "no trigger frame" in out.err
    assert "channel filter dropped: 600 frames on can0" in out.out    # STEER and MOTION (OTHER is not used)
    assert "the channel filter dropped 600 frames (600 on can0): try --channel" in out.err
    for ch in ("can0", "any", "0"):
        rc, _, table = _replay(mini, mini["log"], "--channel", ch, tag=f"ch{ch}")
        assert rc == 0 and len(_rows(table)) == N_MINI, ch
    capsys.readouterr()


def test_integer_channels_of_a_binary_log_match_the_maps_name(mini: dict[str, Path]) -> None:
    """The same drive as BLF (python-can's integer channels, 0-based) with a map that says can0."""
    mini["map"].write_text('channel = "can0"\n' + MINI_MAP)
    frames = [Frame(f.timestamp_s, f.arbitration_id, f.data, channel=0) for f in _mini_frames(mini["dbc"])]
    blf = mini["dir"] / "drive.blf"
    write_log(blf, frames)
    assert {str(f.channel) for f in LogSource(blf)} == {"0"}
    rc, _, table = _replay(mini, blf, tag="blf")
    assert rc == 0 and len(_rows(table)) == N_MINI


# ------------------------------------------------------------------------------------------------ why not ACTIVE
def test_the_summary_says_why_cycles_were_not_active(mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """A drive at 3 km/h stays below the activation speed: the summary says so, with the thresholds; a trigger
    given as a hexadecimal string ("0x101", MOTION) is found."""
    db = ForeignDecoder(mini["dbc"]).db
    slow = []
    for f in _mini_frames(mini["dbc"]):
        if f.arbitration_id == 257:
            vals = db.decode_message("MOTION", f.data)
            vals["SPEED"] = 3.0
            f = Frame(f.timestamp_s, 257, bytes(db.encode_message("MOTION", vals)), channel=f.channel)
        slow.append(f)
    log = mini["dir"] / "slow.log"
    write_log(log, slow)
    mini["map"].write_text(MINI_MAP.replace('trigger = "MOTION"', 'trigger = "0x101"'))
    summary = mini["dir"] / "slow.json"
    rc, _, _ = _replay(mini, log, "--controller", "lqr", "--summary-json", str(summary))
    assert rc == 0
    text = capsys.readouterr().out
    assert f"not ACTIVE: {N_MINI} below the activation speed (on at 5 m/s, off below 3 m/s)" in text
    assert json.loads(summary.read_text())["not_active"] == {"below the activation speed": N_MINI}


def test_a_controller_at_its_limit_on_a_log_is_warned_about(mini: dict[str, Path],
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """Open loop, a yaw rate with the wrong sign (a map error) drives the controller to its yaw-moment limit in most
    cycles; the summary warns and names the likely causes."""
    mini["map"].write_text(MINI_MAP.replace('signal = "YAW"\n', 'signal = "YAW"\nsign = -1\n'))
    summary = mini["dir"] / "lim.json"
    rc, _, _ = _replay(mini, mini["log"], "--controller", "lqr", "--summary-json", str(summary))
    assert rc == 0
    s = json.loads(summary.read_text())
    assert s["at_mz_limit"] > 0.2 * s["modes"]["ACTIVE"]
    assert "sat at its yaw-moment limit" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------------ steering offset
def _offset_drive(dbc: Path, offset_deg: float, n_straight: int = 200, n_turn: int = 100) -> list[Frame]:
    """A car whose steering sensor reads ``offset_deg`` when straight (relative to its power-up angle): 2 s straight
    at 72 km/h, then 1 s of a 20 deg left turn."""
    db = ForeignDecoder(dbc).db
    L = load_vehicle().wheelbase_m
    out: list[Frame] = []
    for k in range(n_straight + n_turn):
        t = 100.0 + 0.01 * k
        swa = 0.0 if k < n_straight else 20.0
        v = 20.0
        r = v * math.radians(swa) / 15.0 / L
        out.append(Frame(t, 256, bytes(db.encode_message("STEER", {"ANGLE": round(swa + offset_deg, 1), "RATE": 0})),
                         channel="can0"))
        out.append(Frame(t + 0.001, 257, bytes(db.encode_message(
            "MOTION", {"SPEED": v * 3.6, "YAW": round(math.degrees(r), 2), "AY": round(v * r, 3)})), channel="can0"))
    return out


def test_steering_offset_calibrated_from_straight_driving_and_learned_online(
        mini: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """A steering sensor 4.5 deg off (the issue's fitted figure for one drive): calibrate_offset finds it from the
    straight part before the replay, so the CSV's steering angle reads 0 when straight and 20 deg in the turn; the
    online estimate and the calibration are in the summary and the CSV."""
    log = mini["dir"] / "offset.log"
    write_log(log, _offset_drive(mini["dbc"], 4.5))
    mini["map"].write_text(MINI_MAP.replace('unit = "deg"\n', 'unit = "deg"\ncalibrate_offset = true\n', 1))
    summary = mini["dir"] / "off.json"
    rc, _, table = _replay(mini, log, "--controller", "lqr", "--summary-json", str(summary))
    assert rc == 0
    s = json.loads(summary.read_text())
    assert math.degrees(s["steer_calibration_rad"]) == pytest.approx(4.5, abs=0.05)
    rows = _rows(table)
    assert abs(float(rows[100]["steer_wheel_rad"])) < math.radians(0.06)
    assert float(rows[-1]["steer_wheel_rad"]) == pytest.approx(math.radians(20.0), abs=math.radians(0.06))
    assert "steer_offset_rad" in rows[0] and math.isfinite(float(rows[-1]["steer_offset_rad"]))
    assert "calibrated from the log's straight driving before the replay: +4.50 deg" in capsys.readouterr().out


def test_calibration_without_straight_driving_is_one_error_line(mini: dict[str, Path],
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    mini["map"].write_text(MINI_MAP.replace('unit = "deg"\n', 'unit = "deg"\ncalibrate_offset = true\n', 1))
    rc, _, _ = _replay(mini, mini["log"])    # the mini drive steers a sine all the time
    assert rc == 2 and "cannot calibrate the steering offset" in _one_error_line(capsys)
