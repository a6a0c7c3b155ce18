"""Controller configuration: the shipped default, partial user files, overrides, and errors naming key and file."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from tvhil.control.config import ControllerConfig, default_controller_path, load_controller_config
from tvhil.control.controller import TorqueVectoringController
from tvhil.errors import ConfigError
from tvhil.config.vehicle import VehicleParams


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "ctl.toml"
    p.write_text(text)
    return p


def test_default_loads_and_is_documented() -> None:
    cfg = load_controller_config()
    assert isinstance(cfg, ControllerConfig)
    assert cfg.dt_s == 0.01
    assert cfg.activation.on_speed_mps == 5.0 and cfg.activation.off_speed_mps == 3.0
    assert cfg.reference.target_understeer_ratio == 0.5 and cfg.reference.friction_fraction == 0.85
    assert cfg.allocation.backend == "osqp"
    # every number in the shipped file carries a comment with its reason
    for line in default_controller_path().read_text().splitlines():
        s = line.strip()
        if "=" in s and not s.startswith("#"):
            assert "#" in s, f"uncommented value: {s}"


def test_user_file_overrides_only_its_keys(tmp_path: Path) -> None:
    p = _write(tmp_path, "[reference]\nmu = 0.4\n\n[allocation.osqp]\nmax_iter = 1000\n")
    cfg = load_controller_config(p)
    assert cfg.reference.mu == 0.4 and cfg.allocation.osqp.max_iter == 1000
    assert cfg.reference.friction_fraction == 0.85  # untouched keys keep the default
    assert cfg.source == str(p)


def test_overrides_and_with_mu() -> None:
    cfg = load_controller_config(overrides={"reference.mu": 0.3, "dt_s": 0.001})
    assert cfg.reference.mu == 0.3 and cfg.dt_s == 0.001
    assert cfg.with_mu(0.7).reference.mu == 0.7
    with pytest.raises(ConfigError, match="unknown key 'reference.nu'"):
        cfg.with_overrides({"reference.nu": 0.5})
    with pytest.raises(ConfigError, match="reference.mu"):
        cfg.with_mu(-1.0)


@pytest.mark.parametrize(
    "text,key",
    [
        ("[reference]\nmoo = 1.0\n", "reference.moo"),                       # unknown key
        ("[allocation]\nw_tsum = -1.0\n", "allocation.w_tsum"),               # negative weight
        ("[allocation]\nw_dt = -0.1\n", "allocation.w_dt"),
        ("[activation]\noff_speed_mps = 6.0\n", "activation.off_speed_mps"),  # off >= on
        ("[activation]\noff_speed_mps = 5.0\n", "activation.off_speed_mps"),
        ("[reference]\nfriction_fraction = 1.2\n", "reference.friction_fraction"),  # k > 1
        ("[reference]\nmu = 0\n", "reference.mu"),
        ("[reference]\nmu = \"dry\"\n", "reference.mu"),                     # wrong type
        ("dt_s = 0.0\n", "dt_s"),
        ("[estimator]\nmin_speed_mps = 4.0\n", "estimator.min_speed_mps"),    # filter must run when active
        ("[lqr]\ngrid_min_mps = 10.0\n", "lqr.grid_min_mps"),                 # gains needed down to the off speed
        ("[lqr]\ngrid_max_mps = 2.0\ngrid_min_mps = 2.5\n", "lqr.grid_max_mps"),
        ("[allocation]\nbackend = \"cvxpy\"\n", "allocation.backend"),
        ("[allocation.osqp]\nmax_iter = 2.5\n", "allocation.osqp.max_iter"),
        ("[allocation.osqp]\nwarm = true\n", "allocation.osqp.warm"),
        ("[yaw_moment]\nlimiter_weight_gain = 0.5\n", "yaw_moment.limiter_weight_gain"),
        ("[nonsense]\nx = 1\n", "nonsense"),
        # passed validation, then crashed the build: 425 GiB of grid (MemoryError), 1/x^2 overflowing
        ("[lqr]\ngrid_step_mps = 1e-9\n", "lqr.grid_step_mps"),
        ("[lqr]\nvy_err_mps = 1e-300\n", "lqr.vy_err_mps"),
        ("[lqr]\nr_err_rps = 1e-300\n", "lqr.r_err_rps"),
        ("[lqr]\nint_err_rad = 1e-300\n", "lqr.int_err_rad"),
        ("[lqr]\nmz_scale_nm = 1e300\n", "lqr.mz_scale_nm"),
        ("[mpc]\nvy_err_mps = 1e-300\n", "mpc.vy_err_mps"),
        ("[mpc]\ntsum_err_nm = 1e-300\n", "mpc.tsum_err_nm"),
        ("[mpc]\ndu_err_nm = 1e300\n", "mpc.du_err_nm"),
        ("[mpc]\nbeta_slack_rad = 1e-300\n", "mpc.beta_slack_rad"),
        ("[mpc]\nbeta_l1_per_rad = 1e300\n", "mpc.beta_l1_per_rad"),
    ],
)
def test_bad_values_name_the_key_and_the_file(tmp_path: Path, text: str, key: str) -> None:
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_controller_config(p)
    msg = str(info.value)
    assert str(p) in msg
    assert re.search(rf"'{re.escape(key)}'", msg), msg


def test_malformed_and_missing_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_controller_config(_write(tmp_path, "[reference\nmu = 1"))
    with pytest.raises(ConfigError, match="file not found"):
        load_controller_config(tmp_path / "absent.toml")


def test_priority_rule_is_enforced_by_the_controller(tmp_path: Path, params: VehicleParams) -> None:
    """w_mz (t_r/2r_e)^2 must exceed w_tsum (the yaw moment wins): else ConfigError naming allocation.w_mz."""
    p = _write(tmp_path, "[allocation]\nw_mz = 0.1\nw_tsum = 1.0\n")
    cfg = load_controller_config(p)
    with pytest.raises(ConfigError) as info:
        TorqueVectoringController(params, cfg)
    assert "'allocation.w_mz'" in str(info.value) and str(p) in str(info.value)


def test_shipped_file_is_plain_toml() -> None:
    with open(default_controller_path(), "rb") as fh:
        data = tomllib.load(fh)
    assert set(data) == {"dt_s", "activation", "reference", "estimator", "lqr", "yaw_moment", "allocation", "degraded", "mpc",
                         "offsets", "estimation", "envelope", "traction"}
