"""The summary `tvhil bench` prints first: one row per target, each figure beside its baseline from the same run.
Design notes: docs/design/lab.md."""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from typing import Any, Callable, Mapping

#: the interpreter reference time the normalised figures are scaled to, us (about a 4 GHz desktop core)
REFERENCE_US = 10.0

#: ``tvhil bench --quick`` runs these sections (the ones the summary's rows come from), with shorter runs
QUICK_SECTIONS = ("plant", "controller", "mpc", "link", "realtime", "replay", "sweep")

_OPS: dict[str, Callable[[float, float], bool]] = {"<=": operator.le, ">=": operator.ge}


@dataclass(frozen=True)
class Row:
    """One target: the figure at ``path`` in the results, compared with ``op`` to ``limit``."""

    key: str
    label: str
    path: str
    op: str
    limit: float
    unit: str
    #: "time" or "rate": how the figure scales with the interpreter reference; "" for figures that do not
    scales: str = ""
    #: where the target is checked on another figure than the one shown (the misses' difference to the floor)
    check_path: str = ""


def get_path(results: Mapping[str, Any], path: str) -> Any:
    node: Any = results
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _rows() -> list[Row]:
    rows: list[Row] = []
    for policy, pname in (("normal", "normal"), ("sched_fifo", "FIFO")):
        for rate, period_us, rname in (("100hz", 10_000.0, "100 Hz"), ("1khz", 1_000.0, "1 kHz")):
            base = f"realtime.{policy}.loop_{rate}"
            rows.append(Row(f"realtime_{rate}_{policy}_misses", f"real time {rname} {pname}: loop misses",
                            f"{base}.loop_misses", "<=", 0.0, "misses", check_path=f"{base}.loop_misses_over_floor"))
            rows.append(Row(f"realtime_{rate}_{policy}_round_trip_p99", f"real time {rname} {pname}: round trip p99",
                            f"{base}.round_trip_p99_us", "<=", period_us, "us"))
    rows += [
        Row("lockstep_two_processes", "lockstep two processes", "link.two_processes_udp_multicast.x_realtime_best",
            ">=", 20.0, "x real time", "rate"),
        Row("lqr_step_p99", "LQR controller step p99", "controller.controller.step_p99_us", "<=", 300.0, "us", "time"),
        Row("mpc_step_p99", "MPC whole step p99 (N = 20, maneuvers)", "mpc.maneuvers.N20.controller_step_p99_us",
            "<=", 1000.0, "us", "time"),
        Row("sweep_cases_per_s_per_core", "sweep, local pool", "sweep.local_cases_per_s_per_core", ">=", 3.0,
            "cases/s/core", "rate"),
        Row("sweep_ray_over_local", "sweep, Ray / local pool", "sweep.ray_cases_per_s_per_core", ">=", 0.85, "ratio"),
        Row("plant_alone", "plant alone", "plant.plant_alone_x_realtime", ">=", 100.0, "x real time", "rate"),
        Row("replay_startup_included", "replay RAV4 log / bare decode (start-up incl.)",
            "replay.startup_included_ratio", "<=", 1.5, "ratio"),
    ]
    return rows


ROWS = _rows()


def _baseline(row: Row, results: Mapping[str, Any]) -> tuple[float | None, str]:
    """The row's baseline from the same run, and what it is."""
    section = row.path.split(".", 1)[0]
    if row.key.endswith("_misses"):
        return _number(get_path(results, row.path.rsplit(".", 1)[0] + ".bare_late_scaled")), \
            "bare process's wake-ups > 1 period (scaled to the loop's periods)"
    if row.key.endswith("_round_trip_p99"):
        return _number(get_path(results, row.path.rsplit(".", 1)[0] + ".transport_round_trip.p99_us")), \
            "bare transport round trip p99, us"
    if row.key == "sweep_ray_over_local":
        return _number(get_path(results, "sweep.local_cases_per_s_per_core")), "local pool, cases/s/core"
    if row.key == "replay_startup_included":
        return _number(get_path(results, "replay.startup_included_bare_wall_s")), \
            "bare can.LogReader + cantools loop, wall s"
    return _number(get_path(results, f"{section}.python_reference_us")), "interpreter reference, us"  # right before


def summary_rows(results: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The summary of ``results`` (the sections' figures as in the JSON): per row key, ``label``, ``figure`` (None
    when missing), ``unit``, ``baseline`` and ``baseline_what``, ``normalised`` (CPU-bound rows), ``target`` (text),
    ``pass`` (True / False / None when the figure is missing) and ``source`` (the figure's key path)."""
    out: dict[str, dict[str, Any]] = {}
    for row in ROWS:
        figure = _number(get_path(results, row.path))
        baseline, what = _baseline(row, results)
        if row.key == "sweep_ray_over_local":  # the target is on the ratio to the local pool of the same run
            figure = figure / baseline if figure is not None and baseline else None
        normalised = None
        if figure is not None and baseline and row.scales:
            normalised = figure * (REFERENCE_US / baseline if row.scales == "time" else baseline / REFERENCE_US)
        checked = _number(get_path(results, row.check_path)) if row.check_path else figure
        out[row.key] = {
            "label": row.label, "figure": figure, "unit": row.unit, "baseline": baseline, "baseline_what": what,
            "normalised": normalised,
            "target": "<= baseline" if row.check_path else f"{row.op} {row.limit:g}",
            "pass": None if checked is None or figure is None else _OPS[row.op](checked, row.limit),
            "source": row.path,
        }
        if row.check_path:
            out[row.key][row.check_path.rsplit(".", 1)[-1]] = checked
    return out


#: a row's result as printed: pass, fail, or not measured (its figure is missing)
VERDICT = {True: "PASS", False: "FAIL", None: "n/a"}


def count_verdicts(rows: Mapping[str, Mapping[str, Any]]) -> tuple[int, int, int]:
    """(rows that pass, rows that fail, rows not measured)."""
    n_pass = sum(1 for r in rows.values() if r["pass"] is True)
    n_fail = sum(1 for r in rows.values() if r["pass"] is False)
    return n_pass, n_fail, len(rows) - n_pass - n_fail


def _cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def format_summary(rows: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Printable lines: a header, one line per row (figure, baseline, target, PASS / FAIL / n/a), a count."""
    lines = [f"  {'row':46s} {'figure':>10s} {'baseline':>10s} {'norm.':>8s}  {'target':>11s} {'unit':12s} result"]
    for r in rows.values():
        lines.append(f"  {r['label']:46s} {_cell(r['figure']):>10s} {_cell(r['baseline']):>10s} "
                     f"{_cell(r['normalised']):>8s}  {r['target']:>11s} {r['unit']:12s} {VERDICT[r['pass']]}")
    n_pass, n_fail, n_missing = count_verdicts(rows)
    lines.append(f"  {n_pass} pass, {n_fail} fail, {n_missing} not measured; baselines: "
                 "misses = bare process's late wake-ups, round trip = bare transport, CPU-bound = interpreter "
                 f"reference (norm. = scaled to a {REFERENCE_US:g} us reference), Ray = local pool, replay = bare "
                 "python-can + cantools process")
    return lines
