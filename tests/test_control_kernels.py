"""The controller's compiled estimators (sideslip observer, friction estimate, rear wheels, Kalman filter, traction
control): compiled in the tests' own process, compiled or loaded by their constructors (no control cycle compiles),
and the same numbers from the compiled kernels as from the same source run by the interpreter (NUMBA_DISABLE_JIT=1).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tvhil import numba_cache
from tvhil.control import estimator, friction, sideslip, traction, wheels
from tvhil.control.controller import TorqueVectoringController
from tvhil.control.exact_math import py_hypot
from tvhil.config.vehicle import VehicleParams

#: every compiled step function of the estimators
KERNELS = (sideslip.observer_step, friction.friction_step, wheels._observer_step, estimator.kalman_step,
           estimator._speed_estimate, traction.traction_step)

#: closed loops on the simulated car that reach the estimators' branches: a step steer sliding on mu 0.3 (the
#: observer's slide, the friction estimate's lateral and limit candidates), a launch on mu 0.3 (wheel spin: traction
#: control and the wheels' candidates) and a brake in a turn on mu 0.5 (regen at the limit)
_SNIPPET = """
import json
from tvhil.lab.batch import simulate
from sim.schedule import RoadFriction
from tvhil.control.factory import make_controller
from tvhil.config.vehicle import load_vehicle
p = load_vehicle()
out = {}
for name, maneuver, kph, mu in (("step", "step-steer", 80.0, "0.3"), ("launch", "launch", 0.0, "0.3"),
                                ("brake", "brake-in-turn", 60.0, "0.5")):
    ctl = make_controller("lqr", p, mu=1.0)
    rows = []
    def logged(inputs, step=ctl.step, rows=rows):
        o = step(inputs)
        s = o.status
        rows.append([o.torque_rl_nm, o.torque_rr_nm, s.mu_est, s.beta_est_rad, s.vy_est_mps, s.t_min_nm[0],
                     s.t_max_nm[1], float(s.mode)])
        return o
    ctl.step = logged
    simulate(p, maneuver, kph / 3.6, ctl, mu=RoadFriction.parse(mu, "mu"), sensor_seed=5)
    out[name] = rows
print(json.dumps(out))
"""


def _jit_enabled() -> bool:
    return os.environ.get("NUMBA_DISABLE_JIT", "0") in ("", "0")


def _run(disable_jit: bool) -> dict[str, list[list[float]]]:
    env = dict(os.environ, NUMBA_DISABLE_JIT="1" if disable_jit else "0")
    res = subprocess.run([sys.executable, "-c", _SNIPPET], capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    out: dict[str, list[list[float]]] = json.loads(res.stdout)
    return out


def test_kernels_are_compiled_in_process() -> None:
    """The tests' own process runs the compiled kernels unless NUMBA_DISABLE_JIT is set."""
    for fn in KERNELS:
        assert hasattr(fn, "signatures") == _jit_enabled(), fn


def test_the_constructor_compiles_every_kernel(params: VehicleParams) -> None:
    """After the controller's construction every estimator kernel has its compiled signature: the first cycle
    compiles nothing (a compile takes seconds: a real-time loop would miss its deadlines)."""
    if not _jit_enabled():
        pytest.skip("NUMBA_DISABLE_JIT is set: nothing is compiled")
    TorqueVectoringController(params)
    for fn in KERNELS:
        assert len(getattr(fn, "signatures")) >= 1, fn


def _dispatchers() -> dict[str, Any]:
    """Every numba-compiled function of the controller's modules, by qualified name."""
    import importlib
    import pkgutil

    import tvhil.control
    from numba.core.registry import CPUDispatcher

    out: dict[str, Any] = {}
    names = [f"tvhil.control.{m.name}" for m in pkgutil.iter_modules(tvhil.control.__path__)] + ["tvhil.control.linear"]
    for name in names:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher):
                out[f"{obj.py_func.__module__}.{obj.py_func.__qualname__}"] = obj
    return out


def signatures_after_cycles(estimates: str) -> tuple[dict[str, int], dict[str, int]]:
    """Compiled signatures of every kernel after the controller's construction and after 450 cycles: 1.5 s straight
    ahead (the sensor offsets' straight-driving learning starts after 1 s), then a sine with dwell beyond the limit
    (every estimator's path; ``estimates="off"``: as examples/controllers/estimates-off.toml). Run in a fresh process
    (what an earlier test compiled would hide a miss)."""
    from tvhil.lab.bench.controller import LinearVehicle, sine_with_dwell
    from tvhil.control.config import load_controller_config
    from tvhil.config.vehicle import load_vehicle

    params = load_vehicle()
    cfg = load_controller_config()
    if estimates == "off":
        cfg = cfg.with_overrides({"estimation.friction": False, "estimation.sideslip_observer": False,
                                  "estimation.envelope": False, "estimation.traction": False})
    ctl = TorqueVectoringController(params, cfg)
    before = {name: len(fn.signatures) for name, fn in _dispatchers().items()}
    car = LinearVehicle(params, 25.0, 0.01, seed=2)
    for k in range(450):
        sw = sine_with_dwell(k * 0.01 - 1.5, math.radians(220.0))
        out = ctl.step(car.measure(k * 0.01, sw, 800.0))
        car.step(out.torque_rl_nm, out.torque_rr_nm, sw)
    return before, {name: len(fn.signatures) for name, fn in _dispatchers().items()}


@pytest.mark.parametrize("estimates", ["on", "off"])
def test_no_control_cycle_compiles(estimates: str) -> None:
    """In a fresh process, control cycles after the construction add no compiled signature to any kernel: nothing
    compiles, and nothing loads from numba's cache, inside a control cycle (a compile stalls it for seconds)."""
    if not _jit_enabled():
        pytest.skip("NUMBA_DISABLE_JIT is set: nothing is compiled")
    code = ("import json, tests.test_control_kernels as t; "
            f"print(json.dumps(t.signatures_after_cycles({estimates!r})))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         cwd=Path(__file__).resolve().parents[1])
    assert res.returncode == 0, res.stderr[-2000:]
    before, after = json.loads(res.stdout.splitlines()[-1])
    assert after == before


def test_compiled_estimators_equal_the_interpreted_source() -> None:
    """Three closed loops at the limit (a slide, a spin, braking in a turn), every cycle: the same torques, friction
    estimate, sideslip, vy and torque box, bit for bit, compiled and interpreted (the kernels use CPython's hypot,
    :mod:`tvhil.control.exact_math`, so nothing differs by a rounding)."""
    interpreted = _run(True)
    compiled = _run(False)
    assert compiled.keys() == interpreted.keys()
    for name, rows in interpreted.items():
        a, b = np.asarray(compiled[name]), np.asarray(rows)
        assert a.shape == b.shape and a.shape[0] > 100, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    # the loops did reach the limit: the slide and the spin lowered the friction estimate
    assert min(r[2] for r in compiled["step"]) < 0.6
    assert max(abs(r[3]) for r in compiled["step"]) > math.radians(1.0)


def test_hypot_is_cpythons() -> None:
    """The compiled step's hypotenuse is CPython's ``math.hypot`` to the last bit (libm's differs for ~0.6 % of
    inputs), including the specials and the subnormal range."""
    rng = np.random.default_rng(1)
    xy = rng.normal(0.0, 1.0, (20000, 2)) * 10.0 ** rng.integers(-320, 300, (20000, 1))
    specials = [0.0, -0.0, math.inf, -math.inf, math.nan, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 3.0]
    pairs = [(float(a), float(b)) for a, b in xy] + [(a, b) for a in specials for b in specials]
    for a, b in pairs:
        h = math.hypot(a, b)
        assert py_hypot(a, b) == h or (math.isnan(h) and math.isnan(py_hypot(a, b))), (a, b)


def test_the_cache_folder_follows_every_kernel_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """numba checks a cached kernel against its own file only: the cache folder is named by all the kernels' sources,
    so an edit of a callee's file (a filter the friction kernel calls) compiles afresh; the user's NUMBA_CACHE_DIR
    wins; old folders are pruned to the last three."""
    src = tmp_path / "src"
    src.mkdir()
    (src / "filters.py").write_text("x = 1\n")
    (src / "friction.py").write_text("y = 2\n")
    monkeypatch.setattr(numba_cache, "_SOURCES", (src,))
    monkeypatch.setattr(numba_cache, "_writable_base", lambda: tmp_path / "cache")
    before = numba_cache.source_fingerprint()
    assert numba_cache.source_fingerprint() == before
    os.utime(src / "filters.py", ns=(1, 1_000_000_000))
    assert numba_cache.source_fingerprint() != before
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    numba_cache.configure_numba_cache()
    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "mine")
    folders = []
    for k in range(6):
        monkeypatch.delenv("NUMBA_CACHE_DIR")
        (src / "filters.py").write_text(f"x = {k}{k}\n")
        numba_cache.configure_numba_cache()
        folders.append(Path(os.environ["NUMBA_CACHE_DIR"]))
        os.utime(folders[-1], ns=(k * 10**9, k * 10**9))
    assert len(set(folders)) == 6 and all(f.parent == tmp_path / "cache" for f in folders)
    left = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert folders[-1].name in left and len(left) == 4
