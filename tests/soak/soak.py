"""Soak: real-time 100 Hz operation of the car and the controller as two processes over udp_multicast inside a
private network namespace, for 10 minutes by default. Not part of the default test run.

    sudo python tests/soak/soak.py [--minutes 10] [--out DIR]

Prints deadline misses (commands later than one period), round-trip latency percentiles and the memory growth
(VmRSS after the first 10 s to the end) of both processes; exits 1 when a target is missed (no miss, growth < 10 MB).
Beside them, what the machine allowed: the CPU time the hypervisor stole during the run (``/proc/stat``, sampled
every second; how many misses fell within a second of a second with more than 10 % stolen) and, before the run,
how late a bare process wakes from a 10 ms periodic sleep under the same policy (:mod:`tvhil.machine_probe`).
``--fifo`` runs both nodes under SCHED_FIFO (``chrt -f 20``), as a HIL bench on a shared machine would.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
from tvhil.machine_probe import cpu_times, timer_wakeup  # noqa: E402  (the repository's own, run as a script)
SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def rss_kb(pid: int) -> int:
    """Resident set size of ``pid``, kB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def inside(minutes: float, out: Path, fifo: bool) -> int:
    """The soak itself (runs inside the namespace; under SCHED_FIFO with ``fifo``, which the nodes inherit)."""
    wake = timer_wakeup(3000, 0.01)  # 30 s: the machine's floor under this policy
    bus = ["--interface", "udp_multicast", "--channel", "239.74.0.20", "--realtime"]
    exe = [sys.executable, "-m", "tvhil.cli"]
    tvc = subprocess.Popen(exe + ["run", *bus, "--summary-json", str(out / "tvc.json")], stdout=subprocess.DEVNULL)
    car = subprocess.Popen(exe + ["sim", "double-lane-change", "--duration", str(minutes * 60), "--record-every", "1000",
                                  *bus, "--summary-json", str(out / "car.json")], stdout=subprocess.DEVNULL)
    steal_s: list[tuple[float, float]] = []  # (monotonic time, % stolen in the second before it)
    last = cpu_times()

    def sample_steal() -> None:
        nonlocal last
        now = cpu_times()
        if now is not None and last is not None and now[0] > last[0]:
            steal_s.append((time.monotonic(), 100.0 * (now[1] - last[1]) / (now[0] - last[0])))
        last = now

    for _ in range(10):
        time.sleep(1.0)
        sample_steal()
    rss0 = {"car": rss_kb(car.pid), "tvc": rss_kb(tvc.pid)}
    samples = []
    k = 0
    while car.poll() is None:
        time.sleep(1.0)
        sample_steal()
        k += 1
        if k % 5 == 0 and car.poll() is None:
            samples.append({"t": time.monotonic(), "car": rss_kb(car.pid), "tvc": rss_kb(tvc.pid)})
    t_car_end = time.monotonic()
    rss1 = samples[-1] if samples else rss0
    tvc.send_signal(signal.SIGTERM)
    tvc.wait(timeout=30)
    c = json.loads((out / "car.json").read_text())
    t = json.loads((out / "tvc.json").read_text())
    growth = {k: (rss1[k] - rss0[k]) / 1024 for k in ("car", "tvc")}
    lat = c["latency"]
    # misses against stolen CPU: cycle k of the car ran at about t_end - run_wall_s + k * period (within ~1 s)
    t_start = t_car_end - float(c["run_wall_s"])
    stolen_seconds = [t for t, pct in steal_s if pct > 10.0]
    miss_times = [t_start + k * float(c["period_s"]) for k in c.get("missing_starts", [])]
    near = sum(1 for tm in miss_times if any(abs(tm - ts) <= 1.5 for ts in stolen_seconds))
    steal_pcts = [pct for t, pct in steal_s if t >= t_start]
    # what "near" would be by chance: the share of the run within 1.5 s of such a second (checked every 0.1 s)
    grid = [t_start + 0.1 * i for i in range(int(float(c["run_wall_s"]) * 10))]
    coverage = sum(1 for tg in grid if any(abs(tg - ts) <= 1.5 for ts in stolen_seconds)) / max(len(grid), 1)
    result = {
        "minutes": minutes, "cycles": c["cycles"], "deadline_misses": c["misses"], "fallback_events": c["fallback_events"],
        "latency_us": lat, "controller_step_us": t["step_time"], "rss_growth_mb": growth, "rss_start_mb": {k: v / 1024 for k, v in rss0.items()},
        "fifo": fifo, "timer_wakeup_10ms": wake, "cpu_steal_pct_mean": sum(steal_pcts) / max(len(steal_pcts), 1),
        "cpu_steal_pct_max_1s": max(steal_pcts, default=0.0), "seconds_over_10pct_steal": len(stolen_seconds),
        "miss_starts": len(miss_times), "miss_starts_near_steal": near, "near_steal_share_of_run": coverage,
        "steal_per_second": [(round(t - t_start, 2), round(pct, 2)) for t, pct in steal_s],
        "miss_start_times_s": [round(tm - t_start, 3) for tm in miss_times],
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    print(f"soak {minutes:g} min at 100 Hz, two processes over udp_multicast: {c['cycles']} cycles, "
          f"{c['misses']} deadline misses, {c['fallback_events']} fallbacks")
    print(f"round-trip latency p50 {lat['p50_us']:.0f} us, p99 {lat['p99_us']:.0f} us, max {lat['max_us']:.0f} us")
    print(f"memory growth: car {growth['car']:+.1f} MB, controller {growth['tvc']:+.1f} MB "
          f"(from {rss0['car'] / 1024:.0f} / {rss0['tvc'] / 1024:.0f} MB)")
    print(f"machine: {'SCHED_FIFO' if fifo else 'normal scheduler'}; bare 10 ms timer wake-up late by p50 "
          f"{wake['p50_us']:.0f} / p99 {wake['p99_us']:.0f} / max {wake['max_us']:.0f} us; CPU stolen by the "
          f"hypervisor {result['cpu_steal_pct_mean']:.1f} % (max {result['cpu_steal_pct_max_1s']:.0f} % in 1 s, "
          f"{len(stolen_seconds)} s over 10 %); {near} of {len(miss_times)} miss streaks within 1.5 s of such a second "
          f"(which cover {100 * coverage:.0f} % of the run)")
    ok = c["misses"] == 0 and max(growth.values()) < 10.0
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--fifo", action="store_true", help="run both nodes under SCHED_FIFO (chrt -f 20)")
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="tvhil-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    if a.inside:
        return inside(a.minutes, out, a.fifo)
    if os.geteuid() != 0:
        print("soak: needs root for a private network namespace (unshare --net)", file=sys.stderr)
        return 2
    cmd = ["unshare", "--net", "sh", "-c", f"{SETUP} && exec \"$@\"", "sh",
           *(["chrt", "-f", "20"] if a.fifo else []), sys.executable, __file__, "--inside",
           "--minutes", str(a.minutes), "--out", str(out), *(["--fifo"] if a.fifo else [])]
    return subprocess.call(cmd, cwd=REPO)


if __name__ == "__main__":
    raise SystemExit(main())
