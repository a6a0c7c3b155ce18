"""The generated figures of docs/speed.md (tvhil/lab/bench/docs_page.py, ``tvhil bench --docs``): rendering a small
results dict (rows, pass/fail, markers, idempotence, the error on missing markers), the CLI options, and that the
page's blocks are the rendering of the JSON committed in docs/figures/ (nobody edits the figures by hand)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tvhil.cli import main
from tvhil.errors import TvhilError
from tvhil.lab.bench import docs_page
from tvhil.lab.bench.docs_page import BENCH, SOAK, extract_block, render_bench, render_soak, replace_block

REPO = Path(__file__).resolve().parents[1]
SPEED = REPO / "docs" / "speed.md"
FIGURES = REPO / "docs" / "figures"


def _results() -> dict[str, Any]:
    """A tiny bench JSON: the LQR row passes, the plant row fails, the sweep was not run."""
    return {
        "machine": {"cpu_count": 2, "cpu_model": "Test CPU", "python": "3.11.7", "platform": "Linux-test",
                    "load_average": [0.5, 0.25, 0.125], "python_reference_us": 20.0,
                    "python_reference": "sum(range(1000))"},
        "run": {"quick": True, "sections": ["plant", "controller"], "quick_sections": ["plant", "controller"],
                "wall_s": 12.4, "started_utc": "2026-12-24 10:00 UTC"},
        "plant": {"plant_alone_x_realtime": 50.0, "python_reference_us": 20.0, "wall_s": 1.5},
        "controller": {"controller": {"step_p50_us": 40.0, "step_p99_us": 120.0}, "python_reference_us": 20.0},
    }


PAGE = "# Speed\n\nHow to run it.\n\n" + BENCH[0] + "\nold figures\n" + BENCH[1] + "\n\nProse after.\n"


def _row(block: str, label: str) -> list[str]:
    line = next(x for x in block.splitlines() if x.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_render_bench_rows_pass_fail_and_run_facts() -> None:
    block = render_bench(_results())
    lqr = _row(block, "LQR controller step p99")
    assert lqr[1] == "120" and lqr[2] == "20" and lqr[-1] == "PASS"
    assert lqr[4] == "60"  # normalised to a 10 us reference: 120 x 10 / 20
    assert _row(block, "plant alone")[-1] == "FAIL"
    assert _row(block, "sweep, local pool")[-1] == "n/a"
    assert "`tvhil bench --quick`, started 2026-12-24 10:00 UTC" in block
    assert "2 x Test CPU, Python 3.11.7" in block
    assert "| controller | LQR step p50, us | 40 |" in block
    assert "1 pass, 1 fail, 13 not measured" in block


def test_replace_block_keeps_the_outside_and_is_idempotent() -> None:
    block = render_bench(_results())
    page = replace_block(PAGE, BENCH, block, "speed.md")
    head, tail = PAGE.split(BENCH[0])[0], PAGE.split(BENCH[1])[1]
    assert page.startswith(head + BENCH[0] + "\n") and page.endswith(BENCH[1] + tail)
    assert "old figures" not in page
    assert extract_block(page, BENCH, "speed.md") == block
    assert replace_block(page, BENCH, block, "speed.md") == page
    assert replace_block(page, BENCH, render_bench(_results()), "speed.md") == page  # rendering is deterministic


@pytest.mark.parametrize("page", ["# no markers\n", BENCH[0] + "\nonly the begin\n",
                                  BENCH[1] + "\n" + BENCH[0] + "\n", PAGE + BENCH[0] + "\n" + BENCH[1] + "\n"])
def test_missing_or_broken_markers_name_the_page(page: str) -> None:
    with pytest.raises(TvhilError, match=r"docs/x\.md: .*<!-- tvhil bench: begin -->"):
        replace_block(page, BENCH, "x", "docs/x.md")


def test_cli_from_json_writes_only_between_the_markers(tmp_path: Path) -> None:
    js, page = tmp_path / "bench.json", tmp_path / "speed.md"
    js.write_text(json.dumps(_results()))
    page.write_text(PAGE)
    assert main(["bench", "--from-json", str(js), "--docs", str(page)]) == 0
    assert page.read_text() == replace_block(PAGE, BENCH, render_bench(_results()), str(page))


def test_cli_errors_are_one_line_and_touch_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    js, page = tmp_path / "bench.json", tmp_path / "speed.md"
    js.write_text(json.dumps(_results()))
    page.write_text("# no markers\n")
    cases = [
        (["bench", "--from-json", str(js)], "--from-json needs --docs"),
        (["bench", "--from-json", str(js), "--docs", str(page), "--quick"], "--quick does not apply"),
        (["bench", "--from-json", str(tmp_path / "none.json"), "--docs", str(page)], "cannot read"),
        (["bench", "--from-json", str(page), "--docs", str(page)], "not JSON"),
        (["bench", "--from-json", str(js), "--docs", str(page)], "speed.md: no '<!-- tvhil bench: begin -->'"),
        (["bench", "--only", "plant", "--json", str(tmp_path / "b.json"), "--docs", str(page)],
         "speed.md: no '<!-- tvhil bench: begin -->'"),  # before the run
        (["bench", "--only", "plant", "--docs", str(page)], "--docs needs --json FILE"),  # the page's JSON is kept
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, (argv, err)
    assert page.read_text() == "# no markers\n"


@pytest.mark.parametrize("damage, message", [
    (lambda r: r.update(plant="garbage"), "'plant' is a str, not a table of figures"),
    (lambda r: r.pop("controller"), "no section 'controller' (listed in 'run.sections')"),
    (lambda r: r["run"].update(sections=[]), "'run.sections' = [] is not a list of section names"),
    (lambda r: r["run"].update(sections=[1, 2]), "'run.sections' = [1, 2] is not a list of section names"),
    (lambda r: r.update(machine=[1]), "'machine' is a list, not a table of figures"),
])
def test_from_json_refuses_a_json_that_is_not_a_bench_run(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          damage: Any, message: str) -> None:
    """A section that is a string, or missing, rewrote the page with n/a in silence: one line, the page untouched."""
    js, page = tmp_path / "bench.json", tmp_path / "speed.md"
    results = _results()
    damage(results)
    js.write_text(json.dumps(results))
    page.write_text(PAGE)
    assert main(["bench", "--from-json", str(js), "--docs", str(page)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"tvhil: error: {js}: not the JSON of") and message in err, err
    assert page.read_text() == PAGE


def test_the_page_keeps_its_line_endings_and_no_temporary_file(tmp_path: Path) -> None:
    js, page = tmp_path / "bench.json", tmp_path / "speed.md"
    js.write_text(json.dumps(_results()))
    crlf = PAGE.replace("\n", "\r\n")
    page.write_bytes(crlf.encode())
    assert main(["bench", "--from-json", str(js), "--docs", str(page)]) == 0
    text = page.read_bytes().decode()
    assert text.startswith(crlf.split(BENCH[0])[0]) and text.endswith(crlf.split(BENCH[1])[1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.json", "speed.md"]


def test_render_soak_without_and_with_a_result() -> None:
    assert "No soak.json has been committed yet" in render_soak(None)
    r = {"minutes": 60.0, "fifo": True, "trace_streamed": False, "started_utc": "2026-12-24 10:00 UTC",
         "cycles": 360000, "fallback_events": 4, "deadline_misses": 12, "bare_wakeups": 359000,
         "bare_late_over_period": 20, "loop_misses_over_floor": -8.0, "latency_us": {"p50_us": 1700.0,
         "p99_us": 3900.0, "max_us": 9000.0}, "rss_growth_mb": {"car": 0.2, "tvc": 0.1},
         "rss_peak_growth_mb": {"car": 0.3, "tvc": 0.1}, "rss_at_settle_mb": {"car": 165.0, "tvc": 62.0},
         "settle_s": 60.0, "pass": True}
    block = render_soak(r)
    assert "`sudo python tests/soak/soak.py --fifo`, started 2026-12-24 10:00 UTC" in block
    assert "| loop_misses_over_floor (target <= 0) | -8 |" in block and block.rstrip().endswith("| PASS |")
    page = replace_block(SOAK[0] + "\n" + SOAK[1] + "\n", SOAK, block, "p.md")
    assert replace_block(page, SOAK, render_soak(r), "p.md") == page


def test_speed_page_figures_are_the_rendering_of_the_committed_json() -> None:
    """docs/speed.md's generated blocks equal rendering docs/figures/bench.json (and soak.json, or none yet). On a
    difference, regenerate: ``tvhil bench --from-json docs/figures/bench.json --docs docs/speed.md``."""
    page = SPEED.read_text(encoding="utf-8")
    results = json.loads((FIGURES / "bench.json").read_text())
    docs_page.check_bench_results(results, "docs/figures/bench.json")
    assert extract_block(page, BENCH, str(SPEED)) == render_bench(results)
    soak = FIGURES / "soak.json"
    assert extract_block(page, SOAK, str(SPEED)) == render_soak(json.loads(soak.read_text()) if soak.exists() else None)


def test_a_full_run_has_every_figure_the_page_shows() -> None:
    """A section that renames a key would silently drop its row from the page: the committed JSON, when it is a
    full run, has every key figure the renderer asks for (a --quick run measures fewer cases)."""
    results = json.loads((FIGURES / "bench.json").read_text())
    if results["run"].get("quick"):
        pytest.skip("docs/figures/bench.json is a --quick run: it measures fewer cases than the page can show")
    assert docs_page.missing_figures(results) == []
