"""The simulated car on the bus (`tvhil sim`): sends its sensors, checks and applies the controller's torque
commands, falls back when they stop; lockstep or real time. Design notes: docs/design/sim.md."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

from sim.inverter_safety import InverterLimits, Violation, check_command, violation_names
from sim.plant import compile_kernel
from sim.vehicle import SimulatedVehicle
from sim.vehicle_telemetry import VehicleTelemetry
from tvhil.node.clock import Clock, LogicalClock, collect_young, frozen_heap, lockstep_spin_s
from tvhil.can.codec import (
    Codec,
    DriverFrame,
    ImuFrame,
    MotorStatusFrame,
    Record,
    SpeedFrame,
    SteeringFrame,
    TorqueCmdFrame,
    TvStatusFrame,
    WheelSpeedsFrame,
)
from tvhil.control.base import equal_split
from tvhil.can.e2e import E2EStatus
from tvhil.errors import BusError
from tvhil.node.linkreport import CycleTimes, latency_summary, node_summary
from tvhil.signals import ControllerStatus, Mode, VehicleInputs
from tvhil.telemetry.sink import NullSink, TelemetrySink
from tvhil.stats import LogHistogram, latency_histogram
from tvhil.can.transport import PortLike

_APPLY = frozenset({E2EStatus.OK, E2EStatus.OK_SOME_LOST})
#: E2E statuses whose command goes through the safety check (an INITIAL one only resynchronises if it passes)
_CHECK = _APPLY | {E2EStatus.INITIAL}
#: the sensor messages in the order they go out each cycle (VEH_IMU, the trigger, last)
_SENSORS = ("VEH_STEERING", "VEH_SPEED", "VEH_WHEEL_SPEEDS", "VEH_DRIVER", "VEH_MOTOR_STATUS", "VEH_IMU")


@dataclass
class VehicleNodeReport:
    """Counters of one simulated-car run."""

    cycles: int = 0
    commands_applied: int = 0
    commands_rejected: Counter[str] = field(default_factory=Counter)
    #: checks failed by the commands the inverters' safety check refused (``mz``, ``tsum``, ``rate``)
    safety_refusals: Counter[str] = field(default_factory=Counter)
    fallback_cycles: int = 0
    fallback_events: int = 0
    misses: int = 0
    arming_cycles: int = 0
    #: real time: whole periods lost to overruns (a cycle more than half a period late moves the schedule to now
    #: instead of catching up with triggers closer than half a period, which a controller ignores as too early)
    skipped_periods: int = 0
    bus_errors: int = 0
    run_wall_s: float = 0.0
    run_cpu_s: float = 0.0
    #: cycles at which a run of cycles without a valid command began, and at which the fallback started
    missing_starts: list[int] = field(default_factory=list)
    fallback_starts: list[int] = field(default_factory=list)
    #: largest wheel-torque change of the first command applied after each fallback, N m
    takeover_steps_nm: list[float] = field(default_factory=list)
    #: round-trip latency of each answered cycle, s (bounded: a histogram at 1 %, exact max and count)
    latency_s: LogHistogram = field(default_factory=latency_histogram)
    #: real time only: when each answer arrived, counted from the start of its period, s (the deadline is one
    #: period: a miss is an answer later than that or none; this is the slack the misses come out of)
    answer_at_s: LogHistogram = field(default_factory=latency_histogram)


class VehicleNode:
    """See the design notes."""

    def __init__(
        self,
        port: PortLike,
        codec: Codec,
        car: SimulatedVehicle,
        clock: Clock,
        *,
        lockstep: bool,
        sink: TelemetrySink | None = None,
        fallback_after_cycles: int = 3,
        command_timeout_s: float = 2.0,
        dead_timeout_s: float = 0.02,
        status_grace_s: float = 0.25,
        spin_s: float | None = None,
        start_timeout_s: float = 15.0,
        inverter_limits: InverterLimits | None = None,
        echo_window: int = 2,
    ) -> None:
        self.port = port
        self.codec = codec
        self.car = car
        self.clock = clock
        self.lockstep = lockstep
        self.sink = sink or NullSink()
        self.fallback_after = fallback_after_cycles
        self.command_timeout_s = command_timeout_s
        self.dead_timeout_s = dead_timeout_s
        #: polling before blocking in lockstep under a real-time scheduler (tvhil.node.clock.lockstep_spin_s)
        self.spin_s = 0.0 if not lockstep else lockstep_spin_s(True) if spin_s is None else spin_s
        self.status_grace_s = status_grace_s
        self.start_timeout_s = start_timeout_s
        self.report = VehicleNodeReport()
        self.period_s = car.control_dt_s
        period_ms = self.period_s * 1e3
        infos = {i.name: i for i in codec.message_info()}
        self._every: dict[str, int] = {
            name: max(1, int(round((infos[name].cycle_time_ms or period_ms) / period_ms)))
            for name in _SENSORS
        }
        # the cycle's trigger goes every control period whatever its DBC cycle time (at 1 kHz the controller runs
        # every 1 ms on VEH_IMU; the other sensors keep their DBC cycle times)
        self._every["VEH_IMU"] = 1
        self._sensor_ids = {name: codec.frame_id(name) for name in _SENSORS}
        self._cycle = 0
        self._missing = 0
        self.in_fallback = False
        self._applied = (0.0, 0.0)
        self._reject_count = 0
        self.inverter_limits = inverter_limits or InverterLimits.for_vehicle(car.params, self.period_s)
        self._safety_count = 0
        #: VEH_IMU counters of the last ``echo_window`` triggers sent, newest last: a command must answer one of them
        self.echo_window = echo_window
        self._recent_echoes: list[int] = []
        self._safety_reason = Violation.NONE  # checks failed since the last VEH_MOTOR_STATUS frame
        #: anchors of the rate check: (torques, cycle) of the last command that passed the checks and of the last
        #: VEH_MOTOR_STATUS frame sent (cycle -1: none yet)
        self._plausible: tuple[tuple[float, float], int] = ((0.0, 0.0), -1)
        self._reported: tuple[tuple[float, float], int] = ((0.0, 0.0), -1)
        self._ctrl_status = ControllerStatus(mode=Mode.OFF)
        self._armed = False
        self._armed_at = 0.0  # the node's clock when the last arming trigger was sent, s
        self._heard = False
        self._t0 = 0.0
        #: the next cycle's sensor frames, sampled and encoded at the end of the last cycle (None: sample at the start)
        self._staged: list[tuple[Record, int, bytes]] | None = None
        self.telemetry = VehicleTelemetry(self.sink, car)
        #: where the run loop's time goes (summary ``cycle_breakdown_us``): sensing, building and encoding the
        #: frames and decoding the answers, the port's sends and receives, the plant's period (with its trace rows),
        #: telemetry; the port's waits for the controller
        self.times = CycleTimes("sense", "codec", "transport", "plant", "telemetry")

    # ----------------------------------------------------------------------------------------- sending
    def _sensor_records(self, s: VehicleInputs) -> list[tuple[str, Record]]:
        ws = s.wheel_speeds_mps
        return [
            ("VEH_STEERING", SteeringFrame(s.steer_wheel_rad, s.steer_wheel_rate_radps)),
            ("VEH_SPEED", SpeedFrame(max(s.vx_mps, 0.0))),
            ("VEH_WHEEL_SPEEDS", WheelSpeedsFrame(abs(ws[0]), abs(ws[1]), abs(ws[2]), abs(ws[3]))),
            ("VEH_DRIVER", DriverFrame(s.torque_sum_nm, s.tv_enable)),
            ("VEH_MOTOR_STATUS", self._motor_status()),
            ("VEH_IMU", ImuFrame(s.yaw_rate_rps, s.ax_mps2, s.ay_mps2)),
        ]

    def _motor_status(self) -> MotorStatusFrame:
        """VEH_MOTOR_STATUS: the motors' torques now, the fallback flag, the wrapping counts of rejected commands
        and of commands refused by the safety check, the checks failed since the previous frame."""
        st = self.car.state
        return MotorStatusFrame(st.t_rl_nm, st.t_rr_nm, self.in_fallback, self._reject_count & 0xFF,
                                self._safety_count & 0xFF, int(self._safety_reason))

    def _due_records(self, s: VehicleInputs) -> list[tuple[str, Record]]:
        """The records of the messages due this cycle, in :meth:`_sensor_records` order (only those are built)."""
        every = self._every
        cyc = self._cycle
        if cyc % every["VEH_STEERING"] == 0 and cyc % every["VEH_SPEED"] == 0 and cyc % every["VEH_DRIVER"] == 0 \
                and cyc % every["VEH_WHEEL_SPEEDS"] == 0 and cyc % every["VEH_MOTOR_STATUS"] == 0:
            return self._sensor_records(s)
        return self._some_records(s)

    def _some_records(self, s: VehicleInputs) -> list[tuple[str, Record]]:
        """The due subset of :meth:`_sensor_records` (VEH_IMU is due every cycle)."""
        every = self._every
        cyc = self._cycle
        out: list[tuple[str, Record]] = []
        if cyc % every["VEH_STEERING"] == 0:
            out.append(("VEH_STEERING", SteeringFrame(s.steer_wheel_rad, s.steer_wheel_rate_radps)))
        if cyc % every["VEH_SPEED"] == 0:
            out.append(("VEH_SPEED", SpeedFrame(max(s.vx_mps, 0.0))))
        if cyc % every["VEH_WHEEL_SPEEDS"] == 0:
            ws = s.wheel_speeds_mps
            out.append(("VEH_WHEEL_SPEEDS", WheelSpeedsFrame(abs(ws[0]), abs(ws[1]), abs(ws[2]), abs(ws[3]))))
        if cyc % every["VEH_DRIVER"] == 0:
            out.append(("VEH_DRIVER", DriverFrame(s.torque_sum_nm, s.tv_enable)))
        if cyc % every["VEH_MOTOR_STATUS"] == 0:
            out.append(("VEH_MOTOR_STATUS", self._motor_status()))
        out.append(("VEH_IMU", ImuFrame(s.yaw_rate_rps, s.ax_mps2, s.ay_mps2)))  # every cycle
        return out

    def _stage_sensors(self, s: VehicleInputs) -> list[tuple[Record, int, bytes]]:
        """Build and encode the messages due this cycle from the sensor values ``s``: (record, frame id, payload) in
        sending order. The E2E counters advance here, so the staged frames must then be sent (:meth:`_send_staged`)."""
        encode = self.codec.encode
        t = time.perf_counter()
        staged = []
        for _name, rec in self._due_records(s):
            fid, data = encode(rec, clip=True)
            staged.append((rec, fid, data))
        self.times.parts["codec"] += time.perf_counter() - t
        return staged

    def _send_staged(self, staged: list[tuple[Record, int, bytes]]) -> int:
        """Send staged frames; returns the VEH_IMU counter sent (-1 if none was due)."""
        echo = -1
        send = self.port.send
        t = time.perf_counter()
        for rec, fid, data in staged:
            try:
                send(fid, data)
            except BusError:
                self.report.bus_errors += 1
            if isinstance(rec, ImuFrame):
                echo = data[1] & 0x0F
                self._recent_echoes = (self._recent_echoes + [echo])[-self.echo_window:]
            elif isinstance(rec, MotorStatusFrame):
                self._safety_reason = Violation.NONE  # reported
                self._reported = ((rec.torque_rl_nm, rec.torque_rr_nm), self._cycle)
        self.times.parts["transport"] += time.perf_counter() - t
        return echo

    def _sample_and_stage(self) -> list[tuple[Record, int, bytes]]:
        """Sample the car's sensors now and stage the frames due this cycle."""
        t = time.perf_counter()
        s = self.car.sense()
        self.times.parts["sense"] += time.perf_counter() - t
        return self._stage_sensors(s)

    # --------------------------------------------------------------------------------------- receiving
    def _collect(self, echo: int, deadline_s: float, t_sent: float) -> TorqueCmdFrame | None:
        """Receive until the command that answers ``echo`` or the deadline; the newest valid command or None
        (lockstep and real time alike: the deadline is the lockstep timeout or, in real time, the next period).

        ``self._heard`` tells whether any CRC-correct command echoing ``echo`` arrived (INITIAL included).
        """
        newest: TorqueCmdFrame | None = None
        answered = False
        self._heard = False
        spin_until = t_sent + self.spin_s
        parts = self.times.parts
        clock = time.perf_counter
        while True:
            now = clock()
            left = deadline_s - now
            if left <= 0:
                break
            try:
                if now < spin_until:  # poll (yielding the CPU) before blocking: no wake-up latency
                    frame = self.port.recv(0.0)
                    if frame is None:
                        time.sleep(0)
                        parts["transport"] += clock() - now
                        continue
                else:
                    frame = self.port.recv(left)
            except BusError:
                self.report.bus_errors += 1
                time.sleep(min(left, self.period_s))  # the interface is gone: no command this cycle
                break
            t1 = clock()
            parts["transport"] += t1 - now
            if frame is None:
                break
            d = self.codec.decode(frame.arbitration_id, frame.data, self.clock.now(), is_extended_id=frame.is_extended_id)
            parts["codec"] += clock() - t1
            if d is None:
                continue
            if isinstance(d.record, TvStatusFrame) and d.status in _APPLY:
                if self.lockstep:
                    # the controller sends its status right before the command of the same cycle: once the
                    # status is here, a command that does not follow within the grace was lost on the way
                    deadline_s = min(deadline_s, time.perf_counter() + self.status_grace_s)
                r = d.record
                self._ctrl_status = ControllerStatus(
                    mode=Mode(r.mode) if r.mode in Mode._value2member_map_ else Mode.FAULT, faults=r.faults,
                    mz_demand_nm=r.mz_demand_nm, solver_status=r.solver_status, solver_iterations=r.solver_iterations,
                    step_time_s=r.step_time_s,
                )
                continue
            if d.name != "TVC_TORQUE_CMD":
                continue
            rec = d.record
            if isinstance(rec, TorqueCmdFrame) and rec.echo_counter == echo:
                self._heard = True
            if d.status not in _CHECK or rec is None or d.out_of_range or not isinstance(rec, TorqueCmdFrame):
                self._reject("OUT_OF_RANGE" if d.out_of_range else d.status.name)
                continue
            if rec.echo_counter not in self._recent_echoes:
                self.codec.reject(d)  # an old answer (a replay): the genuine command with this counter may follow
                self._reject("STALE_ECHO")
                continue
            violation = self._check(rec)
            if violation:
                self.codec.reject(d)  # the genuine command with this counter is still to come
                self._reject("SAFETY")
                self.report.safety_refusals.update(violation_names(violation))
                self._safety_count += 1
                self._safety_reason |= violation
                continue
            self._plausible = ((rec.torque_rl_nm, rec.torque_rr_nm), self._cycle)
            if d.status not in _APPLY:
                self._reject(d.status.name)
                continue
            newest = rec
            if rec.echo_counter == echo:
                answered = True
                self.report.latency_s.append(time.perf_counter() - t_sent)
                if self._armed and not self.lockstep:
                    self.report.answer_at_s.append(self.clock.now() - (self._t0 + self._cycle * self.period_s))
                # answered: in real time too, the plant advances now and the node sleeps to the next period
                # (frames still to come are taken by the next cycle's collection), so the next sensor frames
                # go out on time instead of after this cycle's plant steps
                break
        if not answered:
            self.report.misses += 1
        return newest

    def _reject(self, why: str) -> None:
        self.report.commands_rejected[why] += 1
        self._reject_count += 1

    def _check(self, cmd: TorqueCmdFrame) -> Violation:
        """The inverters' safety check of one command against the driver's request and the two anchors of the
        controller's commands: the last command that passed the checks, and the torques the last VEH_MOTOR_STATUS
        frame reported (which a starting controller, or one taking over from the fallback, steps from)."""
        (cmd_nm, cmd_cycle), (reported_nm, reported_cycle) = self._plausible, self._reported
        anchors = []
        if cmd_cycle >= 0:  # that command and this one: one step per period between them (at least one)
            anchors.append((cmd_nm, max(self._cycle - cmd_cycle, 1)))
        if reported_cycle >= 0:  # sent at the start of its cycle: one step from it in that cycle
            anchors.append((reported_nm, self._cycle - reported_cycle + 1))
        return check_command(self.inverter_limits, cmd.torque_rl_nm, cmd.torque_rr_nm, self.car.torque_sum_nm,
                             anchors)

    # ------------------------------------------------------------------------------------------- cycles
    def _arm(self, should_stop: Callable[[], bool]) -> None:
        """Send cycle-0 sensors every period until a valid command answers (time frozen)."""
        t_end = time.perf_counter() + self.start_timeout_s
        while time.perf_counter() < t_end and not should_stop():
            staged = self._sample_and_stage()
            t_sent = time.perf_counter()
            self._armed_at = self.clock.now()
            echo = self._send_staged(staged)
            self.report.arming_cycles += 1
            self._collect(echo, t_sent + max(self.period_s, 0.05), t_sent)
            if self._heard:
                self._armed = True
                self.report.misses = 0
                self.report.latency_s.clear()
                self.report.answer_at_s.clear()
                self.report.commands_rejected.clear()
                self.report.safety_refusals.clear()
                self._reject_count = self._safety_count = 0
                self._safety_reason = Violation.NONE
                self.times.start(getattr(self.port, "wait_s", None))  # the run loop's figures only
                return
        if should_stop():
            return
        raise BusError(f"no valid torque command from the controller within {self.start_timeout_s:g} s")

    def run_cycle(self) -> None:
        """One control period: send the sensor frames, collect the command, apply it, advance, then sample and
        encode the next period's frames (so that at a period's start only the sends remain before the controller
        has its trigger: the values are the same, the car's state at the period's start, which the plant's step
        has just computed)."""
        car = self.car
        parts = self.times.parts
        staged = self._staged if self._staged is not None else self._sample_and_stage()
        self._staged = None
        t_sent = time.perf_counter()
        echo = self._send_staged(staged)
        if self.lockstep:
            collect_young(self._cycle)  # while the controller works on the frames just sent
        if self.lockstep:
            # a live controller gets the long timeout; once the inverters have fallen back (the controller is dead
            # or cut off) only the short one, until it answers again, so a lockstep run without a controller still
            # moves at full speed while a slow one (an emulated CPU, a loaded machine) is waited for
            wait = self.command_timeout_s if self._missing < self.fallback_after else self.dead_timeout_s
        else:  # the window closes when the next period starts
            wait = self._t0 + (self._cycle + 1) * self.period_s - self.clock.now()
        cmd = self._collect(echo, t_sent + wait, t_sent)
        rep = self.report
        if cmd is not None:
            self._missing = 0
            new = (cmd.torque_rl_nm, cmd.torque_rr_nm)
            if self.in_fallback:
                # the step from the torques the motors were applying (what VEH_MOTOR_STATUS reported this cycle)
                st = car.state
                rep.takeover_steps_nm.append(max(abs(new[0] - st.t_rl_nm), abs(new[1] - st.t_rr_nm)))
            self.in_fallback = False
            self._applied = new
            rep.commands_applied += 1
        else:
            self._missing += 1
            if self._missing == 1:
                rep.missing_starts.append(self._cycle)
            if self._missing >= self.fallback_after:
                if not self.in_fallback:
                    rep.fallback_events += 1
                    rep.fallback_starts.append(self._cycle)
                self.in_fallback = True
        if self.in_fallback:
            rep.fallback_cycles += 1
            t_rl, t_rr = equal_split(car.torque_sum_nm, car.params)
        else:
            t_rl, t_rr = self._applied
        t0 = time.perf_counter()
        car.advance(t_rl, t_rr, self._ctrl_status)
        t1 = time.perf_counter()
        self._cycle += 1
        rep.cycles += 1
        self.telemetry.on_cycle(self)
        parts["plant"] += t1 - t0
        parts["telemetry"] += time.perf_counter() - t1
        if not car.done:
            self._staged = self._sample_and_stage()
        if isinstance(self.clock, LogicalClock):
            self.clock.advance(self.period_s)
        elif not self.lockstep:
            collect_young(self._cycle)  # in the slack before the next period
            late = self.clock.now() - (self._t0 + self._cycle * self.period_s)
            if late > 0.5 * self.period_s:
                # overran by more than half a period: the schedule moves to now (the next period starts at once and
                # the later ones a period apart); catching up would send triggers closer than half a period, which
                # the controller ignores as EARLY
                self._t0 += late
                self.report.skipped_periods += int(late // self.period_s)
            self.clock.sleep_until(self._t0 + self._cycle * self.period_s)

    def run(self, should_stop: Callable[[], bool] = lambda: False) -> VehicleNodeReport:
        """Arm, then run the maneuver to its end (or until ``should_stop()``)."""
        # every kernel the car calls, compiled (or loaded from numba's cache) before arming, whatever the clock: left
        # to the first period it stalls it by 0.1 s to seconds (a cold compile: longer). A real-time loop would start
        # by missing; in lockstep, the controller watches for a lost car on the wall clock (car_lost_s), and a stall
        # beyond it re-arms the controller mid-run, so a run that compiled differed from the same run with the
        # kernels cached (test_lockstep_runs_are_bit_identical, run first in a fresh process after a kernel change)
        compile_kernel()
        with frozen_heap():
            self._arm(should_stop)
            self._t0 = self.clock.now()
            if self._armed and not self.lockstep and not isinstance(self.clock, LogicalClock):
                # real time: the first period starts one period after the arming trigger the controller answered
                # (a trigger within half a period of the last is EARLY to it, ignored: the first cycles missed)
                self._t0 = max(self._t0, self._armed_at + self.period_s)
                self.clock.sleep_until(self._t0)
            w0, c0 = time.perf_counter(), time.process_time()
            while not self.car.done and not should_stop():
                self.run_cycle()
            self.report.run_wall_s = time.perf_counter() - w0
            self.report.run_cpu_s = time.process_time() - c0
            self.times.stop(getattr(self.port, "wait_s", None))
        return self.report

    def summary(self) -> dict[str, Any]:
        """JSON-able counters of this node (frames, E2E, inverter protection, latency, misses)."""
        rep = self.report
        return node_summary(
            self.codec, self.port.frames_sent, self.port.frames_received,
            cycles=rep.cycles, commands_applied=rep.commands_applied,
            commands_rejected=dict(rep.commands_rejected), fallback_cycles=rep.fallback_cycles,
            fallback_events=rep.fallback_events, misses=rep.misses, arming_cycles=rep.arming_cycles,
            skipped_periods=rep.skipped_periods,
            latency=latency_summary(rep.latency_s), answer_after_period_start=latency_summary(rep.answer_at_s),
            lockstep=self.lockstep, period_s=self.period_s,
            bus_errors=rep.bus_errors, missing_starts=rep.missing_starts, fallback_starts=rep.fallback_starts,
            takeover_steps_nm=rep.takeover_steps_nm, e2e_counts=self.codec.e2e_counts(),
            safety_refusals=dict(rep.safety_refusals),
            run_wall_s=rep.run_wall_s, run_cpu_s=rep.run_cpu_s,
            cycle_breakdown_us=self.times.per_cycle_us(rep.run_wall_s, rep.cycles),
            sim_s_per_wall_s=(rep.cycles * self.period_s / rep.run_wall_s) if rep.run_wall_s > 0 else 0.0,
        )
