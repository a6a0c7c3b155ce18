"""Piecewise-linear schedules of a value along time (friction, grade, head wind)."""

from __future__ import annotations

import bisect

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
    def parse(cls, text: str, what: str) -> "Schedule":
        """``"0.5"`` (constant) or ``"0:1.0,4:1.0,4.5:0.5"`` (time s : value pairs)."""
        try:
            if ":" not in text:
                return cls.const(float(text))
            pts = []
            for part in text.split(","):
                t, v = part.split(":")
                pts.append((float(t), float(v)))
            return cls(pts)
        except ValueError:
            raise UsageError(f"{what}: expected a number or 't:value,t:value,...', got {text!r}") from None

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
