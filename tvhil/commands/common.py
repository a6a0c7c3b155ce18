"""Options and helpers shared by several subcommands (vehicle file, controller choice, number parsing)."""

from __future__ import annotations

import argparse
import math
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from tvhil.config import bounds
from tvhil.config.bounds import Range, shown
from tvhil.errors import UsageError
from tvhil.config.vehicle import VehicleParams, load_vehicle

if TYPE_CHECKING:
    from tvhil.node.clock import Clock
    from tvhil.can.codec import Codec
    from tvhil.can.faults import FaultPlan, FaultyPort
    from tvhil.can.transport import BusConfig, Port

from tvhil.control.factory import CONTROLLERS, make_controller

__all__ = ["CONTROLLERS", "make_controller"]


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{shown(text)}: not a number") from None


def number_in(accepted: Range | Callable[[], Range]) -> Callable[[str], float]:
    """argparse type: a number inside ``accepted`` (a :class:`~tvhil.config.bounds.Range`, or a function giving one,
    called only when an option is parsed: the DBC-derived ranges); a refused one is one error line ``tvhil: error:
    --OPTION VALUE: must be in [lo, hi] unit (reason)``."""

    def parse(text: str) -> float:
        v = _float(text)
        why = (accepted if isinstance(accepted, Range) else accepted()).problem(v)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{shown(text)}: {why}")
        return v

    return parse


def integer_in(accepted: Range) -> Callable[[str], int]:
    """argparse type: a whole number inside ``accepted``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{shown(text)}: not a whole number") from None
        why = accepted.problem(v)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{shown(text)}: {why}")
        return v

    return parse


#: argparse types: a finite number >= 0; a finite number > 0
non_negative = number_in(Range(0.0, math.inf, "", "", hi_open=True))
positive = number_in(Range(0.0, math.inf, "", "", lo_open=True, hi_open=True))
#: argparse type of a maneuver's speed, km/h (range from the DBC)
speed_kph = number_in(bounds.speed_kph)
#: argparse type of a friction coefficient (a road's, the controller's prior)
friction = number_in(bounds.MU)
#: argparse type of a CAN bit rate, bit/s
bitrate = integer_in(bounds.BITRATE)
#: argparse type of a count of at least one (``--record-every``, ``--jobs``)
at_least_one = integer_in(Range(1, math.inf, "", ""))
#: argparse type of ``--recover-after``: good cycles before the controller leaves its safe state
recover_after = integer_in(Range(1, math.inf, "cycles", "with 0 the safe state would be left while the inputs are "
                                 "still bad"))


def period_type(step_s: float | None = None) -> Callable[[str], float]:
    """argparse type of ``--period``, s: inside :func:`tvhil.config.bounds.period_s`; with ``step_s`` (the simulated
    plant's integration step) also a whole multiple of it."""
    inside = number_in(bounds.period_s)

    def parse(text: str) -> float:
        v = inside(text)
        if step_s is not None and abs(v / step_s - round(v / step_s)) > 1e-9:
            raise argparse.ArgumentTypeError(f"{shown(text)}: must be a whole multiple of the simulated plant's "
                                             f"{step_s * 1e3:g} ms step")
        return v

    return parse


#: the figure formats a plot may be written in (matplotlib picks the format by the suffix)
PLOT_SUFFIXES = (".png", ".svg", ".pdf")


def plot_file(text: str) -> Path:
    """argparse type of a plot output: an :func:`output_file` whose suffix is one of :data:`PLOT_SUFFIXES` (a
    folder or a name without a suffix is refused, not written as ``NAME.png``)."""
    path = output_file(text)
    if path.suffix.lower() not in PLOT_SUFFIXES:
        what = f"{path.suffix!r} is not a plot format" if path.suffix else "has no suffix"
        raise argparse.ArgumentTypeError(f"{shown(text)}: {what} (a plot is written as one of "
                                         f"{', '.join(PLOT_SUFFIXES)})")
    return path


def _parent_problem(path: Path) -> str | None:
    """Why the folder ``path`` goes into cannot take it (None when it can): missing, or not a folder."""
    parent = path.parent
    if not parent.is_dir():
        return f"its folder {parent} {'is not a folder' if parent.exists() else 'does not exist'} (it is not created)"
    return None


def _output_problem(path: Path) -> str | None:
    """Why ``path`` cannot be an output file (None when it can): it is a folder, or its folder is missing."""
    if not str(path) or path.is_dir():
        return "is a folder, not a file"
    return _parent_problem(path)


def output_folder(path: Path, option: str = "--out") -> Path:
    """Create the output folder ``path`` if it is not there; only its last component is created (its parent must
    exist, as for every output file).

    Raises:
        UsageError: ``path`` is a file, its parent is missing or not a folder, or it cannot be created.
    """
    if path.exists() and not path.is_dir():
        raise UsageError(f"{option} {path}: is a file, not a folder")
    why = _parent_problem(path)
    if why is not None:
        raise UsageError(f"{option} {path}: {why}")
    try:
        path.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot create: {exc.strerror}") from None
    return path


def output_file(text: str) -> Path:
    """argparse type of an output file: its folder must exist (nothing is created) and it must not be a folder, so
    a bad output path fails before any work, not after it."""
    why = _output_problem(Path(text)) if text else "an empty file name"
    if why is not None:
        raise argparse.ArgumentTypeError(f"{shown(text)}: {why}")
    return Path(text)


def distinct_files(inputs: dict[str, Path | None], outputs: dict[str, Path | None]) -> None:
    """Refuse two outputs that name the same file (one would overwrite the other) and an output that names an
    input (it would be overwritten before or while it is read); keys are the options, for the error line.

    Raises:
        UsageError: naming both options and the file.
    """
    seen: dict[Path, str] = {}
    for option, path in inputs.items():
        if path is not None:
            seen.setdefault(path.resolve(), option)
    named_inputs = set(seen)
    for option, path in outputs.items():
        if path is None:
            continue
        where = path.resolve()
        other = seen.get(where)
        if other is not None:
            what = "is the input of" if where in named_inputs else "is also the output of"
            raise UsageError(f"{option} {path} {what} {other}: it would be overwritten")
        seen[where] = option


def add_vehicle_option(parser: argparse.ArgumentParser) -> None:
    """``--vehicle FILE``: vehicle parameter TOML (default: the shipped car); ``--tyre FILE.tir``: a Magic Formula
    5.2 tyre on all four wheels; ``--sensors default|ideal``: the simulated car's sensor errors."""
    parser.add_argument("--vehicle", type=Path, default=None, metavar="FILE", help="vehicle parameter TOML (default: shipped)")
    parser.add_argument("--tyre", type=Path, default=None, metavar="FILE.tir",
                        help="MF 5.2 tyre property file for all four wheels (default: the vehicle file's tyres)")
    parser.add_argument("--sensors", default="default", choices=("default", "ideal"),
                        help="the simulated car's sensor errors: the vehicle file's [sensors] (default) or none "
                             "(ideal, for model tests)")


def add_controller_options(parser: argparse.ArgumentParser, default: str = "lqr") -> None:
    """``--controller off|lqr|mpc`` and ``--controller-config FILE``."""
    parser.add_argument("--controller", default=default, metavar="NAME", help=f"{' | '.join(CONTROLLERS)} (default {default})")
    parser.add_argument("--controller-config", type=Path, default=None, metavar="FILE", help="controller TOML (default: shipped)")
    parser.add_argument("--controller-mu", type=friction, default=None, metavar="MU",
                        help=f"test option: the controller's prior friction for this run, {bounds.MU.for_help()} (default: its "
                             "config's, 1.0; it estimates the road's online). Results made with it are labelled so")


def vehicle_from(args: argparse.Namespace, *, drivable_tyre: bool = True) -> VehicleParams:
    """The vehicle parameters named by ``--vehicle``, with ``--tyre`` on all four wheels and ``--sensors``
    (``drivable_tyre=False``: a ``--tyre`` set that cannot carry a car is taken too, for ``tvhil model tyre``)."""
    from dataclasses import replace

    from tvhil.config.vehicle import with_tyre_file
    from tvhil.config.sensors import SensorParams

    path: Path | None = getattr(args, "vehicle", None)
    params = load_vehicle(path)
    tyre: Path | None = getattr(args, "tyre", None)
    if tyre is not None:
        params = with_tyre_file(params, tyre, drivable=drivable_tyre)
        if params.tyre.ignored:
            import sys

            print(f"tvhil: note: {tyre}: not used by tvhil (ignored): {', '.join(params.tyre.ignored)}", file=sys.stderr)
    if getattr(args, "sensors", "default") == "ideal":
        params = replace(params, sensors=SensorParams.ideal())
    return params


def add_bus_options(parser: argparse.ArgumentParser, default_interface: str | None = None) -> None:
    """``--interface``, ``--channel``, ``--bitrate`` (python-can's names; unset ones come from python-can's config)."""
    d = f" (default {default_interface})" if default_interface else " (default: python-can config, else socketcan)"
    parser.add_argument("--interface", default=default_interface, metavar="NAME", help="python-can interface" + d)
    parser.add_argument("--channel", default=None, metavar="CH", help="channel, e.g. vcan0, can0, a virtual bus name")
    parser.add_argument("--bitrate", type=bitrate, default=None, metavar="BPS",
                        help=f"bit rate for hardware interfaces, {bounds.BITRATE.for_help()}")


def bus_config_from(args: argparse.Namespace) -> BusConfig:
    """The :class:`~tvhil.can.transport.BusConfig` named by the bus options."""
    from tvhil.can.transport import BusConfig

    return BusConfig(interface=args.interface, channel=args.channel, bitrate=args.bitrate)


def add_link_options(parser: argparse.ArgumentParser, step_s: float | None = None) -> None:
    """Timing, logging and summary options shared by ``tvhil sim``, ``tvhil run`` and ``tvhil demo``; ``step_s``:
    the simulated plant's step, which ``--period`` must be a whole multiple of (commands that run the plant)."""
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="advance only on the controller's answer (deterministic; default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="pace by the wall clock")
    multiple = f", a whole multiple of {step_s * 1e3:g} ms" if step_s else ""
    parser.add_argument("--period", type=period_type(step_s), default=0.01, metavar="S",
                        help=f"control period, s (default 0.01; {bounds.period_s().for_help()}{multiple})")
    parser.add_argument("--log", type=output_file, default=None, metavar="FILE",
                        help="write every frame sent and received (.log candump, .asc, .blf, ...)")
    parser.add_argument("--summary-json", type=output_file, default=None, metavar="FILE",
                        help="write the run's counters as JSON")


class StopEvent(threading.Event):
    """Set when a run must stop: by SIGINT or SIGTERM (:attr:`signum` says which, the first one), or with
    ``--stdin-control`` by a line on stdin or its end (:attr:`stdin_closed` is set at the end)."""

    def __init__(self) -> None:
        super().__init__()
        self.signum: int | None = None
        self.stdin_closed = threading.Event()

    @property
    def signal_name(self) -> str | None:
        """``"SIGINT"``, ``"SIGTERM"`` or None (not stopped by a signal)."""
        import signal

        return None if self.signum is None else signal.Signals(self.signum).name


def stop_on_signals(stdin: bool = False) -> StopEvent:
    """A :class:`StopEvent` set by SIGINT or SIGTERM (so loops stop cleanly and flush their logs) and, with
    ``stdin``, by every line on stdin and its end (a parent process such as ``tvhil demo`` stops the run that way:
    nothing is lost to a signal that arrives while the child is still starting, and a parent that dies closes the
    pipe, so the child never outlives it)."""
    import signal

    ev = StopEvent()

    def handler(signum: int, _frame: object) -> None:
        if ev.signum is None:
            ev.signum = signum
        ev.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    if stdin:
        import sys

        def watch() -> None:
            for _line in sys.stdin:
                ev.set()
            ev.stdin_closed.set()
            ev.set()

        threading.Thread(target=watch, name="tvhil-stdin-control", daemon=True).start()
    return ev


def add_stdin_control_option(parser: argparse.ArgumentParser, what: str = "") -> None:
    """``--stdin-control``: the run stops at a line on stdin or at its end (how ``tvhil demo`` drives its
    children); ``what`` adds to the help text."""
    parser.add_argument("--stdin-control", action="store_true",
                        help="for a parent process: stop at a line on stdin or at its end" + what)


def write_json(path: Path | None, data: object) -> None:
    """Write ``data`` as strict JSON to ``path`` (if given): NaN and infinities as null (:mod:`tvhil.strict_json`)."""
    if path is None:
        return
    from tvhil.strict_json import dumps

    try:
        path.write_text(dumps(data, indent=2, default=str))
    except OSError as exc:
        raise UsageError(f"{path}: cannot write: {exc.strerror}") from None


def add_fault_options(parser: argparse.ArgumentParser) -> None:
    """``--faults FILE``, ``--fault SPEC`` (repeatable) and ``--fault-seed N`` (see :mod:`tvhil.can.faults`)."""
    parser.add_argument("--faults", type=Path, default=None, metavar="FILE", help="fault-injection plan (TOML)")
    parser.add_argument("--fault", action="append", default=None, metavar="SPEC",
                        help="inject a fault: KIND[:MESSAGE][,p=P,start=S,end=S,delay=N,bits=N,frames=N,node=car|tvc] (docs/faults.md)")
    parser.add_argument("--fault-seed", type=int, default=None, metavar="N", help="seed of the fault plan")


def fault_plan_from(args: argparse.Namespace) -> FaultPlan:
    """The :class:`~tvhil.can.faults.FaultPlan` named by the fault options."""
    from tvhil.can.faults import plan_from_options

    return plan_from_options(args.faults, args.fault, args.fault_seed)


def wrap_faults(port: Port, plan: FaultPlan, codec: Codec, clock: Clock, period_s: float) -> Port | FaultyPort:
    """``port`` behind a fault injector when ``plan`` has rules, else ``port`` itself."""
    if not plan:
        return port
    from tvhil.can.faults import FaultyPort

    return FaultyPort(port, plan, codec, clock.now, period_s)


# ------------------------------------------------------------------------------------------ telemetry (Rerun)
if TYPE_CHECKING:
    from tvhil.telemetry.target import RerunTarget
    from tvhil.telemetry.sink import TelemetrySink


def rerun_target_arg(text: str) -> RerunTarget:
    """argparse type of ``--rerun``: a :class:`~tvhil.telemetry.target.RerunTarget` (neither Rerun nor
    :mod:`tvhil.telemetry.rerun_sink` is imported until a sink is made)."""
    from tvhil.telemetry.target import parse_rerun_target

    try:
        target = parse_rerun_target(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    why = _output_problem(target.path) if target.path is not None else None
    if why is not None:  # a missing folder is refused here, before any work, rather than created
        raise argparse.ArgumentTypeError(f"{shown(text)}: {why}")
    return target


def add_rerun_options(parser: argparse.ArgumentParser) -> None:
    """``--rerun spawn[=PORT] | connect[=HOST:PORT] | save=FILE.rrd | off`` and ``--recording-id ID``."""
    parser.add_argument("--rerun", type=rerun_target_arg, default="off", metavar="TARGET",
                        help="telemetry to Rerun: spawn[=PORT] (start a local viewer), connect[=HOST:PORT] "
                             "(default 127.0.0.1:9876), save=FILE.rrd, off (default)")
    parser.add_argument("--recording-id", type=recording_id_arg, default=None, metavar="ID",
                        help="Rerun recording id; give every process of one run the same (default: a fresh UUID)")


def recording_id_arg(text: str) -> str:
    """``--recording-id``: any text but an empty or blank one (which would silently become a fresh UUID, so the
    processes of one run would not share it)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: an empty id (leave the option out for a fresh UUID)")
    return text


def telemetry_sink_from(args: argparse.Namespace, *, timeline: str = "sim_time", time_kind: str = "duration",
                        wall_time: bool = False) -> "TelemetrySink":
    """The telemetry sink named by ``--rerun`` (a :class:`~tvhil.telemetry.sink.NullSink` when off); ``timeline`` and
    ``time_kind`` say what the times given to it are (``log_time`` and ``timestamp`` for a CAN log's stamps)."""
    from tvhil.telemetry.sink import NullSink

    target = getattr(args, "rerun", None)
    if target is None or not target.enabled:
        return NullSink()
    from tvhil.telemetry.rerun_sink import RerunSink

    return RerunSink(target, recording_id=getattr(args, "recording_id", None), timeline=timeline,
                     time_kind=time_kind, wall_time=wall_time)


def close_telemetry(sink: object) -> dict[str, object] | None:
    """Close ``sink``; its counters (None for a sink without them), with one line on stderr when it dropped data."""
    import sys

    close = getattr(sink, "close", None)
    if close is not None:
        close()
    summary = getattr(sink, "summary", None)
    if summary is None:
        return None
    out: dict[str, object] = summary()
    if out.get("dropped"):
        print(f"tvhil: telemetry: {sink.summary_line()}", file=sys.stderr)  # type: ignore[attr-defined]
    return out


def serve_until_stopped(node: Any, port: Any, sink: Any, args: argparse.Namespace, stop: threading.Event) -> dict[str, Any]:
    """Run a controller node until SIGINT/SIGTERM or ``--duration``; close the port and the telemetry (flushing
    both), write ``--summary-json``; returns the node's summary."""
    import time

    t_end = None if args.duration is None else time.monotonic() + args.duration

    def should_stop() -> bool:
        return stop.is_set() or (t_end is not None and time.monotonic() >= t_end)

    try:
        node.run(should_stop)
    finally:
        port.close()
        telemetry = close_telemetry(sink)
    summary: dict[str, Any] = node.summary()
    if telemetry is not None:
        summary["telemetry"] = telemetry
    write_json(args.summary_json, summary)
    return summary
