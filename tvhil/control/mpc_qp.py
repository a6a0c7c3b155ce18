"""The MPC's quadratic program: a fixed sparsity pattern built once, values filled in place every cycle.
Design notes: docs/design/control.md (decision vector, cost, constraints, scaling)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from tvhil.control.mpc_kernel import cold_start, qp_vectors

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: state scales (m/s, rad/s): z holds vy / S_VY and r / S_R
S_VY = 1.0
S_R = 0.1


@dataclass(frozen=True)
class MpcWeights:
    """Bryson scales of the MPC cost: the error that costs as much as 1.

    Attributes:
        vy_err_mps: lateral velocity error vs the steady state of the reference, m/s.
        r_err_rps: yaw-rate error, rad/s.
        mz_scale_nm: yaw moment beyond the (disturbance-corrected) steady-state moment, N m.
        tsum_err_nm: total torque error T_RL + T_RR - T_sum, N m.
        du_err_nm: per-wheel torque change from one step to the next, N m.
        beta_slack_rad: sideslip beyond beta_max (quadratic part), rad.
        beta_l1_per_rad: linear (exact-penalty) part of the slack cost, per rad of excess sideslip.
    """

    vy_err_mps: float
    r_err_rps: float
    mz_scale_nm: float
    tsum_err_nm: float
    du_err_nm: float
    beta_slack_rad: float
    beta_l1_per_rad: float

    def q_matrix(self) -> Array:
        """Stage state weight Q = diag(1/e_vy^2, 1/e_r^2), physical units."""
        return np.diag([self.vy_err_mps**-2, self.r_err_rps**-2])

    def r_matrix(self) -> Array:
        """Weight of the moment beyond the steady state, R = 1/e_mz^2, (N m)^-2 (1 x 1)."""
        return np.array([[self.mz_scale_nm**-2]])


@dataclass
class MpcStageData:
    """One cycle's numbers for :meth:`MpcQp.fill`, physical units; arrays are preallocated and filled in place.

    Attributes:
        ad, bd, ed: the discrete model (2 x 2, 2, 2) at the current vx.
        pf: terminal weight P_f (2 x 2, physical units: [vy m/s, r rad/s]).
        vx_mps: speed (constant over the horizon), m/s.
        x0: measured/estimated state [vy m/s, r rad/s] now.
        w: additive disturbance per step [m/s, rad/s] (constant over the horizon).
        delta: road-wheel angle over step k (N), rad.
        r_ref: yaw-rate reference at the end of step k, i.e. for x_{k+1} (N), rad/s.
        vy_ss: lateral velocity target for x_{k+1} (N), m/s.
        mz_ss: steady-state moment target for step k (N), N m.
        beta_max: sideslip bound for x_{k+1} (N), rad.
        tsum_nm: the driver's T_sum (constant over the horizon), N m.
        t_last: last command [T_RL, T_RR], N m.
        box_lo, box_hi: per step per wheel (N x 2) torque box, N m (step 0 includes the rate limit).
        rate_step_nm: rate limit per step, N m.
        mz_max_nm: |M_z| bound, N m.
    """

    ad: Array
    bd: Array
    ed: Array
    pf: Array
    vx_mps: float
    x0: Array
    w: Array
    delta: Array
    r_ref: Array
    vy_ss: Array
    mz_ss: Array
    beta_max: Array
    tsum_nm: float
    t_last: Array
    box_lo: Array
    box_hi: Array
    rate_step_nm: float
    mz_max_nm: float

    @classmethod
    def zeros(cls, horizon: int) -> "MpcStageData":
        """All zeros (identity model) for a horizon of ``horizon`` steps."""
        n = horizon
        return cls(
            ad=np.eye(2), bd=np.zeros(2), ed=np.zeros(2), pf=np.eye(2), vx_mps=1.0, x0=np.zeros(2), w=np.zeros(2),
            delta=np.zeros(n), r_ref=np.zeros(n), vy_ss=np.zeros(n), mz_ss=np.zeros(n), beta_max=np.full(n, 0.05),
            tsum_nm=0.0, t_last=np.zeros(2), box_lo=np.full((n, 2), -1.0), box_hi=np.full((n, 2), 1.0),
            rate_step_nm=1.0, mz_max_nm=1.0,
        )


class _Pattern:
    """Builds a CSC pattern from (row, col) entries and maps each entry to its position in the data array."""

    def __init__(self, n_rows: int, n_cols: int) -> None:
        self.n_rows = n_rows
        self.n_cols = n_cols
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.init: list[float] = []

    def add(self, row: int, col: int, value: float = 0.0) -> int:
        """Register entry (row, col) with a fixed initial value; returns its entry id."""
        self.rows.append(row)
        self.cols.append(col)
        self.init.append(value)
        return len(self.rows) - 1

    def build(self) -> tuple[Array, IntArray, IntArray, IntArray]:
        """(data, indices, indptr, position of entry id in data)."""
        rows = np.asarray(self.rows, dtype=np.int64)
        cols = np.asarray(self.cols, dtype=np.int64)
        order = np.lexsort((rows, cols))
        key = cols[order] * self.n_rows + rows[order]
        if np.any(np.diff(key) == 0):
            raise ValueError("duplicate entry in the QP pattern")
        pos = np.empty(len(rows), dtype=np.int64)
        pos[order] = np.arange(len(rows), dtype=np.int64)
        data = np.asarray(self.init, dtype=np.float64)[order]
        indptr = np.zeros(self.n_cols + 1, dtype=np.int64)
        np.add.at(indptr, cols + 1, 1)
        return data, rows[order], np.cumsum(indptr), pos


class MpcQp:
    """Pattern, index maps and in-place filling of the MPC QP (see the design notes).

    Args:
        horizon: N, steps.
        dt_s: step length, s (only used for documentation of the horizon and by callers).
        torque_scale_nm: T_s, N m.
        c_nm_per_nm: c = t_r / (2 r_e): N m of yaw moment per N m of wheel-torque difference T_RR - T_RL (-).
        weights: cost scales.

    After :meth:`fill`, ``q``, ``l``, ``u``, ``px``, ``ax`` hold the problem (OSQP form 0.5 z'Pz + q'z,
    l <= A z <= u; P upper triangle). Index attributes (``iu``, ``ix``, ``is_``, row offsets) describe the layout.
    """

    def __init__(self, horizon: int, dt_s: float, torque_scale_nm: float, c_nm_per_nm: float, weights: MpcWeights) -> None:
        if horizon < 1:
            raise ValueError(f"MPC horizon must be >= 1, got {horizon}")
        n_h = horizon
        self.horizon = n_h
        self.dt_s = dt_s
        self.ts = torque_scale_nm
        self.c = c_nm_per_nm
        self.weights = weights
        # ---- variable layout
        self.iu = 0
        self.ix = 2 * n_h
        self.is_ = 4 * n_h
        self.n = 5 * n_h
        # ---- row layout
        self.r_dyn = 0
        self.r_box = 2 * n_h
        self.r_rate = 4 * n_h
        self.r_mz = 6 * n_h - 2
        self.r_bhi = 7 * n_h - 2
        self.r_blo = 8 * n_h - 2
        self.r_spos = 9 * n_h - 2
        self.m = 10 * n_h - 2
        self._build_a()
        self._build_p()
        self.q = np.zeros(self.n)
        self.l = np.zeros(self.m)
        self.u = np.zeros(self.m)
        self._build_shift()
        # scratch (no allocation in fill beyond numpy's temporaries)
        self._adk = np.zeros((2, 2))

    # ------------------------------------------------------------------ indices
    def u_index(self, k: int, wheel: int) -> int:
        """Position of T_{wheel,k} / T_s in z (wheel 0 = RL, 1 = RR)."""
        return self.iu + 2 * k + wheel

    def x_index(self, k: int, i: int) -> int:
        """Position of state i (0 = vy, 1 = r) of x_k (k = 1..N) in z."""
        return self.ix + 2 * (k - 1) + i

    def s_index(self, k: int) -> int:
        """Position of the slack of x_k (k = 1..N) in z."""
        return self.is_ + k - 1

    # ------------------------------------------------------------------ pattern
    def _build_a(self) -> None:
        n_h = self.horizon
        pat = _Pattern(self.m, self.n)
        sx = np.array([S_VY, S_R])
        ad_ids = np.zeros((n_h, 2, 2), dtype=np.int64)   # step k (k >= 1): coefficient of x_k in row of x_{k+1}
        bd_ids = np.zeros((n_h, 2, 2), dtype=np.int64)   # step k, state row i, wheel j
        for k in range(n_h):
            for i in range(2):
                row = self.r_dyn + 2 * k + i
                pat.add(row, self.x_index(k + 1, i), 1.0)
                if k >= 1:
                    for j in range(2):
                        ad_ids[k, i, j] = pat.add(row, self.x_index(k, j))
                for j in range(2):
                    bd_ids[k, i, j] = pat.add(row, self.u_index(k, j))
        for k in range(n_h):
            for j in range(2):
                pat.add(self.r_box + 2 * k + j, self.u_index(k, j), 1.0)
        for k in range(1, n_h):
            for j in range(2):
                row = self.r_rate + 2 * (k - 1) + j
                pat.add(row, self.u_index(k, j), 1.0)
                pat.add(row, self.u_index(k - 1, j), -1.0)
        for k in range(n_h):
            row = self.r_mz + k
            pat.add(row, self.u_index(k, 0), -1.0)
            pat.add(row, self.u_index(k, 1), 1.0)
        for k in range(1, n_h + 1):
            pat.add(self.r_bhi + k - 1, self.x_index(k, 0), 1.0)
            pat.add(self.r_bhi + k - 1, self.s_index(k), -1.0)
            pat.add(self.r_blo + k - 1, self.x_index(k, 0), 1.0)
            pat.add(self.r_blo + k - 1, self.s_index(k), 1.0)
            pat.add(self.r_spos + k - 1, self.s_index(k), 1.0)
        data, indices, indptr, pos = pat.build()
        self.a_indices = indices
        self.a_indptr = indptr
        self.ax = data
        self._a_ad = pos[ad_ids[1:]]          # (N-1, 2, 2)
        self._a_bd = pos[bd_ids]              # (N, 2, 2)
        self._sx = sx

    def _build_p(self) -> None:
        n_h = self.horizon
        pat = _Pattern(self.n, self.n)
        uu = np.zeros((n_h, 3), dtype=np.int64)       # (RL,RL), (RL,RR), (RR,RR) of step k
        du = np.zeros((max(n_h - 1, 0), 2), dtype=np.int64)  # (u_{k-1,j}, u_{k,j})
        xx = np.zeros((n_h, 3), dtype=np.int64)       # (vy,vy), (vy,r), (r,r) of x_k
        ss = np.zeros(n_h, dtype=np.int64)
        for k in range(n_h):
            a, b = self.u_index(k, 0), self.u_index(k, 1)
            uu[k] = (pat.add(a, a), pat.add(a, b), pat.add(b, b))
            if k >= 1:
                for j in range(2):
                    du[k - 1, j] = pat.add(self.u_index(k - 1, j), self.u_index(k, j))
        for k in range(1, n_h + 1):
            a, b = self.x_index(k, 0), self.x_index(k, 1)
            xx[k - 1] = (pat.add(a, a), pat.add(a, b), pat.add(b, b))
            ss[k - 1] = pat.add(self.s_index(k), self.s_index(k))
        data, indices, indptr, pos = pat.build()
        self.p_indices = indices
        self.p_indptr = indptr
        self.px = data
        self._p_uu = pos[uu]
        self._p_du = pos[du]
        self._p_xx = pos[xx]
        self._p_ss = pos[ss]
        self._fill_constant_p()

    def _fill_constant_p(self) -> None:
        """The parts of P that do not depend on the cycle's data: input weights and the stage state weights."""
        w = self.weights
        n_h = self.horizon
        ts, c = self.ts, self.c
        a_mz = (c * ts / w.mz_scale_nm) ** 2
        a_ts = (ts / w.tsum_err_nm) ** 2
        a_du = (ts / w.du_err_nm) ** 2
        px = self.px
        # 0.5 z'Pz: P = 2 H. Per step: a_mz (u_RR - u_RL)^2 + a_ts (u_RL + u_RR)^2 + du terms
        # u_k appears in the differences k and k+1 (the last input only in its own)
        n_diff = np.full(n_h, 2.0)
        n_diff[-1] = 1.0
        d = 2.0 * (a_mz + a_ts) + 2.0 * a_du * n_diff
        px[self._p_uu[:, 0]] = d
        px[self._p_uu[:, 2]] = d
        px[self._p_uu[:, 1]] = 2.0 * (a_ts - a_mz)
        if n_h > 1:
            px[self._p_du] = -2.0 * a_du
        qd = 2.0 * np.array([(S_VY / w.vy_err_mps) ** 2, 0.0, (S_R / w.r_err_rps) ** 2])
        px[self._p_xx[:-1]] = qd
        self._a_mz, self._a_ts, self._a_du = a_mz, a_ts, a_du
        # q coefficients per unit of the targets (see fill_vectors)
        self._k_mz = 2.0 * a_mz / (c * ts)                       # per N m of M_ss, on u_RL (minus on u_RR)
        self._k_vy = -2.0 * (S_VY / w.vy_err_mps) ** 2 / S_VY    # per m/s of vy_ss
        self._k_r = -2.0 * (S_R / w.r_err_rps) ** 2 / S_R        # per rad/s of r_ref

    def _build_shift(self) -> None:
        """Index maps for the warm start: every per-step block moves one step earlier, the last step repeats."""
        n_h = self.horizon

        def shifted(start: int, count: int, width: int) -> list[int]:
            out: list[int] = []
            for k in range(count):
                src = min(k + 1, count - 1)
                out.extend(range(start + width * src, start + width * src + width))
            return out

        xs = shifted(self.iu, n_h, 2) + shifted(self.ix, n_h, 2) + shifted(self.is_, n_h, 1)
        ys = (shifted(self.r_dyn, n_h, 2) + shifted(self.r_box, n_h, 2) + shifted(self.r_rate, n_h - 1, 2)
              + shifted(self.r_mz, n_h, 1) + shifted(self.r_bhi, n_h, 1) + shifted(self.r_blo, n_h, 1)
              + shifted(self.r_spos, n_h, 1))
        self.shift_x = np.asarray(xs, dtype=np.int64)
        self.shift_y = np.asarray(ys, dtype=np.int64)
        assert len(self.shift_x) == self.n and len(self.shift_y) == self.m

    # ------------------------------------------------------------------ per cycle
    def fill(self, d: MpcStageData) -> None:
        """Write ``q``, ``l``, ``u``, ``px``, ``ax`` in place from ``d`` (physical units): everything."""
        self.fill_matrices(d)
        self.fill_constant_bounds(d)
        self.fill_vectors(d)

    def fill_constant_bounds(self, d: MpcStageData) -> None:
        """The bounds that do not change from cycle to cycle: rate, |M_z|, the open sides of the sideslip rows and
        the slack's sign (from ``d.rate_step_nm`` and ``d.mz_max_nm``)."""
        lo, up = self.l, self.u
        rs = d.rate_step_nm / self.ts
        lo[self.r_rate : self.r_mz] = -rs
        up[self.r_rate : self.r_mz] = rs
        mm = d.mz_max_nm / (self.c * self.ts)
        lo[self.r_mz : self.r_bhi] = -mm
        up[self.r_mz : self.r_bhi] = mm
        lo[self.r_bhi : self.r_blo] = -np.inf
        up[self.r_blo : self.r_spos] = np.inf
        lo[self.r_spos :] = 0.0
        up[self.r_spos :] = np.inf

    def fill_matrices(self, d: MpcStageData) -> None:
        """Write the values of A (Ad, Bd) and P (P_f, slack weight at ``d.vx_mps``) in place."""
        w = self.weights
        ts, c = self.ts, self.c
        # ---- A: -S^-1 Ad S (k >= 1), -S^-1 Bd c T_s [-1, +1]
        adk = self._adk
        adk[0, 0] = -d.ad[0, 0]
        adk[0, 1] = -d.ad[0, 1] * S_R / S_VY
        adk[1, 0] = -d.ad[1, 0] * S_VY / S_R
        adk[1, 1] = -d.ad[1, 1]
        ax = self.ax
        ax[self._a_ad] = adk
        b0 = d.bd[0] * c * ts / S_VY
        b1 = d.bd[1] * c * ts / S_R
        ax[self._a_bd[:, 0, 0]] = b0
        ax[self._a_bd[:, 0, 1]] = -b0
        ax[self._a_bd[:, 1, 0]] = b1
        ax[self._a_bd[:, 1, 1]] = -b1
        # ---- P: terminal P_f (scaled), slack weight
        px = self.px
        pf = d.pf
        px[self._p_xx[-1, 0]] = 2.0 * pf[0, 0] * S_VY * S_VY
        px[self._p_xx[-1, 1]] = 2.0 * pf[0, 1] * S_VY * S_R
        px[self._p_xx[-1, 2]] = 2.0 * pf[1, 1] * S_R * S_R
        vx = d.vx_mps
        a_s = (S_VY / (vx * w.beta_slack_rad)) ** 2
        px[self._p_ss] = 2.0 * a_s

    def fill_vectors(self, d: MpcStageData) -> None:
        """Write the per-cycle parts of ``q``, ``l``, ``u`` in place from ``d`` (the model in ``d`` must be the one
        of the matrices; the constant bounds are written by :meth:`fill_constant_bounds`). Compiled
        (:func:`tvhil.control.mpc_kernel.qp_vectors`), no allocation: it writes into the problem's own arrays."""
        qp_vectors(self.q, self.l, self.u, self.iu, self.ix, self.is_, self.r_dyn, self.r_box, self.r_bhi,
                   self.r_blo, S_VY, S_R, self.ts, self._k_mz, self._k_vy, self._k_r, self._a_ts, self._a_du,
                   self.weights.beta_l1_per_rad, d.ad, d.ed, d.pf, d.w, d.x0, d.vx_mps, d.tsum_nm, d.t_last,
                   d.delta, d.r_ref, d.vy_ss, d.mz_ss, d.beta_max, d.box_lo, d.box_hi)

    # ------------------------------------------------------------------ reading a solution
    def torques_nm(self, z: Array) -> Array:
        """(N, 2) wheel torques [T_RL, T_RR] of a solution z, N m (a new array)."""
        t: Array = z[self.iu : self.ix].reshape(self.horizon, 2) * self.ts
        return t

    def states(self, z: Array) -> Array:
        """(N, 2) predicted states [vy m/s, r rad/s] x_1..x_N of a solution z (a new array)."""
        x: Array = z[self.ix : self.is_].reshape(self.horizon, 2) * self._sx
        return x

    def slack_mps(self, z: Array) -> Array:
        """(N,) sideslip slack sigma_1..sigma_N of a solution z, m/s (a new array)."""
        s: Array = z[self.is_ :] * S_VY
        return s

    def initial_guess(self, d: MpcStageData, out: Array) -> Array:
        """A feasible-ish cold start: the last command held, the states simulated with it, zero slack (compiled:
        :func:`tvhil.control.mpc_kernel.cold_start`)."""
        cold_start(d.ad, d.bd, d.ed, d.w, d.x0, d.t_last, d.delta, self.ts, self.c, S_VY, S_R, self.iu, self.ix,
                   self.is_, out)
        return out

    # ------------------------------------------------------------------ dense form (tests, reference solvers)
    def dense(self) -> tuple[Array, Array, Array, Array, Array]:
        """(P full symmetric, q, A, l, u) of the current values as dense arrays (copies)."""
        n, m = self.n, self.m
        p_up = np.zeros((n, n))
        cols = np.repeat(np.arange(n), np.diff(self.p_indptr))
        p_up[self.p_indices, cols] = self.px
        p_full = p_up + np.triu(p_up, 1).T
        a = np.zeros((m, n))
        cols_a = np.repeat(np.arange(n), np.diff(self.a_indptr))
        a[self.a_indices, cols_a] = self.ax
        return p_full, self.q.copy(), a, self.l.copy(), self.u.copy()

    def cost_physical(self, z: Array, d: MpcStageData) -> float:
        """The cost of the design notes evaluated term by term in physical units at ``z`` (equals
        0.5 z'Pz + q'z up to a constant; tests use the difference of two points)."""
        w = self.weights
        t = self.torques_nm(z)
        x = self.states(z)
        sig = self.slack_mps(z)
        e_vy = x[:-1, 0] - d.vy_ss[:-1]
        e_r = x[:-1, 1] - d.r_ref[:-1]
        j = float(np.sum(e_vy**2) / w.vy_err_mps**2 + np.sum(e_r**2) / w.r_err_rps**2)
        e_n = x[-1] - np.array([d.vy_ss[-1], d.r_ref[-1]])
        j += float(e_n @ d.pf @ e_n)
        mz = self.c * (t[:, 1] - t[:, 0])
        j += float(np.sum((mz - d.mz_ss) ** 2) / w.mz_scale_nm**2)
        j += float(np.sum((t[:, 0] + t[:, 1] - d.tsum_nm) ** 2) / w.tsum_err_nm**2)
        prev = np.vstack([d.t_last.reshape(1, 2), t[:-1]])
        j += float(np.sum((t - prev) ** 2) / w.du_err_nm**2)
        j += float(np.sum((sig / d.vx_mps) ** 2) / w.beta_slack_rad**2 + w.beta_l1_per_rad * np.sum(sig) / d.vx_mps)
        return j
