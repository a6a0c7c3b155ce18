"""The MF 5.2 tyre (sim/tyre.py), its .tir reader (tvhil/config/tir.py) and ``tvhil model tyre``."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim import tyre
from tvhil.cli import main
from tvhil.errors import ConfigError
from tvhil.config.vehicle import default_vehicle_path, load_vehicle
from tvhil.config.tir import DRIVABLE, MF52_KEYS, check_drivable, coefficients_from_table, default_tir_path, read_tir

#: The default car's tyres: the shipped .tir with the vehicle file's [tyre.front] / [tyre.rear] overrides, its static
#: wheel loads and its per-tyre cornering stiffness C_alpha / 2 (the controller's design values).
_VEHICLE = load_vehicle()
AXLE_OVERRIDES: dict[str, dict[str, float]] = {"front": dict(_VEHICLE.tyre.front), "rear": dict(_VEHICLE.tyre.rear)}
STATIC_LOAD_N = {"front": _VEHICLE.static_axle_loads_n[0] / 2, "rear": _VEHICLE.static_axle_loads_n[1] / 2}
C_ALPHA_PER_TYRE_NPR = {"front": _VEHICLE.c_alpha_front_npr / 2, "rear": _VEHICLE.c_alpha_rear_npr / 2}

BASE = read_tir(default_tir_path()).coefficients
C = tyre.coefficient_array(BASE)
FZ0 = BASE["FNOMIN"]
#: The shipped set without its asymmetric offsets (shifts, conicity/ply-steer, sign-dependent curvature).
SYMMETRIC = tyre.coefficient_array(
    {**BASE, **{k: 0.0 for k in ("PHX1", "PHX2", "PVX1", "PVX2", "PEX4", "RHX1", "PHY1", "PHY2", "PVY1", "PVY2",
                                 "PEY3", "RHY1", "RHY2", "RBY3", "RVY1", "RVY2")}}
)


# --- an independent evaluation of the published MF 5.2 equations (Pacejka 2006 sec. 4.3.2, camber 0) ---------

def _mf(b: np.ndarray, c: np.ndarray | float, d: np.ndarray, e: np.ndarray, x: np.ndarray) -> np.ndarray:
    return d * np.sin(c * np.arctan(b * x - e * (b * x - np.arctan(b * x))))


def reference_forces(p: dict[str, float], fz: np.ndarray, kappa: np.ndarray, alpha: np.ndarray, mu: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(Fx, Fy) of MF 5.2 combined slip, vectorised, straight from the equations; LMUX = LMUY = mu."""
    q = {k: p.get(k, 0.0) for k in MF52_KEYS}
    eps = 1e-9
    fz, kappa, alpha, mu = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (fz, kappa, alpha, mu)))
    fz0 = q["FNOMIN"]
    dfz = (fz - fz0) / fz0
    # Fx0
    kx = kappa + q["PHX1"] + q["PHX2"] * dfz
    dx = (q["PDX1"] + q["PDX2"] * dfz) * mu * fz
    ex = np.minimum((q["PEX1"] + q["PEX2"] * dfz + q["PEX3"] * dfz**2) * (1 - q["PEX4"] * np.sign(kx)), 1.0)
    kxk = fz * (q["PKX1"] + q["PKX2"] * dfz) * np.exp(q["PKX3"] * dfz)
    fx0 = _mf(kxk / (q["PCX1"] * dx + eps), q["PCX1"], dx, ex, kx) + fz * (q["PVX1"] + q["PVX2"] * dfz) * mu
    # Fy0
    ay = alpha + q["PHY1"] + q["PHY2"] * dfz
    muy = (q["PDY1"] + q["PDY2"] * dfz) * mu
    dy = muy * fz
    ey = np.minimum((q["PEY1"] + q["PEY2"] * dfz) * (1 - q["PEY3"] * np.sign(ay)), 1.0)
    kya = q["PKY1"] * fz0 * np.sin(2 * np.arctan(fz / (q["PKY2"] * fz0 + eps)))
    fy0 = _mf(kya / (q["PCY1"] * dy + eps), q["PCY1"], dy, ey, ay) + fz * (q["PVY1"] + q["PVY2"] * dfz) * mu
    # Gxa
    bxa = q["RBX1"] * np.cos(np.arctan(q["RBX2"] * kappa))
    exa = np.minimum(q["REX1"] + q["REX2"] * dfz, 1.0)
    shxa = q["RHX1"]
    gxa = (np.cos(q["RCX1"] * np.arctan(bxa * (alpha + shxa) - exa * (bxa * (alpha + shxa) - np.arctan(bxa * (alpha + shxa)))))
           / np.cos(q["RCX1"] * np.arctan(bxa * shxa - exa * (bxa * shxa - np.arctan(bxa * shxa)))))
    # Gyk, SVyk
    shyk = q["RHY1"] + q["RHY2"] * dfz
    ks = kappa + shyk
    byk = q["RBY1"] * np.cos(np.arctan(q["RBY2"] * (alpha - q["RBY3"])))
    eyk = np.minimum(q["REY1"] + q["REY2"] * dfz, 1.0)
    gyk = (np.cos(q["RCY1"] * np.arctan(byk * ks - eyk * (byk * ks - np.arctan(byk * ks))))
           / np.cos(q["RCY1"] * np.arctan(byk * shyk - eyk * (byk * shyk - np.arctan(byk * shyk)))))
    dvyk = muy * fz * (q["RVY1"] + q["RVY2"] * dfz) * np.cos(np.arctan(q["RVY4"] * alpha))
    svyk = dvyk * np.sin(q["RVY5"] * np.arctan(q["RVY6"] * kappa))
    fx, fy = gxa * fx0, gyk * fy0 + svyk
    return np.where(fz > 0, fx, 0.0), np.where(fz > 0, fy, 0.0)


def _grid() -> tuple[np.ndarray, ...]:
    fz = np.linspace(0.5, 2.0, 7) * FZ0
    kappa = np.linspace(-1.0, 1.0, 41)
    alpha = np.radians(np.linspace(-20.0, 20.0, 41))
    mu = np.array([0.3, 1.0])
    return tuple(a.ravel() for a in np.meshgrid(fz, kappa, alpha, mu, indexing="ij"))


def _compiled(c: np.ndarray, fz: np.ndarray, kappa: np.ndarray, alpha: np.ndarray, mu: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    out = np.array([tyre.mf_combined(c, *args) for args in zip(fz, kappa, alpha, mu)])
    return out[:, 0], out[:, 1]


def _close(a: np.ndarray, b: np.ndarray, rel: float) -> bool:
    scale = np.maximum(np.abs(b), 1e-6 * FZ0)  # absolute floor at 1e-6 of the load scale near zero crossings
    return bool(np.all(np.abs(a - b) <= rel * scale))


@pytest.mark.parametrize("coeffs", [BASE, {**BASE, **AXLE_OVERRIDES["rear"]}], ids=["shipped", "rear-override"])
def test_compiled_formula_equals_independent_equations(coeffs: dict[str, float]) -> None:
    fz, kappa, alpha, mu = _grid()
    fx, fy = _compiled(tyre.coefficient_array(coeffs), fz, kappa, alpha, mu)
    rx, ry = reference_forces(coeffs, fz, kappa, alpha, mu)
    assert _close(fx, rx, 1e-9)
    assert _close(fy, ry, 1e-9)


def test_pure_slip_limits_and_published_file_values() -> None:
    for fz in (0.5 * FZ0, FZ0, 2 * FZ0):
        for k in (-0.3, 0.05, 0.6):
            assert tyre.mf_combined(C, fz, k, 0.0, 1.0)[0] == pytest.approx(tyre.mf_fx0(C, fz, k, 1.0), rel=1e-12)
        for a in (-0.2, 0.01, 0.3):
            fx_, fy_ = tyre.mf_combined(C, fz, 0.0, a, 1.0)
            assert fy_ == pytest.approx(tyre.mf_fy0(C, fz, a, 1.0), rel=1e-12)  # RVY6 = 0: no kappa-induced Fy
    # at FNOMIN (dfz = 0) the formula reduces to the file's coefficients
    assert tyre.slip_stiffness_n(C, FZ0) == pytest.approx(BASE["PKX1"] * FZ0, rel=1e-12)
    assert tyre.cornering_stiffness_npr(C, FZ0) == pytest.approx(
        abs(BASE["PKY1"]) * FZ0 * math.sin(2 * math.atan(1 / BASE["PKY2"])), rel=1e-12)
    k_pk = tyre.peak_slip_ratio(C, FZ0)
    assert tyre.mf_fx0(C, FZ0, k_pk, 1.0) == pytest.approx(FZ0 * (BASE["PDX1"] + BASE["PVX1"]), rel=1e-9)
    a_pk = tyre.peak_slip_angle_rad(C, FZ0)
    assert tyre.mf_fy0(C, FZ0, a_pk, 1.0) == pytest.approx(-FZ0 * BASE["PDY1"] + FZ0 * BASE["PVY1"], rel=1e-9)
    assert 0.1 < k_pk < 0.2 and math.radians(6) < a_pk < math.radians(14)
    assert tyre.mf_combined(C, 0.0, 0.1, 0.1, 1.0) == (0.0, 0.0)
    assert tyre.mf_fx0(C, -10.0, 0.1, 1.0) == 0.0 and tyre.mf_fy0(C, -10.0, 0.1, 1.0) == 0.0


def test_combined_slip_reduces_each_force() -> None:
    for fz in (0.5 * FZ0, FZ0, 1.5 * FZ0):
        for k in (0.03, 0.1, 0.3, -0.1, -0.5):
            fx0 = abs(tyre.mf_fx0(C, fz, k, 1.0))
            for a_deg in (2.0, 5.0, 10.0, -8.0):
                a = math.radians(a_deg)
                fx, fy = tyre.mf_combined(C, fz, k, a, 1.0)
                assert abs(fx) <= fx0 + 1e-9
                assert abs(fy) <= abs(tyre.mf_fy0(C, fz, a, 1.0)) + 1e-9
        # and the more of the other slip, the less force
        fy_by_kappa = [abs(tyre.mf_combined(C, fz, k, math.radians(6), 1.0)[1]) for k in (0.0, 0.05, 0.1, 0.2, 0.4)]
        assert fy_by_kappa == sorted(fy_by_kappa, reverse=True)


@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_mu_scales_the_peak(mu: float) -> None:
    for fz in (0.7 * FZ0, FZ0, 1.4 * FZ0):
        peak_x = lambda m: abs(tyre.mf_fx0(C, fz, tyre.peak_slip_ratio(C, fz, m), m))  # noqa: E731
        peak_y = lambda m: abs(tyre.mf_fy0(C, fz, tyre.peak_slip_angle_rad(C, fz, m), m))  # noqa: E731
        assert peak_x(mu) == pytest.approx(mu * peak_x(1.0), rel=0.02)  # exact but for SHx
        assert peak_y(mu) == pytest.approx(mu * peak_y(1.0), rel=0.02)
        assert tyre.peak_slip_angle_rad(C, fz, mu) < tyre.peak_slip_angle_rad(C, fz, 1.0)
    # the small-slip stiffness does not depend on mu
    h = 1e-7
    slope = lambda m: (tyre.mf_fy0(SYMMETRIC, FZ0, h, m) - tyre.mf_fy0(SYMMETRIC, FZ0, -h, m)) / (2 * h)  # noqa: E731
    assert slope(mu) == pytest.approx(slope(1.0), rel=1e-6)


def test_load_sensitivity_peak_mu_falls_with_load() -> None:
    assert BASE["PDY2"] < 0 and BASE["PDX2"] < 0
    loads = [0.5 * FZ0, FZ0, 1.5 * FZ0, 2 * FZ0]
    mu_y = [abs(tyre.mf_fy0(SYMMETRIC, fz, tyre.peak_slip_angle_rad(SYMMETRIC, fz), 1.0)) / fz for fz in loads]
    mu_x = [abs(tyre.mf_fx0(SYMMETRIC, fz, tyre.peak_slip_ratio(SYMMETRIC, fz), 1.0)) / fz for fz in loads]
    assert mu_y == sorted(mu_y, reverse=True) and mu_x == sorted(mu_x, reverse=True)
    # Kya = PKY1 Fz0 sin(2 atan(Fz / (PKY2 Fz0))) rises degressively to its maximum |PKY1| Fz0 at Fz = PKY2 Fz0
    fz_max = BASE["PKY2"] * FZ0
    ky = [tyre.cornering_stiffness_npr(C, f * fz_max) for f in (0.25, 0.5, 0.75, 1.0)]
    assert ky == sorted(ky) and ky[0] / 0.25 > ky[3]
    assert ky[3] == pytest.approx(abs(BASE["PKY1"]) * FZ0, rel=1e-12)
    assert tyre.cornering_stiffness_npr(C, 1.5 * fz_max) < ky[3]


def test_odd_symmetry_of_the_symmetric_set() -> None:
    for fz in (0.5 * FZ0, FZ0, 2 * FZ0):
        for k in (0.0, 0.02, 0.2, 0.9):
            for a in (0.0, 0.01, 0.1, 0.3):
                fx, fy = tyre.mf_combined(SYMMETRIC, fz, k, a, 1.0)
                fxm, fym = tyre.mf_combined(SYMMETRIC, fz, -k, -a, 1.0)
                assert fxm == pytest.approx(-fx, rel=1e-12, abs=1e-9)
                assert fym == pytest.approx(-fy, rel=1e-12, abs=1e-9)
                assert tyre.mf_combined(SYMMETRIC, fz, k, -a, 1.0)[0] == pytest.approx(fx, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("axle", ["front", "rear"])
def test_axle_overrides_match_the_vehicle_cornering_stiffness(axle: str) -> None:
    c = tyre.coefficient_array({**BASE, **AXLE_OVERRIDES[axle]})
    fz = STATIC_LOAD_N[axle]
    target = C_ALPHA_PER_TYRE_NPR[axle]
    assert tyre.cornering_stiffness_npr(c, fz) == pytest.approx(target, rel=0.01)
    h = 1e-6  # the formula's own slope at alpha = 0 (it includes the small shifts): within 3 %
    slope = -(tyre.mf_fy0(c, fz, h, 1.0) - tyre.mf_fy0(c, fz, -h, 1.0)) / (2 * h)
    assert slope == pytest.approx(target, rel=0.03)
    # the sign convention: positive slip angle, negative side force, like the plant's F_y = -C_alpha alpha
    assert tyre.mf_fy0(c, fz, math.radians(1.0), 1.0) < 0 < tyre.mf_fy0(c, fz, math.radians(-1.0), 1.0)
    assert tyre.mf_fx0(c, fz, 0.05, 1.0) > 0 > tyre.mf_fx0(c, fz, -0.05, 1.0)


def test_index_constants_follow_mf52_keys() -> None:
    for i, key in enumerate(MF52_KEYS):
        assert getattr(tyre, key) == i
    arr = tyre.coefficient_array({"PKY1": -3.0})
    assert arr.dtype == np.float64 and arr.shape == (len(MF52_KEYS),) and arr[tyre.PKY1] == -3.0
    assert np.count_nonzero(arr) == 1
    with pytest.raises(KeyError, match="PDY3"):
        tyre.coefficient_array({"PDY3": 1.0})


def test_jit_and_interpreted_agree(tmp_path: Path) -> None:
    snippet = (
        "import sys, numpy as np\n"
        "from sim import tyre\n"
        "from tvhil.config.tir import read_tir, default_tir_path\n"
        "c = tyre.coefficient_array(read_tir(default_tir_path()).coefficients)\n"
        "assert not hasattr(tyre.mf_combined, 'py_func'), 'JIT not disabled'\n"
        "g = [(fz, k, a, mu) for fz in (1900.0, 3800.0, 7600.0) for k in (-0.5, -0.05, 0.0, 0.08, 0.6)"
        " for a in (-0.3, -0.02, 0.0, 0.05, 0.2) for mu in (0.3, 1.0)]\n"
        "out = [tyre.mf_combined(c, *x) + (tyre.cornering_stiffness_npr(c, x[0]), tyre.slip_stiffness_n(c, x[0]))"
        " for x in g]\n"
        f"np.save({str(tmp_path / 'interp.npy')!r}, np.array(out))\n"
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    subprocess.run([sys.executable, "-c", snippet], check=True, env=env, cwd=Path(__file__).resolve().parents[1])
    interp = np.load(tmp_path / "interp.npy")
    assert hasattr(tyre.mf_combined, "py_func")  # compiled in this process
    g = [(fz, k, a, mu) for fz in (1900.0, 3800.0, 7600.0) for k in (-0.5, -0.05, 0.0, 0.08, 0.6)
         for a in (-0.3, -0.02, 0.0, 0.05, 0.2) for mu in (0.3, 1.0)]
    jit = np.array([tyre.mf_combined(C, *x) + (tyre.cornering_stiffness_npr(C, x[0]), tyre.slip_stiffness_n(C, x[0]))
                    for x in g])
    np.testing.assert_allclose(jit, interp, rtol=1e-12, atol=1e-9)


# --- the .tir reader ----------------------------------------------------------------------------------------------

def test_reads_the_shipped_file() -> None:
    data = read_tir(default_tir_path())
    assert set(data.coefficients) == set(MF52_KEYS)
    assert data.coefficients["FNOMIN"] == 3800.0 and data.coefficients["UNLOADED_RADIUS"] == 0.376
    assert data.coefficients["PKY1"] == -12.536 and data.coefficients["RVY4"] == -9.6324e-05
    assert len(data.ignored) == len(set(data.ignored))
    for entry in ("[MODEL]", "[UNITS]", "[SHAPE]", "[SCALING_COEFFICIENTS]", "[ALIGNING_COEFFICIENTS]",
                  "[OVERTURNING_COEFFICIENTS]", "[ROLLING_COEFFICIENTS]", "[LATERAL_COEFFICIENTS] PDY3",
                  "[LATERAL_COEFFICIENTS] PKY3", "[LONGITUDINAL_COEFFICIENTS] PTX1", "[DIMENSION] WIDTH"):
        assert entry in data.ignored
    assert not any("PKY1" in e or "FNOMIN" in e for e in data.ignored)


def _write(tmp_path: Path, text: str, name: str = "tyre.tir", encoding: str = "utf-8") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode(encoding))
    return p


def test_reader_tolerates_comments_quotes_case_and_notation(tmp_path: Path) -> None:
    p = _write(tmp_path, (
        "!: supplier header - \u00e9t\u00e9\n"
        "$--------------------------------------------------------model\n"
        "[MODEL]\n"
        "FITTYP = 6\n"
        "TYRESIDE = 'LEFT'   $ mounted side\n"
        "PROPERTY_FILE_FORMAT = 'MF_05'\n"
        "\n"
        "[ vertical ]\n"
        "fnomin = 4.0E+03 ! nominal load\n"
        "[LATERAL_COEFFICIENTS]\n"
        "  pky1   =   -1.2E+01   $ '$' inside a comment\n"
        "PKY2=1.5\n"
        "PDY1 = 1.0D0\n"
        "PDY3 = 'whatever'\n"
    ), encoding="latin-1")
    data = read_tir(p)
    assert data.coefficients == {"FNOMIN": 4000.0, "PKY1": -12.0, "PKY2": 1.5, "PDY1": 1.0}
    assert data.ignored == ("[MODEL]", "[LATERAL_COEFFICIENTS] PDY3")
    arr = tyre.coefficient_array(data.coefficients)  # the missing ones are 0
    assert arr[tyre.PCY1] == 0.0 and arr[tyre.PKY1] == -12.0
    assert tyre.mf_fy0(arr, 4000.0, 0.1, 1.0) == 0.0  # PCY1 = 0: no force, no division by zero


@pytest.mark.parametrize(
    "body, line, needle",
    [
        ("[VERTICAL]\nFNOMIN = 4000\n[LATERAL_COEFFICIENTS]\nPKY1 = 'abc'\n", 4, "LATERAL_COEFFICIENTS PKY1 = 'abc' is not a number"),
        ("$ c\nPKY1 = -12\n[LATERAL_COEFFICIENTS]\n", 2, "'PKY1' before any [SECTION]"),
        ("[LATERAL_COEFFICIENTS]\nPKY1 -12\n", 2, "expected KEY = value"),
        ("[LONGITUDINAL_COEFFICIENTS]\nPCX1 = 1.5\nPCX1 = 1.6\n", 3, "given twice"),
        ("[LONGITUDINAL_COEFFICIENTS]\nPKX1 = 1.2.3\n", 2, "is not a number"),
        ("[LONGITUDINAL_COEFFICIENTS]\nPKX1 = nan\n", 2, "is not a number"),
        ("[LONGITUDINAL_COEFFICIENTS]\nPDX1 = 1e999\n", 2, "PDX1 = 1e999 is not a finite number"),
        ("[DIMENSION]\nUNLOADED_RADIUS = -1\n", 2, "UNLOADED_RADIUS = -1 is not physical (must be in (0.05, 2] m)"),
    ],
)
def test_malformed_file_names_file_and_line(tmp_path: Path, body: str, line: int, needle: str) -> None:
    p = _write(tmp_path, body)
    with pytest.raises(ConfigError) as exc:
        read_tir(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}:{line}: ")
    assert needle in msg
    assert "\n" not in msg


def test_missing_or_binary_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        read_tir(tmp_path / "nope.tir")
    with pytest.raises(ConfigError, match="is a directory"):
        read_tir(tmp_path)
    with pytest.raises(ConfigError, match="not a text file"):
        read_tir(_write(tmp_path, "\x00\x01"))


def test_coefficients_from_table() -> None:
    assert coefficients_from_table({"PKY1": -20, "pdx1": 1.1}, "car.toml [tyre.rear]") == {"PKY1": -20.0, "PDX1": 1.1}
    with pytest.raises(ConfigError, match=r"car.toml \[tyre.rear\]: unknown tyre coefficient 'PKY9'"):
        coefficients_from_table({"PKY9": 1.0}, "car.toml [tyre.rear]")
    with pytest.raises(ConfigError, match="key 'PKY1' must be a finite number, got str"):
        coefficients_from_table({"PKY1": "stiff"}, "car.toml [tyre.rear]")
    with pytest.raises(ConfigError, match="must be a finite number, got bool"):
        coefficients_from_table({"PKY1": True}, "car.toml")


# --- the CLI ------------------------------------------------------------------------------------------------------

def test_cli_json_grid(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["model", "tyre", "--json", "--fz", "3000,5000", "--kappa", "0,0.1", "--alpha-deg", "0,5"])
    out, _ = capsys.readouterr()
    assert code == 0
    doc = json.loads(out)
    points = doc["points"]
    assert len(points) == 8
    for p in points:
        assert set(p) == {"fz_n", "kappa", "alpha_rad", "fx_n", "fy_n"}
        # without --tyre: the default car's rear (driven) tyre
        fx, fy = tyre.mf_combined(tyre.coefficient_array(AXLE_OVERRIDES["rear"]), p["fz_n"], p["kappa"], p["alpha_rad"], 1.0)
        assert (p["fx_n"], p["fy_n"]) == pytest.approx((fx, fy), rel=1e-12)
    assert {(p["fz_n"], p["kappa"], round(math.degrees(p["alpha_rad"]), 9)) for p in points} == {
        (fz, k, a) for fz in (3000.0, 5000.0) for k in (0.0, 0.1) for a in (0.0, 5.0)}
    assert [s["fz_n"] for s in doc["loads"]] == [3000.0, 5000.0]


def test_cli_table_default_sweep_and_tyre_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "tyre"]) == 0
    out, _ = capsys.readouterr()
    assert "fy_n" in out and len(out.strip().splitlines()) > 20
    tir = _write(tmp_path, "[VERTICAL]\nFNOMIN = 4000\n[LATERAL_COEFFICIENTS]\nPCY1 = 1.3\nPDY1 = 1\nPKY1 = -15\nPKY2 = 1.5\n")
    assert main(["model", "tyre", "--tyre", str(tir), "--alpha-deg", "4", "--json"]) == 0
    doc = json.loads(capsys.readouterr()[0])
    assert doc["fnomin_n"] == 4000.0 and doc["points"][0]["fy_n"] < 0 and doc["points"][0]["fx_n"] == 0.0


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--kappa", "a,b"], "--kappa"),
        (["--fz", "-100"], "--fz"),
        (["--mu", "0"], "--mu"),
        (["--mu", "-1"], "--mu"),
        (["--tyre", "/does/not/exist.tir"], "file not found"),
        (["--vehicle", "/does/not/exist.toml"], "file not found"),
        (["--alpha-deg", "1,,2"], "--alpha-deg"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["model", "tyre", *argv])
    _, err = capsys.readouterr()
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_cli_bad_tir_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tir = _write(tmp_path, "[LATERAL_COEFFICIENTS]\nPKY1 = 'abc'\n")
    assert main(["model", "tyre", "--tyre", str(tir)]) == 2
    err = capsys.readouterr()[1]
    assert f"{tir}:2: LATERAL_COEFFICIENTS PKY1 = 'abc' is not a number" in err
    tir0 = _write(tmp_path, "[LATERAL_COEFFICIENTS]\nPKY1 = -10\n", name="nofz.tir")
    assert main(["model", "tyre", "--tyre", str(tir0)]) == 2
    assert "FNOMIN must be > 0" in capsys.readouterr()[1]


def test_cli_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "tyre.png"
    assert main(["model", "tyre", "--plot", str(out), "--fz", "3000,5000", "--kappa", "0,0.1"]) == 0
    capsys.readouterr()
    assert out.stat().st_size > 10000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- a set that cannot carry a car ---------------------------------------------------------------------------------

def _shipped_without(key: str, value: str | None) -> str:
    """The shipped .tir with ``key``'s line removed (``value`` None) or its value replaced."""
    out = []
    for line in default_tir_path().read_text(encoding="latin-1").splitlines():
        if line.split("=")[0].strip().upper() == key:
            if value is None:
                continue
            line = f"{key} = {value}"
        out.append(line)
    return "\n".join(out) + "\n"


def test_the_shipped_set_is_drivable() -> None:
    check_drivable(read_tir(default_tir_path()).coefficients, "shipped")  # raises nothing
    assert {k for k, _, _ in DRIVABLE} <= set(MF52_KEYS)


@pytest.mark.parametrize("key, value, needle", [
    ("FNOMIN", None, "FNOMIN (the nominal load, N) is missing"),
    ("FNOMIN", "-3800", "FNOMIN (the nominal load, N) must be > 0, got -3800"),
    ("PCX1", "0", "PCX1 (the longitudinal shape factor) must be > 0, got 0"),
    ("PDX1", None, "PDX1 (the longitudinal friction) is missing"),
    ("PKX1", "0", "PKX1 (the longitudinal slip stiffness) must be non-zero"),
    ("PCY1", None, "PCY1 (the lateral shape factor) is missing"),
    ("PDY1", "0.0", "PDY1 (the lateral friction) must be non-zero"),
    ("PKY1", None, "PKY1 (the cornering stiffness) is missing"),
    ("PKY2", "-1.4", "PKY2 (the load of the cornering stiffness's peak, in FNOMIN) must be > 0"),
])
def test_a_set_that_cannot_carry_a_car_is_one_error_line_before_any_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], key: str, value: str | None, needle: str,
) -> None:
    """Each of these at 0 (a coefficient missing from a file is 0) divides by zero or leaves a direction without
    force: the simulated car's state turned NaN and ``tvhil simulate --tyre`` ended in a traceback from the
    sensors' quantisation. Now: exit status 2, one line naming the file and the coefficient, nothing written."""
    tir = _write(tmp_path, _shipped_without(key, value))
    out = tmp_path / "run.csv"
    code = main(["simulate", "step-steer", "--duration", "0.5", "--tyre", str(tir), "--out", str(out)])
    err = capsys.readouterr()[1]
    assert code == 2 and f"tvhil: error: {tir}: {needle}" in err, err
    assert "Traceback" not in err and len([ln for ln in err.splitlines() if "error" in ln]) == 1
    assert not out.exists()
    # a vehicle file's tyre is held to the same, per axle (the shipped file sets FNOMIN and PKY1 per axle itself)
    if key in ("FNOMIN", "PKY1"):
        return
    car = tmp_path / "car.toml"
    text = default_vehicle_path().read_text()
    assert 'tir = "tyre_mf52.tir"' in text
    car.write_text(text.replace('tir = "tyre_mf52.tir"', f'tir = "{tir}"'))
    with pytest.raises(ConfigError, match=rf"{car}: the front tyre: {re.escape(needle)}"):
        load_vehicle(car)


def test_model_tyre_still_evaluates_a_partial_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``tvhil model tyre`` inspects a curve of any set: a lateral-only file has no longitudinal force, no error."""
    tir = _write(tmp_path, "[VERTICAL]\nFNOMIN = 4000\n[LATERAL_COEFFICIENTS]\nPCY1 = 1.3\nPDY1 = 1\nPKY1 = -15\nPKY2 = 1.5\n")
    assert main(["model", "tyre", "--tyre", str(tir), "--kappa", "0.1", "--json"]) == 0
    assert json.loads(capsys.readouterr()[0])["points"][0]["fx_n"] == 0.0


def test_a_per_axle_override_that_leaves_no_tyre_names_the_axle(tmp_path: Path) -> None:
    car = tmp_path / "car.toml"
    car.write_text(default_vehicle_path().read_text().replace("PKY1 = -20.66", "PKY1 = 0.0"))
    with pytest.raises(ConfigError, match=rf"{car}: the rear tyre: PKY1 \(the cornering stiffness\) must be non-zero"):
        load_vehicle(car)
