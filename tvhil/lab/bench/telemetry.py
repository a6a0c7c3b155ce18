"""``tvhil bench`` section "telemetry": what logging to Rerun costs the control loop, against a ``NullSink``."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Callable


def run(quick: bool) -> dict[str, Any]:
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
    from tvhil.telemetry.rerun_sink import RerunSink
    from tvhil.telemetry.target import RerunTarget
    from tvhil.telemetry.viewer import spawn_viewer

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
