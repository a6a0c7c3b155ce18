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
from tvhil.config.vehicle import default_vehicle_path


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
        ("mass_kg = 1760.0", "mass_kg = 1e300", "'body.mass_kg' = 1e+300 is not physical (must be > 50 and <= 100000)"),
        ("cornering_stiffness_front_npr = 120000.0", "cornering_stiffness_front_npr = 1e-300",
         "'tyre.cornering_stiffness_front_npr' = 1e-300 is not physical (must be > 1000 and <= 1e+07)"),
        ('tir = "tyre_mf52.tir"', 'tir = "nope.tir"', "key 'tyre.tir' = 'nope.tir': file not found"),
    ],
)
def test_vehicle_validation_names_key_and_file(tmp_path: Path, old: str, new: str, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write_vehicle(tmp_path, old, new)
    code, _, err = _run(["model", "params", "--vehicle", str(path)], capsys)
    assert code == 2
    assert needle in err and str(path) in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("option", ["--vehicle", "--controller-config"])
def test_a_toml_file_that_is_not_utf8_is_one_line(tmp_path: Path, option: str, capsys: pytest.CaptureFixture[str]) -> None:
    """A TOML file with a byte that is not UTF-8 crashed every loader with a UnicodeDecodeError traceback."""
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[body]\nname = "R\xe9nault"\n')
    code, _, err = _run(["simulate", "step-steer", "--duration", "0.1", option, str(path)], capsys)
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith(f"tvhil: error: {path}: not valid TOML: not UTF-8"), err


@pytest.mark.parametrize("controller", ["off", "lqr"])
def test_a_bad_controller_file_is_an_error_even_with_the_controller_off(
    tmp_path: Path, controller: str, capsys: pytest.CaptureFixture[str],
) -> None:
    """``--controller off --controller-config FILE`` validated FILE no more than it used it: a typo passed in silence."""
    path = tmp_path / "ctrl.toml"
    path.write_text("[yaw_moment]\nbogus = 1\n")
    code, _, err = _run(["simulate", "step-steer", "--duration", "0.1", "--controller", controller,
                         "--controller-config", str(path)], capsys)
    assert code == 2 and f"{path}: unknown key 'yaw_moment.bogus'" in err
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
        "for m in ['tvhil.cli', 'tvhil.config.vehicle', 'tvhil.control.linear', 'tvhil.signals', 'tvhil.control.base', 'tvhil.commands.common']:\n"
        "    importlib.import_module(m)\n"
        "assert not any(k == 'sim' or k.startswith('sim.') for k in sys.modules), sorted(k for k in sys.modules if k.startswith('sim'))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------------- nonsense numbers (issue 19)
#: (argv, the option the one error line starts with); {tmp} is the test's folder. Every number is checked against
#: the physics or the DBC before any work: exit 2, one line `tvhil: error: --OPTION VALUE: ...`, no output written.
BAD_NUMBERS = [
    (["simulate", "step-steer", "--speed", "1e9"], "--speed 1e9: must be in [0.01, 327] km/h"),
    (["simulate", "step-steer", "--speed", "nan"], "--speed nan: must be finite"),
    (["demo", "--speed", "1000"], "--speed 1000: must be in [0.01, 327] km/h (what the DBC's VEH_SPEED"),
    (["eval", "--speed", "1e9", "--out", "{tmp}/eval"], "--speed 1e9:"),
    (["simulate", "step-steer", "--grade", "nan"], "--grade nan: must be finite and in [-100, 100] %"),
    (["simulate", "step-steer", "--grade", "0:0,5:nan"], "--grade '0:0,5:nan': nan must be finite"),
    (["simulate", "step-steer", "--grade", "0:0,5:150"], "--grade '0:0,5:150': 150 must be in [-100, 100] %"),
    (["demo", "--grade", "nan"], "--grade nan: must be finite"),
    (["simulate", "step-steer", "--wind", "nan"], "--wind nan: must be finite and in [-70, 70] m/s"),
    (["simulate", "step-steer", "--wind", "1e6"], "--wind 1e6: must be in [-70, 70] m/s"),
    (["demo", "--wind", "inf"], "--wind inf: must be finite"),
    (["simulate", "step-steer", "--duration", "0"], "--duration 0: must be > 0"),
    # shorter than one plant step: blamed on --duration, not on a --record-every the user never gave
    (["simulate", "step-steer", "--duration", "0.0004"], "--duration 0.0004: shorter than the plant's 1 ms step"),
    (["simulate", "step-steer", "--record-every", "0"], "--record-every 0: must be >= 1"),
    (["simulate", "step-steer", "--record-every", "-1"], "--record-every -1: must be >= 1"),
    (["sim", "--record-every", "0"], "--record-every 0: must be >= 1"),
    (["simulate", "step-steer", "--controller-mu", "5"], "--controller-mu 5: must be in (0, 2]"),
    (["sim", "--period", "1e9"], "--period 1e9: must be in [0.001, 0.02] s"),
    (["demo", "--period", "0.05"], "--period 0.05: must be in [0.001, 0.02] s"),
    (["demo", "--period", "0.0015"], "--period 0.0015: must be a whole multiple of the simulated plant's 1 ms step"),
    (["run", "--period", "0", "--interface", "virtual"], "--period 0: must be in [0.001, 0.02] s"),
    (["sim", "--start-timeout", "inf"], "--start-timeout inf: must be finite"),
    (["run", "--recover-after", "0", "--interface", "virtual"], "--recover-after 0: must be >= 1 cycles"),
    (["replay", "x.log", "--recover-after", "-1"], "--recover-after -1: must be >= 1 cycles"),
    (["demo", "--bitrate", "2000000", "--interface", "socketcan"], "--bitrate 2000000: must be in [1, 1000000] bit/s"),
    (["eval", "--mu", "1,nan", "--out", "{tmp}/eval"], "--mu 1,nan: nan must be finite"),
    (["eval", "--jobs", "0", "--out", "{tmp}/eval"], "--jobs 0: must be >= 1"),
    (["simulate", "step-steer", "--rerun", "save={tmp}/missing/x.rrd"], "--rerun save={tmp}/missing/x.rrd: its folder"),
    (["demo", "--rerun", "save={tmp}/missing/x.rrd"], "--rerun save={tmp}/missing/x.rrd: its folder"),
    (["simulate", "step-steer", "--out", "{tmp}/missing/x.csv"], "--out {tmp}/missing/x.csv: its folder"),
    (["demo", "--log", "{tmp}/missing/x.log"], "--log {tmp}/missing/x.log: its folder"),
    (["sim", "--summary-json", "{tmp}"], "--summary-json {tmp}: is a folder"),
    (["model", "tyre", "--plot", "{tmp}/x.txt"], "--plot {tmp}/x.txt: '.txt' is not a plot format (a plot is "
                                                 "written as one of .png, .svg, .pdf)"),  # was a ValueError traceback
    (["model", "tyre", "--plot", "{tmp}/noext"], "--plot {tmp}/noext: has no suffix"),  # wrote noext.png
    (["model", "tyre", "--plot", "{tmp}"], "--plot {tmp}: is a folder"),  # wrote {tmp}.png beside it
    # physical bounds (a load bus of 1e302 %, nan forces, zero eigenvalues)
    (["dbc", "--rate-hz", "1e300"], "--rate-hz 1e300: must be a finite number of Hz in [0, 21276.6]"),
    (["model", "tyre", "--fz", "1e9"], "--fz 1e+09: must be at most 5 x the tyre's FNOMIN"),
    (["model", "linearize", "--vx", "1e300"], "--vx 1e300: must be in (0, 90.8333] m/s"),
]


@pytest.mark.parametrize("argv, head", BAD_NUMBERS, ids=[" ".join(a[:1] + a[-2:]) for a, _ in BAD_NUMBERS])
def test_nonsense_numbers_are_one_line_exit_2_before_any_work(argv: list[str], head: str, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2, one line naming the option, its value and the accepted range, and nothing written: the summary
    JSON asked for alongside is not created (the check comes before any work), nor is any missing folder."""
    summary = tmp_path / "summary.json"
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[0] in ("sim", "demo", "run", "replay") and "--summary-json" not in argv:
        argv += ["--summary-json", str(summary)]
    code, out, err = _run(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("tvhil: error: " + head.replace("{tmp}", str(tmp_path))), lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "an output was written or a folder created"


def test_record_every_longer_than_the_run_is_refused_and_keeps_the_output(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """``--duration 1 --record-every 1001``: no row to record; it crashed on a zero-size array after replacing
    ``--out`` with an empty trace. Now one line before the run, and the file already there is untouched."""
    out = tmp_path / "keep.csv"
    out.write_text("KEEP\n")
    code, _, err = _run(["simulate", "step-steer", "--duration", "1", "--record-every", "1001", "--out", str(out)],
                        capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("tvhil: error: --record-every 1001: must be at most the run's 1,000 plant steps"), err
    assert out.read_text() == "KEEP\n"
    code, stdout, _ = _run(["simulate", "step-steer", "--duration", "1", "--record-every", "1000", "--out", str(out)],
                           capsys)
    assert code == 0 and "(1 rows)" in stdout


def test_bench_json_into_a_missing_folder_fails_before_any_benchmark(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """``bench --json DIR/x.json`` with DIR missing: one line, exit 2, and no benchmark section ever called (it
    used to fail with a FileNotFoundError after the whole benchmark)."""
    from tvhil.commands import bench

    called: list[str] = []
    monkeypatch.setattr(bench, "SECTIONS", {n: (lambda q, n=n: called.append(n) or {}) for n in bench.SECTIONS})
    code, _, err = _run(["bench", "--only", "codec", "--json", str(tmp_path / "missing" / "x.json")], capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"tvhil: error: --json {tmp_path / 'missing' / 'x.json'}: its folder")
    assert called == [] and not (tmp_path / "missing").exists()


def test_every_json_summary_is_strict_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """NaN and infinities are written as null (``json.loads`` with a strict parse_constant accepts the file); the
    bench's ``--json`` goes the same way as every ``--summary-json``."""
    from tvhil.commands import bench

    monkeypatch.setattr(bench, "SECTIONS", {"codec": lambda q: {"ratio": math.nan, "top": math.inf, "ok": 1.5,
                                                                "nested": [{"low": -math.inf}]}})
    path = tmp_path / "bench.json"
    assert _run(["bench", "--only", "codec", "--json", str(path)], capsys)[0] == 0

    def refuse(name: str) -> None:
        raise AssertionError(f"not JSON: {name}")

    data = json.loads(path.read_text(), parse_constant=refuse)
    assert data["codec"]["ratio"] is None and data["codec"]["top"] is None and data["codec"]["ok"] == 1.5
    assert data["codec"]["nested"] == [{"low": None}]


@pytest.mark.parametrize("command", ["simulate", "model", "dbc", "vcan", "sim", "run", "demo", "bench", "eval",
                                     "replay", "sweep"])
def test_every_help_prints(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """``--help`` of every command prints (the ranges in it are %-escaped for argparse) and exits 0."""
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0 and "usage:" in capsys.readouterr().out


def test_demo_summary_prints_a_time_without_samples_as_na() -> None:
    """A two-process real-time demo on a slow machine may answer no cycle in time: the car's strict-JSON summary
    then has null latencies, which the demo's summary prints as n/a (it once raised a TypeError on them)."""
    from tvhil.commands.demo import _us

    assert _us(None) == "n/a" and _us(float("nan")) == "n/a" and _us(1234.4) == "1234 us"


def test_version_names_tvhil_and_its_libraries() -> None:
    """``tvhil --version``: one line with the installed version (the package's and its metadata's agree) and the
    versions of the libraries whose APIs matter in a bug report; exit 0, no subcommand imported."""
    from importlib.metadata import version

    import tvhil

    res = subprocess.run([sys.executable, "-m", "tvhil.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"tvhil {tvhil.__version__} (Python ")
    assert version("tvhil") == tvhil.__version__
    for lib in ("python-can", "cantools", "numpy", "numba", "osqp", "rerun-sdk"):
        assert f"{lib} {version(lib)}" in lines[0]


@pytest.mark.parametrize("argv, usage, line", [
    ([], "usage: tvhil ", "tvhil: error: a command is required (one of: simulate, model,"),
    (["model"], "usage: tvhil model ", "tvhil: error: model: a command is required (one of: params, linearize, tyre)"),
])
def test_a_missing_command_is_usage_and_one_error_line(argv: list[str], usage: str, line: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """``tvhil`` or ``tvhil model`` alone printed the whole help on stdout with exit 2 and no error line: now the
    usage and one error line on stderr, as argparse's required subcommands."""
    code, out, err = _run(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and "Traceback" not in err
    assert lines[0].startswith(usage) and lines[-1].startswith(line), err
    assert sum(ln.startswith("tvhil: error:") for ln in lines) == 1
