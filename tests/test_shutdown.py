"""Nothing is lost on SIGINT or SIGTERM mid-run (real processes): both CAN logs are flushed and closed with exactly
the frames each node sent and received, the car's trace CSV is complete (streamed while it ran: rows were already in
the file before the signal), and both exit 0."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from tests.netns import REPO_ROOT, require_netns, run_in_netns
from tvhil.telemetry.trace import Trace
from tvhil.can.transport import read_log


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_signal_mid_run_flushes_everything(tmp_path: Path, sig: str) -> None:
    require_netns()
    proc = run_in_netns([sys.executable, str(REPO_ROOT / "tests" / "scripts" / "sigterm_mid_run.py"), str(tmp_path), sig])
    assert proc.returncode == 0, proc.stderr
    rc = json.loads((tmp_path / "rc.json").read_text())
    assert rc == {"car": 0, "tvc": 0}, (tmp_path / "car.err").read_text() + (tmp_path / "tvc.err").read_text()
    for node, log in (("car", "car.log"), ("tvc", "tvc.asc")):
        s = json.loads((tmp_path / f"{node}.json").read_text())
        n_log = len(list(read_log(tmp_path / log)))
        assert n_log == sum(s["frames_sent"].values()) + sum(s["frames_received"].values()) > 100
    car = json.loads((tmp_path / "car.json").read_text())
    tr = Trace.read_csv(tmp_path / "car.csv")
    assert len(tr) == 10 * car["cycles"]
    assert tr["t_s"][-1] < 4.9  # stopped mid-maneuver (5 s)
    streamed = json.loads((tmp_path / "streamed.json").read_text())["rows_before_signal"]
    assert 0 < streamed <= len(tr)  # rows reached the file as the car ran, not only at its end
