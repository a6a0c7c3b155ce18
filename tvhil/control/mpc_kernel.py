"""The MPC's per-cycle numbers compiled with numba: the horizon's predictions and targets and the QP's q, l, u.
Design notes: docs/design/control.md."""

from __future__ import annotations

import math
import numpy as np
from numpy.typing import NDArray

from tvhil.control.jit import jit

Array = NDArray[np.float64]


@jit
def _min(a: float, b: float) -> float:
    """``np.minimum`` of two floats: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a < b else b


@jit
def _max(a: float, b: float) -> float:
    """``np.maximum`` of two floats: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a > b else b


@jit
def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` of a float (NaN stays NaN)."""
    return _min(_max(x, lo), hi)


@jit
def horizon_targets(
    ad: Array, bd: Array, ed: Array, w: Array, vx: float, delta: float, rate: float, ramp: Array, lim: float,
    d_sat: float, y0: float, g: float, rmax: float, beta_add: float,
    filt_lower: Array, filt_delta: Array, filt_rate: Array, filt_y0: Array,
    dp: Array, delta_out: Array, r_ref: Array, beta_max: Array, vy_ss: Array, mz_ss: Array,
) -> None:
    """The steering, references and targets over the horizon, in place (see :mod:`tvhil.control.mpc`).

    ``dp`` (N + 1) = predicted road-wheel angle ``delta + rate ramp_k`` (rad), clipped to the lock ``lim`` when the
    extrapolation reaches it; ``delta_out`` (N) the angle in the dynamics, clipped to ``+-d_sat`` (where the
    reference saturates); ``r_ref`` (N) = ``g`` times the steering filter's response (from its output ``y0``),
    within ``+-rmax`` (rad/s); ``vy_ss`` / ``mz_ss`` (N) the equilibrium of ``x = Ad x + Bd M + Ed delta + w`` with
    r = r_ref (m/s, N m); ``beta_max`` (N) = |atan(vy_ss without w / vx)| + ``beta_add`` (rad).
    """
    n_h = len(r_ref)
    for k in range(n_h + 1):
        dp[k] = ramp[k] * rate + delta
    clipped = rate != 0.0 and abs(dp[n_h]) > lim
    if clipped:
        for k in range(n_h + 1):
            dp[k] = _clip(dp[k], -lim, lim)
    for k in range(n_h):
        delta_out[k] = _clip(dp[k], -d_sat, d_sat)
    for k in range(n_h):
        if clipped:
            acc = 0.0
            for j in range(n_h + 1):
                acc += filt_lower[k, j] * dp[j]
            y = acc
        else:
            y = filt_delta[k] * delta
            if rate != 0.0:
                y += filt_rate[k] * rate
        y += filt_y0[k] * y0
        r_ref[k] = _clip(y * g, -rmax, rmax)
    a00, a01, a10, a11 = ad[0, 0], ad[0, 1], ad[1, 0], ad[1, 1]
    b0, b1 = bd[0], bd[1]
    det = -(1.0 - a00) * b1 - b0 * a10
    c_vy0, c_vy1 = -b1 / det, b0 / det
    c_mz0, c_mz1 = a10 / det, (1.0 - a00) / det
    for k in range(n_h):
        rhs0 = delta_out[k] * ed[0] + r_ref[k] * a01
        rhs1 = delta_out[k] * ed[1] - r_ref[k] * (1.0 - a11)
        beta_max[k] = abs(math.atan2(rhs0 * c_vy0 + rhs1 * c_vy1, vx)) + beta_add
        rhs0 += w[0]
        rhs1 += w[1]
        vy_ss[k] = rhs0 * c_vy0 + rhs1 * c_vy1
        mz_ss[k] = rhs1 * c_mz1 + rhs0 * c_mz0


@jit
def torque_boxes(t_last: Array, reach: Array, static_lo: Array, static_hi: Array, t_min: Array, t_max: Array,
                 box_lo: Array, box_hi: Array) -> None:
    """Per step and wheel (N x 2) torque box, N m, in place: step 0 = this cycle's box (``t_min``/``t_max``);
    steps k >= 1 the static box widened only where the rate limit cannot reach it from ``t_last`` in k + 1 steps
    (``reach``), so the rate rows keep the problem feasible."""
    for i in range(2):
        for k in range(len(reach)):
            box_lo[k, i] = _min(static_lo[i], t_last[i] + reach[k])
            box_hi[k, i] = _max(static_hi[i], t_last[i] - reach[k])
        box_lo[0, i] = t_min[i]
        box_hi[0, i] = t_max[i]


@jit
def qp_vectors(
    q: Array, lo: Array, up: Array, iu: int, ix: int, is_: int, r_dyn: int, r_box: int, r_bhi: int, r_blo: int,
    s_vy: float, s_r: float, ts: float, k_mz: float, k_vy: float, k_r: float, a_ts: float, a_du: float, l1: float,
    ad: Array, ed: Array, pf: Array, w: Array, x0: Array, vx: float, tsum: float, t_last: Array, delta: Array,
    r_ref: Array, vy_ss: Array, mz_ss: Array, beta_max: Array, box_lo: Array, box_hi: Array,
) -> None:
    """The per-cycle parts of the QP's ``q``, ``l``, ``u`` in place (layout and equations:
    :mod:`tvhil.control.mpc_qp`; offsets ``iu`` .. ``r_blo`` are its variable and row offsets)."""
    n_h = len(delta)
    # q. Inputs: a_mz (u_RR - u_RL - M_ss/(c T_s))^2 + a_ts (u_RL + u_RR - T_sum/T_s)^2 + du from T_last
    q_ts = 2.0 * a_ts * tsum / ts
    for k in range(n_h):
        qmz = mz_ss[k] * k_mz
        q[iu + 2 * k] = qmz - q_ts
        q[iu + 2 * k + 1] = -qmz - q_ts
    q[iu] -= 2.0 * a_du * t_last[0] / ts
    q[iu + 1] -= 2.0 * a_du * t_last[1] / ts
    # states: stage (x - x_ss)' Q (x - x_ss) -> -2 Q x_ss (scaled); terminal: -2 P_f x_ss
    for k in range(n_h - 1):
        q[ix + 2 * k] = vy_ss[k] * k_vy
        q[ix + 2 * k + 1] = r_ref[k] * k_r
    vt, rt = vy_ss[n_h - 1], r_ref[n_h - 1]
    q[ix + 2 * n_h - 2] = -2.0 * (pf[0, 0] * vt + pf[0, 1] * rt) * s_vy
    q[ix + 2 * n_h - 1] = -2.0 * (pf[1, 0] * vt + pf[1, 1] * rt) * s_r
    q_s = l1 * s_vy / vx
    for k in range(n_h):
        q[is_ + k] = q_s
    # l, u. Dynamics: x_1 - Bd M_0 = Ad x0 + Ed delta_0 + w; x_{k+1} - Ad x_k - Bd M_k = Ed delta_k + w
    e0, e1 = ed[0] / s_vy, ed[1] / s_r
    w0, w1 = w[0] / s_vy, w[1] / s_r
    for k in range(n_h):
        lo[r_dyn + 2 * k] = delta[k] * e0 + w0
        lo[r_dyn + 2 * k + 1] = delta[k] * e1 + w1
    lo[r_dyn] += (ad[0, 0] * x0[0] + ad[0, 1] * x0[1]) / s_vy
    lo[r_dyn + 1] += (ad[1, 0] * x0[0] + ad[1, 1] * x0[1]) / s_r
    for i in range(r_dyn, r_dyn + 2 * n_h):
        up[i] = lo[i]
    inv_ts = 1.0 / ts
    for k in range(n_h):
        for j in range(2):
            lo[r_box + 2 * k + j] = box_lo[k, j] * inv_ts
            up[r_box + 2 * k + j] = box_hi[k, j] * inv_ts
    # sideslip rows: |vy_k| <= vx tan(beta_max,k) + sigma_k
    v_s = vx / s_vy
    for k in range(n_h):
        b = math.tan(beta_max[k]) * v_s
        up[r_bhi + k] = b
        lo[r_blo + k] = -b


@jit
def cold_start(ad: Array, bd: Array, ed: Array, w: Array, x0: Array, t_last: Array, delta: Array, ts: float, c: float,
               s_vy: float, s_r: float, iu: int, ix: int, is_: int, out: Array) -> None:
    """The MPC's cold start into ``out`` (scaled z, layout of :mod:`tvhil.control.mpc_qp`): the last command held
    over the horizon, the states simulated with it from ``x0``, zero slack."""
    n_h = len(delta)
    for k in range(n_h):
        out[iu + 2 * k] = t_last[0] / ts
        out[iu + 2 * k + 1] = t_last[1] / ts
    mz = c * (t_last[1] - t_last[0])
    v, r = x0[0], x0[1]
    for k in range(n_h):
        v, r = (ad[0, 0] * v + ad[0, 1] * r + bd[0] * mz + ed[0] * delta[k] + w[0],
                ad[1, 0] * v + ad[1, 1] * r + bd[1] * mz + ed[1] * delta[k] + w[1])
        out[ix + 2 * k] = v / s_vy
        out[ix + 2 * k + 1] = r / s_r
    for k in range(n_h):
        out[is_ + k] = 0.0


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the kernels by running each once on dummy data of the types the
    MPC passes (float64 arrays, floats, ints): the MPC's constructor calls it, so no control cycle compiles."""
    n = 2
    v1, v2, v3 = np.zeros(n), np.zeros(n + 1), np.zeros(2)
    m22, mn2 = 0.5 * np.eye(2), np.zeros((n, 2))   # a stable model: no division by zero
    bd = np.ones(2)
    horizon_targets(m22, bd, v3, v3, 1.0, 0.0, 0.0, v2, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0, np.zeros((n, n + 1)), v1, v1,
                    v1, np.zeros(n + 1), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n))
    torque_boxes(v3, v1, v3, v3, v3, v3, np.zeros((n, 2)), np.zeros((n, 2)))
    qp_vectors(np.zeros(5 * n), np.zeros(10 * n), np.zeros(10 * n), 0, 2 * n, 4 * n, 0, 2 * n, 7 * n - 2, 8 * n - 2,
               1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, m22, v3, m22, v3, v3, 1.0, 0.0, v3, v1, v1, v1, v1, v1,
               mn2, mn2)
    cold_start(m22, bd, v3, v3, v3, v3, v1, 1.0, 1.0, 1.0, 1.0, 0, 2 * n, 4 * n, np.zeros(5 * n))
