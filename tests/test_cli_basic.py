"""The command line: simulate, model, params validation; bad input gives one line and exit status 2."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tvhil.cli import main
from tvhil.params import default_vehicle_path


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_writes_every_series(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.csv"
    code, stdout, _ = _run(["simulate", "step-steer", "--speed", "60", "--out", str(out)], capsys)
    assert code == 0
    for word in ("peak yaw rate", "peak sideslip", "peak lateral accel", "final speed"):
        assert word in stdout
    with open(out) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6000
    for col in ("vx_mps", "vy_mps", "r_rps", "fz_rl_n", "alpha_fl_rad", "fy_rr_n", "t_rl_nm", "x_m", "psi_rad"):
        assert col in rows[0]
    assert float(rows[-1]["vx_mps"]) == pytest.approx(60 / 3.6, rel=0.02)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["simulate", "bogus"], "known: constant, step-steer, sine-with-dwell, ramp-steer, double-lane-change"),
        (["simulate", "step-steer", "--speed", "-5"], "--speed"),
        (["simulate", "step-steer", "--speed", "fast"], "not a number"),
        (["simulate", "step-steer", "--vehicle", "/does/not/exist.toml"], "file not found"),
        (["simulate", "step-steer", "--mu", "3"], "--mu"),
        (["model", "linearize", "--vx", "0"], "--vx"),
    ],
)
def test_bad_input_is_one_line_exit_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(argv, capsys)
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def _write_vehicle(tmp_path: Path, old: str, new: str) -> Path:
    text = default_vehicle_path().read_text()
    assert old in text
    p = tmp_path / "car.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    "old, new, needle",
    [
        ("mass_kg = 1760.0", "mass_kg = -1760.0", "'body.mass_kg'"),
        ("mu = 1.0", "mu = 2.5", "'tyre.mu'"),
        ("mu = 1.0", "mu = 0.0", "'tyre.mu'"),
        ("mass_kg = 1760.0", "mass_kg = \"heavy\"", "'body.mass_kg' must be a number"),
        ("mass_kg = 1760.0", "mas_kg = 1760.0", "missing key 'body.mass_kg'"),
        ("steering_ratio = 14.0", "steering_ratio = 14.0\nsteering_gain = 1", "unknown key 'steering.steering_gain'"),
        ("cg_to_front_axle_m = 1.524", "cg_to_front_axle_m = 3.5", "cg_to_front_axle_m"),
        ("[motor]", "[motor\n", "not valid TOML"),
    ],
)
def test_vehicle_validation_names_key_and_file(tmp_path: Path, old: str, new: str, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write_vehicle(tmp_path, old, new)
    code, _, err = _run(["model", "params", "--vehicle", str(path)], capsys)
    assert code == 2
    assert needle in err and str(path) in err
    assert len(err.strip().splitlines()) == 1


def test_model_linearize_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["model", "linearize", "--vx", "25", "--dt", "0.01", "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    assert d["behaviour"] == "understeer" and d["understeer_gradient_rad_per_mps2"] > 0
    assert d["critical_speed_mps"] is None and d["characteristic_speed_mps"] > 0
    assert all(e[0] < 0 for e in d["eigenvalues"])
    assert len(d["Ad"]) == 2


def test_model_params_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(["model", "params", "--json"], capsys)
    assert code == 0
    d = json.loads(out)
    assert d["motor"]["peak_traction_torque_nm"] > 0 and d["steering_ratio"] > 1
    assert math.isclose(d["lr_m"], d["wheelbase_m"] - d["lf_m"])


def test_console_script_no_traceback() -> None:
    """The installed entry point turns errors into one line (checked in a real subprocess)."""
    proc = subprocess.run([sys.executable, "-m", "tvhil.cli", "simulate", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("tvhil: error: unknown maneuver")


def test_controller_side_never_imports_sim() -> None:
    """The controller side must run against a real car: importing it must not pull in ``sim``."""
    code = (
        "import sys, importlib\n"
        "for m in ['tvhil.cli', 'tvhil.params', 'tvhil.linear', 'tvhil.signals', 'tvhil.control.base', 'tvhil.commands.common']:\n"
        "    importlib.import_module(m)\n"
        "assert not any(k == 'sim' or k.startswith('sim.') for k in sys.modules), sorted(k for k in sys.modules if k.startswith('sim'))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
