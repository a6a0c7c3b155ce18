"""The default Rerun layout (blueprint) and the series styles: which signals share a plot, in which colour."""

from __future__ import annotations

import inspect
from typing import Any, Sequence

from tvhil.telemetry.sink import Rgb


#: entity path -> (legend name, colour) for the signals that share a plot
STYLE: dict[str, tuple[str, Rgb]] = {
    "vehicle/state/r_rps": ("r (truth)", (66, 133, 244)),
    "tvc/r_ref_rps": ("r_ref", (255, 152, 0)),
    "tvc/yaw_rate_rps": ("r (measured)", (120, 190, 255)),
    "vehicle/state/beta_rad": ("beta (truth)", (66, 133, 244)),
    "tvc/beta_est_rad": ("beta (estimate)", (233, 30, 99)),
    "vehicle/state/vy_mps": ("vy (truth)", (66, 133, 244)),
    "tvc/vy_est_mps": ("vy (estimate)", (233, 30, 99)),
    "vehicle/road/mu_left": ("mu left (truth)", (66, 133, 244)),
    "vehicle/road/mu_right": ("mu right (truth)", (120, 190, 255)),
    "tvc/mu_est": ("mu (estimate)", (233, 30, 99)),
    "tvc/t_rl_cmd_nm": ("T_RL cmd", (0, 188, 212)),
    "tvc/t_rr_cmd_nm": ("T_RR cmd", (255, 87, 34)),
    "vehicle/motor/t_rl_nm": ("T_RL applied", (0, 120, 140)),
    "vehicle/motor/t_rr_nm": ("T_RR applied", (170, 50, 20)),
    "tvc/t_rl_max_nm": ("T_RL max", (130, 220, 230)),
    "tvc/t_rl_min_nm": ("T_RL min", (130, 220, 230)),
    "tvc/t_rr_max_nm": ("T_RR max", (255, 180, 150)),
    "tvc/t_rr_min_nm": ("T_RR min", (255, 180, 150)),
    "tvc/mz_demand_nm": ("M_z demand", (255, 193, 7)),
    "tvc/mz_achieved_nm": ("M_z achieved (allocated)", (76, 175, 80)),
    "vehicle/motor/mz_rear_nm": ("M_z achieved (truth)", (156, 39, 176)),
    **{f"vehicle/wheel/{w}/{q}": (f"{w.upper()} {q.split('_')[0]}", c)
       for w, c in (("fl", (66, 133, 244)), ("fr", (76, 175, 80)), ("rl", (255, 152, 0)), ("rr", (233, 30, 99)))
       for q in ("fz_n", "alpha_rad", "fx_n", "fy_n", "kappa", "omega_rps")},
}

#: entity paths the default blueprint shows (tests check that a recording holds each of them)
YAW_PLOT = ["vehicle/state/r_rps", "tvc/r_ref_rps", "tvc/yaw_rate_rps"]
TORQUE_PLOT = ["tvc/t_rl_cmd_nm", "tvc/t_rr_cmd_nm", "vehicle/motor/t_rl_nm", "vehicle/motor/t_rr_nm",
               "tvc/t_rl_min_nm", "tvc/t_rl_max_nm", "tvc/t_rr_min_nm", "tvc/t_rr_max_nm"]
BOUNDS_PLOT = ["tvc/motor_bound_rl_nm", "tvc/motor_bound_rr_nm", "tvc/power_bound_rl_nm", "tvc/power_bound_rr_nm",
               "tvc/friction_bound_rl_nm", "tvc/friction_bound_rr_nm"]
BETA_PLOT = ["vehicle/state/beta_rad", "tvc/beta_est_rad"]
VY_PLOT = ["vehicle/state/vy_mps", "tvc/vy_est_mps"]
MU_PLOT = ["vehicle/road/mu_left", "vehicle/road/mu_right", "tvc/mu_est"]
MZ_PLOT = ["tvc/mz_demand_nm", "tvc/mz_achieved_nm", "vehicle/motor/mz_rear_nm"]
SOLVER_PLOT = ["tvc/solver_status", "tvc/solver_iterations", "tvc/mode", "tvc/faults"]
TIMING_PLOT = ["tvc/solve_time_us", "tvc/step_time_us"]
STEER_PLOT = ["vehicle/driver/steer_wheel_rad"]
VX_PLOT = ["vehicle/state/vx_mps"]
TSUM_PLOT = ["vehicle/driver/torque_sum_nm"]
CAN_PLOT = ["can/latency_us"]
CAN_RATE_PLOT = ["can/rate"]
CAN_ERR_PLOT = ["can/counters/e2e_errors", "can/counters/misses", "can/counters/fallback",
                "can/counters/commands_rejected"]
TYRE_FZ_PLOT = [f"vehicle/wheel/{w}/fz_n" for w in ("fl", "fr", "rl", "rr")]
TYRE_ALPHA_PLOT = [f"vehicle/wheel/{w}/alpha_rad" for w in ("fl", "fr", "rl", "rr")]
TYRE_KAPPA_PLOT = [f"vehicle/wheel/{w}/kappa" for w in ("fl", "fr", "rl", "rr")]
TOPDOWN = "vehicle/topdown"


def default_blueprint(window_s: float | None = 10.0, timeline: str = "sim_time") -> Any:
    """The default layout sent with every recording.

    Left: the top-down view (cones, driven path, the car with its wheels and tyre-force arrows) over the driver
    inputs and the CAN health. Right, a grid: r and r_ref, the rear torques with their bounds, sideslip truth vs
    estimate (beta and vy), M_z demanded and achieved, the solver, tyre loads and slip angles. ``window_s``: the
    plots show the last ``window_s`` seconds before the time cursor, and the cursor follows the newest data (a
    scrolling window while live; opening a file shows its end); None shows everything.
    """
    import rerun.blueprint as rrb

    ranges: Any = None
    if window_s is not None:
        ranges = rrb.VisibleTimeRange(
            timeline,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-float(window_s)),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )

    def plot(name: str, contents: Sequence[str]) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ /{c}/**" for c in contents],
                                  time_ranges=ranges, plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop))

    topdown = rrb.Spatial2DView(name="Top-down (x forward, y left)", origin=TOPDOWN, background=[24, 28, 32])
    left = rrb.Vertical(
        topdown,
        rrb.Tabs(plot("Steering wheel", STEER_PLOT), plot("T_sum", TSUM_PLOT), plot("Speed vx", VX_PLOT)),
        rrb.Tabs(plot("CAN latency", CAN_PLOT), plot("CAN rates", CAN_RATE_PLOT), plot("CAN errors", CAN_ERR_PLOT)),
        row_shares=[3, 2, 2],
    )
    right = rrb.Grid(
        plot("Yaw rate r vs r_ref", YAW_PLOT),
        rrb.Tabs(plot("Rear torques and bounds", TORQUE_PLOT), plot("Bounds: motor, power, friction", BOUNDS_PLOT)),
        rrb.Tabs(plot("Sideslip beta: truth vs estimate", BETA_PLOT), plot("vy: truth vs estimate", VY_PLOT),
                 plot("Friction mu: truth vs estimate", MU_PLOT)),
        plot("Yaw moment M_z", MZ_PLOT),
        rrb.Tabs(plot("Solver, mode, faults", SOLVER_PLOT), plot("Solve and step time", TIMING_PLOT)),
        rrb.Tabs(plot("Tyre F_z", TYRE_FZ_PLOT), plot("Slip angles", TYRE_ALPHA_PLOT),
                 plot("Slip ratios (wheel spin)", TYRE_KAPPA_PLOT)),
        grid_columns=2,
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=timeline, **_follow(rrb.TimePanel)),
        collapse_panels=False,
    )


def _follow(time_panel: Any) -> dict[str, Any]:
    """``play_state="following"`` where the SDK's ``TimePanel`` takes it (rerun 0.41-0.45; 0.46 dropped the
    argument, and its viewer follows a live stream by default)."""
    try:
        takes = "play_state" in inspect.signature(time_panel.__init__).parameters
    except (TypeError, ValueError):
        takes = False
    return {"play_state": "following"} if takes else {}
