"""Real SocketCAN: the HIL loop over vcan, with can-utils (candump, cansend, canplayer) as independent tools.

Needs a Linux kernel with SocketCAN and the interfaces ``vcan0`` and ``vcan1`` up (``tvhil vcan up --run``, then
the same with ``--channel vcan1``); the can-utils tests also need ``candump``/``cansend``/``canplayer``. Every
test is skipped, with the reason, where these are missing. On a machine whose kernel has no CAN support,
``tests/vcan/run-in-vm.sh`` boots a VM that has all of it and runs ``pytest -m vcan tests/vcan`` there.

``TVHIL_VCAN_EMULATED=1`` (set by that script when the VM's CPU is emulated, without KVM: Python runs 10-40x
slower there) relaxes what only a real-time machine can promise: real-time runs use a 20 ms period; the real-time
demo must complete and report its latency, not answer most cycles in time; timeouts are longer; the real-time
variant of the cansend test is skipped (the simulated car cannot keep its deadlines, so it would not read the
injected frames in time), and so is the check that the lockstep cansend run had no miss (a process stalled past
the car's lockstep wait counts as one). Byte-identical lockstep traces, E2E checks, frame counts, the
inverters' rejection of bad frames, the safe state on link loss and the live-equals-replay commands are checked
the same everywhere.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from tvhil.cli import main
from tvhil.can.codec import (
    Codec,
    DriverFrame,
    ImuFrame,
    MotorStatusFrame,
    SpeedFrame,
    SteeringFrame,
    TorqueCmdFrame,
    TvStatusFrame,
    WheelSpeedsFrame,
)
from tvhil.can.e2e import E2EStatus
from tvhil.errors import BusError
from tvhil.signals import Mode
from tvhil.telemetry.trace import Trace
from tvhil.can.transport import BusConfig, Port, open_bus, read_log, write_log

REPO = Path(__file__).resolve().parents[2]
CH = "vcan0"
#: the interface the link-loss test takes down and up (so the other tests' vcan0 is never touched)
CH_FLAP = "vcan1"
EMULATED = os.environ.get("TVHIL_VCAN_EMULATED") == "1"
#: control period of the real-time runs, s
RT_PERIOD = 0.02 if EMULATED else 0.01
#: how long a tvhil process may take to start (imports under CPU emulation take tens of seconds), s
START_S = 300.0 if EMULATED else 60.0
#: limit for one whole tvhil run, s
RUN_S = 600.0 if EMULATED else 120.0

RAV4_LOG = REPO.parent / "shared/data/real-logs/toyota_rav4_2017/rav4_2017_comma2k19_seg40_bus0.log"
RAV4_DBC = RAV4_LOG.parent / "toyota_new_mc_pt_generated.dbc"
RAV4_MAP = REPO / "tvhil/replay/maps/toyota_rav4_2017.toml"
#: frames of the RAV4 log played onto vcan0 (the log has 53,800 in 60 s)
RAV4_FRAMES = 4000 if EMULATED else 9000

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(
        not Path(f"/sys/class/net/{CH}").exists(),
        reason=f"no {CH} interface: needs a kernel with vcan (`tvhil vcan up --run`, or tests/vcan/run-in-vm.sh)",
    ),
]


# --------------------------------------------------------------------------------------------------- helpers
def tvhil(*args: str) -> list[str]:
    """The command line that runs ``tvhil ARGS`` with this interpreter."""
    return [sys.executable, "-m", "tvhil.cli", *args]


def need_tools(*names: str) -> None:
    missing = [n for n in names if shutil.which(n) is None]
    if missing:
        pytest.skip(f"can-utils not installed ({', '.join(missing)} missing): apt-get install can-utils")


def need_interface(name: str) -> None:
    if not Path(f"/sys/class/net/{name}").exists():
        pytest.skip(f"no {name} interface (`tvhil vcan up --run --channel {name}`; run-in-vm.sh creates it)")


def raw_sockets(channel: str) -> int:
    """CAN_RAW sockets receiving everything on ``channel`` (``/proc/net/can/rcvlist_all``): a process has opened
    its bus once this count goes up."""
    try:
        text = Path("/proc/net/can/rcvlist_all").read_text()
    except OSError:
        return 0
    return sum(1 for line in text.splitlines() if line.split()[:1] == [channel])


def wait_for(pred: Callable[[], bool], timeout_s: float, what: str, step_s: float = 0.1) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(step_s)


def set_link(channel: str, up: bool) -> None:
    subprocess.run(["ip", "link", "set", channel, "up" if up else "down"], check=True, capture_output=True)


@dataclass
class Bg:
    """A background process with its stdout and stderr in files."""

    name: str
    proc: subprocess.Popen[bytes]
    out: Path
    err: Path

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        text = self.err.read_text(errors="replace").strip() if self.err.exists() else ""
        return "\n".join(text.splitlines()[-15:])

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        if self.alive():
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(f"{self.name} did not stop within {timeout_s:g} s of signal {sig}") from None

    def describe(self) -> str:
        return f"{self.name} exit status {self.proc.poll()}; stderr:\n{self.stderr()}"


@contextmanager
def background(name: str, cmd: list[str], where: Path) -> Iterator[Bg]:
    """Start ``cmd``; kill it on the way out if the test did not stop it."""
    out, err = where / f"{name}.out", where / f"{name}.err"
    with open(out, "wb") as fo, open(err, "wb") as fe:
        proc = subprocess.Popen(cmd, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL)
    bg = Bg(name, proc, out, err)
    try:
        yield bg
    finally:
        if bg.alive():
            proc.kill()
            proc.wait()


@contextmanager
def listener(channel: str, *ids: int) -> Iterator[Port]:
    """A port of this test process on ``channel`` that sees the frames the others send with identifiers ``ids``
    (filtered in the kernel: this process then costs the processes under test next to no CPU)."""
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]
    port = open_bus(BusConfig("socketcan", channel, extra={"can_filters": filters}))
    try:
        yield port
    finally:
        port.close()


def drain(port: Port, codec: Codec, until: float, on_frame: Callable[[str, object], None]) -> None:
    """Receive until ``time.monotonic() >= until``; ``on_frame(name, record)`` for each decodable frame of our DBC
    (link errors while an interface is down are ignored)."""
    while True:
        left = until - time.monotonic()
        if left <= 0:
            return
        try:
            f = port.recv(left)
        except BusError:
            time.sleep(min(left, 0.01))
            continue
        if f is None:
            return
        d = codec.decode(f.arbitration_id, f.data, 0.0, is_extended_id=f.is_extended_id)
        if d is not None and d.record is not None:
            on_frame(d.name, d.record)


def read_json(path: Path) -> dict:  # type: ignore[type-arg]
    return json.loads(path.read_text())


# ------------------------------------------------------------------------ lockstep session, recorded by candump
@dataclass
class Session:
    car_rc: int
    ctrl_rc: int
    car_err: str
    ctrl_err: str
    truth: Path
    reference: Path
    car_json: Path
    ctrl_json: Path
    candump: Path
    car_log: Path
    candump_rc: int
    attempts: int = 1


LOCKSTEP_RUN = ["step-steer", "--duration", "2"]


def lockstep_attempt(d: Path) -> Session:
    """One lockstep run of ``tvhil run`` + ``tvhil sim`` over vcan0, recorded by candump (see lockstep_session)."""
    dump = d / "candump.log"
    bus = ["--interface", "socketcan", "--channel", CH, "--lockstep"]
    before = raw_sockets(CH)
    with open(dump, "wb") as fh:
        candump = subprocess.Popen(["candump", "-L", CH], stdout=fh, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: raw_sockets(CH) > before or candump.poll() is not None, 30.0, "candump to open vcan0")
        assert candump.poll() is None, f"candump exited: {candump.stderr.read().decode() if candump.stderr else ''}"
        with background("tvc", tvhil("run", *bus, "--controller", "off", "--controller-mu", "1.0",
                                     "--summary-json", str(d / "ctrl.json")), d) as ctrl:
            wait_for(lambda: raw_sockets(CH) > before + 1 or not ctrl.alive(), START_S, "tvhil run to open vcan0")
            assert ctrl.alive(), ctrl.describe()
            time.sleep(1.0)  # into its receive loop
            with background("car", tvhil("sim", *LOCKSTEP_RUN, *bus, "--start-timeout", str(START_S),
                                         "--summary-json", str(d / "car.json"), "--out", str(d / "two.csv"),
                                         "--log", str(d / "car.log")), d) as car:
                car_rc = car.proc.wait(RUN_S)
            ctrl_rc = ctrl.stop()
    finally:
        candump.send_signal(signal.SIGINT)
        try:
            candump_rc = candump.wait(10)
        except subprocess.TimeoutExpired:
            candump.kill()
            candump_rc = candump.wait()
    return Session(car_rc, ctrl_rc, car.err.read_text(), ctrl.err.read_text(), d / "two.csv", d.parent / "one.csv",
                   d / "car.json", d / "ctrl.json", dump, d / "car.log", candump_rc)


@pytest.fixture(scope="module")
def lockstep_session(tmp_path_factory: pytest.TempPathFactory) -> Session:
    """``tvhil run`` and ``tvhil sim`` in lockstep as two OS processes over vcan0 (what ``tvhil demo --interface``
    starts), with ``candump -L vcan0`` recording the bus from before the first frame to after the last; then the
    same run on python-can's virtual bus in this process (the reference).

    The car starts once the controller listens: a controller that joins while the car is arming, on a slow machine,
    can answer a backlog of arming triggers so late that a stale answer's 4-bit echo equals the current trigger's
    (the car then arms on it and applies stale commands; ``tvhil demo`` starts both at once).

    Under CPU emulation a run in which the car counted a miss is run once more: once the cycle's status frame is
    in, the car waits only a short grace for the command (``VehicleNode.status_grace_s``), so a controller process
    stalled longer than that between its two frames makes the car advance without the answer, and the run is no
    longer a lockstep run."""
    need_tools("candump")
    root = tmp_path_factory.mktemp("lockstep")
    attempts = 2 if EMULATED else 1
    for i in range(attempts):
        d = root / f"attempt{i + 1}"
        d.mkdir()
        s = lockstep_attempt(d)
        if s.car_rc != 0 or not s.car_json.is_file() or read_json(s.car_json)["misses"] == 0:
            break
        print(f"lockstep attempt {i + 1}: the car counted {read_json(s.car_json)['misses']} misses (a process "
              f"stalled past its lockstep wait){'; running it again' if i + 1 < attempts else ''}")
    s.attempts = i + 1
    # the reference, after the two processes: a third busy process would only slow their exchange
    assert main(["demo", *LOCKSTEP_RUN, "--controller", "off", "--out", str(root / "one.csv")]) == 0
    return s


def first_difference(a: Path, b: Path) -> str:
    """Where two trace CSVs part: the first row (its time) and the columns that differ there, with both values."""
    la, lb = a.read_text().splitlines(), b.read_text().splitlines()
    header = la[0].split(",")
    for i, (ra, rb) in enumerate(zip(la, lb)):
        if ra != rb:
            va, vb = ra.split(","), rb.split(",")
            cols = [f"{h}: {x} / {y}" for h, x, y in zip(header, va, vb) if x != y]
            return f"row {i} (t {va[0]}): {'; '.join(cols[:6])}"
    return f"rows {len(la)} / {len(lb)}"


def test_lockstep_over_vcan_equals_virtual_bus(lockstep_session: Session) -> None:
    """Car and controller as two OS processes over socketcan/vcan0 in lockstep give the same truth trace, byte
    for byte, as both nodes in one process on python-can's virtual bus."""
    s = lockstep_session
    assert s.car_rc == 0, s.car_err
    assert s.ctrl_rc == 0, s.ctrl_err
    v, c = read_json(s.car_json), read_json(s.ctrl_json)
    print(f"lockstep over vcan (attempt {s.attempts}): car {v['cycles']} cycles after {v['arming_cycles']} arming, "
          f"misses {v['misses']}, latency p50 {v['latency']['p50_us']:.0f} us, max {v['latency']['max_us']:.0f} us; "
          f"controller {c['cycles']} cycles")
    assert v["misses"] == 0, f"the car advanced {v['misses']} times without the controller's answer"
    assert s.reference.read_bytes() == s.truth.read_bytes(), \
        (f"the two-process trace differs from the virtual-bus run ({v['arming_cycles']} arming cycles): "
         f"{first_difference(s.reference, s.truth)}")
    assert v["fallback_events"] == 0 and v["cycles"] == 200
    assert not v["e2e_errors"] and not c["e2e_errors"], (v["e2e_errors"], c["e2e_errors"])
    # the controller listened before the car's first frame
    assert c["frames_received"]["VEH_IMU"] == v["frames_sent"]["VEH_IMU"]
    # a port never receives its own frames
    assert not any(name.startswith("VEH_") for name in v["frames_received"])
    assert not any(name.startswith("TVC_") for name in c["frames_received"])


def test_candump_recording_decodes_and_passes_e2e(lockstep_session: Session) -> None:
    """``candump -L`` recorded the session: every frame is one of our DBC's messages with its DLC, a correct CRC
    and in-range signals; each message's alive counter runs in sequence (INITIAL on its first frame, OK on every
    other); candump saw exactly the frames both nodes sent, and everything the car logged."""
    s = lockstep_session
    assert s.car_rc == 0 and s.ctrl_rc == 0, s.car_err + s.ctrl_err
    assert s.candump_rc == 0, f"candump exit status {s.candump_rc}"
    frames = list(read_log(s.candump))
    assert len(frames) > 1000
    codec = Codec()
    statuses: dict[str, list[E2EStatus]] = defaultdict(list)
    for i, f in enumerate(frames):
        assert not f.is_error_frame and not f.is_remote_frame and not f.is_extended_id, f"frame {i}: {f}"
        assert f.channel == CH, f"frame {i} on {f.channel}"
        # a constant receive time: the counter sequence alone is checked (no E2E timeouts from candump's clock)
        d = codec.decode(f.arbitration_id, f.data, 0.0)
        assert d is not None, f"frame {i}: ID 0x{f.arbitration_id:03X} with {len(f.data)} bytes is not in our DBC"
        assert d.status is not E2EStatus.WRONG_CRC, f"frame {i} ({d.name}): wrong CRC: {f.data.hex()}"
        assert d.record is not None and not d.out_of_range, f"frame {i} ({d.name}): out of range {d.out_of_range}"
        statuses[d.name].append(d.status)
    for name, sts in statuses.items():
        assert sts[0] is E2EStatus.INITIAL, f"{name}: first frame {sts[0].name}"
        bad = Counter(x.name for x in sts[1:] if x is not E2EStatus.OK)
        assert not bad, f"{name}: counter out of sequence in {dict(bad)} of {len(sts)} frames"
    sent = Counter(read_json(s.car_json)["frames_sent"]) + Counter(read_json(s.ctrl_json)["frames_sent"])
    assert {n: len(v) for n, v in statuses.items()} == dict(sent)
    # every frame the car logged (sent and received) is on the bus as candump saw it
    on_bus = Counter((f.arbitration_id, f.data) for f in frames)
    car = Counter((f.arbitration_id, f.data) for f in read_log(s.car_log))
    assert car and not car - on_bus
    print(f"candump: {len(frames)} frames, " + ", ".join(f"{n} {len(v)}" for n, v in sorted(statuses.items())))


# ------------------------------------------------------------------------------------------------- real time
def test_realtime_demo_over_vcan_reports_latency(tmp_path: Path) -> None:
    """A real-time run between two OS processes over vcan0 completes and reports its round-trip latency."""
    summary = tmp_path / "rt.json"
    cycles = round(2.0 / RT_PERIOD)
    proc = subprocess.run(tvhil(
        "demo", "step-steer", "--duration", "2", "--controller", "off", "--interface", "socketcan", "--channel",
        CH, "--realtime", "--period", str(RT_PERIOD), "--summary-json", str(summary),
    ), capture_output=True, text=True, timeout=RUN_S)
    assert proc.returncode == 0, proc.stderr
    v = read_json(summary)["vehicle"]
    lat = v["latency"]
    print(proc.stdout)
    print(f"vcan real time ({RT_PERIOD * 1e3:g} ms period{', emulated CPU' if EMULATED else ''}): latency p50 "
          f"{lat['p50_us']} us, p99 {lat['p99_us']} us over {lat['n']} of {v['cycles']} cycles (null: no answered "
          f"cycle); misses {v['misses']}")
    assert v["cycles"] == cycles
    assert {"n", "p50_us", "p99_us", "max_us"} <= set(lat)
    if EMULATED:
        # An emulated CPU is 10-40x slow: the car's plant alone takes about a period per period, so it misses its
        # deadlines and answered cycles are rare (often none): the run must complete and report, nothing more.
        assert lat["n"] == 0 or 0 < lat["p50_us"] < 1e6 * RT_PERIOD
    else:
        assert lat["n"] > 0.75 * cycles and 0 < lat["p50_us"] < 10_000


# ------------------------------------------------------------------------------------------- cansend injection
def bad_torque_frame(codec: Codec) -> str:
    """A TVC_TORQUE_CMD with a strongly asymmetric torque request and a wrong CRC, as ``cansend`` writes it."""
    fid, data = codec.encode(TorqueCmdFrame(-800.0, 800.0, 0), counter=0)
    bad = bytes([data[0] ^ 0x5A]) + data[1:]
    return f"{fid:03X}#{bad.hex().upper()}"


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_cansend_bad_crc_torque_frames_are_rejected(mode: str, tmp_path: Path) -> None:
    """Torque commands with a wrong CRC injected with ``cansend`` while the simulated car runs are counted and
    ignored by its inverters: WRONG_CRC >= the number injected, every applied command still the controller's
    equal split (T_RL == T_RR with ``--controller off``; the injected frames ask for -800/+800 N m)."""
    need_tools("cansend")
    if mode == "realtime" and EMULATED:
        pytest.skip("real-time car under CPU emulation cannot keep its 10 ms deadlines (it would not read the "
                    "injected frames in time); the lockstep variant checks the same on this machine")
    n_bad = 5
    codec = Codec()
    frame = bad_torque_frame(codec)
    timing = ["--lockstep"] if mode == "lockstep" else ["--realtime", "--period", str(RT_PERIOD)]
    bus = ["--interface", "socketcan", "--channel", CH]
    car_json, ctrl_json, truth = tmp_path / "car.json", tmp_path / "ctrl.json", tmp_path / "car.csv"
    steer: list[float] = []
    rejects: list[int] = []

    def on_frame(name: str, rec: object) -> None:
        if isinstance(rec, SteeringFrame):
            steer.append(rec.steer_wheel_rad)
        elif isinstance(rec, MotorStatusFrame):
            rejects.append(rec.reject_count)

    def watch(pred: Callable[[], bool], timeout_s: float, what: str, car: Bg) -> None:
        t_end = time.monotonic() + timeout_s
        while not pred():
            assert car.alive(), car.describe()
            assert time.monotonic() < t_end, f"timed out after {timeout_s:g} s waiting for {what}"
            drain(port, codec, time.monotonic() + 0.2, on_frame)

    watched = (codec.frame_id(SteeringFrame), codec.frame_id(MotorStatusFrame))
    with listener(CH, *watched) as port, \
            background("tvc", tvhil("run", *bus, *timing, "--controller", "off", "--summary-json", str(ctrl_json)),
                       tmp_path) as ctrl, \
            background("car", tvhil("sim", "step-steer", "--duration", "60", *bus, *timing, "--start-timeout",
                                    str(START_S), "--summary-json", str(car_json), "--out", str(truth)),
                       tmp_path) as car:
        # running: the step steer starts at t = 1 s of simulated time, so the car is past arming
        watch(lambda: any(abs(a) > math.radians(1.0) for a in steer), START_S + 60, "the car's step steer", car)
        for _ in range(n_bad):
            subprocess.run(["cansend", CH, frame], check=True, capture_output=True, timeout=30)
            time.sleep(0.05)
        # the car reports its own reject count in VEH_MOTOR_STATUS
        watch(lambda: bool(rejects) and rejects[-1] >= n_bad, 120, f"VEH_MOTOR_STATUS reject count {n_bad}", car)
        assert car.stop() == 0, car.describe()
        assert ctrl.stop() == 0, ctrl.describe()
    v = read_json(car_json)
    print(f"{mode}: car ran {v['cycles']} cycles, commands applied {v['commands_applied']}, "
          f"rejected {v['commands_rejected']}, misses {v['misses']}, fallbacks {v['fallback_events']}")
    assert v["commands_rejected"].get("WRONG_CRC", 0) >= n_bad
    tr = Trace.read_csv(truth)
    assert len(tr) >= v["cycles"] > 0
    diff = max(abs(a - b) for a, b in zip(tr["t_rl_cmd_nm"], tr["t_rr_cmd_nm"]))
    assert diff < 1e-9, f"an asymmetric torque command was applied (max |T_RL - T_RR| = {diff:g} N m)"
    if mode == "lockstep" and not EMULATED:  # nothing the injection did disturbed the lockstep exchange
        # (under CPU emulation a process may stall past the car's lockstep wait: a miss not caused by it)
        assert v["misses"] == 0 and v["fallback_events"] == 0 and v["commands_applied"] == v["cycles"]


# --------------------------------------------------------------------------------------- link down and up
def sensor_frames(codec: Codec) -> list[tuple[int, bytes]]:
    """One cycle of the car's frames (straight ahead at 80 km/h, 300 N m requested), VEH_IMU last."""
    vx = 80 / 3.6
    recs = [SteeringFrame(0.0, 0.0), SpeedFrame(vx), WheelSpeedsFrame(vx, vx, vx, vx), DriverFrame(300.0, True),
            MotorStatusFrame(150.0, 150.0, False, 0), ImuFrame(0.0, 0.0, 0.0)]
    return [codec.encode(r) for r in recs]


def test_controller_survives_link_down_and_up(tmp_path: Path) -> None:
    """``ip link set vcan1 down`` / ``up`` while ``tvhil run --realtime`` serves a car (this test, sending the
    car's frames every period): safe state while the link is down, back to normal after it returns, and the
    process keeps running and exits 0 on SIGTERM."""
    need_interface(CH_FLAP)
    ctrl_json = tmp_path / "ctrl.json"
    codec = Codec()
    modes: list[tuple[str, int]] = []  # (phase, mode) of every TVC_STATUS seen
    phase = "start"
    send_errors = 0

    def on_frame(name: str, rec: object) -> None:
        if isinstance(rec, TvStatusFrame):
            modes.append((phase, rec.mode))

    def normal(ph: str, n: int = 5) -> bool:
        """The last ``n`` statuses seen in phase ``ph`` are all out of the safe state."""
        seen = [m for p, m in modes if p == ph]
        return len(seen) >= n and all(m != Mode.DEGRADED for m in seen[-n:])

    def run_car(until: Callable[[], bool], timeout_s: float, what: str, ctrl: Bg) -> None:
        nonlocal send_errors
        t_end = time.monotonic() + timeout_s
        t_next = time.monotonic()
        while not until():
            assert ctrl.alive(), f"the controller died during phase {phase!r}: {ctrl.describe()}"
            assert time.monotonic() < t_end, f"timed out after {timeout_s:g} s waiting for {what} " \
                                             f"(statuses: {Counter(modes)})"
            for fid, data in sensor_frames(codec):
                try:
                    port.send(fid, data)
                except BusError:
                    send_errors += 1
                    break
            t_next += RT_PERIOD
            drain(port, codec, max(t_next, time.monotonic() + 0.001), on_frame)

    with listener(CH_FLAP, codec.frame_id(TvStatusFrame)) as port, \
            background("tvc", tvhil("run", "--interface", "socketcan", "--channel", CH_FLAP, "--realtime",
                                    "--period", str(RT_PERIOD), "--controller", "off",
                                    "--summary-json", str(ctrl_json)), tmp_path) as ctrl:
        try:
            # the controller is up once it sends (in real time it runs its cycles with or without the car)
            t_end = time.monotonic() + START_S
            while not modes:
                assert ctrl.alive(), ctrl.describe()
                assert time.monotonic() < t_end, f"no TVC_STATUS from tvhil run within {START_S:g} s"
                drain(port, codec, time.monotonic() + 0.2, on_frame)
            phase = "up"
            run_car(lambda: normal("up"), 60, "normal mode with the car running", ctrl)
            set_link(CH_FLAP, False)
            phase = "down"
            t_down = time.monotonic() + (2.0 if EMULATED else 0.5)
            run_car(lambda: time.monotonic() >= t_down, 30, "the end of the link loss", ctrl)
        finally:
            set_link(CH_FLAP, True)
        phase = "after"
        run_car(lambda: normal("after"), 60, "recovery after the link came back", ctrl)
        rc = ctrl.stop()
        assert rc == 0, ctrl.describe()
    s = read_json(ctrl_json)
    seen = Counter((p, Mode(m).name) for p, m in modes)
    print(f"link down/up: statuses by phase {dict(seen)}; test car's sends refused while down: {send_errors}; "
          f"controller degraded_events {s['degraded_events']}, missed_triggers {s['missed_triggers']}, "
          f"bus_errors {s.get('bus_errors')}, cycles {s['cycles']}")
    assert send_errors >= 1  # the link really was down
    after = [m for p, m in modes if p == "after"]
    # it went to its safe state while the link was down (and stays there until 10 good cycles after it returns)
    assert after[0] == Mode.DEGRADED, "the controller was not in its safe state when the link came back"
    assert Mode.DEGRADED not in after[-5:]
    # each safe-state episode is counted: the link loss, and the start before the car's frames if there was one
    started_degraded = any(m == Mode.DEGRADED for p, m in modes if p in ("start", "up"))
    assert s["degraded_events"] >= 1 + started_degraded and s["missed_triggers"] >= 3
    assert s.get("bus_errors", 1) >= 1  # its sends (and one receive) failed while the link was down


# ---------------------------------------------------------------------------- canplayer: a real car's log live
def replay_help_status() -> int:
    """The exit status of ``tvhil replay --help``, in this process (a new interpreter costs tens of seconds under
    CPU emulation): 0 once the command exists."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            return main(["replay", "--help"])
        except SystemExit as exc:  # argparse's --help
            return exc.code if isinstance(exc.code, int) else 1


def test_canplayer_rav4_log_live_matches_offline_replay(tmp_path: Path) -> None:
    """``canplayer vcan0=can0`` plays the Toyota RAV4 log onto vcan0 while ``tvhil run --dbc --map`` runs live
    against it: every live torque command equals, byte for byte (counter, echo, CRC), the command ``tvhil replay``
    computes offline from the frames the live controller received (its ``--log``); when none was lost and no
    trigger was late, those are the log's own frames and the commands equal ``tvhil replay LOG``'s."""
    need_tools("canplayer")
    if not RAV4_LOG.is_file() or not RAV4_DBC.is_file():
        pytest.skip(f"{RAV4_LOG.parent} is absent: the shared data folder is not beside this checkout")
    status = replay_help_status()
    if status != 0 or not RAV4_MAP.is_file():
        pytest.skip(f"`tvhil replay` is not built yet (issue 7): `tvhil replay --help` exited {status}"
                    + ("" if RAV4_MAP.is_file() else f", and {RAV4_MAP.relative_to(REPO)} is missing"))
    codec = Codec()
    cmd_id, status_id = codec.frame_id(TorqueCmdFrame), codec.frame_id(TvStatusFrame)
    excerpt = tmp_path / "rav4.log"
    with open(RAV4_LOG) as src, open(excerpt, "w") as dst:
        for i, line in enumerate(src):
            if i >= RAV4_FRAMES:
                break
            dst.write(line)
    played = list(read_log(excerpt))
    mapping = ["--dbc", str(RAV4_DBC), "--map", str(RAV4_MAP)]
    live, live_json = tmp_path / "live.log", tmp_path / "live.json"
    cmds, cmds_json = tmp_path / "cmds.log", tmp_path / "cmds.json"
    before = raw_sockets(CH)
    with background("tvc", tvhil("run", "--interface", "socketcan", "--channel", CH, *mapping, "--log", str(live),
                                 "--realtime", "--summary-json", str(live_json)), tmp_path) as ctrl:
        # meanwhile (while that process starts), the offline replay of the log itself
        rep = subprocess.run(tvhil("replay", str(excerpt), *mapping, "--out", str(cmds),
                                   "--summary-json", str(cmds_json)), capture_output=True, text=True, timeout=RUN_S)
        assert rep.returncode == 0, rep.stderr
        wait_for(lambda: raw_sockets(CH) > before or not ctrl.alive(), START_S, "tvhil run to open vcan0")
        assert ctrl.alive(), ctrl.describe()
        time.sleep(1.0)  # bus open (the DBC, map and controller are loaded before it): let the node enter its loop
        with listener(CH, cmd_id) as port:
            play = subprocess.run(["canplayer", "-I", str(excerpt), f"{CH}=can0"], capture_output=True, text=True,
                                  timeout=RUN_S)
            assert play.returncode == 0, play.stderr
            # a slow controller works off its queued frames after the player ends: it is done once it runs cycles
            # on the missing trigger, which repeat the last echo counter
            echoes: list[int] = []

            def on_cmd(name: str, rec: object) -> None:
                if isinstance(rec, TorqueCmdFrame):
                    echoes.append(rec.echo_counter)

            t_end = time.monotonic() + RUN_S
            while not (len(echoes) >= 8 and len(set(echoes[-8:])) == 1):
                assert ctrl.alive(), ctrl.describe()
                assert time.monotonic() < t_end, "tvhil run did not finish the played frames"
                drain(port, codec, time.monotonic() + 0.2, on_cmd)
        assert ctrl.stop() == 0, ctrl.describe()
    frames = list(read_log(live))
    # python-can marks frames looped back on this host as sent (MSG_DONTROUTE), so the IDs tell which are ours
    rx = [f for f in frames if f.arbitration_id not in (cmd_id, status_id)]
    live_cmd = [f.data for f in frames if f.arbitration_id == cmd_id]
    assert rx, "tvhil run received nothing"
    # the received frames are the played ones, in order and unaltered; a loaded machine may drop some from the
    # receiving socket (the comparison below holds whatever was lost: it replays what was received)
    key = [(f.arbitration_id, f.data) for f in played]
    got = [(f.arbitration_id, f.data) for f in rx]
    k = lost = 0
    for item in got:
        while k < len(key) and key[k] != item:
            k, lost = k + 1, lost + 1
        assert k < len(key), "a received frame is not in the played log in that order"
        k += 1
    received = tmp_path / "received.log"
    write_log(received, rx)
    off_out, off_json = tmp_path / "offline.log", tmp_path / "offline.json"
    assert main(["replay", str(received), *mapping, "--out", str(off_out), "--summary-json", str(off_json)]) == 0
    off_cmd = [f.data for f in read_log(off_out) if f.arbitration_id == cmd_id]
    off = read_json(off_json)
    print(f"canplayer: {len(played)} frames played, {len(got)} received by tvhil run ({lost} lost), "
          f"{off['triggered']} triggers, {off['missed']} missed; {len(live_cmd)} live commands, "
          f"{len(off_cmd)} replayed")
    assert lost <= 0.1 * len(played), f"{lost} of {len(played)} frames lost"
    assert off["triggered"] > 100 and len(live_cmd) > len(off_cmd)  # then the cycles after the log, the last one
    assert live_cmd[:len(off_cmd)] == off_cmd
    log_cmd = [f.data for f in read_log(cmds) if f.arbitration_id == cmd_id]
    if got == key and off["missed"] == 0:
        assert log_cmd == off_cmd, "tvhil replay of the log differs from the replay of the frames received"
        print("  every played frame received, no trigger late: the live commands equal `tvhil replay LOG`'s")
    else:
        print("  (frames missed or a trigger late: `tvhil replay LOG` itself is not comparable)")
