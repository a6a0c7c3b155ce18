"""``tvhil sweep --ray``: the same cases as Ray tasks give the serial run's table byte for byte, on a private local
Ray instance that listens on 127.0.0.1 only and has usage statistics off. Skipped when Ray is not installed (CI
installs ``tvhil[ray]``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Iterator

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'tvhil[ray]'); CI installs it")

from tvhil.lab.sweep.engine import run_sweep, start_local_ray  # noqa: E402
from tvhil.lab.sweep.spec import load_spec  # noqa: E402

SPEC = """
[sweep]
name = "ray-tiny"
seed = 11
draws = 2
duration_s = 2.0

[axes]
maneuver = "step-steer"
mu = [1.0, 0.6]
controller = ["off", "lqr"]

[noise]
yaw_rate_degps = 0.3
ay_mps2 = 0.15

[faults]
dropout = 0.05
mode = "hold"

[kpis]
collect = ["yaw_rate_rms_error_degps", "peak_sideslip_deg", "dropout_fraction", "degraded_fraction"]
gates = ["yaw_rate_rms_error_degps < 3.0"]
"""


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """A private Ray instance with 2 CPUs for this module (as ``--ray local`` starts it)."""
    if ray.is_initialized():
        ray.shutdown()
    start_local_ray(2)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def spec_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("rayspec") / "spec.toml"
    p.write_text(SPEC)
    return p


@pytest.fixture(scope="module")
def serial_table(spec_path: Path, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    out = tmp_path_factory.mktemp("serial") / "out"
    run_sweep(load_spec(spec_path), out, jobs=1, plots=False, progress=False)
    return (out / "results.csv").read_bytes()


def test_ray_gives_the_serial_table(local_ray: None, spec_path: Path, serial_table: bytes, tmp_path: Path) -> None:
    out = run_sweep(load_spec(spec_path), tmp_path / "ray", use_ray=True, plots=False, progress=False)
    assert out.stats.backend == "ray" and out.n_run == 8 and out.stats.workers == 2
    assert (tmp_path / "ray" / "results.csv").read_bytes() == serial_table
    # resume works the same way on Ray: nothing left to run
    again = run_sweep(load_spec(spec_path), tmp_path / "ray", use_ray=True, plots=False, progress=False)
    assert (again.n_run, again.n_resumed) == (0, 8)


def test_local_ray_stays_on_this_machine(local_ray: None) -> None:
    assert os.environ["RAY_USAGE_STATS_ENABLED"] == "0"
    nodes = ray.nodes()
    assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
    ctx = ray.get_runtime_context()
    gcs = ctx.gcs_address
    assert gcs.startswith("127.0.0.1:"), gcs


def test_cli_ray_local_starts_and_stops_its_own_instance(spec_path: Path, serial_table: bytes, tmp_path: Path) -> None:
    """``tvhil sweep SPEC --ray`` in a fresh process (its own Ray instance, shut down at the end)."""
    out = tmp_path / "cli"
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    proc = subprocess.run(
        [sys.executable, "-m", "tvhil.cli", "sweep", str(spec_path), "--out", str(out), "--ray", "--jobs", "2",
         "--no-plots"],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert "2 ray workers" in proc.stdout and "8 run" in proc.stdout
    assert "Traceback" not in proc.stderr
    assert (out / "results.csv").read_bytes() == serial_table
