"""Benchmarks of the closed loop over the bus (`tvhil bench` sections `link` and `realtime`).
Design notes: docs/design/lab.md."""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

#: the namespace set-up of ``tests/netns.py``: loopback up, multicast on, the multicast route on lo
NETNS_SETUP = ("ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && "
               "exec \"$@\"")
#: SCHED_FIFO priority of the real-time runs under ``chrt`` (below the kernel's threaded IRQs at 50)
RT_PRIORITY = 20

TARGETS = {
    "lockstep_two_processes_x_realtime": ">= 20 (100 Hz control, 1 kHz plant)",
    "realtime": "per period and policy: loop_misses_over_floor <= 0, round trip p99 <= one period",
}
#: the real-time cases: name, control period (s)
REALTIME_PERIODS = (("100hz", 0.01), ("1khz", 0.001))


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where unknown)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def netns_unavailable() -> str | None:
    """None when private network namespaces work here, else why not."""
    if os.name != "posix" or os.geteuid() != 0:
        return "needs root for unshare --net"
    if not shutil.which("unshare") or not shutil.which("ip"):
        return "unshare or ip (iproute2) not installed"
    probe = subprocess.run(["unshare", "--net", "sh", "-c", NETNS_SETUP, "sh", "true"], capture_output=True,
                           text=True, check=False)
    if probe.returncode != 0:
        return f"unshare --net failed: {probe.stderr.strip()}"
    return None


def fifo_unavailable() -> str | None:
    """None when ``chrt -f`` can run a process under SCHED_FIFO here, else why not."""
    if not shutil.which("chrt"):
        return "chrt (util-linux) not installed"
    probe = subprocess.run(["chrt", "-f", str(RT_PRIORITY), "true"], capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        return f"chrt -f failed: {probe.stderr.strip()}"
    return None


def in_netns(args: list[str], *, fifo: bool = False, timeout_s: float = 600.0) -> subprocess.CompletedProcess[str]:
    """Run ``args`` in a fresh loopback-only network namespace (under SCHED_FIFO with ``fifo``)."""
    cmd = (["chrt", "-f", str(RT_PRIORITY)] if fifo else []) + args
    return subprocess.run(["unshare", "--net", "sh", "-c", NETNS_SETUP, "sh", *cmd], capture_output=True, text=True,
                          timeout=timeout_s, check=False)


def tvhil_cmd(*args: str) -> list[str]:
    """The command line of ``tvhil ARGS`` with this interpreter."""
    return [sys.executable, "-m", "tvhil.cli", *args]


# ----------------------------------------------------------------------------------------------- lockstep
def lockstep_batch(duration_s: float, reps: int) -> dict[str, Any]:
    """The batch simulation (controller called directly, no bus, trace recorded): simulated s per wall s."""
    from tvhil.lab.batch import simulate
    from sim.scenario import Scenario
    from tvhil.control.factory import make_controller
    from tvhil.config.vehicle import load_vehicle

    p = load_vehicle()
    rates = []
    for _ in range(reps):
        sc = Scenario.from_options(p, "sine-with-dwell", 80.0, duration_s=duration_s)
        ctl = make_controller("lqr", p, mu=1.0)
        t0 = time.perf_counter()
        simulate(p, sc.maneuver, sc.speed_mps, ctl, sc.mu, sc.grade, sc.wind)
        rates.append(duration_s / (time.perf_counter() - t0))
    return {"x_realtime_best": max(rates), "x_realtime_median": statistics.median(rates), "runs": reps}


def lockstep_in_process(duration_s: float, reps: int) -> dict[str, Any]:
    """Both nodes in one process on the virtual bus (two threads), lockstep: the car's simulated s per wall s."""
    from tvhil.lab.link import run_in_process
    from sim.scenario import Scenario
    from tvhil.control.factory import make_controller
    from tvhil.config.vehicle import load_vehicle

    p = load_vehicle()
    rates, cpu, lat50 = [], [], []
    for _ in range(reps):
        sc = Scenario.from_options(p, "sine-with-dwell", 80.0, duration_s=duration_s)
        c0 = time.process_time()
        link = run_in_process(sc, make_controller("lqr", p, mu=1.0))
        cpu.append(time.process_time() - c0)
        s = link.vehicle.summary()
        rates.append(float(s["sim_s_per_wall_s"]))
        lat50.append(float(s["latency"]["p50_us"]))
    return {"x_realtime_best": max(rates), "x_realtime_median": statistics.median(rates),
            "cpu_s_per_sim_s_median": statistics.median(cpu) / duration_s,
            "round_trip_p50_us_median": statistics.median(lat50), "runs": reps}


def demo_two_processes(args: list[str], *, fifo: bool = False, timeout_s: float = 600.0) -> dict[str, Any]:
    """``tvhil demo ARGS --interface udp_multicast`` in a private namespace; the JSON summary (vehicle, controller)."""
    with tempfile.TemporaryDirectory(prefix="tvhil-bench-") as tmp:
        out = Path(tmp) / "summary.json"
        proc = in_netns(tvhil_cmd("demo", *args, "--interface", "udp_multicast", "--channel", "239.74.10.1",
                                  "--summary-json", str(out)), fifo=fifo, timeout_s=timeout_s)
        if proc.returncode != 0:
            raise RuntimeError(f"tvhil demo failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
        summary: dict[str, Any] = json.loads(out.read_text())
    return summary


def _node_cpu(summary: dict[str, Any]) -> dict[str, float]:
    """CPU figures of both processes: the car's run loop, the controller's run loop (whole process if older)."""
    v, c = summary["vehicle"], summary["controller"]
    wall = float(v["run_wall_s"])
    out = {"car_run_cpu_s": float(v["run_cpu_s"]), "car_cpu_pct": 100.0 * float(v["run_cpu_s"]) / wall}
    if "run_cpu_s" in c:
        out["controller_run_cpu_s"] = float(c["run_cpu_s"])
        out["controller_cpu_pct"] = 100.0 * float(c["run_cpu_s"]) / max(float(c["run_wall_s"]), 1e-9)
    else:  # process CPU including start-up, over the car's run
        out["controller_process_cpu_s"] = float(c["cpu_s"])
    return out


def cycle_breakdown(summary: dict[str, Any]) -> dict[str, Any]:
    """Where one lockstep cycle's wall time goes, us per cycle, from both nodes' ``cycle_breakdown_us`` (their own
    timers): the car's parts (sense, codec, transport, plant, telemetry, other) and its ``wait`` for the answer;
    the controller's busy parts per cycle (control, codec, transport, other: its waits are idle time); and
    ``bus_and_scheduling``: the car's wait less the controller's busy time, i.e. the frames' way through the kernel
    both ways and the processes' wake-ups (the controller's work after its command, which overlaps the car's plant,
    makes it an underestimate)."""
    car = dict(summary["vehicle"]["cycle_breakdown_us"])
    ctl = dict(summary["controller"]["cycle_breakdown_us"])
    busy = {k: float(ctl[k]) for k in ("control", "codec", "transport", "other")}
    out: dict[str, Any] = {"cycle": float(car.pop("cycle")), "car": car, "controller": busy,
                           "controller_busy": sum(busy.values())}
    if car.get("wait") is not None:
        out["bus_and_scheduling"] = float(car["wait"]) - out["controller_busy"]
    return out


def _median_tree(trees: list[dict[str, Any]]) -> dict[str, Any]:
    """Key by key median of equally shaped nested dicts of numbers (None where any is None)."""
    out: dict[str, Any] = {}
    for k, v in trees[0].items():
        if isinstance(v, dict):
            out[k] = _median_tree([t[k] for t in trees])
        else:
            vals = [t.get(k) for t in trees]
            nums = [float(x) for x in vals if x is not None]
            out[k] = statistics.median(nums) if len(nums) == len(vals) else None
    return out


def lockstep_two_processes(duration_s: float, reps: int, *, fifo: bool = False) -> dict[str, Any]:
    """Lockstep between two processes over udp_multicast: the car's simulated s per wall s (median and best) and
    the median breakdown of a cycle's time (:func:`cycle_breakdown`, ``breakdown_us``)."""
    rates, lat50, cpus, parts = [], [], [], []
    for _ in range(reps):
        s = demo_two_processes(["sine-with-dwell", "--duration", f"{duration_s:g}", "--lockstep"], fifo=fifo)
        v = s["vehicle"]
        rates.append(float(v["sim_s_per_wall_s"]))
        lat50.append(float(v["latency"]["p50_us"]))
        cpus.append(_node_cpu(s))
        parts.append(cycle_breakdown(s))
    return {"x_realtime_best": max(rates), "x_realtime_median": statistics.median(rates),
            "round_trip_p50_us_median": statistics.median(lat50),
            **{f"{k}_median": statistics.median(c[k] for c in cpus) for k in cpus[0]},
            "breakdown_us": _median_tree(parts), "runs": reps}


# ---------------------------------------------------------------------------------------------- real time
def realtime_two_processes(period_s: float, duration_s: float, *, fifo: bool = False) -> dict[str, Any]:
    """A real-time run between two processes: latency, misses, skipped periods and CPU from the node summaries."""
    s = demo_two_processes(["sine-with-dwell", "--duration", f"{duration_s:g}", "--realtime",
                            "--period", f"{period_s:g}"], fifo=fifo, timeout_s=duration_s * 3 + 120)
    v, c = s["vehicle"], s["controller"]
    lat = v["latency"]
    cycles = int(v["cycles"])
    misses = int(v["misses"])
    return {
        "cycles": cycles, "misses": misses, "misses_pct": 100.0 * misses / max(cycles, 1),
        # periods the car ran none of (it overran by more than half a period and its schedule moved on): not misses
        # of the answer, as a bare process's one late wake-up is one late wake-up however late
        "skipped_periods": int(v.get("skipped_periods", 0)),
        "round_trip_p50_us": lat["p50_us"], "round_trip_p99_us": lat["p99_us"], "round_trip_max_us": lat["max_us"],
        "answer_after_period_start_p50_us": v["answer_after_period_start"]["p50_us"],
        "answer_after_period_start_p99_us": v["answer_after_period_start"]["p99_us"],
        "fallback_events": int(v["fallback_events"]), "controller_degraded_events": int(c["degraded_events"]),
        "controller_step_p99_us": float(c["step_time"]["p99"]), **_node_cpu(s),
    }


def spin_us(us: float) -> None:
    """Busy-wait ``us`` microseconds (CPU work of a known length, for :func:`ping_pong`'s echo)."""
    end = time.perf_counter() + us * 1e-6
    while time.perf_counter() < end:
        pass


def ping_pong(channel: str, n: int, period_s: float, work_us: float = 0.0) -> dict[str, float]:
    """Round trip of one 8-byte frame to an echo process and back over udp_multicast through :class:`Port`,
    ``n`` times every ``period_s`` (call inside a private namespace). Microseconds. ``work_us``: the echo
    busy-waits that long before it answers (a bare pair doing a loop's work, :func:`realtime_case`).
    ``over_period``: of the ``periods`` after the warm-up, those whose round trip took longer than one period or
    whose answer was lost (the misses of such a pair)."""
    from tvhil.stats import percentiles
    from tvhil.can.transport import BusConfig, open_bus

    echo = subprocess.Popen([sys.executable, "-m", "tvhil.lab.bench.link", "echo", channel, f"{work_us:g}"],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert echo.stdout is not None
        echo.stdout.readline()  # "ready": its socket has joined the group
        port = open_bus(BusConfig("udp_multicast", channel))
        try:
            samples: list[float] = []
            lost = late = 0
            for k in range(n + 50):
                t0 = time.perf_counter()
                port.send(0x123, k.to_bytes(8, "little"))
                frame = port.recv(0.1)
                while frame is not None and frame.arbitration_id != 0x124:
                    frame = port.recv(0.1)
                dt = time.perf_counter() - t0
                if frame is None:
                    lost += 1
                    late += k >= 50
                elif k >= 50:  # warm-up
                    samples.append(dt)
                    late += dt > period_s
                left = period_s - (time.perf_counter() - t0)
                if left > 0:
                    time.sleep(left)
            port.send(0x7FF, b"")  # tells the echo process to stop
        finally:
            port.close()
        echo.wait(timeout=10)
    finally:
        if echo.poll() is None:
            echo.kill()
    pc = percentiles(samples, 1e6)
    return {"p50_us": pc["p50"], "p99_us": pc["p99"], "max_us": pc["max"], "n": float(len(samples)),
            "lost": float(lost), "periods": float(n), "over_period": float(late), "work_us": work_us}


def _echo(channel: str, work_us: float = 0.0) -> None:
    """Answer every 0x123 frame with 0x124 (same data), after ``work_us`` of busy-waiting, until a 0x7FF frame
    arrives."""
    from tvhil.can.transport import BusConfig, open_bus

    port = open_bus(BusConfig("udp_multicast", channel))
    print("ready", flush=True)
    try:
        while True:
            frame = port.recv(5.0)
            if frame is None or frame.arbitration_id == 0x7FF:
                return
            if frame.arbitration_id == 0x123:
                if work_us > 0:
                    spin_us(work_us)
                port.send(0x124, frame.data)
    finally:
        port.close()


def transport_round_trip(period_s: float, n: int, *, fifo: bool = False, work_us: float = 0.0) -> dict[str, float]:
    """:func:`ping_pong` run inside a private namespace (two processes: this module's ``pingpong`` and ``echo``)."""
    proc = in_netns([sys.executable, "-m", "tvhil.lab.bench.link", "pingpong", "239.74.10.2", str(n), f"{period_s:g}",
                     f"{work_us:g}"], fifo=fifo, timeout_s=n * period_s * 3 + 60)
    if proc.returncode != 0:
        raise RuntimeError(f"ping-pong failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    result: dict[str, float] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def timer_wakeup_baseline(period_s: float, n: int, *, fifo: bool = False) -> dict[str, float]:
    """The machine's floor for the real-time loops: how late a bare process wakes from a ``period_s`` periodic
    sleep (:func:`tvhil.lab.bench.machine_probe.timer_wakeup`), in a process of its own under the same policy, us."""
    cmd = (["chrt", "-f", str(RT_PRIORITY)] if fifo else []) + [
        sys.executable, "-m", "tvhil.lab.bench.machine_probe", "wakeup", str(n), f"{period_s:g}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=n * period_s * 3 + 60, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"timer wake-up probe failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    result: dict[str, float] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


# ------------------------------------------------------------------------------------------ bench sections
def bench_link_section(quick: bool) -> dict[str, Any]:
    """``tvhil bench`` section ``link``: lockstep simulated s per wall s, batch vs in process vs two processes."""
    duration = 5.0 if quick else 10.0
    reps = 2 if quick else 5
    out: dict[str, Any] = {"load_average_before": load_average(), "maneuver": f"sine-with-dwell {duration:g} s, lqr"}
    out["batch_no_bus"] = lockstep_batch(duration, reps)
    out["in_process_virtual_bus"] = lockstep_in_process(duration, reps)
    why = netns_unavailable()
    if why is None:
        out["two_processes_udp_multicast"] = lockstep_two_processes(duration, reps)
        fifo_why = fifo_unavailable()
        if fifo_why is None:
            out["two_processes_udp_multicast_sched_fifo"] = lockstep_two_processes(duration, reps, fifo=True)
        else:
            out["two_processes_udp_multicast_sched_fifo"] = {"skipped": fifo_why}
    else:
        out["two_processes_udp_multicast"] = {"skipped": why}
    out["load_average_after"] = load_average()
    out["target"] = f"two processes {TARGETS['lockstep_two_processes_x_realtime']}"
    return out


def realtime_case(period_s: float, duration_s: float, *, fifo: bool = False, ping_pong_n: int = 0) -> dict[str, Any]:
    """One real-time case against the machine's floor, both measured now under the same policy: a bare process
    sleeping to ``duration_s / period_s`` deadlines ``period_s`` apart (:func:`timer_wakeup_baseline`), right
    before :func:`realtime_two_processes` with the same period and duration; then, with ``ping_pong_n``, the bare
    transport's round trip at that period (:func:`transport_round_trip`), and ``work_matched_pair``: the same bare
    pair with the echo busy-waiting the loop's median work (``work_us``: the loop's round trip p50 less the bare
    one), over ``ping_pong_n`` periods, its round trips longer than a period counted as misses. The bare process
    runs before the loop, not beside it: beside it, it would count the wake-ups the demo's start-up (two interpreters
    importing numpy, cantools, OSQP on these cores) delays, a floor the loop itself never meets. Adds
    ``loop_misses_over_floor``, ``bare_late_scaled`` (the bare process's late wake-ups scaled to the loop's periods),
    ``round_trip_p99_over_period`` (p99 / period), the load averages and the CPU time stolen during each part; with
    the pair, ``work_matched_misses_scaled`` (its misses scaled to the loop's periods) and
    ``loop_misses_over_work_matched``: what the loop misses beyond a pair of bare processes doing as much work per
    period (the loop's own spread of work, where the issue's floor is the machine's wake-ups alone)."""
    from tvhil.lab.bench.machine_probe import StealMeter, loop_misses_over_floor, scaled_floor

    n = max(1, int(round(duration_s / period_s)))
    out: dict[str, Any] = {"period_s": period_s, "duration_s": duration_s, "load_average_before": load_average()}
    steal = StealMeter()
    bare = timer_wakeup_baseline(period_s, n, fifo=fifo)
    out["cpu_steal_pct_bare"] = steal.percent()
    steal.restart()
    loop = realtime_two_processes(period_s, duration_s, fifo=fifo)
    out["cpu_steal_pct_loop"] = steal.percent()
    out["load_average_after"] = load_average()
    out["loop"] = loop
    out["bare_wakeup"] = bare
    out["bare_late_wakeups"] = bare["over_period"]
    out["bare_late_scaled"] = scaled_floor(bare["over_period"], bare["n"], loop["cycles"])
    out["loop_misses"] = loop["misses"]
    out["loop_misses_over_floor"] = loop_misses_over_floor(loop["misses"], loop["cycles"], bare["over_period"],
                                                           bare["n"])
    out["round_trip_p99_us"] = loop["round_trip_p99_us"]
    out["round_trip_p99_over_period"] = loop["round_trip_p99_us"] * 1e-6 / period_s
    if ping_pong_n:
        bare_rt = transport_round_trip(period_s, ping_pong_n, fifo=fifo)
        out["transport_round_trip"] = bare_rt
        work_us = max(0.0, float(loop["round_trip_p50_us"]) - float(bare_rt["p50_us"]))
        pair = transport_round_trip(period_s, ping_pong_n, fifo=fifo, work_us=work_us)
        out["work_matched_pair"] = pair
        out["work_matched_misses_scaled"] = scaled_floor(pair["over_period"], pair["periods"], loop["cycles"])
        out["loop_misses_over_work_matched"] = loop["misses"] - out["work_matched_misses_scaled"]
    return out


def bench_realtime_section(quick: bool) -> dict[str, Any]:
    """``tvhil bench`` section ``realtime``: :func:`realtime_case` at 100 Hz and 1 kHz, under the normal scheduler
    and under SCHED_FIFO (60 s each, 3 s with ``quick``); keys ``{normal,sched_fifo}.loop_{100hz,1khz}``."""
    why = netns_unavailable()
    if why is not None:
        return {"skipped": why}
    duration = 3.0 if quick else 60.0
    out: dict[str, Any] = {"load_average_before": load_average()}
    variants = [("normal", False)]
    fifo_why = fifo_unavailable()
    if fifo_why is None:
        variants.append(("sched_fifo", True))
    else:
        out["sched_fifo"] = {"skipped": fifo_why}
    for name, fifo in variants:
        sec: dict[str, Any] = {}
        for label, period in REALTIME_PERIODS:
            pp_n = int(round((1.0 if quick else 5.0) / period))
            sec[f"loop_{label}"] = realtime_case(period, duration, fifo=fifo, ping_pong_n=pp_n)
        out[name] = sec
    out["load_average_after"] = load_average()
    out["target"] = TARGETS["realtime"]
    return out


def main(argv: list[str]) -> int:
    """``python -m tvhil.lab.bench.link pingpong CHANNEL N PERIOD_S [WORK_US]`` | ``echo CHANNEL [WORK_US]`` (inside a
    private namespace)."""
    if argv[:1] == ["echo"] and len(argv) in (2, 3):
        _echo(argv[1], float(argv[2]) if len(argv) == 3 else 0.0)
        return 0
    if argv[:1] == ["pingpong"] and len(argv) in (4, 5):
        print(json.dumps(ping_pong(argv[1], int(argv[2]), float(argv[3]), float(argv[4]) if len(argv) == 5 else 0.0)))
        return 0
    print("usage: python -m tvhil.lab.bench.link pingpong CHANNEL N PERIOD_S [WORK_US] | echo CHANNEL [WORK_US]",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
