"""``tvhil bench`` section "sweep": cases per second (and per core) of a small sweep, on the local pool and on Ray."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from tvhil.errors import TvhilError
from tvhil.lab.sweep.engine import run_sweep
from tvhil.lab.sweep.spec import SweepSpec, parse_spec


def bench_spec(n_cases: int = 40, duration_s: float = 10.0) -> SweepSpec:
    """A benchmark sweep: ``n_cases`` LQR runs (sine with dwell and step steer over speed and mu, sensor noise)."""
    speeds = [60.0, 80.0, 100.0, 120.0, 140.0]
    per = max(1, n_cases // (2 * len(speeds)))
    mus = [round(1.0 - 0.7 * k / max(per - 1, 1), 6) for k in range(per)] if per > 1 else [1.0]
    data = {
        "sweep": {"name": "bench", "seed": 1, "duration_s": duration_s},
        "axes": {"maneuver": ["sine-with-dwell", "step-steer"], "speed_kph": speeds, "mu": mus, "controller": "lqr"},
        "noise": {"yaw_rate_degps": 0.3, "ay_mps2": 0.15, "steer_wheel_deg": 0.2, "speed_kph": 0.3},
        "faults": {"dropout": 0.005},
    }
    return parse_spec(data, "<bench sweep>")


def benchmark(quick: bool = False, reps: int | None = None) -> dict[str, Any]:
    """Cases per second (and per core) of a small sweep of 10 s maneuvers on the local pool and, when Ray is
    installed, on a private Ray instance; also checks that both give the same table.

    The two run ``reps`` times each, interleaved (local, Ray, local, Ray, ...; default 2, 1 with ``quick``), and
    each keeps its best run (``*_wall_s_runs`` has them all): the machine's speed drifts between minutes, and one
    run of each made the Ray / local ratio swing 0.79-1.22 between bench runs of the same code."""
    spec = bench_spec(10 if quick else 40)
    reps = (1 if quick else 2) if reps is None else max(1, reps)
    out: dict[str, Any] = {"cases": spec.n_cases, "maneuver_s": spec.duration_s, "cores": os.cpu_count(), "reps": reps}
    try:
        import ray  # noqa: F401
        ray_missing = None
    except ImportError:
        ray_missing = "skipped: ray not installed (pip install 'tvhil[ray]')"
    with tempfile.TemporaryDirectory(prefix="tvhil-bench-sweep-") as tmp:
        runs: dict[str, list[Any]] = {"local": [], "ray": []}
        tables: dict[str, list[bytes]] = {"local": [], "ray": []}
        for k in range(reps):
            for name in ("local",) if ray_missing else ("local", "ray"):
                where = Path(tmp) / f"{name}-{k}"
                runs[name].append(run_sweep(spec, where, use_ray=name == "ray", plots=False, progress=False))
                tables[name].append((where / "results.csv").read_bytes())
        for name in ("local",) if ray_missing else ("local", "ray"):
            best = max(runs[name], key=lambda r: r.cases_per_s)
            out[f"{name}_startup_s"] = best.stats.startup_s
            out[f"{name}_wall_s"] = best.stats.run_s
            out[f"{name}_wall_s_runs"] = [r.stats.run_s for r in runs[name]]
            out[f"{name}_cases_per_s"] = best.cases_per_s
            out[f"{name}_cases_per_s_per_core"] = best.cases_per_s / max(best.stats.workers, 1)
        if ray_missing:
            out["ray"] = ray_missing
        else:
            out["ray_results_identical"] = len(set(tables["local"] + tables["ray"])) == 1
    out["target"] = "1,000 x 10 s maneuvers within 10 min on 2 cores (>= 0.83 cases/s/core)"
    return out


def run(quick: bool) -> dict[str, Any]:
    """``tvhil bench`` section "sweep" (see :func:`benchmark`; 40 cases twice, 10 once with ``quick``)."""
    try:
        return benchmark(quick)
    except TvhilError as exc:
        return {"skipped": str(exc)}
