"""Acceptance on a road the controller does not know (issue 17, item 8): each controller with its default settings
(prior friction 1.0, estimated online; sideslip observer; stability envelope; the production sensor errors of
``[sensors]``), every maneuver of the suite at 40 and 80 km/h on mu 1.0, 0.5 and 0.3, a mu step from 1.0 to 0.3 at 2.5 s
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

from tvhil.lab.batch import simulate
from tvhil.lab.evaluate import SUITE_MANEUVERS, Case, case_kpis
from sim.scenario import Scenario
from tvhil.lab.sweep.spec import mu_min
from tvhil.control.factory import make_controller
from tvhil.commands.eval import gate_failures
from tvhil.config.vehicle import load_vehicle

#: the mu step: 1.0 until 2.5 s, 0.3 from 2.51 s (a schedule is linear between its points: a step is two of them 10 ms
#: apart)
ROADS = {"1.0": "1.0", "0.5": "0.5", "0.3": "0.3", "step": "0:1.0,2.5:1.0,2.51:0.3", "split": "0.3/1.0"}

SPEEDS_KPH = (40.0, 80.0)   # 40 km/h: low speed on low mu, where slow slides hide below the sensors' noise

#: (maneuver, road, controller, speed) -> the figure measured, for the cases that miss a gate. (Before 2026-12-25 there
#: were none, but the "step" road was a ramp, from 1.0 at 0 s down to 0.3 at 2.5 s, not the issue's step in
#: mid-maneuver. The ramp steer on split mu reached 7.97 / 9.31 deg at 80 km/h and 5.8-25.9 deg at 40 km/h before the
#: sideslip observer's model-error indicator and the reference's yield to the sideslip limiter.)
#: The sine with dwell meets the step at the peak of its second half-wave: at 40 km/h the car yaws at 46 deg/s there
#: (7.6 m/s^2 on the dry road), 2.6 times what mu 0.3 holds, and on the icy road the rear motors give 0.4-1.3 kN m of
#: yaw moment at 40 km/h and 1.1-1.6 kN m at 80 against the 4 kN m asked (the rear tyres are saturated sideways:
#: traction control's slip bounds release them); the friction estimate is at 0.40 0.2 s after the step. The passive
#: car spins to 80 deg (40 km/h) and 87 deg (80).
MISSES: dict[tuple[str, str, str, float], str] = {
    ("sine-with-dwell", "step", "lqr", 40.0): "spins: 64.0 deg of peak sideslip, FMVSS 126 ratios fail",
    ("sine-with-dwell", "step", "mpc", 40.0): "spins: 40.2 deg of peak sideslip, FMVSS 126 ratios fail",
    ("sine-with-dwell", "step", "lqr", 80.0): "6.46 deg of peak sideslip (the MPC: 4.46)",
}


@lru_cache(maxsize=None)
def _kpis(maneuver: str, road: str, controller: str, speed_kph: float = 80.0) -> dict[str, Any]:
    params = load_vehicle()
    sc = Scenario.from_options(params, maneuver, speed_kph, mu=ROADS[road])
    ctrl = make_controller(controller, params)   # the shipped configuration: no oracle
    res = simulate(params, sc.maneuver, sc.speed_mps, ctrl, mu=sc.mu)
    return case_kpis(params, Case(maneuver, mu_min(ROADS[road]), controller, speed_kph), res)


def _cases() -> list[Any]:
    out = []
    for kph in SPEEDS_KPH:
        for m in SUITE_MANEUVERS:
            for road in ROADS:
                for c in ("lqr", "mpc"):
                    key = (m, road, c, kph)
                    marks = [pytest.mark.xfail(strict=True, reason=MISSES[key])] if key in MISSES else []
                    out.append(pytest.param(*key, marks=marks, id=f"{m}-{road}-{c}-{kph:.0f}kph"))
    return out


@pytest.mark.parametrize("maneuver,road,controller,speed_kph", _cases())
def test_gates_hold_without_knowing_mu(maneuver: str, road: str, controller: str, speed_kph: float) -> None:
    run = {"kpis": _kpis(maneuver, road, controller, speed_kph)}
    passive = {"kpis": _kpis(maneuver, road, "off", speed_kph)}
    assert gate_failures(run, [run, passive]) == []


def test_the_passive_car_needs_it() -> None:
    """What the gates are against: the passive car spins in the sine with dwell at every mu and on the mu step."""
    for road in ("1.0", "0.5", "0.3", "step", "split"):
        assert _kpis("sine-with-dwell", road, "off")["peak_sideslip_deg"] > 20.0


# ------------------------------------------------------------------------------------------- launch (item 5)
LAUNCH_S = 0.5      # the launch maneuver's torque step
SPIN_SLIP = 0.3     # |kappa| beyond this: a spinning wheel (about twice the dry-road peak slip, six times ice's)


@lru_cache(maxsize=None)
def _launch(road: str, controller: str) -> dict[str, float]:
    import math

    import numpy as np

    params = load_vehicle()
    sc = Scenario.from_options(params, "launch", 100.0, mu=road, duration_s=LAUNCH_S + 5.0)
    tr = simulate(params, sc.maneuver, sc.speed_mps, make_controller(controller, params), mu=sc.mu).trace
    t = tr["t_s"]
    kappa = np.maximum(np.abs(tr["kappa_rl"]), np.abs(tr["kappa_rr"]))
    settled = t >= LAUNCH_S + 1.5
    return {
        "spin_after_s": float(np.sum(kappa[settled] > SPIN_SLIP)) * float(t[1] - t[0]),
        "kappa_p95": float(np.percentile(kappa[settled], 95)),
        "heading_deg": math.degrees(float(tr["psi_rad"][-1])),
        "speed_kph": float(tr["vx_mps"][-1]) * 3.6,
    }


@pytest.mark.parametrize("controller", ["lqr", "mpc"])
@pytest.mark.parametrize("road", ["0.3", "0.3/1.0", "1.0/0.3"])
def test_launch_on_low_and_split_mu_without_sustained_spin(road: str, controller: str) -> None:
    """Full torque from standstill, steering straight, 5 s: the passive car's rear wheels spin at kappa 2 for the
    whole run; with traction control no sustained spin from 1.5 s after the launch on (the first second is the
    spin-up the motor's 20 kN m/s slew cannot prevent): |kappa| > 0.3 for less than 0.2 s in all (measured 0 s;
    0-0.06 s before this release's traction control law), the 95th percentile of the slip below 0.3 (measured
    0.14-0.15, 0.22-0.25 before: the slip is held above its target of ~0.05 at walking pace, a gap left open), and
    the speed reached at least 85 % of the passive car's on uniform mu (measured 119 %: 22.8 against 19.2 km/h, 94 %
    before; the spinning wheels' sliding force is close to the peak on the Magic Formula tyre)."""
    tc, off = _launch(road, controller), _launch(road, "off")
    assert off["spin_after_s"] > 3.0 and tc["spin_after_s"] < 0.2 and tc["kappa_p95"] < SPIN_SLIP
    if "/" not in road:
        assert tc["speed_kph"] >= 0.85 * off["speed_kph"]


@pytest.mark.parametrize("controller", ["lqr", "mpc"])
@pytest.mark.parametrize("road", ["0.3/1.0", "1.0/0.3"])
def test_split_mu_launch_stays_straight(road: str, controller: str) -> None:
    """Split mu, no steering: 5 s after the launch the passive car has turned 18.6 deg towards the low-mu side; with
    traction control (select-low below the activation speed, the allocation's yaw moment above it) the heading has
    changed by less than 0.5 deg (issue: well under 2 deg), and the other way round on the mirrored road."""
    tc, off = _launch(road, controller), _launch(road, "off")
    assert abs(off["heading_deg"]) > 10.0
    assert abs(tc["heading_deg"]) < 0.5


@pytest.mark.parametrize("controller", ["lqr", "mpc"])
@pytest.mark.parametrize("mu", [1.0, 0.7])
def test_a_low_speed_turn_in_is_no_evidence_of_the_roads_grip(mu: float, controller: str) -> None:
    """Brake in a turn at 40 km/h: the car turns in from straight ahead at 0.5 g, and its sideslip points into the
    turn and grows (kinematically l_r r / v_x), which takes it out of the stability envelope on that side. That is
    not the tyres at the road's limit, so the friction estimate stays within 0.05 of the road's until the brake:
    when the envelope's every exit counted, it read 0.64-0.66 on a dry road and 0.45-0.55 on mu 0.7, capped the
    reference, and the driver's extra steering left the car with up to 1.3 deg more sideslip than the passive car's."""
    params = load_vehicle()
    sc = Scenario.from_options(params, "brake-in-turn", 40.0, mu=f"{mu:g}")
    res = simulate(params, sc.maneuver, sc.speed_mps, make_controller(controller, params), mu=sc.mu)
    tr = res.trace
    before = tr["t_s"] < sc.maneuver.info["t_brake_s"]
    assert float(tr["mu_est"][before].min()) >= mu - 0.05
