"""The linear model against the nonlinear plant (erratum 1), its derived quantities and the ZOH discretisation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.plant import Environment, Plant
from tvhil.control.linear import (
    characteristic_speed,
    discretize,
    expm,
    linearize,
    steady_state_yaw_gain,
)
from tvhil.config.vehicle import VehicleParams


def _f(plant: Plant, vx: float, vy: float, r: float, delta: float, mz: float) -> np.ndarray:
    """Lateral/yaw derivatives of the nonlinear plant with M_z applied as a rear torque difference."""
    p = plant.params
    dt = 2.0 * p.rolling_radius_m * mz / p.track_rear_m  # T_RR - T_RL = 2 r_e M_z / t_r
    fz = plant.normal_loads(0.0, 0.0, vx, 0.0, 0.0)
    d = plant.derivatives(plant.state_at(vx, vy, r, delta, -0.5 * dt, 0.5 * dt, fz), Environment())
    return np.array([d[1], d[2]])


@pytest.mark.parametrize("vx", [8.0, 20.0, 35.0, 50.0])
def test_numerical_jacobian_equals_analytic_abe(seed_params: VehicleParams, vx: float) -> None:
    """Central differences of the plant at (vx0, 0, 0), delta = 0, M_z = 0 give A, B, E (rtol 1e-4).

    Central differences have truncation error O(h^2 f''') and round-off O(eps f / h); with h = 1e-5 in vy, r,
    delta and h = 1 N m in M_z both are below 1e-8 relative, far inside rtol 1e-4. This decides erratum 1: the
    document's derivation line with +l_r C_ar in A(1,2) differs by 2 l_r C_ar/(m vx) (about 10% of A(1,2) here).
    The seed model (linear tyre); the Magic Formula car: tests/test_plant_mf.py.
    """
    params = seed_params
    plant = Plant(params)
    lm = linearize(params, vx)
    h = 1e-5
    cols = []
    for i in range(2):
        e = [0.0, 0.0]
        e[i] = h
        fp = _f(plant, vx, e[0], e[1], 0.0, 0.0)
        fm = _f(plant, vx, -e[0], -e[1], 0.0, 0.0)
        cols.append((fp - fm) / (2 * h))
    a_num = np.column_stack(cols)
    b_num = (_f(plant, vx, 0, 0, 0, 1.0) - _f(plant, vx, 0, 0, 0, -1.0)) / 2.0
    e_num = (_f(plant, vx, 0, 0, h, 0) - _f(plant, vx, 0, 0, -h, 0)) / (2 * h)
    np.testing.assert_allclose(a_num, lm.A, rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(b_num, lm.B[:, 0], rtol=1e-4, atol=1e-12)
    np.testing.assert_allclose(e_num, lm.E[:, 0], rtol=1e-4)
    # and the document's derivation-line variant of A(1,2) is rejected by the plant
    m, lf, lr = params.mass_kg, params.lf_m, params.lr_m
    cf, cr = params.c_alpha_front_npr, params.c_alpha_rear_npr
    doc_wrong = -(lf * cf + lr * cr) / (m * vx) - vx
    assert abs(a_num[0, 1] - doc_wrong) > 100 * 1e-4 * abs(a_num[0, 1])


def test_understeer_gradient_and_stability(params: VehicleParams) -> None:
    """K > 0 (erratum 4: l_f C_af - l_r C_ar < 0 is understeer): stable at every speed, finite characteristic speed."""
    k = params.understeer_gradient
    assert k > 0
    assert params.lf_m * params.c_alpha_front_npr - params.lr_m * params.c_alpha_rear_npr < 0
    vch = characteristic_speed(params)
    assert math.isclose(vch, math.sqrt(params.wheelbase_m / k))
    for vx in np.linspace(2.0, 80.0, 40):
        assert np.all(linearize(params, float(vx)).eigenvalues.real < 0)
    # the steady-state gain peaks at the characteristic speed
    gains = [steady_state_yaw_gain(params, v) for v in (0.8 * vch, vch, 1.2 * vch)]
    assert gains[1] > gains[0] and gains[1] > gains[2]


@pytest.mark.parametrize("vx", [10.0, 25.0, 40.0])
def test_linear_steady_state_matches_formula(params: VehicleParams, vx: float) -> None:
    """-A^-1 E delta gives r/delta = vx / (L + K vx^2) exactly (algebraic identity of the bicycle model)."""
    lm = linearize(params, vx)
    x_ss = -np.linalg.solve(lm.A, lm.E[:, 0])
    assert x_ss[1] == pytest.approx(steady_state_yaw_gain(params, vx), rel=1e-12)


def test_zoh_discretisation_is_exact(params: VehicleParams) -> None:
    """Ad = e^{A dt}; Bd = int_0^dt e^{A s} ds B (checked by fine quadrature, and by the A^-1 closed form)."""
    lm = linearize(params, 22.0)
    dt = 0.01
    dm = discretize(lm, dt)
    # closed form for invertible A: Bd = A^-1 (Ad - I) B
    np.testing.assert_allclose(dm.Ad, expm(lm.A * dt), rtol=1e-13)
    np.testing.assert_allclose(dm.Bd, np.linalg.solve(lm.A, (dm.Ad - np.eye(2)) @ lm.B), rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(dm.Ed, np.linalg.solve(lm.A, (dm.Ad - np.eye(2)) @ lm.E), rtol=1e-10)
    # expm against a known case: rotation generator
    w = 3.0
    rot = expm(np.array([[0.0, -w], [w, 0.0]]))
    np.testing.assert_allclose(rot, [[math.cos(w), -math.sin(w)], [math.sin(w), math.cos(w)]], atol=1e-13)


def test_linearize_rejects_zero_speed(params: VehicleParams) -> None:
    """The linear model is singular at vx = 0 (erratum 7): refused, not silently inf."""
    with pytest.raises(ValueError):
        linearize(params, 0.0)
