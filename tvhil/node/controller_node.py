"""The controller process's node (`tvhil run`): frames in, control law, torque command and status out, with
the safe state and the lost-car rule. Design notes: docs/design/node.md."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

from tvhil.node.carstate import TRIGGER, CarState
from tvhil.node.clock import Clock, LogicalClock, collect_young, frozen_heap, lockstep_spin_s
from tvhil.can.codec import Codec, TorqueCmdFrame, TvStatusFrame
from tvhil.control.base import Controller, equal_split
from tvhil.errors import BusError, TvhilError
from tvhil.node.linkreport import CycleTimes, node_summary
from tvhil.config.vehicle import VehicleParams
from tvhil.node.safety import OutputSafety, SafetyLimits
from tvhil.signals import ControllerOutput, ControllerStatus, Fault, Mode, VehicleInputs
from tvhil.telemetry.sink import NullSink, TelemetrySink
from tvhil.stats import LogHistogram, percentiles, step_time_histogram
from tvhil.can.transport import PortLike

#: in real time, a valid trigger received less than this many periods after the last cycle's trigger runs no cycle
MIN_TRIGGER_SPACING = 0.5


@dataclass(frozen=True)
class NodeConfig:
    """Timing and safe-state settings of the controller node.

    Attributes:
        period_s: control period, s (the car's VEH_IMU cycle).
        lockstep: the car waits for each answer; no wall-clock deadlines shape the output.
        degrade_after_cycles: consecutive bad input cycles before the safe state.
        recover_after_cycles: consecutive good cycles before leaving the safe state.
        mz_ramp_nmps: rate at which the yaw moment is ramped to zero in the safe state, N m/s.
        idle_timeout_s: in lockstep, the longest one wait for a frame blocks (the stop request is checked between
            waits), s.
        car_lost_s: no valid trigger for this long: the car is lost (design notes), s. Wall time in lockstep:
            longer than the car's lockstep command timeout (2 s), which a live car waits out for a lost answer
            before its next cycle, and shorter than two of them, so a live car is lost by time exactly when its
            trigger counter jumped beyond the E2E receiver's limit (2 lost triggers or more).
        safety_mz_max_nm: the output safety layer's |M_z| limit, N m (the torque and rate limits are the motors').
        status_every_cycles: send TVC_STATUS every this many cycles; None: its DBC cycle time over ``period_s``
            (at least 1: every cycle at 100 Hz; every 10th at 1 kHz, which keeps a 1 kHz loop's bus load down).
        spin_s: lockstep only: after each command, poll the bus this long before blocking; None: 1 ms under a
            real-time scheduling policy, else 0 (:func:`tvhil.node.clock.lockstep_spin_s`).
    """

    period_s: float = 0.01
    lockstep: bool = False
    degrade_after_cycles: int = 3
    recover_after_cycles: int = 10
    mz_ramp_nmps: float = 20000.0
    idle_timeout_s: float = 0.5
    car_lost_s: float = 3.0
    safety_mz_max_nm: float = 5000.0
    status_every_cycles: int | None = None
    spin_s: float | None = None


@dataclass
class ControllerNodeReport:
    """Counters of one controller run.

    ``ignored_triggers``: VEH_IMU frames that ran no cycle, per reason (their E2E status name, or EARLY: within
    half a period of the last cycle's trigger, real time); ``car_lost_events``: times the car was lost.
    """

    cycles: int = 0
    triggered_cycles: int = 0
    missed_triggers: int = 0
    ignored_triggers: Counter[str] = field(default_factory=Counter)
    car_lost_events: int = 0
    degraded_cycles: int = 0
    degraded_events: int = 0
    held_cycles: int = 0
    bus_errors: int = 0
    run_wall_s: float = 0.0
    run_cpu_s: float = 0.0
    #: wall time of each step, us (bounded: a histogram at 1 %, exact max and count)
    step_time_us: LogHistogram = field(default_factory=step_time_histogram)


class ControllerNode:
    """See the design notes. ``controller`` must be reset-able; ``params`` gives t_r, r_e and motor limits."""

    def __init__(
        self,
        port: PortLike,
        codec: Codec,
        controller: Controller,
        params: VehicleParams,
        clock: Clock,
        sink: TelemetrySink | None = None,
        config: NodeConfig | None = None,
    ) -> None:
        self.port = port
        self.codec = codec
        self.controller = controller
        self.params = params
        self.clock = clock
        self.sink = sink or NullSink()
        self.cfg = config or NodeConfig()
        self.carstate = CarState(codec, period_s=self.cfg.period_s)
        self.report = ControllerNodeReport()
        self._bad = 0
        self._good = 0
        self.degraded = False
        self._last_cmd = (0.0, 0.0)
        self._last_tsum = 0.0
        self._last_status = ControllerStatus(mode=Mode.OFF)
        self._mz_scale = params.track_rear_m / (2.0 * params.rolling_radius_m)
        self.safety = OutputSafety(
            SafetyLimits.for_vehicle(params, self.cfg.period_s, self.cfg.safety_mz_max_nm), self._mz_scale
        )
        self._sent: tuple[float, float] | None = None
        self._cmd_id = codec.frame_id(TorqueCmdFrame)
        self._status_id = codec.frame_id(TvStatusFrame)
        if self.cfg.status_every_cycles is not None:
            self._status_every = max(1, self.cfg.status_every_cycles)
        else:
            st_ms = next(i.cycle_time_ms for i in codec.message_info() if i.name == codec.message_name(TvStatusFrame))
            self._status_every = max(1, int(round((st_ms or 10) / (self.cfg.period_s * 1e3))))
        # a NullSink takes nothing: the 30-signal dict of every cycle is not even built
        self._log_on = not isinstance(self.sink, NullSink)
        self.spin_s = 0.0 if not self.cfg.lockstep else (
            lockstep_spin_s(True) if self.cfg.spin_s is None else self.cfg.spin_s)
        self._spin_until = 0.0
        # the car: heard since the start or the last loss, and when its last valid trigger came (on _watch: wall
        # time in lockstep, whose logical clock stands still without triggers; the node's clock in real time)
        self.has_car = False
        self._watch: Callable[[], float] = time.perf_counter if self.cfg.lockstep else self.clock.now
        self._trigger_at = 0.0
        self._trigger_stamp = 0.0  # receive time stamp of the last cycle's trigger (real time's spacing), s
        #: where the run loop's time goes (summary ``cycle_breakdown_us``): the control step (inputs, control law,
        #: output safety), decoding and encoding frames, the port's receives and sends; the port's waits
        self.times = CycleTimes("control", "codec", "transport")

    # ------------------------------------------------------------------------------------------ one cycle
    def cycle(self, echo: int, triggered: bool) -> ControllerOutput:
        """Run one control cycle and send the command and status frames."""
        t0 = time.perf_counter()
        now = self.clock.now()
        inputs, faults = self.carstate.cycle(now)
        rep = self.report
        rep.cycles += 1
        if triggered:
            rep.triggered_cycles += 1
        else:
            rep.missed_triggers += 1
        if inputs.valid:
            self._good += 1
            self._bad = 0
            self._last_tsum = inputs.torque_sum_nm
        else:
            self._bad += 1
            self._good = 0
        if self.degraded and self._good >= self.cfg.recover_after_cycles:
            self.degraded = False
            self.controller.reset()
        if not self.degraded and self._bad >= self.cfg.degrade_after_cycles:
            self.degraded = True
            rep.degraded_events += 1
        if self.degraded:
            out = self._safe_state(faults)
            rep.degraded_cycles += 1
        elif not inputs.valid:
            rep.held_cycles += 1
            st = self._last_status
            out = ControllerOutput(self._last_cmd[0], self._last_cmd[1], ControllerStatus(
                mode=st.mode, faults=faults, mz_demand_nm=st.mz_demand_nm, mz_achieved_nm=st.mz_achieved_nm,
                solver_status=5,
            ))
        else:
            out = self.controller.step(inputs)
            out.status.faults |= faults
        self._guard(out)
        step_s = time.perf_counter() - t0
        out.status.step_time_s = step_s
        self.times.parts["control"] += step_s
        self._send(out, echo)
        collect_young(rep.cycles)  # while the car applies the command
        if self.spin_s:
            self._spin_until = time.perf_counter() + self.spin_s
        rep.step_time_us.append(step_s * 1e6)
        self._last_cmd = (out.torque_rl_nm, out.torque_rr_nm)
        self._last_status = out.status
        if self._log_on:
            self._log(now, inputs, out)
        return out

    def _guard(self, out: ControllerOutput) -> None:
        """The output safety layer: clip ``out`` in place into the limits, relative to the previous command sent
        (at start-up, and while the inverters report their fallback, i.e. do not apply our commands: relative to the
        torques they report applying, so a (re)started controller takes over without a step), flag SAFETY_CLIP,
        and tell the control law what was really sent."""
        cs = self.carstate
        prev = self._sent
        if cs.motor_torques_nm is not None and (prev is None or cs.motor_fallback):
            prev = cs.motor_torques_nm
        v = self.safety.check(out.torque_rl_nm, out.torque_rr_nm, prev)
        if v.violated:
            out.status.faults |= 1 << Fault.SAFETY_CLIP
            out.torque_rl_nm = v.t_rl_nm
            out.torque_rr_nm = v.t_rr_nm
        self._sent = (out.torque_rl_nm, out.torque_rr_nm)
        sync = getattr(self.controller, "sync_command", None)
        if sync is not None:
            sync(out.torque_rl_nm, out.torque_rr_nm)

    def _safe_state(self, faults: int) -> ControllerOutput:
        """Equal split of the last known T_sum plus the last yaw moment ramped towards zero."""
        t_rl, t_rr = self._last_cmd
        mz = self._mz_scale * (t_rr - t_rl)
        step = self.cfg.mz_ramp_nmps * self.cfg.period_s
        mz = max(mz - step, 0.0) if mz > 0 else min(mz + step, 0.0)
        half = 0.5 * self._last_tsum
        dt = mz / self._mz_scale * 0.5
        lim = self.params.motor
        lo, hi = -lim.peak_regen_torque_nm, lim.peak_traction_torque_nm
        t_rl = min(max(half - dt, lo), hi)
        t_rr = min(max(half + dt, lo), hi)
        status = ControllerStatus(mode=Mode.DEGRADED, faults=faults, mz_demand_nm=mz, mz_achieved_nm=mz, solver_status=5)
        return ControllerOutput(t_rl, t_rr, status)

    def _send(self, out: ControllerOutput, echo: int) -> None:
        try:
            self._send_frames(out, echo)
        except BusError:
            self.report.bus_errors += 1  # the bus went away: keep cycling, the inverters fall back on their own

    def _send_frames(self, out: ControllerOutput, echo: int) -> None:
        """TVC_STATUS first, then TVC_TORQUE_CMD: a car that stops listening on the matching command has the
        same cycle's status already (one frame time of latency, deterministic lockstep traces)."""
        st = out.status
        parts = self.times.parts
        clock = time.perf_counter
        t0 = clock()
        if self._status_every == 1 or (self.report.cycles - 1) % self._status_every == 0:
            status = TvStatusFrame(
                int(st.mode), st.faults & 0xFF, st.mz_demand_nm, min(max(st.solver_status, 0), 6),
                min(max(st.solver_iterations, 0), 255), min(st.step_time_s, 4.095),
            )
            fid, data = self.codec.encode(status, clip=True)
            t1 = clock()
            try:
                self.port.send(fid, data)
            finally:
                t2 = clock()
                parts["codec"] += t1 - t0
                parts["transport"] += t2 - t1
            t0 = t2
        cmd = TorqueCmdFrame(out.torque_rl_nm, out.torque_rr_nm, echo % 15)
        fid, data = self.codec.encode(cmd, clip=True)
        t1 = clock()
        try:
            self.port.send(fid, data)
        finally:
            parts["codec"] += t1 - t0
            parts["transport"] += clock() - t1

    def _log(self, t: float, inputs: VehicleInputs, out: ControllerOutput) -> None:
        s = out.status
        self.sink.scalars("tvc", t, {
            "mode": float(s.mode), "faults": float(s.faults), "r_ref_rps": s.r_ref_rps, "yaw_rate_rps": inputs.yaw_rate_rps,
            "vy_est_mps": s.vy_est_mps, "beta_est_rad": s.beta_est_rad, "mu_est": s.mu_est, "mz_demand_nm": s.mz_demand_nm,
            "mz_achieved_nm": s.mz_achieved_nm, "t_rl_cmd_nm": out.torque_rl_nm, "t_rr_cmd_nm": out.torque_rr_nm,
            "solver_status": float(s.solver_status), "solver_iterations": float(s.solver_iterations),
            "step_time_s": s.step_time_s,
            # telemetry additions (issue 6): the torque bounds per wheel, solver time and step time in us
            "t_rl_min_nm": s.t_min_nm[0], "t_rl_max_nm": s.t_max_nm[0], "t_rr_min_nm": s.t_min_nm[1],
            "t_rr_max_nm": s.t_max_nm[1], "motor_bound_rl_nm": s.motor_bound_nm[0],
            "motor_bound_rr_nm": s.motor_bound_nm[1], "power_bound_rl_nm": s.power_bound_nm[0],
            "power_bound_rr_nm": s.power_bound_nm[1], "friction_bound_rl_nm": s.friction_bound_nm[0],
            "friction_bound_rr_nm": s.friction_bound_nm[1], "mz_ff_nm": s.mz_ff_nm, "mz_fb_nm": s.mz_fb_nm,
            "solve_time_us": s.solve_time_s * 1e6, "step_time_us": s.step_time_s * 1e6,
            "fallback_count": float(s.fallback_count), "steer_wheel_rad": inputs.steer_wheel_rad,
            "vx_mps": inputs.vx_mps, "torque_sum_nm": inputs.torque_sum_nm,
        })

    # ------------------------------------------------------------------------------------------ main loop
    def handle_frame(
        self, arbitration_id: int, data: bytes, is_extended_id: bool = False, stamp_s: float | None = None,
    ) -> bool:
        """Decode one received frame; runs a cycle when it is a valid trigger (design notes). True if a cycle ran.

        ``stamp_s``: the frame's receive time stamp (s, the interface's clock), for the spacing of triggers in real
        time; None: the node's clock.
        """
        t0 = time.perf_counter()
        d = self.codec.decode(arbitration_id, data, self.clock.now(), is_extended_id=is_extended_id)
        self.times.parts["codec"] += time.perf_counter() - t0
        if d is None:
            return False
        now = self._watch()
        stamp = now if stamp_s is None else stamp_s
        if d.name == TRIGGER and self.has_car:
            if self.cfg.lockstep and self.codec.receivers[TRIGGER].relocked:
                self.lose_car()  # a new alive-counter sequence: a new car; this frame is its first trigger
            elif not self.cfg.lockstep and d.status.is_usable \
                    and 0.0 <= stamp - self._trigger_stamp < MIN_TRIGGER_SPACING * self.cfg.period_s:
                # before the car state takes it: an early trigger moves neither the E2E reference nor the inputs
                # (a stamp before the last trigger's is a clock that stepped back, e.g. the interface's wall
                # clock set by NTP: not early, or every trigger would be until the car counted as lost)
                self.codec.reject(d)
                self.report.ignored_triggers["EARLY"] += 1
                return False
        if not self.carstate.on_frame(d):
            if d.name == TRIGGER:
                self.report.ignored_triggers[d.status.name] += 1
            return False
        self.has_car = True
        self._trigger_at = now
        self._trigger_stamp = stamp
        self.cycle(self.carstate.last_echo, triggered=True)
        if isinstance(self.clock, LogicalClock):
            self.clock.advance(self.cfg.period_s)
        return True

    def lose_car(self) -> None:
        """Forget the car (design notes): safe state with M_z = 0 and T_sum = 0 (the lost car's driver request is
        no request for the next car), the control law and the output safety's previous command reset, every message
        missing and every E2E receiver unsynchronised. Counted in ``car_lost_events``."""
        rep = self.report
        rep.car_lost_events += 1
        self.has_car = False
        if not self.degraded:
            self.degraded = True
            rep.degraded_events += 1
        self._good = 0
        self._bad = 0
        self.controller.reset()
        self.carstate.reset()
        self._last_tsum = 0.0
        self._last_cmd = equal_split(0.0, self.params)
        self._sent = None
        self._last_status = ControllerStatus(mode=Mode.DEGRADED)

    def _car_lost(self) -> bool:
        """No valid trigger for ``car_lost_s`` since the last one (False when there is no car to lose)."""
        return self.has_car and self._watch() - self._trigger_at > self.cfg.car_lost_s

    def run(
        self, should_stop: Callable[[], bool], max_cycles: int | None = None, final_command: bool = True
    ) -> ControllerNodeReport:
        """Serve the bus until ``should_stop()`` or ``max_cycles`` cycles; then send a zero-M_z command
        (``final_command=False`` stops silently, as a crashed controller would: for tests)."""
        cfg = self.cfg
        miss_after = 1.5 * cfg.period_s
        deadline = self.clock.now() + miss_after
        w0, c0 = time.perf_counter(), time.process_time()
        times = self.times
        times.start(getattr(self.port, "wait_s", None))
        parts = times.parts
        heap = frozen_heap()
        heap.__enter__()
        try:
            while not should_stop() and (max_cycles is None or self.report.cycles < max_cycles):
                if self._car_lost():
                    self.lose_car()
                if cfg.lockstep:
                    timeout = cfg.idle_timeout_s
                    if self.has_car:  # wake up when the car would be lost
                        timeout = min(timeout, max(0.0, self._trigger_at + cfg.car_lost_s - self._watch()) + 1e-3)
                else:
                    timeout = max(0.0, deadline - self.clock.now())
                t_recv = time.perf_counter()
                try:
                    if t_recv < self._spin_until:  # poll (yielding) before blocking
                        frame = self.port.recv(0.0)
                        if frame is None:
                            time.sleep(0)
                            parts["transport"] += time.perf_counter() - t_recv
                            continue
                    else:
                        frame = self.port.recv(timeout)
                    parts["transport"] += time.perf_counter() - t_recv
                except BusError:
                    # interface down or closed: no inputs this cycle (safe state after 3), try again
                    self.report.bus_errors += 1
                    frame = None
                    if cfg.lockstep:
                        continue
                    self.clock.sleep_until(min(deadline, self.clock.now() + cfg.period_s))
                if frame is None:
                    if not cfg.lockstep and self.clock.now() >= deadline:
                        self.cycle(self.carstate.last_echo, triggered=False)
                        deadline += cfg.period_s
                    continue
                if self.handle_frame(frame.arbitration_id, frame.data, frame.is_extended_id, frame.timestamp_s):
                    deadline = self.clock.now() + miss_after
        finally:
            self.report.run_wall_s = time.perf_counter() - w0
            self.report.run_cpu_s = time.process_time() - c0
            times.stop(getattr(self.port, "wait_s", None))
            heap.__exit__(None, None, None)
            if final_command:
                self.shutdown()
        return self.report

    def summary(self) -> dict[str, Any]:
        """JSON-able counters of this node (frames, E2E, cycles, safe state, step time)."""
        rep = self.report
        return node_summary(
            self.codec, self.port.frames_sent, self.port.frames_received,
            cycles=rep.cycles, triggered_cycles=rep.triggered_cycles, missed_triggers=rep.missed_triggers,
            ignored_triggers=dict(rep.ignored_triggers), car_lost_events=rep.car_lost_events,
            held_cycles=rep.held_cycles, degraded_cycles=rep.degraded_cycles, degraded_events=rep.degraded_events,
            safety_clips=dict(self.safety.by_kind), bus_errors=rep.bus_errors,
            input_faults=dict(self.carstate.faults_count), controller=self.controller.name,
            step_time=percentiles(rep.step_time_us), lockstep=self.cfg.lockstep, cpu_s=time.process_time(),
            run_wall_s=rep.run_wall_s, run_cpu_s=rep.run_cpu_s, period_s=self.cfg.period_s,
            cycle_breakdown_us=self.times.per_cycle_us(rep.run_wall_s, rep.cycles),
        )

    def shutdown(self) -> None:
        """Last command: equal split of the last T_sum (zero yaw moment)."""
        half = 0.5 * self._last_tsum
        lim = self.params.motor
        half = min(max(half, -lim.peak_regen_torque_nm), lim.peak_traction_torque_nm)
        try:
            fid, data = self.codec.encode(TorqueCmdFrame(half, half, self.carstate.last_echo % 15), clip=True)
            self.port.send(fid, data)
        except TvhilError:
            pass  # the bus may already be gone: shutting down regardless

