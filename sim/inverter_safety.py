"""The rear inverters' own check of every torque command before they apply it (|M_z| bound, T_sum against the
driver's request, rate limit), independent of the controller's safety layer. Design notes: docs/design/sim.md."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag
from typing import Sequence

from tvhil.config.vehicle import VehicleParams


class Violation(IntFlag):
    """Checks a command failed (the bits of ``INVERTER_SAFETY_REASON``)."""

    NONE = 0
    MZ = 1
    TSUM = 2
    RATE = 4


@dataclass(frozen=True)
class InverterLimits:
    """Limits of the inverters' check.

    Attributes:
        c: yaw moment per wheel-torque difference, t_r / (2 r_e), m/m.
        mz_max_nm: largest |M_z| a command may make, N m.
        max_step_nm: largest change of one wheel's command per control period, N m.
        tsum_tol_nm: how far T_RL + T_RR may lie beyond the request (design notes), N m: 50, twice the most
            the MPC's allocation was measured to exceed it by (25 N m, ramp steer on mu 0.5 over the link).
        mz_tol_nm / step_tol_nm: rounding allowances (the DBC carries 0.1 N m per wheel), N m.
    """

    c: float
    mz_max_nm: float
    max_step_nm: float
    tsum_tol_nm: float = 50.0
    mz_tol_nm: float = 5.0
    step_tol_nm: float = 1.0

    @classmethod
    def for_vehicle(cls, p: VehicleParams, period_s: float, mz_max_nm: float = 5000.0,
                    tsum_tol_nm: float = 50.0) -> "InverterLimits":
        """From the car's own parameters: its rear track and rolling radius, its motors' rate limit over
        ``period_s`` (s)."""
        return cls(p.track_rear_m / (2.0 * p.rolling_radius_m), mz_max_nm,
                   p.motor.torque_rate_limit_nmps * period_s, tsum_tol_nm)


def check_command(lim: InverterLimits, t_rl_nm: float, t_rr_nm: float, request_nm: float,
                  anchors: Sequence[tuple[tuple[float, float], int]]) -> Violation:
    """The checks the command (t_rl_nm, t_rr_nm) fails (NONE: it may be applied), given the driver's request
    ``request_nm`` and the ``anchors``: (T_RL, T_RR) of an earlier command or state and the control periods since
    (design notes); without an anchor there is no rate check."""
    v = Violation.NONE
    diff = t_rr_nm - t_rl_nm
    if lim.c * abs(diff) > lim.mz_max_nm + lim.mz_tol_nm:
        v |= Violation.MZ
    total = t_rl_nm + t_rr_nm
    hi = max(request_nm, 0.0) + lim.tsum_tol_nm
    lo = min(request_nm, 0.0) - lim.tsum_tol_nm - abs(diff)
    for (a, b), _ in anchors:  # still on the way back from beyond the request
        hi = max(hi, a + b)
        lo = min(lo, a + b)
    if not lo <= total <= hi:
        v |= Violation.TSUM
    reachable = not anchors
    for (a, b), periods in anchors:
        reach = max(periods, 1) * lim.max_step_nm + lim.step_tol_nm
        reachable = reachable or (abs(t_rl_nm - a) <= reach and abs(t_rr_nm - b) <= reach)
    if not reachable:
        v |= Violation.RATE
    return v


def violation_names(v: Violation) -> list[str]:
    """The failed checks' names, ``mz``, ``tsum``, ``rate``, in that order."""
    return [str(k.name).lower() for k in (Violation.MZ, Violation.TSUM, Violation.RATE) if v & k]
