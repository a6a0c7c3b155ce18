"""The nonlinear rear-wheel-drive plant: a 3-DOF body on four spinning wheels with Magic Formula tyres (SI units);
the Python face of sim.plant_kernel. Design notes: docs/design/sim.md; equations: sim/MODEL.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import plant_kernel as k
from sim.motor import MotorModel
from sim.plant_kernel import V_SLIP_MIN_MPS
from sim.tyre import coefficient_array
from tvhil.config.vehicle import VehicleParams

__all__ = ["Environment", "Plant", "PlantState", "V_SLIP_MIN_MPS"]

NO_BRAKES = (0.0, 0.0, 0.0, 0.0)


@dataclass
class Environment:
    """Road and air at one instant: friction under the left and right wheels, grade (rad, positive uphill), head
    wind (m/s)."""

    mu_left: float = 1.0
    mu_right: float = 1.0
    grade_rad: float = 0.0
    wind_mps: float = 0.0

    @classmethod
    def uniform(cls, mu: float, grade_rad: float = 0.0, wind_mps: float = 0.0) -> "Environment":
        """The same friction ``mu`` under all four wheels."""
        return cls(mu, mu, grade_rad, wind_mps)

    @property
    def mu(self) -> float:
        """The lower of the two sides' friction coefficients."""
        return min(self.mu_left, self.mu_right)


def _pair(a: np.ndarray, i: int) -> tuple[float, float, float, float]:
    return float(a[i]), float(a[i + 1]), float(a[i + 2]), float(a[i + 3])


class PlantState:
    """The plant's state (arrays the kernel works on) with named SI views; wheel order FL, FR, RL, RR.

    ``fx``, ``fy``, ``alpha``, ``kappa`` and ``mz_rear_nm`` are those of the last :meth:`Plant.record_forces`.
    """

    __slots__ = ("xv", "hv", "aux", "fzv")

    def __init__(self, vx: float = 0.0) -> None:
        self.xv = np.zeros(k.NX)
        self.hv = np.zeros(k.NH)
        self.aux = np.zeros(k.NA)
        self.fzv = np.zeros(4)
        self.xv[k.VX] = vx

    def copy(self) -> "PlantState":
        """An independent copy."""
        new = PlantState()
        new.xv[:] = self.xv
        new.hv[:] = self.hv
        new.aux[:] = self.aux
        new.fzv[:] = self.fzv
        return new

    # body
    @property
    def vx(self) -> float:
        """Longitudinal velocity, m/s."""
        return float(self.xv[k.VX])

    @property
    def vy(self) -> float:
        """Lateral velocity, m/s."""
        return float(self.xv[k.VY])

    @property
    def r(self) -> float:
        """Yaw rate, rad/s."""
        return float(self.xv[k.R])

    @property
    def x(self) -> float:
        """Position X, m."""
        return float(self.xv[k.X])

    @property
    def y(self) -> float:
        """Position Y, m."""
        return float(self.xv[k.Y])

    @property
    def psi(self) -> float:
        """Heading, rad."""
        return float(self.xv[k.PSI])

    @property
    def t_s(self) -> float:
        """Time, s."""
        return float(self.hv[k.H_T])

    @property
    def t_rl_nm(self) -> float:
        """Applied (electromagnetic) torque of the rear-left motor at the wheel, N m."""
        return float(self.hv[k.H_T_RL])

    @property
    def t_rr_nm(self) -> float:
        """Applied torque of the rear-right motor at the wheel, N m."""
        return float(self.hv[k.H_T_RR])

    @property
    def ax(self) -> float:
        """CG longitudinal acceleration of the last step, dvx/dt - vy r, m/s^2."""
        return float(self.hv[k.H_AX])

    @property
    def ay(self) -> float:
        """CG lateral acceleration of the last step, dvy/dt + vx r, m/s^2."""
        return float(self.hv[k.H_AY])

    @property
    def delta(self) -> float:
        """Road-wheel angle of the last step, rad."""
        return float(self.hv[k.H_DELTA])

    @property
    def beta_rad(self) -> float:
        """Sideslip angle at the CG, atan(vy / vx), rad."""
        return math.atan2(self.vy, max(abs(self.vx), V_SLIP_MIN_MPS))

    # wheels
    @property
    def omega(self) -> tuple[float, float, float, float]:
        """Wheel spin speeds, rad/s (the Magic Formula model's states)."""
        return _pair(self.xv, k.OMEGA)

    @property
    def fz(self) -> tuple[float, float, float, float]:
        """Wheel loads of the last step, N."""
        return _pair(self.fzv, 0)

    @property
    def fx(self) -> tuple[float, float, float, float]:
        """Wheel-frame longitudinal tyre forces, N."""
        return _pair(self.aux, k.A_FX)

    @property
    def fy(self) -> tuple[float, float, float, float]:
        """Wheel-frame lateral tyre forces, N."""
        return _pair(self.aux, k.A_FY)

    @property
    def alpha(self) -> tuple[float, float, float, float]:
        """Slip angles (relaxed), rad."""
        return _pair(self.aux, k.A_ALPHA)

    @property
    def kappa(self) -> tuple[float, float, float, float]:
        """Longitudinal slip ratios (relaxed), -."""
        return _pair(self.aux, k.A_KAPPA)

    @property
    def mz_rear_nm(self) -> float:
        """Yaw moment of the rear longitudinal forces, (t_r/2)(F_xRR - F_xRL), N m."""
        return float(self.aux[k.A_MZ_REAR])

    @property
    def energy_j(self) -> dict[str, float]:
        """Energy ledger since the start: motor work, slip losses, resistances, friction brakes, J."""
        x = self.xv
        return {"motor": float(x[k.E_MOTOR]), "slip": float(x[k.E_SLIP]), "resistances": float(x[k.E_RESIST]),
                "brakes": float(x[k.E_BRAKE])}


def kernel_params(p: VehicleParams, dt_s: float) -> np.ndarray:
    """The kernel's parameter vector (:mod:`sim.plant_kernel` P_* indices) of vehicle ``p`` at step ``dt_s``."""
    v = np.zeros(k.NP)
    motor = MotorModel(p.motor, dt_s)
    v[k.P_M] = p.mass_kg
    v[k.P_IZ] = p.yaw_inertia_kgm2
    v[k.P_LF] = p.lf_m
    v[k.P_LR] = p.lr_m
    v[k.P_HWF] = 0.5 * p.track_front_m
    v[k.P_HWR] = 0.5 * p.track_rear_m
    v[k.P_CWF] = 0.5 * p.c_alpha_front_npr  # per wheel
    v[k.P_CWR] = 0.5 * p.c_alpha_rear_npr
    v[k.P_RE] = p.rolling_radius_m
    v[k.P_G] = p.gravity_mps2
    v[k.P_AERO_K] = 0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2
    v[k.P_F_ROLL] = p.rolling_resistance_coeff
    v[k.P_H] = p.cg_height_m
    v[k.P_HA] = p.aero_height_m
    v[k.P_L] = p.wheelbase_m
    v[k.P_JF] = p.wheels.inertia_front_kgm2
    v[k.P_JR] = p.wheels.driven_inertia_kgm2
    v[k.P_SIGMA_X] = p.tyre.relaxation_length_long_m
    v[k.P_SIGMA_Y] = p.tyre.relaxation_length_lat_m
    v[k.P_LINEAR] = 1.0 if p.tyre.model == "linear" else 0.0
    v[k.P_T_TRAC] = p.motor.peak_traction_torque_nm
    v[k.P_T_REGEN] = p.motor.peak_regen_torque_nm
    v[k.P_POWER] = p.motor.power_limit_w
    v[k.P_MOTOR_ALPHA] = motor.lag_alpha
    v[k.P_MOTOR_STEP] = motor.max_step_nm
    v[k.P_DT] = dt_s
    return v


class Plant:
    """The nonlinear plant for one vehicle at a fixed integration step ``dt_s`` (default 1 ms)."""

    def __init__(self, params: VehicleParams, dt_s: float = 0.001) -> None:
        if not dt_s > 0:
            raise ValueError("dt_s must be > 0")
        self.params = params
        self.dt_s = dt_s
        self.motor = MotorModel(params.motor, dt_s)
        self.linear = params.tyre.model == "linear"
        self._p = kernel_params(params, dt_s)
        if self.linear:
            self._cf = self._cr = np.zeros(1)
        else:
            self._cf = coefficient_array(params.tyre.front)
            self._cr = coefficient_array(params.tyre.rear)
        self._u = np.zeros(k.NU)
        self._u_record = np.zeros(k.NU)
        self._work = np.zeros(5 * k.NX)
        self._delta1 = np.zeros(1)

    # ----------------------------------------------------------------------------------------- loads (item 6)
    def aero_drag_n(self, vx: float, wind_mps: float) -> float:
        """F_aero = 0.5 rho C_d A_f (vx + V_wind)^2, signed with the air speed, N."""
        va = vx + wind_mps
        return float(self._p[k.P_AERO_K] * va * abs(va))

    def normal_loads(
        self, ax: float, ay: float, vx: float, grade_rad: float, wind_mps: float
    ) -> tuple[float, float, float, float]:
        """Wheel loads F_z (FL, FR, RL, RR), N, from CG accelerations a_x, a_y (m/s^2) (NOTES.md item 6 with
        errata 2 and 3 and deviation D4; a wheel's load never goes below zero)."""
        out = np.zeros(4)
        k.normal_loads(self._p, ax, ay, vx, grade_rad, wind_mps, out, 0)
        return _pair(out, 0)

    # ------------------------------------------------------------------------------------------- forces
    def derivatives(self, st: PlantState, env: Environment) -> np.ndarray:
        """d(state)/dt at ``st`` with its last step's torques, loads and delta held (:mod:`sim.plant_kernel`
        indices: dx[VX], dx[VY], dx[R], ...)."""
        u = self._held_inputs(st, env, NO_BRAKES)
        dx = np.zeros(k.NX)
        k.derivatives(st.xv, self._p, self._cf, self._cr, u, dx, st.aux, False)
        return dx

    def _held_inputs(
        self, st: PlantState, env: Environment, brakes: tuple[float, float, float, float]
    ) -> np.ndarray:
        """The kernel's held inputs at ``st``: its last step's loads and applied torques, ``env``, ``brakes``
        (every element is set: the buffer is reused)."""
        u = self._u_record
        u[k.U_FZ:k.U_FZ + 4] = st.fzv
        k.held_inputs(self._p, u, st.delta, st.t_rl_nm, st.t_rr_nm, brakes[0], brakes[1], brakes[2], brakes[3],
                      env.mu_left, env.mu_right, env.grade_rad, env.wind_mps)
        return u

    # ------------------------------------------------------------------------------------------- stepping
    def initial_state(self, vx_mps: float, env: Environment | None = None) -> PlantState:
        """Straight-line state at ``vx_mps``: wheels rolling freely, no slip, consistent loads."""
        st = PlantState(vx_mps)
        e = env or Environment.uniform(self.params.mu)
        k.normal_loads(self._p, 0.0, 0.0, vx_mps, e.grade_rad, e.wind_mps, st.fzv, 0)
        for i in range(4):
            st.xv[k.OMEGA + i] = vx_mps / self.params.rolling_radius_m
        return st

    def state_at(
        self, vx: float, vy: float = 0.0, r: float = 0.0, delta: float = 0.0, t_rl_nm: float = 0.0,
        t_rr_nm: float = 0.0, fz: tuple[float, float, float, float] | None = None, psi: float = 0.0,
    ) -> PlantState:
        """A state with the given body motion, road-wheel angle, applied motor torques and loads (default: static
        loads at ``vx``), wheels rolling freely over the ground (omega r_e = v_x') and relaxed slips at their steady
        values: the point where :meth:`derivatives` and :meth:`tyre_forces` evaluate the model."""
        st = PlantState(vx)
        x = st.xv
        x[k.VY] = vy
        x[k.R] = r
        x[k.PSI] = psi
        st.hv[k.H_DELTA] = delta
        st.hv[k.H_T_RL] = t_rl_nm
        st.hv[k.H_T_RR] = t_rr_nm
        if fz is None:
            k.normal_loads(self._p, 0.0, 0.0, vx, 0.0, 0.0, st.fzv, 0)
        else:
            st.fzv[:] = fz
        for i, (vxw, vyw) in enumerate(self._wheel_velocities(vx, vy, r, delta)):
            x[k.OMEGA + i] = vxw / self.params.rolling_radius_m
            x[k.TAN_ALPHA + i] = vyw / max(abs(vxw), 1e-9)
        return st

    def _wheel_velocities(self, vx: float, vy: float, r: float, delta: float) -> list[tuple[float, float]]:
        """Each wheel's velocity in its own frame (v_x', v_y'), m/s, FL, FR, RL, RR (MODEL.md items 1-2)."""
        p = self.params
        cd, sd = math.cos(delta), math.sin(delta)
        out = []
        for xi, yi, steered in (
            (p.lf_m, 0.5 * p.track_front_m, True), (p.lf_m, -0.5 * p.track_front_m, True),
            (-p.lr_m, 0.5 * p.track_rear_m, False), (-p.lr_m, -0.5 * p.track_rear_m, False),
        ):
            vxi = vx - r * yi
            vyi = vy + r * xi
            out.append((vxi * cd + vyi * sd, -vxi * sd + vyi * cd) if steered else (vxi, vyi))
        return out

    def tyre_forces(
        self, st: PlantState, env: Environment
    ) -> tuple[tuple[float, float, float, float], tuple[float, float, float, float], tuple[float, float, float, float]]:
        """Wheel-frame forces (F_x', F_y'), N, and slip angles, rad, per wheel at ``st`` (FL, FR, RL, RR)."""
        self.record_forces(st, env)
        return st.fx, st.fy, st.alpha

    def step(
        self, st: PlantState, delta: float, t_rl_cmd: float, t_rr_cmd: float, env: Environment,
        brakes: tuple[float, float, float, float] = NO_BRAKES,
    ) -> None:
        """Advance ``st`` by one step ``dt_s``: motors first, then RK4 on body, wheels and slips with the loads,
        torques, brakes and delta held (zero-order hold)."""
        self._delta1[0] = delta
        self.run(st, self._delta1, t_rl_cmd, t_rr_cmd, env, brakes)

    def run(
        self, st: PlantState, delta: np.ndarray, t_rl_cmd: float, t_rr_cmd: float, env: Environment,
        brakes: tuple[float, float, float, float] = NO_BRAKES,
    ) -> None:
        """``len(delta)`` steps with one road-wheel angle (rad) per step and the commands, brakes and
        environment held: one call into the compiled kernel."""
        k.run_steps(st.xv, st.hv, self._p, self._cf, self._cr, self._u, self._work, st.aux, delta, t_rl_cmd,
                    t_rr_cmd, brakes[0], brakes[1], brakes[2], brakes[3], env.mu_left, env.mu_right,
                    env.grade_rad, env.wind_mps)
        st.fzv[:] = self._u[k.U_FZ:k.U_FZ + 4]

    def run_recorded(
        self, st: PlantState, delta: np.ndarray, t_rl_cmd: float, t_rr_cmd: float, env: Environment,
        brakes: tuple[float, float, float, float], first: int, every: int, rec: np.ndarray,
    ) -> int:
        """:meth:`run`, recording the end of every step whose count since the start (``first`` steps before
        ``delta[0]``) is a multiple of ``every`` into the rows of ``rec`` (``sim.plant_kernel.REC_*`` columns: the
        state and what :meth:`record_forces` fills at it): one compiled call for the steps and their records.
        Returns the number of rows written."""
        n: int = k.run_recorded(st.xv, st.hv, self._p, self._cf, self._cr, self._u, self._u_record, self._work,
                                st.aux, delta, t_rl_cmd, t_rr_cmd, brakes[0], brakes[1], brakes[2], brakes[3],
                                env.mu_left, env.mu_right, env.grade_rad, env.wind_mps, first, every, rec)
        st.fzv[:] = self._u[k.U_FZ:k.U_FZ + 4]
        return n

    def record_forces(self, st: PlantState, env: Environment,
                      brakes: tuple[float, float, float, float] = NO_BRAKES) -> None:
        """Fill ``st``'s tyre forces, slips and rear yaw moment at the current state (for logging)."""
        u = self._held_inputs(st, env, brakes)
        k.derivatives(st.xv, self._p, self._cf, self._cr, u, self._work[:k.NX], st.aux, True)

    def wheel_speeds_mps(self, st: PlantState) -> tuple[float, float, float, float]:
        """Wheel circumferential speeds omega r_e, m/s (the seed model: free rolling, the wheel-frame
        longitudinal velocity)."""
        if not self.linear:
            re = self.params.rolling_radius_m
            om = st.xv
            return (float(om[k.OMEGA]) * re, float(om[k.OMEGA + 1]) * re, float(om[k.OMEGA + 2]) * re,
                    float(om[k.OMEGA + 3]) * re)
        return self.free_rolling_speeds_mps(st.vx, st.vy, st.r, st.delta)

    def free_rolling_speeds_mps(self, vx: float, vy: float, r: float, delta: float
                                ) -> tuple[float, float, float, float]:
        """The linear seed model's wheel speeds: each wheel's longitudinal velocity in its own frame, m/s, at body
        velocities ``vx``, ``vy`` (m/s), yaw rate ``r`` (rad/s) and road-wheel angle ``delta`` (rad)."""
        w = self._wheel_velocities(vx, vy, r, delta)
        return w[0][0], w[1][0], w[2][0], w[3][0]

    def kinetic_energy_j(self, st: PlantState) -> float:
        """Kinetic energy of body (translation and yaw) and wheels (spin), J."""
        p = self.params
        e = 0.5 * p.mass_kg * (st.vx ** 2 + st.vy ** 2) + 0.5 * p.yaw_inertia_kgm2 * st.r ** 2
        if not self.linear:
            om = st.omega
            jf = p.wheels.inertia_front_kgm2
            jr = p.wheels.driven_inertia_kgm2
            e += 0.5 * (jf * (om[0] ** 2 + om[1] ** 2) + jr * (om[2] ** 2 + om[3] ** 2))
        return e


def compile_kernel() -> None:
    """Compile (or load from numba's cache) every kernel entry point the simulated car calls, by running each once:
    what a process that must not compile later (a VM with a read-only source tree, a timed run) does first. That
    includes the car's per-period trace rows (:mod:`sim.vehicle`): one control period of a car. A kernel left to
    compile at a car's first period stalls that period by seconds under CPU emulation (the VM's vcan suite), long
    enough for the controller across the bus to find its inputs stale."""
    from sim.maneuvers import build_maneuver
    from sim.vehicle import SimulatedVehicle
    from tvhil.config.vehicle import load_vehicle

    params = load_vehicle()
    plant = Plant(params)
    env = Environment()
    st = plant.initial_state(10.0, env)
    plant.step(st, 0.01, 100.0, 100.0, env, (10.0, 10.0, 10.0, 10.0))
    plant.run(st, np.zeros(10), 100.0, 100.0, env)
    plant.run_recorded(st, np.zeros(10), 100.0, 100.0, env, NO_BRAKES, 0, 1, np.zeros((10, k.NREC)))
    plant.record_forces(st, env)
    plant.derivatives(st, env)
    plant.normal_loads(0.0, 0.0, 10.0, 0.0, 0.0)
    car = SimulatedVehicle(params, build_maneuver("step-steer", params, 10.0), 10.0)
    car.sense()
    car.advance(0.0, 0.0)
