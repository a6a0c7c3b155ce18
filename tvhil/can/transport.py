"""CAN bus access: open a bus, send and receive frames, log them; the only module that imports python-can.
Design notes: docs/design/can.md."""

from __future__ import annotations

import errno
import ipaddress
import logging
import math
import re
import select
import socket
import struct
import time
from collections import Counter, deque
from collections.abc import Container, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Final, Protocol

import can
from can.io.generic import MessageWriter
from can.io.logger import MESSAGE_WRITERS
from can.io.player import MESSAGE_READERS

from tvhil.errors import BusError, LogFormatError, UsageError

DEFAULT_INTERFACE: Final = "socketcan"
DEFAULT_CHANNEL: Final = "vcan0"
#: interfaces that deliver a bus's own frames back to it whatever receive_own_messages says
ECHOING_INTERFACES: Final = frozenset({"udp_multicast"})
#: most sent frames whose echo a port waits for at once (older ones are forgotten)
MAX_PENDING_ECHOES: Final = 4096
#: interfaces whose receive time stamps are this host's wall clock (``time.time()``), like a sent frame's: a port
#: on them writes its log in time order (see :class:`Port`)
HOST_CLOCK_INTERFACES: Final = frozenset({"socketcan", "virtual", "udp_multicast"})
#: most sent frames a port holds back to write them in time order (older ones are written at once)
MAX_HELD_FRAMES: Final = 4096
#: where to go on a kernel without SocketCAN or vcan (errors of open_bus and ``tvhil vcan up --run``)
NO_KERNEL_CAN_HINT: Final = ("use --interface virtual, or bring vcan up in a VM with tests/vcan/run-in-vm.sh from "
                             "the tvhil source tree")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


@dataclass(frozen=True)
class BusConfig:
    """What bus to open. None fields are resolved by python-can's configuration (see the design notes).

    Attributes:
        interface: python-can interface name (``socketcan``, ``virtual``, ``pcan``, ``kvaser``, ...).
        channel: interface channel (``vcan0``, ``can0``, ``PCAN_USBBUS1``, a virtual bus name, ...).
        bitrate: nominal bit rate, bit/s (ignored by interfaces that do not set it, e.g. socketcan, virtual).
        extra: further keyword arguments for the python-can bus class.
    """

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


def _configured_interface() -> bool:
    """Does any python-can configuration source name an interface?"""
    sources: list[Mapping[str, Any]] = [can.rc, can.util.load_environment_config(), can.util.load_file_config()]
    return any(src.get("interface") or src.get("bustype") for src in sources)


def _describe(cfg: Mapping[str, Any]) -> str:
    return f"interface {cfg.get('interface')!r}, channel {cfg.get('channel')!r}"


def _with_cause(exc: BaseException) -> str:
    """``exc`` in one line, followed by the error it was raised from when that says more (python-can wraps the
    OSError that names the cause in a generic CanInitializationError)."""
    text = _one_line(exc)
    cause = exc.__cause__
    if cause is not None and _one_line(cause) not in text:
        text += f": {_one_line(cause)}"
    return text


def _check_channel(cfg: Mapping[str, Any]) -> None:
    """A channel tvhil can tell is wrong before opening anything: udp_multicast takes an IP multicast group.

    Raises:
        UsageError: naming what is wrong with it.
    """
    channel = cfg.get("channel")
    if cfg.get("interface") != "udp_multicast" or channel is None:
        return
    try:
        ok = ipaddress.ip_address(str(channel)).is_multicast
    except ValueError:
        ok = False
    if not ok:
        raise UsageError(f"udp_multicast channel {str(channel)!r} is not an IP multicast group (IPv4 224.0.0.0/4, "
                         "e.g. 239.74.0.1, or IPv6 ff00::/8)")


class _NoUnclosedBusWarning(logging.Filter):
    """Drops python-can's "... was not properly shut down" for a bus whose constructor failed half-way (it could
    never be shut down): the error tvhil raises is the one line about it."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "was not properly shut down" not in record.getMessage()


def resolve_config(cfg: BusConfig | None = None) -> dict[str, Any]:
    """The keyword arguments tvhil passes to the python-can bus: ``cfg`` merged over python-can's configuration.

    Raises:
        UsageError: the configuration names an unknown interface, or a channel the interface cannot take.
        BusError: the configuration is otherwise invalid.
    """
    cfg = cfg or BusConfig()
    given: dict[str, Any] = dict(cfg.extra)
    if cfg.interface:
        given["interface"] = cfg.interface
    if cfg.channel is not None:
        given["channel"] = cfg.channel
    if cfg.bitrate is not None:
        given["bitrate"] = cfg.bitrate
    if "interface" not in given and not _configured_interface():
        given["interface"] = DEFAULT_INTERFACE
    try:
        resolved = dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError:  # load_config's only one: a name it does not know
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise UsageError(f"unknown CAN interface {given.get('interface')!r} (python-can's: {known})") from None
    except Exception as exc:  # python-can raises ValueError, TypeError, JSON errors, ...
        raise BusError(f"cannot open CAN bus ({_describe(given)}): {_one_line(exc)}") from None
    _check_channel(resolved)
    if resolved.get("channel") is None and resolved.get("interface") == DEFAULT_INTERFACE:
        resolved["channel"] = DEFAULT_CHANNEL
    resolved["receive_own_messages"] = False
    return resolved


def open_bus(cfg: BusConfig | None = None, *, log_path: Path | None = None) -> Port:
    """Open a CAN bus and wrap it in a :class:`Port` (optionally logging every frame to ``log_path``).

    Raises:
        UsageError: unknown interface, or a channel the interface cannot take (see :func:`resolve_config`).
        BusError: missing channel or device, no SocketCAN in the kernel, missing driver or library (vendor DLL,
            msgpack for ``udp_multicast``, ...), or any other failure of the interface; one line naming interface
            and channel, and the cause.
        LogFormatError: ``log_path`` has a suffix python-can cannot write, or cannot be created.
    """
    resolved = resolve_config(cfg)
    failure: BusError | None = None
    quiet = _NoUnclosedBusWarning()
    logging.getLogger("can.bus").addFilter(quiet)
    try:
        bus = can.Bus(ignore_config=True, **resolved)
    except Exception as exc:  # vendor back ends raise anything from OSError to NameError when a driver is missing
        hint = ""
        if resolved.get("interface") == "socketcan":
            hint = " (the kernel needs SocketCAN and the interface must exist and be up: see `tvhil vcan up`)"
            if isinstance(exc, OSError) and exc.errno == errno.EAFNOSUPPORT:
                hint = f" (this kernel has no SocketCAN: {NO_KERNEL_CAN_HINT})"
        failure = BusError(f"cannot open CAN bus ({_describe(resolved)}): {_with_cause(exc)}{hint}")
    finally:  # leaving the except clause freed the half-made bus (if any); a cycle may still hold it
        if failure is not None:
            import gc

            gc.collect()
        logging.getLogger("can.bus").removeFilter(quiet)
    if failure is not None:
        raise failure
    try:
        channel = resolved.get("channel")
        interface = resolved.get("interface")
        return Port(bus, log_path=log_path, channel=None if channel is None else str(channel),
                    description=f"{interface}:{channel}", drop_echoes=interface in ECHOING_INTERFACES,
                    time_ordered_log=interface in HOST_CLOCK_INTERFACES)
    except BaseException:
        bus.shutdown()
        raise


@dataclass(slots=True)
class Frame:
    """One CAN frame as tvhil sees it.

    Attributes:
        timestamp_s: receive (or send) time, s; the interface's clock (epoch time for socketcan and virtual).
        arbitration_id: CAN identifier.
        data: payload bytes.
        is_extended_id: 29-bit identifier.
        is_error_frame: an error frame reported by the interface.
        is_remote_frame: a remote transmission request.
        channel: the interface channel it was seen on.
        is_rx: received (True) or sent by this port (False).
    """

    timestamp_s: float
    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_error_frame: bool = False
    is_remote_frame: bool = False
    channel: str | None = None
    is_rx: bool = True


def _to_frame(msg: can.Message) -> Frame:
    return Frame(
        timestamp_s=msg.timestamp, arbitration_id=msg.arbitration_id, data=bytes(msg.data),
        is_extended_id=msg.is_extended_id, is_error_frame=msg.is_error_frame, is_remote_frame=msg.is_remote_frame,
        channel=None if msg.channel is None else str(msg.channel), is_rx=msg.is_rx,
    )


def _open_writer(path: Path) -> MessageWriter:
    suffix = path.suffix.lower()
    if suffix not in MESSAGE_WRITERS and suffix != ".gz":
        raise LogFormatError(f"{path}: unknown CAN log format {suffix or '(no suffix)'!r} "
                             f"(known: {', '.join(sorted(MESSAGE_WRITERS))})")
    try:
        return can.Logger(path)
    except Exception as exc:
        raise LogFormatError(f"{path}: cannot write CAN log: {_one_line(exc)}") from None


#: SO_TIMESTAMPNS (Linux), as python-can's udp_multicast interface requests it
_SO_TIMESTAMPNS: Final = 35
_TIMESPEC: Final = struct.Struct("@ll")
#: SO_ATTACH_FILTER (Linux): a classic BPF program that decides, in the kernel, which datagrams a socket queues
_SO_ATTACH_FILTER: Final = 26
_BPF_INSN: Final = struct.Struct("HBBI")


def _drop_source_port_filter(port: int) -> bytes:
    """A classic BPF socket filter that drops UDP datagrams from source port ``port`` and keeps all others.

    A UDP socket's filter sees the datagram from its UDP header on, so the source port is the half-word at 0:
    ``ldh [0]; jeq #port, drop, keep; drop: ret #0; keep: ret #-1``."""
    return b"".join((
        _BPF_INSN.pack(0x28, 0, 0, 0),            # BPF_LD | BPF_H | BPF_ABS, k = 0
        _BPF_INSN.pack(0x15, 0, 1, port),         # BPF_JMP | BPF_JEQ | BPF_K
        _BPF_INSN.pack(0x06, 0, 0, 0),            # BPF_RET | BPF_K: drop
        _BPF_INSN.pack(0x06, 0, 0, 0xFFFFFFFF),   # BPF_RET | BPF_K: the whole datagram
    ))


def _own_frames_filtered(sock: socket.socket) -> socket.socket | None:
    """A socket to send this bus's datagrams from, whose own multicast loopback copies ``sock`` (the bus's receiving
    socket) no longer receives: the kernel drops them (:func:`_drop_source_port_filter` on the new socket's
    ephemeral source port), so they cost no receive at all. Same multicast TTL, loopback and interface as ``sock``
    (a frame goes exactly where the bus's own sends go). IPv4 on Linux only; None where anything of it is not
    available, and the caller keeps sending from ``sock`` and dropping the copies it receives."""
    import ctypes

    if sock.family != socket.AF_INET or not hasattr(socket, "IP_MULTICAST_TTL"):
        return None
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for opt in (socket.IP_MULTICAST_TTL, socket.IP_MULTICAST_LOOP):
            out.setsockopt(socket.IPPROTO_IP, opt, sock.getsockopt(socket.IPPROTO_IP, opt))
        out.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, sock.getsockopt(socket.IPPROTO_IP,
                                                                                   socket.IP_MULTICAST_IF, 4))
        out.bind(("0.0.0.0", 0))
        program = ctypes.create_string_buffer(_drop_source_port_filter(out.getsockname()[1]))
        fprog = struct.pack("HL", 4, ctypes.addressof(program))  # struct sock_fprog; the kernel copies the program
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, fprog)
    except OSError:
        out.close()
        return None
    return out


class _UdpFastPath:
    """Port's hot path on python-can's ``udp_multicast`` bus: the same datagrams, without ``can.Message`` objects.

    python-can sends one msgpack map per frame (``can.interfaces.udp_multicast.utils.pack_message``) and, per
    received datagram, selects, unpacks it and builds a checked ``can.Message``. Here a frame is packed into the
    byte-identical map straight from (identifier, data) and sent; received datagrams are drained without a
    ``select`` while any are queued. Multicast loopback's copies of this port's own frames never reach it where the
    kernel can filter them (:func:`_own_frames_filtered`: frames go out from a socket of their own, whose copies the
    receiving socket's BPF filter drops); elsewhere frames go out on the bus's own socket, and the copies are
    recognised by their bytes (each carries its send time stamp, so it is the exact datagram sent) and dropped
    before anything is unpacked. Only plain classical data frames take this path; any other datagram (CAN FD,
    remote, error frames, anything malformed) is handed to python-can's own unpacking and checks, as before.

    :meth:`attach` returns None for any other bus (or another python-can version's internals), and
    :class:`Port` then keeps python-can's path.
    """

    __slots__ = ("sock", "send_sock", "dest", "channel", "bufsize", "ancsize", "unpack_message", "packb", "unpackb",
                 "own", "own_order", "wait_s")

    def __init__(self, sock: socket.socket, dest: Any, channel: str | None, bufsize: int, unpack_message: Any,
                 packb: Any, unpackb: Any) -> None:
        self.sock = sock
        self.dest = dest
        self.channel = channel
        self.bufsize = bufsize
        self.ancsize = socket.CMSG_SPACE(_TIMESPEC.size)
        self.unpack_message = unpack_message
        self.packb = packb
        self.unpackb = unpackb
        #: datagrams sent whose loopback copy has not come back yet (bytes -> copies) and their order
        self.own: dict[bytes, int] = {}
        self.own_order: deque[bytes] = deque()
        #: time blocked in ``select`` waiting for a datagram, s
        self.wait_s = 0.0
        #: the socket frames are sent from: ``sock`` itself, or one whose loopback copies the kernel keeps from it
        self.send_sock = sock

    @property
    def kernel_drops_own(self) -> bool:
        """This port's own frames are kept from its receiving socket by the kernel (nothing to drop here)."""
        return self.send_sock is not self.sock

    def filter_own_frames(self) -> bool:
        """Send from a socket whose loopback copies the kernel drops (:func:`_own_frames_filtered`); True if done."""
        out = _own_frames_filtered(self.sock)
        if out is not None:
            self.send_sock = out
        return out is not None

    def close(self) -> None:
        """Close the sending socket of :meth:`filter_own_frames` (the bus closes its own)."""
        if self.send_sock is not self.sock:
            self.send_sock.close()

    @classmethod
    def attach(cls, bus: can.BusABC, channel: str | None) -> _UdpFastPath | None:
        """The fast path for ``bus`` if it is python-can's UdpMulticastBus as this module knows it, else None."""
        try:
            import msgpack
            from can.interfaces.udp_multicast import UdpMulticastBus
            from can.interfaces.udp_multicast.utils import unpack_message
        except ImportError:
            return None
        if type(bus) is not UdpMulticastBus or getattr(bus, "_filters", None):
            return None
        mc = getattr(bus, "_multicast", None)
        sock = getattr(mc, "_socket", None)
        dest = getattr(mc, "_send_destination", None)
        if not isinstance(sock, socket.socket) or dest is None or not getattr(mc, "timestamp_nanosecond", False) \
                or getattr(mc, "_last_send_timeout", None) is not None or sock.gettimeout() is not None:
            return None
        return cls(sock, dest, channel, int(getattr(mc, "max_buffer", 4096)), unpack_message, msgpack.packb,
                   msgpack.unpackb)

    def pack(self, arbitration_id: int, data: bytes, is_extended_id: bool, timestamp: float) -> bytes:
        """The datagram python-can's ``pack_message`` makes of this frame (keys in its order)."""
        blob: bytes = self.packb({
            "timestamp": timestamp, "arbitration_id": arbitration_id, "is_extended_id": is_extended_id,
            "is_remote_frame": False, "is_error_frame": False, "channel": self.channel, "dlc": len(data),
            "data": data, "is_fd": False, "bitrate_switch": False, "error_state_indicator": False,
        }, use_bin_type=True)
        return blob

    def sent(self, blob: bytes) -> None:
        """Remember ``blob`` until its loopback copy comes back (at most :data:`MAX_PENDING_ECHOES`)."""
        own = self.own
        own[blob] = own.get(blob, 0) + 1
        order = self.own_order
        order.append(blob)
        if len(order) > MAX_PENDING_ECHOES:
            self.forget(order.popleft())

    def forget(self, blob: bytes) -> None:
        """One copy of ``blob`` is no longer expected."""
        n = self.own.get(blob, 0) - 1
        if n > 0:
            self.own[blob] = n
        else:
            self.own.pop(blob, None)

    def recv(self, timeout_s: float | None) -> tuple[bytes, float] | None:
        """The next datagram and its kernel receive time stamp (s), waiting up to ``timeout_s``; None on timeout.
        Time blocked waiting for one is added to :attr:`wait_s`. Raises OSError from the socket."""
        sock = self.sock
        while True:
            try:
                blob, anc, _flags, _addr = sock.recvmsg(self.bufsize, self.ancsize, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if timeout_s is not None and timeout_s <= 0.0:
                    return None
                t0 = time.perf_counter()
                ready, _, _ = select.select([sock], [], [], timeout_s)
                self.wait_s += time.perf_counter() - t0
                if not ready:
                    return None
                continue
            ts = time.time()
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(cdata)
                    ts = sec + nsec * 1.0e-9
            return blob, ts


class Port:
    """A CAN bus port: send and receive :class:`Frame` objects, count them, optionally log them.

    On python-can's ``udp_multicast`` bus without a log, frames skip python-can's ``can.Message`` objects in both
    directions (the same datagrams on the wire; see :class:`_UdpFastPath`): about a third of a frame's cost there,
    and the multicast loopback copies of this port's own frames are kept from it by the kernel (or, where it cannot
    filter them, dropped before they are unpacked).

    Reception uses ``bus.recv`` directly in the caller's thread, not a ``can.Notifier`` with a
    ``BufferedReader``: no extra thread, frames come out in exactly the order the interface queued them, and a
    lockstep loop (simulator and controller on a ``virtual`` bus) stays deterministic. A port is not thread-safe:
    use it from one thread.

    Args:
        bus: the opened python-can bus (see :func:`open_bus`); the port owns it and shuts it down on close.
        log_path: if given, every frame sent and received is written with ``can.Logger`` (the format follows the
            suffix: ``.log`` candump, ``.asc``, ``.blf``, ``.csv``, ``.trc``, ...), flushed and closed on
            :meth:`close`. A received frame keeps the interface's receive time stamp, a sent one the time it was
            sent. With ``time_ordered_log`` the log is written in time-stamp order: a frame that arrived before
            this port sent one, but was read after, is written before it (sent frames are held back until a
            received frame or an empty receive queue shows that nothing older can come, at most
            :data:`MAX_HELD_FRAMES` of them); without, in the order the port handles them.
        channel: the channel name, recorded with sent frames (received frames carry the interface's).
        description: ``interface:channel``, for messages.
        drop_echoes: the interface hands this bus's own frames back (:data:`ECHOING_INTERFACES`); the port then
            drops, for every frame it sent, the first received frame with the same identifier, format and data.
            That cannot swallow another node's frame as long as each identifier has a single sender (as in any CAN
            design); :func:`open_bus` sets it.
        time_ordered_log: the interface's receive stamps are this host's wall clock
            (:data:`HOST_CLOCK_INTERFACES`), so sent and received frames can be put in time order; :func:`open_bus`
            sets it.

    Attributes:
        frames_sent: frames sent, per identifier.
        frames_received: frames received, per identifier (error frames excluded).
        error_frames: error frames received.
        echoes_dropped: own frames handed back by the interface and dropped (``drop_echoes``); 0 on the
            ``udp_multicast`` fast path where the kernel filters them out.
    """

    def __init__(
        self, bus: can.BusABC, *, log_path: Path | None = None, channel: str | None = None, description: str = "",
        drop_echoes: bool = False, time_ordered_log: bool = False,
    ) -> None:
        self._bus = bus
        self.channel = channel
        self.description = description or str(bus.channel_info)
        self.log_path = Path(log_path) if log_path is not None else None
        self._writer = _open_writer(self.log_path) if self.log_path is not None else None
        self.frames_sent: Counter[int] = Counter()
        self.frames_received: Counter[int] = Counter()
        self.error_frames = 0
        self.echoes_dropped = 0
        self._drop_echoes = drop_echoes
        self._pending: deque[tuple[int, bool, bytes]] = deque()
        self._pending_count: Counter[tuple[int, bool, bytes]] = Counter()
        self._closed = False
        self._time_ordered = time_ordered_log
        self._held: deque[can.Message] = deque()  # sent frames not written yet (time_ordered_log)
        # udp_multicast without a log: python-can's per-frame Message objects skipped (same datagrams, see
        # _UdpFastPath); with a log every frame goes through can.Message for the writer anyway
        self._fast = _UdpFastPath.attach(bus, channel) if self._writer is None else None
        if self._fast is not None and drop_echoes:
            self._fast.filter_own_frames()

    @property
    def closed(self) -> bool:
        """The port (and its bus) is closed."""
        return self._closed

    @property
    def wait_s(self) -> float | None:
        """Time :meth:`recv` spent blocked waiting for a frame, s, on the ``udp_multicast`` fast path; None on other
        interfaces (python-can waits inside its own ``recv``, which cannot tell waiting from work)."""
        return None if self._fast is None else self._fast.wait_s

    def _count_received(self, msg: can.Message) -> None:
        """Count a received frame and mark it received. A port never receives its own frames
        (receive_own_messages is off, echoes are dropped), so whatever it receives was received; python-can's
        socketcan marks every frame created on this host (MSG_DONTROUTE) as not received, also another process's
        (the simulator's, on vcan), which would then be logged as Tx."""
        msg.is_rx = True
        if msg.is_error_frame:
            self.error_frames += 1
        else:
            self.frames_received[msg.arbitration_id] += 1

    def _write(self, msg: can.Message) -> None:
        assert self._writer is not None
        try:
            self._writer.on_message_received(msg)
        except Exception as exc:
            raise LogFormatError(f"{self.log_path}: cannot write CAN log: {_one_line(exc)}") from None

    def _log_sent(self, msg: can.Message) -> None:
        if self._writer is None:
            return
        if not self._time_ordered:
            self._write(msg)
            return
        self._held.append(msg)
        if len(self._held) > MAX_HELD_FRAMES:
            self._write(self._held.popleft())

    def _write_held(self, up_to_s: float) -> None:
        """Write the held sent frames stamped at or before ``up_to_s`` (s, ``time.time()``)."""
        held = self._held
        while held and held[0].timestamp <= up_to_s:
            self._write(held.popleft())

    def _log_received(self, msg: can.Message) -> None:
        if self._writer is None:
            return
        self._write_held(msg.timestamp)
        self._write(msg)

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> Frame:
        """Send one classical CAN data frame; returns it as sent (time stamp: ``time.time()``, s).

        Raises:
            BusError: the port is closed, the frame is invalid (identifier range, more than 8 bytes) or the
                interface refused it (transmit buffer full, bus off, ...).
        """
        if self._closed:
            raise BusError(f"CAN bus {self.description}: send on a closed port")
        if len(data) > 8 or not 0 <= arbitration_id <= (0x1FFFFFFF if is_extended_id else 0x7FF):
            raise BusError(f"CAN bus {self.description}: invalid frame ID 0x{arbitration_id:X} with "
                           f"{len(data)} bytes (classical CAN: 11/29-bit ID, at most 8 bytes)")
        fast = self._fast
        if fast is not None:
            return self._send_fast(fast, arbitration_id, bytes(data), is_extended_id)
        msg = can.Message(
            timestamp=time.time(), arbitration_id=arbitration_id, data=data, is_extended_id=is_extended_id,
            is_rx=False, channel=self.channel, check=False,
        )
        try:
            self._bus.send(msg)
        except can.CanError as exc:
            raise BusError(f"CAN bus {self.description}: send 0x{arbitration_id:X} failed: {_one_line(exc)}") \
                from None
        self.frames_sent[arbitration_id] += 1
        if self._drop_echoes:
            key = (arbitration_id, is_extended_id, bytes(data))
            self._pending.append(key)
            self._pending_count[key] += 1
            if len(self._pending) > MAX_PENDING_ECHOES:
                self._forget(self._pending.popleft())
        self._log_sent(msg)
        return _to_frame(msg)

    def _send_fast(self, fast: _UdpFastPath, arbitration_id: int, data: bytes, is_extended_id: bool) -> Frame:
        ts = time.time()
        blob = fast.pack(arbitration_id, data, is_extended_id, ts)
        try:
            if fast.send_sock.sendto(blob, fast.dest) < len(blob):
                raise TimeoutError()
        except OSError as exc:  # TimeoutError included, as python-can maps it
            what = "CanTimeoutError" if isinstance(exc, TimeoutError) else "failed to send via socket"
            raise BusError(f"CAN bus {self.description}: send 0x{arbitration_id:X} failed: {what}") from None
        self.frames_sent[arbitration_id] += 1
        if self._drop_echoes and not fast.kernel_drops_own:
            fast.sent(blob)
        return Frame(ts, arbitration_id, data, is_extended_id, False, False, self.channel, False)

    def _recv_fast(self, fast: _UdpFastPath, timeout_s: float | None) -> Frame | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        own = fast.own
        while True:
            try:
                got = fast.recv(timeout_s)
            except OSError as exc:
                raise BusError(f"CAN bus {self.description}: receive failed: Failed to wait for IP/UDP socket: "
                               f"{_one_line(exc)}") from None
            if got is None:
                return None
            blob, ts = got
            if blob in own and self._drop_echoes:  # multicast loopback's copy of a frame this port sent
                fast.forget(blob)
                fast.own_order.remove(blob)
                self.echoes_dropped += 1
                if deadline is not None:
                    timeout_s = max(0.0, deadline - time.monotonic())
                continue
            try:
                d = fast.unpackb(blob, raw=False)
                data = d["data"]
                aid = d["arbitration_id"]
                plain = (type(d) is dict and len(d) == 11 and type(data) is bytes and len(data) == d["dlc"] <= 8
                         and type(aid) is int and not (d["is_fd"] or d["is_remote_frame"] or d["is_error_frame"]
                                                       or d["bitrate_switch"] or d["error_state_indicator"])
                         and 0 <= aid <= (0x1FFFFFFF if d["is_extended_id"] is True else 0x7FF)
                         and d["is_extended_id"] in (True, False))
            except Exception:
                plain = False
            if not plain:  # anything unusual: python-can's own unpacking and checks, as its recv does
                try:
                    msg = fast.unpack_message(blob, replace={"timestamp": ts}, check=True)
                except Exception:
                    raise BusError(f"CAN bus {self.description}: receive failed: could not unpack received "
                                   "message") from None
                self._count_received(msg)   # the sender's direction travels in the datagram: reset there
                return _to_frame(msg)
            self.frames_received[aid] += 1
            ch = d["channel"]
            return Frame(ts, aid, data, d["is_extended_id"], False, False, None if ch is None else str(ch), True)

    def _forget(self, key: tuple[int, bool, bytes]) -> None:
        self._pending_count[key] -= 1
        if not self._pending_count[key]:
            del self._pending_count[key]

    def _is_echo(self, msg: can.Message) -> bool:
        key = (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))
        if key not in self._pending_count:
            return False
        self._pending.remove(key)  # the oldest occurrence
        self._forget(key)
        self.echoes_dropped += 1
        return True

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """The next received frame, waiting up to ``timeout_s`` (s; 0 = poll, None = forever); None on timeout.

        Raises:
            BusError: the port is closed or the interface failed.
        """
        if self._closed:
            raise BusError(f"CAN bus {self.description}: receive on a closed port")
        fast = self._fast
        if fast is not None:
            return self._recv_fast(fast, timeout_s)
        called_s = time.time()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            try:
                msg = self._bus.recv(timeout_s)
            except can.CanError as exc:
                raise BusError(f"CAN bus {self.description}: receive failed: {_one_line(exc)}") from None
            if msg is None:  # nothing stamped before the call is still to come
                if self._held:
                    self._write_held(called_s)
                return None
            if not (self._pending_count and not msg.is_error_frame and self._is_echo(msg)):
                break
            if deadline is not None:  # an echo is not a frame: keep waiting for the rest of the timeout
                timeout_s = max(0.0, deadline - time.monotonic())
        self._count_received(msg)
        self._log_received(msg)
        return _to_frame(msg)

    def close(self) -> None:
        """Flush and close the log, shut the bus down. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._writer is not None:
                self._write_held(math.inf)
                self._writer.stop()
        except LogFormatError:
            raise
        except Exception as exc:
            raise LogFormatError(f"{self.log_path}: cannot finish CAN log: {_one_line(exc)}") from None
        finally:
            if self._fast is not None:
                self._fast.close()
            self._bus.shutdown()

    def __enter__(self) -> Port:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"Port({self.description}, {state}, sent={sum(self.frames_sent.values())}, " \
               f"received={sum(self.frames_received.values())})"


class PortLike(Protocol):
    """What a node needs of a port: :class:`Port` and wrappers such as :class:`tvhil.can.faults.FaultyPort`."""

    @property
    def frames_sent(self) -> Mapping[int, int]:
        """Frames sent, per identifier."""
        ...

    @property
    def frames_received(self) -> Mapping[int, int]:
        """Frames received, per identifier."""
        ...

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> object:
        """Send one frame."""
        ...

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """Receive one frame or None on timeout."""
        ...

    def close(self) -> None:
        """Flush logs and close."""
        ...


class PortWrapper:
    """A port that passes everything through to the wrapped ``port``: the base of wrappers that change one thing
    (fault injection, an attacker's turn after each send in tests); subclasses override what they change."""

    def __init__(self, port: PortLike) -> None:
        self.port = port

    @property
    def frames_sent(self) -> Mapping[int, int]:
        """Counters of the wrapped port."""
        return self.port.frames_sent

    @property
    def frames_received(self) -> Mapping[int, int]:
        """Counters of the wrapped port."""
        return self.port.frames_received

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> object:
        """Send through the wrapped port."""
        return self.port.send(arbitration_id, data, is_extended_id=is_extended_id)

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """Receive from the wrapped port."""
        return self.port.recv(timeout_s)

    def close(self) -> None:
        """Close the wrapped port."""
        self.port.close()


def read_log(path: Path) -> Iterator[Frame]:
    """The frames of a CAN log file, in file order; the format follows the suffix (``.log``, ``.asc``, ...).

    Raises:
        LogFormatError: unknown suffix, missing file or a malformed entry (raised while iterating).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESSAGE_READERS and suffix != ".gz":
        raise LogFormatError(f"{path}: unknown CAN log format {suffix or '(no suffix)'!r} "
                             f"(known: {', '.join(sorted(MESSAGE_READERS))})")
    if not path.is_file():
        raise LogFormatError(f"{path}: no such file")
    return _iter_log(path)


def _iter_log(path: Path) -> Iterator[Frame]:
    try:
        reader = can.LogReader(path)
    except Exception as exc:
        raise LogFormatError(f"{path}: cannot read CAN log: {_one_line(exc)}") from None
    with reader:
        try:
            for msg in reader:
                yield _to_frame(msg)
        except Exception as exc:  # readers raise ValueError, IndexError, struct.error, ... on malformed entries
            raise LogFormatError(f"{path}: malformed CAN log: {_one_line(exc)}") from None


# --------------------------------------------------------------------------------------------------------------
# offline replay: reading any CAN log robustly, writing frames stamped with the log's time

#: text formats python-can reads line by line: after a malformed line, reading resumes at the next one
TEXT_LOG_SUFFIXES: Final = frozenset({".log", ".asc", ".csv", ".trc"})
#: most malformed entries quoted in :attr:`LogSource.examples`
MAX_LOG_EXAMPLES: Final = 3
#: a text log whose first this many entries are all malformed is not a log of its format: reading stops
MAX_LEADING_MALFORMED: Final = 100


def _strict_trc_reader() -> Any:
    """python-can's TRC reader whose frame line that does not parse raises, as the other text readers' do (its own
    logs a warning and drops the line: a truncated .trc replayed with exit 0 and nothing counted), so that
    :class:`LogSource` counts it as malformed; a line with fewer data bytes than its DLC (cut short) too."""
    from can.io.trc import TRCReader
    from can.util import dlc2len

    class StrictTRCReader(TRCReader):
        def _parse_line(self, line: str) -> can.Message | None:
            cols = tuple(line.split(maxsplit=self._num_columns))
            try:
                msg: can.Message | None = self._parse_cols(cols)
            except IndexError:
                raise ValueError(f"{len(cols)} columns, too few for a frame (a line cut short?)") from None
            if msg is not None and msg.dlc and not msg.is_remote_frame:
                length = dlc2len(msg.dlc) if msg.is_fd else msg.dlc
                if len(msg.data) != length:
                    raise ValueError(f"DLC {msg.dlc} but {len(msg.data)} data bytes (a line cut short?)")
            return msg

    return StrictTRCReader


def _text_reader(suffix: str) -> Any:
    """The python-can reader class of a text log format (for .trc: :func:`_strict_trc_reader`'s)."""
    return _strict_trc_reader() if suffix == ".trc" else MESSAGE_READERS[suffix]


def log_format(path: Path) -> tuple[str, bool]:
    """(format suffix, gzip-compressed) of a CAN log file name: ``x.log`` -> (".log", False), ``x.asc.gz`` ->
    (".asc", True).

    Raises:
        LogFormatError: a suffix python-can cannot read (the message lists the ones it can).
    """
    path = Path(path)
    suffixes = [s.lower() for s in path.suffixes]
    compressed = bool(suffixes) and suffixes[-1] == ".gz"
    suffix = (suffixes[-2] if len(suffixes) >= 2 else "") if compressed else (suffixes[-1] if suffixes else "")
    if suffix not in MESSAGE_READERS:
        known = ", ".join(sorted(MESSAGE_READERS))
        shown = "".join(path.suffixes[-2:] if compressed else path.suffixes[-1:]) or "(no suffix)"
        raise LogFormatError(f"{path}: unknown CAN log format {shown!r} (python-can reads: {known}; "
                             f"each also gzip-compressed as e.g. .log.gz)")
    return suffix, compressed


class _Lines:
    """The lines of a text log, handed to a python-can reader and counted.

    After the reader fails on a malformed line, a new reader takes the same object and continues with the next
    line; it first gets the file's *preamble* again (the lines before the first frame: a CSV header, TRC ``;$``
    lines, ASC ``date``/``base`` lines), so it is in the state the first reader was in.
    """

    def __init__(self, text: Any) -> None:
        self._text = text
        self._pending: list[str] = []
        self.preamble: list[str] = []
        self.in_preamble = True
        self.line_no = 0
        self.last = ""

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        if self._pending:
            return self._pending.pop()
        line: str = next(self._text)
        self.line_no += 1
        self.last = line
        if self.in_preamble:
            self.preamble.append(line)
        return line

    def readline(self) -> str:
        """The next line, "" at the end (for readers that call ``readline``)."""
        try:
            return next(self)
        except StopIteration:
            return ""

    def first_frame_read(self) -> None:
        """The reader produced its first frame: the preamble ends before that frame's line."""
        if self.in_preamble:
            self.in_preamble = False
            if self.preamble:
                self.preamble.pop()

    def skip_bad_line(self) -> None:
        """The reader failed on the last line: never feed it again, and restart with the preamble."""
        if self.in_preamble and self.preamble and self.preamble[-1] is self.last:
            self.preamble.pop()
        self._pending = list(reversed(self.preamble))

    def close(self) -> None:
        """Readers close their file when done; the :class:`LogSource` owns it and closes it."""


class LogSource:
    """The frames of a CAN log file, in file order, for offline replay: any format python-can reads, chosen by
    suffix (``.log`` candump ``-L``, ``.asc``, ``.blf``, ``.trc``, ``.csv``, ``.db``, ``.mf4`` with asammdf, each also
    as ``.gz``).

    Bad entries never end in a traceback:

    * text formats (:data:`TEXT_LOG_SUFFIXES`): a malformed line (garbage, a line cut short by a truncated file) is
      counted in :attr:`skipped`, quoted in :attr:`examples` (the first :data:`MAX_LOG_EXAMPLES`) and skipped;
      reading goes on with the next line; but a file whose first :data:`MAX_LEADING_MALFORMED` entries are all
      malformed is not such a log: :class:`~tvhil.errors.LogFormatError`;
    * binary formats: python-can cannot resynchronise after a corrupt record, so iteration ends with a
      :class:`~tvhil.errors.LogFormatError` naming the file and how many frames came before it; the frames already
      yielded stand.

    Error frames are counted in :attr:`error_frames` and not yielded. A frame whose time stamp is not a finite number
    (``inf``, ``nan``: no replay can place or pace it) is malformed: counted in :attr:`skipped`, quoted, skipped.

    Args:
        path: the log file.

    Raises:
        LogFormatError: unknown suffix, missing file (here); an unreadable file or a corrupt binary record (while
            iterating).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.suffix, self.compressed = log_format(self.path)
        if self.path.is_dir():
            raise LogFormatError(f"{self.path}: is a folder, not a CAN log file")
        if not self.path.is_file():
            raise LogFormatError(f"{self.path}: no such file")
        self.size_bytes = self.path.stat().st_size
        self.frames = 0
        self.skipped = 0
        self.error_frames = 0
        self.examples: list[str] = []
        self._raw: Any = None
        self._lines: _Lines | None = None

    def check_readable(self) -> None:
        """Read the log up to its first frame (with a fresh reader: this source's counts are untouched), so that a
        file that is not a readable log of its format fails before anything is written.

        Raises:
            LogFormatError: the file cannot be read, is not a log of its format, or holds no CAN frame.
        """
        probe = LogSource(self.path)
        frames = probe.stamped(ids=())
        try:
            next(frames)
        except StopIteration:
            raise LogFormatError(probe.no_frame_problem()) from None
        finally:
            probe.close()

    def no_frame_problem(self) -> str:
        """Why a log that gave no frame gave none (after iterating it): its malformed entries, or an empty file."""
        if self.skipped:
            example = f"; e.g. {self.examples[0]}" if self.examples else ""
            return f"{self.path}: no CAN frame in it: {self.skipped} malformed entries{example}"
        return f"{self.path}: no CAN frame in it ({'an empty file' if self.size_bytes == 0 else 'no frame entries'})"

    def fraction_read(self) -> float | None:
        """How much of the file has been read, 0..1 (None when the format does not tell)."""
        raw = self._raw
        if raw is None or not self.size_bytes:
            return None
        try:
            return min(1.0, float(raw.tell()) / self.size_bytes)
        except (OSError, ValueError):
            return None

    def _note(self, where: str, exc: BaseException) -> None:
        self.skipped += 1
        if len(self.examples) < MAX_LOG_EXAMPLES:
            self.examples.append(f"{where}: {_one_line(exc)}")

    def _untimed(self, frame: Frame, where: str) -> bool:
        """True (and the frame noted as malformed) when ``frame``'s time stamp is not a finite number."""
        if math.isfinite(frame.timestamp_s):
            return False
        self._note(where, ValueError(f"time stamp {frame.timestamp_s} is not a finite number"))
        return True

    def _check_not_garbage(self) -> None:
        """Give up on a file whose first :data:`MAX_LEADING_MALFORMED` entries are all malformed: it is not a log of
        its suffix's format at all."""
        if self.frames == 0 and self.skipped >= MAX_LEADING_MALFORMED:
            raise LogFormatError(f"{self.path}: not a {self.suffix} CAN log: none of its first {self.skipped} "
                                 f"entries is a frame ({self.examples[0]})")

    def _open(self) -> Any:
        try:
            raw = open(self.path, "rb")
        except OSError as exc:
            raise LogFormatError(f"{self.path}: cannot read: {exc.strerror}") from None
        self._raw = raw
        return raw

    def __iter__(self) -> Iterator[Frame]:
        if self.suffix == ".log":
            for _t, frame in self.stamped():
                if frame is not None:  # always, without an identifier filter
                    yield frame
            return
        raw = self._open()
        try:
            if self.suffix in TEXT_LOG_SUFFIXES:
                yield from self._iter_text(raw)
            else:
                yield from self._iter_binary(raw)
        finally:
            self.close()

    def stamped(self, ids: Container[int] | None = None) -> Iterator[tuple[float, Frame | None]]:
        """(time stamp, frame) of every frame, in file order, with the counting and the skipping of bad entries of
        iterating the source; with ``ids``, a frame of another identifier comes as (time stamp, None): validated and
        counted as every frame, but never built (a replay that uses 3 of a car's 50 identifiers, say)."""
        if self.suffix != ".log":
            for frame in self:
                yield frame.timestamp_s, (frame if ids is None or frame.arbitration_id in ids else None)
            return
        raw = self._open()
        try:
            yield from self._iter_candump(raw, ids)
        finally:
            self.close()

    def _iter_text(self, raw: Any) -> Iterator[Frame]:
        import gzip
        import io

        import zlib

        binary = gzip.GzipFile(fileobj=raw, mode="rb") if self.compressed else raw
        lines = _Lines(io.TextIOWrapper(binary, encoding="utf-8", errors="replace", newline=None))
        self._lines = lines
        reader_type: Any = _text_reader(self.suffix)
        last_failure = -1
        while True:
            try:
                reader = reader_type(file=lines)
                for msg in reader:
                    lines.first_frame_read()
                    if msg.is_error_frame:
                        self.error_frames += 1
                        continue
                    frame = _to_frame(msg)
                    if self._untimed(frame, f"line {lines.line_no} {lines.last.strip()[:60]!r}"):
                        self._check_not_garbage()
                        continue
                    self.frames += 1
                    yield frame
                return
            except (OSError, EOFError, zlib.error) as exc:  # gzip: not gzip, truncated, or a corrupt stream
                raise LogFormatError(f"{self.path}: {_gzip_problem(exc)} after line {lines.line_no} "
                                     f"({self.frames} frames read)") from None
            except Exception as exc:  # python-can's readers raise ValueError, IndexError, TypeError, ...
                if lines.line_no == last_failure:
                    raise LogFormatError(f"{self.path}: malformed CAN log at line {lines.line_no}: "
                                         f"{_one_line(exc)}") from None
                last_failure = lines.line_no
                self._note(f"line {lines.line_no} {lines.last.strip()[:60]!r}", exc)
                self._check_not_garbage()
                lines.skip_bad_line()

    def _iter_candump(self, raw: Any, ids: Container[int] | None) -> Iterator[tuple[float, Frame | None]]:
        """candump ``-L`` lines (see :meth:`stamped`): the plain data frames (nearly all of them) parsed here,
        straight into :class:`Frame` (or not at all, for an identifier outside ``ids``); anything else (CAN FD,
        remote and error frames) by python-can's own reader, one line at a time. A line neither accepts is
        malformed: counted, quoted and skipped. Unlike python-can, an odd number of hex digits is malformed, not
        padded with a zero nibble (it is what a line cut short looks like)."""
        import gzip
        import io

        import zlib

        from can.io.canutils import CanutilsLogReader

        binary = gzip.GzipFile(fileobj=raw, mode="rb") if self.compressed else raw
        text = io.TextIOWrapper(binary, encoding="utf-8", errors="replace", newline=None)
        fromhex = bytes.fromhex
        isfinite = math.isfinite
        plain = _CANDUMP_PLAIN.fullmatch
        line_no = 0
        try:
            for line in text:
                line_no += 1
                m = plain(line)
                if m is not None:  # nearly every line: checked by the pattern, nothing to validate but the flag
                    ts, channel, ident, hexdata, direction = m.groups()
                    can_id = int(ident, 16)
                    if not can_id & _CAN_ERR_FLAG:
                        t = float(ts)
                        self.frames += 1
                        can_id &= 0x1FFFFFFF
                        if ids is not None and can_id not in ids:
                            yield t, None
                        else:
                            yield t, Frame(t, can_id, fromhex(hexdata), len(ident) > 3, False, False, channel,
                                           direction != "T" and direction != "t")
                        continue
                parts = line.split()
                n = len(parts)
                if n == 0:
                    continue
                try:
                    if (n == 3 or (n == 4 and parts[3] in ("R", "T", "r", "t"))) and parts[0][:1] == "(":
                        ts, channel, body = parts[0], parts[1], parts[2]
                        i = body.find("#")
                        if i > 0 and body[i + 1:i + 2] not in ("#", "R", "r") and ts[-1] == ")":
                            can_id = int(body[:i], 16)
                            if not can_id & _CAN_ERR_FLAG:
                                hexdata = body[i + 1:]
                                if len(hexdata) & 1:
                                    raise ValueError("odd number of hex digits (a line cut short?)")
                                data = fromhex(hexdata)
                                if len(data) > 8:
                                    raise ValueError(f"{len(data)} data bytes in a classical CAN frame")
                                t = float(ts[1:-1])
                                if not isfinite(t):
                                    raise ValueError(f"time stamp {ts[1:-1]} is not a finite number")
                                self.frames += 1
                                can_id &= 0x1FFFFFFF
                                if ids is not None and can_id not in ids:
                                    yield t, None
                                else:
                                    yield t, Frame(t, can_id, data, i > 3, False, False, channel,
                                                   n == 3 or parts[3] in ("R", "r"))
                                continue
                    msgs = list(CanutilsLogReader(file=io.StringIO(line)))
                except Exception as exc:  # ValueError from int/float/fromhex, python-can's own errors
                    self._note(f"line {line_no} {line.strip()[:60]!r}", exc)
                    self._check_not_garbage()
                    continue
                for msg in msgs:
                    if msg.is_error_frame:
                        self.error_frames += 1
                        continue
                    frame = _to_frame(msg)
                    if self._untimed(frame, f"line {line_no} {line.strip()[:60]!r}"):
                        self._check_not_garbage()
                        continue
                    self.frames += 1
                    yield frame.timestamp_s, (frame if ids is None or frame.arbitration_id in ids else None)
        except (OSError, EOFError, zlib.error) as exc:  # gzip: not gzip, truncated, or a corrupt stream
            raise LogFormatError(f"{self.path}: {_gzip_problem(exc)} after line {line_no} "
                                 f"({self.frames} frames read)") from None

    def _iter_binary(self, raw: Any) -> Iterator[Frame]:
        import gzip

        fileobj = gzip.GzipFile(fileobj=raw, mode="rb") if self.compressed else raw
        reader_type: Any = MESSAGE_READERS[self.suffix]
        try:
            reader = reader_type(self.path) if self.suffix == ".db" else reader_type(file=fileobj)
        except NotImplementedError as exc:  # .mf4 without asammdf
            raise LogFormatError(f"{self.path}: cannot read {self.suffix} logs here: {_one_line(exc)} "
                                 "(pip install 'python-can[mf4]')") from None
        except Exception as exc:
            raise LogFormatError(f"{self.path}: cannot read CAN log: {_one_line(exc)}") from None
        try:
            for msg in reader:
                if msg.is_error_frame:
                    self.error_frames += 1
                    continue
                frame = _to_frame(msg)
                if self._untimed(frame, f"the record after frame {self.frames}"):
                    continue
                self.frames += 1
                yield frame
            # python-can's BLF reader stops quietly at a cut; the header knows the whole file's size
            expected = getattr(reader, "file_size", None) if self.suffix == ".blf" and not self.compressed else None
            if isinstance(expected, int) and 0 < self.size_bytes < expected:
                raise LogFormatError(f"{self.path}: truncated CAN log: {self.size_bytes:,} of the {expected:,} bytes "
                                     f"its header announces ({self.frames} frames read)")
        except LogFormatError:
            raise
        except Exception as exc:  # struct.error, zlib.error, ValueError, ... on a corrupt or truncated record
            raise LogFormatError(f"{self.path}: corrupt or truncated CAN log after {self.frames} frames: "
                                 f"{_one_line(exc) if str(exc) else type(exc).__name__}") from None
        finally:
            try:
                reader.stop()
            except Exception:
                pass

    def close(self) -> None:
        """Close the file (idempotent)."""
        raw, self._raw = self._raw, None
        if raw is not None:
            raw.close()


def _gzip_problem(exc: BaseException) -> str:
    """What a failure of reading a (compressed) log's stream means, in words."""
    import gzip

    if isinstance(exc, gzip.BadGzipFile):
        return f"not a gzip file ({_one_line(exc)})"
    if isinstance(exc, EOFError):
        return "truncated: the compressed stream ends early"
    return f"corrupt or unreadable stream ({_one_line(exc) or type(exc).__name__})"


#: candump's error-frame flag in the identifier (python-can's CAN_ERR_FLAG)
_CAN_ERR_FLAG: Final = 0x20000000
#: the plain candump -L line of a classical data frame: ``(SECONDS.FRACTION) CHANNEL ID#DATA`` with single spaces,
#: 1-8 hex digits of identifier, 0-8 whole bytes of data, an optional direction R or T, nothing after it; exactly
#: lines the general parser (split on whitespace) reads as such a frame, with the same fields: everything else
#: goes to it
_CANDUMP_PLAIN: Final = re.compile(
    r"\(([0-9]+\.[0-9]+)\) (\S+) ([0-9A-Fa-f]{1,8})#((?:[0-9A-Fa-f]{2}){0,8})(?: ([RTrt]))?\s*")


class _CandumpWriter:
    """A candump ``-L`` log (``.log``) written straight from a frame's fields, byte for byte what python-can's
    ``CanutilsLogWriter`` writes for a sent classical frame (the tests compare them), without a ``can.Message`` per
    frame: ``(%f) CHANNEL ID#DATA T``, the identifier as 3 (11-bit) or 8 (29-bit) upper-case hex digits, a channel
    that is a number written ``canN``, a time stamp before the first frame's written as the first frame's."""

    def __init__(self, path: Path, channel: str | None) -> None:
        import locale

        ch = channel if channel is not None else "vcan0"  # python-can's default channel
        self._channel = f"can{ch}" if ch.isdigit() else ch
        self._first: float | None = None
        self._fh = open(path, "w", encoding=locale.getpreferredencoding(False))

    def write(self, t_s: float, arbitration_id: int, data: bytes, is_extended_id: bool) -> None:
        """One frame sent at ``t_s``."""
        first = self._first
        if first is None:
            first = self._first = t_s or 0.0
        ident = f"{arbitration_id:08X}" if is_extended_id else f"{arbitration_id:03X}"
        self._fh.write(f"({first if t_s < first else t_s:f}) {self._channel} {ident}#{data.hex().upper()} T\n")

    def stop(self) -> None:
        """Flush and close the file."""
        self._fh.close()


class LogPort:
    """A port without a bus, for offline replay (a :class:`PortLike`): every frame sent goes to a CAN log (or
    nowhere when ``log_path`` is None), stamped with :attr:`now_s`, the caller's time line (a replayed log's time
    stamps); nothing is ever received. The format follows the suffix, as for :class:`Port` (a ``.log`` is written
    by :class:`_CandumpWriter`, as python-can would, only faster).

    Args:
        log_path: where the sent frames go, or None.
        channel: the channel recorded with each frame.

    Attributes:
        now_s: the time stamp given to the next frame sent, s.
        frames_sent: frames sent, per identifier.
        frames_received: always empty.

    Raises:
        LogFormatError: ``log_path`` has a suffix python-can cannot write, or cannot be created.
    """

    def __init__(self, log_path: Path | None = None, *, channel: str | None = "tvhil") -> None:
        self.channel = channel
        self.description = "replay"
        self.log_path = Path(log_path) if log_path is not None else None
        self._writer: MessageWriter | None = None
        self._candump: _CandumpWriter | None = None
        if self.log_path is not None and self.log_path.suffix.lower() == ".log":
            try:
                self._candump = _CandumpWriter(self.log_path, channel)
            except OSError as exc:
                raise LogFormatError(f"{self.log_path}: cannot write CAN log: {_one_line(exc)}") from None
        elif self.log_path is not None:
            self._writer = _open_writer(self.log_path)
        self.frames_sent: Counter[int] = Counter()
        self.frames_received: Counter[int] = Counter()
        self.now_s = 0.0
        self._closed = False

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> Frame:
        """Write one frame stamped :attr:`now_s` (BusError for an invalid frame or a closed port)."""
        if self._closed:
            raise BusError(f"CAN bus {self.description}: send on a closed port")
        if len(data) > 8 or not 0 <= arbitration_id <= (0x1FFFFFFF if is_extended_id else 0x7FF):
            raise BusError(f"CAN bus {self.description}: invalid frame ID 0x{arbitration_id:X} with "
                           f"{len(data)} bytes (classical CAN: 11/29-bit ID, at most 8 bytes)")
        data = bytes(data)
        self.frames_sent[arbitration_id] += 1
        try:
            if self._candump is not None:
                self._candump.write(self.now_s, arbitration_id, data, is_extended_id)
            elif self._writer is not None:
                self._writer.on_message_received(can.Message(
                    timestamp=self.now_s, arbitration_id=arbitration_id, data=data, is_extended_id=is_extended_id,
                    is_rx=False, channel=self.channel, check=False,
                ))
        except Exception as exc:
            raise LogFormatError(f"{self.log_path}: cannot write CAN log: {_one_line(exc)}") from None
        return Frame(self.now_s, arbitration_id, data, is_extended_id, False, False, self.channel, False)

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """Nothing is ever received: None."""
        return None

    def close(self) -> None:
        """Flush and close the log. Idempotent."""
        if self._closed:
            return
        self._closed = True
        writer = self._candump or self._writer
        if writer is not None:
            try:
                writer.stop()
            except Exception as exc:
                raise LogFormatError(f"{self.log_path}: cannot finish CAN log: {_one_line(exc)}") from None


def write_log(path: Path, frames: Iterator[Frame] | list[Frame]) -> int:
    """Write ``frames`` to a CAN log (format by suffix, time stamps kept); returns how many were written.

    Raises:
        LogFormatError: unknown suffix or the file cannot be written.
    """
    writer = _open_writer(Path(path))
    n = 0
    try:
        for f in frames:
            writer.on_message_received(can.Message(
                timestamp=f.timestamp_s, arbitration_id=f.arbitration_id, data=f.data,
                is_extended_id=f.is_extended_id, is_remote_frame=f.is_remote_frame, is_error_frame=f.is_error_frame,
                channel=f.channel, is_rx=f.is_rx, check=False,
            ))
            n += 1
    except Exception as exc:
        raise LogFormatError(f"{path}: cannot write CAN log: {_one_line(exc)}") from None
    finally:
        try:
            writer.stop()
        except Exception:
            pass
    return n
