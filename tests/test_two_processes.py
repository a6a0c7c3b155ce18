"""The simulated car and the controller as two OS processes over python-can's udp_multicast interface, inside a
private network namespace (multicast never leaves the machine)."""

from __future__ import annotations

import json
from pathlib import Path

from tests.netns import require_netns, run_in_netns, tvhil
from tvhil.cli import main


def test_two_processes_lockstep_equals_one_process(tmp_path: Path) -> None:
    """Lockstep over udp_multicast between two processes gives the same trace, byte for byte, as the virtual bus
    in one process: only the bus arguments differ."""
    require_netns()
    two = tmp_path / "two.csv"
    summary = tmp_path / "two.json"
    proc = run_in_netns(tvhil(
        "demo", "step-steer", "--duration", "2", "--controller", "off", "--interface", "udp_multicast",
        "--channel", "239.74.0.2", "--out", str(two), "--summary-json", str(summary),
    ))
    assert proc.returncode == 0, proc.stderr
    one = tmp_path / "one.csv"
    assert main(["demo", "step-steer", "--duration", "2", "--controller", "off", "--out", str(one)]) == 0
    assert one.read_bytes() == two.read_bytes()
    s = json.loads(summary.read_text())
    v = s["vehicle"]
    assert v["misses"] == 0 and v["fallback_events"] == 0 and v["cycles"] == 200
    # each node receives exactly what the other sent (its own multicast echoes are not counted as received)
    assert v["frames_received"]["TVC_TORQUE_CMD"] <= s["controller"]["frames_sent"]["TVC_TORQUE_CMD"]
    # the car's first arming frames may go out before the controller process has joined the group
    sent_imu = v["frames_sent"]["VEH_IMU"]
    assert sent_imu - v["arming_cycles"] <= s["controller"]["frames_received"]["VEH_IMU"] <= sent_imu
    assert not any(name.startswith("VEH_") for name in v["frames_received"])
    assert not any(name.startswith("TVC_") for name in s["controller"]["frames_received"])


def test_two_processes_realtime_reports_latency(tmp_path: Path) -> None:
    """A real-time run at 100 Hz between two processes completes and reports its round-trip latency."""
    require_netns()
    summary = tmp_path / "rt.json"
    proc = run_in_netns(tvhil(
        "demo", "step-steer", "--duration", "2", "--controller", "off", "--interface", "udp_multicast",
        "--channel", "239.74.0.3", "--realtime", "--summary-json", str(summary),
    ))
    assert proc.returncode == 0, proc.stderr
    v = json.loads(summary.read_text())["vehicle"]
    assert v["cycles"] == 200
    lat = v["latency"]
    assert lat["n"] > 150 and 0 < lat["p50_us"] < 10_000
    ans = v["answer_after_period_start"]  # the deadline's slack: after the round trip, within the 10 ms period
    assert ans["n"] == lat["n"] and 0.99 * lat["p50_us"] <= ans["p50_us"] and ans["max_us"] <= 10_000 + 1_000
