"""`tvhil demo`: the simulated car and the controller over CAN, one maneuver, then a summary.
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from tvhil.config import bounds
from tvhil.commands.common import (
    add_controller_options,
    add_fault_options,
    add_link_options,
    add_rerun_options,
    bitrate,
    close_telemetry,
    fault_plan_from,
    make_controller,
    StopEvent,
    output_file,
    stop_on_signals,
    vehicle_from,
    write_json,
)
from tvhil.commands.sim import add_scenario_options
from tvhil.errors import BusError, TvhilError, UsageError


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
    parser.add_argument("--out", type=output_file, default=None, metavar="FILE",
                        help="write the car's truth trace (.csv, or .parquet with pyarrow)")
    parser.set_defaults(func=run)


def _in_process(args: argparse.Namespace, stop: StopEvent) -> tuple[dict[str, Any], dict[str, Any], Any]:
    from tvhil.lab.link import run_in_process
    from sim.scenario import Scenario

    params = vehicle_from(args)
    sc = Scenario.from_options(params, args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration)
    controller = make_controller(args.controller, params, args.controller_config, dt_s=args.period,
                                 mu=args.controller_mu)
    from tvhil.can.faults import for_node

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


#: how long a child may take to stop once told (its stdin closed), s; then it is killed
STOP_TIMEOUT_S = 20.0


def _child_python() -> tuple[list[str], dict[str, str]]:
    """The command prefix and environment that start a ``tvhil`` child on this very copy of tvhil: ``python -P``,
    so the current folder cannot shadow it (a folder named ``tvhil`` there: the folder above a clone, an old
    checkout), and the folder holding this tvhil first on PYTHONPATH unless that is an installed site folder."""
    import os
    import site

    import tvhil

    root = Path(tvhil.__file__).resolve().parents[1]
    env = dict(os.environ)
    sites = {Path(p).resolve() for p in [*site.getsitepackages(), site.getusersitepackages()]}
    if root not in sites:
        env["PYTHONPATH"] = os.pathsep.join([str(root), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return [sys.executable, "-P", "-m", "tvhil.cli"], env


def _end(proc: subprocess.Popen[str]) -> int:
    """Close the child's stdin (with ``--stdin-control`` it stops), wait for it (killed after
    :data:`STOP_TIMEOUT_S`); its exit status."""
    assert proc.stdin is not None
    try:
        proc.stdin.close()
    except OSError:  # it is gone already (broken pipe)
        pass
    try:
        return proc.wait(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _child_error(who: str, rc: int, stderr: Path) -> TvhilError:
    """The error of a child that failed: its own error line (one ``tvhil: error:`` prefix, added by the CLI) and
    its exit status (2 for bad input, 3 for a bus, ...)."""
    import signal

    lines = [ln for ln in stderr.read_text(errors="replace").splitlines() if ln.strip()]
    errors = [ln.removeprefix("tvhil: error: ") for ln in lines if ln.startswith("tvhil: error: ")]
    if errors:
        detail = errors[-1]
    elif rc < 0:
        detail = f"killed by {signal.Signals(-rc).name}"
    else:
        detail = lines[-1] if lines else f"exit status {rc}"
    err: TvhilError = (UsageError if rc == 2 else BusError)(f"{who} failed: {detail}")
    if rc > 0:
        err.exit_code = rc
    return err


def _run_children(sim_cmd: list[str], ctrl_cmd: list[str], tmp: Path, stop: StopEvent) -> None:
    """Run the controller and the car (each in its own process group, so a terminal's Ctrl-C reaches only this
    process) until the car's maneuver ends, then stop them in the order that loses nothing: on a signal the car is
    told to stop first (a line on its stdin: it ends the maneuver and writes its trace); then the controller's stdin
    is closed (it sends its last frames, writes its summary, exits), then the car's (its log has those frames, it
    writes its summary). Both read stdin to its end, so neither outlives this process, even killed.

    Raises:
        TvhilError: a child failed (the controller's error first when it died on its own).
    """
    prefix, env = _child_python()

    def start(cmd: list[str], who: str, stdout: int) -> subprocess.Popen[str]:
        with open(tmp / f"{who}.err", "wb") as err:
            return subprocess.Popen(prefix + cmd, stdin=subprocess.PIPE, stdout=stdout, stderr=err, env=env,
                                    text=True, process_group=0)

    ctrl = start(ctrl_cmd, "tvc", subprocess.DEVNULL)
    ctrl_quit: int | None = None
    try:
        car = start(sim_cmd, "car", subprocess.PIPE)
    except BaseException:
        _end(ctrl)
        raise
    try:
        cue = threading.Event()  # the car's results line (its maneuver is over) or the end of its stdout

        def read_cue() -> None:
            assert car.stdout is not None
            for _line in car.stdout:
                cue.set()
            cue.set()

        threading.Thread(target=read_cue, name="tvhil-demo-car-stdout", daemon=True).start()
        told = False
        while not cue.wait(0.05) and ctrl_quit is None:
            ctrl_quit = ctrl.poll()
            if stop.is_set() and not told:
                told = True
                try:
                    assert car.stdin is not None
                    car.stdin.write("stop\n")
                    car.stdin.flush()
                except OSError:
                    pass
    finally:
        ctrl_rc = _end(ctrl)
        car_rc = _end(car)
    if ctrl_quit is not None:  # the controller died (or quit) before the car had finished
        raise _child_error("controller", ctrl_rc, tmp / "tvc.err") if ctrl_rc else \
            BusError("controller exited before the end of the maneuver")
    if car_rc:
        raise _child_error("simulated car", car_rc, tmp / "car.err")
    if ctrl_rc:
        raise _child_error("controller", ctrl_rc, tmp / "tvc.err")


def _two_processes(args: argparse.Namespace, stop: StopEvent) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """The car and the controller as ``tvhil sim`` and ``tvhil run`` children over the bus; their files in a
    temporary folder removed on every way out (success, failure, signal; not SIGKILL of this process)."""
    import json

    from sim.scenario import Scenario
    from tvhil.telemetry.trace import Trace
    from tvhil.can.transport import BusConfig, resolve_config

    resolve_config(BusConfig(args.interface, args.channel, args.bitrate))  # an unknown interface, a bad channel
    Scenario.from_options(vehicle_from(args), args.maneuver, args.speed, args.mu, args.grade, args.wind, args.duration)
    fault_plan_from(args)  # a bad --faults/--fault here, not in both children after the bus is up
    bus = ["--interface", args.interface] + (["--channel", args.channel] if args.channel else [])
    bus += ["--bitrate", str(args.bitrate)] if args.bitrate else []
    mode = ["--lockstep" if args.lockstep else "--realtime", "--period", str(args.period), "--stdin-control"]
    vehicle = ["--vehicle", str(args.vehicle)] if args.vehicle else []
    vehicle += ["--tyre", str(args.tyre)] if args.tyre else []
    with tempfile.TemporaryDirectory(prefix="tvhil-demo-") as folder:
        tmp = Path(folder)
        ctrl_cmd = ["run", *bus, *mode, *vehicle, "--controller", args.controller, "--summary-json", str(tmp / "tvc.json")]
        if args.controller_mu is not None:
            ctrl_cmd += ["--controller-mu", str(args.controller_mu)]
        if args.controller_config:
            ctrl_cmd += ["--controller-config", str(args.controller_config)]
        # the car's trace only for the KPIs: Parquet where pyarrow is installed (a 1 kHz CSV trace costs the car
        # more per control cycle than its plant: float formatting), else CSV
        trace = args.out or tmp / ("truth.parquet" if _have_pyarrow() else "truth.csv")
        sim_cmd = [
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
        _run_children(sim_cmd, ctrl_cmd, tmp, stop)
        vs = json.loads((tmp / "vehicle.json").read_text())
        cs = json.loads((tmp / "tvc.json").read_text())
        if merge is not None:
            from tvhil.telemetry.viewer import merge_rrd

            merge_rrd(merge[0], merge[1])
        return vs, cs, Trace.read(trace)


def _have_pyarrow() -> bool:
    """pyarrow is importable (the car can stream its trace as Parquet)."""
    import importlib.util

    return importlib.util.find_spec("pyarrow") is not None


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
        from tvhil.telemetry.viewer import spawn_viewer

        spawn_viewer(target.port)
        spec = f"connect=127.0.0.1:{target.port}"
    else:
        spec = f"connect={target.host}:{target.port}"
    sim_cmd += ["--rerun", spec, *ids]
    ctrl_cmd += ["--rerun", spec, *ids]
    return None


def _kpis(args: argparse.Namespace, trace: Any) -> dict[str, Any]:
    from tvhil.lab.evaluate import Case, trace_kpis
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


def _us(value: float | None) -> str:
    """A time in microseconds for the summary; "n/a" where there was no sample (None in a child's strict JSON)."""
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.0f} us"


def run(args: argparse.Namespace) -> int:
    """Run the demo and print the summary. SIGINT or SIGTERM cuts the maneuver short: everything is still written
    (no KPIs for a cut-short maneuver) and the exit status is 128 + the signal's number (130, 143)."""
    stop = stop_on_signals()
    if args.interface in (None, "virtual"):
        where = "both nodes in one process on python-can's virtual bus (no set-up needed; " \
                "--interface socketcan --channel vcan0 runs two OS processes over vcan)"
        vs, cs, car = _in_process(args, stop)
    else:
        if args.interface == "socketcan" and not args.channel:
            args.channel = "vcan0"
        where = f"two OS processes over {args.interface}" + (f" channel {args.channel}" if args.channel else "")
        vs, cs, car = _two_processes(args, stop)
    cut_by, signum = stop.signal_name, stop.signum
    kpis = None if cut_by else _kpis(args, car)
    from tvhil.node.linkreport import format_frames_table

    mode = "lockstep" if args.lockstep else "real time"
    print(f"tvhil demo: {args.maneuver} at {args.speed:g} km/h, mu {args.mu}, controller {args.controller}, {mode}, {where}")
    print(f"  simulated {vs.get('sim_time_s', float('nan')):.2f} s in {vs['cycles']} control cycles of {args.period * 1e3:g} ms")
    print("  frames per message:")
    for line in format_frames_table(vs, cs):
        print("  " + line)
    e2e = {**{f"car<-{k}": v for k, v in vs["e2e_errors"].items()}, **{f"tvc<-{k}": v for k, v in cs["e2e_errors"].items()}}
    print(f"  E2E errors: {e2e if e2e else 'none'}; commands rejected by the inverters: {vs['commands_rejected'] or 'none'}")
    lat = vs["latency"]
    print(f"  round-trip latency (sensor frame out -> matching command in): p50 {_us(lat['p50_us'])}, "
          f"p99 {_us(lat['p99_us'])}, max {_us(lat['max_us'])} over {lat['n']} cycles")
    ans = vs.get("answer_after_period_start", {})
    if ans.get("n"):  # real time: the deadline's slack
        print(f"  command in after its period's start (deadline {_us(args.period * 1e6)}): p50 {_us(ans['p50_us'])}, "
              f"p99 {_us(ans['p99_us'])}, max {_us(ans['max_us'])}")
    skipped = vs.get("skipped_periods", 0)
    print(f"  misses {vs['misses']}; inverter fallbacks {vs['fallback_events']} ({vs['fallback_cycles']} cycles); "
          f"controller safe-state entries {cs['degraded_events']}"
          + (f"; periods skipped after car overruns {skipped}" if skipped else ""))
    st = cs["step_time"]
    print(f"  controller step time p50 {_us(st['p50'])}, p99 {_us(st['p99'])}")
    if kpis is None:
        print(f"  KPIs: none, the maneuver was cut short by {cut_by} at {vs.get('sim_time_s', float('nan')):.2f} s")
    else:
        print("  KPIs: " + _kpi_line(kpis))
    for who, tel in (("car", vs.get("telemetry")), ("controller", cs.get("telemetry"))):
        if tel:
            print(f"  telemetry ({who}): rerun {tel['target']}, recording {tel['recording_id']}, {tel['rows_sent']} rows "
                  f"sent, {tel['dropped']} dropped" + (" (viewer not reachable)" if tel.get("viewer_reachable") is False else ""))
    if args.rerun.mode == "save" and args.interface not in (None, "virtual"):
        print(f"  recording: {args.rerun.path} (both processes' recordings merged, recording id {args.recording_id})")
    write_json(args.summary_json, {"vehicle": vs, "controller": cs, "kpis": kpis, "stopped_by": cut_by})
    if signum is not None:
        print(f"tvhil: stopped by {cut_by}", file=sys.stderr)
        return 128 + signum
    if vs["fallback_events"] and args.lockstep and not (args.faults or args.fault):
        raise UsageError("the inverters fell back during a lockstep run: the controller did not answer")
    return 0
