"""End-to-end protection of CAN frames, AUTOSAR E2E profile 1 style: CRC-8 and alive counter, receiver state
machine. Pure Python. Design notes: docs/design/can.md."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Final

#: the alive counter runs 0..COUNTER_MODULO-1 (profile 1: 0..14)
COUNTER_MODULO: Final = 15
#: byte holding the CRC
CRC_BYTE: Final = 0
#: byte whose low nibble holds the alive counter
COUNTER_BYTE: Final = 1

_POLY: Final = 0x1D


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE: Final = _make_table()


def crc8_register(data: bytes | bytearray | memoryview, register: int) -> int:
    """Run the CRC-8 SAE J1850 register (polynomial 0x1D, MSB first) over ``data``; no final XOR."""
    table = _TABLE
    crc = register
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc8_j1850(data: bytes | bytearray | memoryview, init: int = 0xFF) -> int:
    """CRC-8 SAE J1850 as AUTOSAR ``Crc_CalculateCRC8``: polynomial 0x1D, initial register ``init``, final XOR 0xFF.

    Check value: ``crc8_j1850(b"123456789") == 0x4B``. To continue a CRC over a further block (AUTOSAR
    ``IsFirstCall = FALSE``), pass ``init=previous_result ^ 0xFF``.
    """
    return crc8_register(data, init) ^ 0xFF


def data_id_prefix(data_id: int) -> int:
    """CRC register after the data ID bytes (low, then high; profile 1 DATAID_BOTH, start register 0x00)."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data ID {data_id} is not a 16-bit unsigned integer")
    return _TABLE[_TABLE[data_id & 0xFF] ^ (data_id >> 8)]


def p01_crc(data_id: int, payload: bytes | bytearray | memoryview) -> int:
    """Profile 1 CRC of ``payload`` (byte 0, the CRC byte itself, is excluded) for ``data_id``."""
    return crc8_register(memoryview(payload)[1:], data_id_prefix(data_id))


def protect(payload: bytearray, data_id: int, counter: int) -> None:
    """Write ``counter`` into the low nibble of byte 1 and the profile 1 CRC into byte 0, in place."""
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"E2E counter {counter} outside 0..{COUNTER_MODULO - 1}")
    if len(payload) < 2:
        raise ValueError("an E2E-protected payload needs at least 2 bytes (CRC and counter)")
    payload[COUNTER_BYTE] = (payload[COUNTER_BYTE] & 0xF0) | counter
    payload[CRC_BYTE] = p01_crc(data_id, payload)


class E2EStatus(IntEnum):
    """Result of the E2E check of one received frame (or of a timeout check)."""

    OK = 0              # CRC correct, counter incremented by exactly one
    OK_SOME_LOST = 1    # CRC correct, counter jumped by 2..max_delta_counter (some frames lost)
    REPEATED = 2        # CRC correct, same counter as the previous frame (stale data)
    WRONG_SEQUENCE = 3  # CRC correct, counter jumped by more than max_delta_counter or is invalid (15)
    WRONG_CRC = 4       # CRC mismatch: the frame is corrupted or is not the expected message
    NO_NEW_DATA = 5     # no frame received within the timeout
    INITIAL = 6         # CRC correct, first frame after start or after a loss of synchronisation

    @property
    def is_usable(self) -> bool:
        """The frame's data passed the CRC and is new: OK, OK_SOME_LOST or INITIAL.

        INITIAL frames are CRC-correct but their counter could not be verified yet; a consumer that needs a
        verified sequence accepts only OK and OK_SOME_LOST.
        """
        return self in _USABLE


_USABLE: Final = frozenset({E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL})


class E2ESender:
    """Alive counter of one transmitted message (0, 1, ..., 14, 0, ...)."""

    def __init__(self, data_id: int, start: int = 0) -> None:
        data_id_prefix(data_id)  # validates
        if not 0 <= start < COUNTER_MODULO:
            raise ValueError(f"E2E counter {start} outside 0..{COUNTER_MODULO - 1}")
        self.data_id = data_id
        self.counter = start  # the counter the next frame carries

    def next_counter(self) -> int:
        """The counter for the next frame; advances the sender."""
        value = self.counter
        self.counter = (value + 1) % COUNTER_MODULO
        return value

    def protect(self, payload: bytearray) -> int:
        """Write the next counter and the CRC into ``payload`` in place; returns the counter used."""
        counter = self.next_counter()
        protect(payload, self.data_id, counter)
        return counter


@dataclass
class E2EReceiver:
    """E2E profile 1 check of one received message (state machine in the design notes).

    Attributes:
        data_id: the message's 16-bit E2E data ID.
        max_delta_counter: largest counter increment still accepted (as OK_SOME_LOST when > 1).
        timeout_s: a gap longer than this since the last accepted frame (at the next frame or at :meth:`check`)
            is a timeout, s.
        resync_frames: consecutive in-sequence frames of a new sequence after which the receiver re-locks onto it.
        status: the status of the last received frame or timeout check; NO_NEW_DATA before the first frame.
        counts: number of frames per status; NO_NEW_DATA counts timeout episodes (transitions from receiving
            to timed out), not check calls, and not the wait for the very first frame.
        revoked: frames with a correct CRC that the consumer then refused (:meth:`revoke`).
        last_counter: the reference counter, the last accepted one (None when not synchronised).
        last_rx_s: time of the last accepted frame, s (None before the first one and after a timeout).
    """

    data_id: int
    max_delta_counter: int = 2
    timeout_s: float = 0.03
    resync_frames: int = 2
    status: E2EStatus = field(default=E2EStatus.NO_NEW_DATA, init=False)
    counts: dict[E2EStatus, int] = field(default_factory=lambda: {s: 0 for s in E2EStatus}, init=False)
    revoked: int = field(default=0, init=False)
    last_counter: int | None = field(default=None, init=False)
    #: the last frame received re-locked the receiver onto a new sequence (the sender restarted, or lost more frames
    #: than the counter can tell within the timeout)
    relocked: bool = field(default=False, init=False)
    last_rx_s: float | None = field(default=None, init=False)
    _prefix: int = field(default=0, init=False, repr=False)
    _timed_out: bool = field(default=False, init=False, repr=False)
    #: the run of frames out of sequence for the reference but in sequence with each other: last counter, length
    _run_counter: int | None = field(default=None, init=False, repr=False)
    _run_length: int = field(default=0, init=False, repr=False)
    #: after a timeout, the counter of the last accepted frame: that frame again (frozen data) is still REPEATED
    _stale_counter: int | None = field(default=None, init=False, repr=False)
    #: the state before the last receive (for revoke), None when there is nothing to revoke
    _before: tuple[int | None, float | None, bool, int | None, int, int | None] | None = field(
        default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self._prefix = data_id_prefix(self.data_id)
        if not 1 <= self.max_delta_counter < COUNTER_MODULO:
            raise ValueError(f"max_delta_counter {self.max_delta_counter} outside 1..{COUNTER_MODULO - 1}")
        if not self.timeout_s > 0.0:
            raise ValueError(f"E2E timeout {self.timeout_s} s must be positive")
        if self.resync_frames < 1:
            raise ValueError(f"resync_frames {self.resync_frames} must be at least 1")

    def reset(self) -> None:
        """Drop synchronisation (the next good frame is INITIAL); keeps the counts."""
        self.last_counter = None
        self.last_rx_s = None
        self._timed_out = False
        self._run_counter = None
        self._run_length = 0
        self._stale_counter = None
        self._before = None
        self.status = E2EStatus.NO_NEW_DATA

    def receive(self, payload: bytes | bytearray | memoryview, t_s: float) -> E2EStatus:
        """Check one received payload (CRC byte 0, counter low nibble of byte 1) that arrived at ``t_s`` (s)."""
        self._before = None
        self.relocked = False
        if len(payload) < 2 or crc8_register(memoryview(payload)[1:], self._prefix) != payload[CRC_BYTE]:
            return self._set(E2EStatus.WRONG_CRC)
        if self.last_rx_s is not None and t_s - self.last_rx_s > self.timeout_s:
            self._timeout()
        self._before = (self.last_counter, self.last_rx_s, self._timed_out, self._run_counter, self._run_length,
                        self._stale_counter)
        counter = payload[COUNTER_BYTE] & 0x0F
        last = self.last_counter
        if counter >= COUNTER_MODULO:
            self._run_counter, self._run_length = None, 0
            return self._set(E2EStatus.WRONG_SEQUENCE)
        if last is None:
            if counter == self._stale_counter:  # the last accepted frame once more, after a timeout
                return self._set(E2EStatus.REPEATED)
            return self._accept(counter, t_s, E2EStatus.INITIAL)
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            self._run_counter, self._run_length = None, 0
            return self._set(E2EStatus.REPEATED)
        if delta <= self.max_delta_counter:
            return self._accept(counter, t_s, E2EStatus.OK if delta == 1 else E2EStatus.OK_SOME_LOST)
        # out of sequence: the reference stays; a run of such frames in sequence with each other re-locks
        run = self._run_counter
        step = (counter - run) % COUNTER_MODULO if run is not None else 0
        self._run_length = self._run_length + 1 if 1 <= step <= self.max_delta_counter else 1
        self._run_counter = counter
        if self._run_length >= self.resync_frames:
            self.relocked = True
            if self._run_length == 1:  # resync_frames == 1: re-lock on the jump itself
                return self._accept(counter, t_s, E2EStatus.WRONG_SEQUENCE)
            return self._accept(counter, t_s, E2EStatus.OK if step == 1 else E2EStatus.OK_SOME_LOST)
        return self._set(E2EStatus.WRONG_SEQUENCE)

    def revoke(self) -> None:
        """The consumer refuses the frame just received (a value out of range, an implausible command): restore
        the state from before it, as if it had never arrived (its status stays counted). Call it right after
        :meth:`receive`; without a frame to revoke (a wrong CRC, called twice) it does nothing."""
        if self._before is None:
            return
        (self.last_counter, self.last_rx_s, self._timed_out, self._run_counter, self._run_length,
         self._stale_counter) = self._before
        self._before = None
        self.revoked += 1
        self.relocked = False

    def check(self, now_s: float) -> E2EStatus:
        """NO_NEW_DATA when no frame was accepted within ``timeout_s`` before ``now_s`` (s), else the last status."""
        if self.last_rx_s is not None and now_s - self.last_rx_s <= self.timeout_s:
            return self.status
        if self.last_rx_s is not None:
            self._timeout()
        self.status = E2EStatus.NO_NEW_DATA
        return E2EStatus.NO_NEW_DATA

    def _accept(self, counter: int, t_s: float, status: E2EStatus) -> E2EStatus:
        self.last_counter = counter
        self.last_rx_s = t_s
        self._timed_out = False
        self._run_counter, self._run_length = None, 0
        self._stale_counter = None
        return self._set(status)

    def _timeout(self) -> None:
        if not self._timed_out:
            self.counts[E2EStatus.NO_NEW_DATA] += 1
        self._timed_out = True
        if self.last_counter is not None:
            self._stale_counter = self.last_counter
        self.last_counter = None
        self.last_rx_s = None

    def _set(self, status: E2EStatus) -> E2EStatus:
        self.status = status
        self.counts[status] += 1
        return status
