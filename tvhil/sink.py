"""The telemetry sink interface that nodes take as an argument (Rerun lives behind :mod:`tvhil.telemetry`).

Nodes hand data to the sink and never wait for it: a sink must return quickly and never raise into the loop.
"""

from __future__ import annotations

from typing import Mapping, Protocol


class TelemetrySink(Protocol):
    """Receives named scalar signals stamped with a time line value."""

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Log ``values`` under ``entity/<name>`` at time ``t_s`` (s on the node's time line)."""
        ...

    def close(self) -> None:
        """Flush and close (called once at shutdown)."""
        ...


class NullSink:
    """A sink that drops everything (telemetry off)."""

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Drop."""

    def close(self) -> None:
        """Nothing to flush."""
