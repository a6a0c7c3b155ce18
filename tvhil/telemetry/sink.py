"""The telemetry sink protocols nodes take as an argument (``TelemetrySink``, ``SceneSink``) and ``NullSink``.

Design notes: docs/design/telemetry.md."""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Mapping, Protocol, Sequence, runtime_checkable

if TYPE_CHECKING:  # for the annotations only: every node imports this module, not every node needs numpy
    import numpy as np
    from numpy.typing import NDArray

#: a 2-D point (x, y), m
Point2 = tuple[float, float]
#: an RGB colour, 0..255
Rgb = tuple[int, int, int]


class TelemetrySink(Protocol):
    """Receives named scalar signals stamped with a time line value."""

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Log ``values`` under ``entity/<name>`` at time ``t_s`` (s on the node's time line)."""
        ...

    def close(self) -> None:
        """Flush and close (called once at shutdown)."""
        ...


@runtime_checkable
class SceneSink(TelemetrySink, Protocol):
    """A sink that also takes 2-D geometry and whole columns. ``t_s=None`` logs static data (e.g. cones)."""

    def points(self, entity: str, t_s: float | None, xy: Sequence[Point2], *, color: Rgb | None = None,
               radius: float | None = None) -> None:
        """2-D points at ``entity``."""
        ...

    def strips(self, entity: str, t_s: float | None, strips: Sequence[Sequence[Point2]], *,
               color: Rgb | None = None, width: float | None = None) -> None:
        """2-D line strips (polylines; close a polygon by repeating its first point)."""
        ...

    def arrows(self, entity: str, t_s: float | None, origins: Sequence[Point2], vectors: Sequence[Point2], *,
               color: Rgb | None = None) -> None:
        """2-D arrows from ``origins`` along ``vectors``."""
        ...

    def columns(self, entity: str, t_s: NDArray[np.float64], values: Mapping[str, NDArray[np.float64]]) -> None:
        """Whole time series at once: ``values[name][i]`` at ``t_s[i]`` under ``entity/<name>``."""
        ...


class NullSink:
    """A sink that drops everything (telemetry off)."""

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Drop."""

    def points(self, entity: str, t_s: float | None, xy: Sequence[Point2], *, color: Rgb | None = None,
               radius: float | None = None) -> None:
        """Drop."""

    def strips(self, entity: str, t_s: float | None, strips: Sequence[Sequence[Point2]], *,
               color: Rgb | None = None, width: float | None = None) -> None:
        """Drop."""

    def arrows(self, entity: str, t_s: float | None, origins: Sequence[Point2], vectors: Sequence[Point2], *,
               color: Rgb | None = None) -> None:
        """Drop."""

    def columns(self, entity: str, t_s: NDArray[np.float64], values: Mapping[str, NDArray[np.float64]]) -> None:
        """Drop."""

    def close(self) -> None:
        """Nothing to flush."""


class RestampSink:
    """Forwards scalars to ``sink`` stamped with ``now()`` instead of the caller's time (``close`` is not forwarded).

    Both nodes in one process: the controller node's clock runs ahead of simulated time by the car's arming cycles,
    so the in-process link stamps the controller's signals with the car's simulated time, putting both on one
    ``sim_time`` line exactly.
    """

    def __init__(self, sink: TelemetrySink, now: Callable[[], float]) -> None:
        self.sink = sink
        self.now = now

    def scalars(self, entity: str, t_s: float, values: Mapping[str, float]) -> None:
        """Forward with the time from ``now()``."""
        self.sink.scalars(entity, self.now(), values)

    def close(self) -> None:
        """The owner of ``sink`` closes it."""
