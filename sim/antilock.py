"""The simulated car's anti-lock brakes: each wheel's braking torque is released when its slip passes a threshold
and built up again once the wheel has recovered, as a production ABS modulator does. Design notes: docs/design/sim.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Quad = tuple[float, float, float, float]


@dataclass(frozen=True)
class AntiLockConfig:
    """Tuning of :class:`AntiLockBrakes` (SI units).

    Attributes:
        release_slip: a braked wheel whose slip ratio falls below -this has its torque cut, -. 0.12: past the Magic
            Formula tyre's peak on every road below mu 0.75 (peak slip 0.155 mu), just short of the dry road's (0.15).
        reapply_slip: once the slip is back above -this the torque builds again, -. 0.06: the wheel rolls again.
        dump_fraction: share of the braking torque removed in each period the wheel is beyond ``release_slip``, -.
            0.25: a front wheel on ice (brake 880 N m against the 250 N m the road takes) is back below the release
            slip within three 10 ms periods instead of locking in 40 ms.
        build_nmps: rate at which the torque builds again, N m/s. 15000: a dry stop's front-wheel torque (1.97 kN m)
            is back in 0.13 s, so a modulation cycle lasts 50-150 ms (production ABS: 4-10 Hz).
            Straight stops from 90 km/h with 1 g asked for (the four figures chosen among five sets,
            docs/design/sim.md): 1.00-1.09 of mu g on mu 0.2-0.7 (locked wheels: 0.8 on mu 0.2), 0.87 g on a dry
            road (locked front wheels: 0.76 g).
        min_speed_mps: below this hub speed the ABS lets the wheels lock (the end of a stop), m/s. 1.5 (5 km/h), as
            production systems do.
        slip_speed_floor_mps: the slip ratio's denominator floor, m/s (2, as the controller's traction control).
    """

    release_slip: float = 0.12
    reapply_slip: float = 0.06
    dump_fraction: float = 0.25
    build_nmps: float = 15000.0
    min_speed_mps: float = 1.5
    slip_speed_floor_mps: float = 2.0


class AntiLockBrakes:
    """One :meth:`step` per control period. Per wheel (FL, FR, RL, RR) a cap on the whole braking torque (friction
    brake plus, on the driven rear wheels, the motor's regeneration), N m; inf while the wheel rolls freely. The
    friction brake gives way first, then the regeneration (the driver's split takes the rear share as
    regeneration first)."""

    def __init__(self, period_s: float, config: AntiLockConfig | None = None) -> None:
        self.period_s = period_s
        self.config = config if config is not None else AntiLockConfig()
        self.cap_nm: list[float] = [math.inf] * 4

    @property
    def active(self) -> tuple[bool, bool, bool, bool]:
        """Whether the ABS holds each wheel's braking torque below the request."""
        c = self.cap_nm
        return (math.isfinite(c[0]), math.isfinite(c[1]), math.isfinite(c[2]), math.isfinite(c[3]))

    def step(self, wheel_speeds_mps: Quad, hub_speeds_mps: Quad, brakes_nm: Quad, motor_nm: tuple[float, float]
             ) -> tuple[Quad, tuple[float, float]]:
        """This period's friction brakes (N m, >= 0) and rear motor commands (N m) with the ABS, from the wheels'
        circumferential speeds omega r_e and their hubs' longitudinal speeds (m/s), the requested friction brakes and
        the motor commands."""
        c = self.config
        out_b = list(brakes_nm)
        out_m = list(motor_nm)
        for i in range(4):
            regen = max(0.0, -out_m[i - 2]) if i >= 2 else 0.0
            request = out_b[i] + regen
            v = hub_speeds_mps[i]
            cap = self.cap_nm[i]
            if request <= 0.0 or not (v >= c.min_speed_mps):
                cap = math.inf
            else:
                kappa = (wheel_speeds_mps[i] - v) / max(v, c.slip_speed_floor_mps)
                if kappa < -c.release_slip:
                    cap = (1.0 - c.dump_fraction) * min(cap, request)
                elif kappa > -c.reapply_slip and math.isfinite(cap):
                    cap += c.build_nmps * self.period_s
                    if cap >= request:
                        cap = math.inf
            self.cap_nm[i] = cap
            if math.isfinite(cap):
                brake = min(out_b[i], cap)
                out_b[i] = brake
                if i >= 2 and regen > cap - brake:
                    out_m[i - 2] = -(cap - brake)
        return (out_b[0], out_b[1], out_b[2], out_b[3]), (out_m[0], out_m[1])
