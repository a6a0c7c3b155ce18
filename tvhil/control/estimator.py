"""State estimation: longitudinal speed, and lateral velocity (sideslip) by a Kalman filter on the linear model.
Design notes: docs/design/control.md."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from tvhil.control.jit import jit
from tvhil.control.records import state_record, vehicle_record
from tvhil.config.vehicle import VehicleParams

#: terms of the Horner series of phi1 in :func:`zoh_2x2`, and 1/(k+1)! for k = 0..N
_ZOH_TERMS = 14
_INV_FACTORIAL = tuple(1.0 / math.factorial(k + 1) for k in range(_ZOH_TERMS + 1))


@jit
def zoh_2x2(
    a11: float, a12: float, a21: float, a22: float, dt_s: float
) -> tuple[tuple[float, float, float, float], tuple[float, float, float, float]]:
    """Exact ZOH of a 2 x 2 system: (Ad, G) with Ad = exp(A dt) and G = integral_0^dt exp(A s) ds (row-major).

    Then Bd = G B and Ed = G E. Method: phi1(M) = sum M^k/(k+1)! with M = A dt scaled by 2^-s so ||M|| <= 1/2
    (14-term Horner, truncation < 1e-17), then s doublings phi1(2M) = phi1(M) (2I + M phi1(M)) / 2, and
    Ad = I + M phi1(M), G = dt phi1(A dt). An infinite matrix gives NaN (Ad, G). Compiled
    (:mod:`tvhil.control.jit`): the Kalman filter calls it every cycle.
    """
    m11, m12, m21, m22 = a11 * dt_s, a12 * dt_s, a21 * dt_s, a22 * dt_s
    norm = max(abs(m11) + abs(m12), abs(m21) + abs(m22))
    if norm == math.inf:  # no exponential of an infinite matrix (the scaling below would never end)
        nan = math.nan
        return (nan, nan, nan, nan), (nan, nan, nan, nan)
    s = 0
    while norm > 0.5:
        norm *= 0.5
        s += 1
    sc = 0.5**s
    h11, h12, h21, h22 = m11 * sc, m12 * sc, m21 * sc, m22 * sc
    # Horner: F = I/(N+1)!; F = I/(k+1)! + H F for k = N-1 .. 0
    coef = _INV_FACTORIAL[_ZOH_TERMS]
    f11, f12, f21, f22 = coef, 0.0, 0.0, coef
    for k in range(_ZOH_TERMS - 1, -1, -1):
        c = _INV_FACTORIAL[k]
        f11, f12, f21, f22 = (
            c + h11 * f11 + h12 * f21,
            h11 * f12 + h12 * f22,
            h21 * f11 + h22 * f21,
            c + h21 * f12 + h22 * f22,
        )
    for _ in range(s):
        # E = I + H F ; F <- F (I + E) / 2 ; H <- 2 H
        e11 = 1.0 + h11 * f11 + h12 * f21
        e12 = h11 * f12 + h12 * f22
        e21 = h21 * f11 + h22 * f21
        e22 = 1.0 + h21 * f12 + h22 * f22
        g11, g12, g21, g22 = 1.0 + e11, e12, e21, 1.0 + e22
        f11, f12, f21, f22 = (
            0.5 * (f11 * g11 + f12 * g21),
            0.5 * (f11 * g12 + f12 * g22),
            0.5 * (f21 * g11 + f22 * g21),
            0.5 * (f21 * g12 + f22 * g22),
        )
        h11, h12, h21, h22 = 2.0 * h11, 2.0 * h12, 2.0 * h21, 2.0 * h22
    ad = (
        1.0 + m11 * f11 + m12 * f21,
        m11 * f12 + m12 * f22,
        m21 * f11 + m22 * f21,
        1.0 + m21 * f12 + m22 * f22,
    )
    g = (dt_s * f11, dt_s * f12, dt_s * f21, dt_s * f22)
    return ad, g


def model_coefficients(p: VehicleParams, vx_mps: float) -> tuple[float, float, float, float, float, float, float]:
    """(A11, A12, A21, A22, B2, E1, E2) of the linear model at ``vx_mps`` as floats (same as :func:`tvhil.control.linear.linearize`)."""
    m, iz = p.mass_kg, p.yaw_inertia_kgm2
    lf, lr = p.lf_m, p.lr_m
    cf, cr = p.c_alpha_front_npr, p.c_alpha_rear_npr
    v = vx_mps
    return (
        -(cf + cr) / (m * v),
        -(lf * cf - lr * cr) / (m * v) - v,
        -(lf * cf - lr * cr) / (iz * v),
        -(lf * lf * cf + lr * lr * cr) / (iz * v),
        1.0 / iz,
        cf / m,
        lf * cf / iz,
    )


@dataclass(frozen=True)
class KalmanNoise:
    """Noise model of the lateral filter.

    Attributes:
        q_vy: spectral density of the unmodelled lateral acceleration, (m/s^2)^2 s.
        q_r: spectral density of the unmodelled yaw acceleration, (rad/s^2)^2 s.
        yaw_rate_std_rps: gyro noise per sample, rad/s.
        ay_std_mps2: lateral accelerometer noise per sample, m/s^2.
        vy0_std_mps: initial vy standard deviation (after a reset), m/s.
        r0_std_rps: initial r standard deviation (after a reset), rad/s.
    """

    q_vy: float
    q_r: float
    yaw_rate_std_rps: float
    ay_std_mps2: float
    vy0_std_mps: float = 0.5
    r0_std_rps: float = 0.05


#: the filter's state (:func:`~tvhil.control.records.state_record` of this): the estimate x = [vy m/s, r rad/s],
#: its covariance P (symmetric; m^2/s^2, m rad/s^2, rad^2/s^2), the last update's innovation [r_meas - r_pred
#: rad/s, a_y,meas - a_y,pred m/s^2], whether the filter has updated since its last reset, and whether that update
#: saw a saturated tyre
KALMAN_STATE_DTYPE = np.dtype([
    ("x", np.float64, (2,)),
    ("P", np.float64, (2, 2)),
    ("innovation", np.float64, (2,)),
    ("running", np.bool_),
    ("saturated", np.bool_),
])
#: indices of x: lateral velocity vy, yaw rate r
VY, R = 0, 1

#: the filter's tuning record: :class:`KalmanNoise`'s fields and the filter's own settings (see
#: :class:`LateralKalmanFilter`)
_SETTINGS_FIELDS = ("dt_s", "min_speed_mps", "saturation_accel_fraction")
_NOISE_FIELDS = tuple(f.name for f in dataclasses.fields(KalmanNoise))
#: one dtype object for every filter (numba finds the compiled step fast only for a dtype object it has seen)
_TUNING_DTYPE = np.dtype([(n, np.float64) for n in _NOISE_FIELDS + _SETTINGS_FIELDS] + [("saturating", np.bool_)])


def _tuning_record(noise: KalmanNoise, dt_s: float, min_speed_mps: float, saturating: bool,
                   saturation_accel_fraction: float) -> np.ndarray:
    """The read-only one-element record of the noise model (:class:`KalmanNoise`'s field names) and the settings
    ``dt_s`` (s), ``min_speed_mps`` (m/s), ``saturating`` (bool), ``saturation_accel_fraction`` (-)."""
    rec = np.zeros(1, _TUNING_DTYPE)
    for n in _NOISE_FIELDS:
        rec[0][n] = float(getattr(noise, n))
    rec[0]["dt_s"] = float(dt_s)
    rec[0]["min_speed_mps"] = float(min_speed_mps)
    rec[0]["saturation_accel_fraction"] = float(saturation_accel_fraction)
    rec[0]["saturating"] = bool(saturating)
    rec.setflags(write=False)
    return rec


@jit
def _wheel_force(c_half: float, alpha: float, fx: float, cap: float) -> tuple[float, float]:
    """One tyre: (lateral force N, tangent stiffness -dF_y/dalpha N/rad).

    Linear -c_half alpha; when the force vector (fx, -c_half alpha) is longer than ``cap`` = mu F_z it is scaled to
    length cap with its direction kept (the friction ellipse as the plant applies it, sim/MODEL.md item 5). Then
    F_y = cap f0 / n and -dF_y/dalpha = c_half cap fx^2 / n^3: zero for a pure lateral slide, positive with drive
    torque.
    """
    f0 = -c_half * alpha
    n2 = fx * fx + f0 * f0
    if n2 <= cap * cap:
        return f0, c_half
    n = math.sqrt(n2)
    return cap * f0 / n, c_half * cap * fx * fx / (n2 * n)


@jit
def _axle_forces(
    vehicle: np.ndarray, vx: float, vy: float, r: float, delta: float, caps: tuple[float, float, float, float],
    fx_rl: float, fx_rr: float,
) -> tuple[float, float, float, float]:
    """Single-track slip angles (as in the linear model), per-wheel forces summed per axle: (F_f, k_f, F_r, k_r),
    N and N/rad. ``caps``: mu F_z per wheel (FL, FR, RL, RR), N (inf: linear); ``fx_rl``/``fx_rr``: the rear
    drive forces, N; ``vehicle``: the car's record."""
    P = vehicle[0]
    a_f = (vy + P["lf_m"] * r) / vx - delta
    a_r = (vy - P["lr_m"] * r) / vx
    cf2, cr2 = 0.5 * P["c_alpha_front_npr"], 0.5 * P["c_alpha_rear_npr"]
    f_fl, k_fl = _wheel_force(cf2, a_f, 0.0, caps[0])
    f_fr, k_fr = _wheel_force(cf2, a_f, 0.0, caps[1])
    f_rl, k_rl = _wheel_force(cr2, a_r, fx_rl, caps[2])
    f_rr, k_rr = _wheel_force(cr2, a_r, fx_rr, caps[3])
    return f_fl + f_fr, k_fl + k_fr, f_rl + f_rr, k_rl + k_rr


@jit
def kalman_reset(tuning: np.ndarray, state: np.ndarray, vy_mps: float, r_rps: float) -> None:
    """Set the estimate to (``vy_mps``, ``r_rps``), the covariance to the initial one, not running (the
    ``saturated`` flag is kept). ``tuning``: the filter's tuning record, ``state``: its state record."""
    T = tuning[0]
    S = state[0]
    S["x"][VY] = vy_mps
    S["x"][R] = r_rps
    cov = S["P"]
    cov[0, 0] = T["vy0_std_mps"] ** 2
    cov[0, 1] = cov[1, 0] = 0.0
    cov[1, 1] = T["r0_std_rps"] ** 2
    S["running"] = False
    S["innovation"][0] = 0.0
    S["innovation"][1] = 0.0


@jit
def kalman_step(
    vehicle: np.ndarray,
    tuning: np.ndarray,
    state: np.ndarray,
    vx_mps: float,
    r_meas_rps: float,
    ay_meas_mps2: float,
    delta_rad: float,
    mz_prev_nm: float,
    delta_prev_rad: float,
    fz_n: tuple[float, float, float, float],
    loads_known: bool,
    fx_rear_n: tuple[float, float],
    mu: float,
    accel_mps2: float,
) -> tuple[float, float]:
    """One predict + update of the filter on its ``state`` record (:data:`KALMAN_STATE_DTYPE`), see
    :meth:`LateralKalmanFilter.step` for the inputs (``loads_known`` False: ``fz_n`` is not used) and the module
    docstring for the equations. ``vehicle``: the car's record; ``tuning``: the filter's. Returns (vy m/s, r rad/s).
    """
    P = vehicle[0]
    T = tuning[0]
    S = state[0]
    x = S["x"]
    cov = S["P"]
    if not vx_mps >= T["min_speed_mps"]:
        v = max(vx_mps, 0.0)
        kinematic = P["lr_m"] / P["wheelbase_m"]
        tan_delta = math.tan(delta_rad) if math.isfinite(delta_rad) else math.nan   # NaN as compiled, not raised
        kalman_reset(tuning, state, v * kinematic * tan_delta, r_meas_rps)
        return float(x[VY]), float(x[R])   # Python floats also when interpreted
    dt = T["dt_s"]
    vx = vx_mps
    m, iz, lf, lr, g = P["mass_kg"], P["yaw_inertia_kgm2"], P["lf_m"], P["lr_m"], P["gravity_mps2"]
    mu_k = max(mu, accel_mps2 / g)
    if T["saturating"] and loads_known and accel_mps2 >= T["saturation_accel_fraction"] * mu_k * g:
        caps = (mu_k * fz_n[0], mu_k * fz_n[1], mu_k * fz_n[2], mu_k * fz_n[3])
    else:
        caps = (math.inf, math.inf, math.inf, math.inf)
    fx_rl, fx_rr = fx_rear_n
    # --- predict: x+ = x + G(J dt) f(x, u_prev)
    vy, r = x[VY], x[R]
    ff, kf, fr, kr = _axle_forces(vehicle, vx, vy, r, delta_prev_rad, caps, fx_rl, fx_rr)
    f1 = (ff + fr) / m - vx * r
    f2 = (lf * ff - lr * fr + mz_prev_nm) / iz
    j11 = -(kf + kr) / (m * vx)
    j12 = -(lf * kf - lr * kr) / (m * vx) - vx
    j21 = -(lf * kf - lr * kr) / (iz * vx)
    j22 = -(lf * lf * kf + lr * lr * kr) / (iz * vx)
    (d11, d12, d21, d22), (g11, g12, g21, g22) = zoh_2x2(j11, j12, j21, j22, dt)
    vy_p = vy + g11 * f1 + g12 * f2
    r_p = r + g21 * f1 + g22 * f2
    p11, p12, p22 = cov[0, 0], cov[0, 1], cov[1, 1]
    # Ad P Ad^T + Qd
    t11 = d11 * p11 + d12 * p12
    t12 = d11 * p12 + d12 * p22
    t21 = d21 * p11 + d22 * p12
    t22 = d21 * p12 + d22 * p22
    p11 = t11 * d11 + t12 * d12 + T["q_vy"] * dt
    p12 = t11 * d21 + t12 * d22
    p22 = t21 * d21 + t22 * d22 + T["q_r"] * dt
    # --- update: h = [r, (F_f + F_r)/m], H = [[0, 1], [c1, c2]]
    ff, kf, fr, kr = _axle_forces(vehicle, vx, vy_p, r_p, delta_rad, caps, fx_rl, fx_rr)
    S["saturated"] = kf < P["c_alpha_front_npr"] or kr < P["c_alpha_rear_npr"]
    c1 = -(kf + kr) / (m * vx)
    c2 = -(lf * kf - lr * kr) / (m * vx)
    ra = T["yaw_rate_std_rps"] ** 2
    rb = T["ay_std_mps2"] ** 2
    # P H^T columns: PH[:,0] = P[:,1]; PH[:,1] = P [c1, c2]^T
    pc11, pc21 = p12, p22
    pc12 = p11 * c1 + p12 * c2
    pc22 = p12 * c1 + p22 * c2
    # S = H P H^T + R
    s11 = p22 + ra
    s12 = pc22
    s22 = c1 * pc12 + c2 * pc22 + rb
    det = s11 * s22 - s12 * s12
    i11, i12, i22 = s22 / det, -s12 / det, s11 / det
    # K = P H^T S^-1
    k11 = pc11 * i11 + pc12 * i12
    k12 = pc11 * i12 + pc12 * i22
    k21 = pc21 * i11 + pc22 * i12
    k22 = pc21 * i12 + pc22 * i22
    nu1 = r_meas_rps - r_p
    nu2 = ay_meas_mps2 - (ff + fr) / m
    x[VY] = vy_p + k11 * nu1 + k12 * nu2
    x[R] = r_p + k21 * nu1 + k22 * nu2
    # Joseph form P = (I - KH) P (I - KH)^T + K R K^T
    l11 = 1.0 - k12 * c1
    l12 = -k11 - k12 * c2
    l21 = -k22 * c1
    l22 = 1.0 - k21 - k22 * c2
    u11 = l11 * p11 + l12 * p12
    u12 = l11 * p12 + l12 * p22
    u21 = l21 * p11 + l22 * p12
    u22 = l21 * p12 + l22 * p22
    cov[0, 0] = u11 * l11 + u12 * l12 + k11 * k11 * ra + k12 * k12 * rb
    cov[0, 1] = cov[1, 0] = u11 * l21 + u12 * l22 + k11 * k21 * ra + k12 * k22 * rb
    cov[1, 1] = u21 * l21 + u22 * l22 + k21 * k21 * ra + k22 * k22 * rb
    S["innovation"][0] = nu1
    S["innovation"][1] = nu2
    S["running"] = True
    return float(x[VY]), float(x[R])


#: the wheel loads passed to the kernel when the caller has none (not read: ``loads_known`` is False)
_NO_LOADS = (math.nan, math.nan, math.nan, math.nan)


class LateralKalmanFilter:
    """Kalman filter for [vy, r] on the linear model at the current speed (see the design notes).

    ``saturating=False`` is the purely linear filter; ``True`` adds per-wheel tyre saturation (equal to the linear
    filter until a tyre saturates). ``saturated`` tells whether the last update saw a saturated tyre. The step is
    the compiled :func:`kalman_step` on the filter's state record :attr:`state` (:data:`KALMAN_STATE_DTYPE`);
    the settings are read into its tuning record once, here.
    """

    def __init__(
        self,
        params: VehicleParams,
        noise: KalmanNoise,
        dt_s: float,
        min_speed_mps: float,
        saturating: bool = True,
        saturation_accel_fraction: float = 0.5,
    ) -> None:
        self.params = params
        self.noise = noise
        self.dt_s = dt_s
        self.min_speed_mps = min_speed_mps
        self.saturating = saturating
        self.saturation_accel_fraction = saturation_accel_fraction
        self._vehicle = vehicle_record(params)
        self._tuning = _tuning_record(noise, dt_s, min_speed_mps, saturating, saturation_accel_fraction)
        self.state = state_record(KALMAN_STATE_DTYPE)
        self._x = self.state["x"][0]          # views of the record's fields, for the properties
        self._cov = self.state["P"][0]
        # numba: compiled (or loaded from its cache) here, not in a cycle; also the controller's speed estimate
        kalman_step(self._vehicle, self._tuning, state_record(KALMAN_STATE_DTYPE), 10.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                    _NO_LOADS, False, (0.0, 0.0), 1.0, 0.0)
        estimate_speed(10.0, (10.0, 10.0, 10.0, 10.0), 0.0, 0.0, 1.0, 1.0, 0.1)
        self.reset()

    def reset(self, vy_mps: float = 0.0, r_rps: float = 0.0) -> None:
        """Set the state and the initial covariance."""
        kalman_reset(self._tuning, self.state, vy_mps, r_rps)

    @property
    def vy(self) -> float:
        """Estimated lateral velocity, m/s."""
        return float(self._x[VY])

    @vy.setter
    def vy(self, value: float) -> None:
        self._x[VY] = value

    @property
    def r(self) -> float:
        """Estimated yaw rate, rad/s."""
        return float(self._x[R])

    @r.setter
    def r(self, value: float) -> None:
        self._x[R] = value

    @property
    def p11(self) -> float:
        """Variance of vy, m^2/s^2."""
        return float(self._cov[0, 0])

    @property
    def p12(self) -> float:
        """Covariance of vy and r, m rad/s^2."""
        return float(self._cov[0, 1])

    @property
    def p22(self) -> float:
        """Variance of r, rad^2/s^2."""
        return float(self._cov[1, 1])

    @property
    def running(self) -> bool:
        """The filter has updated since its last reset (False while held below ``min_speed_mps``)."""
        return bool(self.state["running"][0])

    @property
    def saturated(self) -> bool:
        """The last update saw a saturated tyre."""
        return bool(self.state["saturated"][0])

    @property
    def innovation(self) -> tuple[float, float]:
        """The last update's innovation (r_meas - r_pred rad/s, a_y,meas - a_y,pred m/s^2); zeros after a reset."""
        nu = self.state["innovation"][0]
        return float(nu[0]), float(nu[1])

    @property
    def vy_std_mps(self) -> float:
        """Posterior standard deviation of vy, m/s."""
        return math.sqrt(max(self.p11, 0.0))

    def step(
        self,
        vx_mps: float,
        r_meas_rps: float,
        ay_meas_mps2: float,
        delta_rad: float,
        mz_prev_nm: float,
        delta_prev_rad: float,
        fz_n: tuple[float, float, float, float] | None = None,
        fx_rear_n: tuple[float, float] = (0.0, 0.0),
        mu: float = 1.0,
        accel_mps2: float = 0.0,
    ) -> tuple[float, float]:
        """One predict (inputs of the last period: ``mz_prev_nm``, ``delta_prev_rad``) + update with this cycle's
        measurements (``delta_rad`` enters the a_y row). ``fz_n`` (wheel loads, N), ``fx_rear_n`` (rear drive forces,
        N), ``mu`` (assumed friction) and ``accel_mps2`` (measured |a|) define the saturation; ignored when the filter
        is linear or ``fz_n`` is None. Returns (vy, r) estimates, m/s and rad/s."""
        loads_known = fz_n is not None
        return kalman_step(self._vehicle, self._tuning, self.state, vx_mps, r_meas_rps, ay_meas_mps2, delta_rad,
                           mz_prev_nm, delta_prev_rad, fz_n if fz_n is not None else _NO_LOADS, loads_known,
                           fx_rear_n, mu, accel_mps2)


@dataclass(frozen=True)
class SpeedEstimate:
    """Longitudinal speed estimate: the value used, the front-wheel cross-check and whether they agree."""

    vx_mps: float
    vx_front_mps: float
    plausible: bool


@jit
def _front_wheel_speed(ws_fl_mps: float, ws_fr_mps: float, delta_rad: float, r_rps: float, lf_m: float) -> float:
    """:func:`front_wheel_speed` from the two front wheel speeds, m/s."""
    mean = 0.5 * (ws_fl_mps + ws_fr_mps)
    c = math.cos(delta_rad) if math.isfinite(delta_rad) else math.nan   # NaN as compiled, not raised: the mean
    return (mean - r_rps * lf_m * math.sin(delta_rad)) / c if c > 0.1 else mean


def front_wheel_speed(
    wheel_speeds_mps: tuple[float, float, float, float], delta_rad: float, r_rps: float, lf_m: float
) -> float:
    """vx from the undriven front wheels, m/s (NaN if not finite).

    The mean FL/FR circumferential speed is vx cos(delta) + (vy + r l_f) sin(delta) (NOTES.md items 1-2; the
    +-r t_f/2 terms cancel in the mean). vy is left out on purpose (it is an estimate, and the cross-check must not
    depend on the estimator): the error is vy sin(delta), < 0.3 m/s for |beta| < 5 deg at delta = 0.2 rad.
    """
    return _front_wheel_speed(wheel_speeds_mps[0], wheel_speeds_mps[1], delta_rad, r_rps, lf_m)


@jit
def _speed_estimate(
    speed_mps: float, ws_fl_mps: float, ws_fr_mps: float, delta_rad: float, r_rps: float, lf_m: float,
    tol_abs_mps: float, tol_rel: float,
) -> tuple[float, float, bool]:
    """:func:`estimate_speed` as (vx m/s, front-wheel vx m/s, plausible)."""
    vf = _front_wheel_speed(ws_fl_mps, ws_fr_mps, delta_rad, r_rps, lf_m)
    s_ok = math.isfinite(speed_mps) and speed_mps >= 0.0
    f_ok = math.isfinite(vf)
    if s_ok and f_ok:
        agree = abs(speed_mps - vf) <= max(tol_abs_mps, tol_rel * abs(speed_mps))
        return speed_mps, vf, agree
    if s_ok:
        return speed_mps, vf, True
    if f_ok:
        return max(vf, 0.0), vf, True
    return math.nan, vf, False


def estimate_speed(
    speed_mps: float,
    wheel_speeds_mps: tuple[float, float, float, float],
    delta_rad: float,
    r_rps: float,
    lf_m: float,
    tol_abs_mps: float,
    tol_rel: float,
) -> SpeedEstimate:
    """vx: the vehicle speed signal, cross-checked against the undriven front wheels.

    The speed signal is used when it is finite and >= 0; otherwise the front-wheel value is used. ``plausible`` is
    False when both are finite and differ by more than max(tol_abs, tol_rel * speed), or when neither is usable.
    """
    vx, vf, plausible = _speed_estimate(speed_mps, wheel_speeds_mps[0], wheel_speeds_mps[1], delta_rad, r_rps,
                                        lf_m, tol_abs_mps, tol_rel)
    return SpeedEstimate(vx, vf, plausible)
