"""Shared fixtures: the default vehicle, the shared/ data folder, and Rerun analytics off."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("TELEMETRY_ENABLED", "false")

from tvhil.config.vehicle import VehicleParams, load_vehicle  # noqa: E402


def pytest_sessionstart(session: pytest.Session) -> None:
    """Rerun's usage analytics off for every viewer a test may start (writes Rerun's own config file)."""
    import shutil
    import subprocess

    exe = shutil.which("rerun")
    if exe:
        subprocess.run([exe, "analytics", "disable"], capture_output=True, check=False, timeout=60)

REPO = Path(__file__).resolve().parents[1]
#: the shared data folder: ``../shared`` beside the repository, or ``$TVHIL_SHARED`` (a git worktree elsewhere)
SHARED = Path(os.environ.get("TVHIL_SHARED") or REPO.parent / "shared")


@pytest.fixture(scope="session")
def params() -> VehicleParams:
    """The shipped default vehicle."""
    return load_vehicle()


@pytest.fixture(scope="session")
def seed_params() -> VehicleParams:
    """The default vehicle with the design document's linear tyre (no wheel-spin freedom) and ideal sensors: the
    seed model, for the tests of the seed's equations."""
    from dataclasses import replace

    from tvhil.config.vehicle import TyreParams
    from tvhil.config.sensors import SensorParams

    return replace(load_vehicle(), tyre=TyreParams("linear"), sensors=SensorParams.ideal())


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` beside the repository, or ``$TVHIL_SHARED`` (skip when absent)."""
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent: the shared data folder is not beside this checkout")
    return SHARED
