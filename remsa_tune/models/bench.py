"""Electro-hydrostatic test bench: paper eqs (1)-(3), (8)-(11), (13).

State ``x_b = [x_p (m), omega_m (rad/s), p_h (Pa), v_p (m/s), i_m (A)]``: piston position,
motor-pump speed, pressure across the hydraulic stiffness, piston speed (the mechanical states
of eqs 1-3, 11) and the current the drive applies (its lag, ``models.drive``; with
tau_drive = 0 it is the command). Input: the input-motor current ``i_in`` [A] after the drive's
saturation, and the REmSA damping ``c_em`` [N*s/m].
"""

from __future__ import annotations

import casadi as ca

from .drive import drive_lag_step
from .lti import rk4

MECH_STATES = ("x_p_m", "omega_m_rad_s", "p_h_Pa", "v_p_m_s")
STATES = (*MECH_STATES, "i_m_A")
NX_MECH = len(MECH_STATES)  # eqs (1)-(3), (11)
NX = len(STATES)
IX = {n: i for i, n in enumerate(STATES)}


def line_pressures(p_h, precharge):
    """(p_a, p_b): the pressures of the two lines around their common pre-charge, p_h = p_a - p_b the
    pressure across the hydraulic stiffness (state of eqs 1-3); the same units as its arguments, on
    CasADi or numpy values."""
    return precharge + p_h / 2, precharge - p_h / 2


def saturate_current(i_cmd, p):
    """Eq (13) drive limit: the applied input-motor current is i_cmd clipped to +-i_sat [A]."""
    return ca.fmin(ca.fmax(i_cmd, -p.i_sat), p.i_sat)


def remsa_force_on_piston_coeffs(c_em, p):
    """Eqs (8)-(10) in translational form: (m_eq [kg], c_em + c_eq [N*s/m]).

    T_r = -c_em,theta*omega_r (eq 9) with omega_r = v_p/(tau_r*l_r) (eq 8) acts on the piston
    as -c_em*v_p, c_em = c_em,theta/(tau_r*l_r)^2; the REmSA's own inertia and losses add m_eq
    and c_eq (eq 10).
    """
    return p.m_eq, c_em + p.c_eq


def bench_rhs(x, i_in, c_em, p, friction: bool = True, f_ext=0):
    """State derivative of the bench, eqs (1)-(3) and (11), with T_in = K_in*i_in (eq 13).

    (1) J_theta*d(omega_m) = -(c_theta + D_p^2 c_h) omega_m - D_p p_h + D_p A_p c_h v_p + T_in
    (2) d(p_h)             = D_p k_h omega_m - A_p k_h v_p - k_h C_l p_h
    (3) (m_p + m_eq) d(v_p) = D_p A_p c_h omega_m + A_p p_h
                              - (A_p^2 c_h + c_p + c_eq + c_em) v_p  [- F_c tanh(v_p/v_c)] [+ f_ext]
    (11) d(x_p) = v_p, theta_l = x_p/l_r.
    The Coulomb seal friction F_c (smoothed by tanh over v_c) is not in the paper; it is 0 in
    the nominal file and ``friction=False`` removes it for linear design. Neither is the internal
    leakage across the pump, a flow Q = C_l p_h from line A to B lost to eq (2)'s continuity
    (d p_h/dt = k_h (D_p omega_m - A_p v_p - Q)); 0 in the nominal file. It is linear, so the
    linearised bench (G_p, H_F) carries it. ``f_ext`` [N] is an
    external force on the piston (0 in every simulation; the friction feed-forward's design
    differentiates with respect to it).
    """
    w_m, p_h, v_p = x[1], x[2], x[3]
    T_in = p.K_in * i_in
    m_eq, c_load = remsa_force_on_piston_coeffs(c_em, p)
    dw = (-(p.c_theta + p.D_p**2 * p.c_h) * w_m - p.D_p * p_h + p.D_p * p.A_p * p.c_h * v_p + T_in) / p.J_theta
    dp = p.D_p * p.k_h * w_m - p.A_p * p.k_h * v_p - p.k_h * p.C_l * p_h
    f_fric = p.F_c * ca.tanh(v_p / p.v_c) if friction else 0
    dv = (p.D_p * p.A_p * p.c_h * w_m + p.A_p * p_h - (p.A_p**2 * p.c_h + p.c_p + c_load) * v_p - f_fric + f_ext) / (p.m_p + m_eq)
    return ca.vertcat(v_p, dw, dp, dv)


def lever_angle(x, p):
    """Eq (11): lever angle theta_l = x_p / l_r [rad]."""
    return x[0] / p.l_r


def load_cell_force(x, i_in, c_em, p, friction: bool = True, f_ext=0):
    """Eq (10): force the REmSA exchanges with the piston, measured by the load cell [N].

    F_p = -(c_em + c_eq) v_p - m_eq dv_p/dt. This is the F_p fed to the quarter car (eqs 4-5).
    ``friction`` and ``f_ext`` are bench_rhs's (dv_p/dt of eq 3 with them; the twin's own
    friction laws enter as f_ext).
    """
    m_eq, c_load = remsa_force_on_piston_coeffs(c_em, p)
    dv = bench_rhs(x, i_in, c_em, p, friction=friction, f_ext=f_ext)[3]
    return -c_load * x[3] - m_eq * dv


def remsa_current(x, c_em, p):
    """Eqs (8)-(9): REmSA winding current i_r = T_r/K_r [A], T_r = -c_em,theta*omega_r."""
    omega_r = x[3] / (p.tau_r * p.l_r)
    c_em_theta = c_em * (p.tau_r * p.l_r) ** 2
    return -c_em_theta * omega_r / p.K_r


def linearise(p, c_em, friction: bool = False, input_: str = "current"):
    """Continuous linear model (A, B, C) of theta_l[rad]/i_in[A] at rest, from bench_rhs.

    The mechanical states only (eqs 1-3, 11): the drive lag is left out of G_p (eq 15), so that
    G_d/G_p stays strictly proper; the design sees the lag through the loop's delay margin.
    ``input_="force"`` gives theta_l[rad]/f_ext[N] instead: an external force on the piston.
    """
    x = ca.SX.sym("x", NX_MECH)
    u = ca.SX.sym("u")
    f = bench_rhs(x, u, c_em, p, friction=friction) if input_ == "current" else bench_rhs(x, 0, c_em, p, friction=friction, f_ext=u)
    y = lever_angle(x, p)
    at_rest = (ca.vertcat(x, u), ca.DM.zeros(NX_MECH + 1))
    A = ca.substitute(ca.jacobian(f, x), *at_rest)
    B = ca.substitute(ca.jacobian(f, u), *at_rest)
    C = ca.substitute(ca.jacobian(y, x), *at_rest)
    return A, B, C


def bench_step(xb, i_in, c_em, p, n_sub: int = 1, f_ext=0):
    """Bench over one Ts with the command i_in held: the drive lag (``models.drive``, exact) and
    RK4 of eqs (1)-(3), (11) with the step's mean applied current held. ``f_ext`` [N]: a force on
    the piston held over the tick (bench_rhs's; the disturbance observer's d)."""
    i_m_next, i_mean = drive_lag_step(xb[IX["i_m_A"]], i_in, p.tau_drive, p.Ts)
    xm = rk4(lambda x: bench_rhs(x, i_mean, c_em, p, f_ext=f_ext), xb[:NX_MECH], p.Ts, n_sub)
    return ca.vertcat(xm, i_m_next)
