"""Quarter-car model: paper eqs (4)-(7) and the stroke reference (12).

State ``x_q = [z_s (m), dz_s (m/s), z_u (m), dz_u (m/s)]``.
"""

from __future__ import annotations

import math

import casadi as ca

STATES = ("z_s_m", "dz_s_m_s", "z_u_m", "dz_u_m_s")
NX = len(STATES)


def quarter_car_rhs(x, F_p, z_road, dz_road, p):
    """Eqs (4)-(5):

    (4) m_s dd(z_s) + c_s (dz_s - dz_u) + k_s (z_s - z_u) - F_p = 0
    (5) m_u dd(z_u) + c_u (dz_u - dz_road) + k_u (z_u - z_road)
                     + c_s (dz_u - dz_s) + k_s (z_u - z_s) + F_p = 0
    F_p [N] is the actuator (REmSA) force, positive pushing the masses apart.
    """
    z_s, dz_s, z_u, dz_u = x[0], x[1], x[2], x[3]
    ddz_s = (-p.c_s * (dz_s - dz_u) - p.k_s * (z_s - z_u) + F_p) / p.m_s
    ddz_u = (-p.c_u * (dz_u - dz_road) - p.k_u * (z_u - z_road) - p.c_s * (dz_u - dz_s) - p.k_s * (z_u - z_s) - F_p) / p.m_u
    return ca.vertcat(dz_s, ddz_s, dz_u, ddz_u)


def stroke_reference(x, p):
    """Eq (12): lever-angle reference theta_l,ref = (z_s - z_u)/l_r [rad]."""
    return (x[0] - x[2]) / p.l_r


def sprung_frequency_hz(p) -> float:
    """Eq (6): f_s = sqrt((1/k_s + 1/k_u)^-1 / m_s) / (2 pi) [Hz]."""
    return math.sqrt(1.0 / (1.0 / p.k_s + 1.0 / p.k_u) / p.m_s) / (2 * math.pi)


def unsprung_frequency_hz(p) -> float:
    """Eq (7): f_u = sqrt((k_s + k_u)/m_u) / (2 pi) [Hz]."""
    return math.sqrt((p.k_s + p.k_u) / p.m_u) / (2 * math.pi)
