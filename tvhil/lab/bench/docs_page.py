"""The generated figures of the docs pages: ``tvhil bench --json`` and the soak's ``soak.json`` rendered as markdown
between two marker lines of a page (``tvhil bench --docs PAGE.md``, ``tests/soak/soak.py --docs PAGE.md``).

Rendering is pure (a results dict in, markdown out, nothing read from the machine or the clock), so rendering the
same JSON again gives the same bytes, and a test can check that a page's block is the rendering of the JSON
committed beside it (``docs/figures/``). The bench block holds the summary's rows, computed by
:func:`tvhil.lab.bench.summary.summary_rows` from the sections' figures, and the key figures of each section; only
the text between the markers is replaced, every byte outside them is kept.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Iterator, Mapping

from tvhil.errors import TvhilError
from tvhil.lab.bench.machine_probe import describe_realtime_settings
from tvhil.lab.bench.summary import REFERENCE_US, VERDICT, count_verdicts, get_path, summary_rows

#: the marker lines of the bench block and of the soak block
BENCH = ("<!-- tvhil bench: begin -->", "<!-- tvhil bench: end -->")
SOAK = ("<!-- tvhil soak: begin -->", "<!-- tvhil soak: end -->")

def _num(v: Any) -> str:
    """A figure as the page shows it: 4 significant digits, whole numbers as such, ``-`` when missing."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int) or (isinstance(v, float) and v.is_integer() and abs(v) < 1e6):
        return str(int(v))
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


# --- the page and its markers ---------------------------------------------------------------------------------


def read_page(path: Path) -> str:
    """The page's text, its line endings as they are; one error line when it cannot be read."""
    try:
        with path.open(encoding="utf-8", newline="") as f:
            return f.read()
    except OSError as exc:
        raise TvhilError(f"--docs {path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise TvhilError(f"--docs {path}: not UTF-8 text") from None


def _span(page: str, markers: tuple[str, str], name: str) -> tuple[int, int]:
    """Where the block's text starts (after the begin line) and ends (the end line's start)."""
    begin, end = markers
    lines = page.splitlines(keepends=True)
    starts, pos = [], 0
    found: dict[str, list[int]] = {begin: [], end: []}
    for line in lines:
        starts.append(pos)
        if line.strip() in found:
            found[line.strip()].append(len(starts) - 1)
        pos += len(line)
    b, e = found[begin], found[end]
    if len(b) != 1 or len(e) != 1 or e[0] < b[0]:
        what = "no" if not b or not e else "not exactly one pair of"
        raise TvhilError(f"{name}: {what} '{begin}' ... '{end}' lines to write the figures between")
    return starts[b[0]] + len(lines[b[0]]), starts[e[0]]


def replace_block(page: str, markers: tuple[str, str], block: str, name: str) -> str:
    """``page`` with the text between its two marker lines replaced by ``block`` (one line per marker, each on a
    line of its own; every byte outside them is kept). ``name`` (the page's path) is in the error when the markers
    are missing, repeated or out of order."""
    start, stop = _span(page, markers, name)
    head = page[:start] if page[:start].endswith("\n") else page[:start] + "\n"
    body = block.strip("\n")
    return head + (body + "\n" if body else "") + page[stop:]


def extract_block(page: str, markers: tuple[str, str], name: str) -> str:
    """The text between the page's two marker lines."""
    start, stop = _span(page, markers, name)
    return page[start:stop]


def _write(path: Path, markers: tuple[str, str], block: str) -> None:
    """The page with its block replaced, written to a file beside it and renamed over it: an interrupted or failed
    write leaves the page as it was."""
    text = replace_block(read_page(path), markers, block, str(path))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise TvhilError(f"--docs {path}: cannot write: {exc.strerror}") from None


def write_bench_block(path: Path, results: Mapping[str, Any]) -> None:
    """Render ``results`` (``tvhil bench --json``'s dict) into the page at ``path``, between the bench markers."""
    _write(path, BENCH, render_bench(results))


def write_soak_block(path: Path, result: Mapping[str, Any] | None) -> None:
    """Render ``result`` (``soak.json``'s dict; None: none yet) into the page at ``path``, between the soak markers."""
    _write(path, SOAK, render_soak(result))


def check_bench_results(results: Any, name: str) -> None:
    """One error line unless ``results`` looks like ``tvhil bench --json``'s output: a ``run`` whose ``sections`` is
    a non-empty list of names, each of them a table of figures in ``results`` (``machine`` and ``summary``, when
    there, tables too); a page rendered from anything else would be all n/a."""
    if not isinstance(results, Mapping) or not isinstance(results.get("run"), Mapping) \
            or not isinstance(results["run"].get("sections"), list):
        raise TvhilError(f"{name}: not the JSON of tvhil bench --json (no 'run.sections')")
    sections = results["run"]["sections"]
    if not sections or not all(isinstance(s, str) for s in sections):
        raise TvhilError(f"{name}: not the JSON of tvhil bench --json ('run.sections' = {sections!r} is not a "
                         "list of section names)")
    for key in (*sections, "machine", "summary"):
        if key not in results and key in ("machine", "summary"):
            continue
        if key not in results:
            raise TvhilError(f"{name}: not the JSON of a whole tvhil bench run: no section '{key}' (listed in "
                             "'run.sections')")
        if not isinstance(results[key], Mapping):
            raise TvhilError(f"{name}: not the JSON of tvhil bench --json: '{key}' is a "
                             f"{type(results[key]).__name__}, not a table of figures")


# --- the bench block ------------------------------------------------------------------------------------------


def bench_command(results: Mapping[str, Any]) -> str:
    """The command the results came from, as far as the JSON tells (``--quick``, ``--only``; not where its JSON
    went)."""
    run = results.get("run", {})
    sections = list(run.get("sections", []))
    cmd = "tvhil bench"
    if run.get("quick"):
        cmd += " --quick"
    if len(sections) == 1 and (not run.get("quick") or sections != list(run.get("quick_sections", []))):
        cmd += f" --only {sections[0]}"
    return cmd


def _machine_lines(results: Mapping[str, Any]) -> list[str]:
    run, m = results.get("run", {}), results.get("machine", {})
    when = run.get("started_utc") or "not recorded (the JSON predates tvhil bench recording it)"
    wall = run.get("wall_s")
    lines = [f"- Run: `{bench_command(results)}`, started {when}; {len(run.get('sections', []))} sections in "
             f"{_num(round(wall)) if isinstance(wall, (int, float)) else '-'} s."]
    if m:
        load = m.get("load_average")
        load_txt = " ".join(f"{x:.2f}" for x in load) if isinstance(load, list) else "-"
        lines.append(f"- Machine: {m.get('cpu_count', '?')} x {m.get('cpu_model', '?')}, Python {m.get('python', '?')}, "
                     f"{m.get('platform', '?')}; load average {load_txt} at the start; "
                     f"`{m.get('python_reference', 'sum(range(1000))')}` {_num(m.get('python_reference_us'))} us at the "
                     f"start (the interpreter reference; about {REFERENCE_US:g} us on a 4 GHz desktop core).")
        rt = m.get("realtime_settings")
        if isinstance(rt, dict):
            lines.append(f"- Kernel: {describe_realtime_settings(rt)}.")
    return lines


def _summary_table(results: Mapping[str, Any]) -> list[str]:
    rows = summary_rows(results)
    lines = ["| row | figure | baseline, same run | the baseline is | normalised | target | unit | result |",
             "|---|---:|---:|---|---:|---|---|---|"]
    for r in rows.values():
        lines.append(f"| {r['label']} | {_num(r['figure'])} | {_num(r['baseline'])} | {r['baseline_what']} | "
                     f"{_num(r['normalised'])} | {r['target']} | {r['unit']} | {VERDICT[r['pass']]} |")
    n_pass, n_fail, n_missing = count_verdicts(rows)
    lines += ["", f"{n_pass} pass, {n_fail} fail, {n_missing} not measured. Normalised: the "
              f"figure scaled to a {REFERENCE_US:g} us interpreter reference (CPU-bound rows only); pass/fail is on "
              "the figure as measured."]
    return lines


def _figures(section: str, d: Mapping[str, Any], missing: list[str] | None = None) -> Iterator[tuple[str, Any]]:
    """The key figures of one section: (label, value), in the page's order. A missing figure is left out of the page
    and, unless it is ``optional`` (present only in some runs: a skipped part, Ray), named in ``missing``."""

    def pick(*pairs: tuple[str, str], optional: bool = False) -> Iterator[tuple[str, Any]]:
        for path, label in pairs:
            v = get_path(d, path)
            if v is not None and not isinstance(v, Mapping):
                yield label, v
            elif not optional and missing is not None:
                missing.append(f"{section}.{path}")

    if section == "plant":
        yield from pick(("plant_alone_x_realtime", "plant alone, x real time (best)"),
                        ("plant_alone_x_realtime_median", "plant alone, x real time (median)"),
                        ("plant_step_us", "plant step, us"),
                        ("plant_one_call_per_step_us", "one kernel call per step, us a step"),
                        ("linear_tyre_plant_x_realtime", "linear-tyre plant, x real time"),
                        ("magic_formula_cost_over_linear", "Magic Formula cost / linear tyre"),
                        ("batch_x_realtime", "batch sine with dwell (1 kHz recording), x real time"),
                        ("first_call_s", "first call (compile or cache load), s"))
    elif section == "controller":
        yield from pick(("controller.step_p50_us", "LQR step p50, us"), ("controller.step_p99_us", "LQR step p99, us"),
                        ("controller.step_max_us", "LQR step max, us"),
                        ("allocation.osqp_allocate_p50_us", "allocation OSQP p50, us"),
                        ("allocation.exact_allocate_p50_us", "allocation exact 2-variable p50, us"),
                        ("allocation.osqp_allocate_p99_us", "allocation OSQP p99, us"),
                        ("allocation.exact_allocate_p99_us", "allocation exact 2-variable p99, us"),
                        ("allocation.max_torque_diff_nm", "allocation OSQP vs exact, max torque difference, N m"))
    elif section == "mpc":
        for stream in ("maneuvers", "stress"):
            horizons = sorted((k for k in d.get(stream, {}) if k.startswith("N") and k[1:].isdigit()),
                              key=lambda k: int(k[1:]))
            for n in horizons:
                p = f"{stream}.{n}"
                yield from pick((f"{p}.qp_update_solve_p50_us", f"{stream} N = {n[1:]}: QP update + solve p50, us"),
                                (f"{p}.qp_update_solve_p99_us", f"{stream} N = {n[1:]}: QP update + solve p99, us"),
                                (f"{p}.controller_step_p50_us", f"{stream} N = {n[1:]}: whole step p50, us"),
                                (f"{p}.controller_step_p99_us", f"{stream} N = {n[1:]}: whole step p99, us"),
                                (f"{p}.controller_step_best_p99_us", f"{stream} N = {n[1:]}: whole step p99, best run, us"),
                                (f"{p}.iterations_p99", f"{stream} N = {n[1:]}: iterations p99"),
                                (f"{p}.us_per_iteration", f"{stream} N = {n[1:]}: us per iteration"))
    elif section == "codec":
        for msg in ("VEH_IMU", "mean"):
            yield from pick((f"{msg}.encode_fast_us", f"{msg}: encode, us"),
                            (f"{msg}.encode_cantools_us", f"{msg}: encode through cantools, us"),
                            (f"{msg}.decode_fast_us", f"{msg}: decode, us"),
                            (f"{msg}.decode_cantools_us", f"{msg}: decode through cantools, us"))
    elif section == "link":
        for case, name in (("batch_no_bus", "batch, no bus"), ("in_process_virtual_bus", "one process"),
                           ("two_processes_udp_multicast", "two processes"),
                           ("two_processes_udp_multicast_sched_fifo", "two processes, SCHED_FIFO")):
            if get_path(d, f"{case}.skipped") is not None:
                yield from pick((f"{case}.skipped", f"lockstep {name}: skipped"))
                continue
            yield from pick((f"{case}.x_realtime_best", f"lockstep {name}, x real time (best)"),
                            (f"{case}.x_realtime_median", f"lockstep {name}, x real time (median)"))
        yield from pick(("two_processes_udp_multicast.round_trip_p50_us_median", "two processes: round trip p50, us"),
                        ("two_processes_udp_multicast.breakdown_us.cycle", "two processes: a cycle, us"))
    elif section == "realtime":
        for policy, pname in (("normal", "normal"), ("sched_fifo", "SCHED_FIFO")):
            for rate, rname in (("loop_100hz", "100 Hz"), ("loop_1khz", "1 kHz")):
                p = f"{policy}.{rate}"
                if get_path(d, p) is None:
                    yield from pick((f"{policy}.skipped", f"{pname}: skipped"), optional=get_path(d, policy) is None)
                    break
                cycles, misses = get_path(d, f"{p}.loop.cycles"), get_path(d, f"{p}.loop_misses")
                if cycles is not None and misses is not None:
                    yield f"{rname} {pname}: loop misses / cycles", f"{_num(misses)} / {_num(cycles)}"
                yield from pick((f"{p}.bare_late_scaled", f"{rname} {pname}: bare wake-ups > 1 period (scaled)"),
                                (f"{p}.loop_misses_over_floor", f"{rname} {pname}: loop_misses_over_floor"),
                                (f"{p}.loop.round_trip_p50_us", f"{rname} {pname}: round trip p50, us"),
                                (f"{p}.round_trip_p99_us", f"{rname} {pname}: round trip p99, us"),
                                (f"{p}.transport_round_trip.p99_us", f"{rname} {pname}: bare transport p99, us"))
                # a JSON from before the work-matched pair has none: not a missing figure
                yield from pick((f"{p}.work_matched_misses_scaled",
                                 f"{rname} {pname}: misses of a bare pair doing the loop's work (scaled)"),
                                (f"{p}.loop_misses_over_work_matched", f"{rname} {pname}: loop_misses_over_work_matched"),
                                optional=True)
    elif section == "telemetry":
        for mode in ("lockstep", "realtime"):
            for cfg, what in (("rerun_save", "Rerun saving an .rrd"), ("rerun_no_viewer", "Rerun, no viewer"),
                              ("rerun_headless_viewer", "Rerun streaming to a local relay")):
                yield from pick((f"{mode}.{cfg}.step_p99_vs_null_pct", f"{mode}: step p99 with {what} vs NullSink, %"))
            yield from pick((f"{mode}.null.step_p99_us", f"{mode}: step p99 with NullSink, us"))
        yield from pick(("scalars_call_25_signals_us", "one scalars call (25 signals), us"))
    elif section == "replay":
        yield from pick(("replay_wall_s", "replay of the RAV4 log, s"), ("replay_x_realtime", "replay, x real time"),
                        ("decode_ratio_mapped_over_cantools", "decoding / cantools alone"),
                        ("startup_included_ratio", "tvhil replay / bare loop, start-up included"),
                        ("startup_included_replay_wall_s", "tvhil replay, start-up included, s"),
                        ("startup_included_bare_wall_s", "bare python-can + cantools loop, s"),
                        ("startup_included_controller_off_ratio", "--controller off / bare loop"))
    elif section == "sweep":
        yield from pick(("cases", "cases"), ("local_cases_per_s_per_core", "local pool, cases/s/core"))
        yield from pick(("ray_cases_per_s_per_core", "Ray, cases/s/core"),
                        ("ray_results_identical", "Ray results identical to the pool's"), optional="ray" in d)
        yield from pick(("ray", "Ray"), optional=True)
    yield from pick(("skipped", "skipped"), optional=True)
    yield from pick(("python_reference_us", "interpreter reference before it, us"),
                    ("cpu_steal_pct", "CPU stolen meanwhile, %"), ("wall_s", "section wall time, s"))


def missing_figures(results: Mapping[str, Any]) -> list[str]:
    """The key figures the page asks for that ``results`` lacks (a section that renamed a key, a partial run):
    ``section.key.path`` each. A skipped section asks for nothing more."""
    missing: list[str] = []
    for section in results.get("run", {}).get("sections", []):
        d = results.get(section)
        if isinstance(d, Mapping) and "skipped" not in d:
            for _ in _figures(section, d, missing):
                pass
    return missing


def render_bench(results: Mapping[str, Any]) -> str:
    """The bench block: how the figures were made, the summary's rows, the key figures of each section."""
    lines = ["<!-- generated by tvhil bench --docs from a run's JSON: do not edit by hand -->", ""]
    lines += _machine_lines(results) + ["", "**Summary** (one row per target; `tvhil/lab/bench/summary.py`):", ""]
    lines += _summary_table(results)
    lines += ["", "**Key figures per section** (every figure: the JSON):", "",
              "| section | figure | value |", "|---|---|---:|"]
    for section in results.get("run", {}).get("sections", []):
        d = results.get(section)
        if isinstance(d, Mapping):
            for label, value in _figures(section, d):
                lines.append(f"| {section} | {label} | {_num(value)} |")
    return "\n".join(lines) + "\n"


# --- the soak block -------------------------------------------------------------------------------------------

SOAK_HOWTO = ("`sudo \"$(command -v python)\" tests/soak/soak.py --fifo --out DIR --docs docs/speed.md`, then "
              "`cp DIR/soak.json docs/figures/soak.json`")


def render_soak(result: Mapping[str, Any] | None) -> str:
    """The soak block: the figures of one ``soak.json``, or (None) that none has been committed yet."""
    lines = ["<!-- generated by tests/soak/soak.py --docs from a soak.json: do not edit by hand -->", ""]
    if result is None:
        return "\n".join(lines + [f"No soak.json has been committed yet. To produce one (an hour, as root): {SOAK_HOWTO}."]) + "\n"
    cmd = "sudo python tests/soak/soak.py" + (f" --minutes {_num(result.get('minutes'))}"
                                                 if result.get("minutes") != 60 else "")
    cmd += (" --fifo" if result.get("fifo") else "") + (" --trace" if result.get("trace_streamed") else "")
    m = result.get("machine", {})
    lines.append(f"- Run: `{cmd}`, started {result.get('started_utc') or 'not recorded'}"
                 + (f"; {m.get('cpu_count', '?')} x {m.get('cpu_model', '?')}, Python {m.get('python', '?')}"
                    if m else "") + ".")
    growth, peak = result.get("rss_growth_mb", {}), result.get("rss_peak_growth_mb", {})
    settle = result.get("rss_at_settle_mb", {})
    lat, wake = result.get("latency_us", {}), result.get("bare_wakeup_late_us", {})
    rows = [
        ("cycles at 100 Hz; inverter fallbacks", f"{_num(result.get('cycles'))}; {_num(result.get('fallback_events'))}"),
        (f"memory growth from {_num(result.get('settle_s'))} s to the end, car / controller, MB (highest sample)",
         f"{_num(growth.get('car'))} ({_num(peak.get('car'))}) / {_num(growth.get('tvc'))} ({_num(peak.get('tvc'))}), "
         f"from {_num(settle.get('car'))} / {_num(settle.get('tvc'))} MB"),
        ("deadline misses (commands later than one period)", _num(result.get("deadline_misses"))),
        ("bare process: wake-ups later than one period / wake-ups",
         f"{_num(result.get('bare_late_over_period'))} / {_num(result.get('bare_wakeups'))}"
         f" (late by p99 {_num(wake.get('p99_us'))}, max {_num(wake.get('max_us'))} us)"),
        ("loop_misses_over_floor (target <= 0)", _num(result.get("loop_misses_over_floor"))),
        ("round trip p50 / p99 / max, us (target p99 <= one period)",
         f"{_num(lat.get('p50_us'))} / {_num(lat.get('p99_us'))} / {_num(lat.get('max_us'))}"),
        ("CPU stolen by the hypervisor, mean / worst second, %",
         f"{_num(result.get('cpu_steal_pct_mean'))} / {_num(result.get('cpu_steal_pct_max_1s'))}"),
        ("result (growth < 10 MB, loop_misses_over_floor <= 0, round trip p99 within a period)",
         VERDICT.get(result.get("pass"), "n/a")),
    ]
    lines += ["", "| figure | measured |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
    return "\n".join(lines) + "\n"
