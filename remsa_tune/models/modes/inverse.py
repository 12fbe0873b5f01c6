"""Mode "inverse" (section II-D): G_d replaced by the inverse of the closed-loop model.

The causal approximation is G_d / G_cl, G_cl = C G_p,deg / (1 + C G_p,deg): the exact inverse of
the closed-loop bench model (continuous PID + G_p at ``gp_cem``) low-passed by G_d itself, which
has the relative degree (4) that makes it proper. Its ideal closed loop is therefore G_d, the same
target as MF. G_p sits inside the filter's denominator, so this mode is built at one load.
"""

from __future__ import annotations

import casadi as ca

from ..control import (
    DEG_PER_RAD,
    Layout,
    Structure,
    block_fields,
    block_step,
    block_values,
    gd_tf,
    gp_tf,
    pid_continuous,
    tustin_tf,
)
from ..lti import poly_add, poly_mul, ss2tf
from .base import Compensation

N_REF = 7


def reference_tf(p):
    """(num, den) of theta_d / theta_ref = G_d / G_cl."""
    gd_num, gd_den = gd_tf(p)
    gp_num, gp_den = gp_tf(p)
    c_num, c_den = ss2tf(*pid_continuous(p))
    loop_num = poly_mul(c_num, [DEG_PER_RAD * c for c in gp_num])
    loop_den = poly_mul(c_den, gp_den)
    return poly_mul(gd_num, poly_add(loop_den, loop_num)), poly_mul(gd_den, loop_num)


class Inverse(Compensation):
    def design(self, p) -> dict:
        return block_values("ref", tustin_tf(reference_tf(p), p.Ts))

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p):
        theta_d, x_next = block_step(co, "ref", x, theta_ref)
        return theta_d, ca.SX(0), x_next


MODE = Inverse(
    "inverse",
    Structure("inverse", N_REF, Layout(*block_fields("ref", N_REF))),
    "inverse of the closed-loop model, low-passed by G_d (built at gp_cem)",
)
