"""E2E profile 1 protection: CRC, sender, receiver state machine."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tvhil.can.e2e import (
    COUNTER_MODULO,
    E2EReceiver,
    E2ESender,
    E2EStatus,
    crc8_j1850,
    p01_crc,
    protect,
)

DATA_ID = 0x4150


def _crc8_bitwise(data: bytes, init: int = 0xFF) -> int:
    """Reference: bit-by-bit SAE J1850 CRC-8 (poly 0x1D, MSB first), final XOR 0xFF."""
    crc = init
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_crc8_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B  # AUTOSAR SWS_Crc: Crc_CalculateCRC8 check value
    assert crc8_j1850(b"") == 0x00


@given(st.binary(max_size=64), st.integers(0, 255))
def test_crc8_table_equals_bitwise(data: bytes, init: int) -> None:
    assert crc8_j1850(data, init) == _crc8_bitwise(data, init)


@given(st.binary(max_size=32), st.binary(max_size=32))
def test_crc8_chaining(a: bytes, b: bytes) -> None:
    assert crc8_j1850(b, init=crc8_j1850(a) ^ 0xFF) == crc8_j1850(a + b)


def test_profile1_autosar_example() -> None:
    # AUTOSAR E2E profile 1 example: data ID 0x123, DATAID_BOTH, CRC byte 0, counter low nibble of byte 1
    data = bytearray(8)
    protect(data, 0x123, 0)
    assert bytes(data) == bytes.fromhex("cc00000000000000")
    protect(data, 0x123, 1)
    assert bytes(data) == bytes.fromhex("9101000000000000")


def test_profile1_crc_excludes_crc_byte_and_covers_data_id() -> None:
    data = bytearray(b"\x00\x05\x11\x22\x33\x44\x55")
    crc = p01_crc(DATA_ID, data)
    data[0] = 0xAB
    assert p01_crc(DATA_ID, data) == crc
    assert p01_crc(DATA_ID ^ 0x0100, data) != crc  # high byte of the data ID is included
    assert p01_crc(DATA_ID ^ 0x0001, data) != crc  # low byte too


def test_protect_validates() -> None:
    with pytest.raises(ValueError):
        protect(bytearray(8), DATA_ID, COUNTER_MODULO)
    with pytest.raises(ValueError):
        protect(bytearray(1), DATA_ID, 0)
    with pytest.raises(ValueError):
        protect(bytearray(8), 0x10000, 0)


def test_sender_counts_0_to_14_and_wraps() -> None:
    sender = E2ESender(DATA_ID)
    assert [sender.next_counter() for _ in range(17)] == [*range(15), 0, 1]
    payload = bytearray(4)
    assert sender.protect(payload) == 2
    assert payload[1] & 0x0F == 2
    assert payload[0] == p01_crc(DATA_ID, payload)


def _frame(counter: int, body: bytes = b"\x10\x20\x30") -> bytes:
    data = bytearray(b"\x00\x00" + body)
    protect(data, DATA_ID, counter)
    return bytes(data)


def test_receiver_statuses_and_recovery() -> None:
    rx = E2EReceiver(DATA_ID, max_delta_counter=2, timeout_s=0.03)
    assert rx.check(0.0) is E2EStatus.NO_NEW_DATA          # nothing yet
    assert rx.receive(_frame(5), 0.00) is E2EStatus.INITIAL
    assert rx.receive(_frame(6), 0.01) is E2EStatus.OK
    assert rx.receive(_frame(6), 0.02) is E2EStatus.REPEATED
    assert rx.receive(_frame(8), 0.03) is E2EStatus.OK_SOME_LOST   # one frame lost (delta 2)
    assert rx.receive(_frame(12), 0.04) is E2EStatus.WRONG_SEQUENCE  # delta 4 > 2
    assert rx.receive(_frame(13), 0.05) is E2EStatus.OK             # resynchronised on 12
    bad = bytearray(_frame(14))
    bad[3] ^= 0x04
    assert rx.receive(bytes(bad), 0.06) is E2EStatus.WRONG_CRC
    assert rx.last_counter == 13                                    # a bad frame changes nothing
    assert rx.receive(_frame(0), 0.07) is E2EStatus.OK_SOME_LOST    # 13 -> 0 is delta 2 modulo 15
    assert rx.check(0.09) is E2EStatus.OK_SOME_LOST                 # 20 ms after the last frame: fine
    assert rx.check(0.11) is E2EStatus.NO_NEW_DATA                  # 40 ms > 30 ms timeout
    assert rx.check(0.50) is E2EStatus.NO_NEW_DATA
    assert rx.receive(_frame(9), 0.51) is E2EStatus.INITIAL         # after a timeout: resync, not a jump
    assert rx.receive(_frame(10), 0.52) is E2EStatus.OK
    assert rx.counts == {
        E2EStatus.OK: 3, E2EStatus.OK_SOME_LOST: 2, E2EStatus.REPEATED: 1, E2EStatus.WRONG_SEQUENCE: 1,
        E2EStatus.WRONG_CRC: 1, E2EStatus.NO_NEW_DATA: 1, E2EStatus.INITIAL: 2,
    }
    assert rx.status is E2EStatus.OK


def test_receiver_counter_wraps_at_14() -> None:
    rx = E2EReceiver(DATA_ID)
    assert rx.receive(_frame(14), 0.0) is E2EStatus.INITIAL
    assert rx.receive(_frame(0), 0.01) is E2EStatus.OK


def test_receiver_gap_longer_than_timeout_resyncs_without_check() -> None:
    rx = E2EReceiver(DATA_ID, timeout_s=0.03)
    rx.receive(_frame(1), 0.0)
    assert rx.receive(_frame(2), 0.5) is E2EStatus.INITIAL
    assert rx.counts[E2EStatus.NO_NEW_DATA] == 1


def test_receiver_invalid_counter_15_is_wrong_sequence() -> None:
    rx = E2EReceiver(DATA_ID)
    rx.receive(_frame(3), 0.0)
    data = bytearray(_frame(4))
    data[1] |= 0x0F
    data[0] = p01_crc(DATA_ID, data)  # a correct CRC over an invalid counter
    assert rx.receive(bytes(data), 0.01) is E2EStatus.WRONG_SEQUENCE
    assert rx.last_counter == 3                                     # an invalid frame moves nothing
    assert rx.receive(_frame(5), 0.02) is E2EStatus.OK_SOME_LOST
    fresh = E2EReceiver(DATA_ID)
    assert fresh.receive(bytes(data), 0.0) is E2EStatus.WRONG_SEQUENCE  # nor does it lock a fresh receiver
    assert fresh.last_counter is None


def test_replayed_old_frames_do_not_move_the_reference() -> None:
    """Issue 19 item 5: an old frame replayed after every genuine one (its own stream in sequence too) is
    WRONG_SEQUENCE, and every genuine frame stays OK; neither replays nor repeats keep the message alive."""
    rx = E2EReceiver(DATA_ID, timeout_s=0.03)
    assert rx.receive(_frame(0), 0.0) is E2EStatus.INITIAL
    for k in range(1, 40):
        assert rx.receive(_frame(k % 15), k * 0.01) is E2EStatus.OK, k
        assert rx.receive(_frame((k - 5) % 15), k * 0.01 + 0.001) is E2EStatus.WRONG_SEQUENCE, k
    assert rx.last_counter == 39 % 15
    assert rx.receive(_frame(39 % 15), 0.40) is E2EStatus.REPEATED
    assert rx.receive(_frame(39 % 15), 0.42) is E2EStatus.REPEATED
    assert rx.check(0.425) is E2EStatus.NO_NEW_DATA                 # 35 ms since the last accepted frame
    assert rx.receive(_frame(39 % 15), 0.45) is E2EStatus.REPEATED  # frozen: never INITIAL after the timeout
    assert rx.receive(_frame(1), 0.46) is E2EStatus.INITIAL


def test_resync_after_a_restart_of_the_sender() -> None:
    """A sender that restarts with another counter within the timeout: the receiver re-locks once
    ``resync_frames`` consecutive frames are in sequence with each other."""
    rx = E2EReceiver(DATA_ID, resync_frames=3)
    for k in range(5):
        rx.receive(_frame(k), k * 0.01)
    assert rx.receive(_frame(11), 0.05) is E2EStatus.WRONG_SEQUENCE
    assert rx.receive(_frame(12), 0.06) is E2EStatus.WRONG_SEQUENCE
    assert rx.receive(_frame(14), 0.065) is E2EStatus.OK_SOME_LOST  # 3rd of the run (one lost): re-locked
    assert rx.receive(_frame(0), 0.07) is E2EStatus.OK
    one = E2EReceiver(DATA_ID, resync_frames=1)
    one.receive(_frame(3), 0.0)
    assert one.receive(_frame(9), 0.01) is E2EStatus.WRONG_SEQUENCE and one.last_counter == 9
    with pytest.raises(ValueError):
        E2EReceiver(DATA_ID, resync_frames=0)


def test_a_run_broken_by_an_accepted_frame_does_not_relock() -> None:
    rx = E2EReceiver(DATA_ID)
    rx.receive(_frame(0), 0.0)
    assert rx.receive(_frame(7), 0.001) is E2EStatus.WRONG_SEQUENCE
    assert rx.receive(_frame(1), 0.002) is E2EStatus.OK              # the genuine stream: the run restarts
    assert rx.receive(_frame(8), 0.003) is E2EStatus.WRONG_SEQUENCE  # 7 -> 8 but not consecutive: no re-lock
    assert rx.last_counter == 1


def test_revoke_restores_the_state_before_the_frame() -> None:
    rx = E2EReceiver(DATA_ID, timeout_s=0.03)
    assert rx.receive(_frame(4), 0.00) is E2EStatus.INITIAL
    assert rx.receive(_frame(5), 0.01) is E2EStatus.OK              # e.g. a forged frame the consumer refuses
    rx.revoke()
    assert rx.last_counter == 4 and rx.last_rx_s == 0.00 and rx.revoked == 1
    rx.revoke()                                                      # nothing more to revoke
    assert rx.revoked == 1
    assert rx.receive(_frame(5), 0.015) is E2EStatus.OK             # the genuine frame with that counter
    bad = bytearray(_frame(6))
    bad[2] ^= 1
    rx.receive(bytes(bad), 0.02)
    rx.revoke()                                                      # a wrong CRC changed nothing: no-op
    assert rx.revoked == 1 and rx.last_counter == 5
    first = E2EReceiver(DATA_ID)
    first.receive(_frame(9), 0.0)
    first.revoke()
    assert first.last_counter is None and first.receive(_frame(2), 0.01) is E2EStatus.INITIAL
    run = E2EReceiver(DATA_ID)
    run.receive(_frame(0), 0.0)
    run.receive(_frame(7), 0.001)
    assert run.receive(_frame(8), 0.002) is E2EStatus.OK and run.last_counter == 8  # re-locked ...
    run.revoke()
    assert run.last_counter == 0                                     # ... and undone, the run back to one frame
    assert run.receive(_frame(8), 0.003) is E2EStatus.OK and run.last_counter == 8


@given(st.lists(st.tuples(st.sampled_from(["none", "replay", "refused"]), st.integers(0, 14)), min_size=1,
                max_size=60))
def test_genuine_stream_stays_ok_whatever_is_rejected_in_between(steps: list[tuple[str, int]]) -> None:
    """Between any two genuine frames one other CRC-correct frame: a replay (counter 0 or more than
    max_delta_counter behind or ahead), or any frame the consumer refuses (revoked). Every genuine frame is OK."""
    rx = E2EReceiver(DATA_ID, timeout_s=1.0)
    rx.receive(_frame(0), 0.0)
    t = 0.0
    for k, (kind, x) in enumerate(steps, start=1):
        t += 0.01
        if kind == "replay":
            rx.receive(_frame((k - 1 + (0, *range(3, 15))[x % 13]) % 15), t)
        elif kind == "refused":
            rx.receive(_frame(x), t)
            rx.revoke()
        assert rx.receive(_frame(k % 15), t + 0.001) is E2EStatus.OK, (k, kind, x)


def test_receiver_rejects_other_data_id_masquerade() -> None:
    data = bytearray(b"\x00\x00\x10\x20")
    protect(data, DATA_ID + 1, 0)
    assert E2EReceiver(DATA_ID).receive(bytes(data), 0.0) is E2EStatus.WRONG_CRC


def test_receiver_reset_and_short_payload() -> None:
    rx = E2EReceiver(DATA_ID)
    rx.receive(_frame(3), 0.0)
    rx.reset()
    assert rx.receive(_frame(9), 0.01) is E2EStatus.INITIAL
    assert rx.receive(b"\x00", 0.02) is E2EStatus.WRONG_CRC


def test_receiver_validates_config() -> None:
    with pytest.raises(ValueError):
        E2EReceiver(DATA_ID, max_delta_counter=0)
    with pytest.raises(ValueError):
        E2EReceiver(DATA_ID, timeout_s=0.0)


def test_usable_statuses() -> None:
    assert {s for s in E2EStatus if s.is_usable} == {E2EStatus.OK, E2EStatus.OK_SOME_LOST, E2EStatus.INITIAL}


@given(st.binary(min_size=2, max_size=8), st.integers(0, 14), st.data())
def test_every_single_bit_flip_is_detected(body: bytes, counter: int, data: st.DataObject) -> None:
    frame = bytearray(body)
    protect(frame, DATA_ID, counter)
    bit = data.draw(st.integers(0, 8 * len(frame) - 1))
    frame[bit // 8] ^= 1 << (bit % 8)
    assert E2EReceiver(DATA_ID).receive(bytes(frame), 0.0) is E2EStatus.WRONG_CRC


@given(st.binary(min_size=8, max_size=8), st.integers(0, 14), st.integers(0, 63), st.integers(1, 8), st.data())
def test_bursts_up_to_8_bits_are_detected(body: bytes, counter: int, start: int, length: int,
                                          data: st.DataObject) -> None:
    frame = bytearray(body)
    protect(frame, DATA_ID, counter)
    length = min(length, 64 - start)
    inner = data.draw(st.integers(0, (1 << max(length - 2, 0)) - 1)) if length > 2 else 0
    pattern = (1 | (1 << (length - 1)) | (inner << 1)) if length > 1 else 1
    value = int.from_bytes(frame, "little") ^ (pattern << start)
    assert E2EReceiver(DATA_ID).receive(value.to_bytes(8, "little"), 0.0) is E2EStatus.WRONG_CRC
