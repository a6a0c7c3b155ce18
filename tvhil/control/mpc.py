"""Model-predictive torque vectoring ("mpc"): yaw control and torque split in one sparse OSQP problem per cycle,
with the LQR law as fallback. Design notes: docs/design/control.md."""

from __future__ import annotations

import math
import time

import numpy as np

from tvhil.control.config import ControllerConfig, load_controller_config
from tvhil.control.controller import TorqueVectoringController, _clip
from tvhil.control.estimator import model_coefficients, zoh_2x2
from tvhil.control.loads import WheelBounds
from tvhil.control.lqr import LqrSchedule, solve_dare, speed_grid
from tvhil.control.mpc_kernel import compile_kernels, horizon_targets, torque_boxes
from tvhil.control.mpc_qp import S_R, S_VY, Array, MpcQp, MpcStageData, MpcWeights
from tvhil.control.qp import SolverCode
from tvhil.control.solver import OsqpSettings, OsqpSparseQP, SparseQPSolution
from tvhil.errors import SolverError
from tvhil.control.linear import discretize, linearize
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput, ControllerStatus, Fault, Mode, VehicleInputs

_OK = (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE)
#: a first-step torque within this of its box counts as on the bound (Fault.ALLOCATOR_SATURATED), N m
_ON_BOUND_NM = 1.0


def discrete_model(p: VehicleParams, vx_mps: float, dt_s: float) -> tuple[tuple[float, float, float, float], tuple[float, float], tuple[float, float]]:
    """Exact ZOH of the linear model at ``vx_mps``: (Ad row-major, Bd, Ed) as floats (Bd per N m, Ed per rad).

    Same numbers as :func:`tvhil.control.linear.discretize` (to rounding), computed with the estimator's 2 x 2 routine.
    """
    a11, a12, a21, a22, b2, e1, e2 = model_coefficients(p, vx_mps)
    ad, g = zoh_2x2(a11, a12, a21, a22, dt_s)
    bd = (g[1] * b2, g[3] * b2)
    ed = (g[0] * e1 + g[1] * e2, g[2] * e1 + g[3] * e2)
    return ad, bd, ed


def terminal_schedule(p: VehicleParams, dt_s: float, weights: MpcWeights, grid_mps: tuple[float, ...]) -> LqrSchedule:
    """P_f on the speed grid: the stabilising DARE solution of (Ad, Bd, Q, R) at each grid speed.

    Q = diag(1/vy_err^2, 1/r_err^2) on [vy - vy_ss, r - r_ref], R = 1/mz_scale^2 on M_z - M_ss: the infinite-horizon
    cost-to-go of the LQR with the MPC's stage weights, so without active constraints and without the T_sum and
    torque-change terms the MPC's first move is that LQR's (tests/test_control_mpc_qp.py). Stored as the schedule's
    three "gains" (p11, p12, p22), interpolated linearly like the LQR gains.

    Raises:
        SolverError: if a Riccati equation fails at some speed.
    """
    q, r = weights.q_matrix(), weights.r_matrix()
    out: list[tuple[float, float, float]] = []
    for v in grid_mps:
        dm = discretize(linearize(p, v), dt_s)
        try:
            x = solve_dare(dm.Ad, dm.Bd, q, r)
        except SolverError as exc:
            raise SolverError(f"MPC terminal cost at vx = {v:g} m/s: {exc}") from None
        out.append((float(x[0, 0]), float(x[0, 1]), float(x[1, 1])))
    return LqrSchedule(tuple(grid_mps), tuple(out), dt_s)


class MpcController(TorqueVectoringController):
    """The model-predictive torque-vectoring controller (``name = "mpc"``); see the design notes.

    Args:
        params: vehicle parameters (the controller's model of the car).
        config: controller configuration (default: the shipped ``tvhil/data/controller.toml``, table [mpc]).
        mu: the assumed friction coefficient for this run; overrides ``config.reference.mu``.
        dt_s: control period, s; overrides ``config.dt_s``.
        horizon: N; overrides ``config.mpc.horizon``.

    Raises:
        ConfigError: as the LQR controller.
        SolverError: if a Riccati equation or an OSQP setup fails.
    """

    name = "mpc"
    _mpc_ready = False

    def __init__(
        self,
        params: VehicleParams,
        config: ControllerConfig | None = None,
        *,
        mu: float | None = None,
        dt_s: float | None = None,
        horizon: int | None = None,
    ) -> None:
        cfg = config if config is not None else load_controller_config()
        if horizon is not None:
            cfg = cfg.with_overrides({"mpc.horizon": horizon})
        super().__init__(params, cfg, mu=mu, dt_s=dt_s)
        compile_kernels()   # numba: compiled (or loaded from its cache) here, never in a control cycle
        mc = self.config.mpc
        self.horizon = mc.horizon
        self.weights = MpcWeights(mc.vy_err_mps, mc.r_err_rps, mc.mz_scale_nm, mc.tsum_err_nm, mc.du_err_nm,
                                  mc.beta_slack_rad, mc.beta_l1_per_rad)
        lq = self.config.lqr
        self.terminal = terminal_schedule(params, self.dt_s, self.weights,
                                          speed_grid(lq.grid_min_mps, lq.grid_max_mps, lq.grid_step_mps))
        self.qp = MpcQp(self.horizon, self.dt_s, params.motor.peak_traction_torque_nm, self.c, self.weights)
        self.data = MpcStageData.zeros(self.horizon)
        d = self.data
        d.rate_step_nm = params.motor.torque_rate_limit_nmps * self.dt_s
        d.mz_max_nm = self.config.yaw_moment.mz_max_nm
        self.qp.fill(d)
        self._vx_model: float | None = None
        self._matrices_new = False
        self.solver = OsqpSparseQP(
            (self.qp.px, self.qp.p_indices, self.qp.p_indptr), self.qp.q,
            (self.qp.ax, self.qp.a_indices, self.qp.a_indptr), self.qp.l, self.qp.u,
            OsqpSettings.from_config(mc.osqp),
        )
        n_h = self.horizon
        self._z = np.zeros(self.qp.n)           # last good solution
        self._y = np.zeros(self.qp.m)
        self._z_ws = np.zeros(self.qp.n)        # warm start (shifted)
        self._y_ws = np.zeros(self.qp.m)
        self._reach = (np.arange(n_h, dtype=np.float64) + 1.0) * d.rate_step_nm   # (k+1) rate dt, N m
        self._delta_pred = np.zeros(n_h + 1)
        # steering over the horizon: delta_k = delta + rate * ramp_k (ramp_k = min(k dt, T_ex), k = 0..N); the
        # reference's first-order filter (y_{k+1} = y_k + alpha (delta_{k+1} - y_k)) is linear, so its outputs
        # y_1..y_N = g_k y_0 + h_k delta + hr_k rate with precomputed response vectors
        alpha = self._steer_filter.alpha
        t_ex = self.config.mpc.steer_extrapolation_s
        self._ramp = np.minimum(np.arange(n_h + 1) * self.dt_s, t_ex)
        lower = np.zeros((n_h, n_h + 1))
        for k in range(n_h):
            for j in range(1, k + 2):
                lower[k, j] = alpha * (1.0 - alpha) ** (k + 1 - j)
        self._filt_y0: Array = (1.0 - alpha) ** (np.arange(n_h, dtype=np.float64) + 1.0)
        self._filt_delta = lower.sum(axis=1)
        self._filt_rate = lower @ self._ramp
        self._filt_lower = lower
        self._box_in = (np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))   # static lo/hi, t_min/t_max
        self._steer_max_road = math.radians(params.max_steer_wheel_deg) / params.steering_ratio
        self._alpha_w = 0.0 if mc.disturbance_tau_s <= 0.0 else 1.0 - math.exp(-self.dt_s / mc.disturbance_tau_s)
        self._inputs: VehicleInputs | None = None
        self.last_build_time_s = 0.0
        self.last_solve_time_s = 0.0
        self._mpc_ready = True
        self._reset_mpc()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget all internal state: the LQR controller's and the MPC's (warm start, disturbance, counters)."""
        super().reset()
        if self._mpc_ready:
            self._reset_mpc()
            self.solver.reset()        # a fresh OSQP setup: runs after a reset repeat bit for bit

    def _reset_mpc(self) -> None:
        self._warm = False
        self._vx_model = None          # the first cycle sets the model (and refactorises) as after construction
        self._w = np.zeros(2)
        self._x_prev: tuple[float, float] | None = None
        self._delta_eff_prev = 0.0
        self._mpc_ran = False
        self.mpc_fallback_count = 0

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        """One control period (see the design notes); outside ACTIVE/FAULT the MPC's memory is dropped."""
        self._inputs = inputs
        self._mpc_ran = False
        out = super().step(inputs)
        if not self._mpc_ran:
            self._warm = False
            self._x_prev = None
            self._w.fill(0.0)
        return out

    # ------------------------------------------------------------------ the horizon
    def _steer_rate(self) -> float:
        """Road-wheel angle rate used by the "extrapolate" prediction, rad/s (0 for "hold" or a non-finite input)."""
        if self.config.mpc.steer_prediction != "extrapolate" or self._inputs is None:
            return 0.0
        rate = self._inputs.steer_wheel_rate_radps / self.params.steering_ratio
        return rate if math.isfinite(rate) else 0.0

    def _fill_stage(self, d: MpcStageData, vx: float, x0: tuple[float, float], delta: float, tsum: float,
                    bounds: WheelBounds) -> None:
        """Every number of this cycle's QP (physical units) into ``d``."""
        mu = self._mu_eff  # the assumed friction (lowered by the online estimate when [estimation] friction is on)
        if self._vx_model is None or abs(vx - self._vx_model) > self.config.mpc.model_update_mps:
            before = self._one_step(d) if self._x_prev is not None else None
            self._set_model(d, vx)
            if before is not None:
                # bumpless refresh: the disturbance takes up what the new model predicts differently for the last
                # step, so model + disturbance predict the same as before and the command does not jump
                after = self._one_step(d)
                self._w[0] += before[0] - after[0]
                self._w[1] += before[1] - after[1]
        d.x0[0], d.x0[1] = x0
        # steering: prediction (held or extrapolated, within the lock), the saturation clip of the feedforward
        rate = self._steer_rate()
        ref = self.reference
        g = ref.gain(vx)
        rmax = min(ref.r_max(vx, mu), self._r_cap)   # the friction bound, and the measured a_y's while saturated
        d_sat = rmax / g if g > 0.0 else 0.0
        # disturbance: low-passed one-step residual of the model (same delta convention as the prediction)
        w = self._w
        if self._x_prev is not None and self._alpha_w > 0.0:
            pred = self._one_step(d)
            w0 = x0[0] - pred[0]
            w1 = x0[1] - pred[1]
            al = self._alpha_w
            w[0] += al * (w0 - w[0])
            w[1] += al * (w1 - w[1])
        d.w[0], d.w[1] = w
        self._x_prev = x0
        # references (the reference law, gain g and bound rmax, on the filtered predicted steering) and targets
        # (equilibrium with r = r_ref, with the disturbance; the sideslip bound starts from the equilibrium without
        # it, the reference's own steady state as the LQR's limiter: with w the target sideslip grows with the model
        # error exactly when the car slides), compiled (tvhil.control.mpc_kernel)
        beta_add = math.radians(self.config.mpc.beta_limit_deg_per_mu) * mu
        horizon_targets(d.ad, d.bd, d.ed, d.w, vx, delta, rate, self._ramp, self._steer_max_road, d_sat,
                        self._steer_filter.y, g, rmax, beta_add, self._filt_lower, self._filt_delta, self._filt_rate,
                        self._filt_y0, self._delta_pred, d.delta, d.r_ref, d.beta_max, d.vy_ss, d.mz_ss)
        self._delta_eff_prev = float(d.delta[0])
        # torque: T_sum, last command, boxes (motor, power, friction, traction control: held over the horizon)
        d.tsum_nm = tsum
        tl = self._t_last
        d.t_last[0], d.t_last[1] = tl
        s_lo, s_hi, t_min, t_max = self._box_in
        s_lo[0], s_lo[1] = bounds.static_lo(0), bounds.static_lo(1)
        s_hi[0], s_hi[1] = bounds.static_hi(0), bounds.static_hi(1)
        t_min[0], t_min[1] = bounds.t_min
        t_max[0], t_max[1] = bounds.t_max
        torque_boxes(d.t_last, self._reach, s_lo, s_hi, t_min, t_max, d.box_lo, d.box_hi)

    def _one_step(self, d: MpcStageData) -> tuple[float, float]:
        """The model's prediction of the current state from the last cycle's (x, M_z, delta), without w."""
        assert self._x_prev is not None
        xp0, xp1 = self._x_prev
        a = d.ad
        mz, de = self._mz_prev, self._delta_eff_prev
        return (float(a[0, 0]) * xp0 + float(a[0, 1]) * xp1 + float(d.bd[0]) * mz + float(d.ed[0]) * de,
                float(a[1, 0]) * xp0 + float(a[1, 1]) * xp1 + float(d.bd[1]) * mz + float(d.ed[1]) * de)

    def _set_model(self, d: MpcStageData, vx: float) -> None:
        """The model at ``vx`` into ``d`` and the QP's matrices (A and P values: the next solve refactorises)."""
        ad, bd, ed = discrete_model(self.params, vx, self.dt_s)
        a = d.ad
        a[0, 0], a[0, 1], a[1, 0], a[1, 1] = ad
        d.bd[0], d.bd[1] = bd
        d.ed[0], d.ed[1] = ed
        p11, p12, p22 = self.terminal.gains_at(vx)
        pf = d.pf
        pf[0, 0], pf[0, 1], pf[1, 0], pf[1, 1] = p11, p12, p12, p22
        d.vx_mps = vx
        self.qp.fill_matrices(d)
        self._vx_model = vx
        self._matrices_new = True

    def _warm_start(self) -> tuple[Array, Array]:
        """The shifted previous solution (primal and dual), or a cold guess after a gap or a failure."""
        if self._warm:
            np.take(self._z, self.qp.shift_x, out=self._z_ws)
            np.take(self._y, self.qp.shift_y, out=self._y_ws)
        else:
            self.qp.initial_guess(self.data, self._z_ws)
            self._y_ws.fill(0.0)
        return self._z_ws, self._y_ws

    def solve_qp(self, vx: float, x0: tuple[float, float], delta: float, tsum: float, bounds: WheelBounds) -> SparseQPSolution:
        """Build and solve this cycle's QP; keeps the solution for the next warm start when it succeeds.

        ``x0`` = [vy m/s, r rad/s] now, ``delta`` the road-wheel angle (rad), ``tsum`` the driver's T_sum (N m),
        ``bounds`` this cycle's torque bounds. Sets ``last_build_time_s`` (filling the QP) and
        ``last_solve_time_s`` (OSQP update + warm start + solve), s.
        """
        t0 = time.perf_counter_ns()
        d = self.data
        self._fill_stage(d, vx, x0, delta, tsum, bounds)
        qp = self.qp
        qp.fill_vectors(d)
        z0, y0 = self._warm_start()
        new = self._matrices_new
        self._matrices_new = False
        t1 = time.perf_counter_ns()
        sol = self.solver.solve(qp.q, qp.l, qp.u, qp.px if new else None, qp.ax if new else None, z0, y0)
        t2 = time.perf_counter_ns()
        self.last_build_time_s = (t1 - t0) * 1e-9
        self.last_solve_time_s = (t2 - t1) * 1e-9
        if sol.code in _OK:
            np.copyto(self._z, sol.x)
            np.copyto(self._y, sol.y)
            self._warm = True
        else:
            self._warm = False
        return sol

    # ------------------------------------------------------------------ the ACTIVE law
    def _active(
        self, st: ControllerStatus, vx: float, r_meas: float, r_ref: float, delta_ff: float, tsum: float,
        bounds: WheelBounds, faults: int,
    ) -> tuple[float, float, Mode, int]:
        """The MPC's ACTIVE cycle; the LQR law of the same cycle when the QP fails (see the design notes)."""
        self._mpc_ran = True
        extra = st.extra
        sol = self.solve_qp(vx, (self.kf.vy, self.kf.r), st.delta_rad, tsum, bounds)
        extra["mpc_build_time_s"] = self.last_build_time_s
        d = self.data
        if sol.code not in _OK:
            n_fb, n_consec = self._fallback_count, self._consecutive_fallbacks
            t_rl, t_rr, mode, faults = super()._active(st, vx, r_meas, r_ref, delta_ff, tsum, bounds, faults)
            self.mpc_fallback_count += 1
            self._fallback_count = n_fb + 1
            self._consecutive_fallbacks = n_consec + 1
            faults |= 1 << Fault.SOLVER_FALLBACK
            mode = Mode.FAULT if self._consecutive_fallbacks >= self._fault_cycles else Mode.ACTIVE
            extra["lqr_solver_status"] = float(st.solver_status)
            st.solver_status = int(sol.code)
            st.solver_iterations = sol.iterations
            st.solve_time_s = self.last_solve_time_s
            extra["mpc_fallback"] = 1.0
            return t_rl, t_rr, mode, faults
        self._consecutive_fallbacks = 0
        self._integ = 0.0   # the fallback LQR starts from a fresh integrator
        vy_ss, _mz_ss = self.reference.steady_state(vx, r_ref, delta_ff)
        self._sideslip_excess(st.beta_est_rad, vy_ss, vx, self.config.mpc.beta_limit_deg_per_mu)
        qp = self.qp
        ts = qp.ts
        u0_rl, u0_rr = float(sol.x[0]) * ts, float(sol.x[1]) * ts
        lo, hi = bounds.t_min, bounds.t_max
        t_rl = lo[0] if u0_rl < lo[0] else hi[0] if u0_rl > hi[0] else u0_rl
        t_rr = lo[1] if u0_rr < lo[1] else hi[1] if u0_rr > hi[1] else u0_rr
        # torque vectoring engaged as the LQR's (deadband, hysteresis, ramp): on a straight drive the planned torque
        # difference is not applied, so sensor errors make no yaw moment; the sideslip slack engages it too
        slack_max = float(np.max(sol.x[qp.is_:])) * S_VY
        env = self.envelope
        stabilising = env is not None and env.weight > 0.0
        weight = self.engagement.step(r_meas - r_ref, r_ref, slack_max > 1e-3 or stabilising)
        if weight < 1.0:
            mean, half = 0.5 * (t_rl + t_rr), 0.5 * weight * (t_rr - t_rl)
            t_rl, t_rr = mean - half, mean + half
        c = self.c
        if env is not None and stabilising:
            # outside the stability envelope: the planned moment gives way to the stabilising one (same T_sum)
            mz_lim = self.config.yaw_moment.mz_max_nm
            mz = _clip(env.blend(c * (t_rr - t_rl)), -mz_lim, mz_lim)
            mean, half = 0.5 * (t_rl + t_rr), 0.5 * mz / c
            t_rl = min(max(mean - half, lo[0]), hi[0])
            t_rr = min(max(mean + half, lo[1]), hi[1])
            self._warm = False  # the plan was not applied: its shift is no warm start for the next cycle
        extra["feedback_weight"] = weight
        t_rl, t_rr = self._rate_limited(t_rl, t_rr)
        mz_plan = c * (u0_rr - u0_rl) * weight
        mz_ach = c * (t_rr - t_rl)
        ym = self.config.yaw_moment
        tol = self.config.allocation.saturation_tol_nm
        if abs(mz_plan) >= ym.mz_max_nm - tol:
            faults |= 1 << Fault.SAFETY_CLIP
        if min(u0_rl - lo[0], hi[0] - u0_rl, u0_rr - lo[1], hi[1] - u0_rr) < _ON_BOUND_NM:
            faults |= 1 << Fault.ALLOCATOR_SATURATED
        st.mz_ff_nm = float(d.mz_ss[0])
        st.mz_demand_nm = mz_plan
        st.mz_fb_nm = mz_plan - st.mz_ff_nm
        st.mz_achieved_nm = mz_ach
        st.solver_status = int(sol.code)
        st.solver_iterations = sol.iterations
        st.solve_time_s = self.last_solve_time_s
        z = sol.x
        extra["mpc_vy_pred_mps"] = float(z[qp.x_index(1, 0)]) * S_VY
        extra["mpc_r_pred_rps"] = float(z[qp.x_index(1, 1)]) * S_R
        extra["mpc_r_ref_end_rps"] = float(d.r_ref[-1])
        extra["mpc_slack_max_mps"] = slack_max
        extra["mpc_w_vy_mps"] = float(self._w[0])
        extra["mpc_w_r_rps"] = float(self._w[1])
        extra["mpc_objective"] = sol.objective
        extra["mpc_kkt_refactored"] = float(sol.setup_changed)
        extra["tsum_achieved_nm"] = t_rl + t_rr
        extra["r_err_rps"] = r_meas - r_ref
        return t_rl, t_rr, Mode.ACTIVE, faults
