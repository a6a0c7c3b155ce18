"""The `tvhil` command line: one console script whose subcommands live in tvhil.commands, imported only when needed.
Design notes: docs/design/commands.md."""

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


#: the libraries whose versions ``tvhil --version`` reports (a bug report needs them: their APIs change)
_LIBRARIES = ("python-can", "cantools", "numpy", "numba", "osqp", "rerun-sdk")


def version_line() -> str:
    """``tvhil X.Y.Z (Python a.b.c; python-can ..., cantools ..., ...)``, from the installed distributions' metadata
    (nothing is imported)."""
    from importlib.metadata import PackageNotFoundError, version

    def of(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    from tvhil import __version__

    libs = ", ".join(f"{name} {of(name)}" for name in _LIBRARIES)
    return f"tvhil {__version__} (Python {sys.version.split()[0]}; {libs})"


class _Version(argparse.Action):
    """``--version``: :func:`version_line` on stdout, unwrapped (argparse's own action rewraps it), exit 0."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        print(version_line())
        parser.exit(0)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every (or only one) subcommand registered (``only=""``: none, for ``--version``)."""
    parser = _Parser(prog="tvhil", description="CAN-bus HIL torque-vectoring controller for a rear-drive EV")
    parser.add_argument("--version", action=_Version, nargs=0,
                        help="print the version of tvhil and of the libraries it uses, and exit")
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


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands of ``parser`` (its subparsers' choices), empty when it has none."""
    for action in parser._actions:  # noqa: SLF001 (argparse has no public accessor)
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            return dict(action.choices)
    return {}


def _command_required(parser: argparse.ArgumentParser, command: str | None) -> None:
    """``tvhil`` or ``tvhil model`` without its subcommand: the usage on stderr, then a :class:`UsageError` (as
    argparse's required subparsers: usage, then one error line)."""
    target = parser if command is None else _subcommands(parser).get(command, parser)
    target.print_usage(sys.stderr)
    where = "" if target is parser else f"{command}: "
    raise UsageError(f"{where}a command is required (one of: {', '.join(_subcommands(target))})")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``tvhil`` console script; returns the exit status."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in args_list if not a.startswith("-")), None)
    only = first if first in COMMANDS else ("" if first is None and "--version" in args_list else None)
    try:
        parser = build_parser(only)
        args = parser.parse_args(args_list)
        func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
        if func is None:
            _command_required(parser, args.command)
        assert func is not None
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
