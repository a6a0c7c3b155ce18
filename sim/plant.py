"""The 3-DOF nonlinear rear-wheel-drive plant (NOTES.md items 1-9 with the errata corrected), fixed-step RK4.

State: vx, vy (body frame, m/s), r (rad/s), planar pose X, Y (m), psi (rad), and the two applied rear motor
torques (N m). Inputs per step: road-wheel steer angle delta (rad), rear torque commands (N m), and the environment
(mu, grade, head wind). See ``sim/MODEL.md`` for the equations and every deviation from the design document.

Performance: plain floats and ``math`` (no numpy per step); about 4 force evaluations per 1 ms step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim.motor import MotorModel
from tvhil.params import VehicleParams

#: floor of |v_x'| in the slip-angle denominator (low-speed treatment, NOTES.md erratum 7), m/s
V_SLIP_MIN_MPS = 1.0
#: speed scale of the rolling-resistance fade-in at standstill (F_roll = f Fz tanh(vx / V_ROLL)), m/s
V_ROLL_FADE_MPS = 0.1


def _tyre(vxw: float, vyw: float, c: float, fxw: float, cap: float) -> tuple[float, float, float]:
    """One tyre in its wheel frame: slip angle atan(v_y'/max(|v_x'|, V_SLIP_MIN)), linear lateral force
    -C alpha, longitudinal force ``fxw``, and the friction ellipse |(F_x, F_y)| <= cap = mu F_z (vector scaled,
    direction kept). Returns (F_x', F_y', alpha)."""
    den = vxw if vxw > 0.0 else -vxw
    if den < V_SLIP_MIN_MPS:
        den = V_SLIP_MIN_MPS
    alpha = math.atan(vyw / den)
    fyw = -c * alpha
    n2 = fxw * fxw + fyw * fyw
    if n2 > cap * cap:
        s = cap / math.sqrt(n2)
        return fxw * s, fyw * s, alpha
    return fxw, fyw, alpha


@dataclass
class Environment:
    """Road and air at one instant: friction coefficient, grade (rad, positive uphill), head wind (m/s)."""

    mu: float = 1.0
    grade_rad: float = 0.0
    wind_mps: float = 0.0


class PlantState:
    """Mutable plant state plus the last step's forces (for logging). SI units; wheel order FL, FR, RL, RR."""

    __slots__ = (
        "t_s", "vx", "vy", "r", "x", "y", "psi", "t_rl_nm", "t_rr_nm", "ax", "ay", "delta",
        "fz", "fx", "fy", "alpha", "mz_rear_nm",
    )

    def __init__(self, vx: float = 0.0) -> None:
        self.t_s = 0.0
        self.vx = vx
        self.vy = 0.0
        self.r = 0.0
        self.x = 0.0
        self.y = 0.0
        self.psi = 0.0
        self.t_rl_nm = 0.0
        self.t_rr_nm = 0.0
        #: CG accelerations used for the load transfer of the next step: a_x = dvx/dt - vy r, a_y = dvy/dt + vx r
        self.ax = 0.0
        self.ay = 0.0
        self.delta = 0.0
        self.fz: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        #: wheel-frame longitudinal and lateral tyre forces after the friction ellipse, N
        self.fx: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.fy: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        #: slip angles, rad
        self.alpha: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        #: yaw moment of the rear longitudinal forces, (t_r/2)(F_xRR - F_xRL), N m
        self.mz_rear_nm = 0.0

    def copy(self) -> "PlantState":
        """An independent copy."""
        new = PlantState()
        for name in PlantState.__slots__:
            setattr(new, name, getattr(self, name))
        return new

    @property
    def beta_rad(self) -> float:
        """Sideslip angle at the CG, atan(vy / vx), rad."""
        return math.atan2(self.vy, max(abs(self.vx), V_SLIP_MIN_MPS))


class Plant:
    """The nonlinear plant for one vehicle at a fixed integration step ``dt_s`` (default 1 ms)."""

    def __init__(self, params: VehicleParams, dt_s: float = 0.001) -> None:
        if not dt_s > 0:
            raise ValueError("dt_s must be > 0")
        self.params = params
        self.dt_s = dt_s
        self.motor = MotorModel(params.motor, dt_s)
        p = params
        self._m = p.mass_kg
        self._iz = p.yaw_inertia_kgm2
        self._lf = p.lf_m
        self._lr = p.lr_m
        self._L = p.wheelbase_m
        self._hw_f = 0.5 * p.track_front_m
        self._hw_r = 0.5 * p.track_rear_m
        self._cw_f = 0.5 * p.c_alpha_front_npr  # per wheel
        self._cw_r = 0.5 * p.c_alpha_rear_npr
        self._re = p.rolling_radius_m
        self._g = p.gravity_mps2
        self._aero_k = 0.5 * p.air_density_kgpm3 * p.drag_coefficient * p.frontal_area_m2
        self._f = p.rolling_resistance_coeff
        self._h = p.cg_height_m
        self._ha = p.aero_height_m
        self._const = (
            self._lf, self._lr, self._hw_f, self._hw_r, self._cw_f, self._cw_r, self._m, self._iz, self._aero_k,
        )
        L = self._L
        self._load_const = (self._h * self._m, self._ha, L, self._lr / L, 2.0 * self._hw_f, self._lf / L,
                            2.0 * self._hw_r)
        self._grade_terms: tuple[float, float, float, float] = (math.nan, 0.0, 0.0, 0.0)
        self._set_grade(0.0)

    def _set_grade(self, grade_rad: float) -> tuple[float, float, float, float]:
        """(grade, lr m g cos - h m g sin, m g cos, m g sin) as :meth:`normal_loads` and the grade force compute
        them (the same operations in the same order)."""
        m, g, h = self._m, self._g, self._h
        cos_t = math.cos(grade_rad)
        sin_t = math.sin(grade_rad)
        self._grade_terms = (grade_rad, self._lr * m * g * cos_t - h * m * g * sin_t, m * g * cos_t, m * g * sin_t)
        return self._grade_terms

    # ----------------------------------------------------------------------------------------- loads (item 6)
    def aero_drag_n(self, vx: float, wind_mps: float) -> float:
        """F_aero = 0.5 rho C_d A_f (vx + V_wind)^2, signed with the air speed, N."""
        va = vx + wind_mps
        return self._aero_k * va * abs(va)

    def normal_loads(
        self, ax: float, ay: float, vx: float, grade_rad: float, wind_mps: float
    ) -> tuple[float, float, float, float]:
        """Wheel loads F_z (FL, FR, RL, RR), N, from CG accelerations a_x, a_y (m/s^2).

        Axle loads per NOTES.md item 6 (a_x = dvx/dt - vy r, deviation D4); lateral transfer per erratum 3: each
        wheel changes by M_x,axle / t (left-right difference 2 M_x/t); rear loads start from F_zr/2 (erratum 2).
        A wheel's load never goes below zero (wheel lift).
        """
        m, g, h, L = self._m, self._g, self._h, self._L
        cos_t = math.cos(grade_rad)
        sin_t = math.sin(grade_rad)
        f_aero = self.aero_drag_n(vx, wind_mps)
        fzf = (self._lr * m * g * cos_t - h * m * g * sin_t - h * m * ax - self._ha * f_aero) / L
        fzr = m * g * cos_t - fzf
        mx = h * m * ay
        d_f = mx * (self._lr / L) / (2.0 * self._hw_f)  # M_xf / t_f
        d_r = mx * (self._lf / L) / (2.0 * self._hw_r)  # M_xr / t_r
        fl = 0.5 * fzf - d_f
        fr = 0.5 * fzf + d_f
        rl = 0.5 * fzr - d_r
        rr = 0.5 * fzr + d_r
        return (fl if fl > 0.0 else 0.0, fr if fr > 0.0 else 0.0, rl if rl > 0.0 else 0.0, rr if rr > 0.0 else 0.0)

    # ------------------------------------------------------------------------------------ forces (items 1-5)
    def tyre_forces(
        self,
        vx: float,
        vy: float,
        r: float,
        delta: float,
        t_rl: float,
        t_rr: float,
        fz: tuple[float, float, float, float],
        mu: float,
    ) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Wheel-frame forces (Fx', Fy'), N, and slip angles, rad, per wheel (FL, FR, RL, RR) after the ellipse."""
        cd = math.cos(delta)
        sd = math.sin(delta)
        hf, hr = self._hw_f, self._hw_r
        vy_f = vy + r * self._lf
        vy_r = vy - r * self._lr
        vx_l = vx - r * hf
        vx_r = vx + r * hf
        tyre = _tyre
        fl = tyre(vx_l * cd + vy_f * sd, -vx_l * sd + vy_f * cd, self._cw_f, 0.0, mu * fz[0])
        fr = tyre(vx_r * cd + vy_f * sd, -vx_r * sd + vy_f * cd, self._cw_f, 0.0, mu * fz[1])
        rl = tyre(vx - r * hr, vy_r, self._cw_r, t_rl / self._re, mu * fz[2])
        rr = tyre(vx + r * hr, vy_r, self._cw_r, t_rr / self._re, mu * fz[3])
        return (fl[0], fr[0], rl[0], rr[0]), (fl[1], fr[1], rl[1], rr[1]), (fl[2], fr[2], rl[2], rr[2])

    def derivatives(
        self,
        vx: float,
        vy: float,
        r: float,
        psi: float,
        delta: float,
        t_rl: float,
        t_rr: float,
        fz: tuple[float, float, float, float],
        env: Environment,
    ) -> tuple[float, float, float, float, float, float]:
        """(dvx, dvy, dr, dX, dY, dpsi) of NOTES.md item 8 (full body-frame sums, errata 5 and 6)."""
        mu = env.mu
        dvx, dvy, dr = self._rhs(vx, vy, r, (
            math.cos(delta), math.sin(delta), t_rl / self._re, t_rr / self._re,
            mu * fz[0], mu * fz[1], mu * fz[2], mu * fz[3], env.wind_mps,
            self._f * (fz[0] + fz[1] + fz[2] + fz[3]), self._m * self._g * math.sin(env.grade_rad),
        ))
        cp = math.cos(psi)
        sp = math.sin(psi)
        return dvx, dvy, dr, vx * cp - vy * sp, vx * sp + vy * cp, r

    def _rhs(
        self, vx: float, vy: float, r: float,
        held: tuple[float, float, float, float, float, float, float, float, float, float, float],
    ) -> tuple[float, float, float]:
        """(dvx, dvy, dr) with everything constant over a step in ``held``: cos/sin of delta, rear drive forces,
        friction caps mu F_z (FL, FR, RL, RR), head wind, rolling-resistance force at full speed, grade force.

        The four tyres are :func:`_tyre` written out in place (the same expressions in the same order, so the same
        floats): four calls per evaluation and four evaluations per step made the calls a third of a step's time.
        """
        cd, sd, fx_rl, fx_rr, cap_fl, cap_fr, cap_rl, cap_rr, wind, roll_n, grade_n = held
        lf, lr, hf, hr, cwf, cwr, m, iz, aero_k = self._const
        atan = math.atan
        vy_f = vy + r * lf
        vy_r = vy - r * lr
        vx_l = vx - r * hf
        vx_r = vx + r * hf
        # front left: _tyre(vx_l cd + vy_f sd, -vx_l sd + vy_f cd, cwf, 0.0, cap_fl)
        vxw = vx_l * cd + vy_f * sd
        den = vxw if vxw > 0.0 else -vxw
        if den < V_SLIP_MIN_MPS:
            den = V_SLIP_MIN_MPS
        fya = -cwf * atan((-vx_l * sd + vy_f * cd) / den)
        fxa = 0.0
        n2 = fxa * fxa + fya * fya
        if n2 > cap_fl * cap_fl:
            s = cap_fl / math.sqrt(n2)
            fxa, fya = fxa * s, fya * s
        # front right
        vxw = vx_r * cd + vy_f * sd
        den = vxw if vxw > 0.0 else -vxw
        if den < V_SLIP_MIN_MPS:
            den = V_SLIP_MIN_MPS
        fyb = -cwf * atan((-vx_r * sd + vy_f * cd) / den)
        fxb = 0.0
        n2 = fxb * fxb + fyb * fyb
        if n2 > cap_fr * cap_fr:
            s = cap_fr / math.sqrt(n2)
            fxb, fyb = fxb * s, fyb * s
        # rear left: _tyre(vx - r hr, vy_r, cwr, fx_rl, cap_rl)
        vxw = vx - r * hr
        den = vxw if vxw > 0.0 else -vxw
        if den < V_SLIP_MIN_MPS:
            den = V_SLIP_MIN_MPS
        fyc = -cwr * atan(vy_r / den)
        fxc = fx_rl
        n2 = fxc * fxc + fyc * fyc
        if n2 > cap_rl * cap_rl:
            s = cap_rl / math.sqrt(n2)
            fxc, fyc = fxc * s, fyc * s
        # rear right
        vxw = vx + r * hr
        den = vxw if vxw > 0.0 else -vxw
        if den < V_SLIP_MIN_MPS:
            den = V_SLIP_MIN_MPS
        fyd = -cwr * atan(vy_r / den)
        fxd = fx_rr
        n2 = fxd * fxd + fyd * fyd
        if n2 > cap_rr * cap_rr:
            s = cap_rr / math.sqrt(n2)
            fxd, fyd = fxd * s, fyd * s
        # front wheels rotated into the body frame
        fx_fl = fxa * cd - fya * sd
        fy_fl = fxa * sd + fya * cd
        fx_fr = fxb * cd - fyb * sd
        fy_fr = fxb * sd + fyb * cd
        mz = lf * (fy_fl + fy_fr) - lr * (fyc + fyd) - hf * (fx_fl - fx_fr) - hr * (fxc - fxd)
        va = vx + wind
        roll = roll_n if vx > 2.0 else roll_n * math.tanh(vx / V_ROLL_FADE_MPS)  # tanh(20) == 1.0 in float
        resist = aero_k * va * abs(va) + roll + grade_n
        return (
            (fx_fl + fx_fr + fxc + fxd - resist) / m + vy * r,
            (fy_fl + fy_fr + fyc + fyd) / m - vx * r,
            mz / iz,
        )

    # ------------------------------------------------------------------------------------------- stepping
    def initial_state(self, vx_mps: float, env: Environment | None = None) -> PlantState:
        """Straight-line state at ``vx_mps`` with consistent loads."""
        st = PlantState(vx_mps)
        e = env or Environment(mu=self.params.mu)
        st.fz = self.normal_loads(0.0, 0.0, vx_mps, e.grade_rad, e.wind_mps)
        return st

    def step(self, st: PlantState, delta: float, t_rl_cmd: float, t_rr_cmd: float, env: Environment) -> None:
        """Advance ``st`` by one step ``dt_s``: motors first, then RK4 on the body with the loads held.

        The loads over the step come from the CG accelerations of the previous step (the algebraic loop of item 8
        resolved by a one-step lag, see MODEL.md); the motor torques and delta are held over the step (ZOH).
        """
        dt = self.dt_s
        re = self._re
        hr = self._hw_r
        # wheel rotational speeds of the rear wheels (free-rolling: no wheel-spin degree of freedom)
        om_rl = (st.vx - st.r * hr) / re
        om_rr = (st.vx + st.r * hr) / re
        motor = self.motor.update
        t_rl = motor(st.t_rl_nm, t_rl_cmd, om_rl)
        t_rr = motor(st.t_rr_nm, t_rr_cmd, om_rr)
        vx, vy, r, x, y, psi = st.vx, st.vy, st.r, st.x, st.y, st.psi
        # wheel loads: normal_loads(st.ax, st.ay, vx, grade, wind) written out, the same floats: its products
        # evaluate left to right, so the leading constant factors and the grade terms are taken from
        # _grade_terms (recomputed when the grade changes) without changing a bit
        grade = env.grade_rad
        wind = env.wind_mps
        gt = self._grade_terms
        if gt[0] != grade or gt[0] != gt[0]:
            gt = self._set_grade(grade)
        _, static_f, mg_cos, grade_n = gt
        hm, ha, L, lr_l, two_hf, lf_l, two_hr = self._load_const
        va = vx + wind
        f_aero = self._aero_k * va * abs(va)
        fzf = (static_f - hm * st.ax - ha * f_aero) / L
        fzr = mg_cos - fzf
        mx = hm * st.ay
        d_f = mx * lr_l / two_hf
        d_r = mx * lf_l / two_hr
        fl = 0.5 * fzf - d_f
        fr = 0.5 * fzf + d_f
        rl = 0.5 * fzr - d_r
        rr = 0.5 * fzr + d_r
        fz = (fl if fl > 0.0 else 0.0, fr if fr > 0.0 else 0.0, rl if rl > 0.0 else 0.0, rr if rr > 0.0 else 0.0)
        mu = env.mu
        held = (
            math.cos(delta), math.sin(delta), t_rl / re, t_rr / re, mu * fz[0], mu * fz[1], mu * fz[2], mu * fz[3],
            wind, self._f * (fz[0] + fz[1] + fz[2] + fz[3]), grade_n,
        )
        d = self._rhs
        k1 = d(vx, vy, r, held)
        h2 = 0.5 * dt
        k2 = d(vx + h2 * k1[0], vy + h2 * k1[1], r + h2 * k1[2], held)
        k3 = d(vx + h2 * k2[0], vy + h2 * k2[1], r + h2 * k2[2], held)
        k4 = d(vx + dt * k3[0], vy + dt * k3[1], r + dt * k3[2], held)
        dvx = (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]) / 6.0
        dvy = (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]) / 6.0
        vx1 = vx + dt * dvx
        vy1 = vy + dt * dvy
        r1 = r + dt * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]) / 6.0
        # pose: trapezoidal rule on the heading rate and on the inertial velocity (second order, error ~1e-9 m
        # per step at 1 kHz; the pose feeds nothing back into the dynamics)
        psi1 = psi + 0.5 * dt * (r + r1)
        c0, s0 = math.cos(psi), math.sin(psi)
        c1, s1 = math.cos(psi1), math.sin(psi1)
        st.x = x + 0.5 * dt * ((vx * c0 - vy * s0) + (vx1 * c1 - vy1 * s1))
        st.y = y + 0.5 * dt * ((vx * s0 + vy * c0) + (vx1 * s1 + vy1 * c1))
        st.vx, st.vy, st.r, st.psi = vx1, vy1, r1, psi1
        st.t_rl_nm = t_rl
        st.t_rr_nm = t_rr
        st.ax = dvx - st.vy * st.r
        st.ay = dvy + st.vx * st.r
        st.delta = delta
        st.fz = fz
        st.t_s += dt

    def record_forces(self, st: PlantState, env: Environment) -> None:
        """Fill ``st.fx, fy, alpha, mz_rear_nm`` at the current state (for logging; not needed to step)."""
        fx, fy, al = self.tyre_forces(st.vx, st.vy, st.r, st.delta, st.t_rl_nm, st.t_rr_nm, st.fz, env.mu)
        st.fx = (fx[0], fx[1], fx[2], fx[3])
        st.fy = (fy[0], fy[1], fy[2], fy[3])
        st.alpha = (al[0], al[1], al[2], al[3])
        st.mz_rear_nm = self._hw_r * (fx[3] - fx[2])

    def wheel_speeds_mps(self, st: PlantState) -> tuple[float, float, float, float]:
        """Wheel circumferential speeds (free rolling = wheel-frame longitudinal velocity), m/s."""
        cd = math.cos(st.delta)
        sd = math.sin(st.delta)
        out = []
        for xi, yi, steered in (
            (self._lf, self._hw_f, True), (self._lf, -self._hw_f, True),
            (-self._lr, self._hw_r, False), (-self._lr, -self._hw_r, False),
        ):
            vxi = st.vx - st.r * yi
            vyi = st.vy + st.r * xi
            out.append(vxi * cd + vyi * sd if steered else vxi)
        return out[0], out[1], out[2], out[3]
