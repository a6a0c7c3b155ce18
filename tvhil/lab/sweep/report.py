"""A finished sweep's outputs: gate results, results tables (CSV, Parquet) and report.md with pass rates, worst
cases, sensitivities and plots. Design notes: docs/design/lab.md."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from tvhil.lab.sweep.spec import AXES, KPIS, CaseSpec, Gate, SweepSpec, kpi_applies

if TYPE_CHECKING:
    from tvhil.lab.sweep.engine import SweepOutcome

#: worst cases listed per KPI in the report
WORST_N = 5
#: at most this many KPI plots
MAX_PLOTS = 24
GATES_COLUMN = "gates_pass"


def gate_results(gates: Sequence[Gate], params: dict[str, Any], kpis: dict[str, Any],
                 error: str | None) -> tuple[bool | None, list[str]]:
    """(all applicable gates pass, the failing gates' texts with the value); None when no gate applies. A case
    that raised fails."""
    if error is not None:
        return False, [f"error: {error}"]
    applicable = [g for g in gates if g.applies(params)]
    if not applicable:
        return None, []
    failed = [f"{g.label}: {g.kpi} = {_fmt(kpis.get(g.kpi))}" for g in applicable if not g.passes(kpis.get(g.kpi))]
    return not failed, failed


def table(spec: SweepSpec, cases: Sequence[CaseSpec], records: dict[str, dict[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    """The results table in spec order: one row per case with its parameters, collected KPIs and gate result."""
    cols = ["index", "case_id", "draw", "seed"] + spec.param_columns + list(spec.kpis) + [GATES_COLUMN, "failed_gates", "error"]
    rows: list[list[Any]] = []
    for c in cases:
        rec = records[c.case_id]
        kp = rec.get("kpis") or {}
        ok, failed = gate_results(spec.gates, c.params, kp, rec.get("error"))
        row: list[Any] = [c.index, c.case_id, c.draw, c.seed]
        row += [c.params.get(k) for k in spec.param_columns]
        row += [kp.get(k) if _applies(k, c.params) else None for k in spec.kpis]
        row += [ok, "; ".join(failed) if failed else None, rec.get("error")]
        rows.append(row)
    return cols, rows


def _applies(kpi: str, params: dict[str, Any]) -> bool:
    m = KPIS[kpi].maneuver
    return m is None or m == params["maneuver"]


def write_csv(path: Path, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """CSV with a header; empty cells for missing values, floats in repr precision (lossless)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(columns)
        for r in rows:
            w.writerow(["" if v is None else v for v in r])


def write_parquet(path: Path, columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> bool:
    """Parquet with one typed column per table column (bool, int64, float64 or string); False without pyarrow."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    arrays = {}
    for j, name in enumerate(columns):
        vals = [r[j] for r in rows]
        present = [v for v in vals if v is not None]
        if present and all(isinstance(v, bool) for v in present):
            typ = pa.bool_()
        elif present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
            typ = pa.int64()
        elif present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            typ = pa.float64()
            vals = [None if v is None else float(v) for v in vals]
        else:
            typ = pa.string()
            vals = [None if v is None else str(v) for v in vals]
        try:
            arrays[name] = pa.array(vals, type=typ)
        except (OverflowError, pa.ArrowException):
            arrays[name] = pa.array([None if v is None else str(v) for v in vals], type=pa.string())
    pq.write_table(pa.table(arrays), path)
    return True


# ------------------------------------------------------------------------------------------------- statistics
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _num(v: Any) -> float | None:
    """A finite number for statistics (true/false as 1/0); None for missing or NaN."""
    if v is None:
        return None
    if isinstance(v, bool):
        return 1.0 if v else 0.0
    if isinstance(v, (int, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    return None


def _worse(spec: SweepSpec, kpi: str) -> str | None:
    """Which direction is worse for ``kpi``: a gate on it decides, else its :class:`KpiInfo`."""
    for g in spec.gates:
        if g.kpi == kpi:
            if isinstance(g.value, bool):
                return "low" if (g.op == "==") == g.value else "high"
            if g.op in ("<", "<="):
                return "high"
            if g.op in (">", ">="):
                return "low"
    if kpi == GATES_COLUMN:
        return "low"
    return KPIS[kpi].worse


def maneuver_groups(spec: SweepSpec) -> list[str | None]:
    """The maneuvers the report splits KPIs by (their KPIs mean different things): the maneuver axis' values, or
    [None] (no split) when one maneuver is swept."""
    ax = spec.axis("maneuver")
    return [str(v) for v in ax.values] if ax is not None and len(ax.values) > 1 else [None]


def sensitivity(spec: SweepSpec, cases: Sequence[CaseSpec], values: Sequence[Any],
                maneuver: str | None = None) -> list[dict[str, Any]]:
    """Main effects of every swept axis (with more than one value) on one KPI column ``values`` (one per case),
    over the cases of ``maneuver`` (None: all): per axis, the mean per value, the slope per axis unit (numeric
    axes) and the effect over the range."""
    if maneuver is not None:
        pairs = [(c, v) for c, v in zip(cases, values) if c.params["maneuver"] == maneuver]
        cases = [c for c, _ in pairs]
        values = [v for _, v in pairs]
    out: list[dict[str, Any]] = []
    for ax in spec.axes:
        if len(ax.values) < 2 or (maneuver is not None and ax.name == "maneuver"):
            continue
        means: list[tuple[Any, float | None, int]] = []
        xs: list[float] = []
        ys: list[float] = []
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in ax.values)
        for av in ax.values:
            sel = [_num(y) for c, y in zip(cases, values) if c.params.get(ax.name) == av]
            good = [y for y in sel if y is not None]
            means.append((av, float(np.mean(good)) if good else None, len(good)))
            if numeric:
                xs += [float(av)] * len(good)
                ys += good
        slope: float | None = None
        effect: float | None = None
        if numeric and len(set(xs)) >= 2:
            slope = float(np.polyfit(np.asarray(xs), np.asarray(ys), 1)[0])
            effect = slope * (max(float(v) for v in ax.values) - min(float(v) for v in ax.values))
        else:
            ms = [m for _, m, _ in means if m is not None]
            effect = (max(ms) - min(ms)) if len(ms) >= 2 else None
        out.append({"axis": ax.name, "means": means, "slope": slope, "effect": effect, "numeric": numeric})
    out.sort(key=lambda d: -abs(d["effect"]) if d["effect"] is not None else 0.0)
    return out


def _varying(spec: SweepSpec) -> list[str]:
    names = [a.name for a in spec.axes if len(a.values) > 1]
    return names + (["draw"] if spec.draws > 1 else [])


def case_label(spec: SweepSpec, c: CaseSpec) -> str:
    """The case's swept parameters (and draw) as ``name=value, ...``."""
    parts = [f"{k}={_fmt(c.params.get(k)) if k != 'draw' else c.draw}" for k in _varying(spec)]
    return ", ".join(parts) if parts else "(single case)"


# ------------------------------------------------------------------------------------------------- plots
def _plots(spec: SweepSpec, cases: Sequence[CaseSpec], columns: dict[str, list[Any]], plot_dir: Path) -> tuple[list[Path], str | None]:
    """One PNG per KPI: mean (and min..max) per value of every swept axis. (files, note when skipped)."""
    groups = maneuver_groups(spec)
    axes = [a for a in spec.axes if len(a.values) > 1 and not (groups != [None] and a.name == "maneuver")]
    if not axes:
        return [], "no plots: no axis other than the maneuver has more than one value"
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return [], "plots skipped: matplotlib is not installed (pip install matplotlib)"
    plot_dir.mkdir(exist_ok=True)
    files: list[Path] = []
    names = [k for k in columns if k == GATES_COLUMN or (k in KPIS)][:MAX_PLOTS]
    for kpi in names:
        vals = columns[kpi]
        if not any(_num(v) is not None for v in vals):
            continue
        n = len(axes)
        ncol = min(3, n)
        nrow = (n + ncol - 1) // ncol
        fig, grid = plt.subplots(nrow, ncol, figsize=(4.0 * ncol, 3.0 * nrow), squeeze=False)
        unit = "" if kpi == GATES_COLUMN else KPIS[kpi].unit
        ylabel = "pass fraction" if kpi == GATES_COLUMN or (kpi in KPIS and KPIS[kpi].kind == "bool") else unit
        for i, ax in enumerate(axes):
            pl = grid[i // ncol][i % ncol]
            numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in ax.values)
            drawn = False
            for gi, man in enumerate(groups):
                xs, mean, lo, hi = [], [], [], []
                for j, av in enumerate(ax.values):
                    good = [y for y in (_num(v) for c, v in zip(cases, vals)
                                        if c.params.get(ax.name) == av and (man is None or c.params["maneuver"] == man))
                            if y is not None]
                    if not good:
                        continue
                    xs.append(float(av) if numeric else j + 0.08 * (gi - (len(groups) - 1) / 2))
                    mean.append(float(np.mean(good)))
                    lo.append(float(np.min(good)))
                    hi.append(float(np.max(good)))
                if not xs:
                    continue
                m = np.asarray(mean)
                # clipped at 0: the mean of equal values can exceed their max by one ulp
                yerr = [np.maximum(m - np.asarray(lo), 0.0), np.maximum(np.asarray(hi) - m, 0.0)]
                pl.errorbar(xs, m, yerr=yerr, fmt="o-" if numeric else "o",
                            capsize=3, label=man)
                drawn = True
            if not drawn:
                pl.set_visible(False)
                continue
            if groups != [None] and i == 0:
                pl.legend(fontsize=7)
            if not numeric:
                pl.set_xticks(range(len(ax.values)))
                pl.set_xticklabels([str(v) for v in ax.values], rotation=20, fontsize=7)
            unit_x = AXES[ax.name].unit if ax.name in AXES else ""
            pl.set_xlabel(f"{ax.name}" + (f" [{unit_x}]" if unit_x and unit_x != "x" else (" (factor)" if unit_x == "x" else "")))
            pl.set_ylabel(ylabel)
            pl.grid(True, alpha=0.3)
        for k in range(n, nrow * ncol):
            grid[k // ncol][k % ncol].set_visible(False)
        fig.suptitle(f"{kpi}: mean and min..max per axis value ({spec.name})", fontsize=10)
        fig.tight_layout()
        path = plot_dir / f"{kpi.replace('.', '_')}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        files.append(path)
    return files, None


# ------------------------------------------------------------------------------------------------- report
def write_outputs(outcome: "SweepOutcome", plots: bool = True) -> None:
    """Evaluate the gates (into ``outcome.failures`` / ``errors``) and write results.csv, results.parquet (with
    pyarrow), report.md and plots/*.png into ``outcome.out_dir``."""
    spec = outcome.spec
    cases = outcome.cases
    out = outcome.out_dir
    cols, rows = table(spec, cases, outcome.records)
    csv_path = out / "results.csv"
    write_csv(csv_path, cols, rows)
    outcome.files.append(csv_path)
    pq_path = out / "results.parquet"
    if write_parquet(pq_path, cols, rows):
        outcome.files.append(pq_path)
    else:
        outcome.notes.append("results.parquet skipped: pyarrow is not installed")
    ic = {c: i for i, c in enumerate(cols)}
    gated = 0
    for c, r in zip(cases, rows):
        ok = r[ic[GATES_COLUMN]]
        if r[ic["error"]] is not None:
            outcome.errors.append(c)
        if ok is not None:
            gated += 1
            if not ok:
                outcome.failures.append((c, str(r[ic["failed_gates"]]).split("; ")))
    outcome.gated = gated
    columns = {k: [r[ic[k]] for r in rows] for k in list(spec.kpis) + ([GATES_COLUMN] if spec.gates else [])}
    plot_files: list[Path] = []
    note: str | None = "plots skipped (--no-plots)"
    if plots:
        plot_files, note = _plots(spec, cases, columns, out / "plots")
    if note:
        outcome.notes.append(note)
    outcome.files += plot_files
    rep = out / "report.md"
    rep.write_text(_report(outcome, columns, plot_files), encoding="utf-8")
    outcome.files.append(rep)


def _report(o: "SweepOutcome", columns: dict[str, list[Any]], plot_files: list[Path]) -> str:
    spec = o.spec
    cases = o.cases
    L: list[str] = []
    s = o.stats
    L.append(f"# Sweep `{spec.name}`\n")
    rate = o.cases_per_s
    speed = (f"{rate:.2f} cases/s, {rate / max(s.workers, 1):.2f} per core ({s.workers} {s.backend} workers)"
             if math.isfinite(rate) else "nothing new to run")
    L.append(f"- spec: `{spec.source}`; seed {spec.seed}; {len(cases)} cases = {spec.grid_size} grid points x "
             f"{spec.draws} draw{'s' if spec.draws != 1 else ''}")
    L.append(f"- this run: {o.n_run} cases run, {o.n_resumed} resumed from `results.jsonl`; {speed}")
    L.append(f"- maneuver duration: {f'{spec.duration_s:g} s' if spec.duration_s else 'each maneuver its own'}; "
             f"controller given the {'varied' if spec.controller_knows_vehicle else 'base'} vehicle; "
             f"noise draws {'shared by every grid point (common random numbers)' if spec.common_random_numbers else 'independent per case'}")
    nz = {k: v for k, v in vars(spec.noise).items() if v}
    L.append(f"- sensor noise (1 sigma per cycle): {', '.join(f'{k} {v:g}' for k, v in nz.items()) if nz else 'none'}")
    f = spec.faults
    drop_ax = spec.axis("dropout")
    if f.dropout or drop_ax:
        L.append(f"- input dropouts: {'axis' if drop_ax else f'{f.dropout:g} of cycles'}, bursts of {f.burst_cycles} "
                 f"cycle(s), mode {f.mode}" + (f" (hold {f.hold_cycles})" if f.mode == "hold" else "")
                 + (f", window {f.start_s:g}..{f.end_s:g} s" if f.start_s or math.isfinite(f.end_s) else ""))
    else:
        L.append("- input dropouts: none")
    L.append("\n| axis | values |\n|---|---|")
    for a in spec.axes:
        L.append(f"| {a.name} | {', '.join(_fmt(v) for v in a.values)} |")
    # gates
    L.append("\n## Gates\n")
    if not spec.gates:
        L.append("No gates in the spec.")
    else:
        npass = o.gated - len(o.failures)
        pct = 100.0 * npass / o.gated if o.gated else math.nan
        L.append(f"**{npass} of {o.gated} gated cases pass ({pct:.1f} %)**; "
                 f"{'PASS' if not o.failures else 'FAIL'}.\n")
        L.append("| gate | cases | pass | fail | pass rate |\n|---|---|---|---|---|")
        for g in spec.gates:
            n = p = 0
            for c in cases:
                if not g.applies(c.params):
                    continue
                n += 1
                rec = o.records[c.case_id]
                if rec.get("error") is None and g.passes((rec.get("kpis") or {}).get(g.kpi)):
                    p += 1
            L.append(f"| `{g.label}` | {n} | {p} | {n - p} | {100.0 * p / n if n else math.nan:.1f} % |")
        if o.failures:
            L.append(f"\nFailing cases (first {min(len(o.failures), 20)} of {len(o.failures)}):\n")
            for c, why in o.failures[:20]:
                L.append(f"- `{c.case_id}` #{c.index} ({case_label(spec, c)}): {'; '.join(why)}")
    if o.errors:
        L.append(f"\n## Errors\n\n{len(o.errors)} cases raised:\n")
        for c in o.errors[:20]:
            L.append(f"- `{c.case_id}` #{c.index} ({case_label(spec, c)}): {o.records[c.case_id].get('error')}")
    # statistics
    L.append("\n## KPI statistics\n\n| KPI | unit | cases | mean | std | min | max |\n|---|---|---|---|---|---|---|")
    for k in spec.kpis:
        good = [y for y in (_num(v) for v in columns[k]) if y is not None]
        unit = KPIS[k].unit + (" (fraction true)" if KPIS[k].kind == "bool" else "")
        if not good:
            L.append(f"| {k} | {unit} | 0 | - | - | - | - |")
            continue
        arr = np.asarray(good)
        L.append(f"| {k} | {unit} | {len(good)} | {arr.mean():.4g} | {arr.std():.4g} | {arr.min():.4g} | {arr.max():.4g} |")
    # worst cases
    L.append(f"\n## Worst cases per KPI (up to {WORST_N})\n")
    for k in spec.kpis:
        worse = _worse(spec, k)
        if worse is None:
            continue
        pairs = [(y, c) for c, v in zip(cases, columns[k]) if (y := _num(v)) is not None]
        if not pairs:
            continue
        if min(y for y, _ in pairs) == max(y for y, _ in pairs):
            L.append(f"- **{k}**: {_fmt(columns[k][pairs[0][1].index])} in every case")
            continue
        pairs.sort(key=lambda t: (-t[0] if worse == "high" else t[0], t[1].index))
        if KPIS[k].kind == "bool":
            pairs = [t for t in pairs if t[0] == (0.0 if worse == "low" else 1.0)]
        L.append(f"- **{k}** ({'highest' if worse == 'high' else 'lowest'}):")
        for y, c in pairs[:WORST_N]:
            v = columns[k][c.index]
            L.append(f"  - {_fmt(v)} {KPIS[k].unit if KPIS[k].kind != 'bool' else ''} `{c.case_id}` ({case_label(spec, c)})")
    # sensitivity
    L.append("\n## Sensitivity (main effects)\n")
    varying = [a for a in spec.axes if len(a.values) > 1]
    if not varying:
        L.append("No axis has more than one value.")
    else:
        L.append("Per KPI: mean over all other axes and draws for each axis value; slope per axis unit (numeric "
                 "axes, least squares over every case); effect = the KPI change over the axis range (categorical: "
                 "spread of the means). Axes sorted by |effect|.\n")
        keys = list(spec.kpis) + ([GATES_COLUMN] if spec.gates else [])
        groups = maneuver_groups(spec)
        if groups != [None]:
            L.append("KPIs are split by maneuver (a KPI means a different thing in each).\n")
        for k, man in ((k, m) for k in keys for m in groups):
            if man is not None and k != GATES_COLUMN and not kpi_applies(k, man):
                continue
            rows = sensitivity(spec, cases, columns[k], man)
            if not any(r["effect"] is not None for r in rows):
                continue
            unit = "pass fraction" if k == GATES_COLUMN else KPIS[k].unit
            title = f"{k} [{unit}]" + (f", {man}" if man is not None else "")
            L.append(f"### {title}\n\n| axis | mean per value | slope per unit | effect over range |\n|---|---|---|---|")
            for r in rows:
                means = ", ".join(f"{_fmt(v)}: {_fmt(m)}" for v, m, _ in r["means"][:10])
                if len(r["means"]) > 10:
                    means += ", ..."
                L.append(f"| {r['axis']} | {means} | {_fmt(r['slope'])} | {_fmt(r['effect'])} |")
            L.append("")
    # plots
    L.append("\n## Plots\n")
    if plot_files:
        for pth in plot_files:
            L.append(f"![{pth.stem}](plots/{pth.name})")
    for note in o.notes:
        if "plot" in note:
            L.append(f"_{note}_")
    L.append("\n## Files\n\n- `results.csv`: one row per case (spec order): parameters, KPIs, gate result"
             + ("\n- `results.parquet`: the same table, typed" if any(p.suffix == ".parquet" for p in o.files) else "")
             + "\n- `results.jsonl`: the resume log (every KPI of every finished case, in finishing order)\n")
    return "\n".join(L) + "\n"
