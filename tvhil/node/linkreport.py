"""Summaries of a CAN run: frames per message, E2E errors, round-trip latency, misses (text and JSON)."""

from __future__ import annotations

from collections import Counter
from typing import Any, Mapping, Sequence

from tvhil.can.codec import Codec
from tvhil.stats import LogHistogram, percentiles


def frames_by_name(codec: Codec, counts: Mapping[int, int]) -> dict[str, int]:
    """Frame counts keyed by DBC message name (unknown IDs as hex)."""
    names = {i.frame_id: i.name for i in codec.message_info()}
    return {names.get(fid, f"0x{fid:03X}"): n for fid, n in sorted(counts.items())}


def e2e_errors(codec: Codec) -> dict[str, dict[str, int]]:
    """Per received message, the non-OK E2E statuses that occurred (with counts)."""
    out: dict[str, dict[str, int]] = {}
    for name, counts in codec.e2e_counts().items():
        bad = {k: v for k, v in counts.items() if k not in ("OK", "INITIAL") and v}
        if bad:
            out[name] = bad
    return out


def node_summary(codec: Codec, sent: Mapping[int, int], received: Mapping[int, int], **extra: Any) -> dict[str, Any]:
    """JSON-able summary of one node."""
    return {
        "frames_sent": frames_by_name(codec, sent),
        "frames_received": frames_by_name(codec, received),
        "e2e_errors": e2e_errors(codec),
        "unknown_ids": {f"0x{k:03X}": v for k, v in codec.unknown_ids.items()},
        "length_errors": dict(codec.length_errors),
        **extra,
    }


class CycleTimes:
    """Where a node's run-loop time goes, by part (cheap ``perf_counter`` timers around the calls; seconds summed
    over the run). ``wait`` is the time blocked waiting for frames, as the port counts it (:attr:`Port.wait_s
    <tvhil.can.transport.Port.wait_s>`, read at :meth:`start` and :meth:`stop`); the other parts are busy time."""

    __slots__ = ("parts", "_wait0", "_wait")

    def __init__(self, *names: str) -> None:
        self.parts: dict[str, float] = dict.fromkeys(names, 0.0)
        self._wait0: float | None = None
        self._wait: float | None = None

    def start(self, wait_s: float | None) -> None:
        """Count from now: parts zeroed, the port's wait counter ``wait_s`` (s; None: unknown) taken as zero."""
        for k in self.parts:
            self.parts[k] = 0.0
        self._wait0 = wait_s
        self._wait = None

    def stop(self, wait_s: float | None) -> None:
        """The run is over: keep the waits since :meth:`start` (``wait_s``: the port's counter now)."""
        self._wait = None if wait_s is None or self._wait0 is None else wait_s - self._wait0

    def per_cycle_us(self, wall_s: float, cycles: int) -> dict[str, float | None]:
        """Mean per cycle, us: each part, ``wait`` (None when the port cannot tell; then it stays inside
        ``transport``), ``other``: the rest of the wall time ``wall_s`` (loop, checks, bookkeeping), and ``cycle``:
        the wall time per cycle."""
        n = max(cycles, 1)
        busy = {k: v * 1e6 / n for k, v in self.parts.items()}
        wait = None if self._wait is None else self._wait * 1e6 / n
        if wait is not None and "transport" in busy:
            busy["transport"] -= wait  # the receive calls' time included their waits
        other = wall_s * 1e6 / n - sum(busy.values()) - (wait or 0.0)
        return {**busy, "wait": wait, "other": other, "cycle": wall_s * 1e6 / n}


def latency_summary(latency_s: Sequence[float] | LogHistogram) -> dict[str, float]:
    """Round-trip latency percentiles in microseconds, from samples in seconds (a list, or a bounded
    :class:`~tvhil.stats.LogHistogram`: within its 1 % resolution, max exact)."""
    return {f"{k}_us" if k != "n" else k: v for k, v in percentiles(latency_s, 1e6).items()}


def format_frames_table(vehicle: Mapping[str, Any], controller: Mapping[str, Any]) -> list[str]:
    """Lines: message, sent by its sender, received by the other node."""
    lines = [f"  {'message':18s} {'sent':>8s} {'received':>9s}"]
    names: Counter[str] = Counter()
    for d in (vehicle["frames_sent"], controller["frames_sent"]):
        names.update(d)
    for name in sorted(names):
        sent = vehicle["frames_sent"].get(name, 0) + controller["frames_sent"].get(name, 0)
        recv = vehicle["frames_received"].get(name, 0) + controller["frames_received"].get(name, 0)
        lines.append(f"  {name:18s} {sent:8d} {recv:9d}")
    return lines
