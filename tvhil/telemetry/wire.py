"""The pipe between a :class:`~tvhil.telemetry.rerun_sink.RerunSink` and its logging process: framing and process priority."""

from __future__ import annotations

import os
import pickle
import struct
from dataclasses import dataclass, field


#: frame: u32 little-endian length of what follows, one kind byte, the body
FRAME_HEADER = struct.Struct("<I")
F_CONFIG = b"C"  # parent -> logger, first: pickled settings
F_DATA = b"D"  # parent -> logger: marshal list of records (each one item, pickled by the node's call)
F_END = b"E"  # parent -> logger: close (send the rest, flush, report, exit)
F_STATS = b"S"  # logger -> parent: JSON counters
#: records per data frame: a caller hands the queue off when it holds this many (some 10 us to encode, a
#: non-blocking write of some 50 KiB)
FRAME_RECORDS = 256
#: the hand-off thread's period: it only takes what callers left behind (records older than the flush interval,
#: frames a full pipe did not take) and reads the counters, so it needs the GIL rarely
TICK_S = 1.0
#: asked-for capacity of the data pipe (Linux; the default 64 KiB would not absorb one flush)
PIPE_BYTES = 1 << 20
PICKLE = pickle.HIGHEST_PROTOCOL
PIPE_BUF = 4096  # writes up to this size to a pipe are atomic (POSIX)
MAX_PENDING = 50_000  # the logger sends early rather than hold more items than this


def write_frame(fd: int, kind: bytes, body: bytes) -> None:
    """Write one frame to a blocking pipe (loops over partial writes, e.g. after a signal)."""
    head = FRAME_HEADER.pack(len(body) + 1) + kind
    n = os.writev(fd, [head, body])
    if n == len(head) + len(body):
        return
    rest = memoryview(head + body)[n:]
    while rest:
        rest = rest[os.write(fd, rest):]


def parse_frames(buf: bytearray) -> list[bytes]:
    """Complete frames at the start of ``buf`` (removed from it), as kind byte + body."""
    out: list[bytes] = []
    pos = 0
    while len(buf) - pos >= 5:
        (n,) = FRAME_HEADER.unpack_from(buf, pos)
        if len(buf) - pos - 4 < n:
            break
        out.append(bytes(buf[pos + 4:pos + 4 + n]))
        pos += 4 + n
    if pos:
        del buf[:pos]
    return out


def grow_pipe(fd: int) -> None:
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
    except (ImportError, OSError):
        pass


def set_priority(niceness: int, idle: bool, pid: int | None = None) -> None:
    """Set the CPU priority of every thread of this process, or of process ``pid`` (Linux: per thread, and Rerun's
    own threads exist by now; threads started later inherit it): the niceness, and the ``SCHED_IDLE`` policy (such
    a thread runs when no other thread of its session wants that CPU and is preempted at once when one wakes up) or
    back to the normal policy. Best effort: lowering the priority always works, raising it back (the niceness, or
    leaving ``SCHED_IDLE``) only with the right to (:func:`may_raise_priority_to`)."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{'self' if pid is None else pid}/task")]
    except OSError:
        tids = [0 if pid is None else pid]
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


def own_niceness() -> int:
    """This process's niceness (0 where it cannot be read)."""
    try:
        return os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        return 0


def may_raise_priority_to(niceness: int) -> bool:
    """Whether this process may raise a lowered priority back to ``niceness`` and leave ``SCHED_IDLE``: as root
    (CAP_SYS_NICE), or where ``RLIMIT_NICE`` allows that niceness (the lowest it allows is 20 less its soft limit)."""
    try:
        if os.geteuid() == 0:
            return True
        import resource

        soft = resource.getrlimit(resource.RLIMIT_NICE)[0]
    except (AttributeError, ImportError, OSError, ValueError):
        return False
    return soft == resource.RLIM_INFINITY or 20 - soft <= niceness


#: the Rerun application id of every tvhil recording
APPLICATION_ID = "tvhil"
#: scalar signals per record batch (the logging process's calls into Rerun)
COLUMNS_PER_BATCH = 8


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
