"""`tvhil run`: the torque-vectoring controller on a CAN bus; never imports the simulator.
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse

from tvhil.commands.common import (
    serve_until_stopped,
    add_bus_options,
    add_rerun_options,
    add_stdin_control_option,
    telemetry_sink_from,
    add_fault_options,
    fault_plan_from,
    wrap_faults,
    add_controller_options,
    add_link_options,
    add_vehicle_option,
    bus_config_from,
    make_controller,
    non_negative,
    recover_after,
    stop_on_signals,
    vehicle_from,
)
from tvhil.strict_json import dumps


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil run``."""
    add_bus_options(parser)
    add_link_options(parser)
    add_controller_options(parser)
    add_vehicle_option(parser)
    add_fault_options(parser)
    add_rerun_options(parser)
    add_stdin_control_option(parser)
    parser.add_argument("--duration", type=non_negative, default=None, metavar="S", help="stop after S seconds of wall time")
    parser.add_argument("--recover-after", type=recover_after, default=10, metavar="N",
                        help="good cycles before leaving the safe state (default 10; N >= 1)")
    from tvhil.commands.run_mapped import add_map_options

    add_map_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Serve the bus until SIGINT/SIGTERM (or ``--duration``); the last command has zero yaw moment."""
    if args.map is not None or args.dbc is not None:  # another car's traffic: inputs through its DBC and a map
        from tvhil.commands.run_mapped import run_mapped

        return run_mapped(args)
    from tvhil.node.clock import LogicalClock, WallClock
    from tvhil.can.codec import Codec
    from tvhil.node.controller_node import ControllerNode, NodeConfig
    from tvhil.can.transport import open_bus

    params = vehicle_from(args)
    controller = make_controller(args.controller, params, args.controller_config, dt_s=args.period, mu=args.controller_mu)
    codec = Codec()
    stop = stop_on_signals(stdin=args.stdin_control)
    cfg = NodeConfig(period_s=args.period, lockstep=args.lockstep, recover_after_cycles=args.recover_after)
    from tvhil.can.faults import for_node

    plan = for_node(fault_plan_from(args), "tvc")
    port = open_bus(bus_config_from(args), log_path=args.log)
    clock = LogicalClock() if args.lockstep else WallClock()
    sink = telemetry_sink_from(args, wall_time=not args.lockstep)
    node = ControllerNode(wrap_faults(port, plan, codec, clock, args.period), codec, controller, params, clock,
                          sink=sink, config=cfg)
    summary = serve_until_stopped(node, port, sink, args, stop)
    print(dumps({k: summary[k] for k in ("cycles", "degraded_events", "step_time")}))
    return 0
