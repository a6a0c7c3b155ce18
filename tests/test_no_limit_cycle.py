"""A controller holding a steady turn at the grip limit settles: no limit cycle through its own switches.

Found on the step steer at 80 km/h onto the mu step (1.0 to 0.3 at 2.5 s) and on mu 0.3: the reference's cap while
the tyres are saturated, (|a_y| + margin) / vx, gave way to the sideslip limiter's yield, |a_y| / vx - gain x excess,
with a step of margin / vx (1.3 deg/s) as the sideslip crossed the limiter's bound. The car cycled through that
bound for as long as the turn lasted: with the LQR the yaw rate swung +-1.5 deg/s (standard deviation over the last
2.5 s 1.08 deg/s, on mu 0.3 0.19) and the yaw moment +-1.5 kN m at 2.2 Hz; with the MPC 0.29 and 0.43 deg/s. The
cap's margin now fades out towards the bound (tvhil.control.reference.cap_margin_share) and both settle to
0.05-0.06 deg/s. Default settings: the controller does not know mu, the sensor errors are on.

The bound, 0.15 deg/s: the gyro-noise-level wobble of a settled car (0.05-0.06) with a margin of 2.5x, and below
every cycle measured with the old cap (0.19-1.08 deg/s; a cycle of amplitude A has a standard deviation of A / 1.4).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("tvhil.lab.batch", reason="the simulated car (sim/) is not available")

from tvhil.config.vehicle import load_vehicle  # noqa: E402
from tvhil.control.factory import make_controller  # noqa: E402
from tvhil.lab.batch import simulate  # noqa: E402
from sim.scenario import Scenario  # noqa: E402

#: the turn's last 2.5 s (the step steer ends at 6 s), s
WINDOW_S = (3.5, 6.0)
#: the yaw rate's standard deviation a settled car stays below over the window, deg/s
SETTLED_DEGPS = 0.15


@pytest.mark.parametrize("ctrl", ["lqr", "mpc"])
@pytest.mark.parametrize("mu", ["0:1.0,2.5:1.0,2.51:0.3", "0.3"], ids=["mu-step", "mu-0.3"])
def test_a_steady_turn_at_the_limit_settles(ctrl: str, mu: str) -> None:
    p = load_vehicle()
    sc = Scenario.from_options(p, "step-steer", 80.0, mu)
    tr = simulate(p, sc.maneuver, sc.speed_mps, make_controller(ctrl, p), sc.mu, sc.grade, sc.wind).trace
    t = np.asarray(tr["t_s"])
    m = (t > WINDOW_S[0]) & (t <= WINDOW_S[1])
    r_degps = np.degrees(np.asarray(tr["r_rps"])[m])
    assert r_degps.std() < SETTLED_DEGPS, r_degps.std()
    assert abs(r_degps.mean()) > 5.0  # still turning: settled in the turn, not by giving it up
