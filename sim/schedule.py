"""Piecewise-linear schedules of a value along time (friction, grade, head wind) and the road's friction under the
left and the right wheels (:class:`RoadFriction`: split mu, mu changing along time or along the path)."""

from __future__ import annotations

import bisect
import math

from tvhil.config.bounds import MU_MAX, Range, named
from tvhil.errors import UsageError


class Schedule:
    """Value along time: linear between (t, v) points, constant outside them."""

    def __init__(self, points: list[tuple[float, float]]) -> None:
        if not points:
            raise UsageError("a schedule needs at least one point")
        pts = sorted(points)
        self.times = [float(t) for t, _ in pts]
        self.values = [float(v) for _, v in pts]
        self.constant = len(set(self.values)) == 1

    @classmethod
    def const(cls, value: float) -> "Schedule":
        """A schedule that is ``value`` at all times."""
        return cls([(0.0, value)])

    @classmethod
    def parse(cls, text: str, what: str, accepted: Range | None = None) -> "Schedule":
        """``"0.5"`` (constant) or ``"0:1.0,4:1.0,4.5:0.5"`` (time s : value pairs); times finite, >= 0 and
        distinct, every value finite and inside ``accepted``. Any error is one :class:`UsageError` that starts with
        ``what`` (the option's name) and the text: ``--grade nan: ...``."""
        head = named(what, text)
        try:
            if ":" not in text:
                pts = [(0.0, float(text))]
            else:
                pts = []
                for part in text.split(","):
                    t_txt, v_txt = part.split(":")
                    pts.append((float(t_txt), float(v_txt)))
        except ValueError:
            raise UsageError(f"{head}: expected a number or 't:value,t:value,...'") from None
        for t, v in pts:
            if not (math.isfinite(t) and t >= 0.0):
                raise UsageError(f"{head}: time {_num(t)} s must be finite and >= 0")
            why = accepted.problem(v) if accepted is not None else (None if math.isfinite(v) else "must be finite")
            if why is not None:
                raise UsageError(f"{head}: " + (f"{_num(v)} " if len(pts) > 1 else "") + why)
        times = sorted(t for t, _ in pts)
        if any(a == b for a, b in zip(times, times[1:])):
            raise UsageError(f"{head}: a time repeats (a step needs two distinct points)")
        return cls(pts)

    def __call__(self, t_s: float) -> float:
        if self.constant:
            return self.values[0]
        i = bisect.bisect_right(self.times, t_s)
        if i == 0:
            return self.values[0]
        if i >= len(self.times):
            return self.values[-1]
        t0, t1 = self.times[i - 1], self.times[i]
        v0, v1 = self.values[i - 1], self.values[i]
        return v0 + (v1 - v0) * (t_s - t0) / (t1 - t0)

    def min(self) -> float:
        """Smallest value the schedule takes."""
        return min(self.values)

    def max(self) -> float:
        """Largest value the schedule takes."""
        return max(self.values)


#: prefix of a side's text that makes it a schedule along the distance travelled instead of time
DISTANCE_PREFIX = "x:"


def _num(v: float) -> str:
    """Shortest text that reads back as ``v`` exactly ("1" rather than "1.0")."""
    s = repr(float(v))
    return s[:-2] if s.endswith(".0") else s


class RoadFriction:
    """Tyre-road friction coefficient (-) under the LEFT and the RIGHT wheels, each a piecewise-linear
    :class:`Schedule` along time (s) or along the distance travelled (m; ``s = integral of the speed``).

    Text forms (:meth:`parse`), each side one of ``0.8`` (constant), ``0:1.0,2.5:0.3`` (time s : mu) or
    ``x:0:1.0,50:0.3`` (distance m : mu); ``LEFT/RIGHT`` gives the sides separately (split mu), a single side
    text is both. Every mu lies in (0, 2]; times and distances are finite, >= 0 and distinct (any order).
    """

    def __init__(
        self,
        left: Schedule,
        right: Schedule | None = None,
        *,
        left_by_distance: bool = False,
        right_by_distance: bool | None = None,
    ) -> None:
        """``right`` None: the same as ``left`` (uniform road); ``*_by_distance``: that side's schedule is keyed
        by the distance travelled, m, instead of time, s (``right_by_distance`` None: as the left side)."""
        self.left = left
        self.right = right if right is not None else left
        self.left_by_distance = left_by_distance
        self.right_by_distance = left_by_distance if right_by_distance is None else right_by_distance

    # ------------------------------------------------------------------------------------------- construction
    @classmethod
    def uniform(cls, value: float | Schedule) -> "RoadFriction":
        """The same friction under both sides: a constant ``value`` or a time :class:`Schedule`."""
        return cls(value if isinstance(value, Schedule) else Schedule.const(float(value)))

    @classmethod
    def parse(cls, text: str, what: str) -> "RoadFriction":
        """``"0.8"``, ``"0:1.0,2.5:0.3"``, ``"x:0:1.0,50:0.3"`` or ``"LEFT/RIGHT"`` of those (see the class);
        any error is one :class:`UsageError` that starts with ``what`` (the option's name)."""
        sides = text.split("/")
        if len(sides) > 2:
            raise UsageError(f"{what}: expected MU or LEFT/RIGHT (one '/'), got {text!r}")
        (left, lx), *rest = [cls._parse_side(s, what, text) for s in sides]
        right, rx = rest[0] if rest else (left, lx)
        return cls(left, right, left_by_distance=lx, right_by_distance=rx)

    @staticmethod
    def _parse_side(side: str, what: str, text: str) -> tuple[Schedule, bool]:
        """One side's text -> (schedule, keyed by distance)."""
        body = side.strip()
        by_distance = body.startswith(DISTANCE_PREFIX)
        if by_distance:
            body = body[len(DISTANCE_PREFIX):]
        key = "s" if by_distance else "t"
        form = (
            f"a number, a time schedule 't:mu,t:mu,...', a distance schedule 'x:s:mu,s:mu,...' or LEFT/RIGHT of "
            f"those, got {text!r}"
        )
        try:
            if ":" not in body:
                pts = [(0.0, float(body))]
            else:
                pts = []
                for part in body.split(","):
                    k_txt, v_txt = part.split(":")
                    pts.append((float(k_txt), float(v_txt)))
        except ValueError:
            raise UsageError(f"{what}: expected {form}") from None
        for k, v in pts:
            if not (math.isfinite(v) and 0.0 < v <= MU_MAX):
                raise UsageError(f"{what}: friction must lie in (0, {MU_MAX:g}], got {_num(v)} in {text!r}")
            if not (math.isfinite(k) and k >= 0.0):
                raise UsageError(f"{what}: {key} must be finite and >= 0, got {_num(k)} in {text!r}")
        keys = sorted(k for k, _ in pts)
        if any(a == b for a, b in zip(keys, keys[1:])):
            raise UsageError(f"{what}: {key} repeats in {text!r} (a step needs two distinct points)")
        return Schedule(pts), by_distance

    # ------------------------------------------------------------------------------------------------ values
    def at(self, t_s: float, s_m: float = 0.0) -> tuple[float, float]:
        """(left, right) friction at time ``t_s`` (s) after ``s_m`` metres travelled (only distance-keyed sides
        use ``s_m``; 0 at the start)."""
        return (
            self.left(s_m if self.left_by_distance else t_s),
            self.right(s_m if self.right_by_distance else t_s),
        )

    def min(self) -> float:
        """Lowest friction anywhere, either side (what a controller should assume)."""
        return min(self.left.min(), self.right.min())

    def max(self) -> float:
        """Highest friction anywhere, either side."""
        return max(self.left.max(), self.right.max())

    @property
    def constant(self) -> bool:
        """Both sides are constant (they may differ: a constant split)."""
        return self.left.constant and self.right.constant

    @property
    def by_distance(self) -> bool:
        """Some side is keyed by the distance travelled (``at`` needs ``s_m``)."""
        return self.left_by_distance or self.right_by_distance

    @property
    def split(self) -> bool:
        """Left and right differ somewhere (compared at every break point of both: piecewise linear)."""
        if self.left is self.right and self.left_by_distance == self.right_by_distance:
            return False
        if self.left_by_distance != self.right_by_distance:
            return not (self.constant and self.left.values[0] == self.right.values[0])
        keys = set(self.left.times) | set(self.right.times)
        return any(self.left(k) != self.right(k) for k in keys)

    def __call__(self, t_s: float) -> float:
        """The one friction of a uniform time-keyed road at ``t_s``, for code that takes a single mu
        (a :class:`Schedule`); a split or distance-keyed road raises :class:`UsageError`."""
        if self.split or (self.by_distance and not self.constant):
            raise UsageError(f"road friction {self}: split or distance-keyed mu needs a plant with per-side friction")
        return self.left(t_s)

    # -------------------------------------------------------------------------------------------------- text
    @staticmethod
    def _side_text(s: Schedule, by_distance: bool) -> str:
        if s.constant and not by_distance:
            return _num(s.values[0])
        pts = ",".join(f"{_num(k)}:{_num(v)}" for k, v in zip(s.times, s.values))
        return (DISTANCE_PREFIX if by_distance else "") + pts

    def __str__(self) -> str:
        """Canonical text that :meth:`parse` reads back to the same road (one side when not split)."""
        left = self._side_text(self.left, self.left_by_distance)
        if not self.split:
            return left
        return f"{left}/{self._side_text(self.right, self.right_by_distance)}"

    def __repr__(self) -> str:
        return f"RoadFriction({str(self)!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RoadFriction) and str(self) == str(other)

    def __hash__(self) -> int:
        return hash(str(self))
