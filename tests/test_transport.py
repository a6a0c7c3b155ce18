"""Transport over python-can's in-process ``virtual`` interface (no kernel CAN, no network, no sleeps)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from tvhil.can import transport
from tvhil.can.codec import Codec, ImuFrame, SteeringFrame, TorqueCmdFrame
from tvhil.can.e2e import E2EStatus
from tvhil.errors import BusError, LogFormatError, UsageError
from tvhil.can.transport import BusConfig, Frame, Port, open_bus, read_log, resolve_config

_names = itertools.count()


@pytest.fixture
def channel() -> str:
    """A virtual channel no other test uses."""
    return f"tvhil-test-{next(_names)}"


@pytest.fixture(autouse=True)
def no_user_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[None]:
    """Isolate python-can's configuration: empty HOME, no CAN_* variables, no /etc/can.conf."""
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/can.conf", "~/.can", "~/.canrc"])
    monkeypatch.setattr(can, "rc", {})
    yield


def _pair(channel: str, **kwargs: Path) -> tuple[Port, Port]:
    a = open_bus(BusConfig("virtual", channel), log_path=kwargs.get("log_a"))
    b = open_bus(BusConfig("virtual", channel), log_path=kwargs.get("log_b"))
    return a, b


def test_two_ports_exchange_frames_in_order(channel: str) -> None:
    a, b = _pair(channel)
    with a, b:
        sent = [a.send(0x100 + i, bytes([i] * (i % 9))) for i in range(20)]
        assert all(not f.is_rx for f in sent)
        got = [b.recv(0.0) for _ in range(20)]
        assert b.recv(0.0) is None and a.recv(0.0) is None  # nothing more; no echo of own frames
        assert [(f.arbitration_id, f.data) for f in got if f] == [(f.arbitration_id, f.data) for f in sent]
        first = got[0]
        assert isinstance(first, Frame) and first.is_rx and first.channel == channel
        assert not first.is_extended_id and not first.is_error_frame
        b.send(0x0A0, b"\x01\x02\x03")
        back = a.recv(0.0)
        assert back is not None and (back.arbitration_id, back.data) == (0x0A0, b"\x01\x02\x03")
        assert sum(a.frames_sent.values()) == 20 and b.frames_received[0x105] == 1
        assert a.frames_received == {0x0A0: 1} and b.frames_sent == {0x0A0: 1}
    assert a.closed and b.closed


def test_extended_ids(channel: str) -> None:
    a, b = _pair(channel)
    with a, b:
        a.send(0x18FF0012, b"\xaa", is_extended_id=True)
        f = b.recv(0.0)
        assert f is not None and f.is_extended_id and f.arbitration_id == 0x18FF0012


def test_codec_over_the_virtual_bus(channel: str) -> None:
    car, tvc = _pair(channel)
    tx, rx = Codec(), Codec()
    with car, tvc:
        for _ in range(3):
            car.send(*tx.encode(SteeringFrame(0.1, 0.0)))
            car.send(*tx.encode(ImuFrame(0.2, 0.0, 1.0)))
        statuses = []
        while (frame := tvc.recv(0.0)) is not None:
            decoded = rx.decode(frame.arbitration_id, frame.data, frame.timestamp_s)
            assert decoded is not None
            statuses.append((decoded.name, decoded.status))
        assert statuses == [("VEH_STEERING", E2EStatus.INITIAL), ("VEH_IMU", E2EStatus.INITIAL),
                            ("VEH_STEERING", E2EStatus.OK), ("VEH_IMU", E2EStatus.OK),
                            ("VEH_STEERING", E2EStatus.OK), ("VEH_IMU", E2EStatus.OK)]
        tvc.send(*tx.encode(TorqueCmdFrame(100.0, 120.0, 2)))
        cmd = car.recv(0.0)
        assert cmd is not None
        decoded = rx.decode(cmd.arbitration_id, cmd.data)
        assert decoded is not None and decoded.record == TorqueCmdFrame(100.0, 120.0, 2)


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_log_contains_exactly_the_frames_sent_and_received(channel: str, tmp_path: Path, suffix: str) -> None:
    log = tmp_path / f"a{suffix}"
    a, b = _pair(channel, log_a=log)
    expected: list[tuple[int, bytes, bool]] = []
    with a, b:
        for i in range(5):
            a.send(0x110 + i, bytes([i, 0xFF, 0x55]))
            expected.append((0x110 + i, bytes([i, 0xFF, 0x55]), False))
            b.send(0x0A0, bytes(range(i, i + 6)))
        b.send(0x300, b"")          # received: logged; the peer's own log is not configured
        for _ in range(6):
            f = a.recv(0.0)
            assert f is not None
            expected.append((f.arbitration_id, f.data, True))
        assert a.recv(0.0) is None
    frames = list(read_log(log))
    assert sorted((f.arbitration_id, f.data, f.is_rx) for f in frames) == sorted(expected)
    assert len(frames) == 11
    # logged in time order, not in the order the port handled them (the 5 sends, then the 6 receptions): each of
    # the peer's frames was sent after a's frame of the same round and before the next (issue 19 item 10)
    assert [f.is_rx for f in frames] == [False, True] * 5 + [True]
    assert all(x.timestamp_s <= y.timestamp_s for x, y in zip(frames, frames[1:]))


@pytest.mark.parametrize("channel_name", ["tvhil", "1", None])
def test_replay_port_writes_a_candump_log_byte_for_byte_as_python_can(tmp_path: Path, channel_name: str | None) -> None:
    """LogPort writes ``.log`` itself (no can.Message per frame): the same bytes as python-can's CanutilsLogWriter,
    standard and extended identifiers, empty and full payloads, a time stamp before the first frame's, a channel
    that is a number (written canN) or none (python-can's vcan0); the frames it returns are as before."""
    sends = [(12.5, 0x0A0, b"\x01\x02\x03", False), (12.5, 0x300, b"", False), (12.51, 0x1ABCDE, bytes(range(8)), True),
             (3.0, 0x7FF, b"\xff" * 8, False), (0.0, 0x000, b"\x00", False), (1e5 + 0.1234567, 0x123, b"\xab", False)]
    ours = tmp_path / "ours.log"
    port = transport.LogPort(ours, channel=channel_name)
    returned = []
    for t, fid, data, ext in sends:
        port.now_s = t
        returned.append(port.send(fid, data, is_extended_id=ext))
    port.close()
    ref = tmp_path / "ref.log"
    writer = can.Logger(ref)
    for t, fid, data, ext in sends:
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=ext,
                                               is_rx=False, channel=channel_name, check=False))
    writer.stop()
    assert ours.read_bytes() == ref.read_bytes()
    assert returned == [Frame(t, fid, data, ext, False, False, channel_name, False) for t, fid, data, ext in sends]
    assert port.frames_sent == {fid: 1 for _, fid, _, _ in sends}


def test_unknown_log_suffix(channel: str, tmp_path: Path) -> None:
    with pytest.raises(LogFormatError) as info:
        open_bus(BusConfig("virtual", channel), log_path=tmp_path / "frames.xyz")
    assert "unknown CAN log format '.xyz'" in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(LogFormatError, match="unknown CAN log format"):
        read_log(tmp_path / "frames.xyz")
    with pytest.raises(LogFormatError, match="no such file"):
        read_log(tmp_path / "missing.log")
    with pytest.raises(LogFormatError, match="cannot write CAN log"):
        open_bus(BusConfig("virtual", channel), log_path=tmp_path / "no" / "dir" / "x.log")


def test_malformed_log(tmp_path: Path) -> None:
    bad = tmp_path / "bad.log"
    bad.write_text("(1.0) vcan0 100#0102 R\n(2.0) vcan0 1G0#zz R\n")
    frames = read_log(bad)
    with pytest.raises(LogFormatError) as info:
        list(frames)
    assert str(info.value).startswith(f"{bad}: malformed CAN log:") and "\n" not in str(info.value)


def test_unknown_interface_is_one_line_usage_error() -> None:
    """A name python-can does not know is bad input (exit status 2, as the README says), not a bus that failed."""
    with pytest.raises(UsageError) as info:
        open_bus(BusConfig("no_such_interface", "chan7"))
    text = str(info.value)
    assert text.startswith("unknown CAN interface 'no_such_interface' (python-can's: ") and "\n" not in text
    assert "socketcan" in text and "udp_multicast" in text and info.value.exit_code == 2


@pytest.mark.parametrize("exc", [OSError(19, "No such device"), ImportError("no module named vendorlib"),
                                 NameError("name 'canGetNumberOfChannels' is not defined"),
                                 can.CanInterfaceNotImplementedError("msgpack not installed"),
                                 can.CanInitializationError("channel\nnot found")])
def test_interface_failures_are_one_line_bus_errors(monkeypatch: pytest.MonkeyPatch, exc: Exception) -> None:
    def failing_bus(**kwargs: object) -> can.BusABC:
        raise exc

    monkeypatch.setattr(transport.can, "Bus", failing_bus)
    with pytest.raises(BusError) as info:
        open_bus(BusConfig("socketcan", "vcan9"))
    text = str(info.value)
    assert "interface 'socketcan', channel 'vcan9'" in text and "\n" not in text


def test_resolution_order(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # nothing configured: socketcan on vcan0, never receive own messages
    cfg = resolve_config()
    assert (cfg["interface"], cfg["channel"], cfg["receive_own_messages"]) == ("socketcan", "vcan0", False)
    # a config file
    (tmp_path / "home" / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from_file\nbitrate = 250000\n")
    cfg = resolve_config()
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "from_file", 250000)
    # environment variables beat the file
    monkeypatch.setenv("CAN_CHANNEL", "from_env")
    assert resolve_config()["channel"] == "from_env"
    # explicit arguments beat everything; receive_own_messages is forced off
    cfg = resolve_config(BusConfig("virtual", "explicit", 500_000, {"receive_own_messages": True}))
    assert (cfg["channel"], cfg["bitrate"], cfg["receive_own_messages"]) == ("explicit", 500_000, False)


def test_environment_selects_the_interface(monkeypatch: pytest.MonkeyPatch, channel: str) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    with open_bus() as a, open_bus(BusConfig(channel=channel)) as b:
        assert a.description == f"virtual:{channel}"
        a.send(0x123, b"\x01")
        f = b.recv(0.0)
        assert f is not None and f.arbitration_id == 0x123


def test_send_errors(channel: str) -> None:
    a = open_bus(BusConfig("virtual", channel))
    with pytest.raises(BusError, match="at most 8 bytes"):
        a.send(0x100, bytes(9))
    with pytest.raises(BusError, match="invalid frame ID 0x800"):
        a.send(0x800, b"")
    a.close()
    a.close()  # idempotent
    with pytest.raises(BusError, match="closed port"):
        a.send(0x100, b"")
    with pytest.raises(BusError, match="closed port"):
        a.recv(0.0)


def test_interface_send_failure_is_bus_error(channel: str) -> None:
    class Refusing(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel=channel)
            self.channel_info = "refusing"

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full")

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            raise can.CanOperationError("bus off")

    port = Port(Refusing(), description="test:refusing")
    with pytest.raises(BusError, match="send 0x100 failed: Transmit buffer full"):
        port.send(0x100, b"")
    with pytest.raises(BusError, match="receive failed: bus off"):
        port.recv(0.0)
    assert port.frames_sent == {}
    port.close()


class _LoopbackBus(can.BusABC):
    """Like udp_multicast: every sent frame comes back to the sender; ``inject`` adds a peer's frame."""

    def __init__(self) -> None:
        super().__init__(channel="loop")
        self.channel_info = "loopback"
        self.queue: list[can.Message] = []

    def inject(self, arbitration_id: int, data: bytes) -> None:
        self.queue.append(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.queue.append(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                                      is_extended_id=msg.is_extended_id))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.queue.pop(0) if self.queue else None), False


def test_port_drops_the_echoes_of_its_own_frames(tmp_path: Path) -> None:
    bus = _LoopbackBus()
    log = tmp_path / "echo.log"
    with Port(bus, drop_echoes=True, log_path=log) as port:
        port.send(0x150, b"\x01")
        bus.inject(0x0A0, b"\x02")   # the peer's frame arrives between our echoes
        port.send(0x150, b"\x01")    # the same frame twice: two echoes to drop
        port.send(0x140, b"\x03")
        bus.inject(0x300, b"\x04")
        got = [port.recv(0.0), port.recv(0.0)]
        assert port.recv(0.0) is None
        assert [(f.arbitration_id, f.data) for f in got if f] == [(0x0A0, b"\x02"), (0x300, b"\x04")]
        assert port.echoes_dropped == 3 and port.frames_received == {0x0A0: 1, 0x300: 1}
    assert sorted((f.arbitration_id, f.is_rx) for f in read_log(log)) == [
        (0x0A0, True), (0x140, False), (0x150, False), (0x150, False), (0x300, True)]


def test_without_drop_echoes_the_loopback_is_visible() -> None:
    bus = _LoopbackBus()
    with Port(bus) as port:
        port.send(0x150, b"\x01")
        f = port.recv(0.0)
        assert f is not None and f.arbitration_id == 0x150 and port.echoes_dropped == 0


def test_open_bus_drops_echoes_for_udp_multicast(monkeypatch: pytest.MonkeyPatch) -> None:
    # no multicast socket is opened: python-can's Bus is replaced by the loopback fake
    made: list[dict[str, object]] = []

    def fake_bus(**kwargs: object) -> can.BusABC:
        made.append(kwargs)
        return _LoopbackBus()

    monkeypatch.setattr(transport.can, "Bus", fake_bus)
    with open_bus(BusConfig("udp_multicast", "239.74.0.9")) as port:
        port.send(0x100, b"")
        assert port.recv(0.0) is None and port.echoes_dropped == 1
    assert made[0]["interface"] == "udp_multicast" and made[0]["receive_own_messages"] is False
    with open_bus(BusConfig("virtual", "x")) as port:
        port.send(0x100, b"")
        assert port.recv(0.0) is not None  # other interfaces suppress echoes themselves: nothing is dropped


def test_frames_from_other_local_processes_are_received_frames(channel: str, tmp_path: Path) -> None:
    """python-can's socketcan marks a frame sent by any socket of this host (MSG_DONTROUTE) as ``is_rx=False``,
    so the simulator's frames on vcan would reach the controller, and its log, as if the controller had sent them.
    A port never receives its own frames, so it records everything it receives as received."""
    log = tmp_path / "rx.asc"
    a, b = _pair(channel, log_b=log)
    real_recv = b._bus.recv

    def socketcan_like_recv(timeout: float | None = None) -> can.Message | None:
        msg = real_recv(timeout)
        if msg is not None:
            msg.is_rx = False        # what socketcan's capture_message reports for a local sender
        return msg

    b._bus.recv = socketcan_like_recv  # type: ignore[method-assign]
    with a, b:
        a.send(0x123, b"\x01\x02")
        got = b.recv(0.0)
        assert got is not None and got.is_rx and got.arbitration_id == 0x123
    assert [(f.arbitration_id, f.is_rx) for f in read_log(log)] == [(0x123, True)]
