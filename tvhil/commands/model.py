"""``tvhil model params|linearize``: the loaded vehicle parameters and the linear model at a speed."""

from __future__ import annotations

import argparse
import json
import math

from tvhil.commands.common import add_vehicle_option, positive, vehicle_from


def register(parser: argparse.ArgumentParser) -> None:
    """Subcommands ``params`` and ``linearize``."""
    sub = parser.add_subparsers(dest="model_command", metavar="WHAT", parser_class=type(parser))
    p = sub.add_parser("params", help="the loaded vehicle parameters with units")
    p.add_argument("--json", action="store_true", help="JSON instead of a table")
    add_vehicle_option(p)
    p.set_defaults(func=run_params)
    lin = sub.add_parser("linearize", help="A, B, E, K, characteristic speed, eigenvalues, steady-state gain")
    lin.add_argument("--vx", type=positive, required=True, metavar="V", help="forward speed, m/s")
    lin.add_argument("--dt", type=positive, default=None, metavar="S", help="also print the exact ZOH discretisation at period S")
    lin.add_argument("--json", action="store_true", help="JSON instead of text")
    add_vehicle_option(lin)
    lin.set_defaults(func=run_linearize)


def run_params(args: argparse.Namespace) -> int:
    """Print the parameters."""
    params = vehicle_from(args)
    if args.json:
        print(json.dumps(params.to_dict(), indent=2))
        return 0
    print(f"# {params.name}")
    for name, value, unit in params.as_table():
        v = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"{name:36s} {v:>14s} {unit}")
    return 0


def run_linearize(args: argparse.Namespace) -> int:
    """Print the linear model."""
    from tvhil.linear import characteristic_speed, critical_speed, discretize, linearize, steady_state_yaw_gain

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
        print(json.dumps(out, indent=2, default=lambda x: None if x == math.inf else x).replace("Infinity", "null"))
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
