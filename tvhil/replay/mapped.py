"""Frames in, one VehicleInputs per control cycle out, from any car's traffic: shared by `tvhil replay` and
`tvhil run --map`. Design notes: docs/design/replay.md."""

from __future__ import annotations

import functools
import math
import time
from collections import Counter
from typing import Any, Callable, Final, Protocol

from tvhil.node.carstate import CarState
from tvhil.can.codec import Codec, MessageDecoder
from tvhil.node.controller_node import ControllerNode, ControllerNodeReport, NodeConfig
from tvhil.errors import BusError
from tvhil.node.clock import Clock
from tvhil.control.base import Controller
from tvhil.config.vehicle import VehicleParams
from tvhil.replay.signalmap import INPUTS, SignalMap
from tvhil.signals import Fault, VehicleInputs
from tvhil.telemetry.sink import TelemetrySink
from tvhil.can.transport import Frame, PortLike

#: alive counters echoed in the torque command run 0..14 (the E2E profile's range)
ECHO_MODULO = 15
#: SI values of the optional inputs a map leaves out (wheel speeds: the vehicle speed, see MappedCarState.cycle)
_DEFAULTS = {"steer_wheel_rate": 0.0, "ax": 0.0, "torque_sum": 0.0, "tv_enable": 1.0}
_WHEELS = ("wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr")
_TIMEOUT_BIT = 1 << Fault.INPUT_TIMEOUT
# MappedCarState.cycle indexes the inputs by position
assert tuple(INPUTS) == ("steer_wheel_angle", "steer_wheel_rate", "vehicle_speed", *_WHEELS, "yaw_rate", "ax", "ay",
                         "torque_sum", "tv_enable")


class CycleSource(Protocol):
    """What the replay and live loops need from an input source (see the design notes)."""

    last_echo: int
    last_inputs: VehicleInputs | None
    #: the identifiers :meth:`take` uses (None: all); a frame of another one need not be built or handed to it, only
    #: counted with :meth:`note_skipped`
    ids: frozenset[int] | None
    #: cycles come from :meth:`cycles_due` (a period of log time); False: it always returns no cycle
    periodic: bool

    def cycles_due(self, t_s: float) -> list[float]:
        """Times (s) of the period-triggered cycles to run before the frame stamped ``t_s`` is taken."""
        ...

    def note_skipped(self, n: int) -> None:
        """``n`` frames of identifiers outside :attr:`ids` were not handed to :meth:`take`."""
        ...

    def take(self, frame: Frame) -> bool:
        """Store one frame; True when it triggers a cycle (to run right after, stamped with its time)."""
        ...

    def resync(self) -> None:
        """Forget the period grid (the next frame anchors a new one), after cycles ran without frames."""
        ...

    def cycle(self, t_s: float) -> tuple[VehicleInputs, int]:
        """Close one control cycle: the inputs and the fault bits."""
        ...

    def counters(self) -> dict[str, Any]:
        """JSON-able counters: frames decoded per message, skipped, short, ..."""
        ...


def channel_matches(want: str, got: object) -> bool:
    """A map's channel filter against a frame's channel, across log formats: the same text, or an integer channel
    (BLF, python-can's 0-based numbers, or "1") against a name ending in that number ("can1", "vcan1")."""
    text = str(got)
    if text == want:
        return True
    for num, name in ((text, want), (want, text)):
        if num.isdigit():
            digits = len(name) - len(name.rstrip("0123456789"))
            return digits > 0 and int(name[len(name) - digits:]) == int(num)
    return False


@functools.lru_cache(maxsize=4096)
def _channel_ok(want: str, got: object) -> bool:
    """:func:`channel_matches`, remembered per (filter, frame channel): a log has a handful of channels."""
    return channel_matches(want, got)


#: the inputs in the plan's order
_INPUT_NAMES: Final = tuple(INPUTS)


class _Slot:
    """One decoded message (per channel filter): its latest values, its age in cycles, and the longest time between
    two of its frames, s."""

    __slots__ = ("name", "decoder", "channel", "is_extended_id", "length", "age", "values", "frames",
                 "short", "is_trigger", "required", "last_t_s", "longest_gap_s")

    def __init__(self, decoder: MessageDecoder, channel: str | None) -> None:
        self.name = decoder.name
        self.decoder = decoder
        self.channel = channel
        self.is_extended_id = decoder.is_extended_id
        self.length = decoder.length
        self.age = 1_000_000
        self.values: list[float] | None = None
        self.frames = 0
        self.short = 0
        self.is_trigger = False
        self.required = False
        self.last_t_s = math.nan
        self.longest_gap_s = 0.0


class MappedCarState(CarState):
    """Another car's frames -> controller inputs through a :class:`~tvhil.replay.signalmap.SignalMap` (design notes).

    A :class:`~tvhil.node.carstate.CarState` (so a :class:`~tvhil.node.controller_node.ControllerNode` takes it as its
    ``carstate``) whose input is a foreign DBC instead of tvhil's: :meth:`take` replaces ``on_frame``.

    Args:
        codec: tvhil's own codec (the node's; used for nothing here but the base class).
        smap: the signal map (it carries the car's DBC).

    Attributes:
        triggers: trigger frames taken.
        last_echo: the trigger sequence number modulo 15 (echoed in the torque command).
        last_inputs: the inputs of the last cycle.
        skipped_by_id: frames whose identifier the map does not use (dropped unread).
        filtered: frames of a used identifier dropped by a channel or 11/29-bit filter.
        remote_frames: remote frames of a used identifier (no data; ignored).
        gaps: silences longer than ``max_gap_s`` that re-anchored the period grid.
    """

    def __init__(self, codec: Codec, smap: SignalMap) -> None:
        super().__init__(codec)
        self.smap = smap
        wanted: dict[tuple[str, str | None], list[str]] = {}
        for spec in smap.inputs.values():
            if spec.message is None:
                continue
            sigs = wanted.setdefault((spec.message, spec.channel), [])
            sigs.extend(s for s in spec.signals if s not in sigs)
        if smap.trigger is not None:
            wanted.setdefault((smap.trigger, smap.trigger_channel), [])
        self._mslots: list[_Slot] = []
        by_key: dict[tuple[str, str | None], _Slot] = {}
        for (message, channel), sigs in sorted(wanted.items(), key=lambda kv: (kv[0][0], kv[0][1] or "")):
            slot = _Slot(smap.decoder.decoder(message, tuple(sigs)), channel)
            by_key[(message, channel)] = slot
            self._mslots.append(slot)
        self._by_id: dict[int, list[_Slot]] = {}
        for slot in self._mslots:
            self._by_id.setdefault(slot.decoder.frame_id, []).append(slot)
        self.ids: frozenset[int] | None = frozenset(self._by_id)
        if smap.trigger is not None:
            by_key[(smap.trigger, smap.trigger_channel)].is_trigger = True
        # compiled inputs, in INPUTS order: (slot or None, signal indices, factor, bias, constant); per input its
        # staleness allowance in cycles and its stale-cycle count
        plan: list[tuple[_Slot | None, tuple[int, ...], float, float, float]] = []
        self._allow: list[int] = []
        self.stale_cycles_by_input: Counter[str] = Counter()
        for name in INPUTS:
            given = smap.inputs.get(name)
            self._allow.append(smap.stale_cycles(name))
            if given is None:
                plan.append((None, (), 0.0, 0.0, _DEFAULTS.get(name, math.nan)))
            elif given.message is None:
                assert given.constant is not None
                plan.append((None, (), 0.0, 0.0, given.constant))
            else:
                slot = by_key[(given.message, given.channel)]
                slot.required = True
                idx = tuple(slot.decoder.signals.index(sg) for sg in given.signals)
                plan.append((slot, idx, given.factor, given.bias, math.nan))
        self._plan = tuple(plan)
        #: wheel speeds the map does not give take the vehicle speed
        self._ws_default = tuple(name not in smap.inputs for name in _WHEELS)
        self._period = smap.period_s
        self._max_gap = smap.max_gap_s
        self.periodic = smap.trigger is None
        self._anchor: float | None = None
        self._k = 0
        self.triggers = 0
        self.last_echo = 0
        self.last_inputs: VehicleInputs | None = None
        self.skipped_by_id = 0
        self.filtered = 0
        self.filtered_by_channel: Counter[str] = Counter()
        self.remote_frames = 0
        self.gaps = 0

    # ------------------------------------------------------------------------------------------ frames
    def cycles_due(self, t_s: float) -> list[float]:
        """See :meth:`CycleSource.cycles_due` (always empty with a trigger message)."""
        if not self.periodic:
            return []
        if self._anchor is None:
            self._anchor, self._k = t_s, 1
            return []
        p = self._period
        due = self._anchor + self._k * p
        if t_s <= due:
            return []
        if t_s - due > self._max_gap:
            self.gaps += 1
            self._anchor, self._k = t_s, 1
            return []
        out: list[float] = []
        while due < t_s:
            out.append(due)
            self._k += 1
            due = self._anchor + self._k * p
        return out

    def take(self, frame: Frame) -> bool:
        """See :meth:`CycleSource.take`."""
        slots = self._by_id.get(frame.arbitration_id)
        if slots is None:
            self.skipped_by_id += 1
            return False
        trig = False
        for slot in slots:
            if slot.is_extended_id != frame.is_extended_id or (
                    slot.channel is not None and not _channel_ok(slot.channel, frame.channel)):
                self.filtered += 1
                self.filtered_by_channel[str(frame.channel)] += 1
                continue
            if frame.is_remote_frame:
                self.remote_frames += 1
                continue
            data = frame.data
            if len(data) < slot.length:
                slot.short += 1
                continue
            slot.values = slot.decoder.decode(data)
            slot.age = 0
            slot.frames += 1
            gap = frame.timestamp_s - slot.last_t_s
            if gap > slot.longest_gap_s:
                slot.longest_gap_s = gap
            slot.last_t_s = frame.timestamp_s
            if slot.is_trigger:
                trig = True
        if trig:
            self.triggers += 1
            self.last_echo = self.triggers % ECHO_MODULO
        return trig

    def note_skipped(self, n: int) -> None:
        """See :meth:`CycleSource.note_skipped`: counted in :attr:`skipped_by_id`."""
        self.skipped_by_id += n

    def resync(self) -> None:
        """See :meth:`CycleSource.resync`."""
        self._anchor = None

    # ------------------------------------------------------------------------------------------ one cycle
    def cycle(self, t_s: float) -> tuple[VehicleInputs, int]:
        """Close one control cycle stamped ``t_s`` (s): the inputs in SI and the fault bits."""
        faults = 0
        v: list[float] = []
        nan = math.nan
        for k, (src, idx, factor, bias, const) in enumerate(self._plan):
            if src is None:
                v.append(const)
                continue
            if src.age >= self._allow[k]:   # this input's own staleness limit
                faults = _TIMEOUT_BIT
                self.stale_cycles_by_input[_INPUT_NAMES[k]] += 1
            vals = src.values
            if vals is None:
                v.append(nan)
            elif len(idx) == 1:
                v.append(factor * vals[idx[0]] + bias)
            else:
                acc = 0.0
                for i in idx:
                    acc += vals[i]
                v.append(factor * acc + bias)
        for slot in self._mslots:
            slot.age += 1
        # v: INPUTS order = steer, steer rate, vx, ws fl, fr, rl, rr, yaw rate, ax, ay, torque_sum, tv_enable
        vx = v[2]
        d = self._ws_default
        ws = (vx if d[0] else v[3], vx if d[1] else v[4], vx if d[2] else v[5], vx if d[3] else v[6])
        tv = v[11]
        inp = VehicleInputs(t_s, v[0], v[1], vx, ws, v[7], v[8], v[9], v[10], tv != 0.0 and tv == tv, True)
        # one sum is finite exactly when every term is (NaN and inf propagate)
        inp.valid = faults == 0 and math.isfinite(v[0] + vx + ws[0] + ws[1] + ws[2] + ws[3] + v[7] + v[8] + v[9] + v[10])
        if faults:
            self.faults_count[Fault.INPUT_TIMEOUT.name] += 1
        self.last_inputs = inp
        return inp, faults

    def counters(self) -> dict[str, Any]:
        """Frames decoded and short per message, frames skipped by identifier or filter, trigger frames."""
        decoded: Counter[str] = Counter()
        short: Counter[str] = Counter()
        for s in self._mslots:
            decoded[s.name] += s.frames
            if s.short:
                short[s.name] += s.short
        per_input: dict[str, dict[str, Any]] = {}
        for k, (src, _idx, _f, _b, _c) in enumerate(self._plan):
            if src is None:
                continue
            name = _INPUT_NAMES[k]
            per_input[name] = {
                "message": src.name, "frames": src.frames, "stale_cycles": self.stale_cycles_by_input[name],
                "stale_after_s": self._allow[k] * self._period,
                "longest_gap_s": src.longest_gap_s if src.frames > 1 else None,
            }
        return {
            "decoded": dict(decoded), "short_frames": dict(short), "skipped_by_id": self.skipped_by_id,
            "filtered": self.filtered, "filtered_by_channel": dict(self.filtered_by_channel),
            "remote_frames": self.remote_frames, "triggers": self.triggers,
            "gaps": self.gaps, "input_faults": dict(self.faults_count), "inputs": per_input,
        }


class OwnCarState(CarState):
    """tvhil's own DBC as a :class:`CycleSource`: :class:`~tvhil.can.codec.Codec` decoding (E2E, lengths, ranges) and
    :class:`~tvhil.node.carstate.CarState` validity, triggered by ``VEH_IMU``; with ``channel``, frames of other
    channels are dropped (counted per channel, as a map's channel filter does).

    The E2E receivers run on a logical clock, one ``period_s`` per trigger, exactly as the lockstep controller's
    (:class:`~tvhil.node.clock.LogicalClock`): a lockstep log's time stamps are the simulator's pace, not the car's, and
    lost frames show in the alive counters anyway. So the replay of a ``tvhil demo --log`` log gives the recorded
    controller's commands.
    """

    #: every frame goes to :meth:`take` (the codec counts the identifiers it does not know)
    ids: frozenset[int] | None = None
    periodic = False

    def __init__(self, codec: Codec, period_s: float = 0.01, channel: str | None = None) -> None:
        super().__init__(codec)
        self.period_s = period_s
        self.channel = None if channel in (None, "", "any") else channel
        self.triggers = 0
        self.last_inputs: VehicleInputs | None = None
        self.decoded: Counter[str] = Counter()
        self.filtered_by_channel: Counter[str] = Counter()

    def cycles_due(self, t_s: float) -> list[float]:
        """Never: cycles are triggered by VEH_IMU."""
        return []

    def note_skipped(self, n: int) -> None:
        """Never called: :attr:`ids` is None."""

    def take(self, frame: Frame) -> bool:
        """Decode and store one frame (none of another channel than :attr:`channel`: counted); True for VEH_IMU."""
        if self.channel is not None and not _channel_ok(self.channel, frame.channel):
            self.filtered_by_channel[str(frame.channel)] += 1
            return False
        d = self.codec.decode(frame.arbitration_id, frame.data, self.triggers * self.period_s,
                              is_extended_id=frame.is_extended_id)
        if d is None:
            return False
        self.decoded[d.name] += 1
        if self.on_frame(d):
            self.triggers += 1
            return True
        return False

    def resync(self) -> None:
        """Nothing to re-anchor."""

    def cycle(self, t_s: float) -> tuple[VehicleInputs, int]:
        """:meth:`CarState.cycle`, remembering the inputs."""
        inputs, faults = super().cycle(t_s)
        self.last_inputs = inputs
        return inputs, faults

    def counters(self) -> dict[str, Any]:
        """Frames decoded per message, E2E statuses, length errors, unknown identifiers."""
        return {
            "decoded": dict(self.decoded), "short_frames": dict(self.codec.length_errors),
            "skipped_by_id": sum(self.codec.unknown_ids.values()), "e2e": dict(self.frames_by_status),
            "input_faults": dict(self.faults_count), "filtered_by_channel": dict(self.filtered_by_channel),
        }


class MappedControllerNode(ControllerNode):
    """The controller live on another car's bus: a :class:`~tvhil.node.controller_node.ControllerNode` (same control
    step, safe state, torque command and status frames) whose inputs come from a :class:`MappedCarState`.

    Real time only (the car does not wait for us). The node is armed by the first trigger (the first frame with a
    period trigger): before the car's traffic is seen, it sends nothing. After that, a trigger that has not come
    within ``trigger_timeout_s`` runs the cycle anyway (inputs aging towards the safe state), then once per period
    until triggers return.

    The deadline runs on the frames' own clock when their time stamps are epoch time (socketcan, udp_multicast,
    virtual: kernel receive stamps): the trigger's receive time plus the timeout, against ``time.time()`` while the
    bus is silent, against the next frame's stamp when that frame was already queued. That is exactly the rule
    :func:`tvhil.replay.log_replay.run_replay` applies to the same frames in log time, so the live commands equal the replay
    of the frames the controller received (its ``--log``), missing-trigger cycles included, whatever the machine's
    load; a controller that stalled with frames queued declares no trigger missing that they contain. Interfaces
    with other clocks fall back to the monotonic clock (deadline from handling the trigger). With a period trigger
    the cycles follow the frames' time stamps as in replay; a silent bus runs cycles on the wall clock and the grid
    is re-anchored at the next frame. A live silence longer than ``max_gap_s`` keeps cycling (replay stops there).
    """

    def __init__(
        self,
        port: PortLike,
        codec: Codec,
        controller: Controller,
        params: VehicleParams,
        clock: Clock,
        smap: SignalMap,
        sink: TelemetrySink | None = None,
        config: NodeConfig | None = None,
    ) -> None:
        super().__init__(port, codec, controller, params, clock, sink, config)
        self.mapped = MappedCarState(codec, smap)
        self.carstate = self.mapped
        self.smap = smap

    def run(
        self, should_stop: Callable[[], bool], max_cycles: int | None = None, final_command: bool = True,
    ) -> ControllerNodeReport:
        """Serve the bus until ``should_stop()`` or ``max_cycles``; then a zero-M_z last command."""
        src = self.mapped
        period = self.smap.period_s
        timeout = self.smap.trigger_timeout_s
        max_gap = self.smap.max_gap_s
        by_trigger = self.smap.trigger is not None
        idle_s = 0.1
        deadline: float | None = None
        last_trigger = 0.0
        clock: Callable[[], float] = time.monotonic
        epoch: bool | None = None  # decided by the first frame: are its time stamps epoch time (time.time)?
        try:
            while not should_stop() and (max_cycles is None or self.report.cycles < max_cycles):
                wait = idle_s if deadline is None else max(0.0, min(idle_s, deadline - clock()))
                try:
                    frame = self.port.recv(wait)
                except BusError:  # interface down or closed: no inputs (safe state after 3 cycles), try again
                    self.report.bus_errors += 1
                    frame = None
                    time.sleep(max(0.0, min(period, wait)))
                if frame is None:
                    # nothing queued and the deadline passed: the next frame will be stamped after it, too
                    if deadline is not None and clock() >= deadline:
                        self.cycle(src.last_echo, triggered=False)
                        deadline += period
                        src.resync()
                    continue
                t = frame.timestamp_s
                if epoch is None:
                    epoch = abs(t - time.time()) < 10.0
                    if epoch:
                        clock = time.time
                if by_trigger and epoch and deadline is not None:
                    # a frame stamped after the deadline that was still queued: the cycles it would have missed
                    while t > deadline and deadline - last_trigger <= max_gap:
                        self.cycle(src.last_echo, triggered=False)
                        deadline += period
                for _ in src.cycles_due(t):
                    self.cycle(src.last_echo, triggered=True)
                    deadline = clock() + timeout
                if src.take(frame):
                    self.cycle(src.last_echo, triggered=True)
                    last_trigger = t
                    deadline = (t if epoch else clock()) + timeout
        finally:
            if final_command:
                self.shutdown()
        return self.report

    def summary(self) -> dict[str, Any]:
        """The node's summary plus the map's decoding counters."""
        s = super().summary()
        s["map"] = {"name": self.smap.name, "file": str(self.smap.path), "dbc": str(self.smap.decoder.path),
                    **self.mapped.counters()}
        return s
