"""Benchmarks of the controller and its allocator on a synthetic sine-with-dwell stream (for `tvhil bench`).
Design notes: docs/design/lab.md."""

from __future__ import annotations

import gc
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tvhil.control.allocation import AllocationWeights, TorqueAllocator
from tvhil.control.config import ControllerConfig, load_controller_config
from tvhil.control.controller import TorqueVectoringController
from tvhil.control.qp import solve_box_qp_exact
from tvhil.control.solver import OsqpBoxQP, OsqpSettings
from tvhil.control.linear import discretize, linearize
from tvhil.config.vehicle import VehicleParams, load_vehicle
from tvhil.signals import ControllerOutput, VehicleInputs


def sine_with_dwell(t_s: float, amplitude_rad: float, freq_hz: float = 0.7, dwell_s: float = 0.5) -> float:
    """Steering-wheel angle of a sine with dwell at time ``t_s`` from its start, rad (positive = left first)."""
    w = 2.0 * math.pi * freq_hz
    t_q3 = 0.75 / freq_hz
    if t_s < 0.0:
        return 0.0
    if t_s < t_q3:
        return amplitude_rad * math.sin(w * t_s)
    if t_s < t_q3 + dwell_s:
        return -amplitude_rad
    t2 = t_s - dwell_s
    if t2 < 1.0 / freq_hz:
        return amplitude_rad * math.sin(w * t2)
    return 0.0


@dataclass
class LinearVehicle:
    """The controller's own linear model as a plant: exact ZOH at constant ``vx_mps``, motor lags, sensor noise.

    ``step(t_rl_cmd, t_rr_cmd, steer_wheel_rad)`` advances one period and returns the next measurements.
    """

    params: VehicleParams
    vx_mps: float
    dt_s: float
    seed: int = 0
    yaw_rate_noise_rps: float = 0.005
    ay_noise_mps2: float = 0.15
    speed_noise_mps: float = 0.02
    vy: float = 0.0
    r: float = 0.0
    t_rl: float = 0.0
    t_rr: float = 0.0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = self.params
        self._lin = linearize(p, self.vx_mps)
        d = discretize(self._lin, self.dt_s)
        self._ad = d.Ad
        self._bd = d.Bd[:, 0]
        self._ed = d.Ed[:, 0]
        self._rng = np.random.default_rng(self.seed)
        tau = p.motor.response_time_constant_s
        self._lag = 1.0 - math.exp(-self.dt_s / tau) if tau > 0 else 1.0
        self.c = p.track_rear_m / (2.0 * p.rolling_radius_m)

    @property
    def mz_nm(self) -> float:
        """The applied yaw moment of the (lagged) motor torques, N m."""
        return self.c * (self.t_rr - self.t_rl)

    def ay_true(self, delta_rad: float) -> float:
        """a_y = dvy/dt + vx r of the linear model at the current state, m/s^2."""
        a, e = self._lin.A, self._lin.E
        return float(a[0, 0] * self.vy + (a[0, 1] + self.vx_mps) * self.r + e[0, 0] * delta_rad)

    def measure(self, t_s: float, steer_wheel_rad: float, torque_sum_nm: float) -> VehicleInputs:
        """The controller's inputs for the current state (noisy gyro, accelerometer and speed)."""
        p = self.params
        delta = steer_wheel_rad / p.steering_ratio
        n = self._rng.standard_normal(3)
        v, r = self.vx_mps, self.r
        tf2, tr2 = 0.5 * p.track_front_m, 0.5 * p.track_rear_m
        vyf = self.vy + r * p.lf_m
        c, s = math.cos(delta), math.sin(delta)
        ws = ((v - r * tf2) * c + vyf * s, (v + r * tf2) * c + vyf * s, v - r * tr2, v + r * tr2)
        return VehicleInputs(
            t_s=t_s,
            steer_wheel_rad=steer_wheel_rad,
            vx_mps=v + self.speed_noise_mps * float(n[0]),
            wheel_speeds_mps=ws,
            yaw_rate_rps=r + self.yaw_rate_noise_rps * float(n[1]),
            ax_mps2=0.0,
            ay_mps2=self.ay_true(delta) + self.ay_noise_mps2 * float(n[2]),
            torque_sum_nm=torque_sum_nm,
        )

    def step(self, t_rl_cmd: float, t_rr_cmd: float, steer_wheel_rad: float) -> None:
        """Advance one period: motor lag toward the command, then the ZOH state update."""
        self.t_rl += self._lag * (t_rl_cmd - self.t_rl)
        self.t_rr += self._lag * (t_rr_cmd - self.t_rr)
        delta = steer_wheel_rad / self.params.steering_ratio
        x = self._ad @ np.array([self.vy, self.r]) + self._bd * self.mz_nm + self._ed * delta
        self.vy, self.r = float(x[0]), float(x[1])


@dataclass(frozen=True)
class AllocationCase:
    """One recorded allocation problem (N m)."""

    mz_demand_nm: float
    tsum_nm: float
    t_last_nm: tuple[float, float]
    t_min_nm: tuple[float, float]
    t_max_nm: tuple[float, float]


def swd_stream(
    params: VehicleParams,
    controller: TorqueVectoringController,
    n_cycles: int = 10_000,
    vx_mps: float = 22.2,
    seed: int = 0,
    record: list[AllocationCase] | None = None,
    step_times_s: list[float] | None = None,
) -> list[ControllerOutput]:
    """Closed loop: repeated sine-with-dwell maneuvers on :class:`LinearVehicle`, ``n_cycles`` controller steps.

    Each repetition has a random amplitude (30..270 deg at the steering wheel, i.e. 0.4..3.4 x the 0.3 g angle at
    80 km/h) and a random driver torque (-600..1800 N m), then 1 s straight. ``record`` collects every allocation
    problem of ACTIVE cycles; ``step_times_s`` the wall time of every ``step``.
    """
    dt = controller.dt_s
    rng = np.random.default_rng(seed + 1)
    car = LinearVehicle(params, vx_mps, dt, seed=seed)
    outs: list[ControllerOutput] = []
    t_start = 0.0
    amp = math.radians(90.0)
    tsum = 300.0
    period = 0.75 / 0.7 + 0.5 + 0.25 / 0.7 + 1.0
    for k in range(n_cycles):
        t = k * dt
        if t - t_start >= period or k == 0:
            t_start = t
            amp = math.radians(float(rng.uniform(30.0, 270.0))) * (1.0 if rng.random() < 0.5 else -1.0)
            tsum = float(rng.uniform(-600.0, 1800.0))
        sw = sine_with_dwell(t - t_start, amp)
        inp = car.measure(t, sw, tsum)
        last = controller.last_command_nm
        t0 = time.perf_counter_ns()
        out = controller.step(inp)
        t1 = time.perf_counter_ns()
        if step_times_s is not None:
            step_times_s.append((t1 - t0) * 1e-9)
        st = out.status
        if record is not None and st.solver_status != 5:
            record.append(AllocationCase(st.mz_demand_nm, inp.torque_sum_nm, last, st.t_min_nm, st.t_max_nm))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
        outs.append(out)
    return outs


def _pct_us(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def bench_allocation(
    params: VehicleParams | None = None, config: ControllerConfig | None = None, n_cycles: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """OSQP vs the exact solver on the allocation problems of a 10,000-cycle sine-with-dwell stream.

    The problems are recorded from a closed-loop run, then replayed in order (so OSQP's warm start sees the real
    sequence). Figures (microseconds): ``osqp_solve_*`` = OSQP ``update(q, l, u)`` + ``solve()`` alone;
    ``osqp_allocate_*`` = the whole :meth:`TorqueAllocator.allocate` (problem build, NaN/box checks, update + solve,
    clipping); ``exact_solve_*`` / ``exact_allocate_*`` the same for the exact active-set solver. Also
    ``time_ratio_solve_p50`` (OSQP / exact), ``max_torque_diff_nm`` (OSQP vs exact, N m), ``max_iterations``,
    ``fallbacks``, ``problems``. The garbage collector is off while timing (``gc_disabled``).
    """
    p = params if params is not None else load_vehicle()
    cfg = config if config is not None else load_controller_config()
    ctl = TorqueVectoringController(p, cfg)
    cases: list[AllocationCase] = []
    swd_stream(p, ctl, n_cycles, seed=seed, record=cases)
    al = cfg.allocation
    oc = al.osqp
    weights = AllocationWeights(al.w_mz, al.w_tsum, al.w_dt)
    settings = OsqpSettings(eps_abs=oc.eps_abs, eps_rel=oc.eps_rel, max_iter=oc.max_iter,
                            check_termination=oc.check_termination, rho=oc.rho, adaptive_rho=True,
                            adaptive_rho_interval=oc.adaptive_rho_interval)
    osqp_alloc = TorqueAllocator(p, weights, settings, backend="osqp")
    osqp_raw = OsqpBoxQP(*osqp_alloc.hessian, settings)
    exact_alloc = TorqueAllocator(p, weights, backend="exact")
    t_solve: list[float] = []
    t_alloc: list[float] = []
    t_esolve: list[float] = []
    t_ealloc: list[float] = []
    diffs: list[float] = []
    max_it = 0
    fallbacks = 0
    ts = osqp_alloc.t_scale_nm
    perf = time.perf_counter_ns
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for cs in cases:
            args = (cs.mz_demand_nm, cs.tsum_nm, cs.t_last_nm, cs.t_min_nm, cs.t_max_nm)
            prob = osqp_alloc.scaled_problem(*args)
            t0 = perf()
            raw = osqp_raw.solve(prob[3], prob[4], prob[5], prob[6], prob[7], prob[8])
            t1 = perf()
            ro = osqp_alloc.allocate(*args)
            t2 = perf()
            ex = solve_box_qp_exact(*prob)
            t3 = perf()
            re = exact_alloc.allocate(*args)
            t4 = perf()
            t_solve.append((t1 - t0) * 1e-9)
            t_alloc.append((t2 - t1) * 1e-9)
            t_esolve.append((t3 - t2) * 1e-9)
            t_ealloc.append((t4 - t3) * 1e-9)
            max_it = max(max_it, ro.iterations, raw.iterations)
            fallbacks += int(ro.fallback)
            if not ro.fallback:
                diffs.append(max(abs(ro.t_rl_nm - re.t_rl_nm), abs(ro.t_rr_nm - re.t_rr_nm),
                                 abs(raw.x1 - ex.x1) * ts, abs(raw.x2 - ex.x2) * ts))
    finally:
        if gc_was:
            gc.enable()
    s50, s99 = _pct_us(t_solve)
    a50, a99 = _pct_us(t_alloc)
    e50, e99 = _pct_us(t_esolve)
    ea50, ea99 = _pct_us(t_ealloc)
    return {
        "problems": len(cases),
        "osqp_solve_p50_us": s50,
        "osqp_solve_p99_us": s99,
        "osqp_allocate_p50_us": a50,
        "osqp_allocate_p99_us": a99,
        "exact_solve_p50_us": e50,
        "exact_solve_p99_us": e99,
        "exact_allocate_p50_us": ea50,
        "exact_allocate_p99_us": ea99,
        "time_ratio_solve_p50": s50 / e50 if e50 > 0 else math.inf,
        "time_ratio_allocate_p50": a50 / ea50 if ea50 > 0 else math.inf,
        "max_torque_diff_nm": max(diffs) if diffs else 0.0,
        "max_iterations": max_it,
        "fallbacks": fallbacks,
        "gc_disabled": True,
    }


def bench_controller(
    params: VehicleParams | None = None, config: ControllerConfig | None = None, n_cycles: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """Whole-step timing over a 10,000-cycle sine-with-dwell closed loop.

    Returns ``step_p50_us``, ``step_p99_us``, ``step_max_us``, ``cycles``, ``active_cycles``, ``fallbacks``,
    ``max_abs_mz_nm`` and ``dt_s``.
    """
    p = params if params is not None else load_vehicle()
    cfg = config if config is not None else load_controller_config()
    ctl = TorqueVectoringController(p, cfg)
    times: list[float] = []
    swd_stream(p, ctl, 200, seed=seed + 7)   # warm-up (imports, caches)
    ctl.reset()
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        outs = swd_stream(p, ctl, n_cycles, seed=seed, step_times_s=times)
    finally:
        if gc_was:
            gc.enable()
    s50, s99 = _pct_us(times)
    return {
        "cycles": n_cycles,
        "dt_s": ctl.dt_s,
        "step_p50_us": s50,
        "step_p99_us": s99,
        "step_max_us": max(times) * 1e6,
        "active_cycles": sum(1 for o in outs if o.status.solver_status != 5),
        "fallbacks": ctl.fallback_count,
        "max_abs_mz_nm": max(abs(o.status.mz_achieved_nm) for o in outs),
        "gc_disabled": True,
    }


def run_all(quick: bool = False, n_cycles: int | None = None, seed: int = 0) -> dict[str, Any]:
    """Both benchmarks with the shipped vehicle and controller configuration (``quick``: 2,000 cycles, not 10,000)."""
    n = n_cycles if n_cycles is not None else (2_000 if quick else 10_000)
    p = load_vehicle()
    cfg = load_controller_config()
    return {
        "allocation": bench_allocation(p, cfg, n, seed),
        "controller": bench_controller(p, cfg, n, seed),
        "targets_us": {"allocation_p99": 100.0, "controller_step_p99": 300.0},
    }


if __name__ == "__main__":  # pragma: no cover - manual run
    import json

    print(json.dumps(run_all(), indent=2))
