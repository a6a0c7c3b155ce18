"""Soak: real-time 100 Hz operation of the car and the controller as two processes over udp_multicast inside a
private network namespace, for 10 minutes by default. Not part of the default test run.

    sudo python tests/soak/soak.py [--minutes 10] [--out DIR]

Prints deadline misses (commands later than one period), round-trip latency percentiles and the memory growth
(VmRSS after the first 10 s to the end) of both processes; exits 1 when a target is missed (no miss, growth < 10 MB).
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
SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def rss_kb(pid: int) -> int:
    """Resident set size of ``pid``, kB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def inside(minutes: float, out: Path) -> int:
    """The soak itself (runs inside the namespace)."""
    bus = ["--interface", "udp_multicast", "--channel", "239.74.0.20", "--realtime"]
    exe = [sys.executable, "-m", "tvhil.cli"]
    tvc = subprocess.Popen(exe + ["run", *bus, "--summary-json", str(out / "tvc.json")], stdout=subprocess.DEVNULL)
    car = subprocess.Popen(exe + ["sim", "double-lane-change", "--duration", str(minutes * 60), "--record-every", "1000",
                                  *bus, "--summary-json", str(out / "car.json")], stdout=subprocess.DEVNULL)
    time.sleep(10.0)
    rss0 = {"car": rss_kb(car.pid), "tvc": rss_kb(tvc.pid)}
    samples = []
    while car.poll() is None:
        time.sleep(5.0)
        if car.poll() is None:
            samples.append({"t": time.monotonic(), "car": rss_kb(car.pid), "tvc": rss_kb(tvc.pid)})
    rss1 = samples[-1] if samples else rss0
    tvc.send_signal(signal.SIGTERM)
    tvc.wait(timeout=30)
    c = json.loads((out / "car.json").read_text())
    t = json.loads((out / "tvc.json").read_text())
    growth = {k: (rss1[k] - rss0[k]) / 1024 for k in ("car", "tvc")}
    lat = c["latency"]
    result = {
        "minutes": minutes, "cycles": c["cycles"], "deadline_misses": c["misses"], "fallback_events": c["fallback_events"],
        "latency_us": lat, "controller_step_us": t["step_time"], "rss_growth_mb": growth, "rss_start_mb": {k: v / 1024 for k, v in rss0.items()},
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    print(f"soak {minutes:g} min at 100 Hz, two processes over udp_multicast: {c['cycles']} cycles, "
          f"{c['misses']} deadline misses, {c['fallback_events']} fallbacks")
    print(f"round-trip latency p50 {lat['p50_us']:.0f} us, p99 {lat['p99_us']:.0f} us, max {lat['max_us']:.0f} us")
    print(f"memory growth: car {growth['car']:+.1f} MB, controller {growth['tvc']:+.1f} MB "
          f"(from {rss0['car'] / 1024:.0f} / {rss0['tvc'] / 1024:.0f} MB)")
    ok = c["misses"] == 0 and max(growth.values()) < 10.0
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="tvhil-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    if a.inside:
        return inside(a.minutes, out)
    if os.geteuid() != 0:
        print("soak: needs root for a private network namespace (unshare --net)", file=sys.stderr)
        return 2
    cmd = ["unshare", "--net", "sh", "-c", f"{SETUP} && exec \"$@\"", "sh", sys.executable, __file__, "--inside",
           "--minutes", str(a.minutes), "--out", str(out)]
    return subprocess.call(cmd, cwd=REPO)


if __name__ == "__main__":
    raise SystemExit(main())
