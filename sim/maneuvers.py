"""Driver inputs for the standard maneuvers: steering-wheel angle (rad, positive left) over time and plant state,
and for some maneuvers the pedals. Design notes: docs/design/sim.md."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

from sim.drivers import pure_pursuit_delta
from tvhil.errors import UsageError
from tvhil.config.vehicle import VehicleParams

if TYPE_CHECKING:  # the maneuvers only read the state's pose and speed: no need to load the plant
    from sim.plant import PlantState

DEG = math.pi / 180.0


def steer_wheel_for_ay(p: VehicleParams, vx_mps: float, ay_mps2: float) -> float:
    """Steering-wheel angle (rad) whose linear steady state gives lateral acceleration ``ay_mps2`` at ``vx_mps``."""
    delta = ay_mps2 * (p.wheelbase_m + p.understeer_gradient * vx_mps * vx_mps) / (vx_mps * vx_mps)
    return delta * p.steering_ratio


@dataclass
class Maneuver:
    """A maneuver: steering law, duration and the times the KPIs refer to.

    Attributes:
        name: CLI name.
        duration_s: simulated time, s.
        steer: (t_s, state) -> steering-wheel angle, rad. Closed-loop laws may keep state between calls (calls
            come in non-decreasing time; an earlier time than the last call starts a new run).
        steer_start_s / steer_end_s: beginning and completion of steer (FMVSS 126 time references), s; the KPIs'
            yaw-rate window starts at ``steer_start_s``.
        coast_from_s: the driver releases the pedal from this time (None: speed is held).
        cones: (x, y) cone positions, m, for the top-down view (double lane change).
        info: parameters worth printing (amplitudes in deg, rates in deg/s, accelerations in g, lengths in m).
        start_speed_mps: the car starts at this speed, m/s, instead of the ``--speed`` (which stays the driver's
            target); None: at the ``--speed``.
        torque_demand_nm: t_s -> open-loop T_sum, N m at the wheels (both rear motors), that the driver asks for
            until the target speed is first reached, then it holds that speed (:class:`sim.drivers.LongitudinalDriver`);
            None: speed hold throughout.
        decel_mps2: t_s -> deceleration request, m/s^2 (> 0 brakes; 0: none, the speed is held); None: never brakes.
        steer_hold_from_s: the steering wheel is held fixed from this time on (already part of ``steer``;
            for plots and KPIs), s; None: never.
    """

    name: str
    duration_s: float
    steer: Callable[[float, PlantState], float]
    steer_start_s: float = 1.0
    steer_end_s: float = 1.0
    coast_from_s: float | None = None
    cones: list[tuple[float, float]] = field(default_factory=list)
    info: dict[str, float] = field(default_factory=dict)
    start_speed_mps: float | None = None
    torque_demand_nm: Callable[[float], float] | None = None
    decel_mps2: Callable[[float], float] | None = None
    steer_hold_from_s: float | None = None


def constant(p: VehicleParams, vx_mps: float, amplitude_deg: float | None = None, duration_s: float = 8.0) -> Maneuver:
    """Constant steer: ramp in 0.5 s from t = 1 s to a steering-wheel angle (default: 0.3 g steady state)."""
    amp = amplitude_deg * DEG if amplitude_deg is not None else steer_wheel_for_ay(p, vx_mps, 0.3 * p.gravity_mps2)

    def steer(t: float, _st: PlantState) -> float:
        return amp * min(max((t - 1.0) / 0.5, 0.0), 1.0)

    return Maneuver("constant", duration_s, steer, 1.0, 1.5, info={"amplitude_deg": amp / DEG})


def step_steer(
    p: VehicleParams, vx_mps: float, amplitude_deg: float | None = None, rate_degps: float = 400.0, duration_s: float = 6.0
) -> Maneuver:
    """ISO 7401 step steer: at t = 1 s the steering wheel goes at ``rate_degps`` (200-500 deg/s) to the angle that
    gives 4 m/s^2 steady state (the standard's reference level), then holds."""
    amp = amplitude_deg * DEG if amplitude_deg is not None else steer_wheel_for_ay(p, vx_mps, 4.0)
    rise = abs(amp) / (rate_degps * DEG)
    t0 = 1.0

    def steer(t: float, _st: PlantState) -> float:
        return amp * min(max((t - t0) / rise, 0.0), 1.0)

    return Maneuver("step-steer", duration_s, steer, t0, t0 + rise, info={"amplitude_deg": amp / DEG, "rate_degps": rate_degps})


def sine_with_dwell(
    p: VehicleParams,
    vx_mps: float,
    amplitude_factor: float = 6.5,
    frequency_hz: float = 0.7,
    dwell_s: float = 0.5,
    duration_s: float = 5.0,
    direction: int = 1,
) -> Maneuver:
    """FMVSS 126 / ISO 19365 sine with dwell: 0.7 Hz sine, 500 ms dwell at the second peak.

    Amplitude = ``amplitude_factor`` x A, A the steering-wheel angle for 0.3 g steady state (FMVSS uses 1.5 A up to
    6.5 A). Steer starts at t = 1 s; the pedal is released at the start of steer (FMVSS 126 S7.9: coasting).
    """
    a03 = steer_wheel_for_ay(p, vx_mps, 0.3 * p.gravity_mps2)
    amp = direction * amplitude_factor * a03
    w = 2.0 * math.pi * frequency_hz
    t0 = 1.0
    t_peak2 = 0.75 / frequency_hz
    t_end = t0 + 1.0 / frequency_hz + dwell_s

    def steer(t: float, _st: PlantState) -> float:
        tau = t - t0
        if tau <= 0.0:
            return 0.0
        if tau < t_peak2:
            return amp * math.sin(w * tau)
        if tau < t_peak2 + dwell_s:
            return -amp
        tau -= dwell_s
        if tau < 1.0 / frequency_hz:
            return amp * math.sin(w * tau)
        return 0.0

    return Maneuver(
        "sine-with-dwell", duration_s, steer, t0, t_end, coast_from_s=t0,
        info={"amplitude_deg": amp / DEG, "A_0.3g_deg": a03 / DEG, "factor": amplitude_factor},
    )


def ramp_steer(p: VehicleParams, vx_mps: float, rate_degps: float = 13.5, duration_s: float = 15.0) -> Maneuver:
    """ISO 4138 / SAE J266 slowly increasing steer at constant speed: ``rate_degps`` from t = 1 s (13.5 deg/s as the
    FMVSS 126 slowly-increasing-steer test)."""
    rate = rate_degps * DEG
    t0 = 1.0

    def steer(t: float, _st: PlantState) -> float:
        return rate * max(t - t0, 0.0)

    return Maneuver("ramp-steer", duration_s, steer, t0, duration_s, info={"rate_degps": rate_degps})


@dataclass(frozen=True)
class LaneChangeCourse:
    """ISO 3888-2 (obstacle avoidance) double-lane-change cone layout, for a car of width W.

    Sections along x from ``x0``: 1 entry lane (12 m, width 1.1 W + 0.25), 2 gap (13.5 m), 3 side lane (11 m,
    width W + 1), 4 gap (12.5 m), 5 exit lane (12 m, width 1.3 W + 0.25, at most 3 m). Lane 3's right boundary lies
    1 m left of lane 1's left boundary; lanes 1 and 5 share their right boundary (y < 0 is right).
    """

    width_m: float
    x0_m: float = 30.0

    @property
    def sections(self) -> list[tuple[float, float, float, float]]:
        """(x_start, x_end, y_right, y_left) of lanes 1, 3 and 5, m."""
        w = self.width_m
        w1 = 1.1 * w + 0.25
        w3 = w + 1.0
        w5 = min(1.3 * w + 0.25, 3.0)
        x = self.x0_m
        y1r = -0.5 * w1
        y3r = 0.5 * w1 + 1.0
        return [
            (x, x + 12.0, y1r, y1r + w1),
            (x + 25.5, x + 36.5, y3r, y3r + w3),
            (x + 49.0, x + 61.0, y1r, y1r + w5),
        ]

    def centre_y(self, x: float) -> float:
        """Reference path: lane centres joined by half-cosine transitions across the gaps, m."""
        (a0, a1, ar, al), (b0, b1, br, bl), (c0, c1, cr, cl) = self.sections
        ya, yb, yc = 0.5 * (ar + al), 0.5 * (br + bl), 0.5 * (cr + cl)
        if x <= a1:
            return ya
        if x < b0:
            return ya + (yb - ya) * 0.5 * (1.0 - math.cos(math.pi * (x - a1) / (b0 - a1)))
        if x <= b1:
            return yb
        if x < c0:
            return yb + (yc - yb) * 0.5 * (1.0 - math.cos(math.pi * (x - b1) / (c0 - b1)))
        return yc

    def cones(self, spacing_m: float = 3.0) -> list[tuple[float, float]]:
        """Cone positions along both boundaries of lanes 1, 3 and 5, m."""
        out: list[tuple[float, float]] = []
        for xs, xe, yr, yl in self.sections:
            n = max(2, int(round((xe - xs) / spacing_m)) + 1)
            for i in range(n):
                x = xs + (xe - xs) * i / (n - 1)
                out.append((x, yr))
                out.append((x, yl))
        return out


def double_lane_change(p: VehicleParams, vx_mps: float, duration_s: float | None = None) -> Maneuver:
    """ISO 3888-2 double lane change driven by a pure-pursuit preview driver on the lane-centre path.

    Preview distance 0.9 s of travel (at least 6 m) ahead of the rear axle; the steering-wheel rate is not limited.
    """
    course = LaneChangeCourse(p.width_m)
    end_x = course.sections[-1][1] + 20.0
    dur = duration_s if duration_s is not None else end_x / max(vx_mps, 1.0) + 1.0
    preview_s = 0.9
    L = p.wheelbase_m
    lr = p.lr_m
    ratio = p.steering_ratio

    def steer(_t: float, st: PlantState) -> float:
        xr = st.x - lr * math.cos(st.psi)
        yr = st.y - lr * math.sin(st.psi)
        ld = max(6.0, preview_s * max(st.vx, 1.0))
        tx = xr + ld
        return ratio * pure_pursuit_delta(L, xr, yr, st.psi, tx, course.centre_y(tx))

    t_entry = course.x0_m / max(vx_mps, 1.0)
    t_exit = course.sections[-1][1] / max(vx_mps, 1.0)
    return Maneuver("double-lane-change", dur, steer, t_entry, t_exit, cones=course.cones(), info={"entry_x_m": course.x0_m})


def launch(p: VehicleParams, vx_mps: float, t_launch_s: float = 0.5, duration_s: float = 5.0) -> Maneuver:
    """Standing start, steering straight: from ``t_launch_s`` the driver asks for full torque (2 x the motors' peak
    traction torque, at the wheels) until the ``--speed`` (``vx_mps``) is reached, then holds that speed.

    Straight ahead on a split-mu road (``--mu 0.2/1.0``) this is the torque-vectoring launch test: the yaw moment
    of unequal rear forces must be cancelled. The KPI window starts at ``t_launch_s``.
    """
    full = 2.0 * p.motor.peak_traction_torque_nm

    def torque(t: float) -> float:
        return full if t >= t_launch_s else 0.0

    def steer(_t: float, _st: PlantState) -> float:
        return 0.0

    return Maneuver(
        "launch", duration_s, steer, t_launch_s, t_launch_s, start_speed_mps=0.0, torque_demand_nm=torque,
        info={"torque_demand_nm": full, "t_launch_s": t_launch_s, "target_kph": vx_mps * 3.6},
    )


class CircleFollower:
    """Closed-loop steering on a circle of radius ``radius_m`` to the left, centre (0, R), entered at the origin
    heading +x (where the car starts), holding the wheel fixed from ``hold_from_s``.

    Road-wheel angle = the linear steady state ``delta_ff_rad`` (feed-forward)
    + (L + K vx^2) / L x (pure pursuit - atan(L / R)): pure pursuit of a point on the circle ``preview_s`` of travel
    (at least 6 m) ahead of the rear axle, taking the rear axle's direction of travel (psi + atan((vy - lr r) / vx))
    as its heading, minus its value on the circle, scaled by the understeer factor so that a curvature correction
    asks for the angle an understeering car needs
    + an integral of the rear axle's radial error (``ki_per_s`` x the loop's position gain, limited to
    +-``i_max_rad``), which removes what the nonlinear tyres add to the linear steady state.
    Steering-wheel angle = road-wheel angle x steering ratio.

    Keeps state between calls (integral, held angle); a call at an earlier time than the last starts afresh.
    """

    def __init__(
        self,
        p: VehicleParams,
        radius_m: float,
        delta_ff_rad: float,
        hold_from_s: float | None = None,
        preview_s: float = 0.9,
        ki_per_s: float = 0.3,
        i_max_rad: float = 0.1,
    ) -> None:
        self.R = radius_m
        self.L = p.wheelbase_m
        self.K = p.understeer_gradient
        self.lr = p.lr_m
        self.ratio = p.steering_ratio
        self.delta_ff = delta_ff_rad
        self.delta_on_circle = math.atan(p.wheelbase_m / radius_m)
        self.hold_from_s = hold_from_s
        self.preview_s = preview_s
        self.ki_per_s = ki_per_s
        self.i_max = i_max_rad
        self.reset()

    def reset(self) -> None:
        """Forget the integral and the held angle (a new run)."""
        self.t_last = -math.inf
        self.integral = 0.0
        self.held: float | None = None

    def __call__(self, t: float, st: PlantState) -> float:
        """Steering-wheel angle at time ``t`` (s) for state ``st``, rad."""
        if t < self.t_last:
            self.reset()
        if self.held is not None:
            return self.held
        R, L = self.R, self.L
        xr = st.x - self.lr * math.cos(st.psi)
        yr = st.y - self.lr * math.sin(st.psi)
        vx = max(st.vx, 1.0)
        ld = max(6.0, self.preview_s * vx)
        gain = (L + self.K * vx * vx) / L
        if t > self.t_last > -math.inf:  # radial error of the rear axle, m (positive: outside)
            err = math.hypot(xr, yr - R) - R
            self.integral += self.ki_per_s * gain * 2.0 * L / (ld * ld) * err * (t - self.t_last)
            self.integral = min(max(self.integral, -self.i_max), self.i_max)
        self.t_last = t
        course = st.psi + math.atan2(st.vy - self.lr * st.r, vx)
        phi = math.atan2(yr - R, xr) + ld / R
        pp = pure_pursuit_delta(L, xr, yr, course, R * math.cos(phi), R + R * math.sin(phi))
        sw = self.ratio * (self.delta_ff + gain * (pp - self.delta_on_circle) + self.integral)
        if self.hold_from_s is not None and t >= self.hold_from_s:
            self.held = sw
        return sw


def brake_in_turn(
    p: VehicleParams,
    vx_mps: float,
    ay_g: float = 0.5,
    decel_g: float = 0.4,
    t_brake_s: float = 4.0,
    duration_s: float = 7.0,
) -> Maneuver:
    """ISO 7975 braking in a turn: steady circle to the left at ``ay_g`` (0.5 g) lateral acceleration at the
    ``--speed`` (radius R = v^2 / (ay_g g); about 100 m, the standard's radius, at 80 km/h), driven by
    :class:`CircleFollower`; from ``t_brake_s`` the driver asks for ``decel_g`` (0.4 g; the standard steps the
    deceleration from 0.1 g up) and holds the steering wheel at its value at ``t_brake_s`` (ISO 7975: fixed
    steering during braking) until the car stops or the run ends. The KPI window starts at ``t_brake_s``.
    """
    g = p.gravity_mps2
    ay = ay_g * g
    radius = vx_mps * vx_mps / ay
    min_radius = 10.0
    if radius < min_radius:
        kph = math.sqrt(min_radius * ay) * 3.6
        raise UsageError(f"brake-in-turn needs --speed >= {kph:.0f} km/h (a circle of at least {min_radius:g} m)")
    sw_ff = steer_wheel_for_ay(p, vx_mps, ay)
    steer = CircleFollower(p, radius, sw_ff / p.steering_ratio, hold_from_s=t_brake_s)
    decel = decel_g * g

    def decel_request(t: float) -> float:
        return decel if t >= t_brake_s else 0.0

    return Maneuver(
        "brake-in-turn", duration_s, steer, t_brake_s, t_brake_s, decel_mps2=decel_request, steer_hold_from_s=t_brake_s,
        info={"radius_m": radius, "ay_g": ay_g, "decel_g": decel_g, "t_brake_s": t_brake_s,
              "steer_ff_deg": sw_ff / DEG},
    )


#: CLI name -> builder(params, vx_mps)
MANEUVERS: dict[str, Callable[[VehicleParams, float], Maneuver]] = {
    "constant": constant,
    "step-steer": step_steer,
    "sine-with-dwell": sine_with_dwell,
    "ramp-steer": ramp_steer,
    "double-lane-change": double_lane_change,
    "launch": launch,
    "brake-in-turn": brake_in_turn,
}


def build_maneuver(name: str, p: VehicleParams, vx_mps: float) -> Maneuver:
    """The maneuver ``name`` at speed ``vx_mps``; an unknown name lists the known ones."""
    try:
        builder = MANEUVERS[name]
    except KeyError:
        raise UsageError(f"unknown maneuver {name!r}; known: {', '.join(MANEUVERS)}") from None
    return builder(p, vx_mps)
