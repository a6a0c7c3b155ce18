"""Run inside a private network namespace: car and controller as real processes (udp_multicast, real time), each
writing a CAN log; SIGTERM (or SIGINT) both mid-run and record what each reported (argv[1] = out dir,
argv[2] = signal name), and how many whole rows the car's --out CSV already held just before the signal (it streams
them as it runs; -1: no file yet)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from streamed import whole_rows  # tests/scripts/streamed.py: this script's folder is first on sys.path

out = Path(sys.argv[1])
sig = getattr(signal, sys.argv[2])
bus = ["--interface", "udp_multicast", "--channel", "239.74.0.10", "--realtime"]
tvhil = [sys.executable, "-m", "tvhil.cli"]
tvc = subprocess.Popen(tvhil + ["run", *bus, "--log", str(out / "tvc.asc"), "--summary-json", str(out / "tvc.json")],
                       stderr=open(out / "tvc.err", "wb"), stdout=subprocess.DEVNULL)
car = subprocess.Popen(tvhil + ["sim", "sine-with-dwell", *bus, "--log", str(out / "car.log"),
                                "--summary-json", str(out / "car.json"), "--out", str(out / "car.csv")],
                       stderr=open(out / "car.err", "wb"), stdout=subprocess.DEVNULL)
csv = out / "car.csv"


def rows() -> int:
    """Whole rows in the car's CSV so far (-1: no file yet)."""
    return whole_rows(csv)


# mid-run: once the car has driven 1 s of its 5 s maneuver (a loaded machine may take long to start both nodes; no
# fixed sleep), at most 120 s
t_end = time.monotonic() + 120.0
while rows() < 1000 and time.monotonic() < t_end and car.poll() is None:
    time.sleep(0.05)
streamed = rows()
try:
    car.send_signal(sig)
    car.wait(timeout=30)
    tvc.send_signal(sig)
    tvc.wait(timeout=30)
finally:  # neither node outlives this script, whatever happened
    for proc in (car, tvc):
        if proc.poll() is None:
            proc.kill()
            proc.wait()
json.dump({"car": car.returncode, "tvc": tvc.returncode}, open(out / "rc.json", "w"))
json.dump({"rows_before_signal": streamed}, open(out / "streamed.json", "w"))
