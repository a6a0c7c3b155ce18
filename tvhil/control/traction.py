"""Traction control on the rear motors: a torque bound per wheel (N m) that keeps its slip ratio near the tyre's
peak, as a constraint of the allocation. Design notes: docs/design/control.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tvhil.control.filters import FILTER_SIZE, filter_reset, lowpass_step
from tvhil.control.jit import jit
from tvhil.control.records import config_record, state_record, vehicle_record
from tvhil.control.wheels import RearWheelState
from tvhil.config.vehicle import VehicleParams


@dataclass(frozen=True)
class TractionConfig:
    """Tuning of :class:`TractionControl` (SI units).

    Attributes:
        peak_slip_per_mu: the tyre's peak slip ratio per unit mu, 0.155 (above).
        kappa_min / kappa_max: bounds of the target slip, 0.04 (the peak on mu 0.25; below it the wheel-speed noise
            of 0.028 m/s at the 2 m/s floor is 1.4 % of slip) and 0.15 (the dry-road peak).
        tau_s: time constant of the slip's return to the target, 0.05 s (five control periods; the motor's 15 ms
            lag and the 10 ms period keep the loop stable below ~1/3 of it).
        recover_nmps: rise rate of the bound below the target, 4000 N m/s (a fifth of the motor's slew rate: the
            torque comes back in 0.25 s per 1000 N m, so a wheel on a patch of ice does not spin up again at once).
        slip_speed_floor_mps: the slip ratio's denominator floor, 2 m/s (as the friction estimator's).
        rate_filter_tau_s: low-pass of the wheel acceleration, 0.05 s (as the friction estimator's).
        engage_margin: the bound engages once kappa > kappa_t (1 - engage_margin): 0.2, so it takes the wheel
            before it reaches the target.
        relax_speed_min_mps: speed floor of the slip's relaxation time sigma_x / v, 0.5 m/s (the plant's tyre
            switches to its low-speed damping below 1 m/s; 0.5 s of relaxation at most).
        accel_feedback: the wheel's acceleration against the car's (dw/dt - a_x), fed back at this fraction of the
            wheel's inertia, 0.3: the law then answers a torque error at once (the low-passed road torque alone
            answers it only after sigma_x / v), as if the wheel were 30 % heavier. Measured on the launch of
            ``tests/test_acceptance_unknown_mu.py`` (5.5 s from standstill, mu 0.3): 20.9 km/h without it, 22.8 with
            0.3, 23.7 with 0.6 (the slip's 95th percentile 0.17, 0.14, 0.18); 1 is the deadbeat law of the unfiltered
            road torque, which fed the wheel's swing against the carcass.
    """

    peak_slip_per_mu: float = 0.155
    kappa_min: float = 0.04
    kappa_max: float = 0.15
    tau_s: float = 0.05
    recover_nmps: float = 4000.0
    slip_speed_floor_mps: float = 2.0
    rate_filter_tau_s: float = 0.05
    engage_margin: float = 0.2
    relax_speed_min_mps: float = 0.5
    accel_feedback: float = 0.3


#: traction control's state per rear wheel (RL, RR): the contact patch's relaxed slip (-), the braking and driving
#: torque bounds (N m at the wheel, -inf / +inf when released), the target slip (-), whether the law holds the
#: wheel (at or beyond the target, driving or braking; 0/1, numba has no boolean sub-arrays) and the road torque's
#: low-pass over the patch's relaxation time (a tvhil.control.filters state, N m)
TRACTION_STATE_DTYPE = np.dtype([
    ("kappa_relaxed", np.float64, (2,)),
    ("lo_nm", np.float64, (2,)),
    ("hi_nm", np.float64, (2,)),
    ("target", np.float64, (2,)),
    ("engaged", np.uint8, (2,)),
    ("t_road_filter", np.float64, (2, FILTER_SIZE)),
])


@jit
def _bound(prev_nm: float, law_nm: float, engaged: bool, step_nm: float, release_nm: float) -> float:
    """One side's bound, driving sense (the braking bound is the same on negated torques), N m: while engaged the
    law's torque, rising at most ``step_nm`` per cycle and never below 0; released, the bound rises by ``step_nm``
    per cycle and lets go (inf) once past ``release_nm``, the motor's peak."""
    if engaged:
        return max(min(law_nm, prev_nm + step_nm), 0.0) if math.isfinite(prev_nm) else max(law_nm, 0.0)
    if math.isfinite(prev_nm):
        rising = prev_nm + step_nm
        return math.inf if rising >= release_nm else rising
    return math.inf


@jit
def traction_reset(config: np.ndarray, state: np.ndarray) -> None:
    """Released (bounds +-inf), no slip, the target at ``kappa_max`` (``config``: :class:`TractionConfig`'s
    record)."""
    C = config[0]
    S = state[0]
    for i in range(2):
        S["kappa_relaxed"][i] = 0.0
        S["lo_nm"][i] = -math.inf
        S["hi_nm"][i] = math.inf
        S["target"][i] = C["kappa_max"]
        S["engaged"][i] = False
        filter_reset(S["t_road_filter"][i])


@jit
def traction_step(
    vehicle: np.ndarray, config: np.ndarray, state: np.ndarray, relaxation_length_m: float,
    v_ref_rl_mps: float, v_ref_rr_mps: float, kappa_rl: float, kappa_rr: float, t_road_rl_nm: float,
    t_road_rr_nm: float, wdot_rl_mps2: float, wdot_rr_mps2: float, ax_mps2: float, mu_left: float, mu_right: float,
    dt_s: float,
) -> None:
    """One cycle of the law (design notes) on ``state`` (:data:`TRACTION_STATE_DTYPE`), per rear wheel from its
    hub speed ``v_ref`` (m/s), its kinematic slip ``kappa`` (-) and the torque the road takes ``t_road`` (N m; the
    low-passed ``t_road_lp_nm``) and its acceleration ``wdot`` (m/s^2) of :class:`~tvhil.control.wheels.RearWheelState`,
    the measured a_x (m/s^2) and each side's friction (-).
    ``vehicle``: the car's record; ``config``: :class:`TractionConfig`'s; ``relaxation_length_m``: the tyre's
    longitudinal relaxation length sigma_x, m."""
    P = vehicle[0]
    C = config[0]
    S = state[0]
    k_inertia = P["wheels_driven_inertia_kgm2"] / P["rolling_radius_m"]
    sigma = relaxation_length_m
    v_ref = (v_ref_rl_mps, v_ref_rr_mps)
    kappa_wheel = (kappa_rl, kappa_rr)
    t_road = (t_road_rl_nm, t_road_rr_nm)
    wdot = (wdot_rl_mps2, wdot_rr_mps2)
    mu_side = (mu_left, mu_right)
    for i in range(2):
        kt = min(max(C["peak_slip_per_mu"] * mu_side[i], C["kappa_min"]), C["kappa_max"])
        v = max(abs(v_ref[i]), C["slip_speed_floor_mps"])
        # the contact patch's slip: the wheel's kinematic slip through the tyre's own relaxation (sigma / v);
        # at walking pace the wheel winds the carcass up and down without the patch sliding
        v_rel = max(abs(v_ref[i]), C["relax_speed_min_mps"])
        k_prev = S["kappa_relaxed"][i]
        kap = (k_prev + (1.0 - math.exp(-dt_s * v_rel / sigma)) * (kappa_wheel[i] - k_prev) if sigma > 0.0
               else kappa_wheel[i])
        tau = max(C["tau_s"], sigma / v_rel)   # no faster than the patch follows the wheel
        # the road's torque as the patch passes it on: through the same relaxation time (at walking pace, with this
        # law in the loop, the wheel swings against the carcass at 4-5 Hz about the peak slip, and a law on each
        # swing's road torque fed the swing; at 20 m/s the constant is 12 ms, about nothing)
        t_road_i = lowpass_step(S["t_road_filter"][i], t_road[i], sigma / v_rel, dt_s)
        # ... less the wheel's acceleration beyond the car's, answered at once (accel_feedback)
        t_base = t_road_i - C["accel_feedback"] * k_inertia * (wdot[i] - ax_mps2)
        # driving: the wheel runs ahead of its hub (kappa > 0); braking: behind (kappa < 0)
        t_drive = t_base + k_inertia * (ax_mps2 - (kap - kt) * v / tau)
        t_brake = t_base + k_inertia * (ax_mps2 - (kap + kt) * v / tau)
        step = C["recover_nmps"] * dt_s
        beyond = kt * (1.0 - C["engage_margin"])
        drive = kap > beyond and math.isfinite(t_drive)
        brake = kap < -beyond and math.isfinite(t_brake)
        S["hi_nm"][i] = _bound(S["hi_nm"][i], t_drive, drive, step, P["motor_peak_traction_torque_nm"])
        # braking is driving mirrored: the same law on the negated torques
        S["lo_nm"][i] = -_bound(-S["lo_nm"][i], -t_brake, brake, step, P["motor_peak_regen_torque_nm"])
        S["target"][i] = kt
        S["engaged"][i] = drive or brake
        S["kappa_relaxed"][i] = kap


class TractionControl:
    """One :meth:`step` per control cycle; :attr:`lo_nm` / :attr:`hi_nm` the bounds (N m at the wheel, +-inf when
    released). ``enabled`` False: never bounds (the bounds stay infinite). The law is the compiled
    :func:`traction_step` on the state record :attr:`state` (:data:`TRACTION_STATE_DTYPE`); the vehicle's numbers
    and the tuning are read into records once, here."""

    def __init__(self, params: VehicleParams, config: TractionConfig | None = None, enabled: bool = True) -> None:
        self._params = params
        self._config = config if config is not None else TractionConfig()
        self.enabled = enabled
        self._vehicle = vehicle_record(params)
        self._tuning = config_record(self.config)
        self._relaxation_length_m = float(params.tyre.relaxation_length_long_m)
        self.state = state_record(TRACTION_STATE_DTYPE)
        s = self.state[0]                     # views of the record's fields, for the properties
        self._kappa_relaxed, self._lo, self._hi = s["kappa_relaxed"], s["lo_nm"], s["hi_nm"]
        self._target, self._engaged = s["target"], s["engaged"]
        # numba: compiled (or loaded from its cache) here, not in a cycle
        traction_step(self._vehicle, self._tuning, state_record(TRACTION_STATE_DTYPE), self._relaxation_length_m,
                      0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.01)
        self.reset()

    @property
    def params(self) -> VehicleParams:
        """The car's parameters. Fixed at construction: the compiled law reads their record."""
        return self._params

    @property
    def config(self) -> TractionConfig:
        """The tuning. Fixed at construction: the compiled law reads its record (build a new one to change it)."""
        return self._config

    def reset(self) -> None:
        """Released, no bound, no slip."""
        traction_reset(self._tuning, self.state)

    @property
    def lo_nm(self) -> tuple[float, float]:
        """The braking bounds (RL, RR), N m at the wheel (-inf: released)."""
        rl, rr = self._lo.tolist()
        return rl, rr

    @property
    def hi_nm(self) -> tuple[float, float]:
        """The driving bounds (RL, RR), N m at the wheel (inf: released)."""
        rl, rr = self._hi.tolist()
        return rl, rr

    @property
    def target(self) -> tuple[float, float]:
        """The target slip ratio of each rear wheel (RL, RR), -."""
        rl, rr = self._target.tolist()
        return rl, rr

    @property
    def engaged(self) -> tuple[bool, bool]:
        """Whether the law holds each rear wheel (RL, RR): its slip at or beyond the target, driving or braking."""
        rl, rr = self._engaged.tolist()
        return rl != 0, rr != 0

    @property
    def kappa_relaxed(self) -> tuple[float, float]:
        """The contact patch's slip ratio of each rear wheel (RL, RR), -."""
        rl, rr = self._kappa_relaxed.tolist()
        return rl, rr

    def step(self, wheels: RearWheelState, ax_mps2: float, mu_side: tuple[float, float], dt_s: float) -> None:
        """Update the bounds from this cycle's wheel state, the measured a_x (m/s^2) and each side's friction
        estimate (-)."""
        if not self.enabled:
            return
        v_ref, kappa, t_road, wdot = wheels.v_ref_mps, wheels.kappa, wheels.t_road_lp_nm, wheels.wdot_mps2
        traction_step(self._vehicle, self._tuning, self.state, self._relaxation_length_m, v_ref[0], v_ref[1],
                      kappa[0], kappa[1], t_road[0], t_road[1], wdot[0], wdot[1], ax_mps2, mu_side[0], mu_side[1],
                      dt_s)
