"""``tvhil demo``: the simulated car and the controller over CAN, one maneuver, then a summary.

By default both nodes run in this process (two threads) on python-can's ``virtual`` bus, so it works with no
set-up at all. With ``--interface`` (e.g. ``socketcan --channel vcan0``, or ``udp_multicast``) they run as two OS
processes, ``tvhil run`` and ``tvhil sim``, that share nothing but the bus.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from tvhil import bounds
from tvhil.commands.common import (
    add_controller_options,
    add_fault_options,
    add_link_options,
    add_rerun_options,
    bitrate,
    close_telemetry,
    fault_plan_from,
    make_controller,
    output_file,
    stop_on_signals,
    vehicle_from,
    write_json,
)
from tvhil.commands.sim import add_scenario_options
from tvhil.errors import BusError, UsageError


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil demo``."""
    from sim import PLANT_DT_S

    add_scenario_options(parser)
    add_controller_options(parser)
    parser.add_argument("--interface", default=None, metavar="NAME",
                        help="run two OS processes over this python-can interface (default: one process, virtual bus)")
    parser.add_argument("--channel", default=None, metavar="CH", help="channel for --interface (e.g. vcan0)")
    parser.add_argument("--bitrate", type=bitrate, default=None, metavar="BPS",
                        help=f"bit rate for hardware interfaces, {bounds.BITRATE.for_help()}")
    add_link_options(parser, step_s=PLANT_DT_S)
    add_fault_options(parser)
    add_rerun_options(parser)
    parser.add_argument("--out", type=output_file, default=None, metavar="FILE", help="write the car's truth trace (.csv)")
    parser.set_defaults(func=run)


def _in_process(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any], Any]:
    from sim.link import run_in_process
    from sim.scenario import Scenario

    params = vehicle_from(args)
    sc = Scenario.from_options(params, args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration)
    controller = make_controller(args.controller, params, args.controller_config, dt_s=args.period,
                                 mu=args.controller_mu)
    stop = stop_on_signals()
    from tvhil.faults import for_node

    plan = fault_plan_from(args)
    from tvhil.commands.common import telemetry_sink_from

    sink = telemetry_sink_from(args)
    try:
        link = run_in_process(sc, controller, lockstep=args.lockstep, period_s=args.period, log_path=args.log,
                              should_stop=stop.is_set, vehicle_faults=for_node(plan, "car"),
                              controller_faults=for_node(plan, "tvc"),
                              sink=sink)
    finally:
        telemetry = close_telemetry(sink)
    car = link.car
    if args.out is not None:
        car.trace.write(args.out)
    vs = link.vehicle.summary()
    vs["sim_time_s"] = car.t_s
    if telemetry is not None:
        vs["telemetry"] = telemetry
    return vs, link.controller.summary(), car.trace


def _two_processes(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any], Any]:
    from tvhil.trace import Trace

    tmp = Path(tempfile.mkdtemp(prefix="tvhil-demo-"))
    bus = ["--interface", args.interface] + (["--channel", args.channel] if args.channel else [])
    bus += ["--bitrate", str(args.bitrate)] if args.bitrate else []
    mode = ["--lockstep" if args.lockstep else "--realtime", "--period", str(args.period)]
    exe = [sys.executable, "-m", "tvhil.cli"]
    vehicle = ["--vehicle", str(args.vehicle)] if args.vehicle else []
    vehicle += ["--tyre", str(args.tyre)] if args.tyre else []
    from sim.scenario import Scenario

    Scenario.from_options(vehicle_from(args), args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration)
    ctrl_cmd = exe + ["run", *bus, *mode, *vehicle, "--controller", args.controller, "--summary-json", str(tmp / "tvc.json")]
    if args.controller_mu is not None:
        ctrl_cmd += ["--controller-mu", str(args.controller_mu)]
    if args.controller_config:
        ctrl_cmd += ["--controller-config", str(args.controller_config)]
    trace = args.out or tmp / "truth.csv"
    sim_cmd = exe + [
        "sim", args.maneuver, "--speed", str(args.speed), "--mu", args.mu, "--grade", args.grade, "--wind", args.wind,
        *bus, *mode, *vehicle, "--sensors", args.sensors, "--summary-json", str(tmp / "vehicle.json"),
        "--out", str(trace),
    ]
    if args.duration is not None:
        sim_cmd += ["--duration", str(args.duration)]
    if args.log:
        sim_cmd += ["--log", str(args.log)]
    faults = (["--faults", str(args.faults)] if args.faults else []) + [a for f in args.fault or [] for a in ("--fault", f)]
    faults += ["--fault-seed", str(args.fault_seed)] if args.fault_seed is not None else []
    sim_cmd += faults
    ctrl_cmd += faults
    merge = _rerun_children(args, tmp, sim_cmd, ctrl_cmd)
    ctrl = subprocess.Popen(ctrl_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        sim = subprocess.run(sim_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    finally:
        ctrl.terminate()
        try:
            _, ctrl_err = ctrl.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            ctrl.kill()
            _, ctrl_err = ctrl.communicate()
    if sim.returncode != 0:
        raise BusError(f"simulated car failed: {sim.stderr.strip().splitlines()[-1] if sim.stderr.strip() else sim.returncode}")
    if ctrl.returncode not in (0, -15):
        raise BusError(f"controller failed: {ctrl_err.strip().splitlines()[-1] if ctrl_err.strip() else ctrl.returncode}")
    import json

    vs = json.loads((tmp / "vehicle.json").read_text())
    cs = json.loads((tmp / "tvc.json").read_text())
    if merge is not None:
        from tvhil.telemetry import merge_rrd

        merge_rrd(merge[0], merge[1])
    return vs, cs, Trace.read_csv(trace)


def _rerun_children(args: argparse.Namespace, tmp: Path, sim_cmd: list[str], ctrl_cmd: list[str]
                    ) -> tuple[list[Path], Path] | None:
    """``--rerun`` for the two processes: one recording id for both; ``save``: each child saves its own file,
    merged afterwards (returns (inputs, output)); ``spawn``: one viewer started here, both children connect."""
    target = args.rerun
    if not target.enabled:
        return None
    import uuid

    rid = args.recording_id or str(uuid.uuid4())
    args.recording_id = rid
    ids = ["--recording-id", rid]
    if target.mode == "save":
        parts = [tmp / "vehicle.rrd", tmp / "tvc.rrd"]
        sim_cmd += ["--rerun", f"save={parts[0]}", *ids]
        ctrl_cmd += ["--rerun", f"save={parts[1]}", *ids]
        return parts, target.path
    if target.mode == "spawn":
        from tvhil.telemetry import spawn_viewer

        spawn_viewer(target.port)
        spec = f"connect=127.0.0.1:{target.port}"
    else:
        spec = f"connect={target.host}:{target.port}"
    sim_cmd += ["--rerun", spec, *ids]
    ctrl_cmd += ["--rerun", spec, *ids]
    return None


def _kpis(args: argparse.Namespace, trace: Any) -> dict[str, Any]:
    from sim.evaluate import Case, trace_kpis
    from sim.scenario import Scenario

    params = vehicle_from(args)
    sc = Scenario.from_options(params, args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration)
    return trace_kpis(params, Case(args.maneuver, sc.mu.min(), args.controller, args.speed), trace, sc.maneuver)


def _kpi_line(k: dict[str, Any]) -> str:
    parts = [
        f"yaw-rate RMS error {k['yaw_rate_rms_error_degps']:.2f} deg/s",
        f"peak sideslip {k['peak_sideslip_deg']:.2f} deg",
        f"peak a_y {k['peak_lateral_accel_mps2']:.2f} m/s^2",
        f"final speed {k['final_speed_kph']:.1f} km/h",
    ]
    f = k.get("fmvss126")
    if f:
        verdict = "pass" if f["pass_stability"] and f["pass_responsiveness"] else "FAIL"
        parts.append(f"FMVSS 126 {verdict} (ratios {f['ratio_1s']:.2f} / {f['ratio_1_75s']:.2f}, "
                     f"lateral {f['lateral_displacement_m']:.2f} m)")
    return ", ".join(parts)


def run(args: argparse.Namespace) -> int:
    """Run the demo and print the summary."""
    if args.interface in (None, "virtual"):
        where = "both nodes in one process on python-can's virtual bus (no set-up needed; " \
                "--interface socketcan --channel vcan0 runs two OS processes over vcan)"
        vs, cs, car = _in_process(args)
    else:
        if args.interface == "socketcan" and not args.channel:
            args.channel = "vcan0"
        where = f"two OS processes over {args.interface}" + (f" channel {args.channel}" if args.channel else "")
        vs, cs, car = _two_processes(args)
    kpis = _kpis(args, car)
    from tvhil.linkreport import format_frames_table

    mode = "lockstep" if args.lockstep else "real time"
    print(f"tvhil demo: {args.maneuver} at {args.speed:g} km/h, mu {args.mu}, controller {args.controller}, {mode}, {where}")
    print(f"  simulated {vs.get('sim_time_s', float('nan')):.2f} s in {vs['cycles']} control cycles of {args.period * 1e3:g} ms")
    print("  frames per message:")
    for line in format_frames_table(vs, cs):
        print("  " + line)
    e2e = {**{f"car<-{k}": v for k, v in vs["e2e_errors"].items()}, **{f"tvc<-{k}": v for k, v in cs["e2e_errors"].items()}}
    print(f"  E2E errors: {e2e if e2e else 'none'}; commands rejected by the inverters: {vs['commands_rejected'] or 'none'}")
    lat = vs["latency"]
    print(f"  round-trip latency (sensor frame out -> matching command in): p50 {lat['p50_us']:.0f} us, "
          f"p99 {lat['p99_us']:.0f} us, max {lat['max_us']:.0f} us over {lat['n']} cycles")
    print(f"  misses {vs['misses']}; inverter fallbacks {vs['fallback_events']} ({vs['fallback_cycles']} cycles); "
          f"controller safe-state entries {cs['degraded_events']}")
    st = cs["step_time"]
    print(f"  controller step time p50 {st['p50']:.0f} us, p99 {st['p99']:.0f} us")
    print("  KPIs: " + _kpi_line(kpis))
    for who, tel in (("car", vs.get("telemetry")), ("controller", cs.get("telemetry"))):
        if tel:
            print(f"  telemetry ({who}): rerun {tel['target']}, recording {tel['recording_id']}, {tel['rows_sent']} rows "
                  f"sent, {tel['dropped']} dropped" + (" (viewer not reachable)" if tel.get("viewer_reachable") is False else ""))
    if args.rerun.mode == "save" and args.interface not in (None, "virtual"):
        print(f"  recording: {args.rerun.path} (both processes' recordings merged, recording id {args.recording_id})")
    write_json(args.summary_json, {"vehicle": vs, "controller": cs, "kpis": kpis})
    if vs["fallback_events"] and args.lockstep and not (args.faults or args.fault):
        raise UsageError("the inverters fell back during a lockstep run: the controller did not answer")
    return 0
