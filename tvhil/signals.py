"""Decoded signals exchanged between the car (or a log, or the simulator) and the controller, SI units.
Design notes: docs/design/core.md."""

from __future__ import annotations

import math

from dataclasses import dataclass, field
from enum import IntEnum


@dataclass
class VehicleInputs:
    """One control cycle's measured inputs, SI units.

    Attributes:
        t_s: time stamp of the measurement set, s.
        steer_wheel_rad: steering-wheel angle, rad, positive left (counter-clockwise).
        steer_wheel_rate_radps: steering-wheel rate, rad/s.
        vx_mps: vehicle speed, m/s.
        wheel_speeds_mps: FL, FR, RL, RR wheel circumferential speeds, m/s.
        yaw_rate_rps: yaw rate, rad/s, positive left.
        ax_mps2: longitudinal acceleration (IMU), m/s^2.
        ay_mps2: lateral acceleration (IMU), m/s^2, positive left.
        torque_sum_nm: driver's total rear torque request T_sum, N m at the wheels.
        tv_enable: the driver's torque-vectoring switch.
        valid: every input arrived fresh and passed its E2E and range checks this cycle.
    """

    t_s: float = 0.0
    steer_wheel_rad: float = 0.0
    steer_wheel_rate_radps: float = 0.0
    vx_mps: float = 0.0
    wheel_speeds_mps: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    yaw_rate_rps: float = 0.0
    ax_mps2: float = 0.0
    ay_mps2: float = 0.0
    torque_sum_nm: float = 0.0
    tv_enable: bool = True
    valid: bool = True


class Mode(IntEnum):
    """Controller mode, as sent in the TV status frame."""

    OFF = 0         # torque vectoring switched off (equal split)
    INACTIVE = 1    # below the activation speed (equal split)
    ACTIVE = 2      # torque vectoring active
    DEGRADED = 3    # inputs missing or invalid: M_z ramped to zero
    FAULT = 4       # internal fault (solver fallback persisting)


class Fault(IntEnum):
    """Fault bits of the TV status frame (bit positions)."""

    INPUT_TIMEOUT = 0
    INPUT_E2E = 1
    INPUT_RANGE = 2
    SOLVER_FALLBACK = 3
    SAFETY_CLIP = 4
    ALLOCATOR_SATURATED = 5


@dataclass
class ControllerStatus:
    """Every internal signal of one controller step (telemetry is data, not side effects). SI units.

    Fields that a controller does not compute stay at their defaults.
    """

    mode: Mode = Mode.OFF
    faults: int = 0
    delta_rad: float = 0.0
    r_ref_rps: float = 0.0
    vy_est_mps: float = 0.0
    beta_est_rad: float = 0.0
    mu_est: float = math.nan
    mz_ff_nm: float = 0.0
    mz_fb_nm: float = 0.0
    mz_demand_nm: float = 0.0
    mz_achieved_nm: float = 0.0
    fz_est_n: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    fy_est_n: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    t_min_nm: tuple[float, float] = (0.0, 0.0)
    t_max_nm: tuple[float, float] = (0.0, 0.0)
    motor_bound_nm: tuple[float, float] = (0.0, 0.0)
    power_bound_nm: tuple[float, float] = (0.0, 0.0)
    friction_bound_nm: tuple[float, float] = (0.0, 0.0)
    solver_status: int = 0
    solver_iterations: int = 0
    solve_time_s: float = 0.0
    fallback_count: int = 0
    step_time_s: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)


@dataclass
class ControllerOutput:
    """Wheel torque command, N m at the wheel, and the status record."""

    torque_rl_nm: float
    torque_rr_nm: float
    status: ControllerStatus
