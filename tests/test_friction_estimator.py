"""Online friction estimation (tvhil/control/friction.py) against the simulated car's truth (issue 17, item 2).

The car: the default vehicle (Magic Formula tyres, wheel spin, production sensor errors), driven by the passive car
(``EqualSplit``) and by the LQR controller with its prior mu 1.0, its default online estimates and traction control
(friction, sideslip observer, stability envelope, the rear motors' slip bounds: they change how it drives the car).
A recorder wraps the controller, keeps each 10 ms cycle's measured inputs and the command it sent; a separate
estimator then replays them (it does not act on the car, so replaying is the same as running it inside the loop),
fed with the previous cycle's command (the torque applied over the period the measurement describes) and without
the envelope's ``limit_evidence``: these figures are the estimator's own evidence (the slip-curve candidates count
after their persistence: 0.2 s for the lateral ones, 0.12 s for a wheel's).

Measures per case (truth: ``min(mu_left, mu_right)``, the lower side, what a safe controller needs):

* convergence time: from the first cycle where |a|/g exceeds 80 % of the true mu (the mu step: its time; a launch
  that never reaches it: the launch time) to the first cycle with |mu_est - mu| < 0.1;
* the mean |error| after convergence;
* unsafe: mu_est > mu + 0.15 for more than 0.3 s in a row while a tyre is saturated (truth: some wheel's combined
  slip, |kappa|/kappa_peak and |tan alpha|/alpha_peak at its load and mu, beyond its peak).

Targets: converge within 0.5 s (the fall time constant's 95 % is 0.3 s, plus detection) and a mean error below 0.1
on a mu step and on split mu (to the lower side); never unsafe. Cases that miss a target are strict xfails with the
measured figure.

Not a target here: an underestimate. The launch: a wheel's candidate counts after ``wheel_persist_s`` (0.12 s), as
the highest of its readings over that time (counted at once, traction control's torque pulses at crawling speed read
as spin and pulled the LQR's estimate to 0.11 on mu 0.3), on the road torque low-passed alike on both sides of the
wheel's balance (tvhil/control/wheels.py's ``t_road_lp_nm``). The estimate ends near the road for the passive car
(0.26 on mu 0.3, 0.45 on mu 0.5, 0.27 after the mu step, the low side 0.27 on split mu) and for the LQR (0.27 on mu
0.3, 0.48 on mu 0.5, the low side 0.29 on split mu; after the mu step it converges in 0.52 s and ends at 0.31), but
the readings held over the window keep it above the road + 0.15 while saturated for 0.30-0.35 s (passive, at the
spin-up or after the step) and 0.26-0.32 s (LQR). Before the low-pass on both sides and the shorter persistence
(0.2 s, the lateral candidates' time; both until this release) a spin-up's lag read as a negative road force at a slip of
0.75 and broke the candidates' runs: the LQR's estimate stayed at 1.0 after the mu step, and at 0.69-0.70 on mu 0.5.
The mu step is a step: 1.0 until 2.5 s, 0.3 from 2.51 s (a schedule is linear between its points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pytest

from tvhil.control.friction import FrictionEstimator, FrictionEstimatorConfig, peak_fraction
from tvhil.config.vehicle import VehicleParams, load_vehicle

pytest.importorskip("tvhil.lab.batch", reason="the simulated car (sim/) is not available")

from tvhil.lab.batch import simulate  # noqa: E402
from sim.schedule import RoadFriction  # noqa: E402

MANEUVERS = ("sine-with-dwell", "ramp-steer", "double-lane-change", "step-steer", "launch")
ROADS = {"1.0": "1.0", "0.5": "0.5", "0.3": "0.3", "step": "0:1.0,2.5:1.0,2.51:0.3", "split": "0.3/1.0"}
MU_STEP_TIME_S = 2.5
LAUNCH_TIME_S = 0.5
CONVERGED = 0.1
CONVERGE_WITHIN_S = 0.5
UNSAFE_MARGIN = 0.15
UNSAFE_FOR_S = 0.3
DT = 0.01


class _Recorder:
    """Wraps a controller: records (t, vx, r, ax, ay, steering-wheel angle, 4 wheel speeds, T_RL, T_RR) per cycle."""

    def __init__(self, ctrl) -> None:  # type: ignore[no-untyped-def]
        self.c = ctrl
        self.name = ctrl.name
        self.rows: list[tuple[float, ...]] = []

    def reset(self) -> None:
        self.c.reset()
        self.rows = []

    def step(self, u):  # type: ignore[no-untyped-def]
        out = self.c.step(u)
        self.rows.append((u.t_s, u.vx_mps, u.yaw_rate_rps, u.ax_mps2, u.ay_mps2, u.steer_wheel_rad,
                          *u.wheel_speeds_mps, out.torque_rl_nm, out.torque_rr_nm))
        return out


@dataclass(frozen=True)
class Case:
    start_s: float | None
    t_conv_s: float | None
    err_mean: float
    unsafe_s: float
    estimate: np.ndarray
    truth: np.ndarray


@lru_cache(maxsize=1)
def _params() -> VehicleParams:
    return load_vehicle()


def _replay(p: VehicleParams, rows: np.ndarray) -> np.ndarray:
    fe = FrictionEstimator(p)
    out = np.zeros(len(rows))
    for k, row in enumerate(rows):
        t_rl, t_rr = (float(rows[k - 1, 10]), float(rows[k - 1, 11])) if k else (0.0, 0.0)
        out[k] = fe.step(float(row[1]), float(row[2]), float(row[3]), float(row[4]), float(row[5]) / p.steering_ratio,
                         (float(row[6]), float(row[7]), float(row[8]), float(row[9])), t_rl, t_rr, DT)
    return out


def _saturated(p: VehicleParams, tr) -> np.ndarray:  # type: ignore[no-untyped-def]
    from sim.tyre import coefficient_array, peak_slip_angle_rad, peak_slip_ratio

    cf, cr = coefficient_array(p.tyre.front), coefficient_array(p.tyre.rear)
    cache: dict[tuple[int, float, float], tuple[float, float]] = {}
    n = len(tr["t_s"])
    sat = np.zeros(n, dtype=bool)
    for k in range(n):
        for i, w in enumerate(("fl", "fr", "rl", "rr")):
            fz = float(tr[f"fz_{w}_n"][k])
            if fz < 200.0:
                continue
            mu = float(tr["mu_left"][k] if w in ("fl", "rl") else tr["mu_right"][k])
            key = (i // 2, round(fz, -2), round(mu, 2))
            if key not in cache:
                c = cf if i < 2 else cr
                cache[key] = (peak_slip_ratio(c, max(key[1], 100.0), mu), peak_slip_angle_rad(c, max(key[1], 100.0), mu))
            kp, ap = cache[key]
            if math.hypot(float(tr[f"kappa_{w}"][k]) / kp, math.tan(float(tr[f"alpha_{w}_rad"][k])) / ap) >= 1.0:
                sat[k] = True
                break
    return sat


@lru_cache(maxsize=None)
def _case(ctrl: str, maneuver: str, road: str) -> Case:
    from tvhil.control.base import EqualSplit
    from tvhil.control.controller import TorqueVectoringController

    p = _params()
    c = EqualSplit(p) if ctrl == "off" else TorqueVectoringController(p, mu=1.0)
    rec = _Recorder(c)
    res = simulate(p, maneuver, 80 / 3.6, rec, mu=RoadFriction.parse(ROADS[road], "mu"), record_every=10)
    tr = res.trace
    rows = np.array(rec.rows)
    est = _replay(p, rows)
    n = min(len(est), len(tr["t_s"]))
    t = tr["t_s"][:n]
    est = est[:n]
    mu = np.minimum(tr["mu_left"], tr["mu_right"])[:n]
    util = np.hypot(tr["ax_mps2"], tr["ay_mps2"])[:n] / p.gravity_mps2
    sat = _saturated(p, tr)[:n]
    if road == "step":  # the first cycle on the lower friction
        k0: int | None = int(np.argmax(mu < mu[0] - 1e-9))
        # (the trace's road is the period's: its first row on the low side comes within two periods of the step)
        assert MU_STEP_TIME_S < t[k0] <= MU_STEP_TIME_S + 2.5 * DT, "the road's step is not at MU_STEP_TIME_S"
    else:
        idx = np.nonzero(util > 0.8 * mu)[0]
        k0 = int(idx[0]) if len(idx) else (int(np.searchsorted(t, LAUNCH_TIME_S)) if maneuver == "launch" else None)
    kc: int | None = None
    if k0 is not None:
        ok = np.nonzero(np.abs(est[k0:] - mu[k0:]) < CONVERGED)[0]
        kc = k0 + int(ok[0]) if len(ok) else None
    err = float(np.mean(np.abs(est[kc:] - mu[kc:]))) if kc is not None else math.nan
    over = (est > mu + UNSAFE_MARGIN) & sat
    run = worst = 0
    for o in over:
        run = run + 1 if o else 0
        worst = max(worst, run)
    return Case(
        None if k0 is None else float(t[k0]),
        None if (kc is None or k0 is None) else float(t[kc] - t[k0]),
        err, worst * DT, est, mu,
    )


# ------------------------------------------------------------------------------------------- unit tests
@pytest.mark.parametrize("shape", [1.3, 1.47, 1.65])
@pytest.mark.parametrize("x", [0.1, 0.4, 0.8, 1.2])
def test_peak_fraction_inverts_the_curve(shape: float, x: float) -> None:
    x_pk = math.tan(math.pi / (2 * shape))
    if x >= x_pk:
        pytest.skip("past the peak")
    q = math.sin(shape * math.atan(x)) / (shape * x)
    assert peak_fraction(q, shape) == pytest.approx(math.sin(shape * math.atan(x)), abs=1e-9)
    assert peak_fraction(1.0, shape) == 0.0 and peak_fraction(0.2, shape) == 1.0


def test_wheel_persistence_is_the_highest_of_the_last_hold_down_to_the_shortest_period() -> None:
    """A wheel's candidate counts once found in every cycle for ``wheel_persist_s``, then as the highest of its
    readings of the last ``wheel_persist_s``; a miss starts the run again. The state record's ring buffer is
    sized for periods down to MIN_PERIOD_S: checked against that definition at MIN_PERIOD_S and at the 10 ms period."""
    from tvhil.control.friction import (
        MIN_PERIOD_S,
        _persistent_window_max,
        friction_state_dtype,
        window_capacity,
    )

    hold = FrictionEstimatorConfig().wheel_persist_s
    rng = np.random.default_rng(0)
    for dt in (MIN_PERIOD_S, DT):
        state = np.zeros(1, friction_state_dtype(window_capacity(hold)))
        run_s, readings = 0.0, []
        for k in range(round(1.0 / dt)):
            cand = math.nan if k == round(0.5 / dt) else float(rng.uniform(0.2, 1.2))
            got = _persistent_window_max(state[0], 1, cand, dt, hold)
            if math.isnan(cand):
                run_s, readings = 0.0, []
                assert math.isnan(got)
                continue
            run_s += dt
            readings.append((run_s, cand))
            want = (max(v for t, v in readings if t >= run_s - hold - 1e-9) if run_s >= hold - 1e-9 else math.nan)
            assert got == want or (math.isnan(got) and math.isnan(want)), (dt, k)


def test_prior_bounds_and_non_finite_inputs() -> None:
    p = _params()
    cfg = FrictionEstimatorConfig()
    fe = FrictionEstimator(p, mu0=5.0)
    assert fe.mu_est == cfg.mu_max
    fe.reset(0.01)
    assert fe.mu_est == cfg.mu_min
    fe.reset(0.8)
    assert fe.step(math.nan, 0.0, 0.0, 0.0, 0.0, (20.0,) * 4, 0.0, 0.0, DT) == 0.8
    with pytest.raises(ValueError):
        fe.reset(-1.0)


def test_straight_driving_on_ice_stays_at_the_prior() -> None:
    """No excitation (straight at 80 km/h on mu 0.3, the speed-holding driver's small torque): no method can know
    mu; the estimate stays at its prior and says so with zero confidence."""
    from sim.maneuvers import constant
    from tvhil.control.base import EqualSplit

    p = _params()
    rec = _Recorder(EqualSplit(p))
    simulate(p, constant(p, 80 / 3.6, amplitude_deg=0.0), 80 / 3.6, rec, mu=RoadFriction.parse("0.3", "mu"))
    rows = np.array(rec.rows)
    fe = FrictionEstimator(p)
    for k, row in enumerate(rows):
        t_rl, t_rr = (float(rows[k - 1, 10]), float(rows[k - 1, 11])) if k else (0.0, 0.0)
        fe.step(float(row[1]), float(row[2]), float(row[3]), float(row[4]), float(row[5]) / p.steering_ratio,
                (float(row[6]), float(row[7]), float(row[8]), float(row[9])), t_rl, t_rr, DT)
        assert fe.mu_est == 1.0
    assert fe.confidence < 0.1


def test_module_does_not_import_the_simulator() -> None:
    import tvhil.control.friction as mod

    src = open(mod.__file__).read()
    for banned in ("import sim", "from sim", "cantools", "rerun", "import can"):
        assert banned not in src


# ------------------------------------------------------------------------------------------- against the car
#: measured misses (ctrl, maneuver, road) -> the figure; everything else meets the target
CONVERGE_MISSES = {
    ("off", "sine-with-dwell", "step"): "converges in 1.55 s",
    ("off", "sine-with-dwell", "split"): "never converges (final 0.47 against 0.3)",
    ("off", "ramp-steer", "step"): "converges in 0.75 s",
    ("off", "ramp-steer", "split"): "converges in 9.93 s: the car's |a| averages the two sides",
    ("off", "double-lane-change", "split"): "never converges (final 0.72 against 0.3)",
    ("off", "step-steer", "step"): "converges in 1.55 s",
    ("off", "step-steer", "split"): "never converges: the estimate stays at 1.0",
    ("lqr", "sine-with-dwell", "step"): "never converges (final 0.44 against 0.3)",
    ("lqr", "sine-with-dwell", "split"): "never converges (final 0.52 against 0.3)",
    ("lqr", "ramp-steer", "step"): "converges in 0.74 s",
    ("lqr", "ramp-steer", "split"): "never converges (final 0.66 against 0.3)",
    ("lqr", "double-lane-change", "step"): "converges in 0.54 s",
    ("lqr", "double-lane-change", "split"): "never converges: the estimate stays at 1.0",
    ("lqr", "step-steer", "step"): "converges in 1.06 s",
    ("lqr", "step-steer", "split"): "never converges: the estimate stays at 1.0",
    ("lqr", "launch", "step"): "converges in 0.52 s",
}
UNSAFE_MISSES = {
    ("off", "sine-with-dwell", "0.3"): "0.32 s above",
    ("off", "sine-with-dwell", "step"): "1.53 s above",
    ("off", "sine-with-dwell", "split"): "3.90 s above",
    ("off", "ramp-steer", "split"): "8.61 s above",
    ("off", "double-lane-change", "step"): "0.31 s above",
    ("off", "double-lane-change", "split"): "0.52 s above",
    ("off", "step-steer", "0.3"): "0.69 s above",
    ("off", "step-steer", "step"): "1.04 s above",
    ("off", "launch", "0.3"): "0.33 s above",
    ("off", "launch", "step"): "0.35 s above",
    ("off", "launch", "split"): "0.33 s above",
    ("lqr", "sine-with-dwell", "0.3"): "0.31 s above",
    ("lqr", "sine-with-dwell", "split"): "1.22 s above",
    ("lqr", "ramp-steer", "0.5"): "0.69 s above",
    ("lqr", "ramp-steer", "0.3"): "0.64 s above",
    ("lqr", "ramp-steer", "step"): "0.50 s above",
    ("lqr", "ramp-steer", "split"): "12.23 s above",
    ("lqr", "double-lane-change", "step"): "0.40 s above",
    ("lqr", "double-lane-change", "split"): "0.66 s above",
    ("lqr", "step-steer", "0.5"): "2.87 s above",
    ("lqr", "step-steer", "step"): "0.90 s above",
    ("lqr", "step-steer", "split"): "4.10 s above",
    ("lqr", "launch", "step"): "0.32 s above",
}

_ALL = [(c, m, r) for c in ("off", "lqr") for m in MANEUVERS for r in ROADS]


def _param(cases, misses):  # type: ignore[no-untyped-def]
    out = []
    for key in cases:
        marks = [pytest.mark.xfail(strict=True, reason=misses[key])] if key in misses else []
        out.append(pytest.param(*key, marks=marks, id="-".join(key)))
    return out


@pytest.mark.parametrize("ctrl,maneuver,road",
                         _param([k for k in _ALL if k[2] in ("step", "split")], CONVERGE_MISSES))
def test_converges_on_a_mu_step_and_on_split_mu(ctrl: str, maneuver: str, road: str) -> None:
    c = _case(ctrl, maneuver, road)
    assert c.t_conv_s is not None and c.t_conv_s <= CONVERGE_WITHIN_S, c.t_conv_s
    assert c.err_mean < CONVERGED, c.err_mean


@pytest.mark.parametrize("ctrl,maneuver,road", _param(_ALL, UNSAFE_MISSES))
def test_never_unsafe_while_saturated(ctrl: str, maneuver: str, road: str) -> None:
    c = _case(ctrl, maneuver, road)
    assert c.unsafe_s <= UNSAFE_FOR_S, c.unsafe_s


@pytest.mark.parametrize("ctrl", ["off", "lqr"])
@pytest.mark.parametrize("maneuver", ["ramp-steer", "double-lane-change", "step-steer", "sine-with-dwell"])
def test_low_uniform_mu_is_found_by_the_steering_maneuvers(ctrl: str, maneuver: str) -> None:
    """mu 0.3 everywhere: every steering maneuver saturates the tyres; the estimate ends within 0.15 of 0.3 and
    never below the physical floor mu_min."""
    c = _case(ctrl, maneuver, "0.3")
    assert abs(float(c.estimate[-1]) - 0.3) < 0.15, float(c.estimate[-1])
    assert float(np.min(c.estimate)) >= FrictionEstimatorConfig().mu_min
