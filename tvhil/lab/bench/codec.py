"""``tvhil bench`` section "codec": encode/decode cost per frame of every tvhil message, the compiled codec against
the same work through cantools and against cantools' own encode/decode."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from tvhil.can.codec import (
    SCHEMA, Codec, DriverFrame, ImuFrame, MotorStatusFrame, Record, SpeedFrame, SteeringFrame, TorqueCmdFrame,
    TvStatusFrame, WheelSpeedsFrame,
)


def sample_record(record_type: type[Any]) -> Record:
    """A representative record (mid-range values) of a record type, for benchmarks and examples."""
    samples: dict[type[Any], Record] = {
        SteeringFrame: SteeringFrame(0.35, -0.8),
        SpeedFrame: SpeedFrame(22.2),
        WheelSpeedsFrame: WheelSpeedsFrame(22.5, 21.9, 22.8, 21.7),
        ImuFrame: ImuFrame(0.21, -0.4, 4.6),
        DriverFrame: DriverFrame(850.0, True),
        MotorStatusFrame: MotorStatusFrame(480.0, 370.0, False, 3, 1, 2),
        TorqueCmdFrame: TorqueCmdFrame(480.0, 370.0, 7),
        TvStatusFrame: TvStatusFrame(2, 0, 412.0, 0, 12, 180e-6),
    }
    return samples[record_type]


def _time_us(fn: Any, n: int) -> float:
    """Best of 3 runs of n calls, mean microseconds per call."""
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter_ns() - t0) / n / 1e3)
    return best


def benchmark_codec(n: int = 5000, dbc_path: Path | None = None) -> dict[str, dict[str, float]]:
    """Encode/decode cost per frame, microseconds, for every tvhil message.

    Keys per message (and ``"mean"`` over the messages):

    * ``encode_fast_us`` / ``decode_fast_us``: :class:`Codec` with the compiled plans (record <-> bytes, with
      range checks, SI conversion and E2E);
    * ``encode_cantools_us`` / ``decode_cantools_us``: the same :class:`Codec` work done through cantools
      (``Codec(fast=False)``);
    * ``cantools_encode_message_us`` / ``cantools_decode_message_us``: cantools' ``encode_message`` (strict) and
      ``decode_message`` alone, on the same message, without SI conversion or E2E.
    """
    fast = Codec(dbc_path, fast=True)
    ref = Codec(dbc_path, fast=False)
    result: dict[str, dict[str, float]] = {}
    for record_type, (name, _) in SCHEMA.items():
        record = sample_record(record_type)
        frame_id, data = fast.encode(record, 0)
        values = ref.db.decode_message(frame_id, data, decode_choices=False)
        result[name] = {
            "encode_fast_us": _time_us(lambda: fast.encode(record, 1), n),
            "encode_cantools_us": _time_us(lambda: ref.encode(record, 1), n),
            "cantools_encode_message_us": _time_us(lambda: ref.db.encode_message(frame_id, values), n),
            "decode_fast_us": _time_us(lambda: fast.decode(frame_id, data), n),
            "decode_cantools_us": _time_us(lambda: ref.decode(frame_id, data), n),
            "cantools_decode_message_us": _time_us(
                lambda: ref.db.decode_message(frame_id, data, decode_choices=False), n),
        }
    keys = next(iter(result.values())).keys()
    result["mean"] = {k: sum(r[k] for r in result.values()) / len(SCHEMA) for k in keys}
    return result


