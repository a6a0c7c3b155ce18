"""Run inside a private network namespace: a two-process ``tvhil demo`` over udp_multicast in lockstep; once frames
flow both ways (its CAN log holds a torque command of the controller: a log with only the car's frames can be the
car arming while the controller still starts, e.g. compiling its kernels in a fresh checkout), send argv[2] (SIGTERM, SIGINT or SIGKILL) to the demo process alone and record its
exit status, its children and whether they outlived it, and what is left in the TMPDIR it was given (argv[1] = out
dir).
Any child still alive after the demo exits is killed by its pid, so the test never leaves processes behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tvhil.can.codec import load_database

out = Path(sys.argv[1])
sig = getattr(signal, sys.argv[2])
tmp = out / "tmp"
tmp.mkdir()
log = out / "demo.log"
cmd = [sys.executable, "-m", "tvhil.cli", "demo", "constant", "--speed", "60", "--duration", "120", "--controller",
       "lqr", "--interface", "udp_multicast", "--channel", "239.74.0.11", "--lockstep", "--out", str(out / "car.csv"),
       "--summary-json", str(out / "demo.json"), "--log", str(log)]
demo = subprocess.Popen(cmd, env={**os.environ, "TMPDIR": str(tmp)}, stdout=open(out / "demo.out", "wb"),
                        stderr=open(out / "demo.err", "wb"))


def children_of(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.append(int(entry))
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


#: how a torque command of the controller starts in the candump log, after the time stamp and channel
COMMAND = f" {load_database().get_message_by_name('TVC_TORQUE_CMD').frame_id:03X}#"


def controller_answered() -> bool:
    """The log (written in blocks as the car runs) holds a torque command the car received."""
    try:
        return COMMAND in log.read_text(errors="replace")
    except OSError:  # not created yet
        return False


deadline = time.monotonic() + 120  # a bound for a broken run, not a pass condition
while not controller_answered() and demo.poll() is None and time.monotonic() < deadline:
    time.sleep(0.05)
children = children_of(demo.pid)
running = demo.poll() is None
demo.send_signal(sig)
rc = demo.wait(timeout=120)
if sig == signal.SIGKILL:  # nothing can wait for the children: they must notice (their stdin ends) and exit
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.05)
left_alive = [pid for pid in children if alive(pid)]
for pid in left_alive:
    os.kill(pid, signal.SIGKILL)
json.dump({"rc": rc, "running_when_signalled": running, "children": children, "alive": left_alive,
           "left_in_tmpdir": sorted(os.listdir(tmp))}, open(out / "result.json", "w"))
