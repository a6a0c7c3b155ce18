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


def benchmark(quick: bool = False) -> dict[str, Any]:
    """Cases per second (and per core) of a small sweep of 10 s maneuvers on the local pool and, when Ray is
    installed, on a private Ray instance; also checks that both give the same table."""
    spec = bench_spec(10 if quick else 40)
    out: dict[str, Any] = {"cases": spec.n_cases, "maneuver_s": spec.duration_s, "cores": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="tvhil-bench-sweep-") as tmp:
        local = run_sweep(spec, Path(tmp) / "local", plots=False, progress=False)
        out["local_startup_s"] = local.stats.startup_s
        out["local_wall_s"] = local.stats.run_s
        out["local_cases_per_s"] = local.cases_per_s
        out["local_cases_per_s_per_core"] = local.cases_per_s / max(local.stats.workers, 1)
        try:
            import ray  # noqa: F401
        except ImportError:
            out["ray"] = "skipped: ray not installed (pip install 'tvhil[ray]')"
        else:
            rr = run_sweep(spec, Path(tmp) / "ray", use_ray=True, plots=False, progress=False)
            out["ray_startup_s"] = rr.stats.startup_s
            out["ray_wall_s"] = rr.stats.run_s
            out["ray_cases_per_s"] = rr.cases_per_s
            out["ray_cases_per_s_per_core"] = rr.cases_per_s / max(rr.stats.workers, 1)
            same = (Path(tmp) / "local" / "results.csv").read_bytes() == (Path(tmp) / "ray" / "results.csv").read_bytes()
            out["ray_results_identical"] = same
    out["target"] = "1,000 x 10 s maneuvers within 10 min on 2 cores (>= 0.83 cases/s/core)"
    return out


def run(quick: bool) -> dict[str, Any]:
    """``tvhil bench`` section "sweep" (see :func:`benchmark`; 40 cases, 10 with ``quick``)."""
    try:
        return benchmark(quick)
    except TvhilError as exc:
        return {"skipped": str(exc)}
