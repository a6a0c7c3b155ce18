"""The controller interface and the equal-split controller (``--controller off``)."""

from __future__ import annotations

from typing import Protocol

from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput, ControllerStatus, Mode, VehicleInputs


class Controller(Protocol):
    """A torque-vectoring controller: one call per control period."""

    name: str

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        """Compute the wheel torques for this cycle from decoded inputs (SI units)."""
        ...

    def reset(self) -> None:
        """Forget all internal state (filters, integrators, last command)."""
        ...


def equal_split(torque_sum_nm: float, p: VehicleParams) -> tuple[float, float]:
    """T_RL = T_RR = T_sum / 2, clipped to one motor's torque limits (no yaw moment). N m."""
    half = 0.5 * torque_sum_nm
    half = min(max(half, -p.motor.peak_regen_torque_nm), p.motor.peak_traction_torque_nm)
    return half, half


class EqualSplit:
    """The passive car: no torque vectoring (M_z = 0)."""

    name = "off"

    def __init__(self, params: VehicleParams) -> None:
        self.params = params

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        """Equal split of the driver's T_sum."""
        t_rl, t_rr = equal_split(inputs.torque_sum_nm, self.params)
        return ControllerOutput(t_rl, t_rr, ControllerStatus(mode=Mode.OFF))

    def reset(self) -> None:
        """Nothing to forget."""
