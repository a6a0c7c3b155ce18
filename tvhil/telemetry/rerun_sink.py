"""The Rerun sink, caller side: a non-blocking queue handed to a logging process of its own.

Design notes: docs/design/telemetry.md."""

from __future__ import annotations

import atexit
import itertools
import json
import marshal
import math
import os
import pickle
import select
import subprocess
import sys
import threading
import time
import uuid
import weakref
from collections import deque
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from tvhil.telemetry.target import RerunTarget as RerunTarget  # re-exported: the option lives in tvhil.telemetry.target
from tvhil.telemetry.target import parse_rerun_target as parse_rerun_target
from tvhil.telemetry.sink import Point2, Rgb
from tvhil.telemetry.wire import (
    APPLICATION_ID, COLUMNS_PER_BATCH, F_CONFIG, F_DATA, F_END, F_STATS, FRAME_HEADER, FRAME_RECORDS, PICKLE, TICK_S,
    grow_pipe, may_raise_priority_to, own_niceness, parse_frames, set_priority, write_frame,
)
from tvhil.telemetry.wire import SinkStats as SinkStats  # re-exported: what RerunSink.stats holds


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
    """A non-blocking Rerun sink whose Rerun work runs in a logging process of its own (docs/design/telemetry.md).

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
            when the loop idles or closes (:meth:`close` gives it this process's priority first). Both: the loop
            wins the CPU on a busy machine. ``SCHED_IDLE`` only where this process may undo it (root, or
            ``RLIMIT_NICE``): elsewhere a logging process under it would never get the CPU back to finish on a
            machine that other work keeps busy, and the niceness alone applies.
    """

    #: scalar signals per record batch (the logging process's calls into Rerun)
    COLUMNS_PER_BATCH = COLUMNS_PER_BATCH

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
        self.logger_sched_idle = logger_sched_idle and may_raise_priority_to(own_niceness())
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
            rec = pickle.dumps(item, PICKLE)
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
        if n >= FRAME_RECORDS or now - self._q_t0 >= self.flush_interval_s:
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
        if self._proc is not None and self._proc.poll() is None:
            # the loop is over: the logging process runs at this process's priority from now on. It raises its own
            # when it reads the end of the data, but under SCHED_IDLE on a busy machine it never got the CPU to read
            # that far: the close timed out and killed it with nothing of the run written (logger_received 0)
            set_priority(own_niceness(), idle=False, pid=self._proc.pid)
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
        grow_pipe(d_w)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the folder holding the tvhil package, for the fresh interpreter
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        code = "import sys; from tvhil.telemetry.logger_process import main; main(int(sys.argv[1]), int(sys.argv[2]))"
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
            write_frame(d_w, F_CONFIG, config)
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
        for frame in parse_frames(self._stats_in):
            if frame[:1] != F_STATS:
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
        """The hand-off thread: every ``TICK_S`` it reads the counters and hands off what the callers left behind;
        at close the rest, the end frame (waiting for the pipe, up to the close deadline), then the final counters."""
        try:
            while not self._stop.wait(TICK_S):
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
            batch = list(itertools.islice(records, FRAME_RECORDS))
            n -= len(batch)
            body = marshal.dumps(batch)
            self._out.append((FRAME_HEADER.pack(len(body) + 1) + F_DATA + body, len(batch)))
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
            self._out.append((FRAME_HEADER.pack(1) + F_END, 0))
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
