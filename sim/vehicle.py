"""The simulated car as one object (plant, motors, brakes, sensors, driver, maneuver, road, trace): sense() and
advance() once per control period, for the batch runs and the CAN node alike. Design notes: docs/design/sim.md."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numba import njit

from sim import PLANT_DT_S
from sim.antilock import AntiLockBrakes
from sim.drivers import LongitudinalDriver
from sim.maneuvers import Maneuver
from sim import plant_kernel as kernel
from sim.plant import Environment, Plant, V_SLIP_MIN_MPS
from sim.schedule import RoadFriction, Schedule
from sim.sensors import SensorModel
from tvhil.config.vehicle import VehicleParams
from tvhil.config.sensors import SensorParams
from tvhil.errors import ModelError
from tvhil.signals import ControllerStatus, VehicleInputs
from tvhil.telemetry.trace import Trace, open_row_writer

WHEELS = ("fl", "fr", "rl", "rr")

TRUTH_COLUMNS = [
    "t_s", "steer_wheel_rad", "delta_rad", "vx_mps", "vy_mps", "r_rps", "beta_rad", "x_m", "y_m", "psi_rad",
    "ax_mps2", "ay_mps2", "torque_sum_nm", "t_rl_cmd_nm", "t_rr_cmd_nm", "t_rl_nm", "t_rr_nm", "mz_rear_nm",
    *[f"fz_{w}_n" for w in WHEELS], *[f"fx_{w}_n" for w in WHEELS], *[f"fy_{w}_n" for w in WHEELS],
    *[f"alpha_{w}_rad" for w in WHEELS], "mu", "grade_rad", "wind_mps",
    *[f"omega_{w}_rps" for w in WHEELS], *[f"kappa_{w}" for w in WHEELS], *[f"brake_{w}_nm" for w in WHEELS],
    "mu_left", "mu_right", "distance_m",
]
CONTROL_COLUMNS = [
    "mode", "faults", "r_ref_rps", "vy_est_mps", "beta_est_rad", "mz_ff_nm", "mz_fb_nm", "mz_demand_nm",
    "mz_achieved_nm", "t_rl_min_nm", "t_rl_max_nm", "t_rr_min_nm", "t_rr_max_nm", "solver_status",
    "solver_iterations", "solve_time_s", "fallback_count", "mu_est",
]
#: the columns of a car's trace: truth, then what the controller reported
TRACE_COLUMNS = TRUTH_COLUMNS + CONTROL_COLUMNS
_COL = {c: i for i, c in enumerate(TRACE_COLUMNS)}
#: trace columns of the plant's record columns (sim.plant_kernel.REC_*), in that order
_REC_TO_TRACE = np.array([_COL[c] for c in (
    "t_s", "delta_rad", "vx_mps", "vy_mps", "r_rps", "x_m", "y_m", "psi_rad", "ax_mps2", "ay_mps2", "t_rl_nm",
    "t_rr_nm", "mz_rear_nm", *[f"fz_{w}_n" for w in WHEELS], *[f"fx_{w}_n" for w in WHEELS],
    *[f"fy_{w}_n" for w in WHEELS], *[f"alpha_{w}_rad" for w in WHEELS], *[f"omega_{w}_rps" for w in WHEELS],
    *[f"kappa_{w}" for w in WHEELS])])
assert len(_REC_TO_TRACE) == kernel.NREC
#: trace columns that stay the same over a control period, in :meth:`SimulatedVehicle._record`'s order
_CONST = np.array([_COL[c] for c in (
    "torque_sum_nm", "t_rl_cmd_nm", "t_rr_cmd_nm", "mu", "grade_rad", "wind_mps", *[f"brake_{w}_nm" for w in WHEELS],
    "mu_left", "mu_right", "distance_m", *CONTROL_COLUMNS)])
_N_CONST = len(_CONST)
_SW, _BETA = _COL["steer_wheel_rad"], _COL["beta_rad"]
_OMEGA = np.array([_COL[f"omega_{w}_rps"] for w in WHEELS])
_VX_VY_R_DELTA = [kernel.REC_VX, kernel.REC_VY, kernel.REC_R, kernel.REC_DELTA]
#: rows a long-running car holds in memory (:func:`live_trace`): one 10 ms control period at the 1 kHz default
LIVE_TRACE_ROWS = 10


def live_trace(out: Path | None) -> Trace:
    """The trace of a car that may run for hours (``tvhil sim``): the newest :data:`LIVE_TRACE_ROWS` rows in memory
    (what the live telemetry reads), every row streamed to ``out`` (``.csv`` or ``.parquet``) when given."""
    return Trace(TRACE_COLUMNS, keep=LIVE_TRACE_ROWS, out=None if out is None else open_row_writer(out, TRACE_COLUMNS))


@njit(cache=True, error_model="numpy")
def _fill_rows(rows: np.ndarray, rec: np.ndarray, m: int, rec_to_trace: np.ndarray, sws: np.ndarray, first: int,
               n: int, every: int, sw_col: int, beta_col: int, v_min: float, const_cols: np.ndarray,
               const: np.ndarray) -> None:
    """The first ``m`` trace rows of a control period from the plant's records ``rec`` (one per recorded step):
    the record's columns, the steering wheel's angle ``sws[j]`` of each recorded step ``j`` (those of the ``n``
    steps for which ``first + j + 1`` is a multiple of ``every``), the sideslip angle atan2(vy, max(|vx|, v_min))
    and the values ``const`` that hold over the period (in the columns ``const_cols``)."""
    i = 0
    for j in range(n):
        if (first + j + 1) % every != 0:
            continue
        row = rows[i]
        r = rec[i]
        for c in range(rec_to_trace.shape[0]):
            row[rec_to_trace[c]] = r[c]
        row[sw_col] = sws[j]
        den = abs(r[kernel.REC_VX])
        if den < v_min:  # max(|vx|, v_min), a NaN speed kept as NaN
            den = v_min
        row[beta_col] = math.atan2(r[kernel.REC_VY], den)
        for c in range(const_cols.shape[0]):
            row[const_cols[c]] = const[c]
        i += 1
        if i == m:
            return


def _status_row(s: ControllerStatus) -> tuple[float, ...]:
    return (
        float(s.mode), float(s.faults), s.r_ref_rps, s.vy_est_mps, s.beta_est_rad, s.mz_ff_nm, s.mz_fb_nm,
        s.mz_demand_nm, s.mz_achieved_nm, s.t_min_nm[0], s.t_max_nm[0], s.t_min_nm[1], s.t_max_nm[1],
        float(s.solver_status), float(s.solver_iterations), s.solve_time_s, float(s.fallback_count), s.mu_est,
    )


class SimulatedVehicle:
    """One simulated run: ``plant_dt_s`` integration step, ``control_dt_s`` sensor/command period (a multiple); the
    car's sensors are the vehicle's ``sensors`` (none: ideal), their noise seeded by ``sensor_seed`` (default: the
    ``[sensors] seed``). Every ``record_every``-th plant step becomes a row of ``trace`` (:data:`TRACE_COLUMNS`;
    default: a trace that holds every row, for batch runs; a long-running node passes one that keeps a bounded
    ring and streams its rows to a file)."""

    def __init__(
        self,
        params: VehicleParams,
        maneuver: Maneuver,
        speed_mps: float,
        mu: RoadFriction | Schedule | None = None,
        grade: Schedule | None = None,
        wind: Schedule | None = None,
        plant_dt_s: float = PLANT_DT_S,
        control_dt_s: float = 0.01,
        record_every: int = 1,
        sensor_seed: int | None = None,
        trace: Trace | None = None,
    ) -> None:
        ratio = control_dt_s / plant_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("control_dt_s must be a whole multiple of plant_dt_s")
        self.params = params
        self.maneuver = maneuver
        if mu is None:
            mu = RoadFriction.uniform(params.mu)
        elif isinstance(mu, Schedule):
            mu = RoadFriction(mu, mu)
        self.mu: RoadFriction = mu
        self.grade = grade or Schedule.const(0.0)
        self.wind = wind or Schedule.const(0.0)
        self.plant = Plant(params, plant_dt_s)
        self.control_dt_s = control_dt_s
        self.steps_per_cycle = int(round(ratio))
        self.record_every = max(1, record_every)
        self.distance_m = 0.0
        mu_l, mu_r = self.mu.at(0.0, 0.0)
        self.env = Environment(mu_l, mu_r, self.grade(0.0), self.wind(0.0))
        self._env_at = (0.0, 0.0)  # (time, distance) that env is of
        start = maneuver.start_speed_mps if maneuver.start_speed_mps is not None else speed_mps
        self.state = self.plant.initial_state(start, self.env)
        self.driver = LongitudinalDriver(
            params, speed_mps, coast_from_s=maneuver.coast_from_s, decel_mps2=maneuver.decel_mps2,
            torque_demand_nm=maneuver.torque_demand_nm, brake_front_share=params.brakes.front_share,
        )
        sp = params.sensors or SensorParams.ideal()
        self.sensors = SensorModel(sp, sp.seed if sensor_seed is None else sensor_seed, control_dt_s)
        if trace is not None and trace.columns != TRACE_COLUMNS:
            raise ValueError("the car's trace must have the columns TRACE_COLUMNS")
        self._n_steps = int(round(maneuver.duration_s / plant_dt_s))
        self.trace = trace if trace is not None else Trace(TRACE_COLUMNS, capacity=self._n_steps // self.record_every)
        self.torque_sum_nm = 0.0
        self.brakes_nm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.t_cmd = (0.0, 0.0)
        self._status_row = _status_row(ControllerStatus())
        self._k = 0
        self._ratio = params.steering_ratio
        self._max_sw = params.max_steer_wheel_deg * math.pi / 180.0
        self._brake_max = (params.brakes.max_torque_front_nm,) * 2 + (params.brakes.max_torque_rear_nm,) * 2
        # the car's ABS (the seed's linear model has no wheel speeds to hold)
        self.anti_lock = (AntiLockBrakes(control_dt_s) if params.brakes.anti_lock and not self.plant.linear
                          else None)
        self.steer_wheel_rad = 0.0
        self._prev_steer = 0.0
        self._steer_rate = 0.0
        self._deltas = np.zeros(self.steps_per_cycle)
        self._sw = np.zeros(self.steps_per_cycle)
        self._rec = np.zeros((self.steps_per_cycle, kernel.NREC))  # the plant's records of one period
        self._rows = np.zeros((self.steps_per_cycle, len(TRACE_COLUMNS)))  # their trace rows
        self._const = np.zeros(_N_CONST)  # the trace columns that hold over a period (_CONST)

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
        """Sensor values at the start of a control period, as the car's sensors measure them (the driver's T_sum and
        brakes are updated here), SI units. The vehicle speed is the ESC's reference speed of a rear-drive car: the
        mean of the undriven front wheels' speeds (the seed model: the true v_x)."""
        st = self.state
        t = self.t_s
        self._update_env(t)
        demand = self.driver.demand(t, st.vx, self.control_dt_s, self.env.grade_rad)
        self.torque_sum_nm = demand.torque_sum_nm
        bmax = self._brake_max
        b = demand.brake_nm
        self.brakes_nm = (min(b[0], bmax[0]), min(b[1], bmax[1]), min(b[2], bmax[2]), min(b[3], bmax[3]))
        sw = self._steer(t)
        self.steer_wheel_rad = sw
        ws = self.plant.wheel_speeds_mps(st)
        v_ref = st.vx if self.plant.linear else 0.5 * (ws[0] + ws[1])
        return self.sensors.measure(VehicleInputs(
            t_s=t,
            steer_wheel_rad=sw,
            steer_wheel_rate_radps=self._steer_rate,
            vx_mps=v_ref,
            wheel_speeds_mps=ws,
            yaw_rate_rps=st.r,
            ax_mps2=st.ax,
            ay_mps2=st.ay,
            torque_sum_nm=self.torque_sum_nm,
            tv_enable=True,
            valid=True,
        ))

    def _update_env(self, t: float) -> None:
        key = (t, self.distance_m)
        if key == self._env_at:  # sense() and advance() of one period: the same time and distance
            return
        self._env_at = key
        env = self.env
        env.mu_left, env.mu_right = self.mu.at(t, self.distance_m)
        env.grade_rad = self.grade(t)
        env.wind_mps = self.wind(t)

    def advance(self, t_rl_cmd_nm: float, t_rr_cmd_nm: float, status: ControllerStatus | None = None) -> None:
        """Apply the rear torque commands (N m) for one control period of plant steps.

        The driver's steering is evaluated at every plant step's time from the state at the period's start (a
        closed-loop driver sampled at the control rate); the road and air are those of the period's start.

        Raises:
            ModelError: the state is no longer finite after the period's steps (nothing of it is recorded).
        """
        self.t_cmd = (t_rl_cmd_nm, t_rr_cmd_nm)
        if status is not None:
            self._status_row = _status_row(status)
        plant = self.plant
        st = self.state
        dt = plant.dt_s
        k = self._k
        n = min(self.steps_per_cycle, self._n_steps - k)
        if n <= 0:
            return
        self._update_env(k * dt)
        sw_start = self._prev_steer
        inv_ratio = 1.0 / self._ratio
        steer = self.maneuver.steer
        lim = self._max_sw
        sws = self._sw
        deltas = self._deltas
        sws[:n] = [max(-lim, min(lim, steer((k + j) * dt, st))) for j in range(n)]  # as _steer() at each step
        np.multiply(sws[:n], inv_ratio, out=deltas[:n])
        if self.anti_lock is not None:  # the ABS releases a wheel's brake and regeneration once it slips too far
            self.brakes_nm, (t_rl_cmd_nm, t_rr_cmd_nm) = self.anti_lock.step(
                plant.wheel_speeds_mps(st), plant.free_rolling_speeds_mps(st.vx, st.vy, st.r, st.delta),
                self.brakes_nm, (t_rl_cmd_nm, t_rr_cmd_nm))
        vx0 = st.vx
        rec = self._rec
        m = plant.run_recorded(st, deltas[:n], t_rl_cmd_nm, t_rr_cmd_nm, self.env, self.brakes_nm, k,
                               self.record_every, rec)
        if not math.isfinite(st.xv.sum()):  # one NaN or inf anywhere in the state
            raise ModelError(
                f"the simulated car's state is not finite after t = {(k + n) * dt:.3f} s (vx {st.vx:g} m/s, "
                f"r {st.r:g} rad/s): its vehicle or tyre parameters make the model diverge at the plant's "
                f"{dt * 1e3:g} ms step")
        if m:
            self._record(m, k, n)
        self._k = k + n
        self.distance_m += 0.5 * (vx0 + st.vx) * n * dt
        self.steer_wheel_rad = float(sws[n - 1])
        self._steer_rate = (self.steer_wheel_rad - sw_start) / self.control_dt_s
        self._prev_steer = self.steer_wheel_rad

    def _record(self, m: int, k: int, n: int) -> None:
        """The trace rows of the ``m`` steps of this period (steps ``k`` to ``k + n - 1``) that the plant recorded
        (:meth:`sim.plant.Plant.run_recorded`), appended in one go: the kernel's columns, the steering wheel's angle
        at each, the sideslip angle, and what stays the same over the period (driver, command, road, air, brakes,
        distance at its start, the controller's status)."""
        env = self.env
        t_cmd = self.t_cmd
        self._const[:] = (self.torque_sum_nm, t_cmd[0], t_cmd[1], env.mu, env.grade_rad, env.wind_mps,
                          *self.brakes_nm, env.mu_left, env.mu_right, self.distance_m, *self._status_row)
        rows = self._rows
        _fill_rows(rows, self._rec, m, _REC_TO_TRACE, self._sw, k, n, self.record_every, _SW, _BETA, V_SLIP_MIN_MPS,
                   _CONST, self._const)
        rows = rows[:m]
        if self.plant.linear:  # no wheel states: the free-rolling speeds over the rolling radius
            re = self.params.rolling_radius_m
            speeds = self.plant.free_rolling_speeds_mps
            rows[:, _OMEGA] = [[v / re for v in speeds(vx, vy, r, d)]
                               for vx, vy, r, d in self._rec[:m, _VX_VY_R_DELTA].tolist()]
        self.trace.extend(rows)
