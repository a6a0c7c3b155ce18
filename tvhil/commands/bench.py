"""``tvhil bench [--quick] [--json FILE]``: every benchmark in one run, each figure beside its baseline.

Sections: the plant alone and a batch maneuver (simulated seconds per wall second), the controller step and the
allocation QP against the exact 2-variable solution, and the codec against cantools. Timing targets live here, not
in the tests.
"""

from __future__ import annotations

import argparse
import json
import platform
import os
import time
from pathlib import Path
from typing import Any, Callable


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil bench``."""
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run, figures noisier)")
    parser.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--only", default=None, metavar="SECTION", help="run one section: plant, controller, codec")
    parser.set_defaults(func=run)


def bench_plant(quick: bool) -> dict[str, Any]:
    """Plant alone (no recording) and a recorded 10 s sine with dwell at 1 kHz, simulated s per wall s."""
    from sim.batch import simulate
    from sim.plant import Environment, Plant
    from tvhil.params import load_vehicle

    p = load_vehicle()
    plant = Plant(p, 0.001)
    st = plant.initial_state(22.2)
    env = Environment()
    n = 3000 if quick else 20000
    t0 = time.perf_counter()
    for k in range(n):
        plant.step(st, 0.02 if k % 2000 < 1000 else -0.02, 300.0, 320.0, env)
    wall = time.perf_counter() - t0
    plant_rt = n * 0.001 / wall
    t0 = time.perf_counter()
    res = simulate(p, "sine-with-dwell", 80 / 3.6)
    sim_wall = time.perf_counter() - t0
    sim_s = res.maneuver.duration_s
    return {
        "plant_alone_x_realtime": plant_rt,
        "plant_step_us": wall / n * 1e6,
        "batch_sine_with_dwell_sim_s": sim_s,
        "batch_sine_with_dwell_wall_s": sim_wall,
        "batch_x_realtime": sim_s / sim_wall,
        "target": "plant alone >= 100x real time (issue 10); 10 s maneuver < 1 s (>= 10x, aim 50x) (issue 2)",
    }


def _controller_section(quick: bool) -> dict[str, Any]:
    from tvhil.control import bench as control_bench

    return control_bench.run_all(quick=quick)


def _codec_section(quick: bool) -> dict[str, Any]:
    from tvhil.codec import benchmark_codec

    return benchmark_codec(n=2000 if quick else 20000)


SECTIONS: dict[str, Callable[[bool], dict[str, Any]]] = {
    "plant": bench_plant,
    "controller": _controller_section,
    "codec": _codec_section,
}


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def run(args: argparse.Namespace) -> int:
    """Run the sections and print one table."""
    from tvhil.errors import UsageError

    names = list(SECTIONS) if args.only is None else [args.only]
    for n in names:
        if n not in SECTIONS:
            raise UsageError(f"unknown section {n!r}; known: {', '.join(SECTIONS)}")
    results: dict[str, Any] = {
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
    }
    for name in names:
        try:
            results[name] = SECTIONS[name](args.quick)
        except ImportError as exc:
            results[name] = {"skipped": f"not available: {exc}"}
        print(f"== {name}")
        for key, value in _flatten(results[name]):
            print(f"  {key:48s} {_fmt(value)}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return 0


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_flatten(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out
