"""Online tyre-road friction estimation from what a production car measures (issue 17, item 2).

Inputs per control cycle (SI units): speed vx (the ESC reference speed, the undriven front wheels' mean), yaw rate
r, IMU accelerations a_x, a_y, road-wheel angle delta, the four wheel speeds and the rear wheel torques commanded in
the previous cycle. Output: ``mu_est``, the friction coefficient in the controller's convention (the scale of the
tyres' test-surface peak, i.e. ``mu`` of the ``mu F_z`` friction bounds and of the ``k mu g / vx`` yaw-rate bound),
the lower of a whole-car estimate and the two rear wheels' own estimates (split mu: the lower side).

Method (the classes of Khaleghian, Emami, Taheri, "A technical survey on tire-road friction estimation", Friction
5(2) 2017: "effect-based" utilisation bounds and "slip-based" force-vs-slip inversion):

1. **Utilisation lower bound.** The tyres carry the measured acceleration: |a| = hypot(a_x + F_aero/m, a_y) <= the
   tyres' peak, so ``mu >= (|a| - margin) / (g c_x)`` with ``c_x`` the largest peak per unit mu of the tyre (its
   longitudinal peak) and a margin for the IMU's residual bias and quantisation. This is hard evidence and the only
   way the estimate rises (besides the slow return to the prior, 5. below).
2. **Axle saturation from the yaw and lateral response (beta-free).** The axle side forces follow from the
   measurements, F_yf = (m a_y l_r + I_z dr/dt)/L, F_yr = (m a_y l_f - I_z dr/dt)/L, and the difference of the axle
   slip angles is kinematic, alpha_f - alpha_r = delta - L r / vx, with no sideslip in it. A linear tyre would give
   alpha_f - alpha_r = F_yf/C_f - F_yr/C_r (the understeer equation). The excess of the measured angle over that is
   the saturating axle's extra slip: front (understeer) when it has the sign of a_y, rear (oversteer) when opposite;
   taking the other axle as linear gives the saturating axle's slip angle and so the ratio q = (force / linear force
   at that slip). Inverting a Magic-Formula-shaped curve f/f_peak = sin(C atan x), q = sin(C atan x)/(C x) gives the
   fraction of the peak in use and ``mu = (|F|/F_z) / (c_y * fraction)``. This is the force-vs-slip identification of
   Hahn, Rajamani, Alexander, "GPS-based real-time identification of tire-road friction coefficient", IEEE TCST 10(3)
   2002 (lateral, from the slope deficit at the slip), done here without GPS by the beta-free angle difference;
   Pasterkamp & Pacejka, "The tyre as a sensor to estimate friction", VSD 27 (1997) relate the same slip-deficit to
   mu. It is the "yaw rate below the linear model at the steering" test of an ESC (van Zanten, "Bosch ESP systems: 5
   years of experience", SAE 2000-01-1633).
3. **Rear wheel slip against the driven torque (per side).** Slip kappa_i = (w_i - v_i)/max(|v_i|, v_floor) with
   v_i = vx -+ r t_r/2 the free-rolling speed from the undriven front wheels; the force F_x,i = (T_i - J dw_i/dt)/r_e
   from the motor torque (commands through the motor's first-order lag) and the wheel's inertia; f_i = F_x,i/F_z,i.
   Against the linear slip stiffness (Gustafsson's slip slope, "Slip-based tire-road friction estimation",
   Automatica 33(6) 1997; Rajamani et al., "Algorithms for real-time estimation of individual wheel tire-road
   friction coefficients", IEEE/ASME TMech 17(6) 2012, per wheel) q_i = f_i/(C_kappa kappa_i) gives the fraction of
   the peak as in 2. Far past the peak (wheel spin, |kappa| >= ``spin_slip``) the force is the sliding level, a
   fraction ``sliding_ratio`` of the peak: ``mu ~ f_i / (c_x sliding_ratio)``. Note that the slip slope alone does
   not tell mu on the Magic Formula tyre of the simulator (its slip stiffness does not scale with mu), so only the
   curvature near and past the peak is used, never the slope in the linear range.
4. **Asymmetric dynamics.** A candidate below the estimate pulls it down with the time constant ``fall_tau_s``
   (95 % in 3 tau = 0.3 s: within a cycle of the safety target); the lower bound above the estimate pushes it up at
   most at ``rise_rate_per_s``.
5. **No excitation.** With no candidate for ``hold_s`` the estimate returns to the prior ``mu0`` at
   ``return_rate_per_s`` (a road does not stay icy forever, and the prior is the configured dry-road value). Driving
   straight at constant speed on ice never excites the tyres: no method can know mu there and the estimate stays
   at (or returns to) its prior; ``confidence`` says so (it is 0 then).

Bounds: every estimate lies in [``mu_min``, ``mu_max``] = [0.1, 1.2].

Nothing here imports the simulator: the tyre shape numbers in :class:`FrictionEstimatorConfig` are the controller's
own tyre data (``tvhil/data/tyre_mf52.tir``, the set the car is fitted with) and generic literature values.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from tvhil.control.filters import Derivative, LowPass
from tvhil.control.loads import normal_loads
from tvhil.control.wheels import RearWheelObserver
from tvhil.linear import steady_state_yaw_gain
from tvhil.params import VehicleParams


@dataclass(frozen=True)
class FrictionEstimatorConfig:
    """Tuning of :class:`FrictionEstimator`; every default says where it comes from. SI units.

    Attributes:
        mu_min / mu_max: bounds of every estimate: 0.1 (polished ice 0.05-0.1, Wong "Theory of Ground Vehicles"
            tab. 1.3; below it no traction controller can act) and 1.2 (the best dry asphalt with a sports tyre).
        accel_margin_mps2: taken off |a| before it counts as a lower bound: the IMU's residual bias of 0.1 m/s^2 per
            axis (``[sensors.ax/ay] bias_mps2``) on both axes plus half the 0.098 m/s^2 a_y quantum, rounded up.
        peak_long_per_mu: the tyre's longitudinal peak per unit mu, 1.1 (PDX1 = 1.09 of the controller's tyre data
            ``tvhil/data/tyre_mf52.tir``; Burckhardt's dry-asphalt curve peaks at 1.17): the largest |a|/g per mu,
            so the divisor of the lower bound.
        peak_lat_per_mu: the tyre's lateral peak per unit mu, 0.93 (PDY1 = 0.94 of the same set, less its load
            sensitivity at the axle loads): what |F_y|/F_z reaches at the peak.
        shape_lat / shape_long: Magic Formula shape factors C of the inversion, 1.47 and 1.56 (PCY1, PCX1 of the same
            set; Pacejka "Tyre and Vehicle Dynamics" ch. 4 gives 1.3 and 1.65 as typical).
        slip_stiffness_per_load: longitudinal slip stiffness per unit load C_kappa / F_z, 19.5 (PKX1 = 19.7 of the
            set at the rear load; Gustafsson 1997 measured slip slopes of 20-40 on asphalt).
        q_use: the inversion is used only where the force is at most this fraction of the linear force at the same
            slip: 0.75 is 80 % of the peak on the Magic Formula shape (below it the fraction is ill-conditioned and
            a 10 % force error moves the estimate by more than 0.2).
        q_use_car: the car-level test (a_y against the linear steady state of the low-passed steering) counts
            only below 0.6: its "curve" mixes both axles and the transient lag, so it is kept for the clear case
            (the driver steers for 1.7 x the lateral acceleration the car gives: 90 % of the peak on the curve).
        q_plough: the car-level test below this for ``lateral_persist_s`` (the driver has steered for twice the
            lateral acceleration the car gives for 0.2 s): the car ploughs at its limit, so its utilisation is a
            reading of the peak as when it has left the stability envelope (``limit_fraction``). 0.5 is 99 % of the
            peak on the Magic Formula shape (C = 1.47). Without it, the lateral candidates' highest reading of the
            run, taken at the plough's onset, held the estimate at 0.45 on mu 0.3 through a whole ramp steer once
            torque vectoring kept the car from sliding.
        plough_max_steer_rate_radps: ... and only while the driver holds the wheel, |d delta_f / dt| at most this,
            rad/s at the road wheel (0.1: 80 deg/s at the steering wheel; the ramp steer turns it at 1.3 deg/s at the
            wheel). After a sine with dwell's reversal the car's a_y lags the steering by its response time, and
            the lag read as a plough at a low utilisation took the estimate on mu 0.5 down to 0.32.
        steer_response_tau_s: low-pass of the steering for that test, 0.15 s (the lateral-acceleration response
            time of a saloon at 80 km/h, ISO 7401 step steer: 0.1-0.2 s), so a fast steer is not a saturation.
        spin_slip: |kappa| beyond which a driven wheel spins (far past the peak): 0.3, about twice the peak slip of
            the tyre data on dry asphalt (0.16) and six times on ice.
        sliding_ratio: sliding force / peak force at a spinning wheel, 0.75 (the tyre data give 0.70-0.77 at kappa
            1-2 on mu 1 and 0.66-0.68 on mu 0.3; Burckhardt's curves 0.65-0.7 on asphalt and snow): slightly high,
            so a spin never drives the estimate below the truth by more than ~10 %.
        slip_speed_min_mps: a wheel slip counts only if its slip speed exceeds this: 0.3 m/s, ten times the
            wheel-speed noise (0.1 km/h = 0.028 m/s) and larger than the yaw-rate/track mismatch of a tight turn.
        slip_speed_floor_mps: denominator floor of the slip ratio at low speed, 2 m/s (slip ratio ill-defined at
            standstill; any launch spin exceeds it at once).
        min_speed_lat_mps: below it the lateral test is off, 5 m/s (the controller's activation speed; slip
            angles and L r / vx are ill-conditioned at walking pace).
        min_ay_mps2: the lateral test needs |a_y| above 1.0 m/s^2 (10 x the sensor bias; below it the axle forces are
            too small for their ratio to mean anything).
        min_excess_rad: the slip-angle excess must exceed 0.006 rad (0.35 deg; the steering-angle bias of 1 deg at
            the wheel over the 14:1 ratio is 0.07 deg, the yaw-rate bias adds L 0.3 deg/s / vx = 0.04 deg at 80 km/h,
            the relaxation lag of 0.6 m at 22 m/s 27 ms of slip; 5x those).
        fall_tau_s: time constant of a decrease, 0.1 s (95 % of the way in 0.3 s: the 0.2-0.5 s safety target).
        rise_rate_per_s: largest rise rate under the lower bound, 0.5 /s (1.4 s from 0.3 back to 1.0: slow, so
            one noisy sample cannot undo a saturation; only sustained utilisation can).
        hold_s: time after the last saturation before the estimate returns to the prior, 3 s (longer than any
            maneuver's gap between saturations: the sine with dwell's dwell and reversal are 1.9 s).
        return_rate_per_s: return rate to the prior without excitation, 0.05 /s (14 s from 0.3 to 1.0: a road
            changes over hundreds of metres, not within a maneuver).
        filter_tau_s: low-pass of a_x, a_y, r before use, 0.03 s (removes the 100 Hz quantisation noise and the
            one-cycle delay differences, and keeps the estimate within the 0.1 s fall constant).
        rate_filter_tau_s: low-pass of the differentiated yaw rate and wheel speeds, 0.05 s (derivative noise of
            the 0.01 deg/s yaw quantum and the 0.1 km/h wheel noise becomes < 0.3 rad/s^2 / < 1 m/s^2).
        confidence_tau_s: decay time of the confidence after the last saturation, 3 s (as ``hold_s``).
        lateral_persist_s: the lateral (axle and car) and the wheels' slip-curve candidates count only after it has been found in every cycle
            for this long, and then as the highest value of that run, 0.2 s. A transient fakes a slip deficit: the
            tyres' forces lag their slip by the relaxation length over the speed (0.6 m / 22 m/s = 27 ms) and the
            yaw inertia's share of the axle forces comes from a differentiated, filtered yaw rate; on a dry road
            such a deficit lasts < 0.15 s in the step steer, the sine with dwell and the lane change and pulled the
            estimate to 0.4-0.5. A real saturation lasts as long as the driver asks for more than the road gives
            (>= 0.3 s in every maneuver of the suite on mu 0.3-0.5), and the stability envelope
            (``limit_evidence``) covers a slide that starts faster.
        limit_fraction: the share of the peak the tyres deliver when the car has left the stability envelope
            (``limit_evidence``): 0.9. The envelope's boundary lies at 4.5 deg of steady sideslip, a rear slip angle
            of 6-8 deg, at or just past the Magic Formula's peak (6-9 deg; the force 5-10 % below it beyond); so the
            utilisation then is 90-100 % of mu and mu ~ utilisation / (peak per mu x 0.9), at most 10 % high.
        q_strong: a slip-curve reading this far below linear (the force half the linear force at its slip: 97 % of
            the peak on the Magic Formula shape) says at once that the tyres are at their limit
            (:attr:`FrictionEstimator.saturated_recently`), before it is persistent: a transient on a dry road or
            a linear car reads 0.63-0.75 at worst (relaxation and the filtered yaw acceleration).
        saturated_window_s: :attr:`FrictionEstimator.saturated_recently` holds this long after the last strong
            reading or spin, or the last persistent candidate, s (0.5: the reference's measured-a_y bound stays on through a sine with dwell's reversal).
    """

    mu_min: float = 0.1
    mu_max: float = 1.2
    accel_margin_mps2: float = 0.3
    peak_long_per_mu: float = 1.1
    peak_lat_per_mu: float = 0.93
    shape_lat: float = 1.47
    shape_long: float = 1.56
    slip_stiffness_per_load: float = 19.5
    q_use: float = 0.75
    q_use_car: float = 0.6
    q_plough: float = 0.5
    plough_max_steer_rate_radps: float = 0.1
    steer_response_tau_s: float = 0.15
    spin_slip: float = 0.3
    sliding_ratio: float = 0.75
    slip_speed_min_mps: float = 0.3
    slip_speed_floor_mps: float = 2.0
    min_speed_lat_mps: float = 5.0
    min_ay_mps2: float = 1.0
    min_excess_rad: float = 0.006
    fall_tau_s: float = 0.1
    rise_rate_per_s: float = 0.5
    hold_s: float = 3.0
    return_rate_per_s: float = 0.05
    filter_tau_s: float = 0.03
    rate_filter_tau_s: float = 0.05
    confidence_tau_s: float = 3.0
    lateral_persist_s: float = 0.2
    limit_fraction: float = 0.9
    q_strong: float = 0.5
    saturated_window_s: float = 0.5


@dataclass(frozen=True)
class FrictionDiagnostics:
    """One cycle's internals of :class:`FrictionEstimator` (SI units, mu values dimensionless; NaN = not computed).

    Attributes:
        utilisation: |a|/g of the tyre forces (filtered), -.
        lower_bound: the utilisation lower bound on mu, -.
        excess_rad: measured minus linear-tyre slip-angle difference, signed with a_y (> 0 front saturating), rad.
        q_lateral: force / linear force of the saturating axle, -.
        mu_lateral: the lateral (axle) candidate, -.
        slip_rl / slip_rr: rear slip ratios, -.
        f_rl / f_rr: rear F_x / F_z, -.
        mu_rl / mu_rr: the rear wheels' candidates, -.
        saturated: a candidate was found this cycle (the tyres are near or past their peak).
        spin_left / spin_right: that rear wheel spins (|kappa| >= spin_slip).
        mu_car / mu_left / mu_right: the three estimates, -.
    """

    utilisation: float = 0.0
    lower_bound: float = 0.0
    excess_rad: float = math.nan
    q_lateral: float = math.nan
    mu_lateral: float = math.nan
    slip_rl: float = 0.0
    slip_rr: float = 0.0
    f_rl: float = 0.0
    f_rr: float = 0.0
    mu_rl: float = math.nan
    mu_rr: float = math.nan
    saturated: bool = False
    spin_left: bool = False
    spin_right: bool = False
    mu_car: float = 1.0
    mu_left: float = 1.0
    mu_right: float = 1.0


def peak_fraction(q: float, shape: float) -> float:
    """Fraction of the peak force in use, f/f_peak, from q = force / (linear force at the same slip), -.

    Curve f/f_peak = sin(C atan x) (the Magic Formula with E = 0), linear part C x, so q = sin(C atan x) / (C x),
    decreasing from 1 at x = 0 to q_peak = 1/(C tan(pi/(2C))) at the peak. q >= 1 -> 0 (linear, no information);
    q <= q_peak -> 1 (at or past the peak). Bisection, 40 iterations (x to 1e-12 relative).
    """
    if not (q < 1.0):
        return 0.0
    x_pk = math.tan(math.pi / (2.0 * shape))
    if q <= math.sin(shape * math.atan(x_pk)) / (shape * x_pk):
        return 1.0
    lo, hi = 0.0, x_pk
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        qm = math.sin(shape * math.atan(mid)) / (shape * mid) if mid > 0.0 else 1.0
        if qm > q:
            lo = mid
        else:
            hi = mid
    return math.sin(shape * math.atan(0.5 * (lo + hi)))


class _Persistent:
    """A candidate that counts only after it has been found in every cycle for ``hold_s``; then the highest value
    of the run (the least severe reading of the evidence), or with ``windowed`` of its last ``hold_s`` only. NaN =
    not found this cycle.

    The lateral candidates keep the run's highest: at a dry road's limit (ramp steer mu 1) the axle test reads for
    seconds, and a window followed its low readings to 0.86. The wheels' are windowed: a spin-up's first readings
    are inflated by the wheel's inertia (1.1 on a 0.3 road) and would hold for the rest of the spin."""

    def __init__(self, hold_s: float, windowed: bool = False) -> None:
        self.hold_s = hold_s
        self.windowed = windowed
        self.window: deque[tuple[float, float]] = deque()   # windowed: (run time at the sample, value)
        self.reset()

    def reset(self) -> None:
        self.run_s = 0.0
        self.run_max = -math.inf
        self.window.clear()

    def step(self, cand: float, dt_s: float) -> float:
        if not math.isfinite(cand):
            if self.run_s:
                self.reset()
            return math.nan
        self.run_s += dt_s
        if self.windowed:
            w = self.window
            w.append((self.run_s, cand))
            while w[0][0] < self.run_s - self.hold_s - 1e-9:
                w.popleft()
            best = max(v for _, v in w)
        else:
            self.run_max = best = max(self.run_max, cand)
        return best if self.run_s >= self.hold_s - 1e-9 else math.nan


class FrictionEstimator:
    """Tyre-road friction estimate from the measured motion (see the module docstring).

    Args:
        params: the controller's vehicle parameters (mass, geometry, C_alpha, wheels, motor lag).
        config: tuning (default: :class:`FrictionEstimatorConfig`).
        mu0: the prior, the configured dry-road friction, -.
    """

    def __init__(self, params: VehicleParams, config: FrictionEstimatorConfig | None = None, mu0: float = 1.0) -> None:
        self.params = params
        self.config = config if config is not None else FrictionEstimatorConfig()
        c = self.config
        self._ax = LowPass(c.filter_tau_s)
        self._ay = LowPass(c.filter_tau_s)
        self._r = LowPass(c.filter_tau_s)
        self._delta = LowPass(c.steer_response_tau_s)
        self._rdot = Derivative(c.rate_filter_tau_s)
        self._wheels = RearWheelObserver(params, c.rate_filter_tau_s, c.slip_speed_floor_mps)
        self._lat_persist = _Persistent(c.lateral_persist_s)
        self._plough_s = 0.0
        self._steer_rate = Derivative(0.0)  # of the low-passed road-wheel angle, rad/s
        self._wheel_persist = (_Persistent(c.lateral_persist_s, windowed=True),
                               _Persistent(c.lateral_persist_s, windowed=True))
        self.reset(mu0)

    # ------------------------------------------------------------------ state
    def reset(self, mu0: float | None = None) -> None:
        """Forget everything; start every estimate at the prior ``mu0`` (default: the last prior), -."""
        c = self.config
        if mu0 is not None:
            if not (math.isfinite(mu0) and mu0 > 0.0):
                raise ValueError(f"friction prior mu0 = {mu0!r} must be finite and > 0")
            self.mu0 = min(max(mu0, c.mu_min), c.mu_max)
        for f in (self._ax, self._ay, self._r, self._delta):
            f.reset()
        self._rdot.reset()
        self._wheels.reset()
        self._mu_car = self._mu_left = self._mu_right = self.mu0
        self._since_sat_s = math.inf
        self._since_raw_s = math.inf
        self._util = 0.0
        self._lb = 0.0
        self._lat_persist.reset()
        self._plough_s = 0.0
        self._steer_rate.reset()
        for q in self._wheel_persist:
            q.reset()
        self._diag = FrictionDiagnostics(mu_car=self.mu0, mu_left=self.mu0, mu_right=self.mu0)

    # ------------------------------------------------------------------ outputs
    @property
    def mu_est(self) -> float:
        """The friction estimate the controller should use: the lower of the car's and the two sides', -."""
        return min(self._mu_car, self._mu_left, self._mu_right)

    @property
    def mu_left(self) -> float:
        """Left side's estimate (the car's estimate capped by the left rear wheel's own), -."""
        return min(self._mu_car, self._mu_left)

    @property
    def mu_right(self) -> float:
        """Right side's estimate (the car's estimate capped by the right rear wheel's own), -."""
        return min(self._mu_car, self._mu_right)

    @property
    def saturated_recently(self) -> bool:
        """A persistent candidate, a strong slip-curve reading (``q_strong``) or a spinning wheel within the last
        ``saturated_window_s``: the tyres are at or near their limit."""
        return self._since_raw_s <= self.config.saturated_window_s

    @property
    def utilisation(self) -> float:
        """Friction in use, |a|/g of the tyre forces (filtered, before the margin), -."""
        return self._util

    @property
    def confidence(self) -> float:
        """How excited the estimate is, 0..1: 1 while the tyres are saturated, decaying with ``confidence_tau_s``
        after; at least the lower bound over the estimate (the share of the estimate the car has proven); 0 when the
        car never came near the limit (the estimate is then only the prior)."""
        c = self.config
        sat = math.exp(-self._since_sat_s / c.confidence_tau_s) if math.isfinite(self._since_sat_s) else 0.0
        proven = min(max(self._lb / self.mu_est, 0.0), 1.0)
        return max(sat, proven)

    @property
    def diagnostics(self) -> FrictionDiagnostics:
        """The last cycle's internals."""
        return self._diag

    # ------------------------------------------------------------------ the step
    def step(
        self,
        vx_mps: float,
        r_rps: float,
        ax_mps2: float,
        ay_mps2: float,
        delta_rad: float,
        wheel_speeds_mps: tuple[float, float, float, float],
        t_rl_nm: float,
        t_rr_nm: float,
        dt_s: float,
        limit_evidence: bool = False,
    ) -> float:
        """One cycle; returns ``mu_est`` (-).

        Args:
            vx_mps: vehicle speed (the undriven front wheels' mean), m/s.
            r_rps: yaw rate, rad/s, positive left.
            ax_mps2 / ay_mps2: IMU accelerations, m/s^2.
            delta_rad: road-wheel angle (steering-wheel angle / steering ratio), rad.
            wheel_speeds_mps: FL, FR, RL, RR circumferential speeds, m/s.
            t_rl_nm / t_rr_nm: the rear torques commanded last cycle (applied over the period just measured),
                N m at the wheel.
            dt_s: time since the previous call, s (> 0).
            limit_evidence: the car is outside its stability envelope (:mod:`tvhil.control.envelope`) or the
                sideslip observer has seen it slide out of a held turn (``SideslipObserver.sliding_out``): the tyres
                are at their limit, so the utilisation is a candidate (``limit_fraction``).

        A non-finite input skips the cycle (the estimate holds; the hold timer runs).
        """
        vals = (vx_mps, r_rps, ax_mps2, ay_mps2, delta_rad, t_rl_nm, t_rr_nm, *wheel_speeds_mps)
        if not (dt_s > 0.0) or not all(math.isfinite(v) for v in vals):
            if dt_s > 0.0:
                self._since_sat_s += dt_s
                self._since_raw_s += dt_s
            return self.mu_est
        c = self.config
        p = self.params
        g = p.gravity_mps2
        m = p.mass_kg
        # ---- filtered measurements and the applied torque (motor first-order lag)
        ax = self._ax.step(ax_mps2, dt_s)
        ay = self._ay.step(ay_mps2, dt_s)
        r = self._r.step(r_rps, dt_s)
        rdot = self._rdot.step(r_rps, dt_s)
        delta_f = self._delta.step(delta_rad, dt_s)
        steer_rate = self._steer_rate.step(delta_f, dt_s)
        vx = vx_mps
        # the rear wheels: slip against the filtered yaw rate's hub speeds, the applied and the road's torque
        wheels = self._wheels.step(vx, r, wheel_speeds_mps, (t_rl_nm, t_rr_nm), dt_s)
        t_app = wheels.t_applied_nm
        f_aero = 0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2 * vx * abs(vx)
        ax_tyre = ax + f_aero / m
        fz = normal_loads(p, max(vx, 0.0), ax, ay)

        # ---- 1. utilisation lower bound
        a_abs = math.hypot(ax_tyre, ay)
        util = a_abs / g
        # the tyres' peak per unit mu in the direction of |a|: the friction ellipse of the two peaks
        if a_abs > 0.0:
            cx, sy = ax_tyre / a_abs, ay / a_abs
            c_dir = 1.0 / math.hypot(cx / c.peak_long_per_mu, sy / c.peak_lat_per_mu)
        else:
            c_dir = c.peak_long_per_mu
        lb = max(a_abs - c.accel_margin_mps2, 0.0) / (g * c_dir)
        self._util = util
        self._lb = lb

        # ---- 3. (first) rear wheels: slip against the driven torque
        re = p.rolling_radius_m
        fy_rear_per_load = abs(m * ay * p.lf_m / p.wheelbase_m) / max(fz[2] + fz[3], 1.0)
        half_t = 0.5 * p.track_rear_m
        slips = [0.0, 0.0]
        fs = [0.0, 0.0]
        cands = [math.nan, math.nan]
        spins = [False, False]
        for i in range(2):
            slip_speed = wheels.slip_speed_mps[i]
            kappa = wheels.kappa[i]
            fx = wheels.t_road_nm[i] / re
            f = fx / max(fz[2 + i], 1.0)
            slips[i] = kappa
            fs[i] = f
            if abs(slip_speed) < c.slip_speed_min_mps or f * kappa <= 0.0:
                continue
            if abs(kappa) >= c.spin_slip:
                # spinning: the sliding force, combined with the wheel's share of the rear axle's side force
                spins[i] = True
                f_comb = math.hypot(f, fy_rear_per_load)
                cands[i] = f_comb / (c.peak_long_per_mu * c.sliding_ratio)
            elif abs(ay) < c.min_ay_mps2 and abs(r * vx) < c.min_ay_mps2:
                # the slip-curve inversion holds for pure longitudinal slip only (side slip lowers the slip
                # stiffness through the combined-slip weighting): no lateral acceleration and no yaw (a_y passes
                # through zero in a steering reversal while the tyres still slip sideways)
                q = f / (c.slip_stiffness_per_load * kappa)
                if q < c.q_use:
                    frac = peak_fraction(max(q, 0.0), c.shape_long)
                    if frac > 0.0:
                        cands[i] = abs(f) / (c.peak_long_per_mu * frac)

        # ---- 2. (second) lateral: axle saturation from the beta-free slip-angle difference
        excess = q_lat = mu_lat = math.nan
        q_min = math.inf
        plough = False
        if vx >= c.min_speed_lat_mps and abs(ay) >= c.min_ay_mps2:
            L = p.wheelbase_m
            iz = p.yaw_inertia_kgm2
            # the rear drive forces' yaw moment (torque vectoring) M_z = (t_r/2)(F_x,RR - F_x,RL)
            mz = half_t * (fs[1] * fz[3] - fs[0] * fz[2])
            fyf = (m * ay * p.lr_m + iz * rdot - mz) / L
            fyr = (m * ay * p.lf_m - iz * rdot + mz) / L
            cf, cr = p.c_alpha_front_npr, p.c_alpha_rear_npr
            d_meas = delta_rad - L * r / vx          # alpha_f - alpha_r, measured (kinematic)
            d_lin = fyf / cf - fyr / cr              # the same with linear tyres
            s = 1.0 if ay > 0.0 else -1.0
            excess = s * (d_meas - d_lin)
            fzf, fzr = fz[0] + fz[1], fz[2] + fz[3]
            if excess > c.min_excess_rad:
                # front saturating, rear taken as linear: alpha_f = d_meas + F_yr / C_r
                alpha = s * (d_meas + fyr / cr)
                lin = cf * alpha
                q_lat = s * fyf / lin if lin > 0.0 else 0.0
                f_ax = abs(fyf) / max(fzf, 1.0)
            elif excess < -c.min_excess_rad:
                # rear saturating, front linear: alpha_r = F_yf / C_f - d_meas; combined with the drive force
                alpha = s * (fyf / cf - d_meas)
                lin = cr * alpha
                q_lat = s * fyr / lin if lin > 0.0 else 0.0
                fxr = (t_app[0] + t_app[1]) / p.rolling_radius_m
                f_ax = math.hypot(fyr, fxr) / max(fzr, 1.0)
            if math.isfinite(q_lat):
                q_min = q_lat
            if math.isfinite(q_lat) and q_lat < c.q_use:
                frac = peak_fraction(max(q_lat, 0.0), c.shape_lat)
                if frac > 0.0:
                    mu_lat = f_ax / (c.peak_lat_per_mu * frac)
            # the car below the steady state the driver steers for (both axles saturated together, e.g. a
            # neutral car under torque vectoring): q = a_y / a_y,lin(delta_f)
            ay_lin = vx * steady_state_yaw_gain(p, vx) * delta_f
            q_ss = ay / ay_lin if ay * ay_lin > 0.0 else math.nan
            plough = math.isfinite(q_ss) and q_ss < c.q_plough and abs(steer_rate) <= c.plough_max_steer_rate_radps
            if math.isfinite(q_ss) and q_ss < c.q_use_car:
                q_min = min(q_min, q_ss)
                frac = peak_fraction(q_ss, c.shape_lat)
                if frac > 0.0:
                    cand_ss = util / (c.peak_lat_per_mu * frac)
                    mu_lat = cand_ss if not math.isfinite(mu_lat) else min(mu_lat, cand_ss)

        # persistence: a slip-curve candidate counts only after it held for its time, as its highest reading (the
        # run's for the lateral ones, the last 0.2 s for a wheel's); the raw evidence says at once that the tyres
        # are near their limit (saturated_recently)
        raw = (math.isfinite(mu_lat) and q_min < c.q_strong) or spins[0] or spins[1]
        mu_lat = self._lat_persist.step(mu_lat, dt_s)
        for i in range(2):
            # a spin too: traction control's torque pulses at walking pace wind the carcass up to a kinematic slip
            # of 0.3-0.7 for < 0.1 s while the patch slips 0.1-0.25, and read as a spin at a low force
            cands[i] = self._wheel_persist[i].step(cands[i], dt_s)
        # the envelope: outside it the tyres deliver about their peak; so does a car that has ploughed for the
        # persistence time
        self._plough_s = self._plough_s + dt_s if plough else 0.0
        if (limit_evidence or self._plough_s >= c.lateral_persist_s) and vx >= c.min_speed_lat_mps:
            cand_env = util / (c_dir * c.limit_fraction)
            mu_lat = cand_env if not math.isfinite(mu_lat) else min(mu_lat, cand_env)
        # ---- 4./5. update
        saturated = math.isfinite(mu_lat) or math.isfinite(cands[0]) or math.isfinite(cands[1])
        self._since_sat_s = 0.0 if saturated else self._since_sat_s + dt_s
        self._since_raw_s = 0.0 if (raw or saturated) else self._since_raw_s + dt_s
        k_fall = 1.0 - math.exp(-dt_s / c.fall_tau_s)
        rise = c.rise_rate_per_s * dt_s

        def update(mu: float, cand: float, bound: float) -> float:
            # a candidate pulls down, never below the proven lower bound
            if math.isfinite(cand) and max(cand, bound) < mu:
                mu += k_fall * (max(cand, bound, c.mu_min) - mu)
            elif bound > mu:
                mu = min(bound, mu + rise)
            elif self._since_sat_s > c.hold_s and mu < self.mu0:
                mu = min(self.mu0, mu + c.return_rate_per_s * dt_s)
            return min(max(mu, c.mu_min), c.mu_max)

        # the car's estimate: lateral candidate, and a spinning axle's mean (both rear wheels)
        car_cand = mu_lat
        if spins[0] and spins[1] and math.isfinite(cands[0]) and math.isfinite(cands[1]):
            car_cand = min(car_cand, 0.5 * (cands[0] + cands[1])) if math.isfinite(car_cand) else 0.5 * (
                cands[0] + cands[1])
        self._mu_car = update(self._mu_car, car_cand, lb)
        # the sides: their own wheel's candidate; their lower bound is their own force (a side's share of |a| is
        # not known on split mu)
        self._mu_left = update(self._mu_left, cands[0], abs(fs[0]) / c.peak_long_per_mu)
        self._mu_right = update(self._mu_right, cands[1], abs(fs[1]) / c.peak_long_per_mu)

        self._diag = FrictionDiagnostics(
            utilisation=util, lower_bound=lb, excess_rad=excess, q_lateral=q_lat, mu_lateral=mu_lat,
            slip_rl=slips[0], slip_rr=slips[1], f_rl=fs[0], f_rr=fs[1], mu_rl=cands[0], mu_rr=cands[1],
            saturated=saturated, spin_left=spins[0], spin_right=spins[1],
            mu_car=self._mu_car, mu_left=self._mu_left, mu_right=self._mu_right,
        )
        return self.mu_est
