"""The MPC's compiled per-cycle kernel (tvhil/control/mpc_kernel.py): compiled in the tests' own process, the same
numbers as the same source run by the interpreter (NUMBA_DISABLE_JIT=1; the run also goes through the Kalman
filter's compiled 2 x 2 ZOH), NaN carried to the solver's checks, and compiled by the constructor (no control cycle
compiles)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np

from tvhil.control import mpc_kernel
from tvhil.control.estimator import zoh_2x2
from tvhil.control.loads import WheelBounds
from tvhil.control.mpc import MpcController
from tvhil.config.vehicle import VehicleParams

#: a closed loop of the MPC beyond the friction limit of the linear car (bounds, slack and extrapolation active)
_SNIPPET = """
import json, math
from tvhil.lab.bench.controller import LinearVehicle, sine_with_dwell
from tvhil.control.mpc import MpcController
from tvhil.config.vehicle import load_vehicle
p = load_vehicle()
ctl = MpcController(p, horizon=12)
car = LinearVehicle(p, 22.0, 0.01, seed=3)
out = {"t_rl": [], "t_rr": [], "iters": []}
for k in range(250):
    sw = sine_with_dwell(k * 0.01 - 0.2, math.radians(200.0))
    o = ctl.step(car.measure(k * 0.01, sw, 900.0))
    car.step(o.torque_rl_nm, o.torque_rr_nm, sw)
    out["t_rl"].append(o.torque_rl_nm); out["t_rr"].append(o.torque_rr_nm); out["iters"].append(o.status.solver_iterations)
qp = ctl.qp
out.update(q=qp.q.tolist(), l=[max(v, -1e30) for v in qp.l], u=[min(v, 1e30) for v in qp.u],
           r_ref=ctl.data.r_ref.tolist(), box_lo=ctl.data.box_lo.ravel().tolist())
print(json.dumps(out))
"""


def _run(disable_jit: bool) -> dict[str, list[float]]:
    env = dict(os.environ, NUMBA_DISABLE_JIT="1" if disable_jit else "0")
    res = subprocess.run([sys.executable, "-c", _SNIPPET], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    out: dict[str, list[float]] = json.loads(res.stdout)
    return out


def test_kernels_are_compiled_in_process() -> None:
    """The tests' own process runs the compiled kernels (and the Kalman filter's ZOH) unless NUMBA_DISABLE_JIT is
    set."""
    jit = os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")
    for fn in (mpc_kernel.horizon_targets, mpc_kernel.torque_boxes, mpc_kernel.qp_vectors, mpc_kernel.cold_start,
               zoh_2x2):
        assert hasattr(fn, "signatures") == jit


def test_constructor_compiles_every_kernel(params: VehicleParams) -> None:
    """After construction each kernel has its compiled signature: the first ACTIVE cycle compiles nothing."""
    if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        return
    MpcController(params, horizon=5)
    for fn in (mpc_kernel.horizon_targets, mpc_kernel.torque_boxes, mpc_kernel.qp_vectors, mpc_kernel.cold_start):
        assert len(getattr(fn, "signatures")) >= 1


def test_compiled_kernel_equals_the_interpreted_source() -> None:
    """250 closed-loop cycles at and beyond the limit: the same torques, iteration counts and final QP vectors from
    the compiled kernels and from the interpreter (to 1e-9: LLVM may contract a * b + c into one rounding)."""
    interpreted = _run(True)
    compiled = _run(False)
    assert compiled["iters"] == interpreted["iters"]
    for key, values in interpreted.items():
        np.testing.assert_allclose(compiled[key], values, rtol=1e-9, atol=1e-9, err_msg=key)


def test_a_nan_bound_reaches_the_qp_and_falls_back(params: VehicleParams) -> None:
    """A NaN in a static torque bound propagates into the horizon's boxes and the QP's bounds (as numpy's minimum
    did), so the solver's checks refuse the data and the cycle falls back to the LQR command."""
    ctl = MpcController(params, horizon=6)
    b = WheelBounds(motor_lo=(math.nan, -500.0), motor_hi=(500.0, 500.0), power=(500.0, 500.0),
                    friction=(800.0, 800.0), rate_lo=(-100.0, -100.0), rate_hi=(100.0, 100.0),
                    t_min=(-100.0, -100.0), t_max=(100.0, 100.0), rate_reconciled=(False, False))
    ctl._fill_stage(ctl.data, 20.0, (0.0, 0.0), 0.01, 200.0, b)
    ctl.qp.fill_vectors(ctl.data)
    assert np.isnan(ctl.data.box_lo[1:, 0]).all() and np.isfinite(ctl.data.box_lo[:, 1]).all()
    assert np.isnan(ctl.qp.l[ctl.qp.r_box + 2]).item()
    sol = ctl.solver.solve(ctl.qp.q, ctl.qp.l, ctl.qp.u)
    assert sol.code.name == "NAN_INPUT"
