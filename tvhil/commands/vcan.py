"""`tvhil vcan up|down`: print (or with --run, run) the commands that create or delete a vcan interface.
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import os
import re
import shlex
import subprocess
from collections.abc import Callable, Sequence

from tvhil.errors import BusError

_IFNAME = re.compile(r"[A-Za-z0-9_.-]{1,15}")

Runner = Callable[[Sequence[str]], "subprocess.CompletedProcess[str]"]


def commands(action: str, channel: str) -> list[list[str]]:
    """The commands (without ``sudo``) that bring ``channel`` up or delete it."""
    if action == "up":
        return [["modprobe", "vcan"], ["ip", "link", "add", "dev", channel, "type", "vcan"],
                ["ip", "link", "set", "up", channel]]
    if action == "down":
        return [["ip", "link", "delete", "dev", channel]]
    raise ValueError(f"unknown action {action!r}")


def _channel(text: str) -> str:
    if not _IFNAME.fullmatch(text):
        raise argparse.ArgumentTypeError(f"invalid interface name {text!r} (1..15 of A-Z a-z 0-9 _ . -)")
    return text


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil vcan``."""
    parser.add_argument("action", choices=("up", "down"), help="create and bring up, or delete, the interface")
    parser.add_argument("--channel", type=_channel, default="vcan0", help="interface name (default vcan0)")
    parser.add_argument("--run", action="store_true", help="run the commands instead of printing them")
    parser.set_defaults(func=run)


def _default_runner(cmd: Sequence[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(cmd), capture_output=True, text=True, check=False)


def run(args: argparse.Namespace, runner: Runner = _default_runner) -> int:
    """Print the commands, or run them (stopping at the first failure, BusError one line)."""
    sudo = [] if os.geteuid() == 0 and args.run else ["sudo"]
    for cmd in commands(args.action, args.channel):
        full = [*sudo, *cmd]
        text = shlex.join(full)
        if not args.run:
            print(text)
            continue
        print(f"+ {text}", flush=True)
        try:
            done = runner(full)
        except OSError as exc:
            raise BusError(f"vcan {args.action}: `{text}` could not run: {exc.strerror or exc}") from None
        if done.returncode != 0:
            detail = " ".join((done.stderr or done.stdout or "").split()) or "no output"
            hint = ""
            if cmd[0] == "modprobe" or cmd[:3] == ["ip", "link", "add"]:  # what fails on a kernel without vcan
                from tvhil.can.transport import NO_KERNEL_CAN_HINT

                hint = f" (if this kernel has no vcan: {NO_KERNEL_CAN_HINT})"
            raise BusError(f"vcan {args.action}: `{text}` failed (exit {done.returncode}): {detail}{hint}")
    return 0
