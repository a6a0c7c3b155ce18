"""CAN parsing for the controller: decoded frames of our DBC in, one VehicleInputs per control cycle out, with
per-message validity counted in cycles. Design notes: docs/design/node.md."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from tvhil.can.codec import (
    Codec,
    DecodedFrame,
    DriverFrame,
    ImuFrame,
    MotorStatusFrame,
    SpeedFrame,
    SteeringFrame,
    WheelSpeedsFrame,
)
from tvhil.can.e2e import E2EStatus
from tvhil.signals import Fault, VehicleInputs

TRIGGER = "VEH_IMU"
#: messages the controller cannot work without
REQUIRED = ("VEH_STEERING", "VEH_SPEED", "VEH_WHEEL_SPEEDS", "VEH_IMU", "VEH_DRIVER")
#: usable for data (INITIAL is CRC-correct and new; its sequence is verified from the next frame on)
_STATUS_NAME = {s: s.name for s in E2EStatus}
_E2E_BIT = 1 << Fault.INPUT_E2E
_TIMEOUT_BIT = 1 << Fault.INPUT_TIMEOUT
_RANGE_BIT = 1 << Fault.INPUT_RANGE


@dataclass
class _Slot:
    allowance: int
    age: int = 1_000_000  # cycles since the last good frame
    bad_e2e: bool = False
    bad_range: bool = False


class CarState:
    """Assembles controller inputs from our DBC's frames (see the design notes).

    Attributes:
        faults_count: cycles with each fault bit set.
        last_echo: the alive counter of the last trigger (echoed in the command).
        motor_torques_nm: last achieved (RL, RR) wheel torques from VEH_MOTOR_STATUS, or None.
    """

    def __init__(self, codec: Codec, period_s: float | None = None) -> None:
        self.codec = codec
        infos = {i.name: i for i in codec.message_info()}
        trig_ms = infos[TRIGGER].cycle_time_ms or 10
        # the control period the trigger comes at: its DBC cycle time unless the node runs faster or slower
        # (e.g. 1 kHz: VEH_IMU every 1 ms, the other messages still at their DBC cycle times)
        period_ms = period_s * 1e3 if period_s is not None else trig_ms
        self._slots = {
            name: _Slot(1 if name == TRIGGER else max(1, int(round((infos[name].cycle_time_ms or trig_ms) / period_ms))))
            for name in REQUIRED
        }
        self._slot_list = list(self._slots.values())
        self._inputs = VehicleInputs(valid=False)
        self._steer: SteeringFrame | None = None
        self.last_echo = 0
        self.motor_torques_nm: tuple[float, float] | None = None
        self.motor_fallback = False
        self.faults_count: Counter[str] = Counter()
        self.frames_by_status: Counter[str] = Counter()

    def reset(self) -> None:
        """Forget the car: every message missing, no inputs and no motor torques, and every E2E receiver of the codec
        unsynchronised (the next frame of each message is INITIAL, whatever its counter). The counters are kept."""
        for slot in self._slot_list:
            slot.age = 1_000_000
            slot.bad_e2e = False
            slot.bad_range = False
        self._inputs = VehicleInputs(valid=False)
        self._steer = None
        self.last_echo = 0
        self.motor_torques_nm = None
        self.motor_fallback = False
        for rx in self.codec.receivers.values():
            rx.reset()

    def on_frame(self, d: DecodedFrame) -> bool:
        """Take one decoded frame; True when it is a cycle trigger: a VEH_IMU frame with a usable E2E status (module
        docstring). Its data may still be out of range (then the cycle runs with INPUT_RANGE)."""
        self.frames_by_status[_STATUS_NAME[d.status]] += 1
        slot = self._slots.get(d.name)
        good = d.status.is_usable and d.record is not None
        if slot is not None:
            if not good:
                slot.bad_e2e = True
            elif d.out_of_range:
                slot.bad_range = True
            else:
                slot.age = 0
                self._store(d)
        elif good and isinstance(d.record, MotorStatusFrame):
            self.motor_torques_nm = (d.record.torque_rl_nm, d.record.torque_rr_nm)
            self.motor_fallback = d.record.fallback
        if good and d.name == TRIGGER:
            self.last_echo = d.counter
            return True
        return False

    def _store(self, d: DecodedFrame) -> None:
        rec = d.record
        inp = self._inputs
        if isinstance(rec, SteeringFrame):
            inp.steer_wheel_rad = rec.steer_wheel_rad
            inp.steer_wheel_rate_radps = rec.steer_wheel_rate_radps
        elif isinstance(rec, SpeedFrame):
            inp.vx_mps = rec.vx_mps
        elif isinstance(rec, WheelSpeedsFrame):
            inp.wheel_speeds_mps = (rec.fl_mps, rec.fr_mps, rec.rl_mps, rec.rr_mps)
        elif isinstance(rec, ImuFrame):
            inp.yaw_rate_rps = rec.yaw_rate_rps
            inp.ax_mps2 = rec.ax_mps2
            inp.ay_mps2 = rec.ay_mps2
        elif isinstance(rec, DriverFrame):
            inp.torque_sum_nm = rec.torque_sum_nm
            inp.tv_enable = rec.tv_enable

    def cycle(self, t_s: float) -> tuple[VehicleInputs, int]:
        """Close one control cycle: the inputs (``valid`` set) and the fault bits (:class:`Fault`).

        Called once per trigger (or per missed trigger in real time). Ages every message by one cycle.
        """
        faults = 0
        for slot in self._slot_list:
            if slot.age >= slot.allowance:
                faults |= _E2E_BIT if slot.bad_e2e else _TIMEOUT_BIT
            if slot.bad_range:
                faults |= _RANGE_BIT
            slot.age += 1
            slot.bad_e2e = False
            slot.bad_range = False
        inp = self._inputs
        inp.t_s = t_s
        isfinite = math.isfinite
        inp.valid = (faults == 0 and isfinite(inp.steer_wheel_rad) and isfinite(inp.vx_mps)
                     and isfinite(inp.yaw_rate_rps) and isfinite(inp.ay_mps2) and isfinite(inp.torque_sum_nm))
        if faults:
            for bit in Fault:
                if faults & (1 << bit):
                    self.faults_count[bit.name] += 1
        out = VehicleInputs(
            inp.t_s, inp.steer_wheel_rad, inp.steer_wheel_rate_radps, inp.vx_mps, inp.wheel_speeds_mps,
            inp.yaw_rate_rps, inp.ax_mps2, inp.ay_mps2, inp.torque_sum_nm, inp.tv_enable, inp.valid,
        )
        return out, faults
