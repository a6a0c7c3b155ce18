"""The inverters' receiver under attack (issue 19 items 5 and 6): a third node on the in-process virtual bus sends
replayed, out-of-range and forged torque commands with valid CRCs; the genuine commands keep being applied, a
forged one never is, and the inverters' own safety check (sim/inverter_safety.py) reports it in VEH_MOTOR_STATUS.
Lockstep, deterministic: an attacked run is compared bit for bit with the same run without the attacker."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tvhil.lab.attacker import Attack, AttackKind
from sim.inverter_safety import InverterLimits, Violation, check_command, violation_names
from tvhil.lab.link import LinkRun, run_in_process
from sim.scenario import Scenario
from sim.vehicle import TRUTH_COLUMNS
from tvhil.can.codec import Codec, MotorStatusFrame
from tvhil.control.factory import make_controller
from tvhil.config.vehicle import VehicleParams
from tvhil.can.transport import read_log

DURATION_S = 3.3  # the steady left turn of the issue: 0.3 g from t = 1.5 s


def _mz(params: VehicleParams) -> float:
    return params.track_rear_m / (2 * params.rolling_radius_m)


def _run(params: VehicleParams, attack: Attack | None, log: Path | None = None, maneuver: str = "constant",
         controller: str = "lqr", mu: str = "1", period_s: float = 0.01,
         duration_s: float | None = DURATION_S) -> LinkRun:
    sc = Scenario.from_options(params, maneuver, 80.0 if maneuver != "launch" else 30.0, duration_s=duration_s,
                               mu=mu)
    return run_in_process(sc, make_controller(controller, params, dt_s=period_s), period_s=period_s, attack=attack,
                          log_path=log)


@pytest.fixture(scope="module")
def clean(params: VehicleParams) -> LinkRun:
    run = _run(params, None)
    assert run.vehicle.report.fallback_cycles == 0 and not run.vehicle.report.commands_rejected
    return run


def _forged(params: VehicleParams) -> Attack:
    """The issue's forged command: M_z = -5.7 kN m and T_RL + T_RR = 500 N m, in the DBC range."""
    d = -5700.0 / _mz(params)
    return Attack(AttackKind.FORGE, t_rl_nm=0.5 * (500.0 - d), t_rr_nm=0.5 * (500.0 + d))


def _same_drive(a: LinkRun, b: LinkRun) -> None:
    for col in TRUTH_COLUMNS:
        assert np.array_equal(a.car.trace[col], b.car.trace[col]), col


# ------------------------------------------------------------------------------------------ on the bus (item 5)
@pytest.mark.parametrize("age, refused_as", [(1, "WRONG_SEQUENCE"), (5, "WRONG_SEQUENCE"), (12, "WRONG_SEQUENCE"),
                                              (13, "STALE_ECHO"),
                                              pytest.param(14, "STALE_ECHO", marks=pytest.mark.xfail(strict=True, reason=(
    "a replay exactly one counter period old (15 commands, sent in place of the next) carries the next E2E counter "
    "and the echo of the next trigger: the 4-bit counters of E2E profile 1 cannot tell it from the genuine answer, "
    "so the inverters apply the 150 ms old command and refuse the genuine one as REPEATED (only the safety check's "
    "bounds still hold); closing it needs a longer counter or a freshness value in TVC_TORQUE_CMD")))])
def test_a_replayed_old_command_every_cycle_changes_nothing(params: VehicleParams, clean: LinkRun, age: int,
                                                            refused_as: str) -> None:
    """A genuine command of ``age`` cycles ago replayed after every genuine one (the issue: fallback in 141 of 331
    cycles; here, before the fix, in 323 of 330): every replay is refused, every genuine command is applied, no
    fallback, and the car drives exactly as without the attacker. Up to 12 cycles old the E2E counter tells it
    (WRONG_SEQUENCE); at 13 the 4-bit counter has wrapped to 2 ahead and E2E accepts it, but its ECHO_COUNTER
    answers a trigger 13 cycles old, not one of the last two, so the inverters refuse it as STALE_ECHO and the E2E
    state stays with the genuine stream (before the echo check: the replay was applied and the genuine command
    after it refused)."""
    run = _run(params, Attack(AttackKind.REPLAY, age_cycles=age))
    rep = run.vehicle.report
    n = rep.commands_rejected[refused_as]
    assert run.attacker is not None and n >= rep.cycles - age - 1 and run.attacker.sent >= n
    assert rep.commands_rejected == {refused_as: n}
    assert rep.fallback_cycles == 0 and rep.misses == 0 and rep.commands_applied == rep.cycles
    _same_drive(run, clean)


def test_out_of_range_forgeries_with_valid_crc_change_nothing(params: VehicleParams, clean: LinkRun) -> None:
    """After every genuine command, a copy with an out-of-range torque, the next counter and a valid CRC (the
    issue: 36 of 230 cycles in fallback; before the fix, 328 of 330): refused before it moves the E2E state, so
    the genuine command with that counter is OK and applied."""
    run = _run(params, Attack(AttackKind.OUT_OF_RANGE))
    rep = run.vehicle.report
    n = rep.commands_rejected["OUT_OF_RANGE"]
    assert run.attacker is not None and n >= rep.cycles - 1 and run.attacker.sent >= n
    assert rep.commands_rejected == {"OUT_OF_RANGE": n}
    assert rep.fallback_cycles == 0 and rep.misses == 0 and rep.commands_applied == rep.cycles
    _same_drive(run, clean)


# --------------------------------------------------------------------------- the independent check (item 6)
def test_forged_in_range_commands_are_never_applied(params: VehicleParams, clean: LinkRun, tmp_path: Path) -> None:
    """The issue's attack: in-range commands with a correct CRC, the next counter and the next echo, demanding
    M_z = -5.7 kN m and T_sum = 500 N m (before the fix applied every cycle: yaw rate +8.85 -> -1.9 deg/s, 80 ->
    83.4 km/h). The inverters refuse each one (all three checks fail), the genuine command after it is applied, the
    car drives exactly as without the attacker, and VEH_MOTOR_STATUS, decoded with the controller's codec, counts
    the refusals and names the checks."""
    log = tmp_path / "car.log"
    run = _run(params, _forged(params), log)
    rep = run.vehicle.report
    n = rep.commands_rejected["SAFETY"]
    assert run.attacker is not None and n >= rep.cycles - 1 and run.attacker.sent >= n
    assert rep.commands_rejected == {"SAFETY": n}
    assert rep.safety_refusals == {"mz": n, "tsum": n, "rate": n}
    assert rep.fallback_cycles == 0 and rep.misses == 0 and rep.commands_applied == rep.cycles
    _same_drive(run, clean)
    tr = run.car.trace
    mz = _mz(params) * (tr["t_rr_cmd_nm"] - tr["t_rl_cmd_nm"])
    assert np.abs(mz).max() < 5000.0
    assert np.max(tr["t_rl_cmd_nm"] + tr["t_rr_cmd_nm"] - tr["torque_sum_nm"]) < 1.0  # T_sum as requested
    assert np.degrees(tr["r_rps"][-1]) > 8.0
    codec = Codec()
    status = [d.record for f in read_log(log) if (d := codec.decode(f.arbitration_id, f.data)) is not None
              and isinstance(d.record, MotorStatusFrame)]
    counts = [s.safety_count for s in status]
    assert counts[-1] == (n - 1) & 0xFF  # the last refusal is reported in the next cycle's frame
    assert all((b - a) % 256 in (0, 1) for a, b in zip(counts, counts[1:]))
    assert {s.safety_reason for s in status[5:]} == {int(Violation.MZ | Violation.TSUM | Violation.RATE)}
    assert all(s.reject_count == s.safety_count for s in status) and not any(s.fallback for s in status)


@pytest.mark.parametrize("maneuver, controller, mu, period_s, duration_s", [
    ("sine-with-dwell", "lqr", "1", 0.01, None),
    ("ramp-steer", "mpc", "0.5", 0.01, None),
    ("brake-in-turn", "lqr", "0.3", 0.01, None),
    ("launch", "lqr", "0.3", 0.01, None),
    ("sine-with-dwell", "lqr", "1", 0.001, 1.5),
])
def test_genuine_runs_never_trip_the_check(params: VehicleParams, maneuver: str, controller: str, mu: str,
                                           period_s: float, duration_s: float | None) -> None:
    """The controllers' own commands pass every cycle: 590 N m of braking beyond the coasting driver's request in
    the sine with dwell (the yaw moment first), the MPC's up to 25 N m of extra drive and its braking held after
    its yaw moment, regeneration in the turn, traction control's launch and the driver's lift-off after it, and
    the 1 kHz loop with its 20 N m rate limit per period."""
    run = _run(params, None, maneuver=maneuver, controller=controller, mu=mu, period_s=period_s,
               duration_s=duration_s)
    rep = run.vehicle.report
    assert not rep.safety_refusals and not rep.commands_rejected and rep.fallback_cycles == 0


# --------------------------------------------------------------------------------------------- the checks
def test_the_checks_one_by_one(params: VehicleParams) -> None:
    lim = InverterLimits.for_vehicle(params, 0.01)
    c = _mz(params)
    assert lim.max_step_nm == pytest.approx(200.0) and lim.mz_max_nm == 5000.0
    steady = [((100.0, 100.0), 1)]
    d = 5000.0 / c
    # |M_z| at the bound passes (with no rate anchor), beyond it fails
    assert check_command(lim, 100.0 - d / 2, 100.0 + d / 2, 200.0, []) is Violation.NONE
    assert check_command(lim, 100.0 - d / 2 - 3, 100.0 + d / 2 + 3, 200.0, []) is Violation.MZ
    # T_sum (no rate anchor): no drive beyond the request (+50 N m) ...
    assert check_command(lim, 120.0, 120.0, 200.0, []) is Violation.NONE
    assert check_command(lim, 120.0, 140.0, 200.0, []) is Violation.TSUM
    # ... braking beyond it only within |T_RR - T_RL|, whatever the sign of the request
    assert check_command(lim, -150.0, 100.0, 200.0, []) is Violation.NONE    # sum -50 >= 0 - 50 - 250
    assert check_command(lim, -200.0, -100.0, 200.0, []) is Violation.TSUM   # sum -300 < -50 - 100
    assert check_command(lim, -290.0, 90.0, -100.0, []) is Violation.NONE    # sum -200 >= -100 - 50 - 380
    assert check_command(lim, -400.0, -300.0, -100.0, []) is Violation.TSUM  # sum -700 < -100 - 50 - 100
    # ... and a command on its way back from beyond the request, not further out than an anchor
    assert check_command(lim, 250.0, 250.0, 0.0, [((300.0, 300.0), 1)]) is Violation.NONE
    assert check_command(lim, 310.0, 310.0, 0.0, [((300.0, 300.0), 1)]) is Violation.TSUM
    # rate: n periods after the anchor n steps of 200 N m (+1 N m rounding); either anchor will do
    assert check_command(lim, 300.0, 0.0, 400.0, steady) is Violation.NONE
    assert check_command(lim, 302.0, 0.0, 400.0, steady) is Violation.RATE
    assert check_command(lim, 500.0, 100.0, 700.0, [((100.0, 100.0), 2)]) is Violation.NONE
    assert check_command(lim, 500.0, 100.0, 700.0, [((100.0, 100.0), 1), ((400.0, 50.0), 1)]) is Violation.NONE
    forged = check_command(lim, 1426.0, -926.0, 145.0, [((80.0, 65.0), 1)])
    assert forged == Violation.MZ | Violation.TSUM | Violation.RATE
    assert violation_names(forged) == ["mz", "tsum", "rate"]
    assert InverterLimits.for_vehicle(params, 0.001).max_step_nm == pytest.approx(20.0)


def test_the_inverter_check_is_independent_of_the_controllers_safety_layer() -> None:
    """As panda is of openpilot: no shared code path (sim/inverter_safety.py imports no tvhil.node.safety)."""
    import ast

    from tests.test_layers import REPO

    tree = ast.parse((REPO / "sim" / "inverter_safety.py").read_text())
    modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    modules |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any(m and (m.startswith("tvhil.node.safety") or m.startswith("tvhil.control")) for m in modules), modules
