"""The output safety layer, independent of the control law: every torque command clipped to wheel-torque, rate
and yaw-moment limits. Design notes: docs/design/node.md."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tvhil.config.vehicle import VehicleParams


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the output check (N m, N m per cycle).

    Attributes:
        t_max_nm / t_min_nm: highest / lowest wheel torque (traction positive, regen negative).
        max_step_nm: largest change of one wheel's command from one cycle to the next.
        mz_max_nm: largest |M_z| the command may produce.
        tol_nm: tolerance for rounding (the DBC carries 0.1 N m), not counted as a violation.
    """

    t_max_nm: float
    t_min_nm: float
    max_step_nm: float
    mz_max_nm: float
    tol_nm: float = 0.5

    @classmethod
    def for_vehicle(cls, p: VehicleParams, period_s: float, mz_max_nm: float = 5000.0) -> "SafetyLimits":
        """The motors' own torque limits, their rate limit over one period, and ``mz_max_nm``."""
        m = p.motor
        return cls(m.peak_traction_torque_nm, -m.peak_regen_torque_nm, m.torque_rate_limit_nmps * period_s, mz_max_nm)


@dataclass
class SafetyVerdict:
    """The command after the check and which limits it violated."""

    t_rl_nm: float
    t_rr_nm: float
    clipped_abs: bool = False
    clipped_rate: bool = False
    clipped_mz: bool = False
    non_finite: bool = False

    @property
    def violated(self) -> bool:
        """Any limit was violated (the command was changed)."""
        return self.clipped_abs or self.clipped_rate or self.clipped_mz or self.non_finite


class OutputSafety:
    """Checks and clips commands against :class:`SafetyLimits`; counts violations.

    ``c`` = t_r / (2 r_e) converts a torque difference into a yaw moment.
    """

    def __init__(self, limits: SafetyLimits, c: float) -> None:
        self.limits = limits
        self.c = c
        self.violations = 0
        self.by_kind = {"abs": 0, "rate": 0, "mz": 0, "non_finite": 0}

    def check(self, t_rl: float, t_rr: float, prev: tuple[float, float] | None) -> SafetyVerdict:
        """Clip (t_rl, t_rr) into the limits given the previous command ``prev`` (None: no rate check)."""
        lim = self.limits
        tol = lim.tol_nm
        v = SafetyVerdict(t_rl, t_rr)
        if not (math.isfinite(t_rl) and math.isfinite(t_rr)):
            v.non_finite = True
            base = prev if prev is not None else (0.0, 0.0)
            t_rl = t_rl if math.isfinite(t_rl) else base[0]
            t_rr = t_rr if math.isfinite(t_rr) else base[1]
        # 1. absolute torque
        a = min(max(t_rl, lim.t_min_nm), lim.t_max_nm)
        b = min(max(t_rr, lim.t_min_nm), lim.t_max_nm)
        if abs(a - t_rl) > tol or abs(b - t_rr) > tol:
            v.clipped_abs = True
        # 2. rate of change
        if prev is not None:
            s = lim.max_step_nm
            a2 = min(max(a, prev[0] - s), prev[0] + s)
            b2 = min(max(b, prev[1] - s), prev[1] + s)
            if abs(a2 - a) > tol or abs(b2 - b) > tol:
                v.clipped_rate = True
            a, b = a2, b2
        # 3. yaw moment. With a previous command inside every limit, move back towards it along the straight line
        #    until |M_z| = mz_max: the boxes of 1 and 2 are convex and hold both ends, so the result is in all
        #    three limits. Without one (or if it broke the M_z limit itself), shrink the difference about the mean
        #    (keeps T_sum); the yaw-moment limit then wins over the rate limit.
        dmax = lim.mz_max_nm / self.c
        diff = b - a
        if abs(diff) > dmax + tol / self.c:
            target = math.copysign(dmax, diff)
            dp = prev[1] - prev[0] if prev is not None else math.inf
            if prev is not None and abs(dp) <= dmax:
                lam = (target - dp) / (diff - dp)
                a = prev[0] + lam * (a - prev[0])
                b = prev[1] + lam * (b - prev[1])
            else:
                mean = 0.5 * (a + b)
                a = min(max(mean - 0.5 * target, lim.t_min_nm), lim.t_max_nm)
                b = min(max(mean + 0.5 * target, lim.t_min_nm), lim.t_max_nm)
            v.clipped_mz = True
        v.t_rl_nm, v.t_rr_nm = a, b
        if v.violated:
            self.violations += 1
            for kind, hit in (("abs", v.clipped_abs), ("rate", v.clipped_rate), ("mz", v.clipped_mz),
                              ("non_finite", v.non_finite)):
                if hit:
                    self.by_kind[kind] += 1
        return v
