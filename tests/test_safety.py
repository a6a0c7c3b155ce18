"""The output safety layer: an exhaustive sweep over commands, previous commands and speeds."""

from __future__ import annotations

import itertools
import math


from tvhil.config.vehicle import VehicleParams
from tvhil.node.safety import OutputSafety, SafetyLimits


def test_exhaustive_sweep_keeps_every_limit(params: VehicleParams) -> None:
    """Over a grid of commands (incl. NaN and inf), previous commands inside the limits, and periods (100 Hz and
    1 kHz, i.e. speeds of the loop), the checked command is within all three limits, a command already inside
    them passes unchanged, and every change is counted."""
    c = params.track_rear_m / (2 * params.rolling_radius_m)
    grid = [-3000.0, -1000.0, -400.0, -50.0, 0.0, 30.0, 500.0, 1500.0, 1600.0, 2500.0, math.nan, math.inf]
    prevs = [-1000.0, -200.0, 0.0, 300.0, 900.0, 1600.0]
    checked = 0
    for period in (0.01, 0.001):
        lim = SafetyLimits.for_vehicle(params, period, mz_max_nm=3000.0)
        for cmd in itertools.product(grid, grid):
            for prev in itertools.product(prevs, prevs):
                if abs(prev[1] - prev[0]) * c > lim.mz_max_nm:
                    continue  # not a command the layer could have let through
                safety = OutputSafety(lim, c)
                v = safety.check(cmd[0], cmd[1], prev)
                a, b = v.t_rl_nm, v.t_rr_nm
                eps = 1e-6
                assert math.isfinite(a) and math.isfinite(b)
                assert lim.t_min_nm - eps <= a <= lim.t_max_nm + eps and lim.t_min_nm - eps <= b <= lim.t_max_nm + eps
                assert abs(a - prev[0]) <= lim.max_step_nm + eps and abs(b - prev[1]) <= lim.max_step_nm + eps
                assert abs(b - a) * c <= lim.mz_max_nm + 1e-6
                inside = (
                    all(math.isfinite(x) and lim.t_min_nm <= x <= lim.t_max_nm for x in cmd)
                    and abs(cmd[0] - prev[0]) <= lim.max_step_nm and abs(cmd[1] - prev[1]) <= lim.max_step_nm
                    and abs(cmd[1] - cmd[0]) * c <= lim.mz_max_nm
                )
                if inside:
                    assert (a, b) == cmd and not v.violated and safety.violations == 0
                else:
                    assert v.violated and safety.violations == 1
                checked += 1
    assert checked > 6000


def test_without_previous_the_mz_limit_keeps_t_sum(params: VehicleParams) -> None:
    c = params.track_rear_m / (2 * params.rolling_radius_m)
    lim = SafetyLimits.for_vehicle(params, 0.01, mz_max_nm=2000.0)
    s = OutputSafety(lim, c)
    v = s.check(-500.0, 1500.0, None)
    assert v.clipped_mz and not v.clipped_rate
    assert abs((v.t_rr_nm - v.t_rl_nm) * c - 2000.0) < 1e-9
    assert v.t_rl_nm + v.t_rr_nm == 1000.0
