"""The closed-loop benchmarks (``tvhil bench`` sections ``link`` and ``realtime``, :mod:`tvhil.lab.bench.link`): they run
and report their figures. No timing is asserted (targets are printed by ``tvhil bench``, not checked here)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from tvhil.lab.bench import link as bench_link
from tests.netns import require_netns
from tvhil.cli import main
from tvhil.config.vehicle import VehicleParams


def test_lockstep_batch_and_in_process_report_their_figures() -> None:
    batch = bench_link.lockstep_batch(0.5, 1)
    one = bench_link.lockstep_in_process(0.5, 1)
    for r in (batch, one):
        assert r["runs"] == 1 and math.isfinite(r["x_realtime_best"]) and r["x_realtime_best"] > 0
        assert r["x_realtime_median"] <= r["x_realtime_best"]
    assert one["round_trip_p50_us_median"] > 0 and one["cpu_s_per_sim_s_median"] > 0


@pytest.mark.netns
def test_two_process_figures_lockstep_realtime_and_transport() -> None:
    require_netns()
    lock = bench_link.lockstep_two_processes(0.5, 1)
    assert lock["x_realtime_best"] > 0 and lock["car_run_cpu_s_median"] > 0
    assert "controller_run_cpu_s_median" in lock  # the controller's summary carries its own run-loop CPU
    case = bench_link.realtime_case(0.001, 0.5)
    rt = case["loop"]
    assert case["bare_wakeup"]["n"] == rt["cycles"] == 500 and 0 <= rt["misses"] <= rt["cycles"]
    assert case["loop_misses_over_floor"] == rt["misses"] - case["bare_wakeup"]["over_period"]  # same periods
    assert case["round_trip_p99_us"] == rt["round_trip_p99_us"]
    assert 0 <= rt["misses_pct"] <= 100 and rt["round_trip_p99_us"] >= rt["round_trip_p50_us"] > 0
    for key in ("round_trip_max_us", "car_cpu_pct", "controller_cpu_pct", "controller_step_p99_us"):
        assert math.isfinite(rt[key])
    pp = bench_link.transport_round_trip(0.001, 100)
    assert pp["n"] == 100 and pp["lost"] == 0 and pp["p99_us"] >= pp["p50_us"] > 0
    assert pp["periods"] == 100 and 0 <= pp["over_period"] <= 100 and pp["work_us"] == 0
    # the echo busy-waits 300 us before each answer: no round trip can be shorter
    busy = bench_link.transport_round_trip(0.001, 100, work_us=300.0)
    assert busy["work_us"] == 300.0 and busy["n"] + busy["lost"] == 100
    assert busy["p50_us"] >= 300.0 and busy["p50_us"] > pp["p50_us"]


def test_link_section_without_namespaces_says_why(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bench_link, "netns_unavailable", lambda: "needs root for unshare --net")
    monkeypatch.setattr(bench_link, "lockstep_batch", lambda d, r: {"x_realtime_best": 1.0})
    monkeypatch.setattr(bench_link, "lockstep_in_process", lambda d, r: {"x_realtime_best": 1.0})
    out = bench_link.bench_link_section(quick=True)
    assert out["two_processes_udp_multicast"] == {"skipped": "needs root for unshare --net"}
    assert bench_link.bench_realtime_section(quick=True) == {"skipped": "needs root for unshare --net"}


def test_bench_command_runs_the_link_section_and_writes_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    batch, one = bench_link.lockstep_batch, bench_link.lockstep_in_process
    monkeypatch.setattr(bench_link, "netns_unavailable", lambda: "skipped in this test")
    monkeypatch.setattr(bench_link, "lockstep_batch", lambda d, r: batch(0.3, 1))  # short runs
    monkeypatch.setattr(bench_link, "lockstep_in_process", lambda d, r: one(0.3, 1))
    out = tmp_path / "bench.json"
    assert main(["bench", "--only", "link", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "== machine:" in text and "== link" in text and "in_process_virtual_bus.x_realtime_best" in text
    data = json.loads(out.read_text())
    assert data["machine"]["cpu_count"] >= 1 and len(data["machine"]["load_average"]) == 3
    assert data["link"]["two_processes_udp_multicast"] == {"skipped": "skipped in this test"}
    assert data["link"]["batch_no_bus"]["x_realtime_best"] > 0


def test_the_1khz_loop_runs_the_trigger_and_command_every_period(params: VehicleParams) -> None:
    """What the 1 kHz figures measure: VEH_IMU and TVC_TORQUE_CMD every 1 ms period, the other messages (and
    TVC_STATUS) at their 10 ms DBC cycle times, and the controller's freshness counted against that."""
    from tvhil.lab.link import run_in_process
    from sim.scenario import Scenario
    from tvhil.control.factory import make_controller

    sc = Scenario.from_options(params, "sine-with-dwell", 80.0, duration_s=0.5)
    link = run_in_process(sc, make_controller("lqr", params, dt_s=0.001, mu=1.0), period_s=0.001)
    v, c = link.vehicle.summary(), link.controller.summary()
    assert v["cycles"] == 500 and v["misses"] == 0 and v["fallback_events"] == 0
    armed = v["arming_cycles"]
    assert v["frames_sent"]["VEH_IMU"] == 500 + armed
    assert 50 <= v["frames_sent"]["VEH_STEERING"] <= 50 + armed
    assert c["frames_sent"]["TVC_TORQUE_CMD"] >= 500 and c["frames_sent"]["TVC_STATUS"] <= c["cycles"] // 10 + 1
    assert c["degraded_events"] == 0 and c["input_faults"] == {} and c["held_cycles"] == 0


def test_each_realtime_case_runs_a_bare_process_with_the_same_period_periods_and_policy(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The structure of the real-time section (the runs faked): 100 Hz and 1 kHz under both policies, each loop
    right after a bare process with its period, number of periods and policy; the floor scaled to the loop."""
    calls: list[tuple[str, float, float, bool]] = []

    def bare(period_s: float, n: int, *, fifo: bool = False) -> dict[str, float]:
        calls.append(("bare", period_s, n, fifo))
        return {"n": float(n), "over_period": 4.0, "p99_us": 50.0}

    def loop(period_s: float, duration_s: float, *, fifo: bool = False) -> dict[str, Any]:
        calls.append(("loop", period_s, duration_s, fifo))
        cycles = int(round(duration_s / period_s)) - 2  # a loop may end a cycle or two short of its duration
        return {"cycles": cycles, "misses": 3, "round_trip_p50_us": period_s * 0.4e6, "round_trip_p99_us": period_s * 0.5e6}

    def ping(period_s: float, n: int, *, fifo: bool = False, work_us: float = 0.0) -> dict[str, float]:
        calls.append(("ping" if work_us == 0 else f"pair {work_us:g}", period_s, n, fifo))
        return {"p50_us": 100.0, "p99_us": 100.0 + work_us, "n": float(n), "lost": 0.0, "periods": float(n),
                "over_period": 0.0 if work_us == 0 else 2.0, "work_us": work_us}

    monkeypatch.setattr(bench_link, "netns_unavailable", lambda: None)
    monkeypatch.setattr(bench_link, "fifo_unavailable", lambda: None)
    monkeypatch.setattr(bench_link, "timer_wakeup_baseline", bare)
    monkeypatch.setattr(bench_link, "realtime_two_processes", loop)
    monkeypatch.setattr(bench_link, "transport_round_trip", ping)
    out = bench_link.bench_realtime_section(quick=True)
    assert list(out["normal"]) == list(out["sched_fifo"]) == ["loop_100hz", "loop_1khz"]
    expected = []
    for fifo in (False, True):
        for period in (0.01, 0.001):
            n = int(round(3.0 / period))
            pp_n = round(1 / period)
            expected += [("bare", period, n, fifo), ("loop", period, 3.0, fifo), ("ping", period, pp_n, fifo),
                         (f"pair {period * 0.4e6 - 100.0:g}", period, pp_n, fifo)]  # the loop's p50 less the bare one
    assert calls == expected
    case = out["sched_fifo"]["loop_1khz"]
    assert case["bare_late_scaled"] == pytest.approx(4.0 * 2998 / 3000)
    assert case["loop_misses"] == 3 and case["loop_misses_over_floor"] == pytest.approx(3 - 4.0 * 2998 / 3000)
    assert case["round_trip_p99_over_period"] == pytest.approx(0.5) and case["transport_round_trip"]["p99_us"] == 100
    assert case["work_matched_pair"]["work_us"] == pytest.approx(300.0)  # 400 us p50 less the bare 100
    assert case["work_matched_misses_scaled"] == pytest.approx(2.0 * 2998 / 1000)  # 2 of 1000 periods, scaled
    assert case["loop_misses_over_work_matched"] == pytest.approx(3 - 2.0 * 2998 / 1000)
    for key in ("load_average_before", "load_average_after", "cpu_steal_pct_bare", "cpu_steal_pct_loop"):
        assert key in case
