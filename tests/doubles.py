"""Test doubles shared by the link and fault tests."""

from __future__ import annotations

from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput, ControllerStatus, Mode, VehicleInputs


class FixedMz:
    """A test controller: equal split plus a constant yaw moment (so ramps and fallbacks are visible)."""

    name = "fixed-mz"

    def __init__(self, params: VehicleParams, mz_nm: float) -> None:
        self.p = params
        self.mz = mz_nm

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        d = self.mz * self.p.rolling_radius_m / self.p.track_rear_m
        half = 0.5 * inputs.torque_sum_nm
        return ControllerOutput(half - d, half + d, ControllerStatus(mode=Mode.ACTIVE, mz_demand_nm=self.mz))

    def reset(self) -> None:
        pass


class CapturePort:
    """A port double for a controller node: records what the node sends (no receive side)."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.frames_sent: dict[int, int] = {}
        self.frames_received: dict[int, int] = {}

    def send(self, fid: int, data: bytes, *, is_extended_id: bool = False) -> None:
        self.sent.append((fid, data))


#: controller overrides that switch the online estimates and the stability envelope off: the control law, the
#: Kalman filter or the MPC's QP alone, with the friction given. For unit tests of a mechanism only; a result made
#: this way is an oracle result (docs/results.md labels its rows so), never the product's.
ESTIMATES_OFF = {"estimation.friction": False, "estimation.sideslip_observer": False, "estimation.envelope": False}
