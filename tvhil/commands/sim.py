"""``tvhil sim [MANEUVER]``: the simulated vehicle on a CAN bus (sensors out, torque commands in)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from tvhil import strict_json
from tvhil.config import bounds
from tvhil.commands.common import (
    add_bus_options,
    add_rerun_options,
    add_stdin_control_option,
    close_telemetry,
    telemetry_sink_from,
    add_fault_options,
    fault_plan_from,
    wrap_faults,
    add_link_options,
    add_vehicle_option,
    bus_config_from,
    at_least_one,
    non_negative,
    StopEvent,
    output_file,
    positive,
    speed_kph,
    stop_on_signals,
    vehicle_from,
    write_json,
)

if TYPE_CHECKING:
    from tvhil.can.transport import Port


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    """Maneuver, speed, friction, grade, wind (shared by ``tvhil sim`` and ``tvhil demo``)."""
    parser.add_argument("maneuver", nargs="?", default="sine-with-dwell", metavar="MANEUVER",
                        help="constant | step-steer | sine-with-dwell | ramp-steer | double-lane-change | launch | brake-in-turn (default sine-with-dwell)")
    parser.add_argument("--speed", type=speed_kph, default=80.0, metavar="KPH",
                        help=f"speed, km/h (default 80; {bounds.speed_kph().for_help()})")
    parser.add_argument("--mu", default="1.0", metavar="MU",
                        help="road friction: a number, a schedule 't:mu,...' (s) or 'x:s:mu,...' (m along the path), "
                             "linear between its points (a step: '0:1.0,2.5:1.0,2.51:0.3'), or LEFT/RIGHT of those "
                             "for split mu (e.g. 0.2/1.0)")
    parser.add_argument("--grade", default="0", metavar="PCT",
                        help=f"grade, percent, or a schedule 't:pct,...' (each {bounds.GRADE_PCT.for_help()})")
    parser.add_argument("--wind", default="0", metavar="MPS",
                        help=f"head wind, m/s, or a schedule 't:mps,...' (each {bounds.WIND_MPS.for_help()})")
    parser.add_argument("--duration", type=positive, default=None, metavar="S", help="override the maneuver's duration, s")
    add_vehicle_option(parser)


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil sim``."""
    from sim import PLANT_DT_S

    add_scenario_options(parser)
    add_bus_options(parser)
    add_link_options(parser, step_s=PLANT_DT_S)
    add_fault_options(parser)
    add_rerun_options(parser)
    parser.add_argument("--record-every", type=at_least_one, default=1, metavar="N",
                        help="record every N-th plant step in the trace (N >= 1)")
    parser.add_argument("--out", type=output_file, default=None, metavar="FILE",
                        help="stream the car's truth trace to FILE as it runs (.csv, or .parquet with pyarrow; "
                             "without it only the newest rows are kept)")
    parser.add_argument("--start-timeout", type=non_negative, default=15.0, metavar="S",
                        help="how long to wait for the controller's first answer, s")
    add_stdin_control_option(parser, "; after the maneuver (its results line printed, --out written) the car keeps "
                                     "receiving and logging (--log) until stdin ends, so the log gets the "
                                     "controller's last frames")
    parser.set_defaults(func=run)


def _receive_until_stdin_ends(port: Port, stop: StopEvent) -> None:
    """After the maneuver: keep receiving (each frame logged by the port) until stdin ends or a signal arrives,
    then take what is still queued. ``tvhil demo`` ends stdin once the controller has exited, so the car's log
    holds the controller's last frames too (its zero-yaw-moment command on stopping)."""
    while not stop.stdin_closed.is_set() and stop.signum is None:
        port.recv(0.05)
    while port.recv(0.0) is not None:
        pass


def _results_line(summary: dict[str, object]) -> str:
    return strict_json.dumps({k: summary[k] for k in ("cycles", "misses", "fallback_events", "latency")})


def run(args: argparse.Namespace) -> int:
    """Run the simulated car until the maneuver ends (or SIGINT/SIGTERM)."""
    from sim.scenario import Scenario
    from sim.vehicle import live_trace
    from sim.vehicle_node import VehicleNode
    from tvhil.node.clock import LogicalClock, WallClock
    from tvhil.can.codec import Codec
    from tvhil.can.transport import open_bus

    params = vehicle_from(args)
    sc = Scenario.from_options(params, args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration,
                               record_every=args.record_every)
    codec = Codec()
    stop = stop_on_signals(stdin=args.stdin_control)
    from tvhil.can.faults import for_node

    plan = for_node(fault_plan_from(args), "car")
    port = open_bus(bus_config_from(args), log_path=args.log)
    trace = None
    try:
        trace = live_trace(args.out)  # streamed to --out as the car runs: memory stays flat however long it runs
        car = sc.vehicle(control_dt_s=args.period, record_every=max(1, args.record_every), trace=trace)
        clock = LogicalClock() if args.lockstep else WallClock()
        bus = wrap_faults(port, plan, codec, clock, args.period)
        sink = telemetry_sink_from(args, wall_time=not args.lockstep)
        node = VehicleNode(bus, codec, car, clock, lockstep=args.lockstep, start_timeout_s=args.start_timeout,
                           sink=sink)
        try:
            node.run(stop.is_set)
        finally:
            telemetry = close_telemetry(sink)
            trace.close()
        if args.stdin_control:
            print(_results_line(node.summary()), flush=True)  # the parent's cue: the maneuver is over
            _receive_until_stdin_ends(port, stop)
    finally:
        port.close()
        if trace is not None:
            trace.close()  # idempotent: also when the car could not be built (nothing half-written stays open)
    summary = node.summary()  # counts every frame in the log, the ones received after the maneuver included
    if telemetry is not None:
        summary["telemetry"] = telemetry
    summary["sim_time_s"] = car.t_s
    write_json(args.summary_json, summary)
    if not args.stdin_control:
        print(_results_line(summary))
    return 0
