"""The ``tvhil`` command line: one console script with subcommands.

Each subcommand lives in its own module under :mod:`tvhil.commands` with ``register(subparsers)`` and is imported
only when needed, so ``tvhil run`` never imports the simulator. Every :class:`~tvhil.errors.TvhilError` becomes one
line on stderr and a non-zero exit status.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from typing import Callable, Sequence

from tvhil.errors import TvhilError, UsageError

#: subcommand name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("tvhil.commands.simulate", "batch-simulate a maneuver without CAN"),
    "model": ("tvhil.commands.model", "the vehicle model: parameters and linearisation"),
    "dbc": ("tvhil.commands.dbc", "list the DBC's messages and compute the worst-case bus load"),
    "vcan": ("tvhil.commands.vcan", "print or run the commands that create a vcan interface"),
    "sim": ("tvhil.commands.sim", "run the simulated vehicle on a CAN bus"),
    "run": ("tvhil.commands.run", "run the torque-vectoring controller on a CAN bus"),
    "demo": ("tvhil.commands.demo", "simulated car and controller over CAN: run a maneuver and summarise"),
    "bench": ("tvhil.commands.bench", "benchmarks: plant, controller, codec, bus loops"),
    "eval": ("tvhil.commands.eval", "run the maneuver suite per controller and write a KPI report"),
    "replay": ("tvhil.commands.replay", "run the controller open loop on a recorded CAN log"),
    "sweep": ("tvhil.commands.sweep", "tune and validate over a matrix of conditions"),
}


#: argparse's message for a value its type refused, as tvhil's types word it: ``argument --speed: 1e9: must ...``
_TYPE_ERROR = re.compile(r"argument (\S+): ('(?:[^'\\]|\\.)*'|\S+): (.*)", re.S)


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of printing usage and exiting, so errors stay one line; a value refused by
    one of tvhil's option types reads ``--speed 1e9: must be in (0, 327] km/h (...)``."""

    def error(self, message: str) -> None:  # type: ignore[override]
        m = _TYPE_ERROR.fullmatch(message)
        if m:
            raise UsageError(f"{m[1]} {m[2]}: {m[3]}")
        raise UsageError(f"{self.prog}: {message}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every (or only one) subcommand registered."""
    parser = _Parser(prog="tvhil", description="CAN-bus HIL torque-vectoring controller for a rear-drive EV")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (module, help_text) in COMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue  # not built yet
        mod.register(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tvhil`` console script; returns the exit status."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in args_list if not a.startswith("-")), None)
    only = first if first in COMMANDS else None
    try:
        parser = build_parser(only)
        if not args_list:
            parser.print_help()
            return 2
        args = parser.parse_args(args_list)
        func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
        if func is None:
            parser.print_help()
            return 2
        return func(args)
    except TvhilError as exc:
        print(f"tvhil: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("tvhil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
