"""The controller node and its car (issue 19, items 4 and 7): a car that is lost, a new car on the same controller,
and triggers that must not run a cycle (a wrong CRC, copies, more than one per period).

The in-process tests run one controller node (lockstep, python-can's virtual bus) against cars that come and go on
its bus, and an attacker that sends VEH_IMU frames of its own right behind each genuine one.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from dataclasses import replace
from typing import Callable

import numpy as np
import pytest

from sim.maneuvers import constant
from sim.scenario import Scenario
from sim.vehicle import TRUTH_COLUMNS, SimulatedVehicle
from sim.vehicle_node import VehicleNode
from tvhil.node.clock import LogicalClock
from tvhil.can.codec import Codec, DriverFrame, ImuFrame, SpeedFrame, SteeringFrame, TorqueCmdFrame, WheelSpeedsFrame
from tvhil.control.factory import make_controller
from tvhil.control.base import Controller
from tvhil.node.controller_node import ControllerNode, NodeConfig
from tvhil.can.e2e import E2EStatus
from tvhil.config.vehicle import VehicleParams
from tvhil.config.sensors import SensorParams
from tvhil.signals import ControllerOutput, ControllerStatus, Mode, VehicleInputs
from tvhil.can.transport import BusConfig, Frame, PortLike, PortWrapper, open_bus

from tests.doubles import CapturePort

_channels = itertools.count()
V = 80 / 3.6


class _Bench:
    """One controller node serving a private virtual bus from a thread; cars drive on it one after another."""

    def __init__(self, params: VehicleParams, controller: Controller, config: NodeConfig) -> None:
        self.params = params
        self.channel = f"tvhil-triggers-{os.getpid()}-{next(_channels)}"
        self.port = open_bus(BusConfig("virtual", self.channel))
        self.node = ControllerNode(self.port, Codec(), controller, params, LogicalClock(), config=config)
        self._done = threading.Event()
        self._errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            self.node.run(self._done.is_set)
        except BaseException as exc:  # re-raised in the test's thread
            self._errors.append(exc)

    def drive(
        self, scenario: Scenario, wrap: Callable[[PortLike], PortLike] | None = None,
    ) -> tuple[VehicleNode, SimulatedVehicle]:
        """A new car (own port, codec and clock: E2E counters from 0) drives ``scenario`` to its end, lockstep."""
        car = scenario.vehicle(control_dt_s=0.01)
        port = open_bus(BusConfig("virtual", self.channel))
        try:
            vnode = VehicleNode(wrap(port) if wrap else port, Codec(), car, LogicalClock(), lockstep=True)
            vnode.run()
        finally:
            port.close()
        return vnode, car

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=10.0)
        self.port.close()
        if self._errors:
            raise self._errors[0]


def _cycles(params: VehicleParams, car: SimulatedVehicle) -> tuple[np.ndarray, np.ndarray]:
    """Per control cycle (the last plant step of each): the controller's mode and the commanded M_z, N m."""
    tr = car.trace
    idx = np.arange(9, len(tr), 10)
    c = params.track_rear_m / (2 * params.rolling_radius_m)
    return tr["mode"][idx], c * (tr["t_rr_cmd_nm"][idx] - tr["t_rl_cmd_nm"][idx])


def _straight(params: VehicleParams, duration_s: float) -> Scenario:
    sc = Scenario.from_options(params, "constant", 80.0, duration_s=duration_s)
    sc.maneuver = constant(params, V, amplitude_deg=0.0, duration_s=duration_s)
    return sc


# ------------------------------------------------------------------------------------ item 4: lost car, new car
def test_a_new_car_meets_a_reset_controller(params: VehicleParams) -> None:
    """Car A drives a step steer to a steady turn (the LQR commanding 0.9 kN m at its end), then stops; car B
    starts on the same bus, with the same controller node object, driving straight. The node notices that car A is
    gone (no trigger for car_lost_s), forgets it, and car B meets a reset controller in its safe state: M_z = 0 for
    the recovery's cycles, then the fresh controller's own output for a straight road (|M_z| < 50 N m throughout).
    (Before: the controller stayed ACTIVE and commanded up to 3.8 kN m on car B, SAFETY_CLIP | ALLOC_SAT.)"""
    p = replace(params, sensors=SensorParams.ideal())
    cfg = NodeConfig(period_s=0.01, lockstep=True, car_lost_s=2.5)  # above the car's 2 s command timeout
    bench = _Bench(p, make_controller("lqr", p, mu=1.0), cfg)
    try:
        _, car_a = bench.drive(Scenario.from_options(p, "step-steer", 80.0, duration_s=2.0))
        # car A is gone: wait for the node to say so (a bounded wait for a condition, not a timed assertion)
        t_end = time.monotonic() + 20.0
        while getattr(bench.node.report, "car_lost_events", 0) == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        vb, car_b = bench.drive(_straight(p, 1.0))
    finally:
        bench.close()
    mode_a, mz_a = _cycles(p, car_a)
    assert mode_a[-1] == Mode.ACTIVE and mz_a[-1] > 500.0  # car A's controller state is anything but "straight"
    mode_b, mz_b = _cycles(p, car_b)
    assert vb.report.misses == 0 and vb.report.fallback_events == 0
    assert np.abs(mz_b).max() < 50.0, np.abs(mz_b).max()
    # the safe state for the recovery's first 9 good cycles, the car's arming cycle the first of them
    k = cfg.recover_after_cycles - 1 - vb.report.arming_cycles
    assert np.all(mode_b[:k] == Mode.DEGRADED) and np.all(mz_b[:k] == 0.0) and mode_b[k] != Mode.DEGRADED
    rep = bench.node.report
    assert rep.car_lost_events == 1 and rep.degraded_events == 1
    assert bench.node.summary()["car_lost_events"] == 1


class _Windup:
    """A controller double with state: its yaw moment grows by 100 N m every step until it is reset."""

    name = "windup"

    def __init__(self, params: VehicleParams) -> None:
        self.p = params
        self.mz = 0.0
        self.resets = 0

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        self.mz += 100.0
        d = self.mz * self.p.rolling_radius_m / self.p.track_rear_m
        half = 0.5 * inputs.torque_sum_nm
        return ControllerOutput(half - d, half + d, ControllerStatus(mode=Mode.ACTIVE, mz_demand_nm=self.mz))

    def reset(self) -> None:
        self.mz = 0.0
        self.resets += 1


_RECORDS = (SteeringFrame(0.0, 0.0), SpeedFrame(22.0), WheelSpeedsFrame(22.0, 22.0, 22.0, 22.0),
            DriverFrame(400.0, True), ImuFrame(0.0, 0.0, 0.0))


def _feed(car: Codec, node: ControllerNode) -> None:
    """One sensor cycle of a car (its codec keeps its alive counters) into the node, VEH_IMU last."""
    for rec in _RECORDS:
        node.handle_frame(*car.encode(rec))


def _commands(params: VehicleParams, port: CapturePort) -> list[float]:
    """M_z of every torque command the node sent, N m."""
    rx = Codec()
    c = params.track_rear_m / (2 * params.rolling_radius_m)
    out = []
    for fid, data in port.sent:
        d = rx.decode(fid, data)
        if d is not None and isinstance(d.record, TorqueCmdFrame):
            out.append(c * (d.record.torque_rr_nm - d.record.torque_rl_nm))
    return out


def test_lockstep_counter_jump_is_a_new_car(params: VehicleParams) -> None:
    """Lockstep, no pause at all: car B's counters restart at 0 after car A's reached 5 (a jump of 10 > the E2E
    receiver's 2). Its first trigger is out of sequence and runs no cycle (as a replayed frame would: no reason yet
    to drop the car); its second, in sequence with the first, re-locks the E2E receiver onto the new sequence: a new
    car. The node forgets car A (controller reset, E2E receivers unsynchronised) and answers B's trigger from the
    safe state (M_z = 0) for the recovery's cycles, then with a controller that starts from zero, not from car A's
    600 N m."""
    cfg = NodeConfig(period_s=0.01, lockstep=True, recover_after_cycles=5)
    port = CapturePort()
    ctrl = _Windup(params)
    node = ControllerNode(port, Codec(), ctrl, params, LogicalClock(), config=cfg)  # type: ignore[arg-type]
    car_a, car_b = Codec(), Codec()
    for _ in range(6):
        _feed(car_a, node)
    assert _commands(params, port) == pytest.approx([100, 200, 300, 400, 500, 600], abs=1.0)
    n_sent = len(port.sent)
    _feed(car_b, node)  # counter 0 after 5
    assert len(port.sent) == n_sent  # no cycle
    assert node.report.car_lost_events == 0 and ctrl.resets == 0
    assert dict(node.report.ignored_triggers) == {"WRONG_SEQUENCE": 1}
    _feed(car_b, node)  # counter 1: the receiver re-locks onto car B's sequence
    assert node.report.car_lost_events == 1 and ctrl.resets == 1
    for _ in range(6):
        _feed(car_b, node)
    assert node.codec.receivers["VEH_IMU"].counts[E2EStatus.INITIAL] == 2  # car A's first frame and car B's 3rd
    mz = _commands(params, port)[6:]
    assert mz == pytest.approx([0, 0, 0, 0, 0, 100, 200], abs=1.0)
    assert node.report.car_lost_events == 1 and node.report.degraded_events == 1


def test_lockstep_one_replayed_trigger_does_not_lose_the_car(params: VehicleParams) -> None:
    """Lockstep: one VEH_IMU of 8 cycles ago replayed once between two genuine ones is out of sequence and runs no
    cycle, and that is all: the car is not lost, the controller keeps its state, the genuine triggers go on."""
    port = CapturePort()
    ctrl = _Windup(params)
    node = ControllerNode(port, Codec(), ctrl, params, LogicalClock(),  # type: ignore[arg-type]
                          config=NodeConfig(period_s=0.01, lockstep=True))
    car = Codec()
    imus = []
    for _ in range(10):
        for rec in _RECORDS:
            fid, data = car.encode(rec)
            node.handle_frame(fid, data)
        imus.append((fid, data))
    node.handle_frame(*imus[1])  # the trigger of 8 cycles before the last
    for _ in range(3):
        _feed(car, node)
    assert dict(node.report.ignored_triggers) == {"WRONG_SEQUENCE": 1}
    assert node.report.car_lost_events == 0 and ctrl.resets == 0 and node.report.degraded_events == 0
    assert _commands(params, port) == pytest.approx([100.0 * k for k in range(1, 14)], abs=1.0)


class _ManualClock:
    """The node's clock in real-time mode, moved by the test (not a LogicalClock: the node does not advance it)."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)


class _SilentBus(CapturePort):
    """A bus on which the car went silent: every receive waits out its timeout on the manual clock."""

    def __init__(self, clock: _ManualClock) -> None:
        super().__init__()
        self.clock = clock

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        self.clock.t += timeout_s or 0.0
        return None


def test_realtime_car_lost_after_car_lost_s(params: VehicleParams) -> None:
    """Real time: the car falls silent; the missed-trigger cycles degrade at the 3rd as before, and once no trigger
    came for car_lost_s (0.1 s, 10 periods) the car is lost, once; a new car's first trigger then runs a cycle on
    a reset controller (M_z = 0 in the safe state)."""
    clock = _ManualClock()
    port = _SilentBus(clock)
    ctrl = _Windup(params)
    cfg = NodeConfig(period_s=0.01, lockstep=False, car_lost_s=0.1)
    node = ControllerNode(port, Codec(), ctrl, params, clock, config=cfg)  # type: ignore[arg-type]
    car = Codec()
    for _ in range(3):
        _feed(car, node)
        clock.t += 0.01
    assert node.report.cycles == 3 and ctrl.mz == 300.0
    node.run(lambda: False, max_cycles=3 + 30, final_command=False)
    rep = node.report
    assert rep.missed_triggers == 30 and rep.degraded_events == 1 and rep.car_lost_events == 1 and ctrl.resets == 1
    n_sent = len(port.sent)
    _feed(Codec(), node)  # a new car
    assert rep.cycles == 34 and node.degraded and _commands(params, port)[-1] == pytest.approx(0.0, abs=1e-6)
    assert len(port.sent) == n_sent + 2  # its status and its command
    assert node.codec.receivers["VEH_IMU"].status is E2EStatus.INITIAL


# ------------------------------------------------------------------------------------ item 7: bad or extra triggers
class _Attacker(PortWrapper):
    """The car's port, and an attacker on the same bus (a port of its own) that sends ``n`` VEH_IMU frames right
    behind each genuine one: ``forge(genuine payload, k)`` makes the k-th."""

    def __init__(self, port: PortLike, attacker: PortLike, forge: Callable[[bytes, int], bytes], n: int) -> None:
        super().__init__(port)
        self.attacker = attacker
        self.forge = forge
        self.n = n
        self.imu_id = Codec().frame_id(ImuFrame)
        self.injected = 0

    def send(self, fid: int, data: bytes, *, is_extended_id: bool = False) -> object:
        out = self.port.send(fid, data)
        if fid == self.imu_id:
            for k in range(self.n):
                self.attacker.send(fid, self.forge(data, k))
                self.injected += 1
        return out


def _bad_crc(data: bytes, k: int) -> bytes:
    return bytes([data[0] ^ (1 << (k % 8))]) + data[1:]


def _copy(data: bytes, k: int) -> bytes:
    return data


@pytest.mark.parametrize("attack, forge, reason", [("bad-crc", _bad_crc, "WRONG_CRC"), ("9-copies", _copy, "REPEATED")])
def test_extra_or_bad_triggers_run_no_cycle(params: VehicleParams, attack: str, forge: Callable[[bytes, int], bytes],
                                            reason: str) -> None:
    """An attacker sends 9 VEH_IMU frames behind each genuine one: with a bad CRC, or exact copies (valid CRC, the
    same counter). The controller answers the genuine trigger only: one TVC_TORQUE_CMD (0x0A0) and one TVC_STATUS
    (0x300) per car cycle, every injected frame counted as an ignored trigger by its E2E status, and the car's
    run identical to the run without the attacker. (Before: each frame ran a cycle and sent both frames: 10x the
    traffic, 8.7x measured in the issue.)"""
    sc = Scenario.from_options(params, "step-steer", 80.0, duration_s=1.5)
    cfg = NodeConfig(period_s=0.01, lockstep=True)
    clean = _Bench(params, make_controller("lqr", params, mu=1.0), cfg)
    try:
        _, car_clean = clean.drive(sc)
    finally:
        clean.close()
    bench = _Bench(params, make_controller("lqr", params, mu=1.0), cfg)
    attackers: list[_Attacker] = []
    attacker_port = open_bus(BusConfig("virtual", bench.channel))

    def wrap(port: PortLike) -> PortLike:
        attackers.append(_Attacker(port, attacker_port, forge, 9))
        return attackers[0]

    try:
        vnode, car = bench.drive(sc, wrap)
    finally:
        bench.close()
        attacker_port.close()
    rep = bench.node.report
    car_cycles = vnode.report.cycles + vnode.report.arming_cycles
    assert vnode.report.misses == 0 and vnode.report.fallback_events == 0
    assert rep.cycles == car_cycles == rep.triggered_cycles
    sent = bench.port.frames_sent
    assert sent[0x0A0] == car_cycles + 1  # one per cycle, and the last command at shutdown
    assert sent[0x300] == car_cycles
    assert attackers[0].injected == 9 * car_cycles
    assert dict(rep.ignored_triggers) == {reason: 9 * car_cycles}
    for col in TRUTH_COLUMNS:  # the run's KPIs unharmed: the car did exactly what it did without the attacker
        assert np.array_equal(car.trace[col], car_clean.trace[col]), col


def test_realtime_an_early_forged_trigger_moves_nothing(params: VehicleParams) -> None:
    """Real time: a forged VEH_IMU with a valid CRC and the next counter, 0.4 ms behind the genuine trigger, is
    EARLY; it is refused before the car state takes it, so neither its counter (the E2E reference) nor its yaw rate
    (the inputs) stay: the genuine trigger with that counter one period later runs the cycle, on its own data
    (before: the forgery moved the reference, the genuine trigger was refused as REPEATED, every period)."""
    clock = _ManualClock()
    port = CapturePort()
    seen: list[float] = []

    class _Recorder(_Windup):
        def step(self, inputs: VehicleInputs) -> ControllerOutput:
            seen.append(inputs.yaw_rate_rps)
            return super().step(inputs)

    node = ControllerNode(port, Codec(), _Recorder(params), params, clock,  # type: ignore[arg-type]
                          config=NodeConfig(period_s=0.01, lockstep=False, recover_after_cycles=1))
    car, forger = Codec(), Codec()
    for k in range(6):
        clock.t = 0.01 * k
        _feed(car, node)
        nxt = car.senders["VEH_IMU"].counter  # the counter the car sends next
        clock.t += 0.0004
        node.handle_frame(*forger.encode(ImuFrame(0.5, 0.0, 0.0), nxt))
    assert node.report.cycles == 6 and dict(node.report.ignored_triggers) == {"EARLY": 6}
    assert seen and all(r == 0.0 for r in seen)  # the genuine yaw rate, never the forged 0.5 rad/s


def test_realtime_trigger_spacing_survives_a_clock_stepping_back(params: VehicleParams) -> None:
    """Real time: the receive stamps are the interface's wall clock; when it steps back (NTP), the next genuine
    triggers still run their cycles (before: each was EARLY against the last stamp, until the car counted as lost)."""
    clock = _ManualClock()
    node = ControllerNode(CapturePort(), Codec(), _Windup(params), params, clock,  # type: ignore[arg-type]
                          config=NodeConfig(period_s=0.01, lockstep=False))
    car = Codec()
    imu = ImuFrame(0.0, 0.0, 0.0)
    for k, stamp in enumerate((1000.00, 1000.01, 1000.02, 500.03, 500.04, 500.05)):  # stepped back by 500 s
        clock.t = 0.01 * k
        assert node.handle_frame(*car.encode(imu), stamp_s=stamp), stamp
    assert node.report.cycles == 6 and not node.report.ignored_triggers


def test_realtime_at_most_one_cycle_per_period(params: VehicleParams) -> None:
    """Real time: forged VEH_IMU frames with a valid CRC and the next counters (E2E cannot tell them from the car:
    it is no security) right behind the genuine one run no cycle, being received less than half a period after the
    cycle's trigger (EARLY); the next period's trigger runs one again. The spacing is the frames' receive time
    stamps' when given: two genuine triggers 10 ms apart on the bus that the node handles at once (a backlog) run
    a cycle each."""
    clock = _ManualClock()
    port = CapturePort()
    node = ControllerNode(port, Codec(), _Windup(params), params, clock,  # type: ignore[arg-type]
                          config=NodeConfig(period_s=0.01, lockstep=False))
    car, forger = Codec(), Codec()
    _feed(car, node)
    imu = ImuFrame(0.0, 0.0, 0.0)
    nxt = car.senders["VEH_IMU"].counter
    for k in range(9):  # the car's next counters: the first two OK / OK_SOME_LOST for the E2E receiver
        clock.t += 0.0004
        node.handle_frame(*forger.encode(imu, (nxt + k) % 15))
    ignored = node.report.ignored_triggers
    assert node.report.cycles == 1 and sum(ignored.values()) == 9 and ignored["EARLY"] >= 2
    assert set(ignored) <= {"EARLY", "WRONG_SEQUENCE"}  # refused early, or out of sequence (none moved the state)
    clock.t = 0.01
    _feed(car, node)
    assert node.report.cycles == 2 and len(_commands(params, port)) == 2
    clock.t = 0.05  # a backlog: the node handles two triggers stamped 10 ms apart at once
    for stamp in (100.03, 100.04):
        assert node.handle_frame(*car.encode(imu), stamp_s=stamp)
    assert node.handle_frame(*car.encode(imu), stamp_s=100.042) is False  # and a forged one 2 ms behind
    assert node.report.cycles == 4 and sum(node.report.ignored_triggers.values()) == 10
