"""``tvhil sweep``: spec validation naming the bad key, case expansion and ids, the seeded noise and dropout
wrapper, identical results from the serial run and the process pool, resume, gates and the report.

Sweeps here are tiny (a few cases of 2 s maneuvers) so the suite stays fast.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any
import pytest

from tvhil.lab.sweep.engine import RESULTS_LOG, SensorFaults, build_context, run_sweep, simulate_case, vary_vehicle
from tvhil.lab.sweep.spec import FaultSpec, NoiseSpec, load_spec, parse_spec
from tvhil.cli import main
from tvhil.errors import ConfigError
from tvhil.config.vehicle import VehicleParams
from tvhil.signals import ControllerOutput, ControllerStatus, VehicleInputs

TINY = """
[sweep]
name = "tiny"
seed = 7
draws = 2
duration_s = 2.0

[axes]
maneuver = ["step-steer"]
mu = [1.0, 0.5]
controller = "lqr"

[noise]
yaw_rate_degps = 0.3
ay_mps2 = 0.15
steer_wheel_deg = 0.2

[faults]
dropout = 0.05

[kpis]
collect = ["yaw_rate_rms_error_degps", "peak_sideslip_deg", "dropout_fraction", "step.overshoot_pct"]
gates = ["yaw_rate_rms_error_degps < 3.0"]
"""


def _toml(text: str) -> dict[str, Any]:
    import tomllib

    return tomllib.loads(text)


def _write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# ------------------------------------------------------------------------------------------------- validation
BAD_SPECS = [
    ("[axes]\nspead_kph = [80]\n", "axes.spead_kph", "unknown axis"),
    ("[axes]\nspeed_kph = { start = 100, stop = 60, step = 20 }\n", "axes.speed_kph.stop", "below"),
    ("[axes]\nspeed_kph = { start = 60, stop = 100, step = 0 }\n", "axes.speed_kph.step", "> 0"),
    ("[axes]\nspeed_kph = { start = 60, stop = 100 }\n", "axes.speed_kph", "one of 'step' or 'num'"),
    ("[axes]\nspeed_kph = { start = 60, stop = 100, step = 10, num = 3 }\n", "axes.speed_kph", "one of 'step' or 'num'"),
    ("[axes]\nspeed_kph = { start = 60, stop = 100, stepp = 10 }\n", "axes.speed_kph.stepp", "unknown key"),
    ("[axes]\nspeed_kph = []\n", "axes.speed_kph", "empty"),
    ("[axes]\nspeed_kph = [-10]\n", "axes.speed_kph", "[0.01, 327] km/h"),
    ("[axes]\nspeed_kph = [60, 1000]\n", "axes.speed_kph' = 1000.0 must be in [0.01, 327] km/h", "VEH_SPEED"),
    ("[axes]\nspeed_kph = [nan]\n", "axes.speed_kph[0]", "finite"),
    ("[axes]\nwind_mps = [100.0]\n", "axes.wind_mps", "[-70, 70] m/s"),
    ("[axes]\ngrade_pct = [-150.0]\n", "axes.grade_pct", "[-100, 100] %"),
    ("[axes]\nmass = [0.0]\n", "axes.mass", "factor"),
    ("[axes]\nmu = [3.0]\n", "axes.mu", "(0, 2]"),
    ("[axes]\nmaneuver = ['slalom']\n", "axes.maneuver", "not a maneuver"),
    ("[axes]\ncontroller = ['pid']\n", "axes.controller", "not a controller"),
    ("[axes]\nmaneuver = { start = 1, stop = 2, step = 1 }\n", "axes.maneuver", "not a range"),
    ("[axes]\n\"lqr.nope\" = [1.0]\n", 'axes."lqr.nope"', "unknown controller key"),
    ("[axes]\n\"lqr.r_err_rps\" = [-1.0]\n", "lqr.r_err_rps", "not physical"),
    ("[axes]\n\"reference.mu\" = [0.5]\n", 'axes."reference.mu"', "controller_mu"),
    ("[axes]\n\"lqr.grid_step_mps\" = [1e-9]\n", "lqr.grid_step_mps", ">= 0.1"),       # was a MemoryError
    ("[axes]\n\"lqr.vy_err_mps\" = [1e-300]\n", "lqr.vy_err_mps", "not physical"),     # was an OverflowError
    ("[kpis]\ngates = ['yaw_error < 3']\n", "kpis.gates[0]", "unknown KPI 'yaw_error'"),
    ("[kpis]\ngates = ['yaw_rate_rms_error_degps << 3']\n", "kpis.gates[0]", "bad gate syntax"),
    ("[kpis]\ngates = ['yaw_rate_rms_error_degps < three']\n", "kpis.gates[0]", "bad gate syntax"),
    ("[kpis]\ngates = ['fmvss126.pass_stability < 1']\n", "kpis.gates[0]", "true/false"),
    ("[kpis]\ngates = ['peak_sideslip_deg == true']\n", "kpis.gates[0]", "is a number"),
    ("[kpis]\ncollect = ['peak_sideslip']\n", "kpis.collect[0]", "unknown KPI 'peak_sideslip'"),
    ("[[gate]]\ncheck = 'peak_sideslip_deg < 5'\nwhere = { colour = 'red' }\n", "gate[0].where.colour", "unknown axis"),
    ("[[gate]]\nchek = 'peak_sideslip_deg < 5'\n", "gate[0].chek", "unknown key"),
    # a where value no case has: the gate applied to nothing and passed in silence
    ("[axes]\nmaneuver = ['step-steer']\n[[gate]]\ncheck = 'peak_sideslip_deg < 5'\nwhere = { maneuver = 'nope' }\n",
     "gate[0].where.maneuver' = 'nope'", "not one of the axis' values ('step-steer')"),
    ("[axes]\nmu = [1.0, 0.5]\n[[gate]]\ncheck = 'peak_sideslip_deg < 5'\n[[gate]]\ncheck = 'peak_sideslip_deg < 5'\n"
     "where = { mu = [0.5, 0.3] }\n", "gate[1].where.mu' = 0.3", "(1.0, 0.5)"),
    ("[[gate]]\ncheck = 'peak_sideslip_deg < 5'\nwhere = { controller = 'mpc' }\n", "gate[0].where.controller",
     "not swept: 'lqr' in every case"),
    # the duration_s axis had no bound ([sweep] duration_s <= 600 s): 1e9 s ran out of memory in a case
    ("[axes]\nduration_s = [1e9]\n", "axes.duration_s' = 1000000000.0", "must be in (0, 600] s"),
    # a range whose number of values overflowed (OverflowError) instead of hitting the bound
    ("[axes]\nwind_mps = { start = -1e308, stop = 1e308, step = 1 }\n", "axes.wind_mps.step", "too many values"),
    ("[axes]\nwind_mps = { start = 0, stop = 1, step = 1e-320 }\n", "axes.wind_mps.step", "at most 100000"),
    ("[axes]\nwind_mps = { start = 0, stop = 10, step = 1e-5 }\n", "axes.wind_mps.step", "gives 1e+06 values"),
    ("[sweep]\ndraw = 3\n", "sweep.draw", "unknown key"),
    ("[sweep]\ndraws = 0\n", "sweep.draws", "out of range"),
    ("[sweep]\nvehicle = 'missing.toml'\n", "sweep.vehicle", "file not found"),
    ("[sweep]\nvehicle = '/tmp'\n", "sweep.vehicle", "/tmp is a folder, not a file"),
    ("[noise]\nyaw_rate = 0.3\n", "noise.yaw_rate", "unknown key"),
    ("[faults]\ndropout = 1.5\n", "faults.dropout", "not physical"),
    ("[faults]\nmode = 'drop'\n", "faults.mode", "not one of"),
    ("[axis]\nmu = [1.0]\n", "'axis'", "unknown key"),
]


@pytest.mark.parametrize("text,key,why", BAD_SPECS, ids=[b[1] + ":" + b[2] for b in BAD_SPECS])
def test_spec_errors_name_the_bad_key(tmp_path: Path, text: str, key: str, why: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_spec(path)
    msg = str(ei.value)
    assert str(path) in msg and key in msg and why in msg, msg


def test_bad_spec_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, "[kpis]\ngates = ['yaw_rate_rms_error_degps ~ 3']\n")
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad gate syntax" in err and "kpis.gates[0]" in err and "Traceback" not in err
    assert main(["sweep", str(tmp_path / "nope.toml")]) == 2
    assert "file not found" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------- expansion
def test_ranges_scalars_and_defaults() -> None:
    spec = parse_spec({"axes": {
        "speed_kph": {"start": 60, "stop": 100, "step": 20},
        "mass": {"start": 0.8, "stop": 1.2, "num": 3},
        "mu": [1, "0:1.0,1:0.3"],
        "lqr.r_err_rps": {"start": 0.01, "stop": 0.03, "step": 0.01},
        "lqr.int_err_rad": 0.004,
    }}, "<test>")
    assert spec.axis("speed_kph").values == (60, 80, 100)  # type: ignore[union-attr]
    assert spec.axis("mass").values == (0.8, 1.0, 1.2)  # type: ignore[union-attr]
    assert spec.axis("mu").values == (1.0, "0:1.0,1:0.3")  # type: ignore[union-attr]
    assert spec.axis("lqr.r_err_rps").values == (0.01, 0.02, 0.03)  # type: ignore[union-attr]
    assert spec.n_cases == 3 * 3 * 2 * 3
    cases = spec.cases()
    assert [c.index for c in cases] == list(range(spec.n_cases))
    p = cases[-1].params
    assert p["maneuver"] == "sine-with-dwell" and p["controller"] == "lqr" and p["tyre_stiffness"] == 1.0
    assert p["controller_mu"] is None  # no oracle: the controller's own prior, it estimates the road's
    assert p["lqr.int_err_rad"] == 0.004
    assert set(spec.param_columns) >= {"speed_kph", "mass", "lqr.r_err_rps", "lqr.int_err_rad"}
    # the default KPI set follows the swept maneuvers
    assert "fmvss126.pass_stability" in spec.kpis and "step.overshoot_pct" not in spec.kpis


def test_case_ids_do_not_depend_on_axis_order_or_other_cases() -> None:
    a = parse_spec({"sweep": {"seed": 3}, "axes": {"mu": [1.0, 0.5], "speed_kph": [60, 80]}}, "<a>")
    b = parse_spec({"sweep": {"seed": 3}, "axes": {"speed_kph": [80, 60, 100], "mu": [0.5, 1.0]}}, "<b>")
    ida = {c.case_id: c.params for c in a.cases("fp")}
    idb = {c.case_id: c.params for c in b.cases("fp")}
    assert set(ida) < set(idb)
    assert all(ida[k] == idb[k] for k in ida)
    other_seed = parse_spec({"sweep": {"seed": 4}, "axes": {"mu": [1.0, 0.5], "speed_kph": [60, 80]}}, "<c>")
    assert not set(ida) & {c.case_id for c in other_seed.cases("fp")}
    assert not set(ida) & {c.case_id for c in a.cases("another fingerprint")}


def test_quick_keeps_first_and_last_value_and_one_draw() -> None:
    spec = parse_spec({"sweep": {"draws": 4}, "axes": {"speed_kph": [60, 80, 100, 120], "mu": [1.0]}}, "<q>")
    q = spec.quick()
    assert q.axis("speed_kph").values == (60.0, 120.0) and q.axis("mu").values == (1.0,)  # type: ignore[union-attr]
    assert q.draws == 1 and q.n_cases == 2 and q.name.endswith("-quick")


# ------------------------------------------------------------------------------------------------- one case
class _Recorder:
    """A controller that records what it is given."""

    name = "rec"

    def __init__(self) -> None:
        self.seen: list[VehicleInputs] = []

    def step(self, inputs: VehicleInputs) -> ControllerOutput:
        self.seen.append(inputs)
        return ControllerOutput(float(len(self.seen)), 0.0, ControllerStatus())

    def reset(self) -> None:
        self.seen = []


def _drive(wrapper: SensorFaults, n: int) -> list[ControllerOutput]:
    return [wrapper.step(VehicleInputs(t_s=0.01 * k, vx_mps=20.0, yaw_rate_rps=0.1)) for k in range(n)]


def test_noise_is_seeded_and_deterministic() -> None:
    noise = NoiseSpec(yaw_rate_degps=0.5, ay_mps2=0.2, steer_wheel_deg=0.1, speed_kph=0.3)
    rec1, rec2, rec3 = _Recorder(), _Recorder(), _Recorder()
    _drive(SensorFaults(rec1, noise, 1.0, FaultSpec(), 0.0, seed=11), 500)
    _drive(SensorFaults(rec2, noise, 1.0, FaultSpec(), 0.0, seed=11), 500)
    _drive(SensorFaults(rec3, noise, 1.0, FaultSpec(), 0.0, seed=12), 500)
    r1 = [i.yaw_rate_rps for i in rec1.seen]
    assert r1 == [i.yaw_rate_rps for i in rec2.seen]
    assert r1 != [i.yaw_rate_rps for i in rec3.seen]
    err = [r - 0.1 for r in r1]
    std = math.sqrt(sum(e * e for e in err) / len(err))
    assert abs(std - math.radians(0.5)) < 0.15 * math.radians(0.5)
    assert all(i.wheel_speeds_mps == (0.0, 0.0, 0.0, 0.0) for i in rec1.seen)  # wheel-speed sigma 0
    # reset restarts the streams (simulate() resets the controller before a run)
    w = SensorFaults(_Recorder(), noise, 1.0, FaultSpec(), 0.0, seed=11)
    _drive(w, 100)
    w.reset()
    _drive(w, 500)
    assert [i.yaw_rate_rps for i in w.inner.seen] == r1  # type: ignore[attr-defined]


def test_dropouts_hit_the_fraction_in_bursts_and_mark_inputs_invalid() -> None:
    rec = _Recorder()
    w = SensorFaults(rec, NoiseSpec(), 1.0, FaultSpec(burst_cycles=3), 0.1, seed=5)
    _drive(w, 20000)
    frac = w.dropped / w.cycles
    assert abs(frac - 0.1) < 0.01
    flags = [i.valid for i in rec.seen]
    runs, k = [], 0
    for v in flags + [True]:
        if not v:
            k += 1
        elif k:
            runs.append(k)
            k = 0
    assert runs and all(r % 3 == 0 for r in runs)  # bursts of 3 (back to back ones merge)
    bad = [i for i in rec.seen if not i.valid]
    assert all(i.vx_mps == 20.0 for i in bad)  # the last delivered values, marked invalid


def test_hold_mode_repeats_the_last_command_like_the_node() -> None:
    rec = _Recorder()
    w = SensorFaults(rec, NoiseSpec(), 1.0, FaultSpec(mode="hold", hold_cycles=2, burst_cycles=4), 0.05, seed=2)
    outs = _drive(w, 4000)
    assert w.dropped > 0
    # 4 dropped cycles in a row: the first 2 repeat the last command, the controller sees the other 2 as invalid
    assert sum(1 for i in rec.seen if not i.valid) == w.dropped // 2
    assert len(rec.seen) == 4000 - w.dropped // 2
    held = [o for o in outs if o.status.solver_status == 5]
    assert len(held) == w.dropped // 2


def test_without_noise_a_case_equals_the_plain_suite_run(params: VehicleParams) -> None:
    from tvhil.lab.evaluate import Case, case_kpis, run_case

    spec = parse_spec({"axes": {"maneuver": "step-steer", "mu": 0.5}}, "<plain>")
    ctx = build_context(spec)
    c = spec.cases(ctx.fingerprint)[0]
    mine = simulate_case(ctx, c.params, c.seed)
    case = Case("step-steer", 0.5, "lqr", 80.0)
    ref = case_kpis(params, case, run_case(params, case, sensor_seed=c.seed))  # the car's sensors: the case's seed
    assert mine["yaw_rate_rms_error_degps"] == ref["yaw_rate_rms_error_degps"]
    assert mine["step.overshoot_pct"] == ref["step"]["overshoot_pct"]
    assert mine["dropout_fraction"] == 0.0


def test_vehicle_variations(params: VehicleParams) -> None:
    v = vary_vehicle(params, mass=1.2, yaw_inertia=0.9, tyre_stiffness=0.8, cg_height=1.1)
    assert v.mass_kg == pytest.approx(params.mass_kg * 1.2)
    assert v.yaw_inertia_kgm2 == pytest.approx(params.yaw_inertia_kgm2 * 1.2 * 0.9)
    assert v.c_alpha_front_npr == pytest.approx(params.c_alpha_front_npr * 0.8)
    assert v.c_alpha_rear_npr == pytest.approx(params.c_alpha_rear_npr * 0.8)
    assert v.cg_height_m == pytest.approx(params.cg_height_m * 1.1)
    assert v.tyre.front["PKY1"] == pytest.approx(params.tyre.front["PKY1"] * 0.8)  # the Magic Formula tyres too
    assert v.tyre.rear["PKY1"] == pytest.approx(params.tyre.rear["PKY1"] * 0.8)
    assert vary_vehicle(params) is params


# ------------------------------------------------------------------------------------------------- backends, resume
@pytest.fixture(scope="module")
def serial_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bytes]:
    """The tiny sweep run serially (jobs = 1): its spec and results table."""
    d = tmp_path_factory.mktemp("serial")
    spec_path = _write(d, TINY)
    out = run_sweep(load_spec(spec_path), d / "out", jobs=1, plots=False, progress=False)
    assert out.n_run == 4 and out.stats.backend == "serial"
    return spec_path, (d / "out" / "results.csv").read_bytes()


def test_process_pool_gives_the_serial_table(serial_run: tuple[Path, bytes], tmp_path: Path) -> None:
    spec_path, table = serial_run
    out = run_sweep(load_spec(spec_path), tmp_path / "pool", jobs=2, plots=False, progress=False)
    assert out.stats.backend == "local" and out.stats.workers == 2
    assert (tmp_path / "pool" / "results.csv").read_bytes() == table
    lines = table.decode().splitlines()
    assert len(lines) == 5
    header = lines[0].split(",")
    assert header[:4] == ["index", "case_id", "draw", "seed"]
    assert {"mu", "yaw_rate_rms_error_degps", "dropout_fraction", "gates_pass"} <= set(header)
    rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
    assert all(0.0 < float(r["dropout_fraction"]) < 0.12 for r in rows)
    # two draws of one grid point differ (noise), the same draw at another mu shares its noise stream
    assert rows[0]["yaw_rate_rms_error_degps"] != rows[1]["yaw_rate_rms_error_degps"]
    assert rows[0]["seed"] == rows[2]["seed"] and rows[0]["seed"] != rows[1]["seed"]


def test_resume_skips_finished_cases_and_gives_the_same_table(serial_run: tuple[Path, bytes], tmp_path: Path) -> None:
    spec_path, table = serial_run
    spec = load_spec(spec_path)
    out_dir = tmp_path / "resume"
    first = run_sweep(spec, out_dir, jobs=1, plots=False, progress=False)
    assert first.n_run == 4
    log = out_dir / RESULTS_LOG
    lines = log.read_text().splitlines()
    # an interrupted run: two cases finished, a third torn mid-line
    log.write_text(lines[0] + "\n" + lines[2] + "\n" + lines[1][: len(lines[1]) // 2])
    (out_dir / "results.csv").unlink()
    again = run_sweep(spec, out_dir, jobs=2, plots=False, progress=False)
    assert (again.n_run, again.n_resumed) == (2, 2)
    assert (out_dir / "results.csv").read_bytes() == table
    third = run_sweep(spec, out_dir, jobs=2, plots=False, progress=False)
    assert (third.n_run, third.n_resumed) == (0, 4)
    assert (out_dir / "results.csv").read_bytes() == table
    ids = [json.loads(x)["case_id"] for x in log.read_text().splitlines() if x.startswith("{") and x.endswith("}")]
    assert len(set(ids)) == 4
    fresh = run_sweep(spec, out_dir, jobs=1, fresh=True, plots=False, progress=False)
    assert fresh.n_run == 4 and (out_dir / "results.csv").read_bytes() == table


def test_a_changed_setting_reruns_only_the_new_cases(serial_run: tuple[Path, bytes], tmp_path: Path) -> None:
    spec_path, _ = serial_run
    out_dir = tmp_path / "grow"
    run_sweep(load_spec(spec_path), out_dir, jobs=1, plots=False, progress=False)
    grown = _write(tmp_path, TINY.replace("mu = [1.0, 0.5]", "mu = [1.0, 0.5, 0.3]"), "grown.toml")
    out = run_sweep(load_spec(grown), out_dir, jobs=1, plots=False, progress=False)
    assert (out.n_run, out.n_resumed) == (2, 4)
    noisier = _write(tmp_path, TINY.replace("yaw_rate_degps = 0.3", "yaw_rate_degps = 0.4"), "noisier.toml")
    out = run_sweep(load_spec(noisier), out_dir, jobs=1, plots=False, progress=False)
    assert out.n_run == 4  # the noise model is part of every case id


# ------------------------------------------------------------------------------------------------- gates, report
def test_gate_failure_exits_1_and_names_the_failing_cases(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = TINY.replace('gates = ["yaw_rate_rms_error_degps < 3.0"]',
                        'gates = ["yaw_rate_rms_error_degps < 3.0"]\n\n[[gate]]\ncheck = "step.overshoot_pct < 0.0"\n'
                        'where = { mu = 0.5 }')
    path = _write(tmp_path, text)
    rc = main(["sweep", str(path), "--out", str(tmp_path / "out"), "--jobs", "1", "--no-plots", "--list", "1"])
    cap = capsys.readouterr()
    assert rc == 1
    spec = load_spec(path)
    failing = [c for c in spec.cases(build_context(spec).fingerprint) if c.params["mu"] == 0.5]
    assert "2 of 4 gated cases fail; first 1:" in cap.err
    assert failing[0].case_id in cap.err and failing[1].case_id not in cap.err
    assert "step.overshoot_pct < 0.0 (where mu = 0.5)" in cap.err and "mu=0.5" in cap.err
    assert "2/4 gated cases pass" in cap.out
    report = (tmp_path / "out" / "report.md").read_text()
    assert "FAIL" in report and failing[1].case_id in report
    table = (tmp_path / "out" / "results.csv").read_text()
    assert table.count(",False,") == 2
    # the same results with a gate that passes: exit 0 without rerunning anything
    ok = _write(tmp_path, TINY, "ok.toml")
    assert main(["sweep", str(ok), "--out", str(tmp_path / "out"), "--no-plots"]) == 0
    assert "(0 run, 4 resumed)" in capsys.readouterr().out


def test_report_table_and_plots(serial_run: tuple[Path, bytes], tmp_path: Path) -> None:
    spec_path, table = serial_run
    text = spec_path.read_text().replace('maneuver = ["step-steer"]', 'maneuver = ["step-steer", "sine-with-dwell"]')
    spec = load_spec(_write(tmp_path, text))
    out = run_sweep(spec, tmp_path / "rep", jobs=2, progress=False)
    assert out.n_run == 8 and out.passed is False  # the 2 s sine with dwell misses the yaw-error gate
    rep = (tmp_path / "rep" / "report.md").read_text()
    for heading in ("## Gates", "## KPI statistics", "## Worst cases per KPI", "## Sensitivity", "## Plots"):
        assert heading in rep
    assert "### yaw_rate_rms_error_degps [deg/s], sine-with-dwell" in rep
    assert "| mu | 1: " in rep
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert "plots skipped: matplotlib is not installed" in rep
    else:
        png = tmp_path / "rep" / "plots" / "yaw_rate_rms_error_degps.png"
        assert png.read_bytes()[:4] == b"\x89PNG" and "plots/yaw_rate_rms_error_degps.png" in rep
    try:
        import pyarrow.parquet as pq
    except ImportError:
        assert "results.parquet skipped" in " ".join(out.notes)
    else:
        t = pq.read_table(tmp_path / "rep" / "results.parquet")
        assert t.num_rows == 8 and t.schema.field("mu").type == "double"
        assert t.schema.field("gates_pass").type == "bool"
    # the step-steer rows are the serial run's rows (ids are independent of the other cases)
    rows = {ln.split(",")[1]: ln.split(",", 1)[1] for ln in table.decode().splitlines()[1:]}
    new = {ln.split(",")[1]: ln.split(",", 1)[1] for ln in (tmp_path / "rep" / "results.csv").read_text().splitlines()[1:]}
    assert set(rows) < set(new)


def test_every_shipped_example_spec_is_valid() -> None:
    root = Path(__file__).resolve().parents[1] / "examples" / "sweeps"
    specs = sorted(root.glob("*.toml"))
    assert specs, root
    for p in specs:
        spec = load_spec(p)
        assert spec.n_cases >= 1
    assert load_spec(root / "robustness.toml").n_cases == 1000


def test_progress_bar_only_on_a_terminal(tmp_path: Path) -> None:
    import io

    from tvhil.lab.sweep.engine import Progress

    buf = io.StringIO()
    bar = Progress(3, 0, None, buf)  # StringIO is not a TTY
    bar.update()
    bar.close()
    assert buf.getvalue() == ""
    forced = Progress(2, 0, True, buf)
    forced.update()
    forced.update()
    forced.close()
    assert "2/2" in buf.getvalue()


def test_a_controller_setting_combination_it_rejects_fails_at_once(tmp_path: Path) -> None:
    # each value alone is a valid configuration; w_mz = 0.1 breaks the allocator's priority rule in the controller
    path = _write(tmp_path, '[sweep]\nduration_s = 2.0\n[axes]\nmaneuver = "step-steer"\n"allocation.w_mz" = [100.0, 0.1]\n')
    spec = load_spec(path)
    with pytest.raises(ConfigError) as ei:
        run_sweep(spec, tmp_path / "out", jobs=1, plots=False, progress=False)
    msg = str(ei.value)
    assert str(path) in msg and "allocation.w_mz = 0.1" in msg and "priority rule" in msg
    assert not (tmp_path / "out" / RESULTS_LOG).exists()


def test_a_case_that_raises_is_recorded_and_fails_the_sweep(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    import tvhil.lab.sweep.engine

    real = tvhil.lab.sweep.engine.simulate_case

    def flaky(ctx: Any, params: Any, seed: int, *rest: Any) -> dict[str, Any]:
        if params["mu"] == 0.5:
            raise FloatingPointError("boom")
        return real(ctx, params, seed, *rest)

    monkeypatch.setattr(tvhil.lab.sweep.engine, "simulate_case", flaky)
    path = _write(tmp_path, '[sweep]\nduration_s = 2.0\n[axes]\nmaneuver = "step-steer"\nmu = [1.0, 0.5]\n')
    rc = main(["sweep", str(path), "--out", str(tmp_path / "out"), "--jobs", "1", "--no-plots"])
    cap = capsys.readouterr()
    assert rc == 1 and "1 case raised an error" in cap.err and "FloatingPointError: boom" in cap.err
    table = (tmp_path / "out" / "results.csv").read_text()
    assert "FloatingPointError: boom" in table
    assert "FloatingPointError: boom" in (tmp_path / "out" / "report.md").read_text()


# ------------------------------------------------------------------------------------------------- passive runs
PASSIVE = """
[sweep]
seed = 11
draws = 3
duration_s = 1.5
compare_passive = true

[axes]
maneuver = ["sine-with-dwell"]
mu = [1.0, 0.5]
controller = ["lqr", "off"]

[noise]
yaw_rate_degps = 0.3
ay_mps2 = 0.15

[faults]
dropout = 0.05
"""


def test_the_passive_run_is_the_same_without_the_cars_sensors() -> None:
    """The passive comparison run leaves out the car's sensor errors: the equal split reads only T_sum, which
    they pass through, so its peak sideslip is bit for bit that of the run with them (any sensor seed)."""
    from tvhil.lab.batch import simulate
    from tvhil.lab.evaluate import peak_sideslip_deg
    from sim.scenario import Scenario
    from tvhil.lab.sweep.engine import CONTROL_DT_S, passive_peak_sideslip_deg
    from tvhil.control.base import EqualSplit

    spec = parse_spec({**_toml(PASSIVE), "axes": {"maneuver": "sine-with-dwell", "mu": 0.5}}, "<passive>")
    ctx = build_context(spec)
    assert ctx.vehicle.sensors is not None and not ctx.vehicle.sensors.is_ideal
    sc = Scenario.from_options(ctx.vehicle, "sine-with-dwell", 80.0, mu="0.5", duration_s=1.5)
    got = passive_peak_sideslip_deg(ctx.vehicle, sc)
    for seed in (1, 12345):
        tr = simulate(ctx.vehicle, sc.maneuver, sc.speed_mps, EqualSplit(ctx.vehicle), mu=sc.mu, grade=sc.grade,
                      wind=sc.wind, control_dt_s=CONTROL_DT_S, sensor_seed=seed).trace
        assert peak_sideslip_deg(tr) == got


def test_cases_sharing_a_passive_run_give_what_each_gives_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    """With compare_passive the backends hand out cases that share a passive run (same car, maneuver, road,
    duration) together and make that run once per group: every record is the one the case gives run alone."""
    import tvhil.lab.sweep.engine
    from tvhil.lab.sweep.engine import MAX_GROUP, passive_key, run_group, run_task, task_groups, tasks_for

    spec = parse_spec(_toml(PASSIVE), "<passive>")
    ctx = build_context(spec)
    tasks = tasks_for(spec.cases(ctx.fingerprint))
    assert len(tasks) == 12  # 2 roads x 2 controllers x 3 draws
    groups = task_groups(tasks, ctx, workers=1)
    assert sorted(t.case_id for g in groups for t in g) == sorted(t.case_id for t in tasks)
    assert all(1 < len(g) <= MAX_GROUP and len({passive_key(t.params) for t in g}) == 1 for g in groups)
    assert [[t.case_id for t in g] for g in task_groups(tasks, ctx, workers=2)] == [[t.case_id] for t in tasks]
    calls: list[int] = []
    real = tvhil.lab.sweep.engine.passive_peak_sideslip_deg

    def counted(*a: Any) -> float:
        calls.append(1)
        return real(*a)

    monkeypatch.setattr(tvhil.lab.sweep.engine, "passive_peak_sideslip_deg", counted)
    grouped = {r["case_id"]: r for g in groups for r in run_group(ctx, g)}
    assert len(calls) == sum(any(t.params["controller"] != "off" for t in g) for g in groups) < 6
    alone = {t.case_id: run_task(ctx, t) for t in tasks}
    for cid, rec in alone.items():
        assert json.dumps(grouped[cid]["kpis"], sort_keys=True) == json.dumps(rec["kpis"], sort_keys=True)
        assert "passive.peak_sideslip_deg" in rec["kpis"]


def test_a_corrupt_results_log_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A results.jsonl that is a folder was an IsADirectoryError traceback (also with --fresh); one with a line
    that is not UTF-8 a UnicodeDecodeError. Now: one error line for the folder; the bad line is ignored like a torn
    one, and a note says so."""
    spec = _write(tmp_path, "[sweep]\nname = 't'\nduration_s = 0.5\n[axes]\nmaneuver = ['step-steer']\n")
    out = tmp_path / "out"
    (out / "results.jsonl").mkdir(parents=True)
    for fresh in ([], ["--fresh"]):
        assert main(["sweep", str(spec), "--out", str(out), "--no-plots", "--jobs", "1", *fresh]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"tvhil: error: {out / 'results.jsonl'}: is a folder, not the sweep's results log (remove it, "
                       "or use another --out)"]
    (out / "results.jsonl").rmdir()
    (out / "results.jsonl").write_bytes(b'{"case_id": "\xff\xfe"}\n')
    assert main(["sweep", str(spec), "--out", str(out), "--no-plots", "--jobs", "1"]) == 0
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and "1 case" in captured.out
    assert "1 line(s) that are not a result record (torn, not UTF-8 or not JSON) were ignored" in captured.out


def test_a_gate_where_on_a_boolean_axis_is_accepted_and_applies(tmp_path: Path) -> None:
    """A boolean controller key is a legitimate axis: ``where`` may pick true or false (True == 1 in Python, so the
    check compares booleans with booleans only: a number 1 does not stand for true)."""
    spec = load_spec(_write(tmp_path, "[axes]\n\"estimation.friction\" = [true, false]\n[[gate]]\n"
                                      "check = 'peak_sideslip_deg < 5'\nwhere = { \"estimation.friction\" = true }\n"))
    gate = spec.gates[-1]
    assert gate.applies({"maneuver": "step-steer", "estimation.friction": True})
    assert not gate.applies({"maneuver": "step-steer", "estimation.friction": False})
    with pytest.raises(ConfigError, match="is not one of the axis' values"):
        load_spec(_write(tmp_path, "[axes]\n\"estimation.friction\" = [true, false]\n[[gate]]\n"
                                   "check = 'peak_sideslip_deg < 5'\nwhere = { \"estimation.friction\" = 1 }\n"))
