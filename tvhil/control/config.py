"""Controller configuration: a frozen, validated record loaded from TOML (SI units; key names carry the unit).
Design notes: docs/design/control.md."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any, Mapping

from tvhil.control.engagement import EngagementConfig
from tvhil.control.envelope import EnvelopeConfig
from tvhil.control.offsets import OffsetConfig
from tvhil.control.traction import TractionConfig
from tvhil.errors import ConfigError
from tvhil.tomlconf import Section, load_toml


@dataclass(frozen=True)
class ActivationConfig:
    """Speed hysteresis: active once vx >= on_speed_mps, inactive once vx < off_speed_mps; and when the yaw-rate
    feedback acts (:class:`~tvhil.control.engagement.EngagementConfig`, rad/s and s)."""

    on_speed_mps: float
    off_speed_mps: float
    feedback: EngagementConfig


@dataclass(frozen=True)
class EstimationConfig:
    """Which online estimates and safety nets the controller uses (all on by default; off only to compare):
    ``friction``: the assumed mu lowered by :class:`~tvhil.control.friction.FrictionEstimator`;
    ``sideslip_observer``: vy and beta from :class:`~tvhil.control.sideslip.SideslipObserver` instead of the Kalman
    filter alone; ``envelope``: the phase-plane stability envelope (:mod:`tvhil.control.envelope`);
    ``traction``: traction control's slip bounds on the rear motors (:mod:`tvhil.control.traction`)."""

    friction: bool = True
    sideslip_observer: bool = True
    envelope: bool = True
    traction: bool = True


#: bounds of the Bryson scales the LQR and the MPC share (a weight is 1 / scale^2): the errors worth one mz_scale
#: (vy in m/s, r in rad/s) and that yaw moment (N m); beyond them the Riccati solution overflows or the gain is nonsense
BRYSON_BOUNDS: dict[str, dict[str, float]] = {
    "vy_err_mps": {"ge": 1e-3, "le": 10.0},
    "r_err_rps": {"ge": 1e-4, "le": 2.0},
    "mz_scale_nm": {"ge": 1.0, "le": 1e5},
}


@dataclass(frozen=True)
class ReferenceConfig:
    """Yaw-rate reference: K_ref = target_understeer_ratio * K; |r_ref| <= friction_fraction mu g / vx, and while the
    tyres are saturated |r_ref| <= (|a_y| + headroom) / vx: the headroom is measured_ay_margin_mps2 x share (share 1
    at the steady-state sideslip, 0 at the sideslip limiter's bound, :func:`~tvhil.control.reference.cap_margin_share`)
    and, while the car slides out of the turn beyond that bound, -sideslip_yaw_gain_per_s x (that excess, rad) x vx;
    it tightens at once and rises at no more than cap_release_mps3 (m/s^2 per s). First-order steering filter with
    time constant steer_filter_tau_s; mu is the controller's prior friction (lowered by the online estimate)."""

    target_understeer_ratio: float
    friction_fraction: float
    mu: float
    steer_filter_tau_s: float
    measured_ay_margin_mps2: float = 0.5
    sideslip_yaw_gain_per_s: float = 2.0
    cap_release_mps3: float = 2.0


@dataclass(frozen=True)
class EstimatorConfig:
    """Lateral Kalman filter noise (see :mod:`tvhil.control.estimator`) and the speed cross-check."""

    min_speed_mps: float
    q_vy_m2ps3: float
    q_r_rad2ps3: float
    yaw_rate_std_rps: float
    ay_std_mps2: float
    vy0_std_mps: float
    r0_std_rps: float
    speed_tol_abs_mps: float
    speed_tol_rel: float
    saturating_tyres: bool
    saturation_accel_fraction: float


@dataclass(frozen=True)
class LqrConfig:
    """Bryson weights of the LQR, its speed grid and the anti-windup."""

    vy_err_mps: float
    r_err_rps: float
    int_err_rad: float
    mz_scale_nm: float
    grid_min_mps: float
    grid_max_mps: float
    grid_step_mps: float
    antiwindup_time_s: float


@dataclass(frozen=True)
class YawMomentConfig:
    """Total yaw-moment clip and the sideslip limiter (beta_limit_deg_per_mu * mu beyond the reference sideslip)."""

    mz_max_nm: float
    beta_limit_deg_per_mu: float
    beta_gain_nm_per_rad: float
    limiter_weight_gain: float


@dataclass(frozen=True)
class OsqpConfig:
    """OSQP settings of one problem: [allocation.osqp] (the allocator's scaled 2-variable QP) or [mpc.osqp] (the
    MPC's sparse QP)."""

    eps_abs: float
    eps_rel: float
    max_iter: int
    check_termination: int
    rho: float
    adaptive_rho_interval: int


@dataclass(frozen=True)
class AllocationConfig:
    """Allocator weights ((N m)^-2), the power-limit speed floor, saturation and fault thresholds."""

    backend: str
    w_mz: float
    w_tsum: float
    w_dt: float
    omega_min_radps: float
    lateral_budget_fraction: float
    saturation_tol_nm: float
    fault_after_s: float
    osqp: OsqpConfig


@dataclass(frozen=True)
class DegradedConfig:
    """Invalid inputs: the yaw moment ramps to zero at mz_ramp_nmps."""

    mz_ramp_nmps: float


@dataclass(frozen=True)
class MpcConfig:
    """Model-predictive controller ("mpc", :mod:`tvhil.control.mpc`): horizon, cost scales, sideslip soft
    constraint, steering prediction, disturbance estimate and OSQP settings for its sparse QP.

    Cost scales are Bryson scales (the error that costs 1): ``vy_err_mps`` m/s, ``r_err_rps`` rad/s,
    ``mz_scale_nm`` N m (moment beyond the steady state), ``tsum_err_nm`` N m, ``du_err_nm`` N m per step and wheel,
    ``beta_slack_rad`` rad of sideslip beyond the bound (plus ``beta_l1_per_rad`` per rad, linear).
    """

    horizon: int
    vy_err_mps: float
    r_err_rps: float
    mz_scale_nm: float
    tsum_err_nm: float
    du_err_nm: float
    beta_limit_deg_per_mu: float
    beta_slack_rad: float
    beta_l1_per_rad: float
    steer_prediction: str
    steer_extrapolation_s: float
    disturbance_tau_s: float
    model_update_mps: float
    osqp: OsqpConfig


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the torque-vectoring controller is tuned by. ``source`` names the file(s) it came from."""

    dt_s: float
    activation: ActivationConfig
    reference: ReferenceConfig
    estimator: EstimatorConfig
    lqr: LqrConfig
    yaw_moment: YawMomentConfig
    allocation: AllocationConfig
    degraded: DegradedConfig
    mpc: MpcConfig
    offsets: OffsetConfig = field(default_factory=OffsetConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    traction: TractionConfig = field(default_factory=TractionConfig)
    source: str = field(default="", compare=False)
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def with_overrides(self, overrides: Mapping[str, Any]) -> "ControllerConfig":
        """A copy with dotted keys replaced (``{"reference.mu": 0.5}``), validated again."""
        data = _apply_dotted(copy.deepcopy(dict(self.raw)), overrides, "overrides")
        return _parse(data, f"overrides on {self.source}")

    def with_mu(self, mu: float) -> "ControllerConfig":
        """A copy with the assumed friction coefficient ``reference.mu`` replaced."""
        return self.with_overrides({"reference.mu": mu})


def default_controller_path() -> Path:
    """The shipped controller configuration."""
    return Path(str(files("tvhil") / "data" / "controller.toml"))


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(base.get(k), dict):
            base[k] = _merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def _apply_dotted(data: dict[str, Any], overrides: Mapping[str, Any], where: str) -> dict[str, Any]:
    for key, value in overrides.items():
        parts = key.split(".")
        node = data
        for part in parts[:-1]:
            nxt = node.get(part)
            if not isinstance(nxt, dict):
                raise ConfigError(f"{where}: unknown key '{key}'")
            node = nxt
        if parts[-1] not in node:
            raise ConfigError(f"{where}: unknown key '{key}'")
        node[parts[-1]] = value
    return data


def _fail(where: str, key: str, value: object, why: str) -> ConfigError:
    return ConfigError(f"{where}: key '{key}' = {value!r} {why}")


def _parse_osqp(osq: Section) -> OsqpConfig:
    """An OSQP settings table ([allocation.osqp], [mpc.osqp])."""
    return OsqpConfig(
        eps_abs=osq.number("eps_abs", gt=0.0, lt=1e-2),
        eps_rel=osq.number("eps_rel", ge=0.0, lt=1e-2),
        max_iter=osq.integer("max_iter", ge=10, le=100000),
        check_termination=osq.integer("check_termination", ge=1, le=1000),
        rho=osq.number("rho", gt=0.0),
        adaptive_rho_interval=osq.integer("adaptive_rho_interval", ge=0, le=100000),
    )


def _parse_mpc(mpc: Section, mosq: Section) -> MpcConfig:
    """The [mpc] table (and its [mpc.osqp])."""
    return MpcConfig(
        horizon=mpc.integer("horizon", ge=1, le=200),
        vy_err_mps=mpc.number("vy_err_mps", **BRYSON_BOUNDS["vy_err_mps"]),
        r_err_rps=mpc.number("r_err_rps", **BRYSON_BOUNDS["r_err_rps"]),
        mz_scale_nm=mpc.number("mz_scale_nm", **BRYSON_BOUNDS["mz_scale_nm"]),
        tsum_err_nm=mpc.number("tsum_err_nm", ge=1.0, le=1e5),  # N m
        du_err_nm=mpc.number("du_err_nm", ge=1.0, le=1e5),  # N m per step
        beta_limit_deg_per_mu=mpc.number("beta_limit_deg_per_mu", gt=0.0, lt=45.0),
        beta_slack_rad=mpc.number("beta_slack_rad", ge=1e-5, lt=1.0),  # rad
        beta_l1_per_rad=mpc.number("beta_l1_per_rad", ge=0.0, le=1e6),  # per rad
        steer_prediction=mpc.string("steer_prediction", choices=("hold", "extrapolate")),
        steer_extrapolation_s=mpc.number("steer_extrapolation_s", ge=0.0, le=2.0),
        disturbance_tau_s=mpc.number("disturbance_tau_s", ge=0.0, le=10.0),
        model_update_mps=mpc.number("model_update_mps", ge=0.0, le=5.0),
        osqp=_parse_osqp(mosq),
    )


def _parse(data: dict[str, Any], where: str) -> ControllerConfig:
    root = Section(data, where)
    dt = root.number("dt_s", gt=0.0, le=0.1)
    act = root.table("activation")
    ref = root.table("reference")
    est = root.table("estimator")
    lqr = root.table("lqr")
    ym = root.table("yaw_moment")
    alloc = root.table("allocation")
    osq = alloc.table("osqp")
    deg = root.table("degraded")
    mpc_t = root.table("mpc")
    mpc_osq = mpc_t.table("osqp")
    per_deg = math.pi / 180.0
    activation = ActivationConfig(
        on_speed_mps=act.number("on_speed_mps", gt=0.0, lt=100.0),
        off_speed_mps=act.number("off_speed_mps", gt=0.0, lt=100.0),
        feedback=EngagementConfig(
            error_on_rps=act.number("yaw_error_on_degps", default=1.0, ge=0.0, lt=20.0) * per_deg,
            error_off_rps=act.number("yaw_error_off_degps", default=0.5, ge=0.0, lt=20.0) * per_deg,
            r_ref_on_rps=act.number("yaw_ref_on_degps", default=2.0, ge=0.0, lt=50.0) * per_deg,
            r_ref_off_rps=act.number("yaw_ref_off_degps", default=1.0, ge=0.0, lt=50.0) * per_deg,
            release_s=act.number("release_s", default=0.5, ge=0.0, lt=10.0),
            ramp_s=act.number("ramp_s", default=0.2, ge=0.0, lt=5.0),
            leak_tau_s=act.number("integrator_leak_s", default=1.0, gt=0.0, lt=100.0),
        ),
    )
    est_t = root.table("estimation", required=False)
    estimation = EstimationConfig(
        friction=est_t.boolean("friction", default=True),
        sideslip_observer=est_t.boolean("sideslip_observer", default=True),
        envelope=est_t.boolean("envelope", default=True),
        traction=est_t.boolean("traction", default=True),
    )
    tc_t = root.table("traction", required=False)
    traction = TractionConfig(
        peak_slip_per_mu=tc_t.number("peak_slip_per_mu", default=0.155, gt=0.0, lt=1.0),
        kappa_min=tc_t.number("kappa_min", default=0.04, gt=0.0, lt=1.0),
        kappa_max=tc_t.number("kappa_max", default=0.15, gt=0.0, lt=1.0),
        tau_s=tc_t.number("tau_s", default=0.05, gt=0.0, lt=5.0),
        recover_nmps=tc_t.number("recover_nmps", default=4000.0, gt=0.0, lt=1e6),
        slip_speed_floor_mps=tc_t.number("slip_speed_floor_mps", default=2.0, gt=0.0, lt=50.0),
        rate_filter_tau_s=tc_t.number("rate_filter_tau_s", default=0.05, ge=0.0, lt=1.0),
        engage_margin=tc_t.number("engage_margin", default=0.2, ge=0.0, lt=1.0),
        accel_feedback=tc_t.number("accel_feedback", default=0.3, ge=0.0, le=1.0),
    )
    if traction.kappa_min > traction.kappa_max:
        raise _fail(where, "traction.kappa_min", traction.kappa_min,
                    f"must not exceed traction.kappa_max = {traction.kappa_max:g}")
    env_t = root.table("envelope", required=False)
    envelope = EnvelopeConfig(
        beta_bound_deg=env_t.number("beta_bound_deg", default=4.5, gt=0.0, lt=45.0),
        slope_s=env_t.number("slope_s", default=0.26, ge=0.0, lt=5.0),
        ramp_width=env_t.number("ramp_width", default=0.25, gt=0.0, lt=10.0),
        gain_nm=env_t.number("gain_nm", default=4000.0, ge=0.0, lt=1e5),
        release_index=env_t.number("release_index", default=0.7, gt=0.0, le=1.0),
        hold_s=env_t.number("hold_s", default=0.3, ge=0.0, lt=10.0),
        release_rate_per_s=env_t.number("release_rate_per_s", default=2.0, gt=0.0, lt=1000.0),
        rate_filter_tau_s=env_t.number("rate_filter_tau_s", default=0.03, ge=0.0, lt=1.0),
        min_speed_mps=env_t.number("min_speed_mps", default=5.0, gt=0.0, lt=100.0),
    )
    offsets_t = root.table("offsets", required=False)
    offsets = OffsetConfig(
        standstill_speed_mps=offsets_t.number("standstill_speed_mps", default=0.1, gt=0.0, lt=2.0),
        standstill_tau_s=offsets_t.number("standstill_tau_s", default=1.0, gt=0.0, lt=100.0),
        straight_min_speed_mps=offsets_t.number("straight_min_speed_mps", default=8.0, gt=0.0, lt=100.0),
        straight_max_steer_rad=offsets_t.number("straight_max_steer_deg", default=5.0, gt=0.0, lt=90.0) * per_deg,
        straight_max_steer_rate_radps=offsets_t.number("straight_max_steer_rate_degps", default=10.0, gt=0.0, lt=1000.0) * per_deg,
        straight_max_ay_mps2=offsets_t.number("straight_max_ay_mps2", default=0.6, gt=0.0, lt=10.0),
        straight_settle_s=offsets_t.number("straight_settle_s", default=1.0, ge=0.0, lt=60.0),
        straight_tau_s=offsets_t.number("straight_tau_s", default=10.0, gt=0.0, lt=1000.0),
        steer_tau_s=offsets_t.number("steer_tau_s", default=20.0, gt=0.0, lt=1000.0),
        yaw_rate_bias_max_rps=offsets_t.number("yaw_rate_bias_max_degps", default=2.0, ge=0.0, lt=20.0) * per_deg,
        steer_offset_max_rad=offsets_t.number("steer_offset_max_deg", default=10.0, ge=0.0, lt=90.0) * per_deg,
    )
    if activation.feedback.error_off_rps > activation.feedback.error_on_rps:
        raise _fail(where, "activation.yaw_error_off_degps", activation.feedback.error_off_rps / per_deg,
                    f"must not exceed activation.yaw_error_on_degps = {activation.feedback.error_on_rps / per_deg:g} (hysteresis)")
    if activation.feedback.r_ref_off_rps > activation.feedback.r_ref_on_rps:
        raise _fail(where, "activation.yaw_ref_off_degps", activation.feedback.r_ref_off_rps / per_deg,
                    f"must not exceed activation.yaw_ref_on_degps = {activation.feedback.r_ref_on_rps / per_deg:g} (hysteresis)")
    reference = ReferenceConfig(
        target_understeer_ratio=ref.number("target_understeer_ratio", ge=0.0, le=2.0),
        friction_fraction=ref.number("friction_fraction", gt=0.0, le=1.0),
        mu=ref.number("mu", gt=0.0, le=2.0),
        steer_filter_tau_s=ref.number("steer_filter_tau_s", ge=0.0, lt=1.0),
        measured_ay_margin_mps2=ref.number("measured_ay_margin_mps2", default=0.5, ge=0.0, lt=10.0),
        sideslip_yaw_gain_per_s=ref.number("sideslip_yaw_gain_per_s", default=2.0, ge=0.0, le=50.0),
        cap_release_mps3=ref.number("cap_release_mps3", default=2.0, gt=0.0, le=1000.0),
    )
    estimator = EstimatorConfig(
        min_speed_mps=est.number("min_speed_mps", gt=0.0),
        q_vy_m2ps3=est.number("q_vy_m2ps3", gt=0.0),
        q_r_rad2ps3=est.number("q_r_rad2ps3", gt=0.0),
        yaw_rate_std_rps=est.number("yaw_rate_std_rps", gt=0.0),
        ay_std_mps2=est.number("ay_std_mps2", gt=0.0),
        vy0_std_mps=est.number("vy0_std_mps", gt=0.0),
        r0_std_rps=est.number("r0_std_rps", gt=0.0),
        speed_tol_abs_mps=est.number("speed_tol_abs_mps", gt=0.0),
        speed_tol_rel=est.number("speed_tol_rel", gt=0.0, lt=1.0),
        saturating_tyres=est.boolean("saturating_tyres"),
        saturation_accel_fraction=est.number("saturation_accel_fraction", ge=0.0, le=1.0),
    )
    lqr_c = LqrConfig(
        vy_err_mps=lqr.number("vy_err_mps", **BRYSON_BOUNDS["vy_err_mps"]),
        r_err_rps=lqr.number("r_err_rps", **BRYSON_BOUNDS["r_err_rps"]),
        int_err_rad=lqr.number("int_err_rad", ge=1e-5, le=1.0),  # rad
        mz_scale_nm=lqr.number("mz_scale_nm", **BRYSON_BOUNDS["mz_scale_nm"]),
        grid_min_mps=lqr.number("grid_min_mps", gt=0.0),
        grid_max_mps=lqr.number("grid_max_mps", gt=0.0, le=150.0),
        grid_step_mps=lqr.number("grid_step_mps", ge=0.1),  # m/s: one Riccati solve per grid point
        antiwindup_time_s=lqr.number("antiwindup_time_s", gt=0.0),
    )
    yaw = YawMomentConfig(
        mz_max_nm=ym.number("mz_max_nm", gt=0.0),
        beta_limit_deg_per_mu=ym.number("beta_limit_deg_per_mu", gt=0.0, lt=45.0),
        beta_gain_nm_per_rad=ym.number("beta_gain_nm_per_rad", ge=0.0),
        limiter_weight_gain=ym.number("limiter_weight_gain", ge=1.0, le=1e4),
    )
    osqp_c = _parse_osqp(osq)
    allocation = AllocationConfig(
        backend=alloc.string("backend", choices=("osqp", "exact")),
        w_mz=alloc.number("w_mz", gt=0.0),
        w_tsum=alloc.number("w_tsum", gt=0.0),
        w_dt=alloc.number("w_dt", ge=0.0),
        omega_min_radps=alloc.number("omega_min_radps", gt=0.0),
        lateral_budget_fraction=alloc.number("lateral_budget_fraction", gt=0.0, le=1.0),
        saturation_tol_nm=alloc.number("saturation_tol_nm", gt=0.0),
        fault_after_s=alloc.number("fault_after_s", gt=0.0, le=10.0),
        osqp=osqp_c,
    )
    degraded = DegradedConfig(mz_ramp_nmps=deg.number("mz_ramp_nmps", gt=0.0))
    mpc_c = _parse_mpc(mpc_t, mpc_osq)
    for sec in (act, ref, est, lqr, ym, osq, alloc, deg, mpc_osq, mpc_t, offsets_t, est_t, env_t, tc_t, root):
        sec.finish()
    # cross-key checks
    if activation.off_speed_mps >= activation.on_speed_mps:
        raise _fail(where, "activation.off_speed_mps", activation.off_speed_mps,
                    f"must be below activation.on_speed_mps = {activation.on_speed_mps} (hysteresis)")
    if estimator.min_speed_mps > activation.off_speed_mps:
        raise _fail(where, "estimator.min_speed_mps", estimator.min_speed_mps,
                    f"must not exceed activation.off_speed_mps = {activation.off_speed_mps} (the filter must run whenever the controller is active)")
    if lqr_c.grid_max_mps <= lqr_c.grid_min_mps:
        raise _fail(where, "lqr.grid_max_mps", lqr_c.grid_max_mps, f"must exceed lqr.grid_min_mps = {lqr_c.grid_min_mps}")
    if lqr_c.grid_min_mps > activation.off_speed_mps:
        raise _fail(where, "lqr.grid_min_mps", lqr_c.grid_min_mps,
                    f"must not exceed activation.off_speed_mps = {activation.off_speed_mps} (gains are needed wherever the controller is active)")
    if lqr_c.grid_step_mps > lqr_c.grid_max_mps - lqr_c.grid_min_mps:
        raise _fail(where, "lqr.grid_step_mps", lqr_c.grid_step_mps, "is larger than the grid span")
    if not math.isfinite(dt):
        raise _fail(where, "dt_s", dt, "must be finite")
    return ControllerConfig(
        dt_s=dt, activation=activation, reference=reference, estimator=estimator, lqr=lqr_c, yaw_moment=yaw,
        allocation=allocation, degraded=degraded, mpc=mpc_c, offsets=offsets, estimation=estimation, envelope=envelope, traction=traction,
        source=where,
        raw=data,
    )


def load_controller_config(path: Path | str | None = None, overrides: Mapping[str, Any] | None = None) -> ControllerConfig:
    """The shipped default, with the user file ``path`` (optional, partial) and dotted ``overrides`` laid over it.

    Raises:
        ConfigError: naming the file and the key, for an unknown key, a wrong type, a value out of its physical
            range, or an impossible combination (e.g. off-speed >= on-speed).
    """
    default = default_controller_path()
    data = load_toml(default)
    where = str(default)
    if path is not None:
        user = Path(path)
        data = _merge(data, load_toml(user))
        where = str(user)
    cfg = _parse(data, where)
    if overrides:
        cfg = cfg.with_overrides(overrides)
    return cfg
