"""The Rerun sink's logging process: owns the ``RecordingStream`` and sends what its owner hands it, in columns."""

from __future__ import annotations

import json
import marshal
import math
import os
import pickle
import select
import threading
import time
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from tvhil.telemetry.sink import Rgb
from tvhil.telemetry.target import RerunTarget
from tvhil.telemetry.blueprint import STYLE, default_blueprint
from tvhil.telemetry.viewer import port_open, spawn_viewer
from tvhil.telemetry.wire import (
    COLUMNS_PER_BATCH, F_CONFIG, F_DATA, F_END, F_STATS, FRAME_HEADER, MAX_PENDING, PIPE_BUF, SinkStats,
    own_niceness, parse_frames, set_priority, write_frame,
)


Array = NDArray[np.float64]


def main(data_fd: int, stats_fd: int) -> None:
    """Entry point of the logging process started by :class:`~tvhil.telemetry.rerun_sink.RerunSink` (``python -c``):
    all of the sink's Rerun work runs here.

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
        for frame in parse_frames(buf):
            if frame[:1] == F_CONFIG:
                cfg = pickle.loads(frame[1:])
        if cfg is None and (eof or os.getppid() != parent or time.monotonic() > t_end):
            os._exit(2)
    assert cfg is not None
    w = RerunWriter(cfg, stats_fd)
    threading.Thread(target=_watchdog, args=(w, parent), name="tvhil-rerun-watchdog", daemon=True).start()
    try:
        w.start()
        w.serve(data_fd, buf, parent, term)
    except Exception as exc:  # noqa: BLE001 - still close the recording and report
        w._error(f"logging process: {type(exc).__name__}: {exc}")
    finally:
        w.deadline = time.monotonic() + w.close_timeout_s
        set_priority(w._base_nice, idle=False)  # the loop is over: finish quickly (where that is allowed)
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


def _watchdog(w: "RerunWriter", parent: int) -> None:
    """Exit the logging process when its owner is gone (or closing) and finishing takes too long."""
    grace = w.close_timeout_s + 2.0
    while True:
        time.sleep(0.5)
        now = time.monotonic()
        if w.deadline is None and os.getppid() != parent:
            w.deadline = now + grace
        if w.deadline is not None and now > w.deadline + 1.0:
            os._exit(3)


class RerunWriter:
    """The logging process's side: owns the ``RecordingStream``, the blueprint, the viewer probe and reconnects,
    and turns batches of items into Arrow columns for Rerun."""

    COLUMNS_PER_BATCH = COLUMNS_PER_BATCH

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
        self._base_nice = own_niceness()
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
                write_frame(self._stats_fd, F_STATS, body)
            elif len(body) + 5 <= PIPE_BUF:
                os.write(self._stats_fd, FRAME_HEADER.pack(len(body) + 1) + F_STATS + body)
        except OSError:  # full (the owner reads later) or gone
            pass

    def start(self) -> None:
        """Open the recording and its target, then run nicer than the owner and tell it so."""
        try:
            self._open()
        except Exception as exc:  # noqa: BLE001 - telemetry must never take the run down
            self._error(f"opening {self.target}: {exc}")
            self._rec = None
        set_priority(self._base_nice + self.niceness, idle=self.sched_idle)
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
            for frame in parse_frames(buf):
                kind = frame[:1]
                if kind == F_DATA:
                    try:
                        records = marshal.loads(frame[1:])
                        self.received += len(records)
                        pending.extend(records)
                    except Exception as exc:  # noqa: BLE001 - a bad frame costs its items, not the recording
                        self._error(f"receiving: {type(exc).__name__}: {exc}")
                elif kind == F_END:
                    end = True
            if eof or term.is_set() or os.getppid() != parent:
                end = True
            now = time.monotonic()
            if pending and (end or now >= next_send or len(pending) > MAX_PENDING):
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
