"""`tvhil eval`: the maneuver suite per controller, a KPI report, plots and recordings, and a gated exit status.
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from tvhil.config import bounds
from tvhil.commands.common import (
    CONTROLLERS,
    add_vehicle_option,
    at_least_one,
    friction,
    output_folder,
    speed_kph,
    vehicle_from,
)
from tvhil.errors import UsageError
from tvhil.strict_json import dumps, finite_or_none

#: FMVSS 126 is defined on a high-friction surface: runs on lower mu are reported, not gated
GATE_MIN_MU = 0.9
QUICK_MANEUVERS = ("step-steer", "sine-with-dwell")


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil eval``."""
    parser.add_argument("--quick", action="store_true", help="a short suite for CI: step steer and sine with dwell")
    parser.add_argument("--out", type=Path, default=Path("eval-report"), metavar="DIR",
                        help="output folder (default ./eval-report)")
    parser.add_argument("--controllers", default=None, metavar="LIST",
                        help=f"comma-separated controllers (default: every known one: {','.join(CONTROLLERS)})")
    parser.add_argument("--maneuvers", default=None, metavar="LIST", help="comma-separated maneuvers (default: the suite)")
    parser.add_argument("--mu", default=None, metavar="LIST",
                        help="comma-separated uniform friction values (default 1.0,0.5); split (LEFT/RIGHT) and "
                             "changing mu: `tvhil simulate --mu` or a sweep's mu axis")
    parser.add_argument("--controller-mu", type=friction, default=None, metavar="MU",
                        help="test option: every controller's prior friction (default: its configuration's; the "
                             "controllers estimate the road's online); labelled so in the report")
    parser.add_argument("--speed", type=speed_kph, default=80.0, metavar="KPH", help="speed, km/h (default 80)")
    parser.add_argument("--jobs", type=at_least_one, default=None, metavar="N", help="worker processes (default: CPU count)")
    parser.add_argument("--no-plots", dest="plots", action="store_false", help="skip the PNG per run")
    parser.add_argument("--no-recordings", dest="recordings", action="store_false", help="skip the .rrd per run")
    parser.add_argument("--controller-config", type=Path, default=None, metavar="FILE", help="controller TOML")
    add_vehicle_option(parser)
    parser.set_defaults(func=run)


# ------------------------------------------------------------------------------------------------ one run
def run_one(task: tuple[Any, Any, Path | None, Path, bool, bool]) -> dict[str, Any]:
    """Pool entry point: simulate and score one case, write its plot and recording; JSON-able result."""
    from tvhil.lab.evaluate import evaluate_case

    params, case, cfg, out_dir, plots, recordings = task
    t0 = time.perf_counter()
    kpis, res = evaluate_case((params, case, cfg))
    sim_s = time.perf_counter() - t0
    files: dict[str, str] = {}
    notes: list[str] = []
    runs = out_dir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    if plots:
        try:
            png = runs / f"{case.name}.png"
            _plot(params, case, res, kpis, png)
            files["plot"] = png.relative_to(out_dir).as_posix()
        except ImportError:
            notes.append("no plot: matplotlib is not installed (pip install 'tvhil[plot]')")
    if recordings:
        rrd = runs / f"{case.name}.rrd"
        _record(params, case, res, rrd)
        files["recording"] = rrd.relative_to(out_dir).as_posix()
    return {"kpis": finite_or_none(kpis), "files": files, "notes": notes, "sim_wall_s": sim_s,
            "wall_s": time.perf_counter() - t0}


def _record(params: Any, case: Any, res: Any, path: Path) -> None:
    from sim.vehicle_telemetry import log_trace
    from tvhil.telemetry.blueprint import default_blueprint
    from tvhil.telemetry.rerun_sink import RerunSink
    from tvhil.telemetry.target import RerunTarget

    sink = RerunSink(RerunTarget("save", path=path), recording_id=f"tvhil-eval-{case.name}", max_queue=None,
                     blueprint=default_blueprint(window_s=None), recording_name=case.name)
    try:
        log_trace(sink, res.trace, res.maneuver, params)
    finally:
        sink.close()


def _plot(params: Any, case: Any, res: Any, kpis: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from tvhil.lab import kpi

    tr = res.trace
    t = tr["t_s"]
    r_ref = kpi.reference_yaw_rate(params, t, tr["delta_rad"], tr["vx_mps"], case.mu)
    fig, ax = plt.subplots(2, 2, figsize=(12, 7.5))
    a = ax[0, 0]
    a.plot(t, np.degrees(tr["r_rps"]), label="r (truth)")
    a.plot(t, np.degrees(r_ref), "--", label="r_ref (reference law)")
    a.set(xlabel="t, s", ylabel="yaw rate, deg/s", title="Yaw rate")
    a.legend(loc="best", fontsize=8)
    a = ax[0, 1]
    a.plot(t, np.degrees(tr["beta_rad"]), label="beta (truth)")
    if case.controller != "off":
        a.plot(t, np.degrees(tr["beta_est_rad"]), "--", label="beta (estimate)")
    a.set(xlabel="t, s", ylabel="sideslip, deg", title="Sideslip")
    a.legend(loc="best", fontsize=8)
    a = ax[1, 0]
    a.plot(t, tr["t_rl_cmd_nm"], label="T_RL cmd")
    a.plot(t, tr["t_rr_cmd_nm"], label="T_RR cmd")
    a.plot(t, tr["t_rl_nm"], ":", label="T_RL applied")
    a.plot(t, tr["t_rr_nm"], ":", label="T_RR applied")
    if case.controller != "off":
        for c, style in (("t_rl_max_nm", "C0"), ("t_rl_min_nm", "C0"), ("t_rr_max_nm", "C1"), ("t_rr_min_nm", "C1")):
            a.plot(t, tr[c], color=style, alpha=0.35, linewidth=0.8)
    a.set(xlabel="t, s", ylabel="wheel torque, N m", title="Rear torques (bounds faint)")
    a.legend(loc="best", fontsize=8)
    a = ax[1, 1]
    a.plot(tr["x_m"], tr["y_m"], label="path")
    if res.maneuver.cones:
        cx, cy = zip(*res.maneuver.cones)
        a.plot(cx, cy, "^", color="orange", markersize=4, label="cones")
    a.set(xlabel="x, m", ylabel="y, m (left)", title="Path")
    a.legend(loc="best", fontsize=8)
    head = f"{case.name}: yaw-rate RMS error {kpis['yaw_rate_rms_error_degps']:.2f} deg/s, " \
           f"peak sideslip {kpis['peak_sideslip_deg']:.2f} deg"
    f = kpis.get("fmvss126")
    if f:
        head += f", FMVSS 126 {'pass' if f['pass_stability'] and f['pass_responsiveness'] else 'FAIL'}"
    fig.suptitle(head, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ the suite
def _list(option: str, text: str | None, default: Sequence[str]) -> list[str]:
    """The comma-separated items of ``option``'s value (``default`` when not given); an empty value or an empty
    item (``1.0,,``) is a :class:`UsageError` naming the option."""
    if text is None:
        return list(default)
    items = [x.strip() for x in text.split(",")]
    if not text.strip():
        raise UsageError(f"{bounds.named(option, text)}: an empty list (give comma-separated items)")
    if "" in items:
        raise UsageError(f"{bounds.named(option, text)}: item {items.index('') + 1} is empty")
    return items


def available_controllers(params: Any) -> list[str]:
    """The controllers ``make_controller`` can build here (``mpc`` only when the build has it)."""
    from tvhil.control.factory import make_controller

    out = []
    for name in CONTROLLERS:
        try:
            make_controller(name, params)
        except (UsageError, ImportError):
            continue
        out.append(name)
    return out


#: the acceptance limits of issue 17: peak sideslip with the controller on, deg; and the passive car's sideslip
#: beyond which the controlled car must do no worse than it, deg
MAX_SIDESLIP_DEG = 6.0
PASSIVE_SIDESLIP_DEG = 3.0


def gated(run: dict[str, Any]) -> bool:
    """Whether a run counts for the exit status: every run with the controller on."""
    return bool(run["kpis"]["controller"] != "off")


def gate_failures(run: dict[str, Any], runs: Sequence[dict[str, Any]]) -> list[str]:
    """Why a gated run fails (empty: it passes): FMVSS 126's yaw-rate ratios at every mu, its lateral displacement
    at mu >= GATE_MIN_MU (the standard's high-friction surface); peak sideslip under MAX_SIDESLIP_DEG, and no larger
    than the passive car's in the same maneuver and friction wherever that exceeds PASSIVE_SIDESLIP_DEG."""
    k = run["kpis"]
    why: list[str] = []
    f = k.get("fmvss126")
    if f:
        if not f["pass_stability"]:
            why.append("FMVSS 126 yaw-rate ratios")
        if k["mu"] >= GATE_MIN_MU and not f["pass_responsiveness"]:
            why.append("FMVSS 126 lateral displacement")
    beta = float(k["peak_sideslip_deg"])
    if not beta < MAX_SIDESLIP_DEG:
        why.append(f"peak sideslip {beta:.2f} deg >= {MAX_SIDESLIP_DEG:g}")
    for other in runs:
        o = other["kpis"]
        if o["controller"] == "off" and o["maneuver"] == k["maneuver"] and o["mu"] == k["mu"]:
            pb = float(o["peak_sideslip_deg"])
            if pb > PASSIVE_SIDESLIP_DEG and beta > pb:
                why.append(f"peak sideslip {beta:.2f} deg above the passive car's {pb:.2f}")
    return why


def fmvss_pass(k: dict[str, Any]) -> bool | None:
    """Both FMVSS 126 criteria (None when the run is not a sine with dwell)."""
    f = k.get("fmvss126")
    if not f:
        return None
    return bool(f["pass_stability"] and f["pass_responsiveness"])


class Progress:
    """A progress bar on stderr when it is a terminal, else one line per finished run."""

    def __init__(self, total: int, stream: Any = None) -> None:
        self.total = total
        self.done = 0
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()

    def update(self, name: str, ok: bool | None) -> None:
        """One more run finished."""
        self.done += 1
        verdict = "" if ok is None else (" pass" if ok else " FAIL")
        if self.tty:
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            self.stream.write(f"\r  eval [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
                              f"{time.monotonic() - self.t0:5.1f} s  {name[:40]:40s}")
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(f"eval: {self.done}/{self.total} {name}{verdict}\n")
        self.stream.flush()


def run_suite(params: Any, cases: Sequence[Any], cfg: Path | None, out: Path, *, jobs: int, plots: bool = True,
              recordings: bool = True, progress: Progress | None = None) -> list[dict[str, Any]]:
    """Every case (in a process pool when ``jobs > 1``); results in the order of ``cases``."""
    tasks = [(params, c, cfg, out, plots, recordings) for c in cases]
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    if jobs <= 1 or len(tasks) <= 1:
        for i, task in enumerate(tasks):
            results[i] = run_one(task)
            if progress:
                progress.update(cases[i].name, fmvss_pass(results[i]["kpis"]))  # type: ignore[index]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: the workers start clean (no inherited threads or Rerun state from this process)
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = {pool.submit(run_one, task): i for i, task in enumerate(tasks)}
            for fut in as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()
                if progress:
                    progress.update(cases[i].name, fmvss_pass(results[i]["kpis"]))  # type: ignore[index]
    return [r for r in results if r is not None]


# ------------------------------------------------------------------------------------------------ reports
def _f(v: Any, fmt: str = ".2f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


TABLE_HEADER = ("| run | yaw-rate RMS error, deg/s | peak sideslip, deg | step: response time, s | step: overshoot, % "
                "| FMVSS 126: ratio 1.0 s | ratio 1.75 s | lateral displacement, m | FMVSS 126 | understeer "
                "gradient, deg/g | torque smoothness, (N m)^2 | mu estimate: converged after, s | mean error after | "
                "gate |")


def table_lines(runs: Sequence[dict[str, Any]]) -> list[str]:
    """The KPI table (markdown), one row per run in suite order."""
    ncols = TABLE_HEADER.count("|") - 1
    lines = [TABLE_HEADER, "|---|" + "---:|" * (ncols - 2) + ":---:|"]
    for run in runs:
        k = run["kpis"]
        step = k.get("step") or {}
        fm = k.get("fmvss126") or {}
        ramp = k.get("ramp") or {}
        est = k.get("mu_estimate") or {}
        verdict = fmvss_pass(k)
        fm_text = "-" if verdict is None else ("pass" if verdict else "**FAIL**")
        if gated(run):
            why = gate_failures(run, runs)
            gate = "pass" if not why else "**FAIL**: " + "; ".join(why)
        else:
            gate = "reported (passive)"
        lines.append(
            f"| {k['case']} | {_f(k['yaw_rate_rms_error_degps'])} | {_f(k['peak_sideslip_deg'])} "
            f"| {_f(step.get('response_time_s'), '.3f')} | {_f(step.get('overshoot_pct'), '.1f')} "
            f"| {_f(fm.get('ratio_1s'), '.3f')} | {_f(fm.get('ratio_1_75s'), '.3f')} "
            f"| {_f(fm.get('lateral_displacement_m'))} | {fm_text} "
            f"| {_f(ramp.get('understeer_gradient_deg_per_g'), '.3f')} "
            f"| {_f(k['torque_change_energy_nm2'], '.4g')} "
            f"| {_f(est.get('convergence_s'))} | {_f(est.get('mean_error'), '.3f')} | {gate} |"
        )
    return lines


def gate_summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The gate's rule, the gated runs and the failures."""
    g = [r for r in runs if gated(r)]
    failed = [r["kpis"]["case"] for r in g if gate_failures(r, runs)]
    return {
        "rule": "every run with the controller on: FMVSS 126 yaw-rate ratios (1.0 s <= 0.35 and 1.75 s <= 0.20 after "
                f"completion of steer) at every mu and its lateral displacement (>= 1.83 m at 1.07 s) at mu >= "
                f"{GATE_MIN_MU:g}; peak sideslip < {MAX_SIDESLIP_DEG:g} deg and no larger than the passive car's where "
                f"that exceeds {PASSIVE_SIDESLIP_DEG:g} deg",
        "min_mu": GATE_MIN_MU,
        "gated_runs": [r["kpis"]["case"] for r in g],
        "failed": failed,
        "passed": not failed,
    }


def write_reports(out: Path, runs: Sequence[dict[str, Any]], meta: dict[str, Any]) -> dict[str, Any]:
    """``report.json`` and ``report.md`` in ``out``; returns the gate summary."""
    gate = gate_summary(runs)
    report = {"tool": "tvhil eval", **meta, "gate": gate, "runs": list(runs)}
    (out / "report.json").write_text(dumps(report, indent=2))
    verdict = "PASS" if gate["passed"] else "FAIL"
    md = [
        "# tvhil maneuver report",
        "",
        f"Suite: {', '.join(meta['maneuvers'])} on mu {', '.join(f'{m:g}' for m in meta['mus'])} at "
        f"{meta['speed_kph']:g} km/h; controllers {', '.join(meta['controllers'])}; batch lockstep (controller every "
        f"10 ms, plant at 1 kHz){' (--quick)' if meta['quick'] else ''}; {meta.get('sensors', '')}.",
        "",
        ("Every controller starts from its configuration's prior friction and estimates the road's online, as on a "
         "car (no oracle)." if meta.get("controller_mu") is None else
         f"**Test option:** every controller was given the prior friction mu = {meta['controller_mu']:g} "
         "(`--controller-mu`); with the friction estimate switched off in its configuration that is an oracle."),
        "",
        f"**Gate: {verdict}** ({len(gate['gated_runs'])} gated runs, {len(gate['failed'])} failed"
        + (f": {', '.join(gate['failed'])}" if gate["failed"] else "") + ").",
        "",
        f"The gate covers every run with the controller on: FMVSS 126 (S5.2 stability: yaw rate 1.0 s after "
        f"completion of steer at most 35 % and 1.75 s after at most 20 % of the first peak) on every sine with dwell "
        f"at every mu, and its S5.3 responsiveness (lateral displacement at least 1.83 m 1.07 s after the beginning "
        f"of steer) at mu >= {GATE_MIN_MU:g} only (the standard's high-friction surface); in every maneuver a peak "
        f"sideslip under {MAX_SIDESLIP_DEG:g} deg and no larger than the passive car's wherever the passive car's "
        f"exceeds {PASSIVE_SIDESLIP_DEG:g} deg. The passive car (`off`) is reported, not gated.",
        "",
        *table_lines(runs),
        "",
        "KPIs: yaw-rate RMS error against the controller's reference law run on the measured steering and speed (the "
        "same for every controller) from the beginning of steer; peak sideslip over the run; step steer (ISO 7401): "
        "yaw-rate response time (50 % steer to 90 % of the final yaw rate) and overshoot; FMVSS 126 ratios (signed: "
        "negative when the car swings back past zero) and lateral displacement; understeer gradient from the ramp "
        "(slope of delta - L r / vx over a_y between 0.5 and 4 m/s^2); torque smoothness: the sum over control "
        "cycles of dT_RL^2 + dT_RR^2.",
        "",
        "Per run: `runs/<run>.png` (yaw rate vs reference, sideslip truth vs estimate, torques with bounds, path) "
        "and `runs/<run>.rrd` (open with `rerun runs/<run>.rrd`).",
        "",
    ]
    (out / "report.md").write_text("\n".join(md))
    return gate


def run(args: argparse.Namespace) -> int:
    """Run the suite, write the reports; exit status 1 when a gated run fails FMVSS 126."""
    from tvhil.lab.evaluate import SUITE_MANEUVERS, SUITE_MU, suite
    from sim.maneuvers import MANEUVERS

    params = vehicle_from(args)
    known = available_controllers(params)
    controllers = _list("--controllers", args.controllers, known)
    for c in controllers:
        if c not in CONTROLLERS:
            raise UsageError(f"unknown controller {c!r}; known: {', '.join(CONTROLLERS)}")
        if c not in known:
            raise UsageError(f"controller {c!r} is not available in this build")
    maneuvers = _list("--maneuvers", args.maneuvers, QUICK_MANEUVERS if args.quick else SUITE_MANEUVERS)
    for m in maneuvers:
        if m not in MANEUVERS:
            raise UsageError(f"unknown maneuver {m!r}; known: {', '.join(MANEUVERS)}")
    try:
        mus = [float(m) for m in _list("--mu", args.mu, [f"{m:g}" for m in SUITE_MU])]
    except ValueError:
        raise UsageError(f"--mu must be a comma-separated list of numbers, got {args.mu!r}") from None
    bad = next((m for m in mus if not bounds.MU.contains(m)), None)
    if bad is not None:
        raise UsageError(f"{bounds.named('--mu', args.mu)}: {bad:g} {bounds.MU.problem(bad)}")
    jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
    out = output_folder(args.out)
    cases = suite(maneuvers, mus, controllers, args.speed, args.controller_mu)
    t0 = time.monotonic()
    runs = run_suite(params, cases, args.controller_config, out, jobs=jobs, plots=args.plots,
                     recordings=args.recordings, progress=Progress(len(cases)))
    meta = {"maneuvers": maneuvers, "mus": mus, "controllers": controllers, "speed_kph": args.speed,
            "quick": bool(args.quick), "vehicle": params.name, "jobs": jobs, "controller_mu": args.controller_mu,
            "sensors": "ideal" if params.sensors is None or params.sensors.is_ideal else "production sensor errors"}
    gate = write_reports(out, runs, meta)
    print(f"tvhil eval: {len(runs)} runs in {time.monotonic() - t0:.1f} s -> {out / 'report.md'}, {out / 'report.json'}")
    print("  gate (controller on: FMVSS 126 ratios at every mu, displacement at mu >= "
          f"{GATE_MIN_MU:g}, peak sideslip < {MAX_SIDESLIP_DEG:g} deg and not above the passive car's): "
          f"{'PASS' if gate['passed'] else 'FAIL'} ({len(gate['gated_runs'])} gated, {len(gate['failed'])} failed"
          + (f": {', '.join(gate['failed'])}" if gate["failed"] else "") + ")")
    if not gate["passed"]:
        print(f"tvhil: error: gate failed: {', '.join(gate['failed'])}", file=sys.stderr)
        return 1
    return 0
