"""Mode "mf": model-following compensation (Fig 7), self-scheduling on the commanded c_em.

theta_d = G_d theta_ref (eq 16) and i_ff = G_p^-1 G_d theta_ref, with G_p (eq 15) the transfer
function theta_l/i_in of the linearised bench at the REmSA damping c_em. The step does not carry
a filter designed at one load. It carries the pieces of G_p^-1 G_d that do not depend on c_em, and
it forms the rest from the c_em it receives in each tick:

* G_p = k1 (s + z1) / D(s; c_em). Its numerator does not depend on c_em, and D(s) = s^4 + d3 s^3
  + d2 s^2 + d1 s + d0 is affine in it. c_em enters one entry of the linearised bench's A matrix
  (the piston's damping), and a characteristic polynomial is affine in each entry of A. The design
  therefore stores D's coefficients at c0 and their slope, and the step evaluates D at the tick's
  c_em. ``tests/test_modes.py`` checks the affinity against the linearised bench at every load.
* D(s) G_d theta_ref = sum_k d_k s^k theta_d. The derivatives s^k theta_d (k = 0..4, G_d has
  relative degree 4) are exact outputs on G_d's Tustin state, by the output equations of
  :func:`~remsa_tune.models.lti.tustin`. The tick's d_k combine them as memoryless gains.
* 1 / (k1 (s + z1)) is one fixed first-order filter after that sum.

At a constant c_em the step is exactly the Tustin discretisation of G_d D / (k1 (s + z1)), which
is the design at that load. A c_em that changes every tick only changes gains between two fixed,
stable filters, so the scheduled step stays stable whatever c_em does: there are no
time-varying filter coefficients to interpolate. ``gp_scheduled = 0`` fixes c_em at ``gp_cem``,
the paper's G_p built at one load.

The friction feed-forward (not in the paper) is the current that cancels the model's Coulomb
seal friction along the DESIRED motion: i_fr = H_F(s) [F_c tanh(v_d / (k v_c))]. Here
v_d = l_r (s + T_p s^2) theta_d is read off the same derivative outputs (T_p a short preview),
and H_F = G_thF / G_p is low-passed at FRICTION_FF_BANDWIDTH. H_F does not depend on c_em: both
transfer functions share D(s). The smoothing k is scheduled on the tick's c_em
(FRICTION_FF_VC_FACTOR).
"""

from __future__ import annotations

import casadi as ca

from .. import control as C
from ..lti import tf2ss, tustin
from .base import Compensation

N_REF = 4  # G_d: eq (16) has four poles
N_DER = 5  # theta_d and its derivatives up to the 4th
N_FRIC = 2

LAYOUT = C.Layout(
    ("refA", N_REF, N_REF),
    ("refB", N_REF, 1),
    ("derC", N_DER, N_REF),
    ("derD", N_DER, 1),
    ("den0", N_DER - 1, 1),
    ("den_slope", N_DER - 1, 1),
    ("c0", 1, 1),
    ("sched", 1, 1),
    *C.block_fields("inv", 1),
    *C.block_fields("fric", N_FRIC),
    ("inv_vc", 1, 1),
)


def gd_derivative_outputs(p):
    """G_d's Tustin (A, B) and the output maps (C_k, D_k) of s^k G_d, k = 0..4, on that state."""
    A, B, Cc, _ = tf2ss(*C.gd_tf(p), 2 / p.Ts)
    rows_C, rows_D, Ck, Dk = [], [], Cc, ca.SX(0)
    Ad = Bd = None
    for _ in range(N_DER):
        Ad, Bd, Cd, Dd = tustin(A, B, Ck, Dk, p.Ts)
        rows_C.append(Cd)
        rows_D.append(Dd)
        Ck, Dk = ca.mtimes(Ck, A), ca.mtimes(Ck, B)  # s (C_k x) = C_k A x + C_k B u (D_k = 0 below the relative degree)
    return Ad, Bd, ca.vertcat(*rows_C), ca.vertcat(*rows_D)


def gp_denominator(p, c_em):
    """[d0, d1, d2, d3] of G_p's monic denominator at c_em (ascending powers of s)."""
    _, den = C.gp_tf(p, c_em)
    return ca.vertcat(*[den[C.bench.NX_MECH - k] / den[0] for k in range(C.bench.NX_MECH)])


def smoothing_factor(c_em):
    lo, hi = C.FRICTION_FF_VC_FACTOR
    return lo + (hi - lo) * ca.fmin(ca.fmax(c_em, 0) / C.FRICTION_FF_VC_CEM, 1)


class ModelFollowing(Compensation):
    def design(self, p) -> dict:
        refA, refB, derC, derD = gd_derivative_outputs(p)
        c0 = p.gp_cem
        cs = ca.SX.sym("c_em")
        den_c = gp_denominator(p, cs)
        gp_num, _ = C.gp_tf(p)
        return {
            "refA": refA,
            "refB": refB,
            "derC": derC,
            "derD": derD,
            "den0": gp_denominator(p, c0),
            "den_slope": ca.substitute(ca.jacobian(den_c, cs), cs, c0),
            "c0": c0,
            "sched": p.gp_scheduled,
            **C.block_values("inv", C.tustin_tf([1], gp_num, p.Ts)),
            **C.block_values("fric", C.tustin_tf(*C.friction_ff_tf(p), p.Ts)),
            "inv_vc": 1 / p.v_c,
        }

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p):
        x_ref, x_inv, x_fr = x[:N_REF], x[N_REF : N_REF + 1], x[N_REF + 1 :]
        c = co["c0"] + co["sched"] * (c_em - co["c0"])  # the load G_p is derived at this tick
        d = co["den0"] + co["den_slope"] * (c - co["c0"])
        y = ca.mtimes(co["derC"], x_ref) + co["derD"] * theta_ref  # s^k theta_d, k = 0..4
        u_ff = y[N_DER - 1] + ca.dot(d, y[: N_DER - 1])  # D(s) theta_d
        i_lin, x_inv_next = C.block_step(co, "inv", x_inv, u_ff)
        v_d = p.l_r * (y[1] + C.FRICTION_FF_PREVIEW_S * y[2])  # piston speed of the desired motion (eq 11)
        i_fr, x_fr_next = C.block_step(co, "fric", x_fr, ca.tanh(v_d * co["inv_vc"] / smoothing_factor(c)))
        x_ref_next = ca.mtimes(co["refA"], x_ref) + co["refB"] * theta_ref
        return y[0], i_lin + i_fr, ca.vertcat(x_ref_next, x_inv_next, x_fr_next)


MODE = ModelFollowing(
    "mf",
    C.Structure("mf", N_REF + 1 + N_FRIC, LAYOUT),
    "model following: G_d reference, G_p^-1 G_d feed-forward scheduled on c_em, friction feed-forward",
    scheduled=True,
)
