"""``tvhil model params|linearize|tyre``: the loaded vehicle parameters, the linear model at a speed, and the
Magic Formula tyre's steady-state forces."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any, Sequence

from tvhil.commands.common import PLOT_SUFFIXES, add_vehicle_option, number_in, plot_file, positive, vehicle_from
from tvhil.config import bounds
from tvhil.errors import ConfigError, UsageError
from tvhil.strict_json import dumps


def register(parser: argparse.ArgumentParser) -> None:
    """Subcommands ``params`` and ``linearize``."""
    sub = parser.add_subparsers(dest="model_command", metavar="WHAT", parser_class=type(parser))
    p = sub.add_parser("params", help="the loaded vehicle parameters with units")
    p.add_argument("--json", action="store_true", help="JSON instead of a table")
    add_vehicle_option(p)
    p.set_defaults(func=run_params)
    lin = sub.add_parser("linearize", help="A, B, E, K, characteristic speed, eigenvalues, steady-state gain")
    lin.add_argument("--vx", type=number_in(bounds.speed_mps), required=True, metavar="V",
                     help="forward speed, m/s (up to what the DBC's VEH_SPEED reports)")
    lin.add_argument("--dt", type=positive, default=None, metavar="S", help="also print the exact ZOH discretisation at period S")
    lin.add_argument("--json", action="store_true", help="JSON instead of text")
    add_vehicle_option(lin)
    lin.set_defaults(func=run_linearize)
    ty = sub.add_parser("tyre", help="the MF 5.2 tyre's steady-state combined-slip forces over a grid (SI units)")
    add_vehicle_option(ty)
    if not any("--tyre" in a.option_strings for a in ty._actions):  # unless the shared vehicle options have it
        ty.add_argument("--tyre", type=Path, default=None, metavar="FILE.tir", help="MF 5.2 .tir file (instead of --vehicle)")
    ty.add_argument("--axle", choices=("front", "rear"), default="rear",
                    help="the vehicle's front or rear tyre (default rear, the driven one; ignored with --tyre)")
    ty.add_argument("--fz", type=_load_list, default=None, metavar="N[,N...]", help="wheel loads, N (default: FNOMIN)")
    ty.add_argument("--mu", type=positive, default=1.0, metavar="MU", help="friction scale LMUX = LMUY (default 1)")
    ty.add_argument("--kappa", type=_number_list, default=None, metavar="LIST", help="slip ratios, e.g. 0,0.05,0.1")
    ty.add_argument("--alpha-deg", type=_number_list, default=None, metavar="LIST", help="slip angles, deg")
    ty.add_argument("--json", action="store_true", help="JSON instead of a table")
    ty.add_argument("--plot", type=plot_file, default=None, metavar="FILE.png",
                    help=f"draw Fy(alpha) and Fx(kappa) (matplotlib; {', '.join(PLOT_SUFFIXES)})")
    ty.set_defaults(func=run_tyre)


def run_params(args: argparse.Namespace) -> int:
    """Print the parameters."""
    params = vehicle_from(args)
    if args.json:
        print(dumps(params.to_dict(), indent=2))
        return 0
    print(f"# {params.name}")
    for name, value, unit in params.as_table():
        v = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"{name:36s} {v:>14s} {unit}")
    return 0


def run_linearize(args: argparse.Namespace) -> int:
    """Print the linear model."""
    from tvhil.control.linear import characteristic_speed, critical_speed, discretize, linearize, steady_state_yaw_gain

    params = vehicle_from(args)
    lm = linearize(params, args.vx)
    k = params.understeer_gradient
    eig = lm.eigenvalues
    out: dict[str, object] = {
        "vx_mps": args.vx,
        "A": lm.A.tolist(),
        "B": lm.B.tolist(),
        "E": lm.E.tolist(),
        "understeer_gradient_rad_per_mps2": k,
        "understeer_gradient_deg_per_g": math.degrees(k) * params.gravity_mps2,
        "behaviour": "understeer" if k > 0 else "oversteer" if k < 0 else "neutral",
        "characteristic_speed_mps": characteristic_speed(params),
        "critical_speed_mps": critical_speed(params),
        "eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
        "steady_state_yaw_gain_per_s": steady_state_yaw_gain(params, args.vx),
    }
    if args.dt is not None:
        dm = discretize(lm, args.dt)
        out["dt_s"] = args.dt
        out["Ad"] = dm.Ad.tolist()
        out["Bd"] = dm.Bd.tolist()
        out["Ed"] = dm.Ed.tolist()
    if args.json:
        print(dumps(out, indent=2))
        return 0
    print(f"linear model at vx = {args.vx:g} m/s ({args.vx * 3.6:.1f} km/h), {params.name}")
    print(f"  A = {lm.A.tolist()}")
    print(f"  B = {lm.B.tolist()}")
    print(f"  E = {lm.E.tolist()}")
    print(f"  K = {k:.6g} rad/(m/s^2) = {math.degrees(k) * params.gravity_mps2:.3f} deg/g ({out['behaviour']})")
    vch = characteristic_speed(params)
    vcr = critical_speed(params)
    if math.isfinite(vch):
        print(f"  characteristic speed = {vch:.2f} m/s ({vch * 3.6:.1f} km/h)")
    if math.isfinite(vcr):
        print(f"  critical speed = {vcr:.2f} m/s ({vcr * 3.6:.1f} km/h)")
    print("  eigenvalues = " + ", ".join(f"{e.real:.4g}{e.imag:+.4g}j" for e in eig) + " 1/s")
    print(f"  steady-state yaw-rate gain r/delta = {out['steady_state_yaw_gain_per_s']:.5g} 1/s")
    if args.dt is not None:
        print(f"  ZOH at dt = {args.dt:g} s: Ad = {out['Ad']}, Bd = {out['Bd']}, Ed = {out['Ed']}")
    return 0


# --- tvhil model tyre ------------------------------------------------------------------------------------------

#: Default sweeps when neither --kappa nor --alpha-deg is given: each pure-slip curve, the other slip zero.
_DEFAULT_KAPPA = tuple(round(-0.3 + 0.05 * i, 10) for i in range(13))
_DEFAULT_ALPHA_DEG = tuple(-15.0 + 2.5 * i for i in range(13))


def _number_list(text: str) -> list[float]:
    """argparse type: a comma-separated list of finite numbers."""
    out: list[float] = []
    for item in text.split(","):
        try:
            v = float(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {item.strip()!r} in {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"not a finite number: {item.strip()!r}")
        out.append(v)
    return out


def _load_list(text: str) -> list[float]:
    """argparse type: a comma-separated list of wheel loads >= 0, N."""
    loads = _number_list(text)
    bad = [v for v in loads if v < 0]
    if bad:
        raise argparse.ArgumentTypeError(f"wheel loads must be >= 0 N, got {bad[0]:g}")
    return loads


def _tyre_coefficients_from_args(args: argparse.Namespace) -> tuple[dict[str, float], str, tuple[str, ...]]:
    """The MF 5.2 coefficients ``tvhil model tyre`` evaluates, where they come from, and what of the ``.tir`` file
    tvhil ignores: ``--tyre FILE.tir`` (the tyre on every wheel), else the vehicle's (``--vehicle`` or the shipped
    car) tyre of ``--axle`` (.tir set plus that axle's overrides)."""
    params = vehicle_from(args, drivable_tyre=False)  # a partial set (lateral only) is evaluated as it is
    t = params.tyre
    if t.model != "magic_formula":
        raise ConfigError(f"{args.vehicle or 'the vehicle'}: [tyre] model is {t.model!r}, not the Magic Formula")
    axle: str = getattr(args, "axle", "rear")
    return dict(t.front if axle == "front" else t.rear), f"{t.source} ({axle} axle)", t.ignored


def _tyre_points(
    c: Any, loads: Sequence[float], kappas: Sequence[float], alphas_rad: Sequence[float], mu: float
) -> list[dict[str, float]]:
    """Every (Fz, kappa, alpha) of the grid with its combined-slip forces, in that nesting order."""
    from sim.tyre import mf_combined

    points = []
    for fz in loads:
        for kappa in kappas:
            for alpha in alphas_rad:
                fx, fy = mf_combined(c, fz, kappa, alpha, mu)
                points.append({"fz_n": fz, "kappa": kappa, "alpha_rad": alpha, "fx_n": float(fx), "fy_n": float(fy)})
    return points


#: the highest wheel load ``model tyre`` evaluates, in the tyre's FNOMIN (a .tir's FZMAX is typically 2-3 x FNOMIN)
MAX_LOAD_PER_FNOMIN = 5.0


def run_tyre(args: argparse.Namespace) -> int:
    """Evaluate the steady-state MF 5.2 forces (the file's sign convention) and print or plot them."""
    from sim.tyre import (
        FNOMIN,
        coefficient_array,
        cornering_stiffness_npr,
        peak_slip_angle_rad,
        peak_slip_ratio,
        slip_stiffness_n,
    )

    coeffs, source, ignored = _tyre_coefficients_from_args(args)
    c = coefficient_array(coeffs)
    if not c[FNOMIN] > 0:
        raise ConfigError(f"{source}: FNOMIN must be > 0, got {c[FNOMIN]:g}")
    mu: float = args.mu
    loads: list[float] = args.fz if args.fz is not None else [float(c[FNOMIN])]
    too_high = next((fz for fz in loads if fz > MAX_LOAD_PER_FNOMIN * c[FNOMIN]), None)
    if too_high is not None:  # the load polynomials in (Fz - FNOMIN) / FNOMIN: far beyond, inf and nan
        raise UsageError(f"--fz {too_high:g}: must be at most {MAX_LOAD_PER_FNOMIN:g} x the tyre's FNOMIN "
                         f"{c[FNOMIN]:g} N = {MAX_LOAD_PER_FNOMIN * c[FNOMIN]:g} N (the Magic Formula's load "
                         "dependence is fitted near FNOMIN)")
    if args.kappa is None and args.alpha_deg is None:
        grids = [(list(_DEFAULT_KAPPA), [0.0]), ([0.0], [math.radians(a) for a in _DEFAULT_ALPHA_DEG])]
    else:
        kappas = args.kappa if args.kappa is not None else [0.0]
        alphas = [math.radians(a) for a in (args.alpha_deg if args.alpha_deg is not None else [0.0])]
        grids = [(kappas, alphas)]
    points = [p for kappas_, alphas_ in grids for p in _tyre_points(c, loads, kappas_, alphas_, mu)]
    summary = [
        {
            "fz_n": fz,
            "cornering_stiffness_npr": float(cornering_stiffness_npr(c, fz)),
            "slip_stiffness_n": float(slip_stiffness_n(c, fz)),
            "peak_slip_ratio": peak_slip_ratio(c, fz, mu) if fz > 0 else 0.0,
            "peak_slip_angle_rad": peak_slip_angle_rad(c, fz, mu) if fz > 0 else 0.0,
        }
        for fz in loads
    ]
    if args.plot is not None:
        _plot_tyre(args.plot, c, loads, args.kappa or [0.0], args.alpha_deg or [0.0], mu, source)
    if args.json:
        print(dumps({"source": source, "mu": mu, "fnomin_n": float(c[FNOMIN]), "ignored": list(ignored),
                     "loads": summary, "points": points}, indent=2))
        return 0
    print(f"# MF 5.2 steady-state forces, {source}, mu = {mu:g} (file's sign convention: Fx > 0 driving, Fy = Kya alpha)")
    if ignored:
        print(f"# not used by tvhil (ignored): {', '.join(ignored)}")
    for s in summary:
        print(f"# Fz = {s['fz_n']:g} N: Kya = {s['cornering_stiffness_npr']:.6g} N/rad, Kxk = {s['slip_stiffness_n']:.6g} N, "
              f"peak slip ratio {s['peak_slip_ratio']:.4f}, peak slip angle {math.degrees(s['peak_slip_angle_rad']):.2f} deg")
    print(f"{'fz_n':>10s} {'kappa':>9s} {'alpha_deg':>10s} {'alpha_rad':>10s} {'fx_n':>11s} {'fy_n':>11s}")
    for p in points:
        print(f"{p['fz_n']:10.1f} {p['kappa']:9.4f} {math.degrees(p['alpha_rad']):10.3f} {p['alpha_rad']:10.5f} "
              f"{p['fx_n']:11.2f} {p['fy_n']:11.2f}")
    if args.plot is not None:
        print(f"plot: {args.plot}")
    return 0


def _plot_tyre(
    out: Path, c: Any, loads: Sequence[float], kappas: Sequence[float], alphas_deg: Sequence[float], mu: float, source: str
) -> None:
    """Fy over alpha (one curve per load and given kappa) and Fx over kappa (per load and given alpha) into ``out``."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise UsageError("--plot needs matplotlib: pip install 'tvhil[plot]'") from None
    from sim.tyre import mf_combined

    alpha_sweep = [math.radians(-20.0 + 0.1 * i) for i in range(401)]
    kappa_sweep = [-0.5 + 0.0025 * i for i in range(401)]
    fig, (ax_y, ax_x) = plt.subplots(1, 2, figsize=(12, 4.8))
    for fz in loads:
        for kappa in kappas:
            fy = [mf_combined(c, fz, kappa, a, mu)[1] for a in alpha_sweep]
            ax_y.plot([math.degrees(a) for a in alpha_sweep], fy, label=f"Fz {fz:g} N, kappa {kappa:g}")
        for alpha_deg in alphas_deg:
            fx = [mf_combined(c, fz, k, math.radians(alpha_deg), mu)[0] for k in kappa_sweep]
            ax_x.plot(kappa_sweep, fx, label=f"Fz {fz:g} N, alpha {alpha_deg:g} deg")
    ax_y.set(xlabel="slip angle alpha, deg", ylabel="Fy, N", title="lateral force")
    ax_x.set(xlabel="slip ratio kappa", ylabel="Fx, N", title="longitudinal force")
    for ax in (ax_y, ax_x):
        ax.grid(True)
        ax.legend(fontsize="small")
    fig.suptitle(f"MF 5.2, mu = {mu:g}: {Path(source).name}")
    fig.tight_layout()
    try:
        fig.savefig(out, dpi=120)
    except OSError as exc:
        raise UsageError(f"--plot: cannot write {out}: {exc.strerror}") from None
    finally:
        plt.close(fig)
