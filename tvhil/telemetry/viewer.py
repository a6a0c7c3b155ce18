"""The Rerun viewer as a process: is one listening, start one, merge recordings, take a screenshot."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

from tvhil.errors import TvhilError
from tvhil.telemetry.target import DEFAULT_HOST, DEFAULT_PORT


def port_open(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections on ``host:port`` (the viewer's gRPC server)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def rerun_cli() -> list[str]:
    """The command line of the Rerun CLI/viewer that ships with the installed rerun-sdk (same version): its binary
    itself (so a process started from it is the viewer, not a wrapper), else ``python -m rerun_cli``."""
    try:
        import rerun_cli as _cli

        exe = Path(_cli.__file__).with_name("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return [str(exe)]
    except ImportError:
        pass
    return [sys.executable, "-m", "rerun_cli"]


def relay_flag() -> str:
    """The Rerun CLI's flag for a gRPC relay without a viewer: ``--serve-relay`` from rerun 0.47 (which deprecates
    the old name), ``--serve-grpc`` before."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major, minor = (int(x) for x in version("rerun-sdk").split(".")[:2])
    except (PackageNotFoundError, ValueError):
        return "--serve-relay"
    return "--serve-relay" if (major, minor) >= (0, 47) else "--serve-grpc"


def spawn_viewer(port: int = DEFAULT_PORT, *, headless: bool = False, wait_s: float = 15.0,
                 started: list[subprocess.Popen[bytes]] | None = None) -> bool:
    """Start a local viewer listening on ``127.0.0.1:port`` unless one already does; True once it listens.

    The viewer runs detached (it outlives this process, like ``rerun`` started by hand); the process started, if
    any, is appended to ``started`` (so a caller such as the benchmark can stop it). ``headless`` starts Rerun's
    gRPC relay without a viewer (:func:`relay_flag`): it takes the stream as a viewer would, for benchmarks and
    machines without a display. (``--headless``, the viewer driven offscreen, needs a GPU render context: rerun
    0.47's panics on a software rasteriser.)
    """
    if port_open(DEFAULT_HOST, port):
        return True
    import shutil

    nice = [shutil.which("nice") or "nice", "-n", "10"] if shutil.which("nice") else []  # the loop comes first
    cmd = nice + rerun_cli() + ["--port", str(port), "--bind", DEFAULT_HOST]
    cmd += [relay_flag()] if headless else ["--hide-welcome-screen"]
    env = dict(os.environ, RERUN_APP_ONLY="true")
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, env=env)
    except OSError:
        return False
    _nice_autogroup(proc.pid, 10)
    if started is not None:
        started.append(proc)
    t_end = time.monotonic() + wait_s
    while time.monotonic() < t_end:
        if port_open(DEFAULT_HOST, port):
            return True
        time.sleep(0.1)
    return False


def _nice_autogroup(pid: int, niceness: int) -> None:
    """Lower the CPU weight of ``pid``'s session (Linux autogroup: with it on, the scheduler shares the CPU between
    sessions first, and a nice value only counts inside its own session; the viewer runs in a session of its own).
    Best effort."""
    try:
        Path(f"/proc/{pid}/autogroup").write_text(str(niceness))
    except OSError:
        pass


def merge_rrd(inputs: Sequence[Path], output: Path, timeout_s: float = 120.0) -> None:
    """``rerun rrd merge`` the recordings ``inputs`` into ``output`` (one recording when they share an id)."""
    existing = [str(p) for p in inputs if p.exists() and p.stat().st_size > 0]
    if not existing:
        raise TvhilError(f"{output}: nothing to merge (no recording was written)")
    proc = subprocess.run(rerun_cli() + ["rrd", "merge", "-o", str(output), *existing], capture_output=True,
                          text=True, timeout=timeout_s)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit status {proc.returncode}"
        raise TvhilError(f"rerun rrd merge into {output} failed: {tail}")


def screenshot(rrd: Path, png: Path, *, window_size: str = "1600x900", timeout_s: float = 300.0) -> None:
    """Open ``rrd`` in the real viewer and save a screenshot of the window.

    Without a ``DISPLAY`` it runs the viewer under ``xvfb-run`` (Debian's xvfb; mesa for the software renderer).
    """
    import shutil

    cmd = rerun_cli() + [str(rrd), "--screenshot-to", str(png), "--window-size", window_size]
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        xvfb = shutil.which("xvfb-run")
        if xvfb is None:
            raise TvhilError("no display and no xvfb-run (apt-get install xvfb mesa-vulkan-drivers libgl1-mesa-dri)")
        w, _, h = window_size.partition("x")
        cmd = [xvfb, "-a", "-s", f"-screen 0 {int(w) * 2}x{int(h) * 2}x24"] + cmd
    proc = subprocess.run(cmd,
                          capture_output=True, text=True, timeout=timeout_s, env=dict(os.environ, RERUN_APP_ONLY="true"))
    if proc.returncode != 0 or not png.exists():
        tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit status {proc.returncode}"
        raise TvhilError(f"viewer screenshot of {rrd} failed: {tail}")
