"""`tvhil run --dbc CAR.dbc --map CAR.toml`: the controller live on another car's bus, through a signal map.
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
from pathlib import Path

from tvhil.commands.common import (
    serve_until_stopped,
    bus_config_from,
    make_controller,
    stop_on_signals,
    telemetry_sink_from,
    vehicle_from,
)
from tvhil.errors import UsageError
from tvhil.strict_json import dumps


def add_map_options(parser: argparse.ArgumentParser) -> None:
    """``--dbc FILE`` and ``--map FILE.toml`` (shared by ``tvhil run``)."""
    parser.add_argument("--dbc", type=Path, default=None, metavar="FILE",
                        help="another car's DBC: run on that car's traffic (needs --map; always real time)")
    parser.add_argument("--map", default=None, metavar="FILE.toml",
                        help="signal map of that car (a file or a shipped map's name, e.g. toyota_rav4_2017)")


def run_mapped(args: argparse.Namespace) -> int:
    """Serve a foreign car's bus until SIGINT/SIGTERM (or ``--duration``); print the counters as one JSON line."""
    from tvhil.node.clock import WallClock
    from tvhil.can.codec import Codec, TorqueCmdFrame, TvStatusFrame
    from tvhil.node.controller_node import NodeConfig
    from tvhil.replay.mapped import MappedControllerNode
    from tvhil.replay.signalmap import load_signal_map
    from tvhil.can.transport import open_bus

    if args.map is None:
        raise UsageError("--dbc needs --map FILE.toml: the map says which of the DBC's signals are the controller's "
                         "inputs")
    if getattr(args, "faults", None) or getattr(args, "fault", None):
        raise UsageError("fault injection (--faults/--fault) is not available with --map yet")
    smap = load_signal_map(args.map, args.dbc)
    if args.channel is not None:
        # the bus opened on --channel receives that channel's frames only: the map's channel filter (written for a
        # log's channel names) would only drop them (interfaces name their frames' channels differently)
        smap = smap.with_channel(None)
    codec = Codec()
    for record in (TorqueCmdFrame, TvStatusFrame):
        fid = codec.frame_id(record)
        clash = smap.decoder.find_message(fid)
        if clash is not None:
            raise UsageError(f"{smap.decoder.path}: the car's DBC already uses 0x{fid:03X} ({clash}), the identifier "
                             f"of tvhil's {codec.message_name(record)}: the commands would collide on its bus")
    params = smap.vehicle_params(vehicle_from(args))
    controller = make_controller(args.controller, params, args.controller_config, dt_s=smap.period_s,
                                 mu=args.controller_mu)
    stop = stop_on_signals(stdin=args.stdin_control)
    cfg = NodeConfig(period_s=smap.period_s, lockstep=False, recover_after_cycles=args.recover_after)
    port = open_bus(bus_config_from(args), log_path=args.log)
    sink = telemetry_sink_from(args, wall_time=True)
    node = MappedControllerNode(port, codec, controller, params, WallClock(), smap, sink=sink, config=cfg)
    summary = serve_until_stopped(node, port, sink, args, stop)
    keys = ("cycles", "triggered_cycles", "missed_triggers", "degraded_events", "step_time")
    print(dumps({**{k: summary[k] for k in keys}, "decoded": summary["map"]["decoded"]}))
    return 0
