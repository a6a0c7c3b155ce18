"""The maneuver suite: each (maneuver, mu, controller) run in lockstep batch mode, with its KPIs.
Design notes: docs/design/lab.md."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

from tvhil.lab.batch import SimResult, simulate
from sim.maneuvers import Maneuver
from sim.scenario import Scenario
from tvhil.lab import kpi
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.trace import Trace

SUITE_MANEUVERS = ("step-steer", "sine-with-dwell", "ramp-steer", "double-lane-change")
SUITE_MU = (1.0, 0.5)


@dataclass(frozen=True)
class Case:
    """One run of the suite: the road's ``mu``; ``controller_mu`` the controller's prior friction for the run (None:
    its configuration's, as on a car; the controller estimates the road's online). A given value is a test option;
    with the friction estimate switched off it is an oracle."""

    maneuver: str
    mu: float
    controller: str
    speed_kph: float = 80.0
    controller_mu: float | None = None

    @property
    def name(self) -> str:
        """File-name friendly identifier."""
        told = "" if self.controller_mu is None else f"_assumes{self.controller_mu:g}"
        return f"{self.maneuver}_mu{self.mu:g}_{self.controller}{told}"



def suite(maneuvers: Iterable[str] = SUITE_MANEUVERS, mus: Iterable[float] = SUITE_MU,
          controllers: Iterable[str] = ("off", "lqr"), speed_kph: float = 80.0,
          controller_mu: float | None = None) -> list[Case]:
    """Every combination, in a stable order (``controller_mu``: every controller's prior; None: its configuration's)."""
    return [Case(m, mu, c, speed_kph, controller_mu) for m in maneuvers for mu in mus for c in controllers]


def run_case(params: VehicleParams, case: Case, controller_config: Any = None, sensor_seed: int | None = None) -> SimResult:
    """Simulate one case (batch lockstep: the controller is called every 10 ms on the car's sensor values, their
    noise seeded by ``sensor_seed``, default the vehicle file's)."""
    from tvhil.control.factory import make_controller

    sc = Scenario.from_options(params, case.maneuver, case.speed_kph, mu=f"{case.mu:g}")
    ctrl = make_controller(case.controller, params, controller_config, mu=case.controller_mu)
    return simulate(params, sc.maneuver, sc.speed_mps, ctrl, mu=sc.mu, grade=sc.grade, wind=sc.wind,
                    sensor_seed=sensor_seed)


def case_kpis(params: VehicleParams, case: Case, res: SimResult) -> dict[str, Any]:
    """KPIs of one run (see :mod:`tvhil.lab.kpi`)."""
    return trace_kpis(params, case, res.trace, res.maneuver)


#: below this speed |(vx, vy)| the sideslip angle is not a measure of stability (a launch's first metre, a stop)
SIDESLIP_MIN_SPEED_MPS = 3.0


def peak_sideslip_deg(tr: Trace) -> float:
    """Largest |beta| where the car moves at SIDESLIP_MIN_SPEED_MPS or faster, deg (0 if it never does): at walking
    pace atan(vy / vx) of a car rolling on with a few mm/s of vy reads tens of degrees."""
    fast = np.hypot(tr["vx_mps"], tr["vy_mps"]) >= SIDESLIP_MIN_SPEED_MPS
    return math.degrees(float(np.max(np.abs(tr["beta_rad"][fast])))) if fast.any() else 0.0


def trace_kpis(params: VehicleParams, case: Case, tr: Trace, man: Maneuver) -> dict[str, Any]:
    """KPIs of a finished run's trace (batch or over CAN)."""
    t = tr["t_s"]
    r = tr["r_rps"]
    r_ref = kpi.reference_yaw_rate(params, t, tr["delta_rad"], tr["vx_mps"], case.mu)
    win = t >= man.steer_start_s
    if case.maneuver == "sine-with-dwell":
        win &= t <= man.steer_end_s + 1.75
    out: dict[str, Any] = {
        "case": case.name,
        "maneuver": case.maneuver,
        "mu": case.mu,
        "controller_mu": case.controller_mu,
        "controller_mu_given": case.controller_mu is not None,
        "controller": case.controller,
        "yaw_rate_rms_error_degps": math.degrees(kpi.rms(r[win] - r_ref[win])),
        "peak_sideslip_deg": peak_sideslip_deg(tr),
        "peak_lateral_accel_mps2": float(np.max(np.abs(tr["ay_mps2"]))),
        "final_speed_kph": float(tr["vx_mps"][-1]) * 3.6,
        "torque_change_energy_nm2": kpi.torque_smoothness(tr["t_rl_cmd_nm"][::10], tr["t_rr_cmd_nm"][::10], 0.01),
        "solver_fallbacks": int(tr["fallback_count"][-1]),
    }
    if "mu_est" in tr.columns and np.isfinite(tr["mu_est"]).any():
        out["mu_estimate"] = kpi.friction_estimate(t, tr["mu_est"], np.minimum(tr["mu_left"], tr["mu_right"]),
                                                   man.steer_start_s)
    if case.maneuver == "sine-with-dwell":
        direction = math.copysign(1.0, man.info.get("amplitude_deg", 1.0))
        out["fmvss126"] = kpi.fmvss126(t, r, tr["y_m"], man.steer_start_s, man.steer_end_s, direction)
    elif case.maneuver == "step-steer":
        out["step"] = kpi.step_response(t, r, tr["steer_wheel_rad"], man.steer_start_s)
    elif case.maneuver == "ramp-steer":
        out["ramp"] = kpi.understeer_from_ramp(params, tr["delta_rad"], r, tr["vx_mps"], tr["ay_mps2"])
    return out


def evaluate_case(args: tuple[VehicleParams, Case, Any]) -> tuple[dict[str, Any], SimResult]:
    """Pool entry point: run and score one case."""
    params, case, cfg = args
    res = run_case(params, case, cfg)
    return case_kpis(params, case, res), res
