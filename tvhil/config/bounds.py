"""The accepted ranges of the numbers a user gives for a run (options, sweep axes), shared by the CLI, the scenario
parser and the sweep spec, each with its reason. Design notes: docs/design/config.md."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

#: friction coefficients a road (or the controller's prior) may have: (0, MU_MAX]
MU_MAX = 2.0


@dataclass(frozen=True)
class Range:
    """An interval of accepted values with its unit and the reason for it (all SI except where ``unit`` says).

    ``lo_open``/``hi_open``: the end itself is excluded. Non-finite values are never accepted."""

    lo: float
    hi: float
    unit: str
    why: str
    lo_open: bool = False
    hi_open: bool = False

    def __str__(self) -> str:
        """``(0, 327] km/h``, ``>= 1``, ``> 0 s``."""
        if self.hi == math.inf and self.lo > -math.inf:
            text = f"{'>' if self.lo_open else '>='} {_num(self.lo)}"
        else:
            text = f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"
        return f"{text} {self.unit}".rstrip()

    def contains(self, v: float) -> bool:
        """``v`` is finite and inside."""
        if not math.isfinite(v):
            return False
        above_lo = v > self.lo if self.lo_open else v >= self.lo
        below_hi = v < self.hi if self.hi_open else v <= self.hi
        return above_lo and below_hi

    def for_help(self) -> str:
        """``[-100, 100] %: reason``, for an argparse help text (which is %-formatted: ``%`` doubled)."""
        return f"{self}: {self.why}".replace("%", "%%") if self.why else str(self).replace("%", "%%")

    def problem(self, v: float) -> str | None:
        """Why ``v`` is refused (``must be in [lo, hi] unit (reason)``), or None when it is accepted."""
        if self.contains(v):
            return None
        where = str(self) if self.hi == math.inf and self.lo > -math.inf else f"in {self}"
        return f"must be {'finite and ' if not math.isfinite(v) else ''}{where}" + (f" ({self.why})" if self.why else "")


def _num(x: float) -> str:
    """An end of a range as text: ``327``, ``0.001``, ``inf``."""
    x = float(x)
    if x in (math.inf, -math.inf):
        return "inf" if x > 0 else "-inf"
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else f"{x:g}"


def shown(text: str) -> str:
    """A value the user gave, as error lines quote it: as it is, or quoted when it is empty or holds a space or a
    colon (e.g. a schedule: ``'0:0,5:nan'``)."""
    plain = text and not any(c.isspace() or c == ":" for c in text)
    return text if plain else repr(text)


def named(option: str, text: str) -> str:
    """``option`` and the value the user gave, as error lines start: ``--speed 1e9``, ``--grade '0:0,5:nan'``."""
    return f"{option} {shown(text)}"


@lru_cache(maxsize=1)
def _dbc_facts() -> tuple[float, float, float]:
    """(VEH_SPEED.VEHICLE_SPEED resolution and maximum, m/s; the shortest E2E receiver timeout, s) of the shipped
    DBC."""
    from tvhil.can.codec import Codec, SpeedFrame

    codec = Codec()
    _, v_max, v_step = codec.si_limits(SpeedFrame, "vx_mps")
    return v_step, v_max, min(r.timeout_s for r in codec.receivers.values())


def speed_kph() -> Range:
    """A maneuver's speed, km/h: what VEH_SPEED can report of a moving car, from the resolution of the DBC's
    VEHICLE_SPEED (a slower car reads 0) up to its maximum: [0.01, 327] km/h."""
    v_step, v_max, _ = _dbc_facts()
    return Range(round(v_step * 3.6, 12), round(v_max * 3.6, 12), "km/h", "what the DBC's VEH_SPEED.VEHICLE_SPEED "
                 "reports of a moving car")


def speed_mps() -> Range:
    """A forward speed the model is evaluated at, m/s: up to what the DBC's VEH_SPEED can report (327 km/h)."""
    _, v_max, _ = _dbc_facts()
    return Range(0.0, round(v_max, 12), "m/s", "up to what the DBC's VEH_SPEED.VEHICLE_SPEED reports",
                 lo_open=True)


#: road grade, percent (uphill > 0): 100 % is 45 deg; a car stands on a grade only while mu >= |grade| / 100, so
#: a steeper one needs more than the mu of about 1 of a tyre on a dry road
GRADE_PCT = Range(-100.0, 100.0, "%", "45 deg: steeper than a tyre with mu 1 can hold a car on")
#: head wind, m/s (tail wind < 0): a category-5 hurricane's sustained wind (Saffir-Simpson: 70 m/s), beyond which no
#: car is driven (1e6 m/s used to give a final speed of -3.6e6 km/h)
WIND_MPS = Range(-70.0, 70.0, "m/s", "a category-5 hurricane's sustained wind")
#: friction coefficient of a road or of the controller's prior
MU = Range(0.0, MU_MAX, "", "a friction coefficient", lo_open=True)
#: a duration of simulated or wall time, s
DURATION_S = Range(0.0, math.inf, "s", "", lo_open=True, hi_open=True)
#: the fastest control period tvhil runs and benchmarks (1 kHz; also the simulated plant's step), s
PERIOD_MIN_S = 0.001


def period_s() -> Range:
    """The control period, s: from 1 kHz (:data:`PERIOD_MIN_S`) up to 2/3 of the DBC's E2E receiver timeout
    (3 x GenMsgCycleTime 10 ms = 30 ms -> 20 ms): a node counts a frame as missed after 1.5 periods, which must
    come before the receivers time out (measured with ``tvhil demo``: 20 ms runs clean; 30 ms and 40 ms time frames
    out, NO_NEW_DATA on every message, and the inverters fall back)."""
    return Range(PERIOD_MIN_S, _dbc_facts()[2] / 1.5, "s", "1 kHz up to 2/3 of the DBC's E2E timeout")


#: classical CAN's bit rate, bit/s (ISO 11898-1: at most 1 Mbit/s)
BITRATE = Range(1.0, 1_000_000.0, "bit/s", "classical CAN runs at most 1 Mbit/s")
