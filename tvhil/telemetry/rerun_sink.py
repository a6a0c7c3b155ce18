"""Rerun behind the :class:`~tvhil.telemetry.sink.TelemetrySink` protocol: the one module that imports ``rerun``.

:class:`RerunSink` never blocks its caller, and no Rerun code runs in the caller's process. A node's call
(``scalars``/``points``/``strips``/``arrows``/``columns``) pickles its item (0.4-2 microseconds for the nodes'
dicts of floats) and appends the bytes to a bounded in-memory queue; every 256 items (or when the oldest is
``flush_interval_s`` old) the same call encodes the queue into one frame and writes it to a pipe without waiting
(about 10 microseconds plus the write; what a full pipe does not take stays queued and counts against the bound),
so no other thread takes the loop's GIL for it. A hand-off thread wakes once a second for what the callers left
behind. At the other end of the pipe is a **logging process** of its own (a fresh interpreter started by
the sink, at the lowest CPU priority, ``SCHED_IDLE`` and niceness +10, once started): it owns the
``RecordingStream``, the blueprint, the viewer probe and reconnects, and sends what it received in columns: the
scalar signals of one entity group (e.g. every ``tvc/...`` signal of the flush) as ONE Arrow record batch with one
time column (``send_record_batch``: one chunk per signal on Rerun's side), geometry with ``send_columns``. Rerun's
calls (tens of milliseconds each), its encoding and its file or network I/O so never hold the loop's GIL, and the
scheduler gives the loop's threads the CPU first.

What gets dropped is counted, never waited for:

- ``dropped_queue_full``: the queue was at ``max_queue`` items (the logging process fell behind: a slow viewer or
  machine; the pipe is full and the hand-off thread waits on it, never the loop);
- ``dropped_unreachable``: the viewer's port did not accept a TCP connection (no viewer, or it was killed); the
  logging process probes it every ``probe_interval_s`` and resumes sending when a viewer is back;
- ``dropped_logger_lost``: handed to a logging process that died or was killed at the close timeout;
- ``dropped_after_close``, and ``dropped_unserializable`` (an item that does not pickle).

The logging process lives and dies with its owner: :meth:`RerunSink.close` hands over the rest, and returns once
the process has sent it, flushed, closed the file and exited (bounded by ``close_timeout_s``, after which it is
killed), so a saved recording is complete when ``close`` returns. The process runs in a process group of its own
(a Ctrl-C on the terminal reaches only the owner, whose signal handler stops the loop and closes the sink) but in
the owner's session (with Linux autogroup the CPU is shared between sessions first, so its priority counts
against the loop's threads). If the owner exits without closing, or is killed, the process sees the pipe close
(or its parent change), sends what it has, closes the recording and exits; a watchdog bounds that too. Open sinks
are closed at interpreter exit.

Targets (``--rerun``): ``spawn[=PORT]`` (start a local viewer unless one already listens on the port, then stream
to it), ``connect[=HOST:PORT]`` (stream to a running viewer; default ``127.0.0.1:9876``), ``save=FILE.rrd`` (write a
recording file), ``off``. Every process of one run logs to the application id ``tvhil`` and the same recording id
(``--recording-id``), so the viewer shows one recording. Time lines: ``sim_time`` (simulated time, the default),
``log_time`` (a CAN log's time stamps, for replay: ``timeline="log_time"``), and optionally ``wall_time``.
Non-finite values are sent as nulls (no point: a plot shows a gap).

Rerun 0.41 API used: ``RecordingStream`` (``save``, ``connect_grpc``, ``send_blueprint``, ``send_record_batch``,
``send_columns``, ``log(static=True)``, ``flush``, ``disconnect``), ``rerun.blueprint``, ``rerun.chunk.RrdReader`` to
read a recording back, and the bundled CLI (``python -m rerun_cli``: viewer, ``rrd merge``, ``--screenshot-to``).
"""

from __future__ import annotations

import atexit
import inspect
import itertools
import json
import marshal
import math
import os
import pickle
import select
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
import weakref
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from tvhil.errors import TvhilError
from tvhil.telemetry.target import DEFAULT_HOST, DEFAULT_PORT
from tvhil.telemetry.target import RerunTarget as RerunTarget  # re-exported: the option lives in tvhil.telemetry.target
from tvhil.telemetry.target import parse_rerun_target as parse_rerun_target
from tvhil.telemetry.sink import Point2, Rgb

APPLICATION_ID = "tvhil"
Array = NDArray[np.float64]


# ------------------------------------------------------------------------------------------- the viewer
def port_open(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections on ``host:port`` (the viewer's gRPC server)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def rerun_cli() -> list[str]:
    """The command line of the Rerun CLI/viewer that ships with the installed rerun-sdk (same version): its binary
    itself (so a process started from it is the viewer, not a wrapper), else ``python -m rerun_cli``."""
    try:
        import rerun_cli as _cli

        exe = Path(_cli.__file__).with_name("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return [str(exe)]
    except ImportError:
        pass
    return [sys.executable, "-m", "rerun_cli"]


def spawn_viewer(port: int = DEFAULT_PORT, *, headless: bool = False, wait_s: float = 15.0,
                 started: list[subprocess.Popen[bytes]] | None = None) -> bool:
    """Start a local viewer listening on ``127.0.0.1:port`` unless one already does; True once it listens.

    The viewer runs detached (it outlives this process, like ``rerun`` started by hand); the process started, if
    any, is appended to ``started`` (so a caller such as the benchmark can stop it). ``headless`` runs it without
    a window (the gRPC server still takes data): benchmarks and machines without a display.
    """
    if port_open(DEFAULT_HOST, port):
        return True
    import shutil

    nice = [shutil.which("nice") or "nice", "-n", "10"] if shutil.which("nice") else []  # the loop comes first
    cmd = nice + rerun_cli() + ["--port", str(port), "--bind", DEFAULT_HOST, "--hide-welcome-screen"]
    if headless:
        cmd.append("--headless")
    env = dict(os.environ, RERUN_APP_ONLY="true")
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, env=env)
    except OSError:
        return False
    _nice_autogroup(proc.pid, 10)
    if started is not None:
        started.append(proc)
    t_end = time.monotonic() + wait_s
    while time.monotonic() < t_end:
        if port_open(DEFAULT_HOST, port):
            return True
        time.sleep(0.1)
    return False


def _nice_autogroup(pid: int, niceness: int) -> None:
    """Lower the CPU weight of ``pid``'s session (Linux autogroup: with it on, the scheduler shares the CPU between
    sessions first, and a nice value only counts inside its own session; the viewer runs in a session of its own).
    Best effort."""
    try:
        Path(f"/proc/{pid}/autogroup").write_text(str(niceness))
    except OSError:
        pass


def merge_rrd(inputs: Sequence[Path], output: Path, timeout_s: float = 120.0) -> None:
    """``rerun rrd merge`` the recordings ``inputs`` into ``output`` (one recording when they share an id)."""
    existing = [str(p) for p in inputs if p.exists() and p.stat().st_size > 0]
    if not existing:
        raise TvhilError(f"{output}: nothing to merge (no recording was written)")
    proc = subprocess.run(rerun_cli() + ["rrd", "merge", "-o", str(output), *existing], capture_output=True,
                          text=True, timeout=timeout_s)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit status {proc.returncode}"
        raise TvhilError(f"rerun rrd merge into {output} failed: {tail}")


# ----------------------------------------------------------------------------------------------- styles
#: entity path -> (legend name, colour) for the signals that share a plot
STYLE: dict[str, tuple[str, Rgb]] = {
    "vehicle/state/r_rps": ("r (truth)", (66, 133, 244)),
    "tvc/r_ref_rps": ("r_ref", (255, 152, 0)),
    "tvc/yaw_rate_rps": ("r (measured)", (120, 190, 255)),
    "vehicle/state/beta_rad": ("beta (truth)", (66, 133, 244)),
    "tvc/beta_est_rad": ("beta (estimate)", (233, 30, 99)),
    "vehicle/state/vy_mps": ("vy (truth)", (66, 133, 244)),
    "tvc/vy_est_mps": ("vy (estimate)", (233, 30, 99)),
    "vehicle/road/mu_left": ("mu left (truth)", (66, 133, 244)),
    "vehicle/road/mu_right": ("mu right (truth)", (120, 190, 255)),
    "tvc/mu_est": ("mu (estimate)", (233, 30, 99)),
    "tvc/t_rl_cmd_nm": ("T_RL cmd", (0, 188, 212)),
    "tvc/t_rr_cmd_nm": ("T_RR cmd", (255, 87, 34)),
    "vehicle/motor/t_rl_nm": ("T_RL applied", (0, 120, 140)),
    "vehicle/motor/t_rr_nm": ("T_RR applied", (170, 50, 20)),
    "tvc/t_rl_max_nm": ("T_RL max", (130, 220, 230)),
    "tvc/t_rl_min_nm": ("T_RL min", (130, 220, 230)),
    "tvc/t_rr_max_nm": ("T_RR max", (255, 180, 150)),
    "tvc/t_rr_min_nm": ("T_RR min", (255, 180, 150)),
    "tvc/mz_demand_nm": ("M_z demand", (255, 193, 7)),
    "tvc/mz_achieved_nm": ("M_z achieved (allocated)", (76, 175, 80)),
    "vehicle/motor/mz_rear_nm": ("M_z achieved (truth)", (156, 39, 176)),
    **{f"vehicle/wheel/{w}/{q}": (f"{w.upper()} {q.split('_')[0]}", c)
       for w, c in (("fl", (66, 133, 244)), ("fr", (76, 175, 80)), ("rl", (255, 152, 0)), ("rr", (233, 30, 99)))
       for q in ("fz_n", "alpha_rad", "fx_n", "fy_n", "kappa", "omega_rps")},
}

#: entity paths the default blueprint shows (tests check that a recording holds each of them)
YAW_PLOT = ["vehicle/state/r_rps", "tvc/r_ref_rps", "tvc/yaw_rate_rps"]
TORQUE_PLOT = ["tvc/t_rl_cmd_nm", "tvc/t_rr_cmd_nm", "vehicle/motor/t_rl_nm", "vehicle/motor/t_rr_nm",
               "tvc/t_rl_min_nm", "tvc/t_rl_max_nm", "tvc/t_rr_min_nm", "tvc/t_rr_max_nm"]
BOUNDS_PLOT = ["tvc/motor_bound_rl_nm", "tvc/motor_bound_rr_nm", "tvc/power_bound_rl_nm", "tvc/power_bound_rr_nm",
               "tvc/friction_bound_rl_nm", "tvc/friction_bound_rr_nm"]
BETA_PLOT = ["vehicle/state/beta_rad", "tvc/beta_est_rad"]
VY_PLOT = ["vehicle/state/vy_mps", "tvc/vy_est_mps"]
MU_PLOT = ["vehicle/road/mu_left", "vehicle/road/mu_right", "tvc/mu_est"]
MZ_PLOT = ["tvc/mz_demand_nm", "tvc/mz_achieved_nm", "vehicle/motor/mz_rear_nm"]
SOLVER_PLOT = ["tvc/solver_status", "tvc/solver_iterations", "tvc/mode", "tvc/faults"]
TIMING_PLOT = ["tvc/solve_time_us", "tvc/step_time_us"]
STEER_PLOT = ["vehicle/driver/steer_wheel_rad"]
VX_PLOT = ["vehicle/state/vx_mps"]
TSUM_PLOT = ["vehicle/driver/torque_sum_nm"]
CAN_PLOT = ["can/latency_us"]
CAN_RATE_PLOT = ["can/rate"]
CAN_ERR_PLOT = ["can/counters/e2e_errors", "can/counters/misses", "can/counters/fallback",
                "can/counters/commands_rejected"]
TYRE_FZ_PLOT = [f"vehicle/wheel/{w}/fz_n" for w in ("fl", "fr", "rl", "rr")]
TYRE_ALPHA_PLOT = [f"vehicle/wheel/{w}/alpha_rad" for w in ("fl", "fr", "rl", "rr")]
TYRE_KAPPA_PLOT = [f"vehicle/wheel/{w}/kappa" for w in ("fl", "fr", "rl", "rr")]
TOPDOWN = "vehicle/topdown"


def default_blueprint(window_s: float | None = 10.0, timeline: str = "sim_time") -> Any:
    """The default layout sent with every recording.

    Left: the top-down view (cones, driven path, the car with its wheels and tyre-force arrows) over the driver
    inputs and the CAN health. Right, a grid: r and r_ref, the rear torques with their bounds, sideslip truth vs
    estimate (beta and vy), M_z demanded and achieved, the solver, tyre loads and slip angles. ``window_s``: the
    plots show the last ``window_s`` seconds before the time cursor, and the cursor follows the newest data (a
    scrolling window while live; opening a file shows its end); None shows everything.
    """
    import rerun.blueprint as rrb

    ranges: Any = None
    if window_s is not None:
        ranges = rrb.VisibleTimeRange(
            timeline,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )

    def plot(name: str, contents: Sequence[str]) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ /{c}/**" for c in contents],
                                  time_ranges=ranges, plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop))

    topdown = rrb.Spatial2DView(name="Top-down (x forward, y left)", origin=TOPDOWN, background=[24, 28, 32])
    left = rrb.Vertical(
        topdown,
        rrb.Tabs(plot("Steering wheel", STEER_PLOT), plot("T_sum", TSUM_PLOT), plot("Speed vx", VX_PLOT)),
        rrb.Tabs(plot("CAN latency", CAN_PLOT), plot("CAN rates", CAN_RATE_PLOT), plot("CAN errors", CAN_ERR_PLOT)),
        row_shares=[3, 2, 2],
    )
    right = rrb.Grid(
        plot("Yaw rate r vs r_ref", YAW_PLOT),
        rrb.Tabs(plot("Rear torques and bounds", TORQUE_PLOT), plot("Bounds: motor, power, friction", BOUNDS_PLOT)),
        rrb.Tabs(plot("Sideslip beta: truth vs estimate", BETA_PLOT), plot("vy: truth vs estimate", VY_PLOT),
                 plot("Friction mu: truth vs estimate", MU_PLOT)),
        plot("Yaw moment M_z", MZ_PLOT),
        rrb.Tabs(plot("Solver, mode, faults", SOLVER_PLOT), plot("Solve and step time", TIMING_PLOT)),
        rrb.Tabs(plot("Tyre F_z", TYRE_FZ_PLOT), plot("Slip angles", TYRE_ALPHA_PLOT),
                 plot("Slip ratios (wheel spin)", TYRE_KAPPA_PLOT)),
        grid_columns=2,
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=timeline, **_follow(rrb.TimePanel)),
        collapse_panels=False,
    )


def _follow(time_panel: Any) -> dict[str, Any]:
    """``play_state="following"`` where the SDK's ``TimePanel`` takes it (rerun 0.41-0.45; 0.46 dropped the
    argument, and its viewer follows a live stream by default)."""
    try:
        takes = "play_state" in inspect.signature(time_panel.__init__).parameters
    except (TypeError, ValueError):
        takes = False
    return {"play_state": "following"} if takes else {}


# ------------------------------------------------------------------------------------------------ the sink
@dataclass
class SinkStats:
    """Counters of a :class:`RerunSink` (items are calls; rows are values and geometry rows sent).

    ``accepted``, ``dropped_queue_full``, ``dropped_after_close``, ``dropped_unserializable``, ``handed_off`` and
    ``max_queue_seen`` are counted in the caller's process; the others come from the logging process (it reports
    them every flush and once more, complete, before it exits)."""

    accepted: int = 0
    dropped_queue_full: int = 0
    dropped_unreachable: int = 0
    dropped_after_close: int = 0
    dropped_logger_lost: int = 0
    dropped_unserializable: int = 0
    rows_sent: int = 0
    flushes: int = 0
    max_queue_seen: int = 0
    busy_s: float = 0.0
    max_call_s: float = 0.0
    viewer_reachable: bool | None = None
    errors: list[str] = field(default_factory=list)
    handed_off: int = 0
    handed_off_bytes: int = 0
    logger_received: int = 0
    logger_cpu_s: float = 0.0
    logger_pid: int | None = None
    logger_ready_s: float | None = None

    @property
    def dropped(self) -> int:
        """Every item that never reached Rerun."""
        return (self.dropped_queue_full + self.dropped_unreachable + self.dropped_after_close
                + self.dropped_logger_lost + self.dropped_unserializable)


# ----------------------------------------------------------------------------- the hand-off, on the wire
#: frame: u32 little-endian length of what follows, one kind byte, the body
_HDR = struct.Struct("<I")
_F_CONFIG = b"C"  # parent -> logger, first: pickled settings
_F_DATA = b"D"  # parent -> logger: marshal list of records (each one item, pickled by the node's call)
_F_END = b"E"  # parent -> logger: close (send the rest, flush, report, exit)
_F_STATS = b"S"  # logger -> parent: JSON counters
#: records per data frame: a caller hands the queue off when it holds this many (some 10 us to encode, a
#: non-blocking write of some 50 KiB)
_FRAME_RECORDS = 256
#: the hand-off thread's period: it only takes what callers left behind (records older than the flush interval,
#: frames a full pipe did not take) and reads the counters, so it needs the GIL rarely
_TICK_S = 1.0
#: asked-for capacity of the data pipe (Linux; the default 64 KiB would not absorb one flush)
_PIPE_BYTES = 1 << 20
_PICKLE = pickle.HIGHEST_PROTOCOL
_PIPE_BUF = 4096  # writes up to this size to a pipe are atomic (POSIX)
_MAX_PENDING = 50_000  # the logger sends early rather than hold more items than this


def _write_frame(fd: int, kind: bytes, body: bytes) -> None:
    """Write one frame to a blocking pipe (loops over partial writes, e.g. after a signal)."""
    head = _HDR.pack(len(body) + 1) + kind
    n = os.writev(fd, [head, body])
    if n == len(head) + len(body):
        return
    rest = memoryview(head + body)[n:]
    while rest:
        rest = rest[os.write(fd, rest):]


def _parse_frames(buf: bytearray) -> list[bytes]:
    """Complete frames at the start of ``buf`` (removed from it), as kind byte + body."""
    out: list[bytes] = []
    pos = 0
    while len(buf) - pos >= 5:
        (n,) = _HDR.unpack_from(buf, pos)
        if len(buf) - pos - 4 < n:
            break
        out.append(bytes(buf[pos + 4:pos + 4 + n]))
        pos += 4 + n
    if pos:
        del buf[:pos]
    return out


def _grow_pipe(fd: int) -> None:
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), _PIPE_BYTES)
    except (ImportError, OSError):
        pass


def _set_priority(niceness: int, idle: bool) -> None:
    """Set the CPU priority of every thread of this process (Linux: per thread, and Rerun's own threads exist by
    now; threads started later inherit it): the niceness, and the ``SCHED_IDLE`` policy (such a thread runs when
    no other thread of its session wants that CPU and is preempted at once when one wakes up) or back to the
    normal policy. Best effort: lowering the priority always works, raising it back only with the right to (root,
    ``RLIMIT_NICE``)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    policy = getattr(os, "SCHED_IDLE" if idle else "SCHED_OTHER", None)
    for tid in tids:
        for step in ("nice", "policy") if idle else ("policy", "nice"):
            try:
                if step == "nice":
                    os.setpriority(os.PRIO_PROCESS, tid, max(-20, min(19, niceness)))
                elif policy is not None:
                    os.sched_setscheduler(tid, policy, os.sched_param(0))
            except (AttributeError, OSError):
                pass


#: open sinks: closed at interpreter exit (so what is queued still reaches the file), forgotten in a forked child
_OPEN: "weakref.WeakSet[RerunSink]" = weakref.WeakSet()


def _close_open_sinks() -> None:
    for sink in list(_OPEN):
        sink.close()


def _forget_in_forked_child() -> None:
    for sink in list(_OPEN):
        sink._forget()
    _OPEN.clear()


atexit.register(_close_open_sinks)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_forked_child)


class RerunSink:
    """A non-blocking Rerun sink whose Rerun work runs in a logging process of its own (see the module docstring).

    Args:
        target: where to send (``save``, ``spawn``, ``connect``).
        recording_id: shared by every process of one run (default: a fresh UUID).
        timeline: the time line ``t_s`` is on (``sim_time``; ``log_time`` for replay).
        time_kind: ``duration`` (s from the start) or ``timestamp`` (s since the Unix epoch, e.g. a CAN log's
            time stamps); ``auto`` picks timestamp when the first time is past 1e9 s.
        wall_time: also stamp every row with the wall clock (time line ``wall_time``): it lines up processes that
            run in real time.
        blueprint: send :func:`default_blueprint` (True), a given blueprint (pickled to the logging process), or
            none (False/None).
        max_queue: bounded queue length in items (None: unbounded, for batch recordings that must be complete).
        flush_interval_s: how often the queue is handed to the logging process, and how often that sends.
        probe_interval_s: how often an unreachable viewer is probed again (and a reachable one re-checked).
        close_timeout_s: the longest :meth:`close` waits for the logging process (then it is killed).
        recording_name: shown in the viewer's recording list.
        start_timeout_s: the constructor waits up to this long for the logging process to have started Python,
            Rerun and its target (so its start-up does not compete with the loop that follows); 0: don't wait.
        logger_niceness: the logging process runs this much nicer than the caller once started;
        logger_sched_idle: and with Linux's ``SCHED_IDLE`` policy: the scheduler takes the CPU from it the moment
            a thread of the loop wakes up (with the niceness alone, a logging process that is running may keep its
            time slice, a millisecond or more); while the loop keeps every CPU busy it waits, and catches up
            when the loop idles or closes. Both: the loop wins the CPU on a busy machine.
    """

    #: scalar signals per record batch (the logging process's calls into Rerun)
    COLUMNS_PER_BATCH = 8

    def __init__(
        self,
        target: RerunTarget,
        *,
        recording_id: str | None = None,
        application_id: str = APPLICATION_ID,
        timeline: str = "sim_time",
        time_kind: str = "duration",
        wall_time: bool = False,
        blueprint: Any = True,
        max_queue: int | None = 200_000,
        flush_interval_s: float = 0.2,
        probe_interval_s: float = 1.0,
        close_timeout_s: float = 10.0,
        recording_name: str | None = None,
        start_timeout_s: float = 10.0,
        logger_niceness: int = 10,
        logger_sched_idle: bool = True,
    ) -> None:
        if not target.enabled:
            raise ValueError("RerunSink needs a target other than off (use NullSink)")
        if time_kind not in ("duration", "timestamp", "auto"):
            raise ValueError(f"time_kind must be duration, timestamp or auto, got {time_kind!r}")
        self.target = target
        self.recording_id = recording_id or str(uuid.uuid4())
        self.application_id = application_id
        self.timeline = timeline
        self.time_kind = time_kind
        self.wall_time = wall_time
        self.blueprint = blueprint
        self.max_queue = max_queue
        self.flush_interval_s = flush_interval_s
        self.probe_interval_s = probe_interval_s
        self.close_timeout_s = close_timeout_s
        self.recording_name = recording_name
        self.logger_niceness = logger_niceness
        self.logger_sched_idle = logger_sched_idle
        self.stats = SinkStats()
        self._q: deque[bytes] = deque()
        self._q_lock = threading.Lock()  # taken for an append and for swapping the queue out (never held longer)
        self._q_t0 = 0.0  # when the oldest record in the queue was queued
        self._w_lock = threading.Lock()  # one writer of the pipe at a time (callers only try it, never wait)
        self._out: deque[tuple[bytes, int]] = deque()  # encoded frames the pipe has not taken yet, with their records
        self._out_off = 0  # bytes of the first frame written
        self._out_records = 0
        self._cap = max_queue if max_queue is not None else -1
        self._drop_lock = threading.Lock()
        self._closed = False
        self._stop = threading.Event()
        self._deadline = math.inf
        self._local_errors: list[str] = []
        self._logger_errors: list[str] = []
        self._stats_in = bytearray()
        self._stats_eof = False
        self._ready = False
        self._final = False
        self._gone = False  # the logging process cannot take data (never started, exited, pipe broken)
        self._proc: subprocess.Popen[bytes] | None = None
        self._wfd = -1  # data pipe, our end
        self._rfd = -1  # counters pipe, our end
        self._t_start = time.monotonic()
        self._start_logger()
        if start_timeout_s > 0:
            self._wait_ready(start_timeout_s)
        self._thread = threading.Thread(target=self._feed, name="tvhil-rerun-handoff", daemon=True)
        self._thread.start()
        _OPEN.add(self)

    # ------------------------------------------------------------------------------ producer side (fast)
    def _put(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            with self._drop_lock:
                self.stats.dropped_after_close += 1
            return
        if len(self._q) + self._out_records >= self._cap >= 0:
            with self._drop_lock:
                self.stats.dropped_queue_full += 1
            return
        if self._gone:
            with self._drop_lock:
                self.stats.accepted += 1
                self.stats.dropped_logger_lost += 1
            return
        try:
            rec = pickle.dumps(item, _PICKLE)
        except Exception as exc:  # noqa: BLE001 - telemetry never raises into the loop
            with self._drop_lock:
                self.stats.dropped_unserializable += 1
                if self.stats.dropped_unserializable == 1:
                    self._error(f"{item[1]}: cannot be sent ({type(exc).__name__}: {exc})")
            return
        now = time.monotonic()
        with self._q_lock:
            q = self._q
            q.append(rec)
            n = len(q)
            if n == 1:
                self._q_t0 = now
        self.stats.accepted += 1
        if n >= _FRAME_RECORDS or now - self._q_t0 >= self.flush_interval_s:
            self._hand_off(wait=False)  # in the caller's thread: no other thread needs the GIL for it

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Queue ``values`` under ``entity/<name>`` at ``t_s`` (serialized right away: the mapping may change
        afterwards)."""
        if type(values) is not dict:
            values = dict(values)
        self._put(("s", entity, t_s, time.time() if self.wall_time else 0.0, values))

    def points(self, entity: str, t_s: float | None, xy: Sequence[Point2], *, color: Rgb | None = None,
               radius: float | None = None) -> None:
        """Queue 2-D points."""
        self._put(("p", entity, t_s, time.time() if self.wall_time else 0.0, list(xy), color, radius))

    def strips(self, entity: str, t_s: float | None, strips: Sequence[Sequence[Point2]], *,
               color: Rgb | None = None, width: float | None = None) -> None:
        """Queue 2-D line strips."""
        self._put(("l", entity, t_s, time.time() if self.wall_time else 0.0, [list(s) for s in strips], color, width))

    def arrows(self, entity: str, t_s: float | None, origins: Sequence[Point2], vectors: Sequence[Point2], *,
               color: Rgb | None = None) -> None:
        """Queue 2-D arrows."""
        self._put(("a", entity, t_s, time.time() if self.wall_time else 0.0, (list(origins), list(vectors)), color,
                   None))

    def columns(self, entity: str, t_s: NDArray[np.float64], values: Mapping[str, NDArray[np.float64]]) -> None:
        """Queue whole time series (sent as one chunk per signal)."""
        self._put(("c", entity, np.asarray(t_s, dtype=np.float64), 0.0,
                   {k: np.asarray(v, dtype=np.float64) for k, v in values.items()}))

    def close(self) -> None:
        """Stop taking data, hand over what is queued, and wait (at most ``close_timeout_s``, then the logging
        process is killed) until the logging process has sent it, flushed, closed the file and exited: a saved
        recording is complete when this returns."""
        if self._closed:
            return
        self._closed = True
        self._deadline = time.monotonic() + self.close_timeout_s
        self._stop.set()
        self._thread.join(max(0.0, self._deadline - time.monotonic()) + 0.5)
        proc = self._proc
        if self._thread.is_alive():
            self._error(f"the logging process did not finish within {self.close_timeout_s:g} s (killed)")
            self._kill()
            self._thread.join(2.0)
        if proc is not None:
            try:
                proc.wait(timeout=max(0.5, self._deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self._error(f"the logging process did not exit within {self.close_timeout_s:g} s (killed)")
                self._kill()
            if proc.returncode not in (None, 0) and not self._final:
                self._error(f"the logging process exited with status {proc.returncode}")
        with self._q_lock:
            late = len(self._q)  # appended by a caller racing with close
            self._q.clear()
        with self._drop_lock:
            self.stats.dropped_after_close += late
        s = self.stats
        s.dropped_logger_lost += max(0, s.handed_off - s.logger_received)
        self._close_fds()
        _OPEN.discard(self)

    def summary(self) -> dict[str, Any]:
        """JSON-able counters (target, recording id, accepted, dropped by cause, rows sent)."""
        s = self.stats
        return {
            "target": str(self.target), "recording_id": self.recording_id, "timeline": self.timeline,
            "accepted": s.accepted, "dropped": s.dropped, "dropped_queue_full": s.dropped_queue_full,
            "dropped_viewer_unreachable": s.dropped_unreachable, "dropped_after_close": s.dropped_after_close,
            "dropped_logger_lost": s.dropped_logger_lost, "dropped_unserializable": s.dropped_unserializable,
            "rows_sent": s.rows_sent, "flushes": s.flushes, "max_queue_seen": s.max_queue_seen,
            "handed_off": s.handed_off, "handed_off_bytes": s.handed_off_bytes,
            "thread_busy_s": s.busy_s, "logger_cpu_s": s.logger_cpu_s, "logger_pid": s.logger_pid,
            "logger_ready_s": s.logger_ready_s, "longest_rerun_call_ms": s.max_call_s * 1e3,
            "viewer_reachable": s.viewer_reachable, "errors": list(s.errors),
        }

    def summary_line(self) -> str:
        """One line for a command's output."""
        s = self.stats
        where = f"rerun {self.target}"
        extra = ""
        if s.viewer_reachable is False:
            extra = " (viewer not reachable)"
        return (f"{where}, recording {self.recording_id}: {s.accepted} items logged, {s.rows_sent} rows sent, "
                f"{s.dropped} dropped{extra}")

    @property
    def logger_pid(self) -> int | None:
        """The logging process's id (None if it could not be started)."""
        return self.stats.logger_pid

    # ------------------------------------------------------------------------------ the logging process
    def _error(self, text: str) -> None:
        self._local_errors.append(text)
        self.stats.errors = self._local_errors + self._logger_errors

    def _config(self) -> bytes:
        bp = self.blueprint if self.blueprint is True else (self.blueprint or None)
        cfg = {
            "target": self.target, "recording_id": self.recording_id, "application_id": self.application_id,
            "timeline": self.timeline, "time_kind": self.time_kind, "wall_time": self.wall_time,
            "blueprint": bp, "flush_interval_s": self.flush_interval_s, "probe_interval_s": self.probe_interval_s,
            "close_timeout_s": self.close_timeout_s, "recording_name": self.recording_name,
            "niceness": self.logger_niceness, "sched_idle": self.logger_sched_idle,
        }
        try:
            return pickle.dumps(cfg, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001 - a blueprint that does not pickle: the default one instead
            self._error(f"the blueprint could not be passed to the logging process ({exc}); sending the default")
            cfg["blueprint"] = True
            return pickle.dumps(cfg, protocol=pickle.HIGHEST_PROTOCOL)

    def _start_logger(self) -> None:
        """Start the logging process: a fresh interpreter (fork + exec: none of this process's threads or locks),
        in a process group of its own (a Ctrl-C on the terminal reaches this process only, which then closes it),
        reading the data pipe and writing counters on a second pipe."""
        config = self._config()
        d_r, d_w = os.pipe()
        s_r, s_w = os.pipe()
        _grow_pipe(d_w)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # the tvhil package's folder, for the fresh interpreter
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        code = "import sys; from tvhil.telemetry.rerun_sink import _logger_main; _logger_main(int(sys.argv[1]), int(sys.argv[2]))"
        try:
            # a process group of its own (a Ctrl-C reaches the terminal's foreground group only), in this session:
            # with Linux autogroup the CPU is shared between sessions first, and its niceness counts only inside
            # the session it is in, i.e. against the loop's threads
            self._proc = subprocess.Popen([sys.executable, "-P", "-c", code, str(d_r), str(s_w)],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, pass_fds=(d_r, s_w),
                                          process_group=0, env=env)
        except OSError as exc:
            self._error(f"could not start the logging process: {exc}")
            self._gone = True
            for fd in (d_w, s_r):
                os.close(fd)
            return
        finally:
            os.close(d_r)
            os.close(s_w)
        self._wfd, self._rfd = d_w, s_r
        os.set_blocking(s_r, False)
        self.stats.logger_pid = self._proc.pid
        try:
            _write_frame(d_w, _F_CONFIG, config)
        except OSError as exc:
            self._lost_logger(f"the logging process did not take its settings: {exc}")
        os.set_blocking(d_w, False)  # callers write to it: a full pipe must never make them wait

    def _wait_ready(self, timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while not self._ready and not self._gone and not self._stats_eof:
            left = t_end - time.monotonic()
            if left <= 0:
                break
            try:
                select.select([self._rfd], [], [], min(left, 0.5))
            except (OSError, ValueError):
                break
            self._read_counters()
            if self._proc is not None and self._proc.poll() is not None:
                self._read_counters()
                self._lost_logger(f"the logging process exited at start-up (status {self._proc.returncode})")

    def _read_counters(self) -> None:
        """Take the logging process's counter messages that have arrived (never waits)."""
        if self._rfd < 0:
            return
        while True:
            try:
                chunk = os.read(self._rfd, 65536)
            except BlockingIOError:
                break
            except OSError:
                self._stats_eof = True
                break
            if not chunk:
                self._stats_eof = True
                break
            self._stats_in += chunk
        for frame in _parse_frames(self._stats_in):
            if frame[:1] != _F_STATS:
                continue
            try:
                msg = json.loads(frame[1:])
            except ValueError:
                continue
            s = self.stats
            s.logger_received = int(msg["received"])
            s.dropped_unreachable = int(msg["dropped_unreachable"])
            s.rows_sent = int(msg["rows_sent"])
            s.flushes = int(msg["flushes"])
            s.busy_s = float(msg["busy_s"])
            s.max_call_s = float(msg["max_call_s"])
            s.viewer_reachable = msg["viewer_reachable"]
            s.logger_cpu_s = float(msg["cpu_s"])
            self._logger_errors = [str(e) for e in msg["errors"]]
            s.errors = self._local_errors + self._logger_errors
            if msg.get("ready") and not self._ready:
                self._ready = True
                s.logger_ready_s = time.monotonic() - self._t_start
            if msg.get("final"):
                self._final = True

    def _lost_logger(self, why: str) -> None:
        if not self._gone:
            self._gone = True
            self._error(why)

    def _feed(self) -> None:
        """The hand-off thread: every ``_TICK_S`` it reads the counters and hands off what the callers left behind;
        at close the rest, the end frame (waiting for the pipe, up to the close deadline), then the final counters."""
        try:
            while not self._stop.wait(_TICK_S):
                self._read_counters()
                if not self._gone and self._proc is not None and self._proc.poll() is not None:
                    self._read_counters()
                    self._lost_logger(f"the logging process exited during the run (status {self._proc.returncode})")
                if self._q and time.monotonic() - self._q_t0 >= self.flush_interval_s or self._out:
                    self._hand_off(wait=True)
            self._end()
        except Exception as exc:  # noqa: BLE001 - telemetry must never take the run down
            self._error(f"hand-off: {type(exc).__name__}: {exc}")

    def _hand_off(self, *, wait: bool) -> None:
        """Encode the queue into frames and write what the pipe takes now (never waits for it). A caller only tries
        the writer's lock (``wait=False``): if another thread is writing, the next call or the tick takes these."""
        if not self._w_lock.acquire(blocking=wait):
            return
        try:
            self._encode()
            self._write_out()
        except Exception as exc:  # noqa: BLE001 - never into the caller
            self._error(f"hand-off: {type(exc).__name__}: {exc}")
        finally:
            self._w_lock.release()

    def _encode(self) -> None:
        with self._q_lock:  # swap the queue out: the callers append to a fresh one meanwhile
            q, self._q = self._q, deque()
        n = len(q)
        if not n:
            return
        s = self.stats
        if n + self._out_records > s.max_queue_seen:
            s.max_queue_seen = n + self._out_records
        if self._gone:
            with self._drop_lock:
                s.dropped_logger_lost += n
            return
        records = iter(q)
        while n > 0:
            batch = list(itertools.islice(records, _FRAME_RECORDS))
            n -= len(batch)
            body = marshal.dumps(batch)
            self._out.append((_HDR.pack(len(body) + 1) + _F_DATA + body, len(batch)))
            self._out_records += len(batch)

    def _write_out(self) -> bool:
        """Write the encoded frames while the (non-blocking) pipe takes them; True once none is left."""
        out = self._out
        s = self.stats
        while out:
            frame, n = out[0]
            if not self._gone:
                try:
                    self._out_off += os.write(self._wfd, memoryview(frame)[self._out_off:])
                except BlockingIOError:  # the pipe is full: the logging process is behind
                    return False
                except OSError as exc:
                    self._lost_logger(f"handing data to the logging process: {exc}")
            if self._gone:
                with self._drop_lock:
                    s.dropped_logger_lost += self._out_records
                out.clear()
                self._out_records = self._out_off = 0
                return True
            if self._out_off >= len(frame):
                out.popleft()
                self._out_off = 0
                self._out_records -= n
                s.handed_off += n
                s.handed_off_bytes += len(frame)
        return True

    def _end(self) -> None:
        with self._w_lock:  # a caller's hand-off in progress finishes first (it never waits)
            self._encode()
            self._out.append((_HDR.pack(1) + _F_END, 0))
            while not self._write_out():
                left = self._deadline - time.monotonic()
                if left <= 0:
                    self._lost_logger("the logging process did not take the rest before the close timeout")
                    self._write_out()  # counts what is left as lost
                    break
                try:
                    select.select([], [self._wfd], [], min(left, 0.5))
                except (OSError, ValueError):
                    break
        if self._wfd >= 0:
            os.close(self._wfd)
            self._wfd = -1
        while not self._final and not self._stats_eof and self._rfd >= 0:
            left = self._deadline - time.monotonic()
            if left <= 0:
                break
            try:
                select.select([self._rfd], [], [], min(left, 0.5))
            except (OSError, ValueError):
                break
            self._read_counters()

    def _kill(self) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            proc.kill()
            proc.wait(timeout=5.0)
        except (OSError, subprocess.TimeoutExpired):
            pass

    def _close_fds(self) -> None:
        for name in ("_wfd", "_rfd"):
            fd = getattr(self, name)
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, -1)

    def _forget(self) -> None:
        """In a child forked from the process that owns this sink: let go of the pipes (so the logging process
        still sees its owner exit) and take no more data."""
        self._closed = True
        self._gone = True
        self._proc = None
        self._close_fds()


# ----------------------------------------------------------------------------- the logging process
def _logger_main(data_fd: int, stats_fd: int) -> None:
    """Entry point of the logging process started by :class:`RerunSink` (``python -c``; this module is the one
    that imports rerun, so the process's Rerun code lives here).

    Reads the settings, then data frames, from ``data_fd`` and writes counters to ``stats_fd``. It ends on the end
    frame, on end of file (the owner exited or was killed), or when its parent is gone; in each case it sends what
    it has, flushes and closes the recording. A watchdog thread exits the process if that takes longer than the
    close timeout after the owner is gone.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C is for the owner, which then closes us
    term = threading.Event()
    signal.signal(signal.SIGTERM, lambda _s, _f: term.set())  # finish early, still flushing
    parent = os.getppid()
    os.set_blocking(data_fd, False)
    buf = bytearray()
    cfg: dict[str, Any] | None = None
    t_end = time.monotonic() + 60.0
    while cfg is None:
        eof = _read_into(data_fd, buf, 1.0)
        for frame in _parse_frames(buf):
            if frame[:1] == _F_CONFIG:
                cfg = pickle.loads(frame[1:])
        if cfg is None and (eof or os.getppid() != parent or time.monotonic() > t_end):
            os._exit(2)
    assert cfg is not None
    w = _RerunWriter(cfg, stats_fd)
    threading.Thread(target=_watchdog, args=(w, parent), name="tvhil-rerun-watchdog", daemon=True).start()
    try:
        w.start()
        w.serve(data_fd, buf, parent, term)
    except Exception as exc:  # noqa: BLE001 - still close the recording and report
        w._error(f"logging process: {type(exc).__name__}: {exc}")
    finally:
        w.deadline = time.monotonic() + w.close_timeout_s
        _set_priority(w._base_nice, idle=False)  # the loop is over: finish quickly (where that is allowed)
        w._finish()
        w.report(final=True)
        os._exit(0)


def _read_into(fd: int, buf: bytearray, timeout_s: float) -> bool:
    """Wait up to ``timeout_s`` for data on the non-blocking ``fd``, append what is there to ``buf``; True at end of
    file."""
    try:
        ready, _, _ = select.select([fd], [], [], timeout_s)
    except InterruptedError:
        return False
    if not ready:
        return False
    for _ in range(64):  # at most 64 MiB per call: the data is sent on in between
        try:
            chunk = os.read(fd, 1 << 20)
        except BlockingIOError:
            return False
        if not chunk:
            return True
        buf += chunk
    return False


def _watchdog(w: "_RerunWriter", parent: int) -> None:
    """Exit the logging process when its owner is gone (or closing) and finishing takes too long."""
    grace = w.close_timeout_s + 2.0
    while True:
        time.sleep(0.5)
        now = time.monotonic()
        if w.deadline is None and os.getppid() != parent:
            w.deadline = now + grace
        if w.deadline is not None and now > w.deadline + 1.0:
            os._exit(3)


class _RerunWriter:
    """The logging process's side: owns the ``RecordingStream``, the blueprint, the viewer probe and reconnects,
    and turns batches of items into Arrow columns for Rerun."""

    COLUMNS_PER_BATCH = RerunSink.COLUMNS_PER_BATCH

    def __init__(self, cfg: Mapping[str, Any], stats_fd: int) -> None:
        self.target: RerunTarget = cfg["target"]
        self.recording_id: str = cfg["recording_id"]
        self.application_id: str = cfg["application_id"]
        self.timeline: str = cfg["timeline"]
        self.time_kind: str = cfg["time_kind"]
        self.wall_time: bool = cfg["wall_time"]
        self.blueprint: Any = cfg["blueprint"]
        self.flush_interval_s: float = cfg["flush_interval_s"]
        self.probe_interval_s: float = cfg["probe_interval_s"]
        self.close_timeout_s: float = cfg["close_timeout_s"]
        self.recording_name: str | None = cfg["recording_name"]
        self.niceness: int = cfg["niceness"]
        self.sched_idle: bool = cfg["sched_idle"]
        self.stats = SinkStats()
        self.received = 0
        self.deadline: float | None = None
        self._stats_fd = stats_fd
        os.set_blocking(stats_fd, False)
        self._base_nice = os.getpriority(os.PRIO_PROCESS, 0) if hasattr(os, "getpriority") else 0
        self._rec: Any = None
        self._connected = False
        self._styled: set[str] = set()
        self._next_probe = 0.0
        self._bp: Any = None
        self._fields: dict[str, Any] = {}

    def _error(self, text: str) -> None:
        if len(self.stats.errors) < 20:
            self.stats.errors.append(text)

    def report(self, *, ready: bool = False, final: bool = False) -> None:
        """Send the counters to the owner: non-blocking and atomic (one small write) while running, blocking for
        the final one."""
        s = self.stats
        msg = {
            "ready": ready, "final": final, "received": self.received, "dropped_unreachable": s.dropped_unreachable,
            "rows_sent": s.rows_sent, "flushes": s.flushes, "busy_s": s.busy_s, "max_call_s": s.max_call_s,
            "viewer_reachable": s.viewer_reachable, "cpu_s": time.process_time(),
            "errors": [e[:300] for e in s.errors[:8]],
        }
        body = json.dumps(msg).encode()
        try:
            if final:
                os.set_blocking(self._stats_fd, True)
                _write_frame(self._stats_fd, _F_STATS, body)
            elif len(body) + 5 <= _PIPE_BUF:
                os.write(self._stats_fd, _HDR.pack(len(body) + 1) + _F_STATS + body)
        except OSError:  # full (the owner reads later) or gone
            pass

    def start(self) -> None:
        """Open the recording and its target, then run nicer than the owner and tell it so."""
        try:
            self._open()
        except Exception as exc:  # noqa: BLE001 - telemetry must never take the run down
            self._error(f"opening {self.target}: {exc}")
            self._rec = None
        _set_priority(self._base_nice + self.niceness, idle=self.sched_idle)
        self.report(ready=True)

    def serve(self, fd: int, buf: bytearray, parent: int, term: threading.Event) -> None:
        """Receive until the end frame (or end of file, or the parent gone, or SIGTERM); send every
        ``flush_interval_s`` and what is left at the end (the caller then flushes and closes)."""
        pending: list[bytes] = []  # records, unpickled only when they can be sent
        next_send = time.monotonic() + self.flush_interval_s
        end = False
        while not end:
            now = time.monotonic()
            wait = min(0.5, max(0.0, next_send - now)) if pending else 0.5
            eof = _read_into(fd, buf, wait)
            for frame in _parse_frames(buf):
                kind = frame[:1]
                if kind == _F_DATA:
                    try:
                        records = marshal.loads(frame[1:])
                        self.received += len(records)
                        pending.extend(records)
                    except Exception as exc:  # noqa: BLE001 - a bad frame costs its items, not the recording
                        self._error(f"receiving: {type(exc).__name__}: {exc}")
                elif kind == _F_END:
                    end = True
            if eof or term.is_set() or os.getppid() != parent:
                end = True
            now = time.monotonic()
            if pending and (end or now >= next_send or len(pending) > _MAX_PENDING):
                self._drain(pending)
                pending = []
                next_send = now + self.flush_interval_s
                self.report()

    # ----------------------------------------------------------------------------------------- the target
    def _open(self) -> None:
        import rerun as rr

        rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        self._rec = rec
        bp = default_blueprint() if self.blueprint is True else (self.blueprint or None)
        self._bp = bp
        t = self.target
        if t.mode == "save":
            assert t.path is not None  # its folder exists: the CLI refuses a missing one (nothing is created)
            rec.save(t.path, default_blueprint=bp)
            self._connected = True
            self.stats.viewer_reachable = None
        else:
            if t.mode == "spawn":
                spawn_viewer(t.port)
            self._probe(force=True)
        if self.recording_name and self._connected:
            rec.send_recording_name(self.recording_name)

    def _probe(self, force: bool = False) -> bool:
        """(spawn/connect) Check the viewer's port every ``probe_interval_s``; connect when it (re)appears."""
        t = self.target
        if t.mode == "save":
            return True
        now = time.monotonic()
        if not force and now < self._next_probe:
            return bool(self.stats.viewer_reachable)
        self._next_probe = now + self.probe_interval_s
        up = port_open(t.host, t.port)
        self.stats.viewer_reachable = up
        if up and not self._connected and self._rec is not None:
            self._rec.connect_grpc(t.url)
            if self._bp is not None:
                self._rec.send_blueprint(self._bp, make_active=True, make_default=True)
            self._connected = True
        return up

    def _drain(self, records: list[bytes]) -> None:
        if self._rec is None or not self._probe():
            self.stats.dropped_unreachable += len(records)
            return
        self.stats.flushes += 1
        t0 = time.perf_counter()
        try:
            self._send(self._unpickle(records))
        except Exception as exc:  # noqa: BLE001
            self._error(f"sending: {type(exc).__name__}: {exc}")
        self.stats.busy_s += time.perf_counter() - t0

    def _unpickle(self, records: list[bytes]) -> list[tuple[Any, ...]]:
        try:
            return [pickle.loads(r) for r in records]
        except Exception:  # noqa: BLE001 - one by one: a record this process cannot load costs only itself
            items = []
            for r in records:
                try:
                    items.append(pickle.loads(r))
                except Exception as exc:  # noqa: BLE001
                    self._error(f"receiving: {type(exc).__name__}: {exc}")
            return items

    def _finish(self) -> None:
        rec = self._rec
        if rec is None:
            return
        left = max(1.0, (self.deadline or time.monotonic()) - time.monotonic() - 2.0)
        try:
            if self.target.mode == "save" or self.stats.viewer_reachable:
                rec.flush(timeout_sec=left)
        except Exception as exc:  # noqa: BLE001
            self._error(f"flush: {exc}")
        if self.target.mode == "save" or self.stats.viewer_reachable:
            try:
                rec.disconnect()
            except Exception as exc:  # noqa: BLE001
                self._error(f"disconnect: {exc}")

    # ----------------------------------------------------------------------------------------- sending
    def _indexes(self, t: Array, wall: Array | None) -> list[Any]:
        import rerun as rr

        kind = self.time_kind
        if kind == "auto":
            kind = self.time_kind = "timestamp" if len(t) and float(t[0]) > 1e9 else "duration"
        idx = [rr.TimeColumn(self.timeline, timestamp=t) if kind == "timestamp" else
               rr.TimeColumn(self.timeline, duration=t)]
        if wall is not None:
            idx.append(rr.TimeColumn("wall_time", timestamp=wall))
        return idx

    def _style_series(self, path: str) -> None:
        import rerun as rr

        if path in self._styled:
            return
        self._styled.add(path)
        style = STYLE.get(path)
        if style is None:
            parts = path.split("/")
            name = " ".join(parts[-2:]) if len(parts) > 3 else parts[-1]  # vehicle/wheel/fl/fz_n -> "fl fz_n"
            self._rec.log(path, rr.SeriesLines(names=name), static=True)
        else:
            self._rec.log(path, rr.SeriesLines(names=style[0], colors=[style[1]]), static=True)

    def _field(self, path: str) -> Any:
        """The Arrow field of one scalar signal (entity path and Rerun component metadata; cached)."""
        import pyarrow as pa

        f = self._fields.get(path)
        if f is None:
            f = self._fields[path] = pa.field(f"/{path}:Scalars:scalars", pa.float64(), metadata={
                "rerun:kind": "data", "rerun:entity_path": f"/{path}", "rerun:component": "Scalars:scalars",
                "rerun:archetype": "rerun.archetypes.Scalars", "rerun:component_type": "rerun.components.Scalar",
            })
        return f

    def _index_arrays(self, t: Array, wall: Array | None) -> tuple[list[Any], list[Any]]:
        import pyarrow as pa

        kind = self.time_kind
        if kind == "auto":
            kind = self.time_kind = "timestamp" if len(t) and float(t[0]) > 1e9 else "duration"
        ns = np.round(t * 1e9).astype(np.int64)
        typ = pa.timestamp("ns") if kind == "timestamp" else pa.duration("ns")
        fields = [pa.field(self.timeline, typ, metadata={"rerun:kind": "index", "rerun:index_name": self.timeline})]
        arrays = [pa.array(ns, type=typ)]
        if wall is not None:
            fields.append(pa.field("wall_time", pa.timestamp("ns"),
                                   metadata={"rerun:kind": "index", "rerun:index_name": "wall_time"}))
            arrays.append(pa.array(np.round(wall * 1e9).astype(np.int64), type=pa.timestamp("ns")))
        return fields, arrays

    def _send_table(self, entity: str, t: Array, wall: Array | None, columns: Sequence[tuple[str, Array]]) -> None:
        """Scalar signals sharing one time column as ONE Arrow record batch (one chunk per signal on Rerun's side):
        far cheaper than one ``send_columns`` per signal. Non-finite values become nulls (not logged)."""
        import pyarrow as pa

        if len(t) == 0 or not columns:
            return
        for k in range(0, len(columns), self.COLUMNS_PER_BATCH):
            fields, arrays = self._index_arrays(t, wall)
            n = 0
            for name, v in columns[k:k + self.COLUMNS_PER_BATCH]:
                path = f"{entity}/{name}"
                self._style_series(path)
                ok = np.isfinite(v)
                fields.append(self._field(path))
                arrays.append(pa.array(v, type=pa.float64(), mask=~ok))
                n += int(np.count_nonzero(ok))
            rb = pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))
            t0 = time.perf_counter()
            self._rec.send_record_batch(rb)
            self.stats.max_call_s = max(self.stats.max_call_s, time.perf_counter() - t0)
            self.stats.rows_sent += n

    def _send(self, items: list[tuple[Any, ...]]) -> None:
        scal: dict[str, tuple[list[float], list[float], list[Mapping[str, float]]]] = {}
        geo: dict[tuple[str, str], list[tuple[Any, ...]]] = {}
        for it in items:
            kind = it[0]
            if kind == "s":
                g = scal.get(it[1])
                if g is None:
                    g = scal[it[1]] = ([], [], [])
                g[0].append(it[2])
                g[1].append(it[3])
                g[2].append(it[4])
            elif kind == "c":
                self._send_table(it[1], it[2], None, list(it[4].items()))
            elif it[2] is None:
                self._send_static(it)
            else:
                geo.setdefault((kind, it[1]), []).append(it)
        for entity, (ts, ws, dicts) in scal.items():
            self._send_scalar_group(entity, ts, ws, dicts)
        for (kind, entity), rows in geo.items():
            self._send_geometry(kind, entity, rows)

    def _send_scalar_group(self, entity: str, ts: list[float], ws: list[float], dicts: list[Mapping[str, float]]
                           ) -> None:
        t = np.asarray(ts, dtype=np.float64)
        wall = np.asarray(ws, dtype=np.float64) if self.wall_time else None
        keys = list(dicts[0])
        k0 = dicts[0].keys()
        if all(d.keys() == k0 for d in dicts):
            mat = np.array([list(d.values()) for d in dicts], dtype=np.float64).reshape(len(dicts), len(keys))
            self._send_table(entity, t, wall, [(k, mat[:, j]) for j, k in enumerate(keys)])
            return
        allkeys: dict[str, None] = {}
        for d in dicts:
            allkeys.update(dict.fromkeys(d))
        self._send_table(entity, t, wall, [(k, np.array([d.get(k, math.nan) for d in dicts], dtype=np.float64))
                                           for k in allkeys])

    def _style_geometry(self, kind: str, entity: str, color: Rgb | None, size: float | None) -> None:
        import rerun as rr

        key = f"{kind}:{entity}"
        if key in self._styled or (color is None and size is None):
            return
        self._styled.add(key)
        colors = [color] if color is not None else None
        radii = [size] if size is not None else None
        arch: Any
        if kind == "p":
            arch = rr.Points2D.from_fields(colors=colors, radii=radii)
        elif kind == "l":
            arch = rr.LineStrips2D.from_fields(colors=colors, radii=[0.5 * size] if size is not None else None)
        else:
            arch = rr.Arrows2D.from_fields(colors=colors)
        self._rec.log(entity, arch, static=True)

    def _send_static(self, it: tuple[Any, ...]) -> None:
        import rerun as rr

        kind, entity, _t, _w, data, color, size = it
        colors = [color] if color is not None else None
        arch: Any
        if kind == "p":
            arch = rr.Points2D(np.asarray(data, dtype=np.float64).reshape(-1, 2), colors=colors,
                               radii=[size] if size is not None else None)
        elif kind == "l":
            arch = rr.LineStrips2D(data, colors=colors, radii=[0.5 * size] if size is not None else None)
        else:
            arch = rr.Arrows2D(origins=data[0], vectors=data[1], colors=colors)
        self._rec.log(entity, arch, static=True)
        self.stats.rows_sent += 1

    def _send_geometry(self, kind: str, entity: str, rows: list[tuple[Any, ...]]) -> None:
        import rerun as rr

        first = rows[0]
        self._style_geometry(kind, entity, first[5], first[6])
        t = np.array([r[2] for r in rows], dtype=np.float64)
        wall = np.array([r[3] for r in rows], dtype=np.float64) if self.wall_time else None
        cols: Any
        if kind == "p":
            lengths = [len(r[4]) for r in rows]
            pts = np.array([p for r in rows for p in r[4]], dtype=np.float64).reshape(-1, 2)
            cols = rr.Points2D.columns(positions=pts).partition(lengths)
        elif kind == "l":
            lengths = [len(r[4]) for r in rows]
            strips = [s for r in rows for s in r[4]]
            cols = rr.LineStrips2D.columns(strips=strips).partition(lengths)
        else:
            lengths = [len(r[4][0]) for r in rows]
            o = np.array([p for r in rows for p in r[4][0]], dtype=np.float64).reshape(-1, 2)
            v = np.array([p for r in rows for p in r[4][1]], dtype=np.float64).reshape(-1, 2)
            cols = rr.Arrows2D.columns(origins=o, vectors=v).partition(lengths)
        self._rec.send_columns(entity, indexes=self._indexes(t, wall), columns=cols)
        self.stats.rows_sent += len(rows)


# ------------------------------------------------------------------------------------------- reading back
@dataclass
class RrdEntity:
    """One entity of a recording read back: its rows in time order and what they hold."""

    path: str
    times: dict[str, Array]
    scalars: Array | None
    components: set[str]
    rows: int
    static: bool


@dataclass
class RrdContents:
    """A recording file read back with :func:`read_rrd`."""

    application_ids: list[str]
    recording_ids: list[str]
    blueprints: int
    entities: dict[str, RrdEntity]


def read_rrd(path: Path) -> RrdContents:
    """Every entity of the (first) recording in ``path``: time columns in seconds, scalar values, row counts.

    Uses ``rerun.chunk.RrdReader`` (rerun 0.41) and the chunks' Arrow record batches.
    """
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    recs = reader.recordings()
    parts: dict[str, list[tuple[dict[str, Array], Array | None, set[str], int, bool]]] = {}
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        ent = chunk.entity_path.lstrip("/")
        times: dict[str, Array] = {}
        values: Array | None = None
        comps: set[str] = set()
        for i, fld in enumerate(rb.schema):
            meta = {k.decode(): v.decode() for k, v in (fld.metadata or {}).items()}
            kind = meta.get("rerun:kind")
            col = rb.column(i)
            if kind == "index":
                raw = col.cast("int64").to_numpy(zero_copy_only=False).astype(np.float64)
                times[fld.name] = raw * 1e-9
            elif kind == "data":
                comps.add(fld.name)
                if fld.name == "Scalars:scalars":
                    values = np.array([x[0] if x else math.nan for x in col.to_pylist()], dtype=np.float64)
        parts.setdefault(ent, []).append((times, values, comps, chunk.num_rows, chunk.is_static))
    entities: dict[str, RrdEntity] = {}
    for ent, chunks in parts.items():
        temporal = [c for c in chunks if not c[4]]
        comps = set().union(*(c[2] for c in chunks))
        if not temporal:
            entities[ent] = RrdEntity(ent, {}, None, comps, sum(c[3] for c in chunks), True)
            continue
        names = set(temporal[0][0])
        times = {n: np.concatenate([c[0][n] for c in temporal if n in c[0]]) for n in names}
        vals_list = [c[1] for c in temporal if c[1] is not None]
        vals = np.concatenate(vals_list) if vals_list else None
        rows = sum(c[3] for c in temporal)
        main = "sim_time" if "sim_time" in times else sorted(times)[0] if times else None
        if main is not None and len(times[main]) == rows:
            order = np.argsort(times[main], kind="stable")
            times = {n: a[order] if len(a) == rows else a for n, a in times.items()}
            if vals is not None and len(vals) == rows:
                vals = vals[order]
        entities[ent] = RrdEntity(ent, times, vals, comps, rows, False)
    return RrdContents([r.application_id for r in recs], [r.recording_id for r in recs], len(reader.blueprints()),
                       entities)


def screenshot(rrd: Path, png: Path, *, window_size: str = "1600x900", timeout_s: float = 300.0) -> None:
    """Open ``rrd`` in the real viewer and save a screenshot of the window.

    Without a ``DISPLAY`` it runs the viewer under ``xvfb-run`` (Debian's xvfb; mesa for the software renderer).
    """
    import shutil

    cmd = rerun_cli() + [str(rrd), "--screenshot-to", str(png), "--window-size", window_size]
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        xvfb = shutil.which("xvfb-run")
        if xvfb is None:
            raise TvhilError("no display and no xvfb-run (apt-get install xvfb mesa-vulkan-drivers libgl1-mesa-dri)")
        w, _, h = window_size.partition("x")
        cmd = [xvfb, "-a", "-s", f"-screen 0 {int(w) * 2}x{int(h) * 2}x24"] + cmd
    proc = subprocess.run(cmd,
                          capture_output=True, text=True, timeout=timeout_s, env=dict(os.environ, RERUN_APP_ONLY="true"))
    if proc.returncode != 0 or not png.exists():
        tail = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit status {proc.returncode}"
        raise TvhilError(f"viewer screenshot of {rrd} failed: {tail}")
