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
time.sleep(3.0)  # the car arms within a few cycles (up to ~2 s of start-up on a slow machine), then drives under control
os.kill(first.pid, signal.SIGKILL)
first.wait()
time.sleep(1.0)
second = controller("b")
car.wait(timeout=120)
second.send_signal(signal.SIGTERM)
second.wait(timeout=30)
json.dump({"car_rc": car.returncode, "tvc_b_rc": second.returncode}, open(out / "rc.json", "w"))
