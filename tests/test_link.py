"""The CAN link end to end on python-can's virtual bus: lockstep determinism, frame logs, the controller's safe
state on missing inputs, the inverters' fallback on a silent controller, and clean shutdown."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tvhil.lab.link import run_in_process
from sim.scenario import Scenario
from sim.vehicle import TRUTH_COLUMNS
from tvhil.node.clock import LogicalClock
from tvhil.can.codec import Codec, DriverFrame, ImuFrame, SpeedFrame, SteeringFrame, TorqueCmdFrame, WheelSpeedsFrame
from tvhil.control.base import EqualSplit
from tvhil.node.controller_node import ControllerNode, NodeConfig
from tvhil.config.vehicle import VehicleParams
from tvhil.can.transport import BusConfig, read_log, open_bus

from tvhil.signals import ControllerOutput, VehicleInputs

from tests.doubles import FixedMz


def _scenario(params: VehicleParams, maneuver: str = "sine-with-dwell", duration: float | None = 3.0) -> Scenario:
    return Scenario.from_options(params, maneuver, 80.0, duration_s=duration)


def test_lockstep_runs_are_bit_identical(params: VehicleParams) -> None:
    """Two lockstep runs give identical traces, and (with a deterministic controller) equal the frames' content."""
    a = run_in_process(_scenario(params), FixedMz(params, 800.0))
    b = run_in_process(_scenario(params), FixedMz(params, 800.0))
    assert a.vehicle.report.misses == 0 and b.vehicle.report.misses == 0
    assert len(a.car.trace) == 3000
    for col in TRUTH_COLUMNS:
        assert np.array_equal(a.car.trace[col], b.car.trace[col]), col
    # the yaw moment made it through the DBC: 800 N m at 0.1 N m torque resolution
    mz = params.track_rear_m / (2 * params.rolling_radius_m) * (a.car.trace["t_rr_cmd_nm"] - a.car.trace["t_rl_cmd_nm"])
    assert np.abs(mz[10:] - 800.0).max() < params.track_rear_m / (2 * params.rolling_radius_m) * 0.1


class _RecordingFixedMz(FixedMz):
    """FixedMz that keeps the inputs each of its steps decoded from the car's frames."""

    def __init__(self, params: VehicleParams, mz_nm: float) -> None:
        super().__init__(params, mz_nm)
        self.inputs: list[VehicleInputs] = []

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        self.inputs.append(inputs)
        return super().step(inputs)


def test_each_cycle_sends_the_sensors_of_its_own_start(params: VehicleParams) -> None:
    """The car samples and encodes a period's frames at the end of the period before (so that at the period's start
    only the sends remain): what the controller decodes in cycle k must still be the sensors at cycle k's start, as
    a twin car sampled then (stepped with the torques the link's car applied), within the DBC's resolution."""
    scen = _scenario(params, duration=1.0)
    ctl = _RecordingFixedMz(params, 800.0)
    run = run_in_process(scen, ctl)
    assert run.vehicle.report.misses == 0
    twin = scen.vehicle(control_dt_s=0.01)
    tr = run.car.trace
    per = int(round(0.01 / (tr["t_s"][1] - tr["t_s"][0])))  # trace rows (plant steps) per control period
    cycles = len(tr["t_s"]) // per
    arming = run.vehicle.report.arming_cycles
    assert cycles == 100 and len(ctl.inputs) == arming + cycles
    for k in range(-arming, cycles):  # the arming triggers (cycle 0, time frozen), then one per cycle
        s = twin.sense()
        got = ctl.inputs[arming + k]
        assert got.yaw_rate_rps == pytest.approx(s.yaw_rate_rps, abs=math.radians(0.01) / 2 + 1e-9), k  # 0.01 deg/s LSB
        assert got.steer_wheel_rad == pytest.approx(s.steer_wheel_rad, abs=math.radians(0.1)), k
        assert got.torque_sum_nm == pytest.approx(s.torque_sum_nm, abs=0.5), k
        if k >= 0:
            twin.advance(float(tr["t_rl_cmd_nm"][k * per]), float(tr["t_rr_cmd_nm"][k * per]))


def test_frame_log_holds_every_frame(params: VehicleParams, tmp_path: Path) -> None:
    """The car's candump log holds exactly the frames it sent and received, and each decodes with the DBC."""
    log = tmp_path / "car.log"
    run = run_in_process(_scenario(params, duration=1.0), EqualSplit(params), log_path=log)
    frames = list(read_log(log))
    port = run.vehicle.port
    assert len(frames) == sum(port.frames_sent.values()) + sum(port.frames_received.values())
    codec = Codec()
    assert all(codec.decode(f.arbitration_id, f.data) is not None for f in frames)
    asc = tmp_path / "car.asc"
    run = run_in_process(_scenario(params, duration=0.5), EqualSplit(params), log_path=asc)
    port = run.vehicle.port
    assert len(list(read_log(asc))) == sum(port.frames_sent.values()) + sum(port.frames_received.values())


def _feed(codec: Codec, node: ControllerNode, params: VehicleParams, drop_steering: bool) -> None:
    """One sensor cycle into the node, as the car would send it (VEH_IMU last)."""
    recs = [
        SteeringFrame(0.2, 0.0), SpeedFrame(22.0), WheelSpeedsFrame(22.0, 22.0, 22.0, 22.0),
        DriverFrame(400.0, True), ImuFrame(0.1, 0.0, 2.0),
    ]
    for rec in recs:
        fid, data = codec.encode(rec)
        if drop_steering and isinstance(rec, SteeringFrame):
            continue
        node.handle_frame(fid, data)


class _CapturePort:
    """A port double: records what the node sends (the node's only bus call in lockstep handle_frame)."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.frames_sent: dict[int, int] = {}
        self.frames_received: dict[int, int] = {}

    def send(self, fid: int, data: bytes) -> None:
        self.sent.append((fid, data))


def test_safe_state_on_missing_inputs(params: VehicleParams) -> None:
    """Steering frames missing: hold for 2 cycles, DEGRADED from the 3rd, M_z ramped to 0 at the configured rate,
    back to normal after recover_after good cycles."""
    cfg = NodeConfig(period_s=0.01, lockstep=True, degrade_after_cycles=3, recover_after_cycles=5, mz_ramp_nmps=50000.0)
    port = _CapturePort()
    node = ControllerNode(port, Codec(), FixedMz(params, 1500.0), params, LogicalClock(), config=cfg)  # type: ignore[arg-type]
    car = Codec()
    rx = Codec()
    cmds: list[TorqueCmdFrame] = []

    def last_cmd() -> TorqueCmdFrame:
        fid, data = [s for s in port.sent if s[0] == rx.frame_id(TorqueCmdFrame)][-1]
        d = rx.decode(fid, data)
        assert d is not None and isinstance(d.record, TorqueCmdFrame)
        return d.record

    scale = params.track_rear_m / (2 * params.rolling_radius_m)
    for _ in range(3):
        _feed(car, node, params, drop_steering=False)
    assert not node.degraded
    mz0 = scale * (last_cmd().torque_rr_nm - last_cmd().torque_rl_nm)
    assert mz0 == pytest.approx(1500.0, abs=1.0)
    modes = []
    for k in range(8):
        _feed(car, node, params, drop_steering=True)
        modes.append(node.degraded)
        cmds.append(last_cmd())
    assert modes[:2] == [False, False] and all(modes[2:])
    mz = [scale * (c.torque_rr_nm - c.torque_rl_nm) for c in cmds]
    assert mz[0] == pytest.approx(mz0, abs=1.0) and mz[1] == pytest.approx(mz0, abs=1.0)  # hold last
    step = cfg.mz_ramp_nmps * cfg.period_s
    assert mz[2] == pytest.approx(mz0 - step, abs=1.0)
    assert mz[4] == pytest.approx(0.0, abs=1.0)  # 1500 -> 0 in 3 steps of 500
    assert cmds[-1].torque_rl_nm + cmds[-1].torque_rr_nm == pytest.approx(400.0, abs=0.2)  # T_sum kept
    for k in range(5):
        _feed(car, node, params, drop_steering=False)
        assert node.degraded == (k < 4)
    assert node.report.degraded_events == 1


def test_inverters_fall_back_when_the_controller_goes_silent(params: VehicleParams) -> None:
    """The controller stops answering after 50 cycles: the inverters apply an equal split of T_sum from the 3rd
    missing cycle on (30 ms at 100 Hz), and count the event."""
    run = run_in_process(
        _scenario(params, "step-steer", duration=1.0), FixedMz(params, 1000.0), controller_max_cycles=52,
        controller_crashes=True,
    )
    rep = run.vehicle.report
    assert rep.fallback_events == 1
    tr = run.car.trace
    diff = tr["t_rr_cmd_nm"] - tr["t_rl_cmd_nm"]
    cycles = np.arange(len(tr)) // 10  # 10 plant steps per control cycle
    # the controller answered the arming cycle + 51 run cycles: cycles 0..50 carry M_z
    assert np.all(np.abs(diff[cycles <= 50]) > 100)
    # cycles 51, 52 hold the last command, 53 on is the equal split
    assert np.all(np.abs(diff[(cycles > 50) & (cycles < 53)]) > 100)
    assert np.all(diff[cycles >= 53] == 0.0)
    assert rep.misses == 100 - 51
    assert rep.fallback_cycles == 100 - 53


def test_unknown_interface_is_one_line_error(params: VehicleParams) -> None:
    from tvhil.errors import UsageError

    with pytest.raises(UsageError) as ei:  # bad input (exit status 2), not a bus that failed to open
        open_bus(BusConfig("no_such_interface", "x"))
    assert "no_such_interface" in str(ei.value) and "\n" not in str(ei.value)


def test_a_real_time_overrun_skips_periods_instead_of_bursting(params: VehicleParams) -> None:
    """Real time: the car's plant stalls 0.15 s once (a page fault, a compile, a loaded host). The loop skips the
    periods it lost and re-bases its schedule, as a real-time task does; it does not send those periods' sensor
    frames back to back, which the controller would ignore as EARLY (within half a period of the last trigger) and
    the link would miss for as long as the catch-up lasted. The first period also starts a period after the arming
    trigger, so the start is not EARLY either."""
    import time

    sc = _scenario(params, duration=1.0)
    stalled: list[bool] = []

    def stall_once(advance):  # type: ignore[no-untyped-def]
        def wrapped(*args, **kwargs):  # type: ignore[no-untyped-def]
            if len(stalled) == 0 and wrapped.calls == 30:
                stalled.append(True)
                time.sleep(0.15)  # the stimulus: a stalled period
            wrapped.calls += 1
            return advance(*args, **kwargs)
        wrapped.calls = 0
        return wrapped

    real_vehicle = sc.vehicle

    def vehicle_with_stall(*args, **kwargs):  # type: ignore[no-untyped-def]
        car = real_vehicle(*args, **kwargs)
        car.advance = stall_once(car.advance)
        return car

    sc.vehicle = vehicle_with_stall  # type: ignore[method-assign]
    run = run_in_process(sc, EqualSplit(params), lockstep=False)
    v, c = run.vehicle.report, run.controller.report
    assert stalled
    assert v.skipped_periods >= 12, v.skipped_periods   # 0.15 s lost at 10 ms: 14 periods, less the slack
    assert c.ignored_triggers.get("EARLY", 0) <= 1, dict(c.ignored_triggers)
    assert v.misses <= 3, (v.misses, v.missing_starts)
    # when each answer came, from its period's start: after its round trip (the trigger leaves at or after the
    # period's start) and within the period (a later one is a miss, not an answer); one per answered cycle
    ans, lat = v.answer_at_s, v.latency_s
    assert ans.count == lat.count > 50
    assert ans.quantile(0.5) >= 0.99 * lat.quantile(0.5) and ans.min >= 0.99 * lat.min  # 1 % histogram bins
    assert ans.max <= 0.01 + 1e-3


def test_the_car_loads_its_kernels_before_arming_whatever_its_clock(params: VehicleParams,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """In lockstep too (a logical clock), the car compiles or loads every kernel before its first frame: the
    controller's lost-car watch runs on the wall clock, and a kernel loaded in the first period (seconds when it
    compiles) outlasted it, so the first lockstep run after a kernel change differed from the next one."""
    import sim.vehicle_node as vehicle_node

    events: list[str] = []
    real = vehicle_node.compile_kernel
    monkeypatch.setattr(vehicle_node, "compile_kernel", lambda: (events.append("compile"), real())[1])
    real_send = vehicle_node.VehicleNode._send_staged

    def send(self, staged):  # type: ignore[no-untyped-def]
        events.append("send")
        return real_send(self, staged)

    monkeypatch.setattr(vehicle_node.VehicleNode, "_send_staged", send)
    run = run_in_process(_scenario(params, duration=0.2), EqualSplit(params))
    assert isinstance(run.vehicle.clock, LogicalClock)
    assert events[0] == "compile" and events.count("compile") == 1 and "send" in events
