"""Options and helpers shared by several subcommands (vehicle file, controller choice, number parsing)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from tvhil.control.base import Controller, EqualSplit
from tvhil.errors import UsageError
from tvhil.params import VehicleParams, load_vehicle

CONTROLLERS = ("off", "lqr")


def non_negative(text: str) -> float:
    """argparse type: a finite number >= 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    v = non_negative(text)
    if v == 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return v


def add_vehicle_option(parser: argparse.ArgumentParser) -> None:
    """``--vehicle FILE``: vehicle parameter TOML (default: the shipped car)."""
    parser.add_argument("--vehicle", type=Path, default=None, metavar="FILE", help="vehicle parameter TOML (default: shipped)")


def add_controller_options(parser: argparse.ArgumentParser, default: str = "lqr") -> None:
    """``--controller off|lqr`` and ``--controller-config FILE``."""
    parser.add_argument("--controller", default=default, metavar="NAME", help=f"{' | '.join(CONTROLLERS)} (default {default})")
    parser.add_argument("--controller-config", type=Path, default=None, metavar="FILE", help="controller TOML (default: shipped)")


def vehicle_from(args: argparse.Namespace) -> VehicleParams:
    """The vehicle parameters named by ``--vehicle``."""
    path: Path | None = getattr(args, "vehicle", None)
    return load_vehicle(path)


def make_controller(
    name: str, params: VehicleParams, config_path: Path | None = None, dt_s: float = 0.01
) -> Controller:
    """The controller called ``name`` for vehicle ``params`` running every ``dt_s`` seconds."""
    if name == "off":
        return EqualSplit(params)
    if name == "lqr":
        from tvhil.control.config import load_controller_config
        from tvhil.control.controller import TorqueVectoringController

        cfg = load_controller_config(config_path)
        return TorqueVectoringController(params, cfg, dt_s=dt_s)
    raise UsageError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
