"""Mode "mf": model-following compensation (Fig 7), self-scheduling on the commanded c_em.

theta_d = G_d theta_ref (eq 16), and the feed-forward makes the bench follow theta_d. The design
load c0 = ``gp_cem`` gives i_ff0 = G_p(c0)^-1 G_d theta_ref, with G_p (eq 15) the transfer function
theta_l/i_in of the linearised bench. What differs from the bench at c0 enters the bench as forces
on the piston (eq 3). The step predicts those forces along the desired motion and cancels them
through H_F = G_thF / G_p, the current per newton of piston force (``control.force_ff_tf``):

* the REmSA's damping beyond c0: (c_em - c0) v_d, where c_em is the damping the step receives
  in each tick, followed through a 2 ms filter (DAMPING_FILTER_S). The bench sees c_em as the
  force -c_em v_p (eqs 3, 10), so this term is the physics of a changing load, not an
  interpolation between designs. At a constant load it gives G_p(c_em)^-1 = G_p(c0)^-1 +
  (G_thF / G_p) (c_em - c0) l_r s exactly: the speed is taken 1/w_f ahead, v_d + a_d / w_f, which
  undoes H_F's low-pass w_f / (s + w_f). When c_em switches, the term follows the force the bench
  really feels; a design that changed its filters with the load would not. ``tests/test_modes.py`` checks the
  per-load equivalence, and checks that the filters keep their poles whatever c_em does.
* the model's Coulomb seal friction (not in the paper): F_c tanh(v_d,T / (k v_c)), with
  v_d,T = l_r (d/dt + T_p d^2/dt^2) theta_d (T_p a short preview: pressure takes time to build)
  and k scheduled on the tick's c_em (FRICTION_FF_VC_FACTOR). A velocity reversal must be no
  current spike, so the tanh's edge is softened in one of two forms, chosen by the model's
  ``friction_ff_form`` (a parameter the tuning carries, under its digest):

  - 0, **slew-limited** (the default): the estimate F_k follows the target by at most
    FRICTION_SLEW_N_PER_S: F_k+1 = F_k + clip(F_c tanh(v_d,T / (k v_c)) - F_k, +-S Ts).
    It lags the target, by up to 2 F_c / S after each reversal.
  - 1, **smoothing scheduled on the desired acceleration**: memoryless,
    F = F_c tanh(v_d,T / w), w = sqrt((k v_c)^2 + (T_r a_d,T)^2), with a_d,T = l_r (d^2/dt^2 +
    T_p d^3/dt^3) theta_d the desired piston acceleration at the same preview and T_r =
    FRICTION_REVERSAL_S. Through a reversal (v = a t) the force rises at F_c a / w <= F_c / T_r
    whatever the reversal's speed, centred on the reversal instead of after it; a slow reversal
    (small a) keeps the model's own sharpness k v_c.

The speeds are read exactly off G_d's Tustin state: outputs C A and C A^2 on the same state, by the
output equations of :func:`~remsa_tune.models.lti.tustin`. ``gp_scheduled = 0`` holds c_em at c0:
the paper's G_p, built at one load.
"""

from __future__ import annotations

import casadi as ca

from .. import control as C
from ..lti import poly_mul, tf2ss, tustin
from .base import Compensation

N_REF = 4  # G_d: eq (16) has four poles
N_FF = N_REF + 1  # G_p^-1 G_d: G_d's poles and G_p's zero
N_FORCE = 2  # H_F: G_p's zero and the low-pass
#: time constant [s] of the first-order filter through which the step follows the c_em it receives.
#: A damping step is a force step on the piston, and cancelling it at once takes a current spike
#: (over 100 A at a 0 <-> 1500 N*s/m switch). Measured on the nominal model (paper tuning, 10 s,
#: square waves at 10 Hz and 1 Hz): g 92.1 / 89.6 % with no filter, 94.4 / 92.6 % with one tick
#: of delay, 96.1 / 94.7 % at 2 ms with a commanded peak of 29 A, and 95.2 / 94.6 % at 10 ms.
#: At a constant load the filter changes nothing.
DAMPING_FILTER_S = 0.002
#: the predicted seal-friction force changes by at most this much per second [N/s]. At a velocity
#: reversal F_c tanh(v / k v_c) flips sign within a millisecond, and H_F turns that edge into a
#: current spike. Measured on the twin (hot oil, 40 N, 0.2 ms lag, rig sensors; the paper's PID;
#: 10 s at c_em 0 / 1500 N*s/m): without a limit g 94.96 / 95.22 % at a commanded peak of 62.8 /
#: 75.3 A; at 8000 N/s 94.59 / 94.75 % at 45.2 / 46.7 A. Lowering H_F's bandwidth to 50 Hz or
#: smoothing the tanh twice as much instead costs more tracking for the same peak (93.1-94.5 %
#: at 46-63 A), so the friction estimate is slew-limited.
FRICTION_SLEW_N_PER_S = 8000.0
#: friction_ff_form = 1: the time [s] over which the smoothed friction force turns at a reversal,
#: F_c / T_r its steepest rate. Screened on the twin (paper PID, 10 s): 1-2.5 ms track as well as
#: the unlimited tanh at its peaks (52-68 A), 5 ms tracks as the slew limit at a higher peak at
#: 1500 N*s/m (56 against 47 A); tuned and verified it stays behind the slew limit on both twins
#: (docs/limits.md, "Two forms of the friction compensation"), so form 0 is the default.
FRICTION_REVERSAL_S = 0.005
#: friction_ff_form = 1: time constant [s] of the envelope of T_r |a| that sets the width (a width
#: that followed |a| tick by tick would modulate the force at the road's high frequencies).
FRICTION_ENVELOPE_S = 0.01

LAYOUT = C.Layout(
    *C.block_fields("ref", N_REF),
    *C.block_fields("ff", N_FF),
    *C.block_fields("force", N_FORCE),
    ("Cv", 1, N_REF),  # desired piston speed, led by H_F's low-pass time constant
    ("Dv", 1, 1),
    ("Cvp", 1, N_REF),  # desired piston speed with the friction's preview
    ("Dvp", 1, 1),
    ("c0", 1, 1),
    ("sched", 1, 1),
    ("c_alpha", 1, 1),
    ("slew", 1, 1),
    ("Cap", 1, N_REF),  # desired piston acceleration with the friction's preview
    ("Dap", 1, 1),
    ("fr_form", 1, 1),
    ("t_rev", 1, 1),
    ("env_alpha", 1, 1),
    ("F_c", 1, 1),
    ("inv_vc", 1, 1),
)


def feedforward_tf(p):
    """(num, den) of i_ff0 / theta_ref = G_d / G_p(gp_cem) [A/rad] (Fig 7)."""
    gd_num, gd_den = C.gd_tf(p)
    gp_num, gp_den = C.gp_tf(p)
    return poly_mul(gd_num, gp_den), poly_mul(gd_den, gp_num)


def speed_output(p, preview_s: float = 0.0):
    """(C_v, D_v): desired piston speed [m/s] l_r (d/dt + T_p d^2/dt^2) theta_d = C_v x_ref + D_v theta_ref,
    exact on G_d's state.

    d(theta_d)/dt = C A x + C B u (C B = 0: relative degree 4); Tustin maps the continuous
    output (C A, 0) onto the same discrete state as theta_d, by the output equations of
    :func:`~remsa_tune.models.lti.tustin`. Times l_r: lever angle to piston stroke (eq 11).
    """
    num, den = C.gd_tf(p)
    A, B, Cc, _ = tf2ss(num, den, 2 / p.Ts)
    CA = ca.mtimes(Cc, A)
    _, _, Cv, Dv = tustin(A, B, CA + preview_s * ca.mtimes(CA, A), ca.SX(0), p.Ts)
    return p.l_r * Cv, p.l_r * Dv


def acceleration_output(p, preview_s: float = 0.0):
    """(C_a, D_a): desired piston acceleration [m/s^2] l_r (d^2/dt^2 + T_p d^3/dt^3) theta_d =
    C_a x_ref + D_a theta_ref, exact on G_d's state (as :func:`speed_output`: C A B = C A^2 B =
    C A^3 B = 0 too: G_d has relative degree 4)."""
    num, den = C.gd_tf(p)
    A, B, Cc, _ = tf2ss(num, den, 2 / p.Ts)
    CA2 = ca.mtimes(ca.mtimes(Cc, A), A)
    CA3 = ca.mtimes(CA2, A)
    _, _, Ca, Da = tustin(A, B, CA2 + preview_s * CA3, ca.SX(0), p.Ts)
    return p.l_r * Ca, p.l_r * Da


def smoothing_factor(c_em):
    lo, hi = C.FRICTION_FF_VC_FACTOR
    return lo + (hi - lo) * ca.fmin(ca.fmax(c_em, 0) / C.FRICTION_FF_VC_CEM, 1)


class ModelFollowing(Compensation):
    def design(self, p) -> dict:
        Cv, Dv = speed_output(p, 1 / C.FRICTION_FF_BANDWIDTH)  # H_F's low-pass w_f/(s + w_f) times (1 + s/w_f) is one
        Cvp, Dvp = speed_output(p, C.FRICTION_FF_PREVIEW_S)
        Cap, Dap = acceleration_output(p, C.FRICTION_FF_PREVIEW_S)
        return {
            **C.block_values("ref", C.tustin_tf(C.gd_tf(p), p.Ts)),
            **C.block_values("ff", C.tustin_tf(feedforward_tf(p), p.Ts)),
            **C.block_values("force", C.tustin_tf(C.force_ff_tf(p), p.Ts)),
            "Cv": Cv,
            "Dv": Dv,
            "Cvp": Cvp,
            "Dvp": Dvp,
            "c0": p.gp_cem,
            "sched": p.gp_scheduled,
            "c_alpha": p.Ts / (DAMPING_FILTER_S + p.Ts),
            "slew": FRICTION_SLEW_N_PER_S * p.Ts,
            "Cap": Cap,
            "Dap": Dap,
            "fr_form": p.friction_ff_form,
            "t_rev": FRICTION_REVERSAL_S,
            "env_alpha": p.Ts / (FRICTION_ENVELOPE_S + p.Ts),
            "F_c": p.F_c,
            "inv_vc": 1 / p.v_c,
        }

    @staticmethod
    def friction_slewed(x_fr, v_dp, c, co):
        """friction_ff_form 0: the estimate follows F_c tanh(v / (k v_c)) by at most ``slew`` a tick."""
        f_target = co["F_c"] * ca.tanh(v_dp * co["inv_vc"] / smoothing_factor(c))
        return x_fr + ca.fmin(ca.fmax(f_target - x_fr, -co["slew"]), co["slew"])

    @staticmethod
    def friction_smoothed(x_env, x_ref, theta_ref, v_dp, c, co):
        """friction_ff_form 1: (F_c tanh(v / w), the envelope's next state), w = sqrt((k v_c)^2 + e^2),
        e the envelope of T_r |a| (module docstring)."""
        a_dp = ca.mtimes(co["Cap"], x_ref) + co["Dap"] * theta_ref
        e = x_env + co["env_alpha"] * (co["t_rev"] * ca.fabs(a_dp) - x_env)
        w = ca.sqrt((smoothing_factor(c) / co["inv_vc"]) ** 2 + e**2)
        return co["F_c"] * ca.tanh(v_dp / w), e

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p, f_dist=0):
        # f_dist [N]: a force resisting the motion to cancel besides these (the disturbance observer's)
        # states: G_d, G_d/G_p(c0), the damping filter, the friction estimate, H_F (a cascade: each block
        # is driven by the ones before it only)
        x_ref, x_ff, x_c, x_fr, x_force = x[:N_REF], x[N_REF : N_REF + N_FF], x[N_REF + N_FF], x[N_REF + N_FF + 1], x[N_REF + N_FF + 2 :]
        c = co["c0"] + x_c  # the REmSA damping the step compensates this tick: c_em through DAMPING_FILTER_S
        x_c_next = x_c + co["c_alpha"] * (co["sched"] * (c_em - co["c0"]) - x_c)
        theta_d, x_ref_next = C.block_step(co, "ref", x_ref, theta_ref)
        i_ff0, x_ff_next = C.block_step(co, "ff", x_ff, theta_ref)
        v_d = ca.mtimes(co["Cv"], x_ref) + co["Dv"] * theta_ref  # desired piston speed, 1/w_f ahead (eq 11)
        v_dp = ca.mtimes(co["Cvp"], x_ref) + co["Dvp"] * theta_ref
        f_smooth, x_env_next = self.friction_smoothed(x_fr, x_ref, theta_ref, v_dp, c, co)
        f_slew = self.friction_slewed(x_fr, v_dp, c, co)
        smooth = co["fr_form"] > 0.5
        x_fr_next = ca.if_else(smooth, x_env_next, f_slew)  # form 1: the width's envelope; form 0: the estimate
        force = (c - co["c0"]) * v_d + ca.if_else(smooth, f_smooth, f_slew) + f_dist  # resisting the motion [N]
        i_force, x_force_next = C.block_step(co, "force", x_force, force)
        return theta_d, i_ff0 + i_force, ca.vertcat(x_ref_next, x_ff_next, x_c_next, x_fr_next, x_force_next)


MODE = ModelFollowing(
    "mf",
    C.Structure("mf", N_REF + N_FF + N_FORCE + 2, LAYOUT),
    "model following: G_d reference, G_p^-1 G_d feed-forward, the REmSA damping and seal friction cancelled as piston forces",
    scheduled=True,
)
