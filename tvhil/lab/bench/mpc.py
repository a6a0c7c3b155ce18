"""Benchmark of the MPC controller (`tvhil bench --only mpc`): QP update + solve time and iterations vs horizon.
Design notes: docs/design/lab.md."""

from __future__ import annotations

import gc
import math
from typing import Any, Callable

import numpy as np

from tvhil.lab.bench.controller import swd_stream
from tvhil.control.config import ControllerConfig, load_controller_config
from tvhil.control.controller import TorqueVectoringController
from tvhil.control.mpc import MpcController
from tvhil.control.qp import SolverCode
from tvhil.config.vehicle import VehicleParams, load_vehicle
from tvhil.signals import ControllerOutput

#: drives a controller for ``n`` cycles, appending each ``step``'s wall time (s); deterministic after ``reset()``
Stream = Callable[[TorqueVectoringController, int, list[float]], list[ControllerOutput]]

#: issue 5: p99 of update + solve at N = 20 on the development machine
TARGET_P99_US_N20 = 1000.0


def _pct(a: list[float], scale: float = 1e6) -> tuple[float, float, float]:
    x = np.asarray(a) * scale
    return float(np.percentile(x, 50)), float(np.percentile(x, 99)), float(np.max(x))


def stress_stream(params: VehicleParams, seed: int = 0) -> Stream:
    """The stress stream (see the design notes) with ``seed``."""

    def run(ctl: TorqueVectoringController, n: int, step_times_s: list[float]) -> list[ControllerOutput]:
        return swd_stream(params, ctl, n, seed=seed, step_times_s=step_times_s)

    return run


def bench_horizon(
    params: VehicleParams, config: ControllerConfig, horizon: int, n_cycles: int = 10_000, seed: int = 0,
    repeats: int = 3, stream: Stream | None = None,
) -> dict[str, Any]:
    """Timing and iteration figures of one horizon over ``n_cycles`` of ``stream`` (default: the stress stream of
    ``seed``; see the design notes).

    The stream is replayed ``repeats`` times after a :meth:`MpcController.reset` (which makes the solver's iterates
    repeat bit for bit, checked: ``deterministic``). ``*_p50/p99_us`` are over the cycles of the first run;
    ``*_best_p50/p99_us`` over the per-cycle minimum of the runs: the same problems solved the same way, so the
    minimum removes only what the machine's other load added (preemption), not work of the controller.
    """
    ctl = MpcController(params, config, horizon=horizon)
    run = stream if stream is not None else stress_stream(params, seed)
    swd_stream(params, ctl, 200, seed=seed + 7)   # warm-up (imports, caches)
    runs: list[dict[str, list[float]]] = []
    iters_ref: list[int] | None = None
    deterministic = True
    refac = 0
    fallbacks = 0
    codes: list[int] = []
    for _ in range(max(1, repeats)):
        ctl.reset()
        step: list[float] = []
        gc_was = gc.isenabled()
        gc.collect()
        gc.disable()
        try:
            outs = run(ctl, n_cycles, step)
        finally:
            if gc_was:
                gc.enable()
        mpc_ran = [o.status.solver_status != SolverCode.NOT_RUN for o in outs]
        ran_outs = [o for o, r in zip(outs, mpc_ran) if r]
        ran = [o.status for o in ran_outs]
        iters = [s.solver_iterations for s in ran]
        if iters_ref is None:
            iters_ref = iters
            demand = _demand(ran_outs)
            refac = sum(int(s.extra.get("mpc_kkt_refactored", 0.0)) for s in ran)
            codes = [s.solver_status for s in ran]
            fallbacks = ctl.fallback_count
        elif iters != iters_ref:
            deterministic = False
        runs.append({
            "solve": [s.solve_time_s for s in ran],
            "build": [s.extra["mpc_build_time_s"] for s in ran],
            "step": [t for t, r in zip(step, mpc_ran) if r],
        })
    assert iters_ref is not None
    first = runs[0]
    best = {k: np.min(np.asarray([r[k] for r in runs]), axis=0).tolist() for k in first} if deterministic else first
    out: dict[str, Any] = {"horizon": horizon, "horizon_s": horizon * ctl.dt_s}
    qp = ctl.qp
    out.update(n=qp.n, m=qp.m, nnz_p=int(len(qp.px)), nnz_a=int(len(qp.ax)), solves=len(iters_ref), repeats=len(runs),
               deterministic=deterministic)
    for key, name in (("solve", "qp_update_solve"), ("build", "qp_build"), ("step", "controller_step")):
        p50, p99, mx = _pct(first[key])
        b50, b99, _ = _pct(best[key])
        out[f"{name}_p50_us"] = p50
        out[f"{name}_p99_us"] = p99
        out[f"{name}_max_us"] = mx
        out[f"{name}_best_p50_us"] = b50
        out[f"{name}_best_p99_us"] = b99
    it = np.asarray(iters_ref, dtype=np.float64)
    fit = np.linalg.lstsq(np.vstack([np.ones_like(it), it]).T, np.asarray(best["solve"]) * 1e6, rcond=None)[0]
    out.update(
        iterations_p50=float(np.percentile(it, 50)),
        iterations_p99=float(np.percentile(it, 99)),
        iterations_max=int(it.max()) if len(it) else 0,
        us_fixed=float(fit[0]),
        us_per_iteration=float(fit[1]),
        fallbacks=fallbacks,
        not_solved_codes=sorted({int(c) for c in codes if c not in (SolverCode.SOLVED, SolverCode.SOLVED_INACCURATE)}),
        refactorisations=refac,
        gc_disabled=True,
        **demand,
    )
    return out


def _demand(ran: list[ControllerOutput]) -> dict[str, float]:
    """What the stream asks of the controller (see the design notes), from the outputs of the MPC cycles."""
    if not ran:
        return {}
    it = np.asarray([o.status.solver_iterations for o in ran], dtype=np.float64)
    bound = np.asarray([min(o.status.t_max_nm[0] - o.torque_rl_nm, o.torque_rl_nm - o.status.t_min_nm[0],
                            o.status.t_max_nm[1] - o.torque_rr_nm, o.torque_rr_nm - o.status.t_min_nm[1]) < 1.0
                        for o in ran])
    slack = np.asarray([o.status.extra.get("mpc_slack_max_mps", 0.0) > 1e-3 for o in ran])
    r_err = np.abs(np.asarray([o.status.extra.get("r_err_rps", 0.0) for o in ran]))
    hard = it >= np.percentile(it, 99)
    return {
        "bound_active_share": float(bound.mean()),
        "slack_active_share": float(slack.mean()),
        "r_err_p99_degps": math.degrees(float(np.percentile(r_err, 99))),
        "bound_active_share_at_p99_iterations": float(bound[hard].mean()),
        "slack_active_share_at_p99_iterations": float(slack[hard].mean()),
    }


def bench_mpc(
    params: VehicleParams | None = None, config: ControllerConfig | None = None,
    horizons: tuple[int, ...] = (10, 20, 40), n_cycles: int = 10_000, seed: int = 0, repeats: int = 3,
    stream: Stream | None = None,
) -> dict[str, Any]:
    """:func:`bench_horizon` for each horizon over one stream (default: the stress stream), plus how the update +
    solve time grows with N (ratios of the per-cycle-best p50/p99 and of the per-iteration cost to the first
    horizon) and the target check at N = 20 (on the first run's p99 and on the per-cycle best)."""
    p = params if params is not None else load_vehicle()
    cfg = config if config is not None else load_controller_config()
    out: dict[str, Any] = {}
    for n in horizons:
        out[f"N{n}"] = bench_horizon(p, cfg, n, n_cycles, seed, repeats, stream)
    first = out[f"N{horizons[0]}"]
    growth: dict[str, float] = {}
    for n in horizons[1:]:
        r = out[f"N{n}"]
        growth[f"N{n}_over_N{horizons[0]}_p50"] = r["qp_update_solve_best_p50_us"] / first["qp_update_solve_best_p50_us"]
        growth[f"N{n}_over_N{horizons[0]}_p99"] = r["qp_update_solve_best_p99_us"] / first["qp_update_solve_best_p99_us"]
        growth[f"N{n}_over_N{horizons[0]}_us_per_iteration"] = r["us_per_iteration"] / first["us_per_iteration"]
    out["growth"] = growth
    if "N20" in out:
        out["target_p99_us_N20"] = TARGET_P99_US_N20
        out["target_met_N20"] = bool(out["N20"]["qp_update_solve_p99_us"] <= TARGET_P99_US_N20)
        out["target_met_N20_best"] = bool(out["N20"]["qp_update_solve_best_p99_us"] <= TARGET_P99_US_N20)
    return out


def run_all(
    quick: bool = False, n_cycles: int | None = None, seed: int = 0,
    maneuvers: Callable[[VehicleParams], Stream] | None = None,
) -> dict[str, Any]:
    """The MPC benchmark with the shipped vehicle and configuration (``quick``: 2,000 cycles, 1 run; else 10,000
    cycles, 3 runs): ``{"maneuvers": ..., "stress": ...}``, each :func:`bench_mpc`'s figures. ``maneuvers`` makes
    the maneuver stream for a vehicle (``tvhil bench`` passes :func:`tvhil.lab.bench.mpc_stream.make_maneuver_stream`); without it
    only the stress stream runs."""
    n = n_cycles if n_cycles is not None else (2_000 if quick else 10_000)
    params, config = load_vehicle(), load_controller_config()
    reps = 1 if quick else 3
    out: dict[str, Any] = {}
    if maneuvers is not None:
        out["maneuvers"] = bench_mpc(params, config, n_cycles=n, seed=seed, repeats=reps, stream=maneuvers(params))
    out["stress"] = bench_mpc(params, config, n_cycles=n, seed=seed, repeats=reps)
    out["cycles"] = n
    return out


if __name__ == "__main__":  # pragma: no cover - manual run
    import json

    print(json.dumps(run_all(), indent=2, default=lambda o: o if not isinstance(o, float) or math.isfinite(o) else str(o)))
