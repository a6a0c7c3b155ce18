"""The plant's numeric kernel: one RK4 step of body, wheels and tyre slip on named arrays, compiled with numba
(SI units, wheels FL, FR, RL, RR). Design notes: docs/design/sim.md; equations: sim/MODEL.md."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.motor import motor_update
from sim.tyre import mf_combined

# --------------------------------------------------------------------------------------------- state indices
VX, VY, R, X, Y, PSI = 0, 1, 2, 3, 4, 5
OMEGA = 6  #: + wheel index
KAPPA = 10  #: + wheel index
TAN_ALPHA = 14  #: + wheel index
E_MOTOR, E_SLIP, E_RESIST, E_BRAKE = 18, 19, 20, 21
NX = 22

# ---------------------------------------------------------------------------------------- held-state indices
H_T_RL, H_T_RR, H_AX, H_AY, H_DELTA, H_T = 0, 1, 2, 3, 4, 5
NH = 6

# ---------------------------------------------------------------------------------------- parameter indices
(P_M, P_IZ, P_LF, P_LR, P_HWF, P_HWR, P_CWF, P_CWR, P_RE, P_G, P_AERO_K, P_F_ROLL, P_H, P_HA, P_L, P_JF, P_JR,
 P_SIGMA_X, P_SIGMA_Y, P_LINEAR, P_T_TRAC, P_T_REGEN, P_POWER, P_MOTOR_ALPHA, P_MOTOR_STEP, P_DT) = range(26)
NP = 26

# ------------------------------------------------------------------ inputs held over a step (built per step)
(U_CD, U_SD, U_T_RL, U_T_RR, U_REGEN_RL, U_REGEN_RR, U_WIND, U_ROLL, U_GRADE) = range(9)
U_FZ = 9  #: + wheel index
U_MU = 13  #: + wheel index
U_BRAKE = 17  #: + wheel index: friction brake torque available, N m
NU = 21

# ------------------------------------------------------------------------------------- per-step outputs
(A_FX, A_FY, A_ALPHA, A_KAPPA) = (0, 4, 8, 12)  #: + wheel index; wheel-frame forces, slip angle, slip ratio
A_MZ_REAR, A_T_RL, A_T_RR = 16, 17, 18  #: rear yaw moment, motor torque effective at the wheel
NA = 19

#: floor of |v_x'| in the linear seed model's slip-angle denominator (NOTES.md erratum 7), m/s
V_SLIP_MIN_MPS = 1.0
#: speed scale of the rolling-resistance fade-in at standstill (F_roll = f Fz tanh(vx / V_ROLL)), m/s
V_ROLL_FADE_MPS = 0.1
#: below this wheel speed over ground the tyre gets the low-speed damping of MF-Tyre (its VXLOW), m/s
V_LOW_MPS = 1.0
#: low-speed damping of the tyre's longitudinal deflection, per N of load, N/(m/s) / N: about critical damping of
#: the deflection spring C_Fkappa / sigma_x (~5e5 N/m) against a wheel's inertia J / r_e^2 (~10 kg) at 4 kN
DAMP_LONG_SPN = 1.0
#: the same laterally, against the quarter car's mass (~440 kg) and C_Falpha / sigma_y (~1.3e5 N/m) at 4 kN
DAMP_LAT_SPN = 3.5
#: the relaxed slips stop growing beyond these (a wheel spinning at three times its ground speed, or sliding at
#: 84 deg): far past the force peak, where the forces no longer change, and finite when the ground speed is 0
KAPPA_MAX = 2.0
TAN_ALPHA_MAX = 10.0


@njit(cache=True, error_model="numpy")
def _low_speed_weight(vxw: float) -> float:
    """MF-Tyre's low-speed damping weight: 1 at standstill, fading by a half cosine to 0 at V_LOW."""
    a = abs(vxw)
    if a >= V_LOW_MPS:
        return 0.0
    return 0.5 * (1.0 + math.cos(math.pi * a / V_LOW_MPS))


@njit(cache=True, error_model="numpy")
def _holding_torque(t_other_nm: float, omega: float, inertia: float, cap_nm: float, dt: float) -> float:
    """Torque of a brake (or of regeneration, which never drives backwards) of capacity ``cap_nm`` >= 0 on a wheel
    turning at ``omega`` with the other torques ``t_other_nm``: the torque that would stop the wheel within one step,
    limited to +-cap. A slipping brake gives -cap sign(omega); a held wheel stays at rest (no creep)."""
    if cap_nm <= 0.0:
        return 0.0
    t_stop = -inertia * omega / dt - t_other_nm
    if t_stop > cap_nm:
        return cap_nm
    if t_stop < -cap_nm:
        return -cap_nm
    return t_stop


@njit(cache=True, error_model="numpy")
def _seed_tyre(vxw: float, vyw: float, c: float, fxw: float, cap: float) -> tuple[float, float, float]:
    """The design document's tyre: alpha = atan(v_y'/max(|v_x'|, 1 m/s)), F_y' = -C alpha, the given F_x', and the
    friction ellipse |(F_x', F_y')| <= cap (vector scaled). Returns (F_x', F_y', alpha)."""
    den = abs(vxw)
    if den < V_SLIP_MIN_MPS:
        den = V_SLIP_MIN_MPS
    alpha = math.atan(vyw / den)
    fyw = -c * alpha
    n2 = fxw * fxw + fyw * fyw
    if n2 > cap * cap:
        s = cap / math.sqrt(n2)
        return fxw * s, fyw * s, alpha
    return fxw, fyw, alpha


@njit(cache=True, error_model="numpy")
def derivatives(
    x: np.ndarray, p: np.ndarray, cf: np.ndarray, cr: np.ndarray, u: np.ndarray, dx: np.ndarray,
    aux: np.ndarray, want_aux: bool,
) -> None:
    """dx/dt of the state ``x`` with the step's held inputs ``u`` (NOTES.md item 8 with the wheels and tyres of
    MODEL.md). Fills ``aux`` with the tyre forces and slips when ``want_aux``."""
    vx = x[VX]
    vy = x[VY]
    r = x[R]
    cd = u[U_CD]
    sd = u[U_SD]
    lf = p[P_LF]
    lr = p[P_LR]
    hwf = p[P_HWF]
    hwr = p[P_HWR]
    re = p[P_RE]
    dt = p[P_DT]
    linear = p[P_LINEAR] > 0.5
    fx_body = 0.0
    fy_body = 0.0
    mz = 0.0
    slip_power = 0.0
    motor_power = 0.0
    brake_power = 0.0
    for i in range(4):
        front = i < 2
        xi = lf if front else -lr
        yi = hwf if i == 0 else -hwf if i == 1 else hwr if i == 2 else -hwr
        vxi = vx - r * yi
        vyi = vy + r * xi
        if front:
            vxw = vxi * cd + vyi * sd
            vyw = -vxi * sd + vyi * cd
        else:
            vxw = vxi
            vyw = vyi
        fz = u[U_FZ + i]
        mu = u[U_MU + i]
        t_drive = 0.0
        t_regen = 0.0
        if i == 2:
            t_drive = u[U_T_RL]
            t_regen = u[U_REGEN_RL]
        elif i == 3:
            t_drive = u[U_T_RR]
            t_regen = u[U_REGEN_RR]
        if linear:
            cw = p[P_CWF] if front else p[P_CWR]
            fxw, fyw, alpha = _seed_tyre(vxw, vyw, cw, (t_drive - t_regen) / re, mu * fz)
            kappa = 0.0
            dx[OMEGA + i] = 0.0
            dx[KAPPA + i] = 0.0
            dx[TAN_ALPHA + i] = 0.0
            motor_power += (t_drive - t_regen) / re * vxw
            slip_power += ((t_drive - t_regen) / re - fxw) * vxw - fyw * vyw
        else:
            omega = x[OMEGA + i]
            kappa = x[KAPPA + i]
            tan_a = x[TAN_ALPHA + i]
            alpha = math.atan(tan_a)
            c = cf if front else cr
            if i % 2 == 0:
                fxw, fyw = mf_combined(c, fz, kappa, alpha, mu)
            else:  # a right-side tyre is the file's (left) tyre mirrored: F_y(alpha) -> -F_y(-alpha)
                fxw, fyw = mf_combined(c, fz, kappa, -alpha, mu)
                fyw = -fyw
            vsx = omega * re - vxw  # longitudinal slip speed (positive when driving)
            w_low = _low_speed_weight(vxw)
            if w_low > 0.0:
                # damping of the tyre's deflection spring while the contact patch nearly sticks (slow and barely
                # sliding); a sliding tyre's force is the friction the formula gives
                fxw += w_low * _low_speed_weight(vsx) * DAMP_LONG_SPN * fz * vsx
                fyw -= w_low * _low_speed_weight(vyw) * DAMP_LAT_SPN * fz * vyw
            avx = abs(vxw)
            dk = (vsx - avx * kappa) / p[P_SIGMA_X]
            if (kappa > KAPPA_MAX and dk > 0.0) or (kappa < -KAPPA_MAX and dk < 0.0):
                dk = 0.0
            da = (vyw - avx * tan_a) / p[P_SIGMA_Y]
            if (tan_a > TAN_ALPHA_MAX and da > 0.0) or (tan_a < -TAN_ALPHA_MAX and da < 0.0):
                da = 0.0
            dx[KAPPA + i] = dk
            dx[TAN_ALPHA + i] = da
            inertia = p[P_JF] if front else p[P_JR]
            brake_cap = u[U_BRAKE + i]
            t_other = t_drive - re * fxw
            t_hold = _holding_torque(t_other, omega, inertia, brake_cap + t_regen, dt)
            dx[OMEGA + i] = (t_other + t_hold) / inertia
            if brake_cap + t_regen > 0.0:
                regen_share = t_regen / (brake_cap + t_regen)
            else:
                regen_share = 0.0
            motor_power += (t_drive + t_hold * regen_share) * omega
            brake_power -= t_hold * (1.0 - regen_share) * omega
            slip_power += fxw * vsx - fyw * vyw
            if want_aux and i >= 2:
                aux[A_T_RL + i - 2] = t_drive + t_hold * regen_share
        if want_aux:
            aux[A_FX + i] = fxw
            aux[A_FY + i] = fyw
            aux[A_ALPHA + i] = alpha
            aux[A_KAPPA + i] = kappa
            if linear and i >= 2:
                aux[A_T_RL + i - 2] = t_drive - t_regen
        if front:
            fxb = fxw * cd - fyw * sd
            fyb = fxw * sd + fyw * cd
        else:
            fxb = fxw
            fyb = fyw
        fx_body += fxb
        fy_body += fyb
        mz += xi * fyb - yi * fxb
    if want_aux:
        aux[A_MZ_REAR] = hwr * (aux[A_FX + 3] - aux[A_FX + 2])
    va = vx + u[U_WIND]
    roll = u[U_ROLL] if vx > 2.0 else u[U_ROLL] * math.tanh(vx / V_ROLL_FADE_MPS)  # tanh(20) == 1.0 in float
    resist = p[P_AERO_K] * va * abs(va) + roll + u[U_GRADE]
    m = p[P_M]
    dx[VX] = (fx_body - resist) / m + vy * r
    dx[VY] = fy_body / m - vx * r
    dx[R] = mz / p[P_IZ]
    psi = x[PSI]
    cp = math.cos(psi)
    sp = math.sin(psi)
    dx[X] = vx * cp - vy * sp
    dx[Y] = vx * sp + vy * cp
    dx[PSI] = r
    dx[E_MOTOR] = motor_power
    dx[E_SLIP] = slip_power
    dx[E_RESIST] = resist * vx
    dx[E_BRAKE] = brake_power


@njit(cache=True, error_model="numpy")
def normal_loads(
    p: np.ndarray, ax: float, ay: float, vx: float, grade_rad: float, wind_mps: float, out: np.ndarray, at: int
) -> None:
    """Wheel loads F_z (FL, FR, RL, RR), N, into ``out[at:at + 4]`` from the CG accelerations a_x, a_y (m/s^2).

    Axle loads per NOTES.md item 6 (a_x = dvx/dt - vy r, deviation D4); lateral transfer per erratum 3: each wheel
    changes by M_x,axle / t; rear loads start from F_zr/2 (erratum 2). A wheel's load never goes below zero.
    """
    m = p[P_M]
    g = p[P_G]
    h = p[P_H]
    L = p[P_L]
    cos_t = math.cos(grade_rad)
    sin_t = math.sin(grade_rad)
    va = vx + wind_mps
    f_aero = p[P_AERO_K] * va * abs(va)
    fzf = (p[P_LR] * m * g * cos_t - h * m * g * sin_t - h * m * ax - p[P_HA] * f_aero) / L
    fzr = m * g * cos_t - fzf
    mx = h * m * ay
    d_f = mx * (p[P_LR] / L) / (2.0 * p[P_HWF])  # M_xf / t_f
    d_r = mx * (p[P_LF] / L) / (2.0 * p[P_HWR])  # M_xr / t_r
    out[at] = max(0.5 * fzf - d_f, 0.0)
    out[at + 1] = max(0.5 * fzf + d_f, 0.0)
    out[at + 2] = max(0.5 * fzr - d_r, 0.0)
    out[at + 3] = max(0.5 * fzr + d_r, 0.0)


@njit(cache=True, error_model="numpy")
def held_inputs(
    p: np.ndarray, u: np.ndarray, delta: float, t_rl: float, t_rr: float, brake_fl: float, brake_fr: float,
    brake_rl: float, brake_rr: float, mu_left: float, mu_right: float, grade_rad: float, wind_mps: float,
) -> None:
    """Fill the step's held inputs ``u`` from the road-wheel angle, the applied motor torques (N m; negative is
    regeneration, a holding torque), the brake torques, the friction per side and the air; the loads
    ``u[U_FZ:U_FZ + 4]`` must be there already (the rolling resistance is taken from them)."""
    u[U_CD] = math.cos(delta)
    u[U_SD] = math.sin(delta)
    u[U_T_RL] = max(t_rl, 0.0)
    u[U_T_RR] = max(t_rr, 0.0)
    u[U_REGEN_RL] = max(-t_rl, 0.0)
    u[U_REGEN_RR] = max(-t_rr, 0.0)
    u[U_WIND] = wind_mps
    u[U_ROLL] = p[P_F_ROLL] * (u[U_FZ] + u[U_FZ + 1] + u[U_FZ + 2] + u[U_FZ + 3])
    u[U_GRADE] = p[P_M] * p[P_G] * math.sin(grade_rad)
    u[U_MU] = mu_left
    u[U_MU + 1] = mu_right
    u[U_MU + 2] = mu_left
    u[U_MU + 3] = mu_right
    u[U_BRAKE] = max(brake_fl, 0.0)
    u[U_BRAKE + 1] = max(brake_fr, 0.0)
    u[U_BRAKE + 2] = max(brake_rl, 0.0)
    u[U_BRAKE + 3] = max(brake_rr, 0.0)


@njit(cache=True, error_model="numpy")
def rear_wheel_omega(x: np.ndarray, p: np.ndarray, i: int) -> float:
    """Rear wheel ``i`` (2 = RL, 3 = RR) spin speed, rad/s: the state, or free rolling in the seed model."""
    if p[P_LINEAR] > 0.5:
        yi = p[P_HWR] if i == 2 else -p[P_HWR]
        return float((x[VX] - x[R] * yi) / p[P_RE])
    return float(x[OMEGA + i])


@njit(cache=True, error_model="numpy")
def step(
    x: np.ndarray, h: np.ndarray, p: np.ndarray, cf: np.ndarray, cr: np.ndarray, u: np.ndarray, work: np.ndarray,
    aux: np.ndarray, delta: float, t_cmd_rl: float, t_cmd_rr: float, brake_fl: float, brake_fr: float,
    brake_rl: float, brake_rr: float, mu_left: float, mu_right: float, grade_rad: float, wind_mps: float,
) -> None:
    """Advance ``x``/``h`` by one step ``p[P_DT]``: motors first, then RK4 with loads, torques and delta held.

    The loads come from the previous step's CG accelerations (the algebraic loop of item 8 resolved by a one-step
    lag, MODEL.md). Negative motor torque acts like a brake on its wheel (regeneration holds a wheel at rest, never
    turns it backwards). ``work`` is scratch space of 5 NX; ``aux`` is scratch for :func:`derivatives` (the
    forces of a state are recorded by calling it with ``want_aux``).
    """
    dt = p[P_DT]
    lo = -p[P_T_REGEN]
    t_rl = motor_update(h[H_T_RL], t_cmd_rl, rear_wheel_omega(x, p, 2), lo, p[P_T_TRAC], p[P_POWER],
                        p[P_MOTOR_ALPHA], p[P_MOTOR_STEP])
    t_rr = motor_update(h[H_T_RR], t_cmd_rr, rear_wheel_omega(x, p, 3), lo, p[P_T_TRAC], p[P_POWER],
                        p[P_MOTOR_ALPHA], p[P_MOTOR_STEP])
    normal_loads(p, h[H_AX], h[H_AY], x[VX], grade_rad, wind_mps, u, U_FZ)
    held_inputs(p, u, delta, t_rl, t_rr, brake_fl, brake_fr, brake_rl, brake_rr, mu_left, mu_right, grade_rad,
                wind_mps)
    k1 = work[0:NX]
    k2 = work[NX:2 * NX]
    k3 = work[2 * NX:3 * NX]
    k4 = work[3 * NX:4 * NX]
    xs = work[4 * NX:5 * NX]
    derivatives(x, p, cf, cr, u, k1, aux, False)
    for j in range(NX):
        xs[j] = x[j] + 0.5 * dt * k1[j]
    derivatives(xs, p, cf, cr, u, k2, aux, False)
    for j in range(NX):
        xs[j] = x[j] + 0.5 * dt * k2[j]
    derivatives(xs, p, cf, cr, u, k3, aux, False)
    for j in range(NX):
        xs[j] = x[j] + dt * k3[j]
    derivatives(xs, p, cf, cr, u, k4, aux, False)
    dvx = (k1[VX] + 2.0 * k2[VX] + 2.0 * k3[VX] + k4[VX]) / 6.0
    dvy = (k1[VY] + 2.0 * k2[VY] + 2.0 * k3[VY] + k4[VY]) / 6.0
    for j in range(NX):
        x[j] += dt * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]) / 6.0
    h[H_T_RL] = t_rl
    h[H_T_RR] = t_rr
    h[H_AX] = dvx - x[VY] * x[R]
    h[H_AY] = dvy + x[VX] * x[R]
    h[H_DELTA] = delta
    h[H_T] += dt


@njit(cache=True, error_model="numpy")
def run_steps(
    x: np.ndarray, h: np.ndarray, p: np.ndarray, cf: np.ndarray, cr: np.ndarray, u: np.ndarray, work: np.ndarray,
    aux: np.ndarray, delta: np.ndarray, t_cmd_rl: float, t_cmd_rr: float, brake_fl: float, brake_fr: float,
    brake_rl: float, brake_rr: float, mu_left: float, mu_right: float, grade_rad: float, wind_mps: float,
) -> None:
    """``len(delta)`` steps with the road-wheel angles ``delta`` (one per step) and everything else held."""
    for k in range(delta.shape[0]):
        step(x, h, p, cf, cr, u, work, aux, delta[k], t_cmd_rl, t_cmd_rr, brake_fl, brake_fr, brake_rl, brake_rr,
             mu_left, mu_right, grade_rad, wind_mps)


# ------------------------------------------------------------------------------ recorded steps (trace rows)
#: columns of :func:`run_recorded`'s record of a step (the state at the step's end): time, road-wheel angle, body
#: state and pose, CG accelerations, applied motor torques, rear yaw moment, then per wheel the loads, tyre forces,
#: slips and spin speeds
(REC_T, REC_DELTA, REC_VX, REC_VY, REC_R, REC_X, REC_Y, REC_PSI, REC_AX, REC_AY, REC_T_RL, REC_T_RR,
 REC_MZ_REAR) = range(13)
REC_FZ, REC_FX, REC_FY, REC_ALPHA, REC_OMEGA, REC_KAPPA = 13, 17, 21, 25, 29, 33  #: + wheel index
NREC = 37


@njit(cache=True, error_model="numpy")
def run_recorded(
    x: np.ndarray, h: np.ndarray, p: np.ndarray, cf: np.ndarray, cr: np.ndarray, u: np.ndarray, u_rec: np.ndarray,
    work: np.ndarray, aux: np.ndarray, delta: np.ndarray, t_cmd_rl: float, t_cmd_rr: float, brake_fl: float,
    brake_fr: float, brake_rl: float, brake_rr: float, mu_left: float, mu_right: float, grade_rad: float,
    wind_mps: float, first: int, every: int, rec: np.ndarray,
) -> int:
    """:func:`run_steps`, also recording the state at the end of each step ``j`` for which ``first + j + 1`` is a
    multiple of ``every`` (``first``: the steps taken before ``delta[0]``): one row of ``rec`` (``NREC`` columns,
    ``REC_*``) per recorded step, with the tyre forces and slips of :func:`derivatives` at that state and its held
    inputs built as ``sim.plant.Plant.record_forces`` builds them (``u_rec``: scratch for those). One compiled call
    per control period instead of one per step and per record. The state evolves exactly as under
    :func:`run_steps`; ``aux`` ends as the last record left it. Returns the number of rows written."""
    n = 0
    for j in range(delta.shape[0]):
        step(x, h, p, cf, cr, u, work, aux, delta[j], t_cmd_rl, t_cmd_rr, brake_fl, brake_fr, brake_rl, brake_rr,
             mu_left, mu_right, grade_rad, wind_mps)
        if (first + j + 1) % every != 0:
            continue
        for i in range(4):
            u_rec[U_FZ + i] = u[U_FZ + i]
        held_inputs(p, u_rec, h[H_DELTA], h[H_T_RL], h[H_T_RR], brake_fl, brake_fr, brake_rl, brake_rr, mu_left,
                    mu_right, grade_rad, wind_mps)
        derivatives(x, p, cf, cr, u_rec, work[0:NX], aux, True)
        row = rec[n]
        row[REC_T] = h[H_T]
        row[REC_DELTA] = h[H_DELTA]
        row[REC_VX] = x[VX]
        row[REC_VY] = x[VY]
        row[REC_R] = x[R]
        row[REC_X] = x[X]
        row[REC_Y] = x[Y]
        row[REC_PSI] = x[PSI]
        row[REC_AX] = h[H_AX]
        row[REC_AY] = h[H_AY]
        row[REC_T_RL] = h[H_T_RL]
        row[REC_T_RR] = h[H_T_RR]
        row[REC_MZ_REAR] = aux[A_MZ_REAR]
        for i in range(4):
            row[REC_FZ + i] = u[U_FZ + i]
            row[REC_FX + i] = aux[A_FX + i]
            row[REC_FY + i] = aux[A_FY + i]
            row[REC_ALPHA + i] = aux[A_ALPHA + i]
            row[REC_OMEGA + i] = x[OMEGA + i]
            row[REC_KAPPA + i] = aux[A_KAPPA + i]
        n += 1
    return n
