"""Drivers: a speed-holding PI driver on T_sum, a longitudinal driver that also brakes, a preview path follower.
Wheel torques in N m (T_sum: both rear motors, negative = regen), SI otherwise. Design notes: docs/design/sim.md."""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

from tvhil.config.vehicle import VehicleParams

#: share of the friction-brake torque on the front axle. Typical passenger-car brake balance is 65-75 % front
#: (Bosch Automotive Handbook, 10th ed., "Braking systems": brake-force distribution); 0.7 is its middle.
BRAKE_FRONT_SHARE = 0.7
#: below this speed the car counts as stopped: the motors stop regenerating and the friction brakes hold the
#: whole deceleration request, m/s
STANDSTILL_MPS = 0.1
#: the speed PI may ask for at most this deceleration (friction brakes included), in g
MAX_SPEED_HOLD_DECEL_G = 1.0

NO_BRAKE: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


class LongitudinalDemand(NamedTuple):
    """What the driver's feet ask for in one control period.

    Attributes:
        torque_sum_nm: motor torque request of the two rear motors together, N m at the wheels (negative = regen).
        brake_nm: friction-brake torque per wheel FL, FR, RL, RR, N m, each >= 0 (it opposes the wheel's rotation).
    """

    torque_sum_nm: float
    brake_nm: tuple[float, float, float, float] = NO_BRAKE


def brake_split(brake_total_nm: float, front_share: float = BRAKE_FRONT_SHARE) -> tuple[float, float, float, float]:
    """Friction-brake torque ``brake_total_nm`` (N m, >= 0, the four wheels together) per wheel FL, FR, RL, RR:
    ``front_share`` on the front axle, the rest on the rear, each axle's share equally left and right."""
    b = max(brake_total_nm, 0.0)
    front = 0.5 * front_share * b
    rear = 0.5 * (1.0 - front_share) * b
    return (front, front, rear, rear)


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

    def coasting(self, t_s: float) -> bool:
        """The pedal is released at ``t_s`` (``coast_from_s`` reached)."""
        return self.coast_from_s is not None and t_s >= self.coast_from_s

    def road_load_n(self, vx_mps: float, grade_rad: float) -> float:
        """Feed-forward of the resistances at ``vx_mps`` on ``grade_rad`` (still air): drag + rolling + grade, N."""
        p = self.p
        return (
            0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2 * vx_mps * abs(vx_mps)
            + p.rolling_resistance_coeff * p.mass_kg * p.gravity_mps2
            + p.mass_kg * p.gravity_mps2 * math.sin(grade_rad)
        )

    def _speed_pi(self, vx_mps: float, dt_s: float, grade_rad: float, u_min_nm: float) -> float:
        """Wheel torque (N m, all wheels together) that holds the target: feed-forward + PI, clamped to
        [``u_min_nm``, t_max]; the integrator stops while the output saturates."""
        err = self.target_mps - vx_mps
        u = self.road_load_n(vx_mps, grade_rad) * self.p.rolling_radius_m + self.kp * err + self.ki * self.integral
        if u_min_nm < u < self.t_max:
            self.integral += err * dt_s
        return min(max(u, u_min_nm), self.t_max)

    def torque_sum_nm(self, t_s: float, vx_mps: float, dt_s: float, grade_rad: float = 0.0) -> float:
        """T_sum request at time ``t_s`` for the present speed, N m (motors only: at most the regen limit)."""
        if self.coasting(t_s):
            return 0.0
        return self._speed_pi(vx_mps, dt_s, grade_rad, self.t_min)


class LongitudinalDriver(SpeedDriver):
    """:class:`SpeedDriver` with brakes and a launch pedal: :meth:`demand` gives motor torque and friction brakes.

    In order of precedence at time t:

    1. ``decel_mps2(t) > 0``: follows that deceleration request open loop: total wheel torque
       (F_road - m a) r_e split by the brake balance: ``brake_front_share`` on the front friction brakes, the rear
       share by regeneration first (down to -2 ``peak_regen_torque_nm``), the rest of it by the rear friction
       brakes. Below :data:`STANDSTILL_MPS` the motors stop and the brakes hold m a r_e (:func:`brake_split`).
    2. Coasting (``coast_from_s`` reached): no torque, no brakes.
    3. ``torque_demand_nm`` given and the target speed not yet reached: that open-loop T_sum (launch: full
       torque), clamped to the motors' range. Once vx >= target the driver holds the target speed from then on.
    4. Speed hold (as :class:`SpeedDriver`): the PI may ask for down to -m g r_e (1 g), braking split as in 1.

    The speed integrator runs only in speed hold. One driver per run (it keeps state).
    """

    def __init__(
        self,
        params: VehicleParams,
        target_mps: float,
        tau_s: float = 1.5,
        coast_from_s: float | None = None,
        decel_mps2: Callable[[float], float] | None = None,
        torque_demand_nm: Callable[[float], float] | None = None,
        brake_front_share: float = BRAKE_FRONT_SHARE,
    ) -> None:
        super().__init__(params, target_mps, tau_s, coast_from_s)
        if not 0.0 <= brake_front_share <= 1.0:
            raise ValueError("brake_front_share must lie in [0, 1]")
        self.decel_mps2 = decel_mps2
        self.torque_demand_nm = torque_demand_nm
        self.brake_front_share = brake_front_share
        self.launched = torque_demand_nm is None  # True: the open-loop torque phase is over
        self.u_min_brake = -MAX_SPEED_HOLD_DECEL_G * params.mass_kg * params.gravity_mps2 * params.rolling_radius_m

    def _regen_first(self, wheel_torque_nm: float) -> LongitudinalDemand:
        """Split a total wheel torque (N m; negative = braking) into motors and friction brakes. Braking keeps the
        brake balance (``brake_front_share`` on the front friction brakes); the rear axle's share goes to the
        motors' regeneration first (down to the regen limit), the rest of it to the rear friction brakes. (Regen
        alone on the rear axle would brake the rear tyres far beyond the balance and spin the car in a turn.)"""
        if wheel_torque_nm >= 0.0:
            return LongitudinalDemand(min(wheel_torque_nm, self.t_max))
        brake = -wheel_torque_nm
        fl, fr, rl, rr = brake_split(brake, self.brake_front_share)
        regen = min(rl + rr, -self.t_min)  # the rear axle's share, by the motors first
        return LongitudinalDemand(-regen, (fl, fr, rl - 0.5 * regen, rr - 0.5 * regen))

    def demand(self, t_s: float, vx_mps: float, dt_s: float, grade_rad: float = 0.0) -> LongitudinalDemand:
        """Motor torque and friction brakes at time ``t_s`` (s) for speed ``vx_mps`` (m/s), control period
        ``dt_s`` (s) on grade ``grade_rad`` (rad); see the class for the modes."""
        decel = self.decel_mps2(t_s) if self.decel_mps2 is not None else 0.0
        if decel > 0.0:
            p = self.p
            if vx_mps <= STANDSTILL_MPS:
                hold_nm = p.mass_kg * decel * p.rolling_radius_m
                return LongitudinalDemand(0.0, brake_split(hold_nm, self.brake_front_share))
            force = self.road_load_n(vx_mps, grade_rad) - p.mass_kg * decel
            return self._regen_first(force * p.rolling_radius_m)
        if self.coasting(t_s):
            return LongitudinalDemand(0.0)
        if not self.launched and self.torque_demand_nm is not None:
            if vx_mps < self.target_mps:
                return LongitudinalDemand(min(max(self.torque_demand_nm(t_s), self.t_min), self.t_max))
            self.launched = True
        return self._regen_first(self._speed_pi(vx_mps, dt_s, grade_rad, self.u_min_brake))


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
