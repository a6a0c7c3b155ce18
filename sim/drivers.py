"""Drivers: the speed-holding driver (PI on the total torque demand T_sum) and a preview path follower."""

from __future__ import annotations

import math

from tvhil.params import VehicleParams


class SpeedDriver:
    """Holds ``target_mps`` with a PI law on T_sum plus a feed-forward of the road loads (N m at the wheels).

    Gains from a first-order speed loop of time constant ``tau_s``: Kp = m r_e / tau, Ki = Kp / (2 tau)
    (well damped). ``coast_from_s``: from that time on the driver releases the pedal (T_sum = 0), as FMVSS 126 S7.9
    prescribes for sine with dwell. Anti-windup: the integrator stops while the output saturates.
    """

    def __init__(
        self,
        params: VehicleParams,
        target_mps: float,
        tau_s: float = 1.5,
        coast_from_s: float | None = None,
    ) -> None:
        self.p = params
        self.target_mps = target_mps
        self.kp = params.mass_kg * params.rolling_radius_m / tau_s
        self.ki = self.kp / (2.0 * tau_s)
        self.coast_from_s = coast_from_s
        self.integral = 0.0
        self.t_max = 2.0 * params.motor.peak_traction_torque_nm
        self.t_min = -2.0 * params.motor.peak_regen_torque_nm

    def torque_sum_nm(self, t_s: float, vx_mps: float, dt_s: float, grade_rad: float = 0.0) -> float:
        """T_sum request at time ``t_s`` for the present speed, N m."""
        if self.coast_from_s is not None and t_s >= self.coast_from_s:
            return 0.0
        p = self.p
        ff_force = (
            0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2 * vx_mps * abs(vx_mps)
            + p.rolling_resistance_coeff * p.mass_kg * p.gravity_mps2
            + p.mass_kg * p.gravity_mps2 * math.sin(grade_rad)
        )
        err = self.target_mps - vx_mps
        u = ff_force * p.rolling_radius_m + self.kp * err + self.ki * self.integral
        if self.t_min < u < self.t_max:
            self.integral += err * dt_s
        return min(max(u, self.t_min), self.t_max)


def pure_pursuit_delta(
    wheelbase_m: float, x: float, y: float, psi: float, target_x: float, target_y: float
) -> float:
    """Road-wheel angle that puts the rear axle on a circle through the preview point (pure pursuit), rad."""
    dx = target_x - x
    dy = target_y - y
    ld2 = dx * dx + dy * dy
    if ld2 < 1e-6:
        return 0.0
    # lateral offset of the target in the vehicle frame
    ly = -math.sin(psi) * dx + math.cos(psi) * dy
    return math.atan(2.0 * wheelbase_m * ly / ld2)
