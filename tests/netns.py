"""Run commands inside a private network namespace holding only loopback, so udp_multicast never leaves the
machine (``unshare --net``; lo up with multicast and a 224.0.0.0/4 route). Needs root; tests skip otherwise."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec \"$@\""


def netns_available() -> str | None:
    """None when namespaces work here, else the reason they do not."""
    if os.geteuid() != 0:
        return "needs root for unshare --net"
    if not shutil.which("unshare") or not shutil.which("ip"):
        return "unshare or ip (iproute2) not installed"
    probe = subprocess.run(["unshare", "--net", "sh", "-c", SETUP, "sh", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"unshare --net failed: {probe.stderr.strip()}"
    return None


def require_netns() -> None:
    """Skip the calling test when private network namespaces are unavailable."""
    why = netns_available()
    if why is not None:
        pytest.skip(f"private network namespace unavailable: {why}")


def run_in_netns(args: list[str], timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    """Run ``args`` inside a fresh loopback-only namespace; returns the finished process."""
    return subprocess.run(
        ["unshare", "--net", "sh", "-c", SETUP, "sh", *args], capture_output=True, text=True, timeout=timeout_s
    )


def tvhil(*args: str) -> list[str]:
    """The command line that runs ``tvhil ARGS`` with this interpreter."""
    return [sys.executable, "-m", "tvhil.cli", *args]
