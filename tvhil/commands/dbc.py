"""`tvhil dbc`: list the DBC's messages and compute the worst-case bus load. Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from tvhil.can.busload import DEFAULT_LIMIT_PCT, STANDARD_BITRATES, BusLoad, bus_load
from tvhil.can.codec import Codec, MessageInfo
from tvhil.commands.common import bitrate
from tvhil.config.bounds import shown
from tvhil.errors import UsageError


#: the most frames per second a message can have: what a 1 Mbit/s classical CAN bus carries of its shortest frames
#: (44 + 3 bit times with no data, before stuffing); a faster rate is no bus's, Hz
MAX_RATE_HZ = 1e6 / 47


def _rate(text: str) -> tuple[str | None, float]:
    name, sep, value = text.rpartition("=")
    try:
        hz = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid rate {text!r} (expected HZ or MESSAGE=HZ)") from None
    if not (math.isfinite(hz) and 0 <= hz <= MAX_RATE_HZ):
        raise argparse.ArgumentTypeError(f"{shown(text)}: must be a finite number of Hz in [0, {MAX_RATE_HZ:.1f}] "
                                         "(the most frames a 1 Mbit/s classical CAN bus carries)")
    if sep and not name:
        raise argparse.ArgumentTypeError(f"invalid rate {text!r}: missing message name before '='")
    return (name or None), hz


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil dbc``."""
    parser.add_argument("--dbc", type=Path, default=None, metavar="FILE",
                        help="DBC file (default: the shipped tvhil.dbc)")
    parser.add_argument("--bitrate", type=bitrate, default=500_000, metavar="BPS",
                        help="bus bit rate, bit/s (default 500000)")
    parser.add_argument("--rate-hz", type=_rate, action="append", default=[], metavar="[MESSAGE=]HZ",
                        help="override the rate of every message (HZ) or of one (MESSAGE=HZ); repeatable")
    parser.add_argument("--limit", type=float, default=DEFAULT_LIMIT_PCT, metavar="PCT",
                        help=f"worst-case load limit, percent (default {DEFAULT_LIMIT_PCT:g})")
    parser.add_argument("--check", action="store_true", help="exit with status 1 if the load exceeds --limit")
    parser.set_defaults(func=run)


def _bps(bitrate: float) -> str:
    return f"{bitrate / 1e6:.4g} Mbit/s" if bitrate >= 1e6 else f"{bitrate / 1e3:.4g} kbit/s"


def format_report(path: Path, infos: list[MessageInfo], load: BusLoad, limit_pct: float) -> str:
    """The listing and load summary printed by ``tvhil dbc``."""
    lines = [f"{path}: {len(infos)} messages; worst-case bus load (maximum bit stuffing) at {_bps(load.bitrate_bps)}",
             f"{'ID':>6}  {'message':<18} {'sender':<8} {'DLC':>3} {'cycle':>8} {'rate':>8} {'sig':>3} "
             f"{'bits':>4} {'kbit/s':>7} {'load':>7}"]
    for info, row in zip(infos, load.rows, strict=True):
        ident = f"0x{info.frame_id:08X}" if info.is_extended_id else f"0x{info.frame_id:03X}"
        cycle = f"{info.cycle_time_ms} ms" if info.cycle_time_ms else "-"
        rate = f"{row.rate_hz:g} Hz" if row.rate_hz else "event"
        lines.append(f"{ident:>6}  {info.name:<18} {','.join(info.senders) or '-':<8} {info.dlc:>3} {cycle:>8} "
                     f"{rate:>8} {info.n_signals:>3} {row.bits_per_frame:>4} {row.bits_per_s / 1e3:>7.1f} "
                     f"{row.load_pct:>6.2f}%")
    total = load.total_pct
    verdict = "within" if total <= limit_pct else "EXCEEDS"
    lines.append(f"{'total':<60} {load.total_bits_per_s / 1e3:>7.1f} {total:>6.2f}%")
    lines.append(f"worst-case load {total:.1f} % at {_bps(load.bitrate_bps)}: {verdict} the {limit_pct:g} % limit")
    others = ", ".join(f"{_bps(b)} {load.load_pct_at(b):.1f} %" for b in STANDARD_BITRATES if b != load.bitrate_bps)
    std = load.smallest_standard_bitrate(limit_pct)
    fit = (f"smallest standard bit rate within {limit_pct:g} %: {_bps(std)}" if std is not None else
           f"no classical CAN bit rate up to 1 Mbit/s stays within {limit_pct:g} %")
    lines.append(f"at other bit rates: {others}; {fit} (needs >= {_bps(load.min_bitrate(limit_pct))})")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the message list and the worst-case bus load; 1 with ``--check`` if over the limit."""
    if not (math.isfinite(args.limit) and 0 < args.limit <= 100):
        raise UsageError(f"tvhil dbc: --limit {args.limit:g} must be in (0, 100]")
    codec = Codec(args.dbc)
    infos = codec.message_info()
    names = {i.name for i in infos}
    default_rate: float | None = None
    overrides: dict[str, float] = {}
    for name, hz in args.rate_hz:
        if name is None:
            default_rate = hz
        elif name not in names:
            raise UsageError(f"tvhil dbc: --rate-hz: no message {name!r} in {codec.path}")
        else:
            overrides[name] = hz
    load = bus_load(infos, args.bitrate, overrides, default_rate)
    print(format_report(codec.path, infos, load, args.limit))
    return 1 if args.check and load.total_pct > args.limit else 0
