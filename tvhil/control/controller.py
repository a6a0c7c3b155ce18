"""The torque-vectoring controller ("lqr"): reference, estimation, yaw-moment demand (LQR) and OSQP allocation,
one step per control period, with its modes. Design notes: docs/design/control.md."""

from __future__ import annotations

import math
import time

from tvhil.control.allocation import AllocationResult, AllocationWeights, TorqueAllocator
from tvhil.control.config import ControllerConfig, load_controller_config
from tvhil.control.engagement import FeedbackEngagement
from tvhil.control.envelope import StabilityEnvelope
from tvhil.control.estimator import KalmanNoise, LateralKalmanFilter, estimate_speed
from tvhil.control.friction import FrictionEstimator
from tvhil.control.loads import (
    WheelBounds, lateral_forces, normal_loads, power_bound, slip_angles, torque_bounds,
)
from tvhil.control.lqr import LqrSchedule, LqrWeights, build_schedule, speed_grid
from tvhil.control.offsets import SensorOffsets
from tvhil.control.qp import SolverCode
from tvhil.control.reference import (
    ActivationHysteresis,
    FirstOrderLowPass,
    YawReference,
    cap_margin_share,
    measured_yaw_cap,
    released_headroom,
    sideslip_headroom,
)
from tvhil.control.sideslip import SideslipObserver
from tvhil.control.solver import OsqpSettings
from tvhil.control.traction import TractionControl
from tvhil.control.wheels import RearWheelObserver
from tvhil.errors import ConfigError
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput, ControllerStatus, Fault, Mode, VehicleInputs

#: plausibility limits of the decoded inputs (beyond them: Fault.INPUT_RANGE, mode DEGRADED)
MAX_SPEED_MPS = 100.0
MIN_SPEED_MPS = -10.0
MAX_YAW_RATE_RPS = 3.0
MAX_ACCEL_MPS2 = 30.0
STEER_MARGIN = 1.1          # times the steering lock
TORQUE_SUM_MARGIN = 1.5     # times the two motors' peak traction torque

_ACTIVE_LIKE = (Mode.ACTIVE, Mode.FAULT)


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class TorqueVectoringController:
    """The LQR + OSQP torque-vectoring controller (``name = "lqr"``); see the design notes.

    Args:
        params: vehicle parameters (the controller's model of the car).
        config: controller configuration (default: the shipped ``tvhil/data/controller.toml``).
        mu: the assumed friction coefficient for this run; overrides ``config.reference.mu``.
        dt_s: control period, s; overrides ``config.dt_s``.

    Raises:
        ConfigError: if the weights break the priority rule (w_mz c^2 > w_tsum) or a value is impossible.
        SolverError: if a Riccati equation or the OSQP setup fails.
    """

    name = "lqr"

    def __init__(
        self,
        params: VehicleParams,
        config: ControllerConfig | None = None,
        *,
        mu: float | None = None,
        dt_s: float | None = None,
    ) -> None:
        cfg = config if config is not None else load_controller_config()
        over: dict[str, float] = {}
        if mu is not None:
            over["reference.mu"] = mu
        if dt_s is not None:
            over["dt_s"] = dt_s
        if over:
            cfg = cfg.with_overrides(over)
        self.params = params
        self.config = cfg
        self.dt_s = cfg.dt_s
        self.mu = cfg.reference.mu
        self.c = params.track_rear_m / (2.0 * params.rolling_radius_m)
        al = cfg.allocation
        if not al.w_mz * self.c * self.c > al.w_tsum:
            raise ConfigError(
                f"{cfg.source}: key 'allocation.w_mz' = {al.w_mz} breaks the priority rule w_mz (t_r/2r_e)^2 > w_tsum "
                f"({al.w_mz * self.c * self.c:g} <= {al.w_tsum:g}): the yaw moment must win over T_sum"
            )
        lq = cfg.lqr
        self.schedule: LqrSchedule = build_schedule(
            params, self.dt_s, LqrWeights(lq.vy_err_mps, lq.r_err_rps, lq.int_err_rad, lq.mz_scale_nm),
            speed_grid(lq.grid_min_mps, lq.grid_max_mps, lq.grid_step_mps),
        )
        rc = cfg.reference
        self.reference = YawReference(params, rc.target_understeer_ratio * params.understeer_gradient, rc.friction_fraction)
        self._steer_filter = FirstOrderLowPass(rc.steer_filter_tau_s, self.dt_s)
        self._hyst = ActivationHysteresis(cfg.activation.on_speed_mps, cfg.activation.off_speed_mps)
        es = cfg.estimator
        self.kf = LateralKalmanFilter(
            params,
            KalmanNoise(es.q_vy_m2ps3, es.q_r_rad2ps3, es.yaw_rate_std_rps, es.ay_std_mps2, es.vy0_std_mps, es.r0_std_rps),
            self.dt_s,
            es.min_speed_mps,
            saturating=es.saturating_tyres,
            saturation_accel_fraction=es.saturation_accel_fraction,
        )
        os_ = al.osqp
        self.allocator = TorqueAllocator(
            params,
            AllocationWeights(al.w_mz, al.w_tsum, al.w_dt),
            OsqpSettings(
                eps_abs=os_.eps_abs, eps_rel=os_.eps_rel, max_iter=os_.max_iter,
                check_termination=os_.check_termination, rho=os_.rho, adaptive_rho=True,
                adaptive_rho_interval=os_.adaptive_rho_interval,
            ),
            backend=al.backend,
        )
        self.offsets = SensorOffsets(params, self.dt_s, cfg.offsets)
        self.engagement = FeedbackEngagement(cfg.activation.feedback, self.dt_s)
        #: online estimates and the stability envelope ([estimation] in the configuration; all on by default)
        self.friction = FrictionEstimator(params, mu0=cfg.reference.mu) if cfg.estimation.friction else None
        self.sideslip = SideslipObserver(params) if cfg.estimation.sideslip_observer else None
        self.envelope = StabilityEnvelope(cfg.envelope) if cfg.estimation.envelope else None
        tc = cfg.traction
        self.rear_wheels = RearWheelObserver(params, tc.rate_filter_tau_s, tc.slip_speed_floor_mps)
        self.traction = TractionControl(params, tc, enabled=cfg.estimation.traction)
        self._ay_filter = FirstOrderLowPass(0.05, self.dt_s)
        self._fault_cycles = max(1, int(math.ceil(al.fault_after_s / self.dt_s - 1e-9)))
        self._steer_max_rad = math.radians(params.max_steer_wheel_deg)
        self._kin_beta = params.lr_m / params.wheelbase_m
        # the compiled load functions the step calls from Python: compiled (or loaded from numba's cache) now, not
        # in the first usable cycle (the estimators' constructors do the same for theirs)
        fz = normal_loads(params, 10.0, 0.0, 0.0)
        lateral_forces(params, slip_angles(params, 10.0, 0.0, 0.0, 0.0), fz, 1.0)
        torque_bounds(params, (10.0, 10.0), (fz[2], fz[3]), (0.0, 0.0), 1.0, (0.0, 0.0), self.dt_s,
                      cfg.allocation.omega_min_radps, cfg.allocation.lateral_budget_fraction)
        power_bound(params, 10.0, 1.0)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget all internal state (filters, integrator, last command, counters)."""
        self._steer_filter.reset()
        self._hyst.reset()
        self.kf.reset()
        self.offsets.reset()
        self.engagement.reset()
        if self.friction is not None:
            self.friction.reset(self.mu)
        if self.sideslip is not None:
            self.sideslip.reset()
        if self.envelope is not None:
            self.envelope.reset()
        self.rear_wheels.reset()
        self.traction.reset()
        self._ay_filter.reset()
        self._r_cap = math.inf
        self._headroom = math.inf  # above the measured a_y, m/s^2 (inf: no cap)
        self._sliding = self._sliding_out = False
        self._beta_excess = 0.0
        self._margin_share = 1.0
        self._ref_sense = 0.0
        self.allocator.set_mz_weight_gain(1.0)
        self._integ = 0.0
        self._t_last = (0.0, 0.0)
        self._mz_prev = 0.0
        self._delta_prev = 0.0
        self._fallback_count = 0
        self._consecutive_fallbacks = 0
        self._mode = Mode.OFF
        self._last_bounds: WheelBounds | None = None
        self._mu_eff = self.mu

    def set_mu(self, mu: float) -> None:
        """Change the prior friction coefficient from the next step on (0 < mu <= 2); the friction estimate starts
        again from it."""
        if not (0.0 < mu <= 2.0):
            raise ConfigError(f"assumed friction mu = {mu!r} is not physical (must be > 0 and <= 2)")
        self.mu = float(mu)  # a float: an int would compile the kernels again for int64, in a cycle
        if self.friction is not None:
            self.friction.reset(mu)

    def sync_command(self, t_rl_nm: float, t_rr_nm: float) -> None:
        """The command actually sent (after the node's output safety layer), N m: the next step's rate limit
        and torque-change penalty start from it."""
        self._t_last = (t_rl_nm, t_rr_nm)

    @property
    def last_command_nm(self) -> tuple[float, float]:
        """The last (T_RL, T_RR) command, N m (the rate limit's and the allocator's T_last)."""
        return self._t_last

    @property
    def fallback_count(self) -> int:
        """Solver fallbacks since the last reset."""
        return self._fallback_count

    # ------------------------------------------------------------------ helpers
    def _rate_limited(self, t_rl: float, t_rr: float) -> tuple[float, float]:
        mot = self.params.motor
        step = mot.torque_rate_limit_nmps * self.dt_s
        lo, hi = -mot.peak_regen_torque_nm, mot.peak_traction_torque_nm
        a = _clip(_clip(t_rl, self._t_last[0] - step, self._t_last[0] + step), lo, hi)
        b = _clip(_clip(t_rr, self._t_last[1] - step, self._t_last[1] + step), lo, hi)
        return a, b

    def _inputs_plausible(self, u: VehicleInputs) -> bool:
        p = self.params
        vals = (u.steer_wheel_rad, u.vx_mps, u.yaw_rate_rps, u.ax_mps2, u.ay_mps2, u.torque_sum_nm)
        for v in vals:
            if not math.isfinite(v):
                return False
        return (
            MIN_SPEED_MPS <= u.vx_mps <= MAX_SPEED_MPS
            and abs(u.yaw_rate_rps) <= MAX_YAW_RATE_RPS
            and abs(u.ax_mps2) <= MAX_ACCEL_MPS2
            and abs(u.ay_mps2) <= MAX_ACCEL_MPS2
            and abs(u.steer_wheel_rad) <= STEER_MARGIN * self._steer_max_rad
            and abs(u.torque_sum_nm) <= TORQUE_SUM_MARGIN * 2.0 * p.motor.peak_traction_torque_nm
        )

    # ------------------------------------------------------------------ the step
    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        """Compute this cycle's wheel torques (N m at the wheel) and the full status record."""
        t0 = time.perf_counter_ns()
        p = self.params
        cfg = self.config
        dt = self.dt_s
        mu = self.mu
        st = ControllerStatus()
        extra = st.extra
        faults = 0

        plausible = self._inputs_plausible(inputs)
        ws = inputs.wheel_speeds_mps
        r_meas = inputs.yaw_rate_rps
        delta = self._delta_prev
        if plausible:
            # the gyro's bias and the steering sensor's offset, learned at standstill and on straight driving
            r_meas, sw = self.offsets.step(inputs.vx_mps, ws, inputs.steer_wheel_rad, inputs.steer_wheel_rate_radps,
                                           inputs.yaw_rate_rps, inputs.ay_mps2)
            delta = sw / p.steering_ratio
        extra["yaw_rate_bias_rps"] = self.offsets.yaw_rate_bias_rps
        extra["steer_offset_rad"] = self.offsets.steer_offset_rad
        speed_ok = False
        vx = math.nan
        if plausible:
            es = cfg.estimator
            spd = estimate_speed(inputs.vx_mps, ws, delta, r_meas, p.lf_m, es.speed_tol_abs_mps, es.speed_tol_rel)
            vx = spd.vx_mps
            speed_ok = spd.plausible
            extra["vx_front_mps"] = spd.vx_front_mps
        if not (plausible and speed_ok):
            faults |= 1 << Fault.INPUT_RANGE
        usable = inputs.valid and plausible and speed_ok

        # ---- mode
        if usable:
            active_speed = self._hyst.update(vx)
        else:
            active_speed = self._hyst.active
        if not inputs.tv_enable:
            mode = Mode.OFF
        elif not usable:
            mode = Mode.DEGRADED
        elif not active_speed:
            mode = Mode.INACTIVE
        else:
            mode = Mode.ACTIVE

        tsum = inputs.torque_sum_nm if math.isfinite(inputs.torque_sum_nm) else self._t_last[0] + self._t_last[1]
        st.delta_rad = delta
        st.solver_status = int(SolverCode.NOT_RUN)
        st.vy_est_mps = self.kf.vy
        r_ref = 0.0
        delta_ff = 0.0
        bounds = self._last_bounds

        if usable:
            # ---- estimation (runs in every usable mode)
            env = self.envelope
            if self.friction is not None:  # the prior friction, lowered by what the car is measured to get
                mu = min(self.mu, self.friction.step(vx, r_meas, inputs.ax_mps2, inputs.ay_mps2, delta, ws,
                                                     self._t_last[0], self._t_last[1], dt,
                                                     limit_evidence=(env is not None
                                                                     and env.left_out_of_turn(self._ref_sense))
                                                     or self._sliding_out))
            st.mu_est = mu
            self._mu_eff = mu
            fz = normal_loads(p, vx, inputs.ax_mps2, inputs.ay_mps2)
            re = p.rolling_radius_m
            vy, _r_est = self.kf.step(
                vx, r_meas, inputs.ay_mps2, delta, self._mz_prev, self._delta_prev, fz,
                (self._t_last[0] / re, self._t_last[1] / re), mu, math.hypot(inputs.ax_mps2, inputs.ay_mps2),
            )
            if self.sideslip is not None:  # the model at small slip, kinematic integration near the limit
                extra["vy_kf_mps"] = vy
                vy = self.sideslip.step(inputs.vx_mps, r_meas, inputs.ay_mps2, inputs.ax_mps2, delta, vy,
                                        1.0 if self.kf.running else 0.0, dt, mu if self.friction is not None else None)
            alphas = slip_angles(p, vx, vy, r_meas, delta)
            fy = lateral_forces(p, alphas, fz, mu)
            # traction control: each rear wheel's slip held near its side's peak (a bound of the allocation's box)
            wheels = self.rear_wheels.step(vx, r_meas, ws, self._t_last, dt)
            sides = (self.friction.mu_left, self.friction.mu_right) if self.friction is not None else (mu, mu)
            self.traction.step(wheels, inputs.ax_mps2, sides, dt)
            tc = self.traction
            bounds = torque_bounds(p, (ws[2], ws[3]), (fz[2], fz[3]), (fy[2], fy[3]), mu, self._t_last, dt,
                                   cfg.allocation.omega_min_radps, cfg.allocation.lateral_budget_fraction,
                                   tc.lo_nm, tc.hi_nm)
            extra["slip_rl"], extra["slip_rr"] = wheels.kappa
            extra["slip_target_rl"], extra["slip_target_rr"] = tc.target
            extra["traction_hi_rl_nm"], extra["traction_hi_rr_nm"] = tc.hi_nm
            extra["traction_lo_rl_nm"], extra["traction_lo_rr_nm"] = tc.lo_nm
            self._last_bounds = bounds
            st.vy_est_mps = vy
            if self.sideslip is not None:
                st.beta_est_rad = self.sideslip.beta_rad
            else:
                st.beta_est_rad = math.atan2(vy, vx) if vx > 0.0 else 0.0
            # the stability envelope on (beta, beta_dot); while the tyres are saturated the reference is bounded by
            # the yaw rate the measured lateral acceleration supports
            ay_f = self._ay_filter.step(inputs.ay_mps2)
            if env is not None:
                env.step(vx, st.beta_est_rad, inputs.ay_mps2, r_meas, dt)
                extra["envelope_index"] = env.index
                extra["envelope_weight"] = env.weight
            obs = self.sideslip  # a held observer (inputs not finite) says nothing new
            self._sliding = obs is not None and not obs.held and obs.sliding
            self._sliding_out = obs is not None and self._sliding and obs.sliding_out
            saturated = ((env is not None and env.left) or self._sliding
                         or (self.friction is not None and self.friction.saturated_recently))
            # the cap follows the measured a_y with a headroom above it: the margin while saturated, fading out as
            # the sideslip nears the limiter's bound (the last cycle's share), and below zero beyond it, where the
            # reference yields to the limiter; the headroom tightens at once and is let go gradually
            ref_cfg = cfg.reference
            head = ref_cfg.measured_ay_margin_mps2 * self._margin_share if saturated else math.inf
            if self._beta_excess > 0.0:  # the last cycle's sideslip limiter
                head = min(head, sideslip_headroom(vx, self._beta_excess, ref_cfg.sideslip_yaw_gain_per_s))
            self._headroom = released_headroom(self._headroom, head, ref_cfg.cap_release_mps3, dt)
            self._r_cap = measured_yaw_cap(vx, ay_f, self._headroom)
            if self._r_cap >= self.reference.r_max(vx, mu):  # binds no more: the cap is gone
                self._r_cap = self._headroom = math.inf
            extra["tyres_saturated"] = float(saturated)
            st.fz_est_n = fz
            st.fy_est_n = fy
            motor_side = bounds.motor_hi if tsum >= 0.0 else bounds.motor_lo
            st.motor_bound_nm = motor_side
            st.power_bound_nm = bounds.power
            st.friction_bound_nm = bounds.friction
            st.t_min_nm = bounds.t_min
            st.t_max_nm = bounds.t_max
            extra["vx_est_mps"] = vx
            extra["vy_std_mps"] = self.kf.vy_std_mps
            extra["rate_reconciled"] = float(bounds.rate_reconciled[0] or bounds.rate_reconciled[1])
            # ---- reference (filter runs in every usable mode)
            delta_f = self._steer_filter.step(delta)
            extra["delta_filtered_rad"] = delta_f
            # the turn's sense for the sideslip excess: the uncapped reference's (the sign of delta_f),
            # so a cap that takes |r_ref| to zero does not switch itself off
            self._ref_sense = math.copysign(1.0, delta_f) if delta_f != 0.0 else 0.0
            if vx > 0.0:
                r_ref, delta_ff, ref_sat = self.reference.reference(vx, delta_f, mu, self._r_cap)
                st.r_ref_rps = r_ref
                extra["r_ref_saturated"] = float(ref_sat)

        if mode is Mode.ACTIVE and bounds is not None:
            t_rl, t_rr, mode, faults = self._active(st, vx, r_meas, r_ref, delta_ff, tsum, bounds, faults)
        else:
            if mode is Mode.ACTIVE:  # unreachable: ACTIVE implies usable inputs, hence bounds
                mode = Mode.DEGRADED
            self._integ = 0.0
            self._beta_excess = 0.0
            self._margin_share = 1.0
            if not usable:  # the slide flags describe the last usable cycle; they are no evidence after a gap
                self._sliding = self._sliding_out = False
                self._headroom = self._r_cap = math.inf  # nor is the cap they set: recomputed from the next cycle
            self._consecutive_fallbacks = 0
            self.allocator.set_mz_weight_gain(1.0)
            if mode is Mode.DEGRADED:
                # ramp the torque difference (hence M_z) to zero
                half_diff = 0.5 * (self._t_last[1] - self._t_last[0])
                dstep = cfg.degraded.mz_ramp_nmps * dt / (2.0 * self.c)
                half_diff = _clip(0.0, half_diff - dstep, half_diff + dstep)
                t_rl, t_rr = 0.5 * tsum - half_diff, 0.5 * tsum + half_diff
            elif mode is Mode.INACTIVE and bounds is not None:
                # below the activation speed: the equal split within traction control's bounds, select-low (both
                # wheels at the lower bound, so a split-mu launch makes no yaw moment)
                lo = max(bounds.traction_lo[0], bounds.traction_lo[1])
                hi = min(bounds.traction_hi[0], bounds.traction_hi[1])
                t_rl = t_rr = _clip(0.5 * tsum, lo, hi)
            else:
                t_rl = t_rr = 0.5 * tsum
            t_rl, t_rr = self._rate_limited(t_rl, t_rr)
            st.mz_achieved_nm = self.c * (t_rr - t_rl)

        # ---- bookkeeping
        self._t_last = (t_rl, t_rr)
        self._mz_prev = self.c * (t_rr - t_rl)
        self._delta_prev = delta
        self._mode = mode
        st.mode = mode
        st.faults = faults
        st.fallback_count = self._fallback_count
        st.step_time_s = (time.perf_counter_ns() - t0) * 1e-9
        return ControllerOutput(t_rl, t_rr, st)

    def _anti_windup(self, q: float, e_r: float, excess_nm: float, k_i: float) -> float:
        """Integrator update with anti-windup; returns the new q (rad).

        ``excess_nm`` = M_z,raw - M_z,achieved (unclipped demand minus what the allocator delivered). Unsaturated
        (|excess| <= allocation.saturation_tol_nm): q += e_r dt. Saturated:

        * conditional integration: e_r is integrated only if that moves the demand back towards what is
          achievable (the integral contribution -k_i q changes by -k_i e_r dt against the excess);
        * back-calculation of the integral part only: while -k_i q pushes into the saturation (same sign as the
          excess) it bleeds towards zero, d(-k_i q)/dt = -excess / T_t, never past zero. (Back-calculating the whole
          excess would wind the integrator the other way whenever the proportional part alone saturates.)

        |k_i q| is clamped to mz_max. A fallback cycle freezes the integrator (the caller skips the update).
        """
        cfg = self.config
        dt = self.dt_s
        if abs(excess_nm) <= cfg.allocation.saturation_tol_nm:
            q += dt * e_r
        else:
            if -k_i * e_r * excess_nm < 0.0:
                q += dt * e_r
            u_i = -k_i * q
            if u_i * excess_nm > 0.0:
                step = excess_nm * dt / cfg.lqr.antiwindup_time_s
                u_new = u_i - step
                if u_new * u_i < 0.0:
                    u_new = 0.0
                q = -u_new / k_i
        q_max = cfg.yaw_moment.mz_max_nm / k_i
        return _clip(q, -q_max, q_max)

    def _sideslip_excess(self, beta_rad: float, vy_ss_mps: float, vx_mps: float, limit_deg_per_mu: float) -> float:
        """The sideslip beyond the limiter's bound |beta_ss| + limit x mu, rad (<= 0 inside it).

        Also sets the excess the next cycle's reference yields to (:func:`~tvhil.control.reference.sideslip_headroom`):
        how far beta lies *outside* the turn from the steady state beta_ss (against the sense of the driver's
        steering, the uncapped reference's) beyond limit x mu; the limiter's moment keeps its own measure (the return
        value, |beta| - |beta_ss| - limit x mu). Signed, because at low speed beta_ss points into the turn (the
        kinematic l_r r / vx) while a sliding car's beta points out of it: |beta| - |beta_ss| would see 6 deg of
        slide from beta_ss = +1.5 deg as 3 deg. And the share of the saturated cap's margin the next reference keeps
        (:func:`~tvhil.control.reference.cap_margin_share`, of the same signed measure)."""
        beta_ss = math.atan2(vy_ss_mps, vx_mps)
        lim = math.radians(limit_deg_per_mu) * self._mu_eff
        outward = -(beta_rad - beta_ss) * self._ref_sense
        self._beta_excess = max(0.0, outward - lim)
        self._margin_share = cap_margin_share(outward, lim)  # of the next reference's measured-a_y cap
        return abs(beta_rad) - (abs(beta_ss) + lim)

    def _active(
        self, st: ControllerStatus, vx: float, r_meas: float, r_ref: float, delta_ff: float, tsum: float,
        bounds: WheelBounds, faults: int,
    ) -> tuple[float, float, Mode, int]:
        """Yaw-moment demand, allocation and anti-windup for an ACTIVE cycle."""
        cfg = self.config
        ym = cfg.yaw_moment
        extra = st.extra
        k_vy, k_r, k_i = self.schedule.gains_at(vx)
        vy = st.vy_est_mps
        vy_ss, mz_ff = self.reference.steady_state(vx, r_ref, delta_ff)
        e_vy = vy - vy_ss
        e_r = r_meas - r_ref
        # sideslip limiter: beyond |beta_ss| + beta_lim(mu), a moment of the sign of beta (it turns the heading
        # towards the velocity, i.e. opposes the growth of |beta|)
        beta = st.beta_est_rad
        excess = self._sideslip_excess(beta, vy_ss, vx, ym.beta_limit_deg_per_mu)
        limiter = excess > 0.0
        # torque vectoring acts while the driver turns or the car deviates beyond the deadband (hysteresis, ramped):
        # sensor errors and a gently curving road on a straight drive make no yaw moment, neither by the feedback
        # nor by the feed-forward of a steering offset not yet learned
        env = self.envelope
        stabilising = env is not None and env.weight > 0.0
        weight = self.engagement.step(e_r, r_ref, limiter or stabilising)
        if not self.engagement.engaged or stabilising:
            self._integ = self.engagement.leak(self._integ)
        mz_ff *= weight
        mz_fb = -weight * (k_vy * e_vy + k_r * e_r + k_i * self._integ)
        mz_beta = math.copysign(ym.beta_gain_nm_per_rad * excess, beta) if limiter else 0.0
        mz_raw = mz_ff + mz_fb + mz_beta
        if env is not None:  # outside the stability envelope: stabilisation instead of tracking
            mz_raw = env.blend(mz_raw)
        mz_dem = _clip(mz_raw, -ym.mz_max_nm, ym.mz_max_nm)
        if mz_dem != mz_raw:
            faults |= 1 << Fault.SAFETY_CLIP
        self.allocator.set_mz_weight_gain(ym.limiter_weight_gain if limiter or stabilising else 1.0)
        res: AllocationResult = self.allocator.allocate(mz_dem, tsum, self._t_last, bounds.t_min, bounds.t_max)
        mode = Mode.ACTIVE
        if res.fallback:
            self._fallback_count += 1
            self._consecutive_fallbacks += 1
            faults |= 1 << Fault.SOLVER_FALLBACK
            if self._consecutive_fallbacks >= self._fault_cycles:
                mode = Mode.FAULT
        else:
            self._consecutive_fallbacks = 0
        t_rl, t_rr = self._rate_limited(res.t_rl_nm, res.t_rr_nm)
        mz_ach = self.c * (t_rr - t_rl)
        if abs(mz_ach - mz_dem) > cfg.allocation.saturation_tol_nm:
            faults |= 1 << Fault.ALLOCATOR_SATURATED
        if not res.fallback and k_i > 0.0 and self.engagement.engaged and not stabilising:
            self._integ = self._anti_windup(self._integ, e_r, mz_raw - mz_ach, k_i)
        st.mz_ff_nm = mz_ff
        st.mz_fb_nm = mz_fb
        st.mz_demand_nm = mz_dem
        st.mz_achieved_nm = mz_ach
        st.solver_status = int(res.code)
        st.solver_iterations = res.iterations
        st.solve_time_s = res.solve_time_s
        extra["mz_beta_nm"] = mz_beta
        extra["mz_unclipped_nm"] = mz_raw
        extra["beta_ss_rad"] = math.atan2(vy_ss, vx)
        extra["beta_bound_rad"] = abs(beta) - excess
        extra["limiter_active"] = float(limiter)
        extra["feedback_weight"] = weight
        extra["vy_ss_mps"] = vy_ss
        extra["r_err_rps"] = e_r
        extra["integrator_rad"] = self._integ
        extra["k_vy"] = k_vy
        extra["k_r"] = k_r
        extra["k_int"] = k_i
        extra["raw_violation_nm"] = res.raw_violation_nm
        extra["tsum_achieved_nm"] = t_rl + t_rr
        return t_rl, t_rr, mode, faults
