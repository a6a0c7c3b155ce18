"""``tvhil bench``'s summary (tvhil/lab/bench/summary.py) and run structure: rows and pass/fail from given figures, the
``--quick`` section list, the summary printed first. Structural only: no figure of this machine is asserted."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tvhil.lab.bench import summary as bench_summary
from tvhil.lab.bench.summary import QUICK_SECTIONS, REFERENCE_US, ROWS, format_summary, summary_rows
from tvhil.cli import main
from tvhil.commands import bench


def _case(misses: float, bare_scaled: float, p99_us: float, pp_p99_us: float) -> dict[str, Any]:
    return {"loop_misses": misses, "bare_late_scaled": bare_scaled, "loop_misses_over_floor": misses - bare_scaled,
            "round_trip_p99_us": p99_us, "transport_round_trip": {"p99_us": pp_p99_us}}


def _figures(good: bool) -> dict[str, Any]:
    """Section figures as the JSON holds them: every target met (``good``) or every target missed."""
    f = 1.0 if good else 10.0
    return {
        "realtime": {
            "normal": {"loop_100hz": _case(3 if good else 9, 4.0, 2000.0 * f, 300.0),
                       "loop_1khz": _case(10 if good else 50, 10.0, 500.0 * f, 250.0)},
            "sched_fifo": {"loop_100hz": _case(0, 0.0, 900.0 * f, 200.0),
                           "loop_1khz": _case(1 if good else 2, 1.5, 700.0 * f, 150.0)},
        },
        "link": {"two_processes_udp_multicast": {"x_realtime_best": 40.0 / f}, "python_reference_us": 20.0},
        "controller": {"controller": {"step_p99_us": 100.0 * f}, "python_reference_us": 20.0},
        "mpc": {"maneuvers": {"N20": {"controller_step_p99_us": 500.0 * f}}, "python_reference_us": 20.0},
        "sweep": {"local_cases_per_s_per_core": 4.0, "ray_cases_per_s_per_core": 4.0 * (0.9 if good else 0.8),
                  "python_reference_us": 20.0},
        "plant": {"plant_alone_x_realtime": 500.0 / f, "python_reference_us": 20.0},
        "replay": {"startup_included_ratio": 1.25 * f, "startup_included_replay_wall_s": 0.75 * f,
                   "startup_included_bare_wall_s": 0.6, "python_reference_us": 20.0},
    }


def test_summary_rows_have_stable_keys_and_pass_when_every_target_is_met() -> None:
    rows = summary_rows(_figures(good=True))
    keys = [f"realtime_{r}_{p}_{w}" for p in ("normal", "sched_fifo") for r in ("100hz", "1khz")
            for w in ("misses", "round_trip_p99")]
    keys += ["lockstep_two_processes", "lqr_step_p99", "mpc_step_p99", "sweep_cases_per_s_per_core",
             "sweep_ray_over_local", "plant_alone", "replay_startup_included"]
    assert sorted(rows) == sorted(keys) and len(ROWS) == len(keys)
    for key, r in rows.items():
        assert set(r) >= {"label", "figure", "unit", "baseline", "baseline_what", "normalised", "target", "pass",
                          "source"}
        assert r["pass"] is True, key
        assert r["figure"] is not None and r["baseline"] is not None, key
    # the misses row: the loop's misses beside the bare process's late wake-ups, the target on their difference
    m = rows["realtime_1khz_normal_misses"]
    assert (m["figure"], m["baseline"], m["loop_misses_over_floor"], m["target"]) == (10, 10.0, 0.0, "<= baseline")
    rt = rows["realtime_100hz_normal_round_trip_p99"]
    assert (rt["figure"], rt["baseline"], rt["target"]) == (2000.0, 300.0, "<= 10000")
    # CPU-bound rows: the interpreter reference beside them, the figure scaled to a REFERENCE_US reference
    lqr = rows["lqr_step_p99"]
    assert lqr["baseline"] == 20.0 and lqr["normalised"] == pytest.approx(100.0 * REFERENCE_US / 20.0)
    assert rows["plant_alone"]["normalised"] == pytest.approx(500.0 * 20.0 / REFERENCE_US)
    ray = rows["sweep_ray_over_local"]
    assert ray["figure"] == pytest.approx(0.9) and ray["baseline"] == 4.0 and ray["target"] == ">= 0.85"
    # the replay row: the ratio to the bare python-can + cantools process, that process's wall time beside it
    rp = rows["replay_startup_included"]
    assert (rp["figure"], rp["baseline"], rp["target"], rp["normalised"]) == (1.25, 0.6, "<= 1.5", None)


def test_summary_rows_fail_each_missed_target_and_say_na_for_missing_figures() -> None:
    rows = summary_rows(_figures(good=False))
    passed = {k for k, r in rows.items() if r["pass"]}
    # the FIFO 100 Hz case has no misses and p99 900 us x 10 = 9 ms, still within 10 ms; the sweep's local pool too
    assert passed == {"realtime_100hz_sched_fifo_misses", "realtime_100hz_sched_fifo_round_trip_p99",
                      "sweep_cases_per_s_per_core"}
    assert rows["realtime_1khz_sched_fifo_misses"]["loop_misses_over_floor"] == pytest.approx(0.5)
    figs = _figures(good=True)
    del figs["sweep"]["ray_cases_per_s_per_core"]  # Ray not installed
    figs["realtime"] = {"skipped": "needs root for unshare --net"}
    figs["plant"]["plant_alone_x_realtime"] = float("nan")
    rows = summary_rows(figs)
    assert rows["sweep_ray_over_local"]["pass"] is None and rows["plant_alone"]["pass"] is None
    assert all(r["pass"] is None and r["figure"] is None for k, r in rows.items() if k.startswith("realtime_"))
    assert rows["lqr_step_p99"]["pass"] is True
    lines = format_summary(rows)
    assert lines[-1].startswith("  5 pass, 0 fail, 10 not measured")
    assert sum(line.endswith(" n/a") for line in lines) == 10 and sum(line.endswith(" PASS") for line in lines) == 5
    figs["replay"] = {"skipped": "the RAV4 sample is not at ..."}
    assert summary_rows(figs)["replay_startup_included"]["pass"] is None


def test_quick_runs_the_summarys_sections_and_prints_the_summary_first(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    # every row's figure comes from a section --quick runs
    assert {r.path.split(".", 1)[0] for r in ROWS} == set(QUICK_SECTIONS)
    assert bench.section_names(None, quick=True) == list(QUICK_SECTIONS)
    assert bench.section_names(None, quick=False) == list(bench.SECTIONS)
    assert bench.section_names("codec", quick=True) == ["codec"]
    figures = _figures(good=True)
    calls: list[tuple[str, bool]] = []

    def fake(name: str) -> Any:
        def run(quick: bool) -> dict[str, Any]:
            calls.append((name, quick))
            return json.loads(json.dumps(figures.get(name, {"figure": 1.0})))
        return run

    monkeypatch.setattr(bench, "SECTIONS", {name: fake(name) for name in bench.SECTIONS})
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--json", str(out)]) == 0
    assert calls == [(name, True) for name in QUICK_SECTIONS]
    text = capsys.readouterr().out
    assert text.index("== machine") < text.index("== summary") < text.index("== plant")
    assert "15 pass, 0 fail, 0 not measured" in text
    data = json.loads(out.read_text())
    assert list(data)[:3] == ["machine", "run", "summary"] and data["run"]["sections"] == list(QUICK_SECTIONS)
    assert data["summary"]["lqr_step_p99"]["pass"] is True
    assert data["controller"]["python_reference_us"] > 0  # measured by the run, right before the section


def test_bench_json_into_a_missing_directory_is_a_usage_error_before_any_section_runs(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(bench, "SECTIONS", {"plant": lambda q: pytest.fail("ran")})
    assert main(["bench", "--only", "plant", "--json", str(tmp_path / "nope" / "b.json")]) == 2
    err = capsys.readouterr().err
    assert "tvhil: error: --json" in err and "Traceback" not in err
    assert bench_summary.QUICK_SECTIONS  # (module imported as the command uses it)
