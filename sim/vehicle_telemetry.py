"""The simulated car's telemetry (truth signals, CAN health, the top-down view) through any telemetry sink,
live per cycle or a finished trace in batch. Design notes: docs/design/sim.md."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence


from sim.maneuvers import Maneuver
from sim.vehicle import CONTROL_COLUMNS, TRUTH_COLUMNS, WHEELS, SimulatedVehicle
from tvhil.config.vehicle import VehicleParams
from tvhil.telemetry.sink import NullSink, Point2, SceneSink, TelemetrySink
from tvhil.telemetry.trace import Trace

if TYPE_CHECKING:
    from sim.vehicle_node import VehicleNode

TOPDOWN = "vehicle/topdown"
#: tyre force arrows: metres per newton in the top-down view (5 kN -> 2.5 m)
FORCE_SCALE_M_PER_N = 0.5e-3
FRONT_OVERHANG_M = 0.9
REAR_OVERHANG_M = 1.0
WHEEL_WIDTH_M = 0.24

_STATE = ("vx_mps", "vy_mps", "r_rps", "beta_rad", "delta_rad", "ax_mps2", "ay_mps2", "x_m", "y_m", "psi_rad")
_MOTOR = ("t_rl_cmd_nm", "t_rr_cmd_nm", "t_rl_nm", "t_rr_nm", "mz_rear_nm")


def _groups() -> list[tuple[str, list[tuple[str, int]]]]:
    """(entity, [(signal name, trace column index)]) of the truth signals."""
    idx = {c: i for i, c in enumerate(TRUTH_COLUMNS)}
    out: list[tuple[str, list[tuple[str, int]]]] = [
        ("vehicle/driver", [("steer_wheel_rad", idx["steer_wheel_rad"]), ("torque_sum_nm", idx["torque_sum_nm"])]),
        ("vehicle/state", [(c, idx[c]) for c in _STATE]),
        ("vehicle/motor", [(c, idx[c]) for c in _MOTOR]),
    ]
    for w in WHEELS:
        out.append((f"vehicle/wheel/{w}", [(f"{q}_n", idx[f"{q}_{w}_n"]) for q in ("fz", "fx", "fy")]
                    + [("alpha_rad", idx[f"alpha_{w}_rad"]), ("kappa", idx[f"kappa_{w}"]),
                       ("omega_rps", idx[f"omega_{w}_rps"]), ("brake_nm", idx[f"brake_{w}_nm"])]))
    out.append(("vehicle/road", [(c, idx[c]) for c in ("mu", "mu_left", "mu_right", "grade_rad", "wind_mps")]))
    return out


TRUTH_GROUPS = _groups()
_I = {c: i for i, c in enumerate(TRUTH_COLUMNS)}


def _screen(x: float, y: float) -> Point2:
    return (x, -y)


class TopDown:
    """Geometry of the top-down view for one car: outline and wheels as line strips, tyre forces as arrows."""

    def __init__(self, params: VehicleParams) -> None:
        lf, lr = params.lf_m, params.lr_m
        hw = 0.5 * params.width_m
        self.outline = [(lf + FRONT_OVERHANG_M, hw), (lf + FRONT_OVERHANG_M, -hw), (-lr - REAR_OVERHANG_M, -hw),
                        (-lr - REAR_OVERHANG_M, hw), (lf + FRONT_OVERHANG_M, hw)]
        hf, hr = 0.5 * params.track_front_m, 0.5 * params.track_rear_m
        self.wheel_pos = [(lf, hf), (lf, -hf), (-lr, hr), (-lr, -hr)]
        a, b = params.rolling_radius_m, 0.5 * WHEEL_WIDTH_M
        self.wheel_shape = [(a, b), (a, -b), (-a, -b), (-a, b), (a, b)]

    def scene(self, x: float, y: float, psi: float, delta: float, fx: Sequence[float], fy: Sequence[float]
              ) -> tuple[list[list[Point2]], list[Point2], list[Point2]]:
        """(strips: outline + 4 wheels, arrow origins, arrow vectors) in screen coordinates."""
        c, s = math.cos(psi), math.sin(psi)

        def world(px: float, py: float) -> Point2:
            return _screen(x + c * px - s * py, y + s * px + c * py)

        strips = [[world(px, py) for px, py in self.outline]]
        origins: list[Point2] = []
        vectors: list[Point2] = []
        cd, sd = math.cos(delta), math.sin(delta)
        for i, (wx, wy) in enumerate(self.wheel_pos):
            steered = i < 2
            wc, ws = (cd, sd) if steered else (1.0, 0.0)
            strips.append([world(wx + wc * px - ws * py, wy + ws * px + wc * py) for px, py in self.wheel_shape])
            origins.append(world(wx, wy))
            # wheel frame -> body frame -> world (then screen: y flipped)
            bx = wc * fx[i] - ws * fy[i]
            by = ws * fx[i] + wc * fy[i]
            vectors.append(((c * bx - s * by) * FORCE_SCALE_M_PER_N, -(s * bx + c * by) * FORCE_SCALE_M_PER_N))
        return strips, origins, vectors


def log_cones(sink: SceneSink, maneuver: Maneuver) -> None:
    """The maneuver's cones (double lane change), static."""
    if maneuver.cones:
        sink.points(f"{TOPDOWN}/cones", None, [_screen(x, y) for x, y in maneuver.cones], color=(255, 140, 0),
                    radius=0.15)


class VehicleTelemetry:
    """Per-cycle telemetry of a :class:`~sim.vehicle_node.VehicleNode` (one :meth:`on_cycle` call per cycle).

    ``can_every``: cycles between CAN counter samples (rates are averaged over them); ``path_every``: cycles between
    updates of the driven path (the whole path so far, one strip). A :class:`~tvhil.telemetry.sink.NullSink` costs nothing.
    """

    def __init__(self, sink: TelemetrySink, car: SimulatedVehicle, *, can_every: int = 10, path_every: int = 10) -> None:
        self.sink = sink
        self.car = car
        self.enabled = not isinstance(sink, NullSink)
        self.scene_sink: SceneSink | None = sink if self.enabled and isinstance(sink, SceneSink) else None
        self.can_every = max(1, can_every)
        self.path_every = max(1, path_every)
        self.topdown = TopDown(car.params)
        self._rows_seen = 0
        self._latency_seen = 0
        self._started = False
        self._path: list[Point2] = []
        self._last_counts: dict[int, int] = {}
        self._names: dict[int, str] = {}

    def on_cycle(self, node: VehicleNode) -> None:
        """Log the cycle that just ended: truth at the trace's newest row, CAN health, the top-down scene."""
        if not self.enabled:
            return
        sink = self.sink
        rep = node.report
        period = node.period_s
        t_cycle = (rep.cycles - 1) * period
        if not self._started:
            self._started = True
            self._names = {i.frame_id: i.name for i in node.codec.message_info()}
            self._last_counts = self._counts(node)
            if self.scene_sink is not None:
                log_cones(self.scene_sink, self.car.maneuver)
        # ---- CAN: round-trip latency of this cycle, counters every can_every cycles
        if len(rep.latency_s) > self._latency_seen:
            self._latency_seen = len(rep.latency_s)
            sink.scalars("can", t_cycle, {"latency_us": rep.latency_s.last * 1e6})
        if rep.cycles % self.can_every == 0:
            self._log_can(node, t_cycle)
        # ---- truth: the trace's newest row (the end of this cycle)
        trace = self.car.trace
        if trace.count == self._rows_seen:
            return
        self._rows_seen = trace.count
        row = trace.latest
        assert row is not None
        t = row[0]
        for entity, cols in TRUTH_GROUPS:
            sink.scalars(entity, t, {name: row[i] for name, i in cols})
        scene = self.scene_sink
        if scene is None:
            return
        x, y = row[_I["x_m"]], row[_I["y_m"]]
        self._path.append(_screen(x, y))
        if rep.cycles % self.path_every == 0 or self.car.done:
            scene.strips(f"{TOPDOWN}/path", t, [list(self._path)], color=(120, 200, 255), width=0.08)
        log_scene(scene, self.topdown, t, row)

    def _counts(self, node: VehicleNode) -> dict[int, int]:
        out = dict(node.port.frames_sent)
        for fid, n in node.port.frames_received.items():
            out[fid] = out.get(fid, 0) + n
        return out

    def _log_can(self, node: VehicleNode, t: float) -> None:
        counts = self._counts(node)
        window = self.can_every * node.period_s
        rates = {self._names.get(fid, f"0x{fid:03X}"): (n - self._last_counts.get(fid, 0)) / window
                 for fid, n in sorted(counts.items())}
        self._last_counts = counts
        self.sink.scalars("can/rate", t, rates)
        e2e = 0
        for rx in node.codec.receivers.values():
            for status, n in rx.counts.items():
                if status.name not in ("OK", "INITIAL"):
                    e2e += n
        rep = node.report
        self.sink.scalars("can/counters", t, {
            "e2e_errors": float(e2e), "misses": float(rep.misses), "fallback": float(node.in_fallback),
            "commands_rejected": float(sum(rep.commands_rejected.values())),
            "frames_sent": float(sum(node.port.frames_sent.values())),
            "frames_received": float(sum(node.port.frames_received.values())),
        })


def log_scene(sink: SceneSink, topdown: TopDown, t: float, row: Sequence[float]) -> None:
    """The car's outline, wheels and tyre-force arrows at trace row ``row`` (time ``t``)."""
    fx = [row[_I[f"fx_{w}_n"]] for w in WHEELS]
    fy = [row[_I[f"fy_{w}_n"]] for w in WHEELS]
    strips, origins, vectors = topdown.scene(row[_I["x_m"]], row[_I["y_m"]], row[_I["psi_rad"]], row[_I["delta_rad"]],
                                             fx, fy)
    sink.strips(f"{TOPDOWN}/body", t, strips, color=(230, 230, 230), width=0.06)
    sink.arrows(f"{TOPDOWN}/forces", t, origins, vectors, color=(255, 80, 80))


#: trace control column -> (signal under ``tvc/``, scale): the names the controller node logs live
_CONTROL_SIGNALS: dict[str, tuple[str, float]] = {
    **{c: (c, 1.0) for c in CONTROL_COLUMNS if c != "solve_time_s"},
    "solve_time_s": ("solve_time_us", 1e6),
}


def log_trace(sink: SceneSink, trace: Trace, maneuver: Maneuver, params: VehicleParams, *,
              control_period_s: float = 0.01, scene_hz: float = 25.0, path_hz: float = 10.0) -> None:
    """A finished batch run as whole columns: truth at the trace's rate, the controller's signals (``tvc/``) once
    per control period at the period's start, and the top-down scene at ``scene_hz`` (path at ``path_hz``)."""
    t = trace["t_s"]
    if len(t) == 0:
        return
    for entity, cols in TRUTH_GROUPS:
        sink.columns(entity, t, {name: trace[TRUTH_COLUMNS[i]] for name, i in cols})
    dt = float(t[1] - t[0]) if len(t) > 1 else float(t[0])
    spc = max(1, int(round(control_period_s / dt)))
    t_ctrl = t[::spc] - dt
    tvc = {name: trace[col][::spc] * scale for col, (name, scale) in _CONTROL_SIGNALS.items() if col in trace}
    tvc["t_rl_cmd_nm"] = trace["t_rl_cmd_nm"][::spc]
    tvc["t_rr_cmd_nm"] = trace["t_rr_cmd_nm"][::spc]
    tvc["yaw_rate_rps"] = trace["r_rps"][::spc]
    sink.columns("tvc", t_ctrl, tvc)
    log_cones(sink, maneuver)
    topdown = TopDown(params)
    every = max(1, int(round(1.0 / (scene_hz * dt))))
    path_every = max(1, int(round(1.0 / (path_hz * dt))))
    x, y = trace["x_m"], trace["y_m"]
    n = len(t)
    for i, row in zip(range(every - 1, n, every), trace.array()[every - 1::every].tolist()):
        log_scene(sink, topdown, float(t[i]), row)
    for i in list(range(path_every - 1, n, path_every)) + ([n - 1] if (n - 1) % path_every != path_every - 1 else []):
        sink.strips(f"{TOPDOWN}/path", float(t[i]), [[_screen(float(a), float(b)) for a, b in
                                                      zip(x[: i + 1: 10], y[: i + 1: 10])] + [_screen(float(x[i]), float(y[i]))]],
                    color=(120, 200, 255), width=0.08)
