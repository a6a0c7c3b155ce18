"""The ``--rerun`` option: where a run's telemetry goes (parsed without importing Rerun)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 9876
MODES = ("off", "spawn", "connect", "save")


@dataclass(frozen=True)
class RerunTarget:
    """Where a run's telemetry goes (the parsed ``--rerun`` option)."""

    mode: str = "off"
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    path: Path | None = None

    @property
    def enabled(self) -> bool:
        """Anything but ``off``."""
        return self.mode != "off"

    @property
    def url(self) -> str:
        """The viewer's gRPC URL (spawn and connect)."""
        return f"rerun+http://{self.host}:{self.port}/proxy"

    def __str__(self) -> str:
        if self.mode == "save":
            return f"save={self.path}"
        if self.mode == "connect":
            return f"connect={self.host}:{self.port}"
        if self.mode == "spawn":
            return "spawn" if self.port == DEFAULT_PORT else f"spawn={self.port}"
        return "off"


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise ValueError(f"not a port number: {text!r}") from None
    if not 0 < port < 65536:
        raise ValueError(f"port must lie in 1..65535, got {port}")
    return port


def parse_rerun_target(text: str) -> RerunTarget:
    """``spawn[=PORT] | connect[=HOST:PORT | =PORT | =rerun+http://HOST:PORT/proxy] | save=FILE.rrd | off``.

    Raises:
        ValueError: with a message naming what is wrong.
    """
    mode, sep, arg = text.strip().partition("=")
    mode = mode.lower()
    if mode not in MODES:
        raise ValueError(f"--rerun must be one of spawn[=PORT], connect[=HOST:PORT], save=FILE.rrd, off; got {text!r}")
    if mode == "off":
        if sep:
            raise ValueError("--rerun off takes no value")
        return RerunTarget()
    if mode == "save":
        if not arg:
            raise ValueError("--rerun save needs a file: save=FILE.rrd")
        path = Path(arg)
        if path.suffix.lower() != ".rrd":
            raise ValueError(f"--rerun save=FILE must end in .rrd, got {arg!r}")
        return RerunTarget("save", path=path)
    if mode == "spawn":
        return RerunTarget("spawn", port=_port(arg) if arg else DEFAULT_PORT)
    # connect
    if not arg:
        return RerunTarget("connect")
    rest = arg
    for scheme in ("rerun+https://", "rerun+http://", "rerun://"):
        if rest.startswith(scheme):
            rest = rest[len(scheme):].split("/", 1)[0]
            break
    if rest.isdigit():
        return RerunTarget("connect", port=_port(rest))
    host, colon, port = rest.rpartition(":")
    if not colon:
        return RerunTarget("connect", host=rest)
    if not host:
        raise ValueError(f"--rerun connect: no host in {arg!r}")
    return RerunTarget("connect", host=host.strip("[]"), port=_port(port))

