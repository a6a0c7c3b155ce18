"""kill -9 of the controller mid-maneuver and its restart, with real processes (udp_multicast in a private
network namespace, real time): the car falls back within 3 cycles and stays stable; the restarted controller
resynchronises (E2E INITIAL, then OK) and takes over without a torque step larger than the motors' rate limit."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from tests.netns import REPO_ROOT, require_netns, run_in_netns
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.trace import Trace


def test_kill_and_restart(tmp_path: Path, params: VehicleParams) -> None:
    require_netns()
    proc = run_in_netns([sys.executable, str(REPO_ROOT / "tests" / "scripts" / "kill_restart.py"), str(tmp_path)])
    assert proc.returncode == 0, proc.stderr
    rc = json.loads((tmp_path / "rc.json").read_text())
    assert rc["rows_at_kill"] >= 1000, "the controller was killed before the car had driven 1 s under its control"
    assert rc["car_rc"] == 0, (tmp_path / "car.err").read_text()
    assert rc["tvc_b_rc"] == 0, (tmp_path / "tvc_b.err").read_text()
    car = json.loads((tmp_path / "car.json").read_text())
    # the kill: a run of missing commands, the fallback starting at its 3rd cycle
    assert car["fallback_events"] >= 1
    kill_fb = car["fallback_starts"][0]
    starts_before = [s for s in car["missing_starts"] if s <= kill_fb]
    assert kill_fb - starts_before[-1] <= 2
    # the restart: E2E resynchronised through INITIAL and the takeover step is within the rate limit
    assert car["e2e_counts"]["TVC_TORQUE_CMD"]["INITIAL"] >= 2
    # one cycle of slew from the applied torques the motor status reported, + its 0.1 N m DBC resolution
    step_limit = params.motor.torque_rate_limit_nmps * 0.01 + 0.1
    assert car["takeover_steps_nm"] and max(car["takeover_steps_nm"]) <= step_limit
    # the restarted controller controls the car again, to the end of the 9 s run: its takeover comes at most ~5 s
    # in (kill after 1 s of driving + 1 s on its own + its start-up), so more than 300 of the 900 cycles are under
    # its command
    resumed = kill_fb + car["fallback_cycles"]
    assert car["cycles"] == 900 and car["cycles"] - resumed > 300
    assert car["commands_applied"] > 300
    # stable: the car never left the linear range during the gap
    tr = Trace.read_csv(tmp_path / "car.csv")
    assert math.degrees(float(abs(tr["beta_rad"]).max())) < 3.0
    assert float(tr["vx_mps"][-1]) > 0.9 * 80 / 3.6
