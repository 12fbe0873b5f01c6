"""Mode "preview_lq": an LQ preview law on the bench model, with a current budget (issue 16, docs/preview.md).

The second form of the preview (mode ``preview`` is the first: MF fed with the reference ahead).
The step receives the same road samples ahead and the same predicted stroke references
r_k .. r_{k+H+1} (``models.hil.preview_controller``: the quarter car and road run ahead of the real
one). It runs an *internal model* of the bench, the ONE bench step of ``models.hil`` (eqs 1-3, 11,
13, the drive lag, the design model's seal friction, the c_em of the tick through MF's 2 ms
filter), under the discrete LQ preview law (Tomizuka 1975)

    u_k = -K x_k + sum_{j=1}^{H+1} Kf_j r_{k+j},      |u_k| <= the budget ``FF_BUDGET_A``,

designed on the same bench step linearised at rest (friction off, at gp_cem) for the cost
sum_k (theta_l,k - r_k)^2 [deg^2] + rho u_k^2 [A^2] (rho: ``[compensation] preview_lq_rho``): P the stabilising solution of the
Riccati equation (``lti.dare``), K = (R + B'PB)^-1 B'PA, A_c = A - BK and
Kf_j = (R + B'PB)^-1 B' (A_c')^(j-1) C' q, the reference held at r_{k+H+1} beyond the horizon (the
tail (A_c')^(H+1) (I - A_c')^-1 C' q goes onto the last gain). The internal model's angle is the
step's theta_d and its current u the feed-forward i_ff, so the real bench gets the current that makes
a bench of the model follow the reference with the preview, and the PID corrects what the model
does not have. Its loop (PID and plant) is MF's: poles, margins and noise current do not change.

With no preview (a causal reference, or the valid flag at 0 after the fade) the step is causal MF,
exactly (the budget fades out with the preview, as mode preview's): MF runs beside the LQ model on r_k,
and the step fades from one to the other over ``preview.FADE_S`` (smootherstep), as mode
``preview`` does. It never holds the last command.
"""

from __future__ import annotations

import casadi as ca

from .. import bench
from .. import control as C
from ..lti import dare
from . import mf, preview
from .base import Compensation

N_PREVIEW = preview.N_PREVIEW  # the same road input as mode preview (a 40-tick horizon measured no better)
N_REFS = N_PREVIEW + 2
#: the internal model's current and the feed-forward are clipped to this [A]: its share of the 45 A budget
FF_BUDGET_A = preview.FF_BUDGET_A  # 42 A
#: 1: the internal model has the design model's seal friction (the LQ feedback in it then makes
#: the feed-forward carry the friction: measured unstable under the budget's clip at c_em 0); 0: the
#: internal model is frictionless and the friction is cancelled along its motion as MF does
MODEL_FRICTION = 0.0
#: the friction's speed is the reference's this many ticks ahead (central difference). Measured on the
#: design model (seed 0, 1 s, rho 1e-10, slew 24000 N/s; g at c_em 0 / 1500): 4 ticks 93.6 / 95.7 %,
#: 8 ticks 96.5 / 96.3 %, 12 ticks 95.5 / 96.3 %
FRICTION_LEAD_TICKS = 8
#: the slew limit of the LQ path's friction estimate [N/s]. MF's (8000 N/s) costs 1 point here (95.4 /
#: 95.9 % at 8 ticks); the budget's clip bounds the edge's current instead. No limit: 96.5 / 96.3 %
FRICTION_SLEW_N_PER_S = 24000.0
#: the tanh of the LQ path's friction is smoothed over this many times v_c (0: MF's, scheduled on c_em).
#: Sharper is worse although the speed is the predictor's, not a noisy measurement's: the prediction's
#: reversals are not the bench's (1 x v_c: 82.2 / 91.2 %; 2 x v_c: 85.0 / 96.4 % at c_em 0 / 1500)
FRICTION_VC_FACTOR = 0.0
#: the LQ path's states: the internal bench model, the friction estimate, H_F's two, the fade
N_LQ = bench.NX + 1 + mf.N_FORCE + 1
#: state scales of the design [x_p m, omega_m rad/s, p_h Pa, v_p m/s, i_m A] (``optimise.bound``'s)
STATE_SCALE = (1e-3, 1.0, 1e6, 0.05, 10.0)


def discrete_bench(p, c0):
    """(A, B, C) of the bench step (``hil.bench_step``) linearised at rest, friction off, at c_em = c0, in the
    scaled state x / STATE_SCALE; C gives theta_l in degrees."""
    from ..bench import bench_step

    pl = p.with_value(F_c=0)
    x, u = ca.SX.sym("x", bench.NX), ca.SX.sym("u")
    S = ca.DM(STATE_SCALE)
    f = bench_step(S * x, u, c0, pl) / S
    rest = (ca.vertcat(x, u), ca.DM.zeros(bench.NX + 1))
    A = ca.substitute(ca.jacobian(f, x), *rest)
    B = ca.substitute(ca.jacobian(f, u), *rest)
    Cy = ca.substitute(ca.jacobian(C.DEG_PER_RAD * bench.lever_angle(S * x, pl), x), *rest)
    return A, B, Cy


def lq_preview_gains(A, B, Cy, rho, n_refs: int):
    """(K 1 x n, Kf 1 x n_refs): u_k = -K x_k + Kf [r_k .. r_{k+n_refs-1}]', the reference held at its last
    value beyond; Kf[0] = 0 (u_k does not move x_k). ``n_refs`` = 1 is the causal law (r_k held)."""
    n = A.shape[0]
    q = 1.0
    P = dare(A, B, q * ca.mtimes(Cy.T, Cy), ca.SX(rho))
    s = rho + ca.mtimes(ca.mtimes(B.T, P), B)
    K = ca.mtimes(ca.mtimes(B.T, P), A) / s
    Act = (A - ca.mtimes(B, K)).T
    g, gains = q * Cy.T, [ca.SX(0)]
    for _ in range(1, n_refs - 1):
        gains.append(ca.mtimes(B.T, g) / s)
        g = ca.mtimes(Act, g)
    tail = ca.solve(ca.DM.eye(n) - Act, g)  # sum_{i>=0} (A_c')^i g: the reference held beyond
    if n_refs == 1:
        return K, ca.mtimes(B.T, tail) / s
    gains.append(ca.mtimes(B.T, tail) / s)
    return K, ca.horzcat(*gains)


class PreviewLQ(Compensation):
    def design(self, p) -> dict:
        A, B, Cy = discrete_bench(p, p.gp_cem)
        K, Kf = lq_preview_gains(A, B, Cy, p.preview_lq_rho, N_REFS)
        return {
            **mf.MODE.design(p),
            "K": K,
            "Kf": Kf,
            "inv_scale": ca.DM([1 / s for s in STATE_SCALE]).T,
            "i_budget": ca.fmin(FF_BUDGET_A, p.i_sat),
            "fric": MODEL_FRICTION,
            "slew_lq": FRICTION_SLEW_N_PER_S * p.Ts,
            "fade": p.Ts / preview.FADE_S,
        }

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p):
        from ..bench import bench_step

        n_mf = mf.MODE.structure.n_mode
        x_mf, xm = x[:n_mf], x[n_mf : n_mf + bench.NX]
        x_fr, x_force, a = x[n_mf + bench.NX], x[n_mf + bench.NX + 1 : n_mf + N_LQ - 1], x[n_mf + N_LQ - 1]
        causal = theta_ref.numel() == 1  # a sweep's reference: causal MF
        r0 = theta_ref if causal else theta_ref[0]
        theta_mf, i_mf, x_mf_next = mf.MODE.reference_and_feedforward(x_mf, r0, c_em, co, p)
        if causal:  # MF exactly
            return theta_mf, i_mf, ca.vertcat(x_mf_next, x[n_mf:])
        refs, valid = theta_ref[:N_REFS], theta_ref[N_REFS]
        u = -ca.mtimes(co["K"], xm * co["inv_scale"].T) + ca.mtimes(co["Kf"], refs * C.DEG_PER_RAD)
        u = ca.fmin(ca.fmax(u, -co["i_budget"]), co["i_budget"])
        c = co["c0"] + x_mf[mf.N_REF + mf.N_FF]  # the c_em MF compensates this tick (its 2 ms filter)
        pm = p.with_value(F_c=co["fric"] * p.F_c)
        xm_next = bench_step(xm, u, c, pm)
        # the seal friction the model leaves out, cancelled as MF does (its H_F, its tanh smoothing and
        # slew limit) along the reference's own speed FRICTION_LEAD_TICKS ahead (the model follows it)
        j = FRICTION_LEAD_TICKS
        v_ahead = p.l_r * (refs[j + 1] - refs[j - 1]) / (2 * p.Ts)
        f_target = (1 - co["fric"]) * co["F_c"] * ca.tanh(v_ahead * co["inv_vc"] / (FRICTION_VC_FACTOR or mf.smoothing_factor(c)))
        x_fr_next = x_fr + ca.fmin(ca.fmax(f_target - x_fr, -co["slew_lq"]), co["slew_lq"])
        i_fric, x_force_next = C.block_step(co, "force", x_force, x_fr_next)
        theta_lq = bench.lever_angle(xm, p)
        s = a**3 * (10 - 15 * a + 6 * a**2)  # smootherstep, as mode preview fades
        i_mf = preview.budget(i_mf, co, ca.fmax(valid, s))  # MF's budget: on with the preview, as mode preview's
        a_next = ca.fmin(ca.fmax(a + co["fade"] * (2 * valid - 1), 0), 1)
        x_next = ca.vertcat(x_mf_next, xm_next, x_fr_next, x_force_next, a_next)
        i_lq = ca.fmin(ca.fmax(u + i_fric, -co["i_budget"]), co["i_budget"])
        return s * theta_lq + (1 - s) * theta_mf, s * i_lq + (1 - s) * i_mf, x_next


MODE = PreviewLQ(
    "preview_lq",
    C.Structure(
        "preview_lq",
        mf.MODE.structure.n_mode + N_LQ,
        C.Layout(
            *mf.LAYOUT.fields,
            ("K", 1, bench.NX),
            ("Kf", 1, N_REFS),
            ("inv_scale", 1, bench.NX),
            ("i_budget", 1, 1),
            ("fric", 1, 1),
            ("slew_lq", 1, 1),
            ("fade", 1, 1),
        ),
    ),
    "LQ preview law on an internal bench model with a current budget, from the road samples ahead (falls back to MF)",
    scheduled=True,
    n_preview=N_PREVIEW,
    preview_force=preview.PREVIEW_FORCE,
)
