"""Run inside a private network namespace: the car and the controller as two real processes over udp_multicast in
real time; kill -9 the controller mid-maneuver, restart it, and write both summaries as JSON (argv[1] = out dir)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from streamed import whole_rows  # tests/scripts/streamed.py: this script's folder is first on sys.path

out = Path(sys.argv[1])
bus = ["--interface", "udp_multicast", "--channel", "239.74.0.9", "--realtime"]
tvhil = [sys.executable, "-m", "tvhil.cli"]


def controller(tag: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(tvhil + ["run", *bus, "--summary-json", str(out / f"tvc_{tag}.json")],
                            stdout=subprocess.DEVNULL, stderr=open(out / f"tvc_{tag}.err", "wb"))


first = controller("a")
car = subprocess.Popen(tvhil + ["sim", "constant", "--speed", "80", "--duration", "9", *bus,
                                "--summary-json", str(out / "car.json"), "--out", str(out / "car.csv")],
                       stdout=subprocess.DEVNULL, stderr=open(out / "car.err", "wb"))
csv = out / "car.csv"


def wait_for_rows(n: int) -> int:
    """Wait until the car's --out CSV (streamed as it drives, a row per 1 ms plant step, from its arming on) holds
    ``n`` whole rows, or the car has exited, or 120 s (a bound for a broken run, not a pass condition): the car's
    time, not a fixed sleep, so a slow start-up (kernels compiling in a fresh checkout) cannot move the kill."""
    t_end = time.monotonic() + 120.0
    while time.monotonic() < t_end and car.poll() is None:
        got = whole_rows(csv)
        if got >= n:
            return got
        time.sleep(0.05)
    return -1


at_kill = wait_for_rows(1000)  # armed (the car drives only once a valid command came) and 1 s under control
os.kill(first.pid, signal.SIGKILL)
first.wait()
wait_for_rows(max(at_kill, 0) + 1000)  # 1 s of the car on its own: its inverters' fallback
second = controller("b")
car.wait(timeout=120)
second.send_signal(signal.SIGTERM)
second.wait(timeout=30)
json.dump({"car_rc": car.returncode, "tvc_b_rc": second.returncode, "rows_at_kill": at_kill}, open(out / "rc.json", "w"))
