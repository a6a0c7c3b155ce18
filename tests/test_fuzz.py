"""Fuzzing: random frames on every identifier either node listens to never crash it or move it out of a safe
state (hypothesis, derandomised so the run is reproducible)."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.scenario import Scenario
from sim.vehicle_node import VehicleNode
from tvhil.node.clock import LogicalClock
from tvhil.can.codec import Codec, TorqueCmdFrame
from tvhil.node.controller_node import ControllerNode, NodeConfig
from tvhil.config.vehicle import VehicleParams, load_vehicle
from tvhil.signals import Mode
from tvhil.can.transport import Frame

from tests.doubles import FixedMz

PARAMS = load_vehicle()
CODEC = Codec()
CAR_IDS = [i.frame_id for i in CODEC.message_info() if i.name.startswith("VEH_")]
TVC_IDS = [i.frame_id for i in CODEC.message_info() if i.name.startswith("TVC_")]

frames = st.lists(
    st.tuples(st.sampled_from(CAR_IDS + TVC_IDS + [0x000, 0x7FF]), st.binary(min_size=0, max_size=8)),
    min_size=1, max_size=60,
)
FUZZ = settings(max_examples=150, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class _Capture:
    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.frames_sent: dict[int, int] = {}
        self.frames_received: dict[int, int] = {}

    def send(self, fid: int, data: bytes) -> None:
        self.sent.append((fid, data))


def _within_limits(p: VehicleParams, t_rl: float, t_rr: float) -> bool:
    m = p.motor
    return all(math.isfinite(t) and -m.peak_regen_torque_nm - 1 <= t <= m.peak_traction_torque_nm + 1 for t in (t_rl, t_rr))


@FUZZ
@given(frames)
def test_controller_node_survives_random_frames_and_stays_safe(seq: list[tuple[int, bytes]]) -> None:
    port = _Capture()
    node = ControllerNode(port, Codec(), FixedMz(PARAMS, 3000.0), PARAMS, LogicalClock(),  # type: ignore[arg-type]
                          config=NodeConfig(lockstep=True))
    for _ in range(3):  # no inputs for 3 cycles: the safe state
        node.cycle(0, triggered=False)
    assert node.degraded
    rx = Codec()
    for fid, data in seq:
        node.handle_frame(fid, data)
    assert node.degraded  # random frames never bring it back (10 verified good cycles needed)
    for fid, data in port.sent:
        d = rx.decode(fid, data)
        if d is not None and isinstance(d.record, TorqueCmdFrame):
            assert _within_limits(PARAMS, d.record.torque_rl_nm, d.record.torque_rr_nm)
    assert node._last_status.mode in (Mode.DEGRADED, Mode.OFF)  # noqa: SLF001


class _Replay:
    """A port double that hands the car a fixed list of frames, then nothing."""

    def __init__(self, seq: list[tuple[int, bytes]]) -> None:
        self.queue = [Frame(0.0, fid, data) for fid, data in seq]
        self.frames_sent: dict[int, int] = {}
        self.frames_received: dict[int, int] = {}

    def send(self, fid: int, data: bytes) -> None:
        pass

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        return self.queue.pop(0) if self.queue else None


@FUZZ
@given(frames)
def test_vehicle_node_survives_random_frames_and_stays_safe(seq: list[tuple[int, bytes]]) -> None:
    sc = Scenario.from_options(PARAMS, "constant", 80.0, duration_s=0.2)
    car = sc.vehicle()
    node = VehicleNode(_Replay(seq), Codec(), car, LogicalClock(), lockstep=True, command_timeout_s=10.0)  # type: ignore[arg-type]
    for _ in range(4):
        node.run_cycle()  # the double returns None once its frames are used up, which ends each cycle's wait
    assert not node.port.queue  # type: ignore[attr-defined]  # every fuzz frame was consumed
    # random frames are not commands the inverters apply (or, if one is, it is in range); after 3 cycles without a
    # valid command the inverters are in their fallback
    assert node.report.commands_applied <= len(seq)
    tr = car.trace
    assert all(_within_limits(PARAMS, a, b) for a, b in zip(tr["t_rl_cmd_nm"], tr["t_rr_cmd_nm"]))
    if node.report.commands_applied == 0:
        assert node.in_fallback


# ------------------------------------------------------------------------------------------- scenario numbers
numbers_as_text = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e9", "-1e308", "0", "327", "327.01", "100", "-100.5", "70", "70.5"]),
)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(speed=numbers_as_text, grade=numbers_as_text, wind=numbers_as_text)
def test_scenario_numbers_are_in_range_or_one_usage_error_naming_the_option(speed: str, grade: str, wind: str) -> None:
    """Any ``--speed`` / ``--grade`` / ``--wind`` text either gives a scenario whose numbers lie within
    :mod:`tvhil.config.bounds` (speed within the DBC's VEH_SPEED range: what the car can report) or one UsageError that
    starts with the option and its value; never NaN in a scenario, never another exception."""
    from tvhil.config import bounds
    from tvhil.errors import UsageError

    try:
        sc = Scenario.from_options(PARAMS, "step-steer", float(speed), "1.0", grade, wind)
    except UsageError as exc:
        assert str(exc).startswith(("--speed ", "--grade ", "--wind ")) and "\n" not in str(exc), str(exc)
        return
    assert bounds.speed_kph().contains(float(speed)) and sc.speed_mps == float(speed) / 3.6
    assert all(math.isfinite(v) and abs(math.tan(v)) * 100 <= 100 + 1e-9 for v in sc.grade.values)
    assert all(bounds.WIND_MPS.contains(v) for v in sc.wind.values)
