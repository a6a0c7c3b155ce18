"""Online sensor offsets: the yaw-rate gyro's bias and the steering-wheel angle's offset, learned at standstill
and on straight driving (SI units). Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvhil.control.linear import steady_state_yaw_gain
from tvhil.config.vehicle import VehicleParams


@dataclass(frozen=True)
class OffsetConfig:
    """Tuning of :class:`SensorOffsets` (see the design notes for each condition).

    Attributes:
        standstill_speed_mps: every wheel speed and the speed signal below this: standstill, m/s.
        standstill_tau_s: time constant of the gyro bias at standstill, s.
        straight_min_speed_mps: straight-driving learning only above this speed, m/s.
        straight_max_steer_rad: ... with the corrected steering-wheel angle within this of the centre, rad.
        straight_max_steer_rate_radps: ... and the steering-wheel rate below this, rad/s.
        straight_max_ay_mps2: ... and |a_y| below this, m/s^2.
        straight_settle_s: ... all of it for at least this long, s.
        straight_tau_s: time constant of the gyro bias while driving straight, s.
        steer_tau_s: time constant of the steering offset while driving straight, s.
        yaw_rate_bias_max_rps: bound of the gyro bias, rad/s.
        steer_offset_max_rad: bound of the steering-wheel angle offset, rad.
    """

    standstill_speed_mps: float = 0.1
    standstill_tau_s: float = 1.0
    straight_min_speed_mps: float = 8.0
    straight_max_steer_rad: float = math.radians(5.0)
    straight_max_steer_rate_radps: float = math.radians(10.0)
    straight_max_ay_mps2: float = 0.6
    straight_settle_s: float = 1.0
    straight_tau_s: float = 10.0
    steer_tau_s: float = 20.0
    yaw_rate_bias_max_rps: float = math.radians(2.0)
    steer_offset_max_rad: float = math.radians(10.0)


def _clip(x: float, bound: float) -> float:
    return -bound if x < -bound else bound if x > bound else x


class SensorOffsets:
    """Learns the gyro bias and the steering-wheel offset; :meth:`step` returns the corrected readings.

    Args:
        params: the controller's vehicle (its linear steady-state yaw gain and steering ratio).
        dt_s: control period, s. config: tuning (default :class:`OffsetConfig`).
    """

    def __init__(self, params: VehicleParams, dt_s: float, config: OffsetConfig | None = None) -> None:
        self.config = config or OffsetConfig()
        self.params = params
        self.ratio = params.steering_ratio
        self.dt_s = dt_s
        # the compiled gain loaded now: left to the first cycle after a second of straight driving, numba loads it
        # from its cache inside that cycle (2.4-12.5 ms measured: a 1 kHz loop missed its deadline there)
        steady_state_yaw_gain(params, self.config.straight_min_speed_mps)
        self.reset()

    def reset(self) -> None:
        """Forget both offsets (a new drive: the sensors' offsets may have changed)."""
        self.yaw_rate_bias_rps = 0.0
        self.steer_offset_rad = 0.0
        self.calibrated_at_standstill = False
        self._straight_s = 0.0
        self.state = "idle"

    def step(self, vx_mps: float, wheel_speeds_mps: tuple[float, float, float, float], steer_wheel_rad: float,
             steer_wheel_rate_radps: float, yaw_rate_rps: float, ay_mps2: float) -> tuple[float, float]:
        """Learn from this cycle's readings; returns (corrected yaw rate rad/s, corrected steering-wheel angle rad)."""
        c = self.config
        dt = self.dt_s
        sw = steer_wheel_rad - self.steer_offset_rad
        r = yaw_rate_rps - self.yaw_rate_bias_rps
        slow = c.standstill_speed_mps
        if abs(vx_mps) < slow and all(abs(w) < slow for w in wheel_speeds_mps):
            self.state = "standstill"
            self._straight_s = 0.0
            a = dt / (c.standstill_tau_s + dt)
            self.yaw_rate_bias_rps = _clip(self.yaw_rate_bias_rps + a * r, c.yaw_rate_bias_max_rps)
            self.calibrated_at_standstill = True
        elif (vx_mps > c.straight_min_speed_mps and abs(sw) < c.straight_max_steer_rad
              and abs(steer_wheel_rate_radps) < c.straight_max_steer_rate_radps and abs(ay_mps2) < c.straight_max_ay_mps2):
            self._straight_s += dt
            if self._straight_s >= c.straight_settle_s:
                gain = steady_state_yaw_gain(self.params, vx_mps) / self.ratio  # r_ss per steering-wheel rad
                residual = r - gain * sw  # what the offsets have not explained yet, rad/s
                if self.calibrated_at_standstill:
                    self.state = "straight: steering offset"
                    # the steering that would explain the measured yaw rate, minus the corrected steering
                    a = dt / (c.steer_tau_s + dt)
                    self.steer_offset_rad = _clip(self.steer_offset_rad - a * residual / gain, c.steer_offset_max_rad)
                else:
                    self.state = "straight: gyro bias"
                    a = dt / (c.straight_tau_s + dt)
                    self.yaw_rate_bias_rps = _clip(self.yaw_rate_bias_rps + a * residual, c.yaw_rate_bias_max_rps)
            else:
                self.state = "straight: settling"
        else:
            self.state = "idle"
            self._straight_s = 0.0
        return yaw_rate_rps - self.yaw_rate_bias_rps, steer_wheel_rad - self.steer_offset_rad
