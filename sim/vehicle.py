"""The simulated car as one object: plant, motors, driver, maneuver, road and air schedules, and its trace.

Used the same way by the batch simulation (controller called directly) and by the CAN vehicle node (controller on
the other side of the bus): each control period, :meth:`SimulatedVehicle.sense` gives the sensor values and
:meth:`SimulatedVehicle.advance` applies a torque command for one period of plant steps.
"""

from __future__ import annotations

import math

from sim.drivers import SpeedDriver
from sim.maneuvers import Maneuver
from sim.plant import Environment, Plant
from sim.schedule import Schedule
from tvhil.params import VehicleParams
from tvhil.signals import ControllerStatus, VehicleInputs
from tvhil.trace import Trace

WHEELS = ("fl", "fr", "rl", "rr")

TRUTH_COLUMNS = [
    "t_s", "steer_wheel_rad", "delta_rad", "vx_mps", "vy_mps", "r_rps", "beta_rad", "x_m", "y_m", "psi_rad",
    "ax_mps2", "ay_mps2", "torque_sum_nm", "t_rl_cmd_nm", "t_rr_cmd_nm", "t_rl_nm", "t_rr_nm", "mz_rear_nm",
    *[f"fz_{w}_n" for w in WHEELS], *[f"fx_{w}_n" for w in WHEELS], *[f"fy_{w}_n" for w in WHEELS],
    *[f"alpha_{w}_rad" for w in WHEELS], "mu", "grade_rad", "wind_mps",
]
CONTROL_COLUMNS = [
    "mode", "faults", "r_ref_rps", "vy_est_mps", "beta_est_rad", "mz_ff_nm", "mz_fb_nm", "mz_demand_nm",
    "mz_achieved_nm", "t_rl_min_nm", "t_rl_max_nm", "t_rr_min_nm", "t_rr_max_nm", "solver_status",
    "solver_iterations", "solve_time_s", "fallback_count",
]


def _status_row(s: ControllerStatus) -> tuple[float, ...]:
    return (
        float(s.mode), float(s.faults), s.r_ref_rps, s.vy_est_mps, s.beta_est_rad, s.mz_ff_nm, s.mz_fb_nm,
        s.mz_demand_nm, s.mz_achieved_nm, s.t_min_nm[0], s.t_max_nm[0], s.t_min_nm[1], s.t_max_nm[1],
        float(s.solver_status), float(s.solver_iterations), s.solve_time_s, float(s.fallback_count),
    )


class SimulatedVehicle:
    """One simulated run: ``plant_dt_s`` integration step, ``control_dt_s`` sensor/command period (a multiple)."""

    def __init__(
        self,
        params: VehicleParams,
        maneuver: Maneuver,
        speed_mps: float,
        mu: Schedule | None = None,
        grade: Schedule | None = None,
        wind: Schedule | None = None,
        plant_dt_s: float = 0.001,
        control_dt_s: float = 0.01,
        record_every: int = 1,
    ) -> None:
        ratio = control_dt_s / plant_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("control_dt_s must be a whole multiple of plant_dt_s")
        self.params = params
        self.maneuver = maneuver
        self.mu = mu or Schedule.const(params.mu)
        self.grade = grade or Schedule.const(0.0)
        self.wind = wind or Schedule.const(0.0)
        self.plant = Plant(params, plant_dt_s)
        self.control_dt_s = control_dt_s
        self.steps_per_cycle = int(round(ratio))
        self.record_every = max(1, record_every)
        self.env = Environment(self.mu(0.0), self.grade(0.0), self.wind(0.0))
        self.state = self.plant.initial_state(speed_mps, self.env)
        self.driver = SpeedDriver(params, speed_mps, coast_from_s=maneuver.coast_from_s)
        self.trace = Trace(TRUTH_COLUMNS + CONTROL_COLUMNS)
        self.torque_sum_nm = 0.0
        self.t_cmd = (0.0, 0.0)
        self._status_row = _status_row(ControllerStatus())
        self._n_steps = int(round(maneuver.duration_s / plant_dt_s))
        self._k = 0
        self._ratio = params.steering_ratio
        self._max_sw = params.max_steer_wheel_deg * math.pi / 180.0
        self.steer_wheel_rad = 0.0
        self._prev_steer = 0.0
        self._steer_rate = 0.0

    @property
    def t_s(self) -> float:
        """Simulated time, s."""
        return self._k * self.plant.dt_s

    @property
    def done(self) -> bool:
        """The maneuver's duration has elapsed."""
        return self._k >= self._n_steps

    def _steer(self, t: float) -> float:
        sw = self.maneuver.steer(t, self.state)
        return max(-self._max_sw, min(self._max_sw, sw))

    def sense(self) -> VehicleInputs:
        """Sensor values at the start of a control period (the driver's T_sum is updated here), SI units."""
        st = self.state
        t = self.t_s
        self._update_env(t)
        self.torque_sum_nm = self.driver.torque_sum_nm(t, st.vx, self.control_dt_s, self.env.grade_rad)
        sw = self._steer(t)
        self.steer_wheel_rad = sw
        return VehicleInputs(
            t_s=t,
            steer_wheel_rad=sw,
            steer_wheel_rate_radps=self._steer_rate,
            vx_mps=st.vx,
            wheel_speeds_mps=self.plant.wheel_speeds_mps(st),
            yaw_rate_rps=st.r,
            ax_mps2=st.ax,
            ay_mps2=st.ay,
            torque_sum_nm=self.torque_sum_nm,
            tv_enable=True,
            valid=True,
        )

    def _update_env(self, t: float) -> None:
        env = self.env
        env.mu = self.mu(t)
        env.grade_rad = self.grade(t)
        env.wind_mps = self.wind(t)

    def advance(self, t_rl_cmd_nm: float, t_rr_cmd_nm: float, status: ControllerStatus | None = None) -> None:
        """Apply the rear torque commands (N m) for one control period of plant steps."""
        self.t_cmd = (t_rl_cmd_nm, t_rr_cmd_nm)
        if status is not None:
            self._status_row = _status_row(status)
        plant = self.plant
        st = self.state
        env = self.env
        dt = plant.dt_s
        inv_ratio = 1.0 / self._ratio
        sw_start = self._prev_steer
        # constant road and air (the usual case): the environment set at construction never changes
        varying = not (self.mu.constant and self.grade.constant and self.wind.constant)
        steer = self.maneuver.steer
        max_sw = self._max_sw
        step = plant.step
        record = self._record
        every = self.record_every
        k = self._k
        k_end = min(k + self.steps_per_cycle, self._n_steps)
        while k < k_end:
            t = k * dt
            if varying:
                self._update_env(t)
            sw = max(-max_sw, min(max_sw, steer(t, st)))  # _steer(t), written out
            step(st, sw * inv_ratio, t_rl_cmd_nm, t_rr_cmd_nm, env)
            k += 1
            self._k = k
            self.steer_wheel_rad = sw
            if k % every == 0:
                record(sw)
        self._steer_rate = (self.steer_wheel_rad - sw_start) / self.control_dt_s
        self._prev_steer = self.steer_wheel_rad

    def _record(self, sw: float) -> None:
        st = self.state
        env = self.env
        self.plant.record_forces(st, env)
        fz, fx, fy, al = st.fz, st.fx, st.fy, st.alpha
        t_cmd = self.t_cmd
        self.trace.append(
            (
                st.t_s, sw, st.delta, st.vx, st.vy, st.r, st.beta_rad, st.x, st.y, st.psi, st.ax, st.ay,
                self.torque_sum_nm, t_cmd[0], t_cmd[1], st.t_rl_nm, st.t_rr_nm, st.mz_rear_nm,
                fz[0], fz[1], fz[2], fz[3], fx[0], fx[1], fx[2], fx[3], fy[0], fy[1], fy[2], fy[3],
                al[0], al[1], al[2], al[3], env.mu, env.grade_rad, env.wind_mps, *self._status_row,
            )
        )
