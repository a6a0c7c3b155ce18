"""Offline replay (`tvhil replay`): the controller run open loop on a recorded CAN log, the live node's cycle on
the log's clock. Design notes: docs/design/replay.md."""

from __future__ import annotations

import csv
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Final, TextIO

from tvhil.can.codec import Codec
from tvhil.control.base import Controller
from tvhil.node.controller_node import ControllerNode, NodeConfig
from tvhil.errors import LogFormatError, TvhilError, UsageError
from tvhil.replay.mapped import MappedCarState, OwnCarState
from tvhil.config.vehicle import VehicleParams, load_vehicle
from tvhil.replay.signalmap import SignalMap, load_signal_map
from tvhil.signals import ControllerOutput, Fault, Mode, VehicleInputs
from tvhil.telemetry.sink import NullSink, TelemetrySink
from tvhil.can.transport import LogPort, LogSource

#: columns of the per-cycle CSV (SI units; ``mode`` is the :class:`~tvhil.signals.Mode` number, ``mode_name`` its
#: name; ``triggered`` 0 for a cycle run on a missing trigger; bounds are the allocator's per-wheel torque limits)
CSV_COLUMNS = (
    "t_s", "cycle", "triggered", "valid", "steer_wheel_rad", "steer_wheel_rate_radps", "vx_mps", "ws_fl_mps",
    "ws_fr_mps", "ws_rl_mps", "ws_rr_mps", "yaw_rate_rps", "ax_mps2", "ay_mps2", "torque_sum_nm", "tv_enable",
    "mode", "mode_name", "faults", "delta_rad", "r_ref_rps", "vy_est_mps", "beta_est_rad", "mz_ff_nm", "mz_fb_nm",
    "mz_demand_nm", "mz_achieved_nm", "t_rl_nm", "t_rr_nm", "t_min_rl_nm", "t_max_rl_nm", "t_min_rr_nm",
    "t_max_rr_nm", "solver_status", "solver_iterations", "step_time_s", "mu_est", "steer_offset_rad",
    "yaw_rate_bias_rps",
)

#: (input, SI unit) of the summary's ranges, in the order the replay loop reads them from VehicleInputs
_RANGE_INPUTS = (
    ("steer_wheel_angle", "rad"), ("vehicle_speed", "m/s"), ("yaw_rate", "rad/s"), ("ay", "m/s^2"),
    ("ax", "m/s^2"), ("torque_sum", "N m"),
)


class ReplayClock:
    """The log's time, s: set by the replay loop before each cycle (a :class:`~tvhil.node.clock.Clock`)."""

    def __init__(self) -> None:
        self.t_s = 0.0

    def now(self) -> float:
        """The current log time, s."""
        return self.t_s

    def sleep_until(self, t_s: float) -> None:
        """Jump to ``t_s`` (never backwards)."""
        if t_s > self.t_s:
            self.t_s = t_s


@dataclass(frozen=True)
class ReplayProgress:
    """Where a replay is: frames read, seconds of log replayed, the fraction of the file read (None: unknown)."""

    frames: int
    log_s: float
    fraction: float | None
    wall_s: float
    done: bool = False


@dataclass
class Prepared:
    """Everything a replay needs besides the log (see :func:`prepare`).

    Attributes:
        source: the input source (mapped or tvhil's own DBC).
        params: the vehicle parameters the controller uses (the map's overrides applied).
        controller: the control law.
        period_s: the control period, s.
        trigger_timeout_s: missing-trigger timeout, s (None: period trigger, no missing triggers).
        max_gap_s: longest silence of the log inside which cycles are run, s.
        trigger: the trigger's name (or ``every P s``), for the summary.
        smap: the signal map (None for tvhil's own DBC).
    """

    source: MappedCarState | OwnCarState
    codec: Codec
    params: VehicleParams
    controller: Controller
    period_s: float
    trigger_timeout_s: float | None
    max_gap_s: float
    trigger: str
    smap: SignalMap | None = None


def prepare(
    dbc: Path | None = None,
    map_ref: str | Path | None = None,
    *,
    vehicle: Path | VehicleParams | None = None,
    controller: str = "lqr",
    controller_config: Path | None = None,
    controller_mu: float | None = None,
    channel: str | None = None,
) -> Prepared:
    """Load the map and DBC (or tvhil's own DBC when both are None), the vehicle (a file, parameters already
    loaded, or None: the shipped car) and the controller; ``channel`` filters every input to that channel over the
    map's ("any": no filter).

    Raises:
        UsageError: ``dbc`` without a map; ConfigError, DbcError: a bad map, vehicle or DBC.
    """
    from tvhil.control.factory import make_controller

    codec = Codec()
    base = vehicle if isinstance(vehicle, VehicleParams) else load_vehicle(vehicle)
    if map_ref is None:
        if dbc is not None:
            raise UsageError("--dbc needs --map FILE.toml: the map says which of the DBC's signals are the "
                             "controller's inputs")
        imu = next(i for i in codec.message_info() if i.name == "VEH_IMU")
        period = (imu.cycle_time_ms or 10) * 1e-3
        ctrl = make_controller(controller, base, controller_config, dt_s=period, mu=controller_mu)
        return Prepared(OwnCarState(codec, period, channel), codec, base, ctrl, period, None, 1.0, "VEH_IMU")
    smap = load_signal_map(map_ref, dbc)
    if channel is not None:
        smap = smap.with_channel(channel)
    params = smap.vehicle_params(base)
    ctrl = make_controller(controller, params, controller_config, dt_s=smap.period_s, mu=controller_mu)
    trigger = smap.trigger if smap.trigger is not None else f"every {smap.period_s:g} s of log time"
    return Prepared(
        MappedCarState(codec, smap), codec, params, ctrl, smap.period_s,
        smap.trigger_timeout_s if smap.trigger is not None else None, smap.max_gap_s, trigger, smap,
    )


@dataclass
class ReplayResult:
    """What a replay did (:meth:`lines` for people, :meth:`to_dict` for JSON)."""

    log: Path
    log_format: str = ""
    frames: int = 0
    first_t_s: float = math.nan
    last_t_s: float = math.nan
    backwards_steps: int = 0
    cycles: int = 0
    triggered: int = 0
    missed: int = 0
    gaps: int = 0
    trigger: str = ""
    modes: Counter[str] = field(default_factory=Counter)
    degraded_events: int = 0
    held_cycles: int = 0
    source: dict[str, Any] = field(default_factory=dict)
    malformed: int = 0
    malformed_examples: list[str] = field(default_factory=list)
    error_frames: int = 0
    ranges: dict[str, list[float]] = field(default_factory=dict)
    changes: Counter[str] = field(default_factory=Counter)
    outputs: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    step_time_us: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    map_name: str | None = None
    dbc: str | None = None
    not_active: Counter[str] = field(default_factory=Counter)
    steer_offset_rad: float = math.nan
    yaw_rate_bias_rps: float = math.nan
    steer_calibration_rad: float | None = None
    activation: str = ""
    at_mz_limit: int = 0
    at_torque_limit: int = 0

    @property
    def log_s(self) -> float:
        """Seconds of log replayed."""
        return self.last_t_s - self.first_t_s if self.frames else 0.0

    def warnings(self) -> list[str]:
        """Things that look wrong (a trigger never seen, an input that never changed, a controller at its limits)."""
        out = []
        active = self.modes.get("ACTIVE", 0)
        for what, n in (("yaw-moment limit", self.at_mz_limit), ("torque limits", self.at_torque_limit)):
            if active and n / active > LIMIT_WARN_FRACTION:
                out.append(f"the controller sat at its {what} in {100.0 * n / active:.0f} % of its ACTIVE cycles: "
                           "open loop on a log, that points at sensor offsets (a yaw rate off the reference on a "
                           "straight road) or a [vehicle] section that does not fit the car (steering_ratio, "
                           "wheelbase_m, cornering stiffnesses)")
        if self.frames and not self.triggered:
            out.append(f"no cycle was triggered: {self.trigger} never appeared (check [control] trigger and the "
                       "channel filter)")
        if self.cycles >= 100:  # a steady speed can be real (cruise control); a frozen steering angle hardly
            for name in ("steer_wheel_angle", "yaw_rate"):
                r = self.ranges.get(name)
                if r is not None and self.changes[name] == 0:
                    out.append(f"{name} never changed ({r[0]:g} over {self.cycles} cycles): check the map's message "
                               "and signal (a decoy signal of the same name?)")
        return out

    def lines(self) -> list[str]:
        """A short human summary."""
        src = self.source
        rt = self.log_s / self.wall_s if self.wall_s > 0 else math.nan
        what = f"map {self.map_name} on {self.dbc}" if self.map_name else "tvhil's own DBC"
        out = [f"replay {self.log.name} ({self.log_format}): {self.frames:,} frames, {self.log_s:.2f} s of log; {what}"]
        out.append(f"  cycles {self.cycles:,} ({self.triggered:,} triggered by {self.trigger}, {self.missed:,} on a "
                   f"missing trigger); wall {self.wall_s:.2f} s ({rt:.0f}x real time)")
        dec = ", ".join(f"{k} {v:,}" for k, v in sorted(src.get("decoded", {}).items()))
        out.append(f"  decoded: {dec or 'nothing'}; {src.get('skipped_by_id', 0):,} frames of other IDs skipped unread")
        by_ch = src.get("filtered_by_channel", {})
        if by_ch:
            out.append("  channel filter dropped: " + ", ".join(f"{v:,} frames on {k}" for k, v in sorted(by_ch.items()))
                       + " (--channel, or the map's channel: --channel CH or any to change it)")
        modes = ", ".join(f"{k} {v:,}" for k, v in self.modes.most_common())
        out.append(f"  modes: {modes or '-'}; safe-state entries {self.degraded_events}, held cycles {self.held_cycles}")
        if math.isfinite(self.steer_offset_rad):
            cal = ("" if self.steer_calibration_rad is None else
                   f"; calibrated from the log's straight driving before the replay: "
                   f"{math.degrees(self.steer_calibration_rad):+.2f} deg (applied as the input's offset)")
            out.append(f"  offsets learned online: steering wheel {math.degrees(self.steer_offset_rad):+.2f} deg, "
                       f"gyro {math.degrees(self.yaw_rate_bias_rps):+.3f} deg/s{cal}")
        elif self.steer_calibration_rad is not None:
            out.append(f"  steering offset calibrated from the log's straight driving: "
                       f"{math.degrees(self.steer_calibration_rad):+.2f} deg")
        if self.not_active:
            why = []
            for reason, n in self.not_active.most_common():
                extra = ""
                if reason == "below the activation speed" and self.activation:
                    extra = f" ({self.activation})"
                elif reason == "inputs stale":
                    by_input = {k: d["stale_cycles"] for k, d in self.source.get("inputs", {}).items()
                                if d["stale_cycles"]}
                    extra = (" (" + ", ".join(f"{k} {v:,} cycles" for k, v in by_input.items()) + ")"
                             if by_input else "")
                why.append(f"{n:,} {reason}{extra}")
            out.append("  not ACTIVE: " + "; ".join(why))
        rng = ", ".join(f"{k} {v[0]:.4g}..{v[1]:.4g} {u}" for k, u in _RANGE_INPUTS if (v := self.ranges.get(k)))
        if rng:
            out.append(f"  inputs: {rng}")
        timing = src.get("inputs", {})
        if timing:
            parts = []
            for name, d in timing.items():
                gap = "-" if d["longest_gap_s"] is None else f"{d['longest_gap_s']:.3f} s"
                stale = (f", STALE in {d['stale_cycles']:,} cycles (limit {d['stale_after_s']:g} s)"
                         if d["stale_cycles"] else "")
                parts.append(f"{name} {d['frames']:,} frames, longest gap {gap}{stale}")
            out.append("  timing: " + "; ".join(parts))
        if self.outputs:
            out.append("  wrote: " + ", ".join(f"{p} ({d})" for p, d in self.outputs.items()))
        skipped = []
        if self.malformed:
            skipped.append(f"{self.malformed} malformed entries skipped (first: {'; '.join(self.malformed_examples)})")
        short = src.get("short_frames", {})
        if short:
            skipped.append(f"{sum(short.values())} frames shorter than the DBC length skipped "
                           f"({', '.join(f'{k} {v}' for k, v in sorted(short.items()))})")
        if self.error_frames:
            skipped.append(f"{self.error_frames} error frames")
        if self.backwards_steps:
            skipped.append(f"{self.backwards_steps} time stamps earlier than the one before")
        if self.gaps:
            skipped.append(f"{self.gaps} silences longer than max_gap_s without cycles")
        if skipped:
            out.append("  skipped: " + "; ".join(skipped))
        out.extend(f"  warning: {w}" for w in self.warnings())
        if self.error:
            out.append(f"  stopped early: {self.error}")
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary."""
        return {
            "log": str(self.log), "log_format": self.log_format, "frames": self.frames, "log_s": self.log_s,
            "first_t_s": self.first_t_s, "last_t_s": self.last_t_s, "cycles": self.cycles,
            "triggered": self.triggered, "missed": self.missed, "trigger": self.trigger, "modes": dict(self.modes),
            "degraded_events": self.degraded_events, "held_cycles": self.held_cycles, "source": self.source,
            "not_active": dict(self.not_active), "activation": self.activation,
            "steer_offset_rad": _finite_or_none(self.steer_offset_rad),
            "yaw_rate_bias_rps": _finite_or_none(self.yaw_rate_bias_rps),
            "steer_calibration_rad": self.steer_calibration_rad,
            "at_mz_limit": self.at_mz_limit, "at_torque_limit": self.at_torque_limit,
            "malformed": self.malformed, "malformed_examples": self.malformed_examples,
            "error_frames": self.error_frames, "backwards_steps": self.backwards_steps, "gaps": self.gaps,
            "ranges": self.ranges, "outputs": self.outputs, "wall_s": self.wall_s,
            "step_time_us": self.step_time_us, "warnings": self.warnings(), "error": self.error,
            "map": self.map_name, "dbc": self.dbc,
        }


class _CsvOut:
    def __init__(self, path: Path) -> None:
        try:
            self._fh: TextIO = open(path, "w", newline="")
        except OSError as exc:
            raise UsageError(f"{path}: cannot write: {exc.strerror}") from None
        self.path = path
        self.rows = 0
        self._w = csv.writer(self._fh)
        self._w.writerow(CSV_COLUMNS)

    def row(self, cycle: int, triggered: bool, u: VehicleInputs, out: ControllerOutput) -> None:
        s = out.status
        ws = u.wheel_speeds_mps
        # floats go in as they are: csv writes str(float), the shortest text that reads back to the same float
        self._w.writerow((
            u.t_s, cycle, int(triggered), int(u.valid), u.steer_wheel_rad, u.steer_wheel_rate_radps, u.vx_mps,
            ws[0], ws[1], ws[2], ws[3], u.yaw_rate_rps, u.ax_mps2, u.ay_mps2, u.torque_sum_nm, int(u.tv_enable),
            int(s.mode), s.mode.name, s.faults, s.delta_rad, s.r_ref_rps, s.vy_est_mps, s.beta_est_rad, s.mz_ff_nm,
            s.mz_fb_nm, s.mz_demand_nm, s.mz_achieved_nm, out.torque_rl_nm, out.torque_rr_nm, s.t_min_nm[0],
            s.t_max_nm[0], s.t_min_nm[1], s.t_max_nm[1], s.solver_status, s.solver_iterations, s.step_time_s,
            s.mu_est, s.extra.get("steer_offset_rad", math.nan), s.extra.get("yaw_rate_bias_rps", math.nan),
        ))
        self.rows += 1

    def close(self) -> None:
        self._fh.close()


def run_replay(
    log: Path,
    prepared: Prepared,
    *,
    out_log: Path | None = None,
    out_csv: Path | None = None,
    sink: TelemetrySink | None = None,
    progress: Callable[[ReplayProgress], None] | None = None,
    realtime: bool = False,
    recover_after: int = 10,
) -> ReplayResult:
    """Replay ``log`` through ``prepared`` (design notes). Outputs are flushed and closed whatever happens.

    Raises:
        LogFormatError: unknown log suffix, missing file, a file that is not a readable log of its format up to
            its first frame, or one without any frame (before anything is written); a corrupt part of the log after
            its first frame does not raise: it ends the replay with :attr:`ReplayResult.error` set.
    """
    source_log = LogSource(log)  # unknown suffix or missing file: before any output exists
    source_log.check_readable()  # a file that is no readable log (or has no frame): before any output exists
    calibration: float | None = None
    smap = prepared.smap
    if smap is not None and smap.inputs["steer_wheel_angle"].calibrate_offset:
        calibration, n_straight = calibrate_steer_offset(Path(log), smap)
        if calibration is None:
            raise LogFormatError(f"{log}: cannot calibrate the steering offset: only {n_straight} cycles of straight "
                                 f"driving (> {CAL_MIN_SPEED_MPS:g} m/s, |yaw rate| < 0.5 deg/s, |a_y| < "
                                 f"{CAL_MAX_AY_MPS2:g} m/s^2; {CAL_MIN_CYCLES} needed): remove calibrate_offset")
        spec = smap.inputs["steer_wheel_angle"]
        adjusted = replace(spec, offset=spec.offset - calibration / (spec.sign * spec.si_per_unit))
        smap = replace(smap, inputs={**smap.inputs, "steer_wheel_angle": adjusted})
        prepared = replace(prepared, source=MappedCarState(Codec(), smap), smap=smap)
    src = prepared.source
    sink = sink or NullSink()
    telemetry_off = isinstance(sink, NullSink)
    res = ReplayResult(log=Path(log), log_format=source_log.suffix + (".gz" if source_log.compressed else ""),
                       trigger=prepared.trigger)
    res.steer_calibration_rad = calibration
    act = getattr(getattr(prepared.controller, "config", None), "activation", None)
    if act is not None:
        res.activation = f"on at {act.on_speed_mps:g} m/s, off below {act.off_speed_mps:g} m/s"
    if prepared.smap is not None:
        res.map_name = prepared.smap.path.stem
        res.dbc = prepared.smap.decoder.path.name
    clock = ReplayClock()
    port = LogPort(out_log)
    csv_out: _CsvOut | None = None
    node = ControllerNode(
        port, prepared.codec, prepared.controller, prepared.params, clock, NullSink(),
        NodeConfig(period_s=prepared.period_s, lockstep=False, recover_after_cycles=recover_after),
    )
    node.carstate = src  # both sources are CarStates: the node's own cycle logic runs unchanged
    period = prepared.period_s
    timeout = prepared.trigger_timeout_s
    max_gap = prepared.max_gap_s
    # per input of _RANGE_INPUTS: [min, max] (None before its first finite value), its last finite value, how often
    # it changed; the order in which they first had a finite value (the summary's order)
    lo_hi: list[list[float] | None] = [None] * len(_RANGE_INPUTS)
    last_val = [math.nan] * len(_RANGE_INPUTS)
    n_changes = [0] * len(_RANGE_INPUTS)
    first_seen: list[int] = []
    isfinite = math.isfinite
    t_wall0 = time.perf_counter()
    wall_pace = None
    if realtime:
        from tvhil.node.clock import WallClock

        wall_pace = WallClock()

    def run_cycle(t: float, triggered: bool) -> None:
        clock.t_s = t
        port.now_s = t
        out = node.cycle(src.last_echo, triggered)
        res.cycles += 1
        if triggered:
            res.triggered += 1
        else:
            res.missed += 1
        st = out.status
        res.modes[st.mode.name] += 1
        res.steer_offset_rad = st.extra.get("steer_offset_rad", res.steer_offset_rad)
        res.yaw_rate_bias_rps = st.extra.get("yaw_rate_bias_rps", res.yaw_rate_bias_rps)
        if st.mode is Mode.ACTIVE:
            if st.faults & _MZ_LIMIT_BITS:
                res.at_mz_limit += 1
            if st.faults & _ALLOC_SAT_BIT:
                res.at_torque_limit += 1
        else:
            res.not_active[_why_not_active(st.mode, st.faults)] += 1
        u = src.last_inputs
        if u is None:
            return
        if csv_out is not None:
            csv_out.row(res.cycles, triggered, u, out)
        # in _RANGE_INPUTS' order
        for i, v in enumerate((u.steer_wheel_rad, u.vx_mps, u.yaw_rate_rps, u.ay_mps2, u.ax_mps2, u.torque_sum_nm)):
            if not isfinite(v):
                continue
            r = lo_hi[i]
            if r is None:
                lo_hi[i] = [v, v]
                first_seen.append(i)
            else:
                if v < r[0]:
                    r[0] = v
                elif v > r[1]:
                    r[1] = v
                if v != last_val[i]:
                    n_changes[i] += 1
            last_val[i] = v
        if telemetry_off:
            return
        sink.scalars("replay/inputs", t, {
            "steer_wheel_rad": u.steer_wheel_rad, "vx_mps": u.vx_mps, "yaw_rate_rps": u.yaw_rate_rps,
            "ax_mps2": u.ax_mps2, "ay_mps2": u.ay_mps2, "torque_sum_nm": u.torque_sum_nm,
            "valid": float(u.valid), "triggered": float(triggered),
        })
        sink.scalars("replay/outputs", t, {
            "mode": float(st.mode), "faults": float(st.faults), "r_ref_rps": st.r_ref_rps,
            "mz_demand_nm": st.mz_demand_nm, "mz_achieved_nm": st.mz_achieved_nm, "t_rl_nm": out.torque_rl_nm,
            "t_rr_nm": out.torque_rr_nm, "t_min_rl_nm": st.t_min_nm[0], "t_max_rl_nm": st.t_max_nm[0],
            "t_min_rr_nm": st.t_min_nm[1], "t_max_rr_nm": st.t_max_nm[1], "beta_est_rad": st.beta_est_rad,
            "mu_est": st.mu_est, "solver_iterations": float(st.solver_iterations),
        })

    last_trigger: float | None = None
    deadline: float | None = None
    t_prev = -math.inf
    t_first = math.nan
    next_report = t_wall0 + 0.2
    # frames of identifiers the source does not use come as None (never built); the period grid of a map without
    # a trigger message needs every frame's time stamp
    due = src.cycles_due if src.periodic else None
    take = src.take
    skipped = 0
    try:
        if out_csv is not None:
            csv_out = _CsvOut(out_csv)
        for t, frame in source_log.stamped(src.ids):
            n = source_log.frames
            if n == 1:
                t_first = t
                res.first_t_s = t
            if t < t_prev:
                res.backwards_steps += 1
            else:
                t_prev = t
            if wall_pace is not None:
                wall_pace.sleep_until(t - t_first)
            if deadline is not None and t > deadline:
                assert last_trigger is not None
                while deadline < t and deadline - last_trigger <= max_gap:
                    run_cycle(deadline, False)
                    deadline += period
                if deadline < t:  # a silence longer than max_gap_s: no more cycles until the next trigger
                    res.gaps += 1
                    deadline = None
            if due is not None:
                for tc in due(t):
                    run_cycle(tc, True)
            if frame is None:
                skipped += 1
            elif take(frame):
                run_cycle(t, True)
                if timeout is not None:
                    last_trigger = t
                    deadline = t + timeout
            if progress is not None and not n & 0x3FF:
                now = time.perf_counter()
                if now >= next_report:
                    next_report = now + 0.2
                    progress(ReplayProgress(n, t - t_first, source_log.fraction_read(), now - t_wall0))
    except LogFormatError as exc:
        res.error = str(exc)
    finally:
        src.note_skipped(skipped)
        res.frames = source_log.frames
        res.last_t_s = t_prev if source_log.frames else math.nan
        res.malformed = source_log.skipped
        res.malformed_examples = list(source_log.examples)
        res.error_frames = source_log.error_frames
        source_log.close()
        first_error: TvhilError | None = None
        for closer in (port.close, csv_out.close if csv_out is not None else None):
            if closer is None:
                continue
            try:
                closer()
            except TvhilError as exc:
                first_error = first_error or exc
        res.wall_s = time.perf_counter() - t_wall0
        if progress is not None:
            progress(ReplayProgress(res.frames, res.log_s, 1.0, res.wall_s, done=True))
        if first_error is not None:
            raise first_error
    res.source = src.counters()
    res.gaps += int(res.source.get("gaps", 0))
    rep = node.report
    res.degraded_events = rep.degraded_events
    res.held_cycles = rep.held_cycles
    from tvhil.stats import percentiles

    res.step_time_us = percentiles(rep.step_time_us)
    for i in first_seen:
        name, r = _RANGE_INPUTS[i][0], lo_hi[i]
        assert r is not None
        res.ranges[name] = r
        if n_changes[i]:
            res.changes[name] = n_changes[i]
    if out_log is not None:
        sent = sum(port.frames_sent.values())
        res.outputs[str(out_log)] = f"{sent:,} frames: TVC_TORQUE_CMD + TVC_STATUS"
    if csv_out is not None:
        res.outputs[str(out_csv)] = f"{csv_out.rows:,} rows"
    if res.error is None:
        res.error = _nothing_replayed(res, source_log, prepared.trigger_timeout_s is not None)
    return res


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


#: straight driving for the steering-offset calibration: faster than this, yaw rate and a_y under these (SI)
CAL_MIN_SPEED_MPS: Final = 8.0
CAL_MAX_YAW_RATE_RPS: Final = math.radians(0.5)
CAL_MAX_AY_MPS2: Final = 0.3
#: fewest straight-driving cycles the calibration needs
CAL_MIN_CYCLES: Final = 100


def calibrate_steer_offset(log: Path, smap: SignalMap) -> tuple[float | None, int]:
    """The steering-wheel angle the car reads while it drives straight, rad (the median over the cycles faster than
    CAL_MIN_SPEED_MPS with |yaw rate| and |a_y| under CAL_MAX_*), and how many such cycles there were; None with
    fewer than CAL_MIN_CYCLES. A pre-pass over the log with the map's decoding (no controller)."""
    import statistics

    src = MappedCarState(Codec(), smap)
    samples: list[float] = []

    def sample(t: float) -> None:
        u, faults = src.cycle(t)
        if (not faults and u.valid and u.vx_mps > CAL_MIN_SPEED_MPS and abs(u.yaw_rate_rps) < CAL_MAX_YAW_RATE_RPS
                and abs(u.ay_mps2) < CAL_MAX_AY_MPS2):
            samples.append(u.steer_wheel_rad)

    for frame in LogSource(log):
        for tc in src.cycles_due(frame.timestamp_s):
            sample(tc)
        if src.take(frame):
            sample(frame.timestamp_s)
    if len(samples) < CAL_MIN_CYCLES:
        return None, len(samples)
    return statistics.median(samples), len(samples)


_MZ_LIMIT_BITS: Final = 1 << Fault.SAFETY_CLIP
_ALLOC_SAT_BIT: Final = 1 << Fault.ALLOCATOR_SATURATED
#: share of the ACTIVE cycles at a limit above which the summary warns
LIMIT_WARN_FRACTION: Final = 0.2


def _why_not_active(mode: Mode, faults: int) -> str:
    """A cycle's reason for not torque vectoring, in words (a key of :attr:`ReplayResult.not_active`)."""
    if mode is Mode.OFF:
        return "TV switch off"
    if mode is Mode.INACTIVE:
        return "below the activation speed"
    if faults & (1 << Fault.INPUT_TIMEOUT):
        return "inputs stale"
    if faults & (1 << Fault.INPUT_RANGE):
        return "an input implausible (range, or the speed against the wheel speeds)"
    if mode is Mode.FAULT:
        return "solver fallback"
    return "inputs not valid"


def _nothing_replayed(res: ReplayResult, source_log: LogSource, has_trigger: bool) -> str | None:
    """The error of a log that gave nothing to replay (None when it did): empty, no frame, or no trigger frame."""
    log = res.log
    if res.frames == 0:
        return source_log.no_frame_problem()
    if has_trigger and res.triggered == 0:
        by_ch = res.source.get("filtered_by_channel", {})
        if by_ch:
            where = ", ".join(f"{v:,} on {k}" for k, v in sorted(by_ch.items()))
            hint = f"; the channel filter dropped {sum(by_ch.values()):,} frames ({where}): try --channel"
        else:
            hint = " (check [control] trigger)"
        return f"{log}: no trigger frame: {res.trigger} never appeared in its {res.frames:,} frames{hint}"
    return None
