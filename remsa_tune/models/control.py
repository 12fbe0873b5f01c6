"""Position PID (Appendix C) and the three compensation schemes (section II-D, Fig 7).

Every block is defined once as a continuous-time system from the model's parameters and then
discretised at Ts:

* the PID with filtered derivative, ``u = P e + I int(e) + D N (e - x_f)``, dx_f = N (e - x_f),
  on the lever-angle error in DEGREES, discretised by forward Euler (MATLAB's default for its
  discrete PID; it keeps the integrator state physical for back-calculation anti-windup and
  is stable for N*Ts < 2);
* G_d (eq 16) and the feedforward G_d/G_p (Fig 7), discretised by Tustin;
* G_p (eq 15) is NOT copied from Appendix D: it is the transfer function theta_l[rad]/i_in[A]
  of the linearised bench model (eqs 1-3, 11, 13) at c_em = ``gp_cem``, by Faddeev-LeVerrier;
* friction feed-forward (MF, not in the paper): the current that cancels the design model's
  Coulomb seal friction along the DESIRED motion, i_fr = H_F(s) [F_c tanh(v_d / v_c)], with
  v_d = l_r (d/dt + T_p d^2/dt^2) theta_d read exactly off G_d's state (same Tustin state,
  outputs C A and C A^2; T_p a short preview) and H_F = G_thF / G_p the current that moves the lever as a piston force does
  (G_thF: theta_l/f_ext of the same linearised bench), low-passed at FRICTION_FF_BANDWIDTH so
  that it is proper. Zero when the model has no friction (F_c = 0);
* inverse compensation replaces G_d by "the inverse of the closed-loop model". The causal
  approximation used here is G_d / G_cl: the exact inverse of the closed-loop bench model
  (continuous PID + G_p) low-passed by G_d itself, which has the relative degree (4) that
  makes it proper. Its ideal closed loop is therefore G_d, the same target as MF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import bench
from .lti import forward_euler, poly_add, poly_mul, ss2tf, tf2ss, trim, tustin

DEG_PER_RAD = 180.0 / math.pi
MODES = ("none", "inverse", "mf")
GP_RELATIVE_DEGREE = 3  # theta_l/i_in: 4 states (x_p, omega_m, p_h, v_p), one zero (k_h/c_h)
GF_RELATIVE_DEGREE = 2  # theta_l/f_ext: the force acts on the piston speed
# Friction feed-forward settings, chosen by time-domain runs on the twin (hot oil, 40 N, 0.2 ms lag,
# rig sensor noise; experiments/bench_deployable.py): a sharper or earlier one chatters on noise
FRICTION_FF_BANDWIDTH = 2 * math.pi * 100.0  # [rad/s] low-pass that makes H_F = G_thF/G_p proper
FRICTION_FF_PREVIEW_S = 0.003  # [s] the speed is taken this far ahead (v_d + T a_d): pressure takes time to build
FRICTION_FF_VC_FACTOR = (5.0, 2.0)  # the tanh is smoothed over this many times the model's v_c, at c_em = 0 and
FRICTION_FF_VC_CEM = 1500.0  # at (and above) this c_em [N*s/m], linear in between: a damped REmSA moves the piston
#                              slower, so it needs a sharper friction model; an undamped one chatters on a sharp one


def pid_continuous(p):
    """Appendix C PID as a continuous state space, states [int(e) (deg*s), x_f (deg)], e in deg."""
    A = ca.SX.zeros(2, 2)
    A[1, 1] = -p.N
    B = ca.vertcat(1, p.N)
    C = ca.horzcat(p.I, -p.D * p.N)
    D = p.P + p.D * p.N
    return A, B, C, D


def gd_tf(p):
    """Eq (16): G_d(s) = k2 / ((s + p3)(s + p4)(s^2 + a3 s + a4)), unit DC gain ~ 1."""
    den = poly_mul(poly_mul([1, p.p3], [1, p.p4]), [1, p.a3, p.a4])
    return [p.k2], den


def gp_tf(p, c_em=None):
    """Eq (15) form: G_p(s) = theta_l[rad]/i_in[A] of the linearised bench at c_em (default gp_cem).

    Returns (num, den): num of degree 1 (k1 (s + z1)), den monic of degree 4 with a root at 0.
    Coulomb friction is left out (it has no linear part at rest that a feedforward could use).
    """
    A, B, C = bench.linearise(p, p.gp_cem if c_em is None else c_em, friction=False)
    num, den = ss2tf(A, B, C)
    return trim(num, bench.NX_MECH - GP_RELATIVE_DEGREE), den


def friction_ff_tf(p) -> tuple[list, list]:
    """H_F(s) F_c: the current [A] per unit of tanh(v_d/v_c) that cancels the seal friction.

    H_F = G_thF / G_p (both from the linearised bench at gp_cem, the same denominator cancels),
    times the low-pass w_f/(s + w_f) that makes it proper.
    """
    A, B, C = bench.linearise(p, p.gp_cem, friction=False, input_="force")
    f_num, _ = ss2tf(A, B, C)
    f_num = trim(f_num, bench.NX_MECH - GF_RELATIVE_DEGREE)
    gp_num, _ = gp_tf(p)
    wf = FRICTION_FF_BANDWIDTH
    return [p.F_c * wf * c for c in f_num], poly_mul(gp_num, [1, wf])


@dataclass(frozen=True)
class Structure:
    """Sizes of the discrete controller blocks for one compensation mode."""

    mode: str
    n_ref: int  # reference filter theta_ref -> theta_d
    n_ff: int  # feedforward filter theta_ref -> i_ff
    n_pid: int = 2
    n_fric: int = 0  # friction feed-forward filter tanh(v_d/v_c) -> i_fr (MF)

    @property
    def blocks(self) -> tuple[int, ...]:
        """State sizes of the (A, B, C, D) blocks, in coefficient and state order."""
        return (self.n_ref, self.n_ff, self.n_pid) + ((self.n_fric,) if self.n_fric else ())

    @property
    def n_extra(self) -> int:
        """Coefficients after the blocks: G_d's speed output (C_v, D_v) and 1/v_c (friction)."""
        return self.n_ref + 2 if self.n_fric else 0

    @property
    def nx(self) -> int:
        return sum(self.blocks)


STRUCTURES = {"none": Structure("none", 0, 0), "mf": Structure("mf", 4, 5, n_fric=2), "inverse": Structure("inverse", 7, 0)}


def structure(mode: str) -> Structure:
    if mode not in STRUCTURES:
        from ..errors import UserError

        raise UserError(f"compensation {mode}: unknown (use one of {', '.join(MODES)})", "compensation")
    return STRUCTURES[mode]


def continuous_blocks(p, mode: str):
    """Continuous (num, den) of the reference and feedforward filters for a compensation mode."""
    gd_num, gd_den = gd_tf(p)
    if mode == "none":
        return ([1], [1]), ([0], [1])
    gp_num, gp_den = gp_tf(p)
    if mode == "mf":
        # Fig 7: theta_d = G_d theta_ref; i_ff = G_p^-1 G_d theta_ref
        return (gd_num, gd_den), (poly_mul(gd_num, gp_den), poly_mul(gd_den, gp_num))
    # inverse: theta_d = G_d / G_cl theta_ref, G_cl = C G_p,deg / (1 + C G_p,deg)
    Ac, Bc, Cc, Dc = pid_continuous(p)
    c_num, c_den = ss2tf(Ac, Bc, Cc, Dc)
    loop_num = poly_mul(c_num, [DEG_PER_RAD * c for c in gp_num])
    loop_den = poly_mul(c_den, gp_den)
    num = poly_mul(gd_num, poly_add(loop_den, loop_num))
    den = poly_mul(gd_den, loop_num)
    return (num, den), ([0], [1])


def discrete_blocks(p, mode: str):
    """Discrete (Ad, Bd, Cd, Dd) of [reference filter, feedforward filter, PID(, friction ff)] at Ts."""
    (rn, rd), (fn, fd) = continuous_blocks(p, mode)
    w = 2 / p.Ts
    ref = tustin(*tf2ss(rn, rd, w), p.Ts)
    ff = tustin(*tf2ss(fn, fd, w), p.Ts)
    Ap, Bp, Cp, Dp = pid_continuous(p)
    Apd, Bpd = forward_euler(Ap, Bp, p.Ts)
    blocks = [ref, ff, (Apd, Bpd, Cp, ca.SX(Dp))]
    if structure(mode).n_fric:
        blocks.append(tustin(*tf2ss(*friction_ff_tf(p), w), p.Ts))
    return blocks


def speed_output(p, mode: str):
    """(C_v, D_v): desired piston speed v_d [m/s] = C_v x_ref + D_v theta_ref, exact on G_d's state.

    d(theta_d)/dt = C A x + C B u (C B = 0: relative degree 4); Tustin maps the continuous
    output (C A, 0) onto the same discrete state as theta_d, by the output equations of
    :func:`~remsa_tune.models.lti.tustin`. Times l_r: lever angle to piston stroke (eq 11).
    """
    (rn, rd), _ = continuous_blocks(p, mode)
    A, B, C, _ = tf2ss(rn, rd, 2 / p.Ts)
    CA = ca.mtimes(C, A)
    _, _, Cv, Dv = tustin(A, B, CA + FRICTION_FF_PREVIEW_S * ca.mtimes(CA, A), ca.SX(0), p.Ts)
    return p.l_r * Cv, p.l_r * Dv


def design_vector(p, mode: str) -> ca.SX:
    """The controller coefficient vector of a compensation mode, designed from the model ``p``."""
    extra = []
    if structure(mode).n_fric:
        Cv, Dv = speed_output(p, mode)
        lo, hi = FRICTION_FF_VC_FACTOR
        factor = lo + (hi - lo) * ca.fmin(p.gp_cem / FRICTION_FF_VC_CEM, 1)
        extra = [Cv, Dv, 1 / (p.v_c * factor)]
    return pack(discrete_blocks(p, mode), extra)


def pack(blocks, extra=()) -> ca.SX:
    """Flatten discrete blocks (and extra coefficients) into one vector (column-major per matrix)."""
    return ca.vertcat(*[ca.vec(ca.SX(M)) for blk in blocks for M in blk], *[ca.vec(ca.SX(M)) for M in extra])


def unpack(coeffs, st: Structure):
    """Inverse of :func:`pack`: the (A, B, C, D) blocks, then (C_v, D_v, 1/v_c) when there is friction ff."""
    out, k = [], 0
    for n in st.blocks:
        mats = []
        for r, c in ((n, n), (n, 1), (1, n), (1, 1)):
            mats.append(ca.reshape(coeffs[k : k + r * c], r, c))
            k += r * c
        out.append(tuple(mats))
    if st.n_fric:
        out.append((ca.reshape(coeffs[k : k + st.n_ref], 1, st.n_ref), coeffs[k + st.n_ref], coeffs[k + st.n_ref + 1]))
    return out


def n_coeffs(st: Structure) -> int:
    return sum(n * n + 2 * n + 1 for n in st.blocks) + st.n_extra


def controller_step(xc, theta_ref, theta_meas, coeffs, st: Structure, p):
    """One Ts step of the compensated position controller (Fig 4 / Fig 7).

    theta_ref, theta_meas in rad. Returns (xc_next, dict of outputs); i_in is the current the
    drive applies after the eq (13) saturation, with back-calculation anti-windup (gain K_aw)
    on the PID integrator.
    """
    blocks = unpack(coeffs, st)
    (Ar, Br, Cr, Dr), (Af, Bf, Cf, Df), (Ap, Bp, Cp, Dp) = blocks[:3]
    edges = np.cumsum((0,) + st.blocks)
    xr, xf, xp = (xc[int(a) : int(b)] for a, b in zip(edges[:3], edges[1:4]))
    theta_d = ca.mtimes(Cr, xr) + Dr * theta_ref if st.n_ref else Dr * theta_ref
    i_ff = ca.mtimes(Cf, xf) + Df * theta_ref if st.n_ff else Df * theta_ref
    parts_fric = []
    if st.n_fric:
        (Aq, Bq, Cq, Dq), (Cv, Dv, inv_vc) = blocks[3], blocks[4]
        xq = xc[int(edges[3]) : int(edges[4])]
        u_fr = ca.tanh((ca.mtimes(Cv, xr) + Dv * theta_ref) * inv_vc)  # tanh(v_d / v_c)
        i_ff = i_ff + ca.mtimes(Cq, xq) + Dq * u_fr
        parts_fric = [ca.mtimes(Aq, xq) + Bq * u_fr]
    e_deg = (theta_d - theta_meas) * DEG_PER_RAD
    i_pid = ca.mtimes(Cp, xp) + Dp * e_deg
    i_cmd = i_pid + i_ff
    i_in = bench.saturate_current(i_cmd, p)
    aw = ca.if_else(p.I > 0, p.Ts * p.K_aw * (i_in - i_cmd) / ca.fmax(p.I, 1e-300), 0)
    xp_next = ca.mtimes(Ap, xp) + Bp * e_deg + ca.vertcat(aw, 0)
    parts = []
    if st.n_ref:
        parts.append(ca.mtimes(Ar, xr) + Br * theta_ref)
    if st.n_ff:
        parts.append(ca.mtimes(Af, xf) + Bf * theta_ref)
    parts.append(xp_next)
    parts += parts_fric
    out = {"theta_d": theta_d, "i_ff": i_ff, "i_pid": i_pid, "i_cmd": i_cmd, "i_in": i_in, "e_deg": e_deg}
    return ca.vertcat(*parts), out


def gp_coefficients(num, den) -> dict:
    """G_p (numeric num/den) in the form of eq (15): k1 (s+z1) / (s (s+p1) (s^2 + a1 s + a2))."""
    num = np.asarray(num, dtype=float).ravel()
    den = np.asarray(den, dtype=float).ravel()
    k1 = num[0] / den[0]
    z1 = num[1] / num[0]
    roots = np.roots(den)
    roots = roots[np.argsort(np.abs(roots))]
    real = [r.real for r in roots[1:] if abs(r.imag) < 1e-9 * max(1, abs(r))]
    cplx = [r for r in roots if r.imag > 1e-9 * max(1, abs(r))]
    out: dict[str, float | list[list[float]]] = {"k1": float(k1), "z1_rad_s": float(z1), "integrator_root": float(roots[0].real)}
    if len(real) == 1 and len(cplx) == 1:
        r = cplx[0]
        out.update(p1_rad_s=float(-real[0]), a1_rad_s=float(-2 * r.real), a2_rad2_s2=float(abs(r) ** 2))
    else:
        out["poles"] = [[float(r.real), float(r.imag)] for r in roots]
    return out
