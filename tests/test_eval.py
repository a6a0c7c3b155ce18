"""``tvhil eval``: a two-run suite writes both reports with the expected fields, a plot and a recording per run,
in suite order from a process pool; the exit status gates every run with the controller on (FMVSS 126's ratios at
every mu, its lateral displacement at high friction only, peak sideslip)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tvhil.lab import kpi
from tvhil.cli import main
from tvhil.control.reference import FirstOrderLowPass, YawReference
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.recording import read_rrd

KPI_FIELDS = {"case", "maneuver", "mu", "controller", "yaw_rate_rms_error_degps", "peak_sideslip_deg",
              "torque_change_energy_nm2"}


def test_two_run_suite_writes_both_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ev"
    rc = main(["eval", "--maneuvers", "sine-with-dwell", "--mu", "1.0", "--controllers", "off,lqr", "--jobs", "2",
               "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    # not a terminal: one line per finished run on stderr
    assert sorted(line.split()[-2] for line in cap.err.strip().splitlines() if line.startswith("eval: ")) == [
        "sine-with-dwell_mu1_lqr", "sine-with-dwell_mu1_off"]
    assert "gate (controller on: FMVSS 126 ratios at every mu, displacement at mu >= 0.9, peak sideslip < 6 deg" in cap.out
    assert "PASS (1 gated, 0 failed)" in cap.out
    report = json.loads((out / "report.json").read_text())
    assert [r["kpis"]["case"] for r in report["runs"]] == ["sine-with-dwell_mu1_off", "sine-with-dwell_mu1_lqr"]
    assert report["gate"]["gated_runs"] == ["sine-with-dwell_mu1_lqr"] and report["gate"]["passed"] is True
    assert report["controllers"] == ["off", "lqr"] and report["mus"] == [1.0]
    for run in report["runs"]:
        k = run["kpis"]
        assert KPI_FIELDS <= set(k)
        f = k["fmvss126"]
        assert {"ratio_1s", "ratio_1_75s", "lateral_displacement_m", "pass_stability", "pass_responsiveness"} <= set(f)
        png, rrd = out / run["files"]["plot"], out / run["files"]["recording"]
        assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        rec = read_rrd(rrd)
        assert rec.entities["vehicle/state/r_rps"].rows == 5000 and rec.blueprints == 1
    off, lqr = (r["kpis"] for r in report["runs"])
    assert off["fmvss126"]["pass_stability"] is False and lqr["fmvss126"]["pass_stability"] is True
    md = (out / "report.md").read_text()
    assert "**Gate: PASS**" in md and "| run | yaw-rate RMS error" in md
    assert "| sine-with-dwell_mu1_lqr |" in md and "| pass |" in md and "reported (passive)" in md
    assert "high-friction surface" in md and "no oracle" in md
    # on the dry road the estimate stays at the road's mu, within the report's 0.1 convergence band throughout: the
    # sine with dwell's plough and slide read the utilisation at the limit as the peak. It ends at 0.95 (0.98 before
    # the sideslip observer's slow-slide thresholds, which see the dwell's slide a little before its peak
    # utilisation); the tyre's peak per mu and the limit fractions are good to a few per cent, hence 0.06
    assert lqr["mu_estimate"]["convergence_s"] == 0.0 and lqr["mu_estimate"]["final"] == pytest.approx(1.0, abs=0.06)
    assert lqr["controller_mu"] is None and lqr["controller_mu_given"] is False


def test_gate_fails_when_a_gated_run_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A gated run that fails FMVSS 126 makes the exit status 1 (thresholds made impossible, serial run)."""
    monkeypatch.setattr(kpi, "FMVSS_RATIO_1S", -1.0)
    out = tmp_path / "ev"
    rc = main(["eval", "--maneuvers", "sine-with-dwell", "--mu", "1.0", "--controllers", "lqr", "--jobs", "1",
               "--no-plots", "--no-recordings", "--out", str(out)])
    assert rc == 1
    assert "gate failed: sine-with-dwell_mu1_lqr" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["gate"]["passed"] is False and report["gate"]["failed"] == ["sine-with-dwell_mu1_lqr"]
    assert "**Gate: FAIL**" in (out / "report.md").read_text()


def test_low_friction_gates_the_ratios_not_the_displacement(tmp_path: Path) -> None:
    """On mu 0.5 the controlled car cannot reach FMVSS 126's lateral displacement (1.83 m needs ~0.6 g): its ratios
    and its sideslip are gated, the displacement is not; exit status 0. The friction estimate converges on the
    road's 0.5 and is reported."""
    out = tmp_path / "ev"
    assert main(["eval", "--maneuvers", "sine-with-dwell", "--mu", "0.5", "--controllers", "lqr", "--jobs", "1",
                 "--no-plots", "--no-recordings", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    run = report["runs"][0]["kpis"]
    assert run["fmvss126"]["pass_responsiveness"] is False and run["fmvss126"]["pass_stability"] is True
    assert report["gate"]["gated_runs"] == ["sine-with-dwell_mu0.5_lqr"] and report["gate"]["passed"] is True
    est = run["mu_estimate"]
    assert est["convergence_s"] is not None and est["convergence_s"] < 2.0 and abs(est["final"] - 0.5) < 0.1


@pytest.mark.parametrize("args, needle", [
    (["--controllers", "warp"], "unknown controller"),
    (["--maneuvers", "moonwalk"], "unknown maneuver"),
    (["--mu", "x"], "--mu"),
    (["--jobs", "0"], "--jobs"),
    (["--mu", "1.0,,"], "--mu 1.0,,: item 2 is empty"),  # the empty item was dropped in silence
    (["--mu", ""], "--mu '': an empty list"),            # "empty list" named no option
    (["--controllers", ""], "--controllers '': an empty list"),
    (["--maneuvers", ",step-steer"], "--maneuvers ,step-steer: item 1 is empty"),
])
def test_bad_options_are_one_line_exit_2(args: list[str], needle: str, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--out", str(tmp_path / "x"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


@pytest.mark.parametrize("command", ["eval", "sweep"])
def test_out_folder_creates_only_its_last_component(command: str, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """``--out MISSING/DIR`` created the whole chain where every other output refuses a missing folder; ``--out
    FILE`` said 'cannot create: File exists'. One line each, nothing created, the file untouched."""
    spec = tmp_path / "spec.toml"
    spec.write_text("[axes]\nmaneuver = ['step-steer']\n")
    head = ["eval", "--quick"] if command == "eval" else ["sweep", str(spec)]
    assert main([*head, "--out", str(tmp_path / "missing" / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"tvhil: error: --out {tmp_path / 'missing' / 'out'}: its folder {tmp_path / 'missing'} does not "
                   "exist (it is not created)"]
    assert not (tmp_path / "missing").exists()
    afile = tmp_path / "afile"
    afile.write_text("KEEP")
    assert main([*head, "--out", str(afile)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"tvhil: error: --out {afile}: is a file, not a folder"]
    assert afile.read_text() == "KEEP"


def test_progress_bar_on_a_terminal_and_lines_otherwise() -> None:
    import io

    from tvhil.commands.eval import Progress

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    p = Progress(2, tty)
    p.update("a", None)
    p.update("b", True)
    text = tty.getvalue()
    assert text.count("\r") == 2 and "2/2" in text and text.endswith("\n") and "[" in text
    plain = io.StringIO()
    q = Progress(2, plain)
    q.update("a", None)
    q.update("b", False)
    assert plain.getvalue().splitlines() == ["eval: 1/2 a", "eval: 2/2 b FAIL"]


@pytest.mark.parametrize("mu", [1.0, 0.3, 0.05])
def test_reference_yaw_rate_is_the_controllers_law_sample_by_sample(params: VehicleParams, mu: float) -> None:
    """:func:`tvhil.lab.kpi.reference_yaw_rate` works on whole arrays; its numbers are, bit for bit, what the
    controller's low-pass and :meth:`YawReference.reference` give sample by sample (saturated or not, both
    signs, a standstill and a reversing speed clamped to 0.1 m/s)."""
    rng = np.random.default_rng(4)
    n = 3000
    t = np.arange(n) * 0.001
    delta = np.concatenate([0.2 * np.sin(np.linspace(0.0, 20.0, n - 3)), [0.0, -0.0, 0.3]])
    vx = np.concatenate([rng.uniform(-2.0, 45.0, n - 3), [0.0, 0.1, 1e-3]])
    ref = YawReference(params, 0.5 * params.understeer_gradient, 0.85)
    lp = FirstOrderLowPass(0.05, 0.001)
    want = np.array([ref.reference(max(float(v), 0.1), lp.step(float(d)), mu)[0] for d, v in zip(delta, vx)])
    got = kpi.reference_yaw_rate(params, t, delta, vx, mu)
    assert got.dtype == np.float64 and got.tobytes() == want.tobytes()
    assert np.any(np.abs(want) >= 0.85 * mu * params.gravity_mps2 / np.maximum(vx, 0.1) * (1 - 1e-12))  # saturates
