"""`tvhil replay LOG`: the controller run open loop on a recorded CAN log (the log is the car).
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from tvhil.commands.common import (
    add_controller_options,
    add_rerun_options,
    add_vehicle_option,
    close_telemetry,
    distinct_files,
    output_file,
    recover_after,
    telemetry_sink_from,
    vehicle_from,
    write_json,
)

if TYPE_CHECKING:  # the replay machinery (codec, controller, python-can) is imported by run(), not by parsing
    from tvhil.replay.log_replay import ReplayProgress


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil replay``."""
    parser.add_argument("log", type=Path, metavar="LOG",
                        help="CAN log: .log (candump -L), .asc, .blf, .trc, .csv, .db, .mf4 (with asammdf), or .gz of one")
    parser.add_argument("--dbc", type=Path, default=None, metavar="FILE", help="the recorded car's DBC (needs --map)")
    parser.add_argument("--map", default=None, metavar="FILE.toml",
                        help="signal map: the car's signals -> controller inputs (a file, or a shipped map's name, "
                             "e.g. toyota_rav4_2017)")
    parser.add_argument("--out", type=output_file, default=None, metavar="FILE",
                        help="write the commands it would have sent (TVC_TORQUE_CMD + TVC_STATUS) as a CAN log")
    parser.add_argument("--csv", type=output_file, default=None, metavar="FILE",
                        help="write decoded inputs and controller outputs, one row per cycle")
    parser.add_argument("--realtime", action="store_true", help="pace the replay by the wall clock at the log's speed")
    parser.add_argument("--recover-after", type=recover_after, default=10, metavar="N",
                        help="good cycles before leaving the safe state (default 10; N >= 1)")
    parser.add_argument("--summary-json", type=output_file, default=None, metavar="FILE", help="write the summary as JSON")
    parser.add_argument("--channel", default=None, metavar="CH",
                        help="use frames of this channel only, over the map's (a name or a number: 1 matches can1; "
                             "'any': every channel)")
    add_rerun_options(parser)  # replay/inputs and replay/outputs on the `log_time` time line
    add_controller_options(parser)
    add_vehicle_option(parser)
    parser.set_defaults(func=run)


class _ProgressBar:
    """One line on stderr, redrawn in place: percent of the file, frames, seconds of log; erased at the end."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.drawn = False

    def __call__(self, p: ReplayProgress) -> None:
        out = self.stream
        if p.done:
            if self.drawn:
                out.write("\r\033[K")
                out.flush()
            return
        width = 30
        frac = p.fraction
        bar = ("#" * int(round(width * frac))).ljust(width, ".") if frac is not None else "?" * width
        pct = f"{100 * frac:3.0f}%" if frac is not None else "  ?%"
        out.write(f"\rreplay [{bar}] {pct} {p.frames:,} frames, {p.log_s:.1f} s of log, {p.wall_s:.1f} s")
        out.flush()
        self.drawn = True


def run(args: argparse.Namespace) -> int:
    """Replay the log; print the summary. Exit 0, or 2 with one error line when the log had to be abandoned
    (everything before the bad part is replayed and written)."""
    from tvhil.errors import LogFormatError
    from tvhil.replay.log_replay import prepare, run_replay
    from tvhil.can.transport import LogSource

    # an unknown suffix, a missing file, one that is no readable log up to its first frame: refused before anything
    # is loaded or any output (--out, --csv, --summary-json, --rerun save=) is opened
    LogSource(args.log).check_readable()
    map_file = Path(args.map) if args.map is not None and Path(args.map).is_file() else None
    distinct_files({"LOG": args.log, "--dbc": args.dbc, "--map": map_file, "--vehicle": args.vehicle,
                    "--tyre": args.tyre, "--controller-config": args.controller_config},
                   {"--out": args.out, "--csv": args.csv, "--summary-json": args.summary_json,
                    "--rerun": args.rerun.path if args.rerun.mode == "save" else None})
    prepared = prepare(args.dbc, args.map, vehicle=vehicle_from(args), controller=args.controller,
                       controller_config=args.controller_config, controller_mu=args.controller_mu,
                       channel=args.channel)
    sink = telemetry_sink_from(args, timeline="log_time", time_kind="auto", wall_time=args.realtime)
    progress = _ProgressBar(sys.stderr) if sys.stderr.isatty() else None
    try:
        result = run_replay(args.log, prepared, out_log=args.out, out_csv=args.csv, sink=sink, progress=progress,
                            realtime=args.realtime, recover_after=args.recover_after)
    finally:
        telemetry = close_telemetry(sink)
    for line in result.lines():
        print(line)
    summary = result.to_dict()
    if telemetry is not None:
        summary["telemetry"] = telemetry
    write_json(args.summary_json, summary)
    if result.error is not None:
        kept = (f"; the {result.frames:,} frames before it were replayed and written"
                if result.frames and result.triggered else "")
        raise LogFormatError(result.error + kept)
    return 0
