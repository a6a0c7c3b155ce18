"""``tvhil simulate MANEUVER``: batch simulation without CAN, with a CSV/Parquet trace and a summary."""

from __future__ import annotations

import argparse
import math

from tvhil.config import bounds
from tvhil.commands.common import (
    add_controller_options,
    add_rerun_options,
    add_vehicle_option,
    at_least_one,
    make_controller,
    output_file,
    positive,
    speed_kph,
    vehicle_from,
)


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil simulate``."""
    parser.add_argument("maneuver", metavar="MANEUVER", help="constant | step-steer | sine-with-dwell | ramp-steer | double-lane-change | launch | brake-in-turn")
    parser.add_argument("--speed", type=speed_kph, default=80.0, metavar="KPH",
                        help=f"initial and held speed, km/h (default 80; {bounds.speed_kph().for_help()})")
    parser.add_argument("--mu", default="1.0", metavar="MU",
                        help="road friction: a number, a schedule 't:mu,t:mu' (s:-) or 'x:s:mu,s:mu' (m along the "
                             "path:-), linear between its points (a step: two points close together, e.g. "
                             "'0:1.0,2.5:1.0,2.51:0.3'), or LEFT/RIGHT of those for split mu (e.g. 0.2/1.0, "
                             "'0:1.0,3:0.2/1.0')")
    parser.add_argument("--grade", default="0", metavar="PCT",
                        help=f"road grade in percent (uphill > 0), or a schedule 't:pct,...' (each "
                             f"{bounds.GRADE_PCT.for_help()})")
    parser.add_argument("--wind", default="0", metavar="MPS",
                        help=f"head wind, m/s, or a schedule 't:mps,...' (each {bounds.WIND_MPS.for_help()})")
    parser.add_argument("--duration", type=positive, default=None, metavar="S", help="override the maneuver's duration, s")
    parser.add_argument("--out", type=output_file, default=None, metavar="FILE",
                        help="write every time series (.csv, or .parquet with pyarrow)")
    parser.add_argument("--record-every", type=at_least_one, default=1, metavar="N",
                        help="record every N-th plant step (default 1 = 1 kHz; N >= 1)")
    add_vehicle_option(parser)
    add_controller_options(parser, default="off")
    add_rerun_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Simulate and print the summary."""
    from tvhil.lab.batch import simulate
    from sim.scenario import Scenario

    params = vehicle_from(args)
    sc = Scenario.from_options(params, args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration,
                               record_every=args.record_every)
    man = sc.maneuver
    ctrl = make_controller(args.controller, params, args.controller_config, mu=args.controller_mu)
    res = simulate(params, man, sc.speed_mps, ctrl, mu=sc.mu, grade=sc.grade, wind=sc.wind, record_every=max(1, args.record_every))
    tr = res.trace
    if args.out is not None:
        tr.write(args.out)
    telemetry = _log_rerun(args, res, params)
    r = tr["r_rps"]
    beta = tr["beta_rad"]
    ay = tr["ay_mps2"]
    info = ", ".join(f"{k} {v:.3g}" for k, v in man.info.items())
    print(f"{man.name} at {args.speed:g} km/h, mu {args.mu}, controller {res.controller}, {params.name}" + (f" ({info})" if info else ""))
    print(f"  simulated {man.duration_s:.2f} s at 1 kHz ({len(tr)} rows)" + (f" -> {args.out}" if args.out else ""))
    print(f"  peak yaw rate        {math.degrees(float(abs(r).max())):8.2f} deg/s")
    print(f"  peak sideslip        {math.degrees(float(abs(beta).max())):8.2f} deg")
    print(f"  peak lateral accel   {float(abs(ay).max()):8.2f} m/s^2 ({float(abs(ay).max()) / params.gravity_mps2:.2f} g)")
    print(f"  final speed          {float(tr['vx_mps'][-1]) * 3.6:8.2f} km/h")
    if telemetry:
        print(f"  telemetry: {telemetry}")
    return 0


def _log_rerun(args: argparse.Namespace, res, params) -> str | None:  # type: ignore[no-untyped-def]
    """``--rerun``: the finished trace as whole columns (``send_columns``), with the default blueprint."""
    if not args.rerun.enabled:
        return None
    from sim.vehicle_telemetry import log_trace
    from tvhil.telemetry.rerun_sink import RerunSink

    sink = RerunSink(args.rerun, recording_id=args.recording_id, max_queue=None, blueprint=True,
                     recording_name=f"simulate {res.maneuver.name} {res.controller}")
    try:
        log_trace(sink, res.trace, res.maneuver, params)
    finally:
        sink.close()
    return sink.summary_line()
