"""Rerun behind the :class:`~tvhil.sink.TelemetrySink` protocol: the one module that imports ``rerun``.

:class:`RerunSink` never blocks its caller. ``scalars``/``points``/``strips``/``arrows``/``columns`` append one
tuple to a bounded in-memory queue (a ``deque``, well under a microsecond) and return; a background thread drains
the queue every ``flush_interval_s``, groups what it found per entity and sends it in columns: the scalar signals of
one entity group (e.g. every ``tvc/...`` signal of the flush) as ONE Arrow record batch with one time column
(``send_record_batch``: one chunk per signal on Rerun's side, a tenth of the cost of one ``send_columns`` per
signal), geometry with ``send_columns``. Everything that can take time happens in that thread: starting or
reaching the viewer, opening the file, sending, flushing; it yields the GIL between batches.

What gets dropped is counted, never waited for:

- ``dropped_queue_full``: the queue was at ``max_queue`` items (the thread fell behind: a slow viewer or machine);
- ``dropped_unreachable``: the viewer's port did not accept a TCP connection (no viewer, or it was killed); the
  thread probes it every ``probe_interval_s`` and resumes sending when a viewer is back.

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

import math
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from tvhil.errors import TvhilError
from tvhil.sink import Point2, Rgb

if TYPE_CHECKING:
    import rerun as rr

APPLICATION_ID = "tvhil"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 9876
MODES = ("off", "spawn", "connect", "save")

Array = NDArray[np.float64]


# ------------------------------------------------------------------------------------------------ the option
@dataclass(frozen=True)
class RerunTarget:
    """Where a run's telemetry goes (the parsed ``--rerun`` option)."""

    mode: str = "off"
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    path: Path | None = None

    @property
    def enabled(self) -> bool:
        """Anything but ``off``."""
        return self.mode != "off"

    @property
    def url(self) -> str:
        """The viewer's gRPC URL (spawn and connect)."""
        return f"rerun+http://{self.host}:{self.port}/proxy"

    def __str__(self) -> str:
        if self.mode == "save":
            return f"save={self.path}"
        if self.mode == "connect":
            return f"connect={self.host}:{self.port}"
        if self.mode == "spawn":
            return "spawn" if self.port == DEFAULT_PORT else f"spawn={self.port}"
        return "off"


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise ValueError(f"not a port number: {text!r}") from None
    if not 0 < port < 65536:
        raise ValueError(f"port must lie in 1..65535, got {port}")
    return port


def parse_rerun_target(text: str) -> RerunTarget:
    """``spawn[=PORT] | connect[=HOST:PORT | =PORT | =rerun+http://HOST:PORT/proxy] | save=FILE.rrd | off``.

    Raises:
        ValueError: with a message naming what is wrong.
    """
    mode, sep, arg = text.strip().partition("=")
    mode = mode.lower()
    if mode not in MODES:
        raise ValueError(f"--rerun must be one of spawn[=PORT], connect[=HOST:PORT], save=FILE.rrd, off; got {text!r}")
    if mode == "off":
        if sep:
            raise ValueError("--rerun off takes no value")
        return RerunTarget()
    if mode == "save":
        if not arg:
            raise ValueError("--rerun save needs a file: save=FILE.rrd")
        path = Path(arg)
        if path.suffix.lower() != ".rrd":
            raise ValueError(f"--rerun save=FILE must end in .rrd, got {arg!r}")
        return RerunTarget("save", path=path)
    if mode == "spawn":
        return RerunTarget("spawn", port=_port(arg) if arg else DEFAULT_PORT)
    # connect
    if not arg:
        return RerunTarget("connect")
    rest = arg
    for scheme in ("rerun+https://", "rerun+http://", "rerun://"):
        if rest.startswith(scheme):
            rest = rest[len(scheme):].split("/", 1)[0]
            break
    if rest.isdigit():
        return RerunTarget("connect", port=_port(rest))
    host, colon, port = rest.rpartition(":")
    if not colon:
        return RerunTarget("connect", host=rest)
    if not host:
        raise ValueError(f"--rerun connect: no host in {arg!r}")
    return RerunTarget("connect", host=host.strip("[]"), port=_port(port))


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
    if started is not None:
        started.append(proc)
    t_end = time.monotonic() + wait_s
    while time.monotonic() < t_end:
        if port_open(DEFAULT_HOST, port):
            return True
        time.sleep(0.1)
    return False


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
       for q in ("fz_n", "alpha_rad", "fx_n", "fy_n")},
}

#: entity paths the default blueprint shows (tests check that a recording holds each of them)
YAW_PLOT = ["vehicle/state/r_rps", "tvc/r_ref_rps", "tvc/yaw_rate_rps"]
TORQUE_PLOT = ["tvc/t_rl_cmd_nm", "tvc/t_rr_cmd_nm", "vehicle/motor/t_rl_nm", "vehicle/motor/t_rr_nm",
               "tvc/t_rl_min_nm", "tvc/t_rl_max_nm", "tvc/t_rr_min_nm", "tvc/t_rr_max_nm"]
BOUNDS_PLOT = ["tvc/motor_bound_rl_nm", "tvc/motor_bound_rr_nm", "tvc/power_bound_rl_nm", "tvc/power_bound_rr_nm",
               "tvc/friction_bound_rl_nm", "tvc/friction_bound_rr_nm"]
BETA_PLOT = ["vehicle/state/beta_rad", "tvc/beta_est_rad"]
VY_PLOT = ["vehicle/state/vy_mps", "tvc/vy_est_mps"]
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
        rrb.Tabs(plot("Sideslip beta: truth vs estimate", BETA_PLOT), plot("vy: truth vs estimate", VY_PLOT)),
        plot("Yaw moment M_z", MZ_PLOT),
        rrb.Tabs(plot("Solver, mode, faults", SOLVER_PLOT), plot("Solve and step time", TIMING_PLOT)),
        rrb.Tabs(plot("Tyre F_z", TYRE_FZ_PLOT), plot("Slip angles", TYRE_ALPHA_PLOT)),
        grid_columns=2,
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=timeline, play_state="following"),
        collapse_panels=False,
    )


# ------------------------------------------------------------------------------------------------ the sink
@dataclass
class SinkStats:
    """Counters of a :class:`RerunSink` (items are calls; rows are time points sent)."""

    accepted: int = 0
    dropped_queue_full: int = 0
    dropped_unreachable: int = 0
    dropped_after_close: int = 0
    rows_sent: int = 0
    flushes: int = 0
    max_queue_seen: int = 0
    busy_s: float = 0.0
    max_call_s: float = 0.0
    viewer_reachable: bool | None = None
    errors: list[str] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        """Every item that never reached Rerun."""
        return self.dropped_queue_full + self.dropped_unreachable + self.dropped_after_close


def _lower_thread_priority(niceness: int = 10) -> None:
    """Lower the calling thread's CPU priority (Linux: per thread; threads it starts, such as Rerun's own sender
    threads, inherit it), so the control loop wins the CPU when the machine is busy. Best effort."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(19, os.getpriority(os.PRIO_PROCESS, 0) + niceness))
    except (AttributeError, OSError):
        pass


class RerunSink:
    """A non-blocking Rerun sink (see the module docstring).

    Args:
        target: where to send (``save``, ``spawn``, ``connect``).
        recording_id: shared by every process of one run (default: a fresh UUID).
        timeline: the time line ``t_s`` is on (``sim_time``; ``log_time`` for replay).
        time_kind: ``duration`` (s from the start) or ``timestamp`` (s since the Unix epoch, e.g. a CAN log's
            time stamps); ``auto`` picks timestamp when the first time is past 1e9 s.
        wall_time: also stamp every row with the wall clock (time line ``wall_time``): it lines up processes that
            run in real time.
        blueprint: send :func:`default_blueprint` (True), a given blueprint, or none (False/None).
        max_queue: bounded queue length in items (None: unbounded, for batch recordings that must be complete).
        flush_interval_s: how often the background thread sends.
        probe_interval_s: how often an unreachable viewer is probed again (and a reachable one re-checked).
        recording_name: shown in the viewer's recording list.
    """

    #: scalar signals per record batch: bounds how long one call into Rerun holds the GIL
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
        self.stats = SinkStats()
        self._q: deque[tuple[Any, ...]] = deque()
        self._cap = max_queue if max_queue is not None else -1
        self._drop_lock = threading.Lock()
        self._closed = False
        self._stop = threading.Event()
        self._rec: Any = None
        self._connected = False
        self._styled: set[str] = set()
        self._next_probe = 0.0
        self._bp: Any = None
        self._fields: dict[str, Any] = {}
        self._thread = threading.Thread(target=self._worker, name="tvhil-rerun", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------ producer side (fast)
    def _put(self, item: tuple[Any, ...]) -> None:
        if self._closed:
            with self._drop_lock:
                self.stats.dropped_after_close += 1
            return
        q = self._q
        if len(q) >= self._cap >= 0:
            with self._drop_lock:
                self.stats.dropped_queue_full += 1
            return
        q.append(item)
        self.stats.accepted += 1

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Queue ``values`` under ``entity/<name>`` at ``t_s``. The mapping is kept, not copied, until the thread
        sends it: pass a fresh one each call (as the nodes do), don't mutate it afterwards."""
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
        """Stop taking data, send what is queued, flush and close (waits at most ``close_timeout_s``)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(self.close_timeout_s)
        if self._thread.is_alive():
            self.stats.errors.append(f"the Rerun thread did not finish within {self.close_timeout_s:g} s")

    def summary(self) -> dict[str, Any]:
        """JSON-able counters (target, recording id, accepted, dropped by cause, rows sent)."""
        s = self.stats
        return {
            "target": str(self.target), "recording_id": self.recording_id, "timeline": self.timeline,
            "accepted": s.accepted, "dropped": s.dropped, "dropped_queue_full": s.dropped_queue_full,
            "dropped_viewer_unreachable": s.dropped_unreachable, "dropped_after_close": s.dropped_after_close,
            "rows_sent": s.rows_sent, "flushes": s.flushes, "max_queue_seen": s.max_queue_seen,
            "thread_busy_s": s.busy_s, "longest_rerun_call_ms": s.max_call_s * 1e3,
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

    # ------------------------------------------------------------------------------ the background thread
    def _worker(self) -> None:
        _lower_thread_priority()
        try:
            self._open()
        except Exception as exc:  # noqa: BLE001 - telemetry must never take the run down
            self.stats.errors.append(f"opening {self.target}: {exc}")
            self._rec = None
        while True:
            stopping = self._stop.wait(self.flush_interval_s)
            try:
                self._drain()
            except Exception as exc:  # noqa: BLE001
                if len(self.stats.errors) < 20:
                    self.stats.errors.append(f"sending: {type(exc).__name__}: {exc}")
            if stopping:
                break
        self._finish()

    def _open(self) -> None:
        import rerun as rr

        rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        self._rec = rec
        bp = default_blueprint() if self.blueprint is True else (self.blueprint or None)
        self._bp = bp
        t = self.target
        if t.mode == "save":
            assert t.path is not None
            t.path.parent.mkdir(parents=True, exist_ok=True)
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

    def _drain(self) -> None:
        q = self._q
        n = len(q)
        if n > self.stats.max_queue_seen:
            self.stats.max_queue_seen = n
        if n == 0:
            return
        items = [q.popleft() for _ in range(n)]
        if self._rec is None or not self._probe():
            with self._drop_lock:
                self.stats.dropped_unreachable += len(items)
            return
        self.stats.flushes += 1
        t0 = time.perf_counter()
        self._send(items)
        self.stats.busy_s += time.perf_counter() - t0

    def _finish(self) -> None:
        rec = self._rec
        if rec is None:
            return
        try:
            if self.target.mode == "save" or self.stats.viewer_reachable:
                rec.flush(timeout_sec=max(1.0, self.close_timeout_s - 2.0))
        except Exception as exc:  # noqa: BLE001
            self.stats.errors.append(f"flush: {exc}")
        if self.target.mode == "save" or self.stats.viewer_reachable:
            try:
                rec.disconnect()
            except Exception as exc:  # noqa: BLE001
                self.stats.errors.append(f"disconnect: {exc}")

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
            time.sleep(0)  # let the control loop have the GIL between batches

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
        time.sleep(0)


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
