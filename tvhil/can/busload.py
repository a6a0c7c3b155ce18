"""Worst-case CAN bus load of a set of periodic messages (classical CAN, worst-case bit stuffing). Pure Python.
Design notes: docs/design/can.md."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Final, Protocol

#: common classical CAN bit rates, bit/s
STANDARD_BITRATES: Final = (125_000, 250_000, 500_000, 1_000_000)
#: the usual design limit for worst-case bus load, percent
DEFAULT_LIMIT_PCT: Final = 40.0


class MessageLike(Protocol):
    """What the load computation needs of a message (e.g. :class:`tvhil.can.codec.MessageInfo`)."""

    @property
    def name(self) -> str: ...
    @property
    def frame_id(self) -> int: ...
    @property
    def is_extended_id(self) -> bool: ...
    @property
    def dlc(self) -> int: ...
    @property
    def cycle_time_ms(self) -> int | None: ...


def frame_bits_worst_case(dlc: int, extended: bool = False) -> int:
    """Bits on the wire of one classical CAN data frame with ``dlc`` data bytes, worst-case stuffing, incl. IFS."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classical CAN DLC {dlc} outside 0..8")
    if extended:
        return 67 + 8 * dlc + (54 + 8 * dlc - 1) // 4
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


@dataclass(frozen=True)
class LoadRow:
    """One message's share. rate_hz 0 = not periodic (not counted)."""

    name: str
    frame_id: int
    is_extended_id: bool
    dlc: int
    rate_hz: float
    bits_per_frame: int
    bits_per_s: float
    load_pct: float


@dataclass(frozen=True)
class BusLoad:
    """Worst-case load of all messages at ``bitrate_bps`` (bit/s)."""

    rows: tuple[LoadRow, ...]
    bitrate_bps: float
    total_bits_per_s: float

    @property
    def total_pct(self) -> float:
        """Worst-case load, percent of ``bitrate_bps``."""
        return 100.0 * self.total_bits_per_s / self.bitrate_bps

    def load_pct_at(self, bitrate_bps: float) -> float:
        """Worst-case load at another bit rate, percent."""
        return 100.0 * self.total_bits_per_s / bitrate_bps

    def min_bitrate(self, limit_pct: float = DEFAULT_LIMIT_PCT) -> float:
        """Smallest bit rate keeping the worst-case load at or below ``limit_pct``, bit/s."""
        return 100.0 * self.total_bits_per_s / limit_pct

    def smallest_standard_bitrate(self, limit_pct: float = DEFAULT_LIMIT_PCT) -> int | None:
        """Smallest of :data:`STANDARD_BITRATES` within ``limit_pct``; None when even 1 Mbit/s is not enough."""
        return next((b for b in STANDARD_BITRATES if self.load_pct_at(b) <= limit_pct), None)


def bus_load(
    messages: Iterable[MessageLike],
    bitrate_bps: float = 500_000,
    rate_overrides: Mapping[str, float] | None = None,
    default_rate_hz: float | None = None,
) -> BusLoad:
    """Worst-case load of ``messages`` at ``bitrate_bps`` (bit/s).

    Each message's rate is, by precedence: ``rate_overrides[name]`` (Hz), ``default_rate_hz`` (Hz, applied to
    every message), ``1000 / cycle_time_ms``; messages without a cycle time count as not periodic.
    """
    if not bitrate_bps > 0:
        raise ValueError(f"bit rate {bitrate_bps} must be positive")
    overrides = dict(rate_overrides or {})
    rows = []
    for m in messages:
        if m.name in overrides:
            rate = overrides[m.name]
        elif default_rate_hz is not None:
            rate = default_rate_hz
        elif m.cycle_time_ms:
            rate = 1000.0 / m.cycle_time_ms
        else:
            rate = 0.0
        if rate < 0:
            raise ValueError(f"rate {rate} Hz of {m.name} is negative")
        bits = frame_bits_worst_case(m.dlc, m.is_extended_id)
        rows.append(LoadRow(m.name, m.frame_id, m.is_extended_id, m.dlc, rate, bits, bits * rate,
                            100.0 * bits * rate / bitrate_bps))
    return BusLoad(tuple(rows), float(bitrate_bps), sum(r.bits_per_s for r in rows))
