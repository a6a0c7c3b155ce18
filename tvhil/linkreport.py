"""Summaries of a CAN run: frames per message, E2E errors, round-trip latency, misses (text and JSON)."""

from __future__ import annotations

from collections import Counter
from typing import Any, Mapping, Sequence

from tvhil.codec import Codec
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
