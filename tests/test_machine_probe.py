"""The machine baselines printed beside the benchmark figures (tvhil/lab/bench/machine_probe.py): their shape and invariants,
never their values (those are the machine's)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tvhil.lab.bench.machine_probe import (
    StealMeter, cpu_times, describe_realtime_settings, loop_misses_over_floor, machine_facts, python_reference_us,
    realtime_settings, timer_wakeup,
)


def test_timer_wakeup_reports_lateness_percentiles_in_order() -> None:
    r = timer_wakeup(50, 0.001)
    assert r["n"] == 50
    # a sleep never returns early, and the percentiles are ordered
    assert 0.0 <= r["p50_us"] <= r["p99_us"] <= r["p999_us"] <= r["max_us"]
    assert r["over_5ms"] <= r["over_1ms"] <= r["over_0_5ms"] <= 50
    assert r["over_period"] == r["over_1ms"]  # later than one 1 ms period: the floor under a 1 kHz loop's misses


def test_steal_share_is_a_percentage_of_cpu_time() -> None:
    if cpu_times() is None:
        pytest.skip("no /proc/stat here")
    total, steal = cpu_times() or (0, 0)
    assert 0 <= steal <= total
    meter = StealMeter()
    sum(range(200_000))  # some CPU time passes
    pct = meter.percent()
    assert pct is not None and 0.0 <= pct <= 100.0


def test_python_reference_is_positive_and_the_probe_runs_as_a_command() -> None:
    assert python_reference_us(repeats=2, number=100) > 0.0
    out = subprocess.run([sys.executable, "-m", "tvhil.lab.bench.machine_probe", "wakeup", "20", "0.001"], capture_output=True,
                         text=True, check=True)
    assert json.loads(out.stdout)["n"] == 20
    bad = subprocess.run([sys.executable, "-m", "tvhil.lab.bench.machine_probe", "nonsense"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("usage:")


def test_loop_misses_over_floor_scales_the_bare_process_to_the_loops_periods() -> None:
    assert loop_misses_over_floor(5, 1000, 10.0, 2000.0) == 0.0  # 10 late in 2000 = 5 in the loop's 1000
    assert loop_misses_over_floor(6, 1000, 10.0, 2000.0) == 1.0
    assert loop_misses_over_floor(0, 500, 0.0, 0.0) == 0.0  # no bare wake-ups: no division by zero


def test_realtime_settings_read_each_file_and_none_where_missing(tmp_path: Path) -> None:
    """Each setting is its file's text, stripped; a missing file is None, not an error."""
    (tmp_path / "driver").write_text("haltpoll\n")
    (tmp_path / "runtime").write_text("1000000\n")
    (tmp_path / "period").write_text("1000000\n")
    rt = realtime_settings({"cpuidle_driver": str(tmp_path / "driver"), "guest_halt_poll_ns": str(tmp_path / "no"),
                            "sched_rt_runtime_us": str(tmp_path / "runtime"),
                            "sched_rt_period_us": str(tmp_path / "period")})
    assert rt == {"cpuidle_driver": "haltpoll", "guest_halt_poll_ns": None, "sched_rt_runtime_us": "1000000",
                  "sched_rt_period_us": "1000000"}
    assert describe_realtime_settings(rt) == ("idle driver haltpoll, guest_halt_poll_ns -, cpufreq governor -, "
                                              "real-time throttling off")
    assert "real-time throttling 950000 of 1000000 us" in describe_realtime_settings(
        {"sched_rt_runtime_us": "950000", "sched_rt_period_us": "1000000"})
    assert "real-time throttling off" in describe_realtime_settings({"sched_rt_runtime_us": "-1"})
    assert set(machine_facts()["realtime_settings"]) >= {"cpuidle_driver", "guest_halt_poll_ns", "sched_rt_runtime_us"}
