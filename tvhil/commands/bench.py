"""``tvhil bench [--quick] [--json FILE]``: every benchmark in one run, each figure beside its baseline.

It prints a summary first (:mod:`tvhil.lab.bench.summary`: one row per target with the figure, its baseline from the
same run, the target and pass/fail), then every section's figures. Sections: the plant alone and a batch maneuver
(simulated seconds per wall second), the controller step and the allocation QP against the exact 2-variable
solution, the MPC, and the codec against cantools; the closed loop over the bus (``link``: lockstep simulated s per
wall s, batch vs one process vs two processes; ``realtime``: 100 Hz and 1 kHz between two processes under both
scheduling policies, against a bare process's late wake-ups; both in :mod:`tvhil.lab.bench.link`), telemetry, replay and
the sweep. Each section records the interpreter reference time measured right before it
(``python_reference_us``: the CPU-bound rows' baseline) and the CPU time stolen while it ran. ``--quick`` runs only
the summary's sections (:data:`tvhil.lab.bench.summary.QUICK_SECTIONS`) with shorter runs: under 2 minutes. Timing
targets live here and in the summary, not in the tests. ``--docs PAGE.md`` writes the summary and the key figures
into PAGE between its ``tvhil bench`` markers (:mod:`tvhil.lab.bench.docs_page`); with ``--from-json FILE`` it
renders an earlier run's JSON and runs nothing.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

from tvhil.commands.common import output_file, write_json


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil bench``."""
    parser.add_argument("--quick", action="store_true",
                        help="only the summary's sections, shorter runs (a smoke run under 2 minutes, figures noisier)")
    parser.add_argument("--json", type=output_file, default=None, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--only", default=None, metavar="SECTION", help="run one section: plant, controller, mpc, codec, link, realtime, telemetry, replay, sweep")
    parser.add_argument("--docs", type=Path, default=None, metavar="PAGE.md",
                        help="write the summary and the key figures into PAGE.md between its "
                             "'<!-- tvhil bench: begin -->' and '<!-- tvhil bench: end -->' lines (after the run)")
    parser.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                        help="with --docs: render FILE (an earlier tvhil bench --json) into the page; runs nothing")
    parser.set_defaults(func=run)


def bench_plant(quick: bool) -> dict[str, Any]:
    """Plant alone (the default Magic Formula car with wheel spin at 1 kHz, one kernel call per 10 ms control
    period as the simulated car makes them, no recording; best and median of repeated runs), the same with one
    call per step, and a recorded sine with dwell at 1 kHz (simulated s per wall s). The first call compiles the
    kernel (or loads numba's cache); it is timed apart as ``first_call_s``."""
    import numpy as np

    from dataclasses import replace

    from tvhil.lab.batch import simulate
    from sim.plant import Environment, Plant
    from tvhil.config.vehicle import TyreParams, load_vehicle

    p = load_vehicle()
    n_periods = 300 if quick else 2000
    env = Environment()
    plant = Plant(p, 0.001)
    t0 = time.perf_counter()
    plant.step(plant.initial_state(22.2), 0.0, 0.0, 0.0, env)
    first_call = time.perf_counter() - t0
    deltas = [np.full(10, 0.02), np.full(10, -0.02)]

    def timed_runs(pl: Plant) -> list[float]:
        walls = []
        for _ in range(3 if quick else 7):  # repeated: this machine's other load only slows a run down
            st = pl.initial_state(22.2)
            t0 = time.perf_counter()
            for k in range(n_periods):
                pl.run(st, deltas[(k // 100) % 2], 300.0, 320.0, env)
            walls.append(time.perf_counter() - t0)
        return walls

    walls = timed_runs(plant)
    linear = Plant(replace(p, tyre=TyreParams("linear")), 0.001)
    linear.step(linear.initial_state(22.2), 0.0, 0.0, 0.0, env)
    linear_wall = min(timed_runs(linear))
    n = 10 * n_periods
    wall = min(walls)
    plant_rt = n * 0.001 / wall
    st = plant.initial_state(22.2)
    n1 = n // 4
    t0 = time.perf_counter()
    for k in range(n1):
        plant.step(st, 0.02 if k % 2000 < 1000 else -0.02, 300.0, 320.0, env)
    per_step_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = simulate(p, "sine-with-dwell", 80 / 3.6)
    sim_wall = time.perf_counter() - t0
    sim_s = res.maneuver.duration_s
    return {
        "plant_alone_x_realtime": plant_rt,
        "plant_alone_x_realtime_median": n * 0.001 / sorted(walls)[len(walls) // 2],
        "plant_step_us": wall / n * 1e6,
        "plant_one_call_per_step_us": per_step_wall / n1 * 1e6,
        "linear_tyre_plant_x_realtime": n * 0.001 / linear_wall,
        "magic_formula_cost_over_linear": wall / linear_wall,
        "first_call_s": first_call,
        "tyre_model": p.tyre.model,
        "batch_sine_with_dwell_sim_s": sim_s,
        "batch_sine_with_dwell_wall_s": sim_wall,
        "batch_x_realtime": sim_s / sim_wall,
        "target": "plant alone >= 100x real time with the Magic Formula and wheel spin (issue 16); 10 s maneuver < 1 s",
    }


def _controller_section(quick: bool) -> dict[str, Any]:
    from tvhil.lab.bench import controller as control_bench

    return control_bench.run_all(quick=quick)


def _mpc_section(quick: bool) -> dict[str, Any]:
    """MPC update + solve vs N over the maneuver suite on the plant (the target) and the linear stress stream;
    ``quick``: N = 20 on the maneuver stream only (the summary's row), 2,000 cycles, one run."""
    from tvhil.lab.bench.mpc_stream import make_maneuver_stream
    from tvhil.lab.bench import mpc as bench_mpc

    if not quick:
        return bench_mpc.run_all(quick=False, maneuvers=make_maneuver_stream)
    from tvhil.control.config import load_controller_config
    from tvhil.config.vehicle import load_vehicle

    p, n = load_vehicle(), 2000
    return {"maneuvers": bench_mpc.bench_mpc(p, load_controller_config(), horizons=(20,), n_cycles=n, repeats=1,
                                             stream=make_maneuver_stream(p)), "cycles": n}


def _codec_section(quick: bool) -> dict[str, Any]:
    from tvhil.lab.bench.codec import benchmark_codec

    return benchmark_codec(n=2000 if quick else 20000)


def bench_telemetry(quick: bool) -> dict[str, Any]:
    """Telemetry cost on the control loop (issue 6): the in-process link (LQR, sine with dwell) with a NullSink,
    then Rerun saving to a temporary .rrd, streaming to a headless viewer spawned here (stopped afterwards), and
    connecting to a port where nothing listens. Figures per configuration: controller step time p99 and cycle
    p99 (the round-trip latency sensor frame out -> command in, which holds the controller's whole cycle
    including its logging), as the best of ``reps`` interleaved runs (this machine's other load only adds) and
    pooled over all of them (every cycle of every run: steadier on a shared machine), in lockstep (as fast as it
    goes: the harshest case for the logging) and, in the full run, in real time at 100 Hz; also the cost of one
    ``scalars`` call, the CPU time of Rerun's logging process, and the load average before and after. A
    RerunSink is built before the run (its constructor waits until its logging process is ready, as in every
    command), so the figures are the loop with the logging running. Target: p99 within +10 % of the NullSink's."""
    import copy
    import socket
    import subprocess
    import tempfile

    from tvhil.lab.link import run_in_process
    from sim.scenario import Scenario
    from tvhil.control.factory import make_controller
    from tvhil.config.vehicle import load_vehicle
    from tvhil.telemetry.sink import NullSink, TelemetrySink
    from tvhil.stats import percentiles
    from tvhil.telemetry.rerun_sink import RerunSink, RerunTarget, spawn_viewer

    p = load_vehicle()
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="tvhil-bench-"))
    with socket.socket() as s:  # a free local port: nothing listens there once closed
        s.bind(("127.0.0.1", 0))
        dead_port = s.getsockname()[1]
    viewer_port = 9877
    started: list[subprocess.Popen[bytes]] = []
    viewer = spawn_viewer(viewer_port, headless=True, started=started)

    def one(make: Callable[[], TelemetrySink], lockstep: bool, duration: float) -> dict[str, Any]:
        sc = Scenario.from_options(p, "sine-with-dwell", 80.0, duration_s=duration)
        sink = make()
        link = run_in_process(sc, make_controller("lqr", p, mu=1.0), sink=sink, lockstep=lockstep)
        t0 = time.perf_counter()
        sink.close()
        close_s = time.perf_counter() - t0
        st = percentiles(link.controller.report.step_time_us)
        lat = percentiles(link.vehicle.report.latency_s, 1e6)
        out: dict[str, Any] = {"step_p99_us": st["p99"], "cycle_p99_us": lat["p99"], "cycle_p50_us": lat["p50"],
                               "close_s": close_s, "steps": link.controller.report.step_time_us,
                               "cycles": link.vehicle.report.latency_s}
        summary = getattr(sink, "summary", None)
        if summary is not None:
            sm = summary()
            out.update(rows_sent=sm["rows_sent"], dropped=sm["dropped"], thread_busy_s=sm["thread_busy_s"],
                       longest_rerun_call_ms=sm["longest_rerun_call_ms"], logger_cpu_s=sm.get("logger_cpu_s"))
        return out

    def pooled(rs: list[dict[str, Any]], key: str, scale: float = 1.0) -> float:
        """p99 over every sample of every run (their histograms merged)."""
        merged = copy.deepcopy(rs[0][key])
        for r in rs[1:]:
            merged.merge(r[key])
        return float(percentiles(merged, scale)["p99"])

    configs: dict[str, Callable[[], TelemetrySink]] = {
        "null": NullSink,
        "rerun_save": lambda: RerunSink(RerunTarget("save", path=tmp / f"bench-{time.monotonic_ns()}.rrd")),
        "rerun_no_viewer": lambda: RerunSink(RerunTarget("connect", port=dead_port)),
    }
    if viewer:
        configs["rerun_headless_viewer"] = lambda: RerunSink(RerunTarget("connect", port=viewer_port))
    modes = [("lockstep", True, 2.0 if quick else 5.0, 2 if quick else 5)]
    if not quick:
        modes.append(("realtime", False, 3.0, 3))
    result: dict[str, Any] = {}
    try:
        for mode, lockstep, duration, reps in modes:
            runs: dict[str, list[dict[str, Any]]] = {k: [] for k in configs}
            for _ in range(reps):  # interleaved, so drifts of the machine hit every configuration alike
                for name, make in configs.items():
                    runs[name].append(one(make, lockstep, duration))
            base_cycle = min(r["cycle_p99_us"] for r in runs["null"])
            base_step = min(r["step_p99_us"] for r in runs["null"])
            base_cycle_pooled = pooled(runs["null"], "cycles", 1e6)
            base_step_pooled = pooled(runs["null"], "steps")
            section: dict[str, Any] = {}
            for name, rs in runs.items():
                row: dict[str, Any] = {
                    "step_p99_us": min(r["step_p99_us"] for r in rs),
                    "cycle_p99_us": min(r["cycle_p99_us"] for r in rs),
                    "cycle_p50_us": min(r["cycle_p50_us"] for r in rs),
                    "close_s_max": max(r["close_s"] for r in rs),
                }
                row["step_p99_vs_null_pct"] = (row["step_p99_us"] / base_step - 1.0) * 100.0
                row["cycle_p99_vs_null_pct"] = (row["cycle_p99_us"] / base_cycle - 1.0) * 100.0
                row["step_p99_pooled_us"] = pooled(rs, "steps")
                row["cycle_p99_pooled_us"] = pooled(rs, "cycles", 1e6)
                row["step_p99_pooled_vs_null_pct"] = (row["step_p99_pooled_us"] / base_step_pooled - 1.0) * 100.0
                row["cycle_p99_pooled_vs_null_pct"] = (row["cycle_p99_pooled_us"] / base_cycle_pooled - 1.0) * 100.0
                if "dropped" in rs[0]:
                    row["rows_sent"] = rs[0]["rows_sent"]
                    row["dropped"] = max(r["dropped"] for r in rs)
                    row["logging_thread_busy_s"] = min(r["thread_busy_s"] for r in rs)
                    row["longest_rerun_call_ms"] = max(r["longest_rerun_call_ms"] for r in rs)
                    if rs[0].get("logger_cpu_s") is not None:
                        row["logging_process_cpu_s"] = min(r["logger_cpu_s"] for r in rs)
                section[name] = row
            result[mode] = section
    finally:
        for proc in started:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    sink = RerunSink(RerunTarget("connect", port=dead_port), max_queue=None)
    values = {f"signal_{i}": float(i) for i in range(25)}
    n = 20000
    t0 = time.perf_counter()
    for k in range(n):
        sink.scalars("tvc", k * 0.01, values)
    result["scalars_call_25_signals_us"] = (time.perf_counter() - t0) / n * 1e6
    sink.close()
    result["headless_viewer"] = "spawned (and stopped)" if viewer else "could not be started (skipped)"
    result["load_avg_1m_before_after"] = f"{load_before[0]:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"
    result["target"] = "step and cycle p99 with Rerun on < +10 % vs NullSink; a missing viewer never blocks (issue 6)"
    return result


def _link_section(quick: bool) -> dict[str, Any]:
    """Lockstep over the bus (issue 10): simulated s per wall s, batch (no bus) vs one process vs two processes;
    ``quick``: two processes only (the summary's row), one 5 s run."""
    from tvhil.lab.bench import link as bench_link

    if not quick:
        return bench_link.bench_link_section(False)
    why = bench_link.netns_unavailable()
    return {"two_processes_udp_multicast": {"skipped": why} if why else bench_link.lockstep_two_processes(5.0, 1),
            "target": f"two processes {bench_link.TARGETS['lockstep_two_processes_x_realtime']}"}


def _realtime_section(quick: bool) -> dict[str, Any]:
    """Real-time loops at 100 Hz and 1 kHz between two processes under both policies, each against a bare
    process's late wake-ups (issue 20): latency, misses, CPU."""
    from tvhil.lab.bench.link import bench_realtime_section

    return bench_realtime_section(quick)


def _replay_section(quick: bool) -> dict[str, Any]:
    """Offline replay of the real 60 s RAV4 log, its decoding against cantools alone (issue 7), and ``tvhil replay``
    as a fresh process against the bare python-can + cantools loop, start-up included (issue 18)."""
    from tvhil.lab.bench.replay import replay_benchmark

    return replay_benchmark(quick=quick)


def _sweep_section(quick: bool) -> dict[str, Any]:
    """A 40-case sweep of 10 s maneuvers (10 with --quick): cases/s and cases/s/core, local pool and Ray."""
    from tvhil.lab.sweep.engine import bench_sweep_section

    return bench_sweep_section(quick)


SECTIONS: dict[str, Callable[[bool], dict[str, Any]]] = {
    "plant": bench_plant,
    "controller": _controller_section,
    "mpc": _mpc_section,
    "codec": _codec_section,
    "link": _link_section,
    "realtime": _realtime_section,
    "telemetry": bench_telemetry,
    "replay": _replay_section,
    "sweep": _sweep_section,
}


def _cpu_model() -> str:
    """The CPU model from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _render_from_json(args: argparse.Namespace) -> int:
    """``--from-json FILE --docs PAGE``: the page's bench block rendered from FILE; nothing is run."""
    import json

    from tvhil.errors import TvhilError, UsageError
    from tvhil.lab.bench import docs_page

    if args.docs is None:
        raise UsageError("--from-json needs --docs PAGE.md (the page to render the figures into)")
    given = [o for o, v in (("--quick", args.quick), ("--only", args.only), ("--json", args.json)) if v]
    if given:
        raise UsageError(f"--from-json runs nothing: {', '.join(given)} does not apply")
    try:
        results = json.loads(args.from_json.read_text())
    except OSError as exc:
        raise UsageError(f"--from-json {args.from_json}: cannot read: {exc.strerror}") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise TvhilError(f"--from-json {args.from_json}: not JSON ({exc})") from None
    docs_page.check_bench_results(results, str(args.from_json))
    docs_page.write_bench_block(args.docs, results)
    print(f"tvhil bench: {args.docs}: figures of {args.from_json} written between its markers", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """Run the sections (progress on stderr), then print the summary and every section's figures."""
    from tvhil.lab.bench.summary import QUICK_SECTIONS, format_summary, summary_rows
    from tvhil.errors import UsageError

    if args.from_json is not None:
        return _render_from_json(args)
    names = section_names(args.only, args.quick)
    for n in names:
        if n not in SECTIONS:
            raise UsageError(f"unknown section {n!r}; known: {', '.join(SECTIONS)}")
    if args.docs is not None:  # before any work: a page without its markers must not cost a whole run
        from tvhil.lab.bench import docs_page

        docs_page.replace_block(docs_page.read_page(args.docs), docs_page.BENCH, "", str(args.docs))
    from tvhil.lab.bench.machine_probe import StealMeter, machine_summary, python_reference_us

    started_utc = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    t_start = time.perf_counter()
    machine = {"cpu_count": os.cpu_count(), "cpu_model": _cpu_model(), "python": platform.python_version(),
               "platform": platform.platform(), "load_average": list(os.getloadavg()), **machine_summary()}
    sections: dict[str, Any] = {}
    for k, name in enumerate(names, 1):
        print(f"tvhil bench: {name} ({k}/{len(names)}) ...", file=sys.stderr, flush=True)
        reference_us = python_reference_us(repeats=5, number=1000)  # the CPU-bound rows' baseline, right before
        steal = StealMeter()
        t0 = time.perf_counter()
        try:
            sections[name] = SECTIONS[name](args.quick)
        except ImportError as exc:
            sections[name] = {"skipped": f"not available: {exc}"}
        if isinstance(sections[name], dict):
            sections[name]["python_reference_us"] = reference_us
            sections[name]["wall_s"] = time.perf_counter() - t0
            stolen = steal.percent()
            if stolen is not None:
                sections[name]["cpu_steal_pct"] = stolen  # the hypervisor's share while this section ran
    summary = summary_rows(sections)
    results: dict[str, Any] = {
        "machine": machine,
        "run": {"quick": args.quick, "sections": names, "quick_sections": list(QUICK_SECTIONS),
                "wall_s": time.perf_counter() - t_start, "started_utc": started_utc},
        "summary": summary, **sections,
    }
    m = machine
    print(f"== machine: {m['cpu_count']} x {m['cpu_model']}, Python {m['python']}, {m['platform']}, "
          f"load average {' '.join(f'{x:.2f}' for x in m['load_average'])}, "
          f"{m['python_reference']} {m['python_reference_us']:.1f} us (interpreter speed; ~10 us on a 4 GHz core); "
          f"{len(names)} sections in {results['run']['wall_s']:.0f} s{' (--quick)' if args.quick else ''}")
    print("== summary (figure, its baseline from this run, the target)")
    for line in format_summary(summary):
        print(line)
    for name in names:
        print(f"== {name}")
        for key, value in _flatten(sections[name]):
            print(f"  {key:48s} {_fmt(value)}")
    write_json(args.json, results)
    if args.docs is not None:  # after the JSON: a page that fails to be written loses no figure
        from tvhil.lab.bench import docs_page

        docs_page.write_bench_block(args.docs, results)
        print(f"tvhil bench: {args.docs}: figures written between its markers", file=sys.stderr)
    return 0


def section_names(only: str | None, quick: bool) -> list[str]:
    """The sections a run covers: ``only``, else the summary's with ``quick``, else all."""
    from tvhil.lab.bench.summary import QUICK_SECTIONS

    if only is not None:
        return [only]
    return list(QUICK_SECTIONS) if quick else list(SECTIONS)


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out.extend(_flatten(v, f"{prefix}{k}."))
        else:
            out.append((f"{prefix}{k}", v))
    return out
