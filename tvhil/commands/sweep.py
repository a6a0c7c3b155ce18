"""`tvhil sweep SPEC.toml`: run every case of a sweep spec in lockstep batch mode and write results and a report.
Design notes: docs/design/commands.md."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from tvhil.config.bounds import Range
from tvhil.commands.common import at_least_one, integer_in, output_folder
from tvhil.errors import UsageError

#: argparse type of a count >= 0
count = integer_in(Range(0, math.inf, "", ""))


def register(parser: argparse.ArgumentParser) -> None:
    """Options of ``tvhil sweep``."""
    parser.add_argument("spec", type=Path, metavar="SPEC.toml", help="sweep specification (see examples/sweeps/)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help="output folder; a rerun into it skips finished cases (default: sweep-NAME)")
    parser.add_argument("--jobs", type=at_least_one, default=None, metavar="N",
                        help=f"worker processes, or the CPUs of a local Ray instance (default: all cores, {os.cpu_count()})")
    parser.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                        help="run the cases as Ray tasks: no ADDRESS or 'local' starts a private instance on "
                             "127.0.0.1; 'auto', HOST:PORT or ray://HOST:PORT joins a cluster (needs tvhil[ray])")
    parser.add_argument("--quick", action="store_true", help="smoke run: first and last value of every axis, one draw")
    parser.add_argument("--fresh", action="store_true", help="discard the finished results in --out and rerun every case")
    parser.add_argument("--no-plots", action="store_true", help="write no PNG plots")
    parser.add_argument("--list", type=count, default=10, metavar="N", help="failing cases named on stderr (default 10)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the sweep; 1 when a gate fails or a case raised."""
    from tvhil.lab.sweep.engine import run_sweep
    from tvhil.lab.sweep.report import case_label
    from tvhil.lab.sweep.spec import load_spec

    if args.ray is not None and args.ray.endswith(".toml"):
        raise UsageError(f"--ray {args.ray}: that looks like the spec; put it first: tvhil sweep SPEC.toml --ray [ADDRESS]")
    spec = load_spec(args.spec)
    if args.quick:
        spec = spec.quick()
    out = output_folder(args.out if args.out is not None else Path(f"sweep-{spec.name}"))
    outcome = run_sweep(spec, out, jobs=args.jobs, ray_address=args.ray, use_ray=args.ray is not None,
                        fresh=args.fresh, plots=not args.no_plots)
    print(outcome.summary_line())
    print(f"report: {out / 'report.md'}")
    for note in outcome.notes:
        print(f"note: {note}")
    if outcome.passed:
        return 0
    n = args.list
    if outcome.failures:
        print(f"tvhil: sweep: {len(outcome.failures)} of {outcome.gated} gated cases fail"
              + (f"; first {min(n, len(outcome.failures))}:" if n else ""), file=sys.stderr)
        for c, why in outcome.failures[:n]:
            print(f"  {c.case_id} #{c.index} ({case_label(spec, c)}): {'; '.join(why)}", file=sys.stderr)
    if outcome.errors:
        ne = len(outcome.errors)
        print(f"tvhil: sweep: {ne} case{'s' if ne != 1 else ''} raised an error (see report.md)", file=sys.stderr)
    return 1
