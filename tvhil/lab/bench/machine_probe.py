"""What the machine itself allows (interpreter speed, CPU steal, timer wake-ups), measured beside every
benchmark figure. Design notes: docs/design/lab.md."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
import timeit
from pathlib import Path
from typing import Any

#: the reference workload of :func:`python_reference_us`
REFERENCE_STMT = "sum(range(1000))"


def python_reference_us(repeats: int = 7, number: int = 2000) -> float:
    """Best time of ``sum(range(1000))`` in this interpreter, microseconds (about 10 on a 4 GHz desktop core)."""
    best = min(timeit.repeat(REFERENCE_STMT, number=number, repeat=repeats))
    return best / number * 1e6


def cpu_times() -> tuple[int, int] | None:
    """(all CPU time, stolen CPU time) since boot in clock ticks, from ``/proc/stat``; None where not readable."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if fields[0] != "cpu" or len(fields) < 9:
        return None
    ticks = [int(x) for x in fields[1:]]
    # user nice system idle iowait irq softirq steal [guest guest_nice: already inside user/nice]
    return sum(ticks[:8]), ticks[7]


class StealMeter:
    """Stolen share of the CPU time between construction (or :meth:`restart`) and :meth:`percent`."""

    def __init__(self) -> None:
        self._t0 = cpu_times()

    def restart(self) -> None:
        """Measure from now."""
        self._t0 = cpu_times()

    def percent(self) -> float | None:
        """Stolen CPU time as a percentage of all CPU time since the start; None where ``/proc/stat`` is missing."""
        t1 = cpu_times()
        if self._t0 is None or t1 is None:
            return None
        total = t1[0] - self._t0[0]
        return 100.0 * (t1[1] - self._t0[1]) / total if total > 0 else 0.0


def timer_wakeup(n: int, period_s: float) -> dict[str, float]:
    """Sleep to ``n`` absolute deadlines ``period_s`` apart and measure how late each wake-up is, microseconds:
    p50, p99, p99.9, max, and how many are later than 0.5 / 1 / 5 ms and than one period (``over_period``: the
    misses a loop of this period would have on this machine if its own work took no time). Nothing else runs in
    this process."""
    late: list[float] = []
    t_next = time.perf_counter()
    for _ in range(n):
        t_next += period_s
        while True:
            left = t_next - time.perf_counter()
            if left <= 0.0:
                break
            time.sleep(left)
        late.append(time.perf_counter() - t_next)
    late.sort()

    def pct(q: float) -> float:
        return late[min(len(late) - 1, int(q * len(late)))] * 1e6

    return {
        "p50_us": pct(0.5), "p99_us": pct(0.99), "p999_us": pct(0.999), "max_us": late[-1] * 1e6, "n": float(n),
        "over_0_5ms": float(sum(x > 0.5e-3 for x in late)), "over_1ms": float(sum(x > 1e-3 for x in late)),
        "over_5ms": float(sum(x > 5e-3 for x in late)), "over_period": float(sum(x > period_s for x in late)),
    }


def loop_misses_over_floor(misses: float, cycles: float, bare_late: float, bare_n: float) -> float:
    """A real-time loop's deadline misses beyond what the machine itself imposes: ``misses`` (of ``cycles``
    periods) minus the bare process's wake-ups later than one period (``bare_late`` of ``bare_n``, same period and
    scheduling policy, :func:`timer_wakeup`'s ``over_period``) scaled to the loop's number of periods. ``<= 0``:
    the loop misses no more deadlines than a process doing nothing would. The one definition of the bench
    (``tvhil bench``, section ``realtime``) and the soak (``tests/soak/soak.py``)."""
    return misses - scaled_floor(bare_late, bare_n, cycles)


def scaled_floor(bare_late: float, bare_n: float, cycles: float) -> float:
    """The bare process's late wake-ups (``bare_late`` of ``bare_n``) scaled to a loop's ``cycles`` periods."""
    return bare_late * cycles / max(bare_n, 1.0)


def machine_summary() -> dict[str, Any]:
    """The interpreter reference time (see the design notes)."""
    return {"python_reference_us": python_reference_us(), "python_reference": REFERENCE_STMT}


def cpu_model() -> str:
    """The CPU model from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


#: the kernel's settings that decide a real-time loop's wake-ups (what :func:`realtime_settings` reads)
_RT_SETTINGS: dict[str, str] = {
    "cpuidle_driver": "/sys/devices/system/cpu/cpuidle/current_driver",
    "guest_halt_poll_ns": "/sys/module/haltpoll/parameters/guest_halt_poll_ns",
    "cpufreq_governor": "/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor",
    "sched_rt_runtime_us": "/proc/sys/kernel/sched_rt_runtime_us",
    "sched_rt_period_us": "/proc/sys/kernel/sched_rt_period_us",
}


def realtime_settings(paths: dict[str, str] | None = None) -> dict[str, str | None]:
    """The kernel's settings behind the real-time rows, as the files say them (None where a file is missing): the
    idle driver (``haltpoll`` in a KVM guest) and how long an idle vCPU polls before it halts
    (``guest_halt_poll_ns``: 0 halts at once, and waking a halted vCPU costs a VM exit), the CPU frequency governor,
    and the real-time throttling (``sched_rt_runtime_us`` equal to the period, or -1: none, so a spinning
    SCHED_FIFO process can starve the kernel's own work on its CPU)."""
    out: dict[str, str | None] = {}
    for key, path in (paths or _RT_SETTINGS).items():
        try:
            out[key] = Path(path).read_text().strip()
        except OSError:
            out[key] = None
    return out


def describe_realtime_settings(rt: dict[str, Any]) -> str:
    """One line of :func:`realtime_settings`' values, as the bench's header prints them."""
    def val(key: str) -> str:
        v = rt.get(key)
        return "-" if v is None else str(v)

    runtime, period = rt.get("sched_rt_runtime_us"), rt.get("sched_rt_period_us")
    throttling = "-" if runtime is None else "off" if runtime in ("-1", period) else f"{runtime} of {val('sched_rt_period_us')} us"
    return (f"idle driver {val('cpuidle_driver')}, guest_halt_poll_ns {val('guest_halt_poll_ns')}, "
            f"cpufreq governor {val('cpufreq_governor')}, real-time throttling {throttling}")


def machine_facts() -> dict[str, Any]:
    """What a run's figures were measured on: cores, CPU model, Python, platform, the load average now, and the
    kernel's real-time settings (:func:`realtime_settings`)."""
    return {"cpu_count": os.cpu_count(), "cpu_model": cpu_model(), "python": platform.python_version(),
            "platform": platform.platform(), "load_average": list(os.getloadavg()),
            "realtime_settings": realtime_settings()}


def main(argv: list[str]) -> int:
    """``python -m tvhil.lab.bench.machine_probe wakeup N PERIOD_S``: :func:`timer_wakeup` as one JSON line."""
    if argv[:1] == ["wakeup"] and len(argv) == 3:
        print(json.dumps(timer_wakeup(int(argv[1]), float(argv[2]))))
        return 0
    print("usage: python -m tvhil.lab.bench.machine_probe wakeup N PERIOD_S", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
