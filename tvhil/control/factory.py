"""The controllers by name (``off``, ``lqr``, ``mpc``): what ``--controller`` chooses."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from tvhil.config.vehicle import VehicleParams
from tvhil.errors import UsageError

if TYPE_CHECKING:
    from tvhil.control.base import Controller
    from tvhil.control.config import ControllerConfig

#: the controllers' names, as ``--controller`` takes them
CONTROLLERS = ("off", "lqr", "mpc")


def _controller_config(config: Path | ControllerConfig | None) -> ControllerConfig:
    from tvhil.control.config import ControllerConfig, load_controller_config

    return config if isinstance(config, ControllerConfig) else load_controller_config(config)


def make_controller(
    name: str, params: VehicleParams, config_path: Path | ControllerConfig | None = None, dt_s: float = 0.01,
    mu: float | None = None,
) -> Controller:
    """The controller called ``name`` for vehicle ``params`` running every ``dt_s`` seconds, configured by the TOML
    file ``config_path`` (or a loaded configuration; default: the shipped one); ``mu`` overrides its prior friction
    (default: its configuration's). A file given with ``off`` is validated all the same: a bad one is an error,
    not silently unused."""
    if name == "off":
        from tvhil.control.base import EqualSplit

        if isinstance(config_path, Path):
            _controller_config(config_path)

        return EqualSplit(params)
    if name == "lqr":
        from tvhil.control.controller import TorqueVectoringController

        return TorqueVectoringController(params, _controller_config(config_path), dt_s=dt_s, mu=mu)
    if name == "mpc":
        from tvhil.control.mpc import MpcController

        return MpcController(params, _controller_config(config_path), dt_s=dt_s, mu=mu)
    raise UsageError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
