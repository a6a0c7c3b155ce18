"""Acceptance on a road the controller does not know (issue 17, item 8): each controller with its default settings
(prior friction 1.0, estimated online; sideslip observer; stability envelope; the production sensor errors of
``[sensors]``), every maneuver of the suite at 80 km/h on mu 1.0, 0.5 and 0.3, a mu step from 1.0 to 0.3 at 2.5 s
(mid-maneuver in each: the sine with dwell's dwell, the step steer's held turn, the ramp's first seconds, the lane
change's first lane) and split mu (0.3 left, 1.0 right).

Gates (those of ``tvhil eval``, :func:`tvhil.commands.eval.gate_failures`): peak sideslip under 6 deg, and no
larger than the passive car's wherever the passive car's exceeds 3 deg; FMVSS 126's yaw-rate ratios on every sine
with dwell at every mu, its lateral displacement only at mu >= 0.9 (the standard's high-friction surface). Cases
that miss are strict expected failures with the figure measured, so a fix shows up as an XPASS.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import pytest

from sim.batch import simulate
from sim.evaluate import SUITE_MANEUVERS, Case, case_kpis
from sim.scenario import Scenario
from sim.sweep_spec import mu_min
from tvhil.commands.common import make_controller
from tvhil.commands.eval import gate_failures
from tvhil.params import load_vehicle

ROADS = {"1.0": "1.0", "0.5": "0.5", "0.3": "0.3", "step": "0:1.0,2.5:0.3", "split": "0.3/1.0"}

#: (maneuver, road, controller) -> the figure measured, for the cases that miss a gate
MISSES: dict[tuple[str, str, str], str] = {
    ("step-steer", "0.3", "mpc"): "peak sideslip 6.92 deg >= 6 (passive 1.9 deg)",
    ("step-steer", "step", "mpc"): "peak sideslip 15.29 deg >= 6 (passive 1.7 deg)",
    ("sine-with-dwell", "split", "lqr"): "FMVSS 126 yaw-rate ratios 0.828/1.010; peak sideslip 28.06 deg >= 6 "
                                         "(passive 86.4 deg)",
    ("sine-with-dwell", "split", "mpc"): "peak sideslip 6.95 deg >= 6 (passive 86.4 deg)",
    ("ramp-steer", "split", "lqr"): "peak sideslip 13.92 deg >= 6 (passive 87.2 deg)",
    ("ramp-steer", "split", "mpc"): "peak sideslip 8.22 deg >= 6 (passive 87.2 deg)",
}


@lru_cache(maxsize=None)
def _kpis(maneuver: str, road: str, controller: str) -> dict[str, Any]:
    params = load_vehicle()
    sc = Scenario.from_options(params, maneuver, 80.0, mu=ROADS[road])
    ctrl = make_controller(controller, params)   # the shipped configuration: no oracle
    res = simulate(params, sc.maneuver, sc.speed_mps, ctrl, mu=sc.mu)
    return case_kpis(params, Case(maneuver, mu_min(ROADS[road]), controller), res)


def _cases() -> list[Any]:
    out = []
    for m in SUITE_MANEUVERS:
        for road in ROADS:
            for c in ("lqr", "mpc"):
                key = (m, road, c)
                marks = [pytest.mark.xfail(strict=True, reason=MISSES[key])] if key in MISSES else []
                out.append(pytest.param(*key, marks=marks, id=f"{m}-{road}-{c}"))
    return out


@pytest.mark.parametrize("maneuver,road,controller", _cases())
def test_gates_hold_without_knowing_mu(maneuver: str, road: str, controller: str) -> None:
    run = {"kpis": _kpis(maneuver, road, controller)}
    passive = {"kpis": _kpis(maneuver, road, "off")}
    assert gate_failures(run, [run, passive]) == []


def test_the_passive_car_needs_it() -> None:
    """What the gates are against: the passive car spins in the sine with dwell at every mu and on the mu step."""
    for road in ("1.0", "0.5", "0.3", "step", "split"):
        assert _kpis("sine-with-dwell", road, "off")["peak_sideslip_deg"] > 20.0
