"""The fault matrix: for each fault, in lockstep, its detection, the controller's and the inverters' reaction,
and the bound on reaction time in cycles (docs/faults.md's fault table, row by row).

Time base: the car's cycle k sends its sensors at car time k * 10 ms; a fault window [0.995, 0.995 + n/100) s hits
the frames of cycles 100 .. 100 + n - 1 (the half-cycle margins keep float rounding out). The controller's status of
cycle k reaches the car before that cycle's command, so the car's trace holds the controller's mode and fault bits
of the same cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tvhil.lab.link import LinkRun, run_in_process
from sim.scenario import Scenario
from tvhil.node.controller_node import NodeConfig
from tvhil.can.e2e import E2EStatus
from tvhil.can.faults import FaultKind, FaultPlan, FaultRule, parse_rule
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import Fault, Mode

from tests.doubles import FixedMz

C0 = 100  # first faulty cycle
T0 = 0.995
MZ = 1000.0
RECOVER = 10
DEGRADE = 3


@dataclass
class Cycles:
    """Per-cycle view of a run from the car's trace (last plant step of each cycle)."""

    mode: np.ndarray
    faults: np.ndarray
    mz_applied: np.ndarray


def _run(params: VehicleParams, path: str, rule: FaultRule, duration: float = 1.6) -> tuple[LinkRun, Cycles]:
    sc = Scenario.from_options(params, "constant", 80.0, duration_s=duration)
    plan = FaultPlan((rule,), seed=7)
    run = run_in_process(
        sc, FixedMz(params, MZ),
        node_config=NodeConfig(period_s=0.01, lockstep=True, degrade_after_cycles=DEGRADE, recover_after_cycles=RECOVER),
        vehicle_faults=plan if path == "sensor" else None,
        controller_faults=plan if path == "command" else None,
    )
    assert not run.vehicle.report.safety_refusals  # the genuine commands never trip the inverters' own check
    tr = run.car.trace
    idx = np.arange(9, len(tr), 10)
    c = params.track_rear_m / (2 * params.rolling_radius_m)
    return run, Cycles(tr["mode"][idx], tr["faults"][idx].astype(int), c * (tr["t_rr_cmd_nm"][idx] - tr["t_rl_cmd_nm"][idx]))


def _window(kind: FaultKind, message: str | None, n: int, **kw: float) -> FaultRule:
    return FaultRule(kind, message, start_s=T0, end_s=T0 + n * 0.01, **kw)  # type: ignore[arg-type]


def _first(mask: np.ndarray, after: int = 0) -> int:
    idx = np.flatnonzero(mask[after:])
    return int(idx[0]) + after if len(idx) else -1


# ------------------------------------------------------------------------------ sensor path: car -> controller
SENSOR_DEGRADING = [
    # kind, detection fault bit, E2E status / counter that records it, resynchronisation cycles after the fault
    # (a gap longer than the E2E timeout, 30 ms, since the last accepted frame resynchronises through INITIAL, at no
    # cost; repeated frames are no new data, so 5 frozen frames are such a gap too)
    (FaultKind.DROP, Fault.INPUT_TIMEOUT, None, 0),
    (FaultKind.CORRUPT, Fault.INPUT_E2E, "WRONG_CRC", 0),
    (FaultKind.FREEZE, Fault.INPUT_E2E, "REPEATED", 0),
    (FaultKind.STALE_COUNTER, Fault.INPUT_E2E, "REPEATED", 0),
    (FaultKind.WRONG_LENGTH, Fault.INPUT_TIMEOUT, "length", 0),
    (FaultKind.OUT_OF_RANGE, Fault.INPUT_RANGE, None, 0),
]


@pytest.mark.parametrize("kind, bit, counter, resync", SENSOR_DEGRADING, ids=[r[0].value for r in SENSOR_DEGRADING])
def test_sensor_fault_degrades_within_3_cycles_and_recovers(
    params: VehicleParams, kind: FaultKind, bit: Fault, counter: str | None, resync: int
) -> None:
    """5 bad steering frames: detected in the same cycle (fault bit), last command held for 2 cycles, DEGRADED at
    the 3rd with M_z ramped to 0, ACTIVE again 10 good cycles after the fault (plus E2E resynchronisation); the
    inverters never fall back (the controller keeps answering)."""
    n = 5
    run, cy = _run(params, "sensor", _window(kind, "VEH_STEERING", n))
    d = _first((cy.faults >> bit) & 1 == 1)
    assert d == C0
    assert np.all((cy.faults[C0:C0 + n] >> bit) & 1 == 1)
    input_bits = (1 << Fault.INPUT_TIMEOUT) | (1 << Fault.INPUT_E2E) | (1 << Fault.INPUT_RANGE)
    assert np.count_nonzero(cy.faults[C0 + n:] & input_bits) == resync
    n += resync
    deg = _first(cy.mode == Mode.DEGRADED)
    assert deg == C0 + DEGRADE - 1
    assert cy.mz_applied[C0] == pytest.approx(MZ, abs=1) and cy.mz_applied[C0 + 1] == pytest.approx(MZ, abs=1)
    assert cy.mz_applied[deg] < MZ - 100  # ramping down
    back = _first(cy.mode == Mode.ACTIVE, after=deg)
    assert back == C0 + n + RECOVER - 1
    assert run.vehicle.report.fallback_events == 0
    rx = run.controller.codec
    if counter == "length":
        assert rx.length_errors["VEH_STEERING"] == 5
    elif counter is not None:
        assert rx.receivers["VEH_STEERING"].counts[E2EStatus[counter]] >= 4


@pytest.mark.parametrize("kind", [FaultKind.DROP, FaultKind.CORRUPT])
def test_short_sensor_fault_holds_last_command(params: VehicleParams, kind: FaultKind) -> None:
    """2 bad cycles: detected, the last command held, no safe state."""
    _, cy = _run(params, "sensor", _window(kind, "VEH_STEERING", 2))
    assert _first(cy.faults != 0) == C0
    assert not np.any(cy.mode == Mode.DEGRADED)
    assert np.all(np.abs(cy.mz_applied[C0:C0 + 3] - MZ) < 1)


def test_sensor_delay_one_cycle(params: VehicleParams) -> None:
    """A steering frame one cycle late: missing in its cycle (INPUT_TIMEOUT, hold), in sequence when it arrives."""
    run, cy = _run(params, "sensor", _window(FaultKind.DELAY, "VEH_STEERING", 1, delay_cycles=1))
    assert np.flatnonzero(cy.faults).tolist() == [C0]
    assert not np.any(cy.mode == Mode.DEGRADED)
    counts = run.controller.codec.receivers["VEH_STEERING"].counts
    assert sum(v for k, v in counts.items() if k.name not in ("OK", "INITIAL")) == 0


def test_sensor_duplicate_is_repeated_and_harmless(params: VehicleParams) -> None:
    run, cy = _run(params, "sensor", _window(FaultKind.DUPLICATE, "VEH_STEERING", 5))
    assert not np.any(cy.faults)
    counts = run.controller.codec.receivers["VEH_STEERING"].counts
    assert counts[next(k for k in counts if k.name == "REPEATED")] == 5


def test_sensor_reorder_is_wrong_sequence_one_bad_cycle(params: VehicleParams) -> None:
    run, cy = _run(params, "sensor", _window(FaultKind.REORDER, "VEH_STEERING", 1))
    assert np.flatnonzero(cy.faults).tolist() == [C0]
    counts = run.controller.codec.receivers["VEH_STEERING"].counts
    assert counts[next(k for k in counts if k.name == "WRONG_SEQUENCE")] == 1
    assert not np.any(cy.mode == Mode.DEGRADED)


def test_babbling_node_is_ignored(params: VehicleParams) -> None:
    """A babbler at ID 0x000 (10 frames with each car frame): counted as unknown IDs, control unaffected."""
    run, cy = _run(params, "sensor", FaultRule(FaultKind.BABBLE, None, start_s=T0, end_s=T0 + 0.05, babble_frames=10))
    assert run.controller.codec.unknown_ids[0] == 5 * 6 * 10
    assert not np.any(cy.faults) and not np.any(cy.mode == Mode.DEGRADED)


def test_trigger_lost_inverters_hold_then_fall_back(params: VehicleParams) -> None:
    """The car's VEH_IMU (the cycle trigger) lost for 5 cycles: no answer, the inverters hold 2 cycles and fall
    back to the equal split at the 3rd. In lockstep each lost trigger costs the car its 2 s command timeout, so the
    controller hears no trigger for longer than car_lost_s (3 s) and forgets the car (its next trigger's counter
    jumped by 6, beyond what E2E can tell, too): after the fault it answers in its safe state, M_z = 0 (the first
    command is INITIAL at the inverters, whose E2E timed out, and only resynchronises), and is ACTIVE again after
    10 good cycles, as a real-time controller after 5 missed triggers."""
    run, cy = _run(params, "sensor", _window(FaultKind.DROP, "VEH_IMU", 5))
    fb = _first(np.abs(cy.mz_applied) < 1e-9, after=C0)
    assert fb == C0 + 2
    assert np.all(np.abs(cy.mz_applied[C0:C0 + 2] - MZ) < 1)
    assert run.vehicle.report.fallback_events == 1
    assert run.controller.report.car_lost_events == 1
    back = C0 + 5 + RECOVER - 1
    assert np.all(cy.mode[C0 + 6:back] == Mode.DEGRADED) and np.all(np.abs(cy.mz_applied[C0 + 2:back]) < 1e-9)
    assert cy.mode[back] == Mode.ACTIVE and abs(cy.mz_applied[back + 1] - MZ) < 1


# --------------------------------------------------------------------------- command path: controller -> car
COMMAND_REJECTED = [
    (FaultKind.DROP, None),
    (FaultKind.CORRUPT, "WRONG_CRC"),
    (FaultKind.FREEZE, "REPEATED"),
    (FaultKind.STALE_COUNTER, "REPEATED"),
    (FaultKind.WRONG_LENGTH, None),
    (FaultKind.OUT_OF_RANGE, "OUT_OF_RANGE"),
]


@pytest.mark.parametrize("kind, reject", COMMAND_REJECTED, ids=[k.value for k, _ in COMMAND_REJECTED])
def test_command_fault_inverters_fall_back_within_3_cycles(params: VehicleParams, kind: FaultKind, reject: str | None) -> None:
    """5 bad torque commands: not applied (counted), last valid held 2 cycles, equal split (M_z = 0) from the
    3rd, valid commands applied again within 2 cycles after the fault (E2E resynchronisation)."""
    n = 5
    run, cy = _run(params, "command", _window(kind, "TVC_TORQUE_CMD", n))
    rep = run.vehicle.report
    first_bad = C0 - run.vehicle.report.arming_cycles  # the controller's clock counts the arming cycle too
    assert 0 <= first_bad
    held = np.flatnonzero(np.abs(cy.mz_applied) < 1e-9)
    assert len(held) > 0
    fb = int(held[0])
    assert fb - first_bad == DEGRADE - 1
    assert np.all(np.abs(cy.mz_applied[first_bad:fb] - MZ) < 1)
    back = _first(np.abs(cy.mz_applied - MZ) < 1, after=fb)
    assert 1 <= back - (first_bad + n) + 1 <= 2
    assert rep.fallback_events == 1
    if reject is not None:
        assert rep.commands_rejected[reject] >= n - 1
    if kind is FaultKind.WRONG_LENGTH:
        assert run.vehicle.codec.length_errors["TVC_TORQUE_CMD"] == n


def test_command_duplicate_is_harmless(params: VehicleParams) -> None:
    run, cy = _run(params, "command", _window(FaultKind.DUPLICATE, "TVC_TORQUE_CMD", 5))
    assert run.vehicle.report.fallback_events == 0
    assert run.vehicle.report.commands_rejected["REPEATED"] == 5
    assert np.all(np.abs(cy.mz_applied[C0 - 5:] - MZ) < 1)


def test_command_delay_one_cycle_is_a_miss_not_a_fallback(params: VehicleParams) -> None:
    run, cy = _run(params, "command", _window(FaultKind.DELAY, "TVC_TORQUE_CMD", 1, delay_cycles=1))
    assert run.vehicle.report.misses == 1 and run.vehicle.report.fallback_events == 0


def test_bus_gone_at_the_controller(params: VehicleParams) -> None:
    """The controller's interface disappears for 5 cycles: its sends fail (counted), the inverters fall back at
    the 3rd missing cycle and take the commands again when the bus returns. (In lockstep the controller's clock
    advances only with received triggers, so this test takes the send side down; the VM suite takes a real vcan
    interface down and up.)"""
    run, cy = _run(params, "command", FaultRule(FaultKind.BUS_GONE, None, start_s=T0, end_s=T0 + 0.05, receive=False))
    assert run.controller.report.bus_errors >= 5
    assert run.vehicle.report.fallback_events == 1
    assert abs(cy.mz_applied[-1] - MZ) < 1


def test_silent_car_controller_degrades_on_missed_triggers(params: VehicleParams) -> None:
    """The car goes silent (process killed): the controller's real-time deadline path runs the cycle without a
    trigger; at the 3rd it is DEGRADED (checked by driving the node's cycle as its run loop does)."""
    from tvhil.node.clock import LogicalClock
    from tvhil.can.codec import Codec
    from tvhil.node.controller_node import ControllerNode

    class _Sink:
        def __init__(self) -> None:
            self.frames_sent: dict[int, int] = {}
            self.frames_received: dict[int, int] = {}

        def send(self, fid: int, data: bytes) -> None:
            pass

    node = ControllerNode(_Sink(), Codec(), FixedMz(params, MZ), params, LogicalClock())  # type: ignore[arg-type]
    for _ in range(3):
        out = node.cycle(0, triggered=False)
    assert node.degraded and out.status.mode == Mode.DEGRADED and node.report.missed_triggers == 3


def test_fault_specs_parse_and_validate() -> None:
    r = parse_rule("corrupt:VEH_IMU,p=0.5,start=1,end=2,bits=3")
    assert r.kind is FaultKind.CORRUPT and r.probability == 0.5 and r.bits == 3 and r.end_s == 2.0
    from tvhil.errors import ConfigError, UsageError

    with pytest.raises(ConfigError, match="needs a 'message'"):
        parse_rule("drop")
    with pytest.raises(ConfigError, match="kind"):
        parse_rule("explode:VEH_IMU")
    with pytest.raises(UsageError):
        parse_rule("drop:VEH_IMU,p=lots")


@pytest.mark.parametrize("argv", [
    ["run", "--interface", "virtual", "--channel", "x", "--duration", "1", "--fault", "drop:NOPE,p=0.5"],
    ["sim", "--interface", "virtual", "--fault", "drop:NOPE,p=0.5"],
    ["demo", "--fault", "drop:NOPE,p=1"],
])
def test_an_unknown_fault_message_is_one_line_before_any_bus(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    """A rule's message must be one of the DBC's: ``run`` ignored a car-side rule (exit 0), ``demo`` printed the
    error after opening its buses, with python-can's 'VirtualBus was not properly shut down' lines after it."""
    from tvhil.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [err[0]] and err[0].startswith("tvhil: error: --fault 'drop:NOPE,p=") and "unknown message 'NOPE'" in err[0]


def test_an_unknown_fault_message_in_a_plan_file_names_the_file(tmp_path: Path) -> None:
    from tvhil.can.faults import load_fault_plan
    from tvhil.errors import ConfigError

    path = tmp_path / "plan.toml"
    path.write_text('[[fault]]\nkind = "drop"\nmessage = "VEH_SPED"\n')
    with pytest.raises(ConfigError, match=r"plan.toml \[\[fault\]\] #1: unknown message 'VEH_SPED' \(the DBC's: .*VEH_SPEED"):
        load_fault_plan(path)
