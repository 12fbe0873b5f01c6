"""Mode "preview": model-predictive reference shaping on top of MF (issue 16, docs/preview.md).

In a HiL test the road is a test input, so the stroke demand of the next few milliseconds is
known up to the REmSA's force. The step receives the road samples ahead, [w_k, ..., w_{k+H}]
(H = ``N_PREVIEW`` ticks) and a "preview valid" flag, as its vector input ``road_preview``. The
HiL step (``models.hil.preview_controller``) runs a predictor beside the real-time quarter car: the
SAME quarter car and road (``hil.vehicle_step``) driven by those samples and by the force of a
bench that follows (``hil.followed_force``), and hands this mode the stroke references
theta_ref(k) + [theta_q(k+j) - theta_q(k)], j = 0 .. H+1. This mode then feeds MF (G_d, the
G_p^-1 G_d feed-forward, the damping and friction forces; ``modes.mf``, unchanged) with the
reference ``preview_lead_s`` ahead instead of the current one. The lead cancels G_d's and the
loop's lag: the bench then follows theta_ref itself, not G_d theta_ref.

The lead is interpolated linearly between ticks (weights ``lead_w`` on the H+2 references), so it
is a continuous tuning parameter (``[compensation] preview_lead_s``) bounded by the horizon. With a
lead of 0 the step is causal MF with its feed-forward clipped to the budget FF_BUDGET_A; with the
valid flag at 0 (a road file that ended, a gap, a preview withdrawn) it fades to causal MF, the MF
law of the same tuning exactly, the budget fading out with the preview: the fallback never holds the
last command, and a step with no preview loses nothing against MF. The step fades the preview out over FADE_S
once the flag drops (and in over FADE_S at the start), the reference moving from the one ahead to
the current one.

With ``[compensation] dist_observer`` = 1 the step also cancels, through MF's H_F, the disturbance
force a Kalman filter estimates from the measured angle and load-cell force (``models.observer``,
run by ``models.hil``; handed in as ``f_dist``), and the budget then holds with or without the
preview. With 0 (the default) the step is the one without the observer, exactly.
"""

from __future__ import annotations

import casadi as ca

from .. import control as C
from .. import observer
from . import mf
from .base import Compensation

#: the horizon [ticks] of road samples the step takes ahead (4 ms at 4 kHz); the lead
#: (``preview_lead_s``) can use up to N_PREVIEW + 1 ticks of it.
N_PREVIEW = 16
N_REFS = N_PREVIEW + 2  # theta_ref at k .. k+H+1
#: the time [s] over which the step fades the preview in (at the start) and out (when it is lost):
#: G_p^-1 G_d passes a step of its input through at once (its Tustin form has a direct term), so
#: switching from the reference ahead to the current one in one tick is a current spike (70 A, at the
#: drive's limit, for a 2 ms lead at the end of a road file), and so is a linear fade (35 A: G_p^-1
#: G_d carries the bench's hydraulic mode in its numerator and rings on a kink of its input); a
#: smootherstep fade (C2) over FADE_S is not.
FADE_S = 0.05
#: the feed-forward current [A] the step commands at most (the share of the 45 A commanded-peak budget
#: that the PID's 2-3 A leave; at most the drive's i_sat). The commanded peaks on the twin are
#: feed-forward: G_p^-1 G_d's and the friction's edge at a velocity reversal, and MF's own start and
#: c_em-switch transients (experiments/diagnose_preview.py, docs/preview.md). The clip holds while
#: the preview is valid and fades out with it (``budget``): with no preview the step is MF.
FF_BUDGET_A = 42.0


#: with the preview, MF's seal-friction feed-forward F_c tanh(v / (k v_c)) is this many times sharper
#: (k divided by it): the reference ahead places the velocity reversals where the bench has them, so
#: the smoothing that a causal MF needs is not needed (measured, docs/preview.md). It fades with the
#: preview, as the budget does: with no preview the step is MF's.
FRICTION_SHARPEN = 2.0


#: the disturbance observer's cancelled force is clipped to this [N] (``observer.cancelled_force``):
#: a few times the twins' seal friction (40 N). H_F passes 0.006 A/N at 1 Hz but 1.4 A/N above
#: 500 Hz (nominal bench), so the current is bounded by the budget FF_BUDGET_A instead: with the
#: observer on it holds on the whole feed-forward with or without the preview
OBSERVER_FORCE_MAX_N = 150.0


def budget(i_ff, co, weight):
    """The feed-forward held to the budget ``co["i_budget"]``, by ``weight`` (0..1): 1 clips, 0 leaves
    MF's. The weight is 1 while the preview is valid and fades out with it (the fade's smootherstep),
    so a step that never had a preview (withdrawn from the first tick, or a causal reference) is MF
    exactly, the same law as the MF tuning: the budget comes with the preview, as its lead does."""
    return i_ff + weight * (ca.fmin(ca.fmax(i_ff, -co["i_budget"]), co["i_budget"]) - i_ff)


#: the force in the prediction: "model" (the REmSA force of a bench that follows, see
#: ``hil.followed_force``) or "measured" (the load cell's F_p held over the horizon)
PREVIEW_FORCE = "model"


class Preview(Compensation):
    def design(self, p) -> dict:
        lead = ca.fmin(ca.fmax(p.preview_lead_s / p.Ts, 0), N_REFS - 1)  # [ticks]
        w = ca.horzcat(*(ca.fmax(0, 1 - ca.fabs(j - lead)) for j in range(N_REFS)))
        budget_A = ca.fmin(FF_BUDGET_A, p.i_sat)
        obs = {"obs_L": ca.SX.zeros(observer.NX, observer.NY), "obs_on": p.dist_observer, "obs_fmax": OBSERVER_FORCE_MAX_N}
        return {**mf.MODE.design(p), "lead_w": w, "fade": p.Ts / FADE_S, "i_budget": budget_A, "sharpen": FRICTION_SHARPEN, **obs}

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p, f_dist=0):
        x_mf, a = x[:-1], x[-1]  # a: how much of the preview the step uses (0..1, rate-limited)
        if theta_ref.numel() == 1:  # no preview given (a sweep's reference): causal MF, exactly
            th, a_next, held = theta_ref, a, 0
        else:  # [theta_ref at k .. k+H+1, valid]
            refs, valid = theta_ref[:N_REFS], theta_ref[N_REFS]
            s = a**3 * (10 - 15 * a + 6 * a**2)  # smootherstep: the fade's first two derivatives start and end at 0
            th = s * ca.mtimes(co["lead_w"], refs) + (1 - s) * refs[0]
            a_next = ca.fmin(ca.fmax(a + co["fade"] * (2 * valid - 1), 0), 1)
            held = ca.fmax(valid, s)  # the budget: on while the preview is valid, fading out with it
        co = {**co, "inv_vc": co["inv_vc"] * (1 + (co["sharpen"] - 1) * held)}  # the friction's sharpening, with the preview
        theta_d, i_ff, x_next = mf.MODE.reference_and_feedforward(x_mf, th, c_em, co, p, f_dist)
        held_ff = held if theta_ref.numel() == 1 else ca.fmax(held, co["obs_on"])  # the observer keeps the budget on
        return theta_d, budget(i_ff, co, held_ff), ca.vertcat(x_next, a_next)


MODE = Preview(
    "preview",
    C.Structure(
        "preview",
        mf.MODE.structure.n_mode + 1,
        C.Layout(
            *mf.LAYOUT.fields,
            ("lead_w", 1, N_REFS),
            ("fade", 1, 1),
            ("i_budget", 1, 1),
            ("sharpen", 1, 1),
            ("obs_L", observer.NX, observer.NY),  # the Kalman gain (observer.fill_gain: not an expression of theta)
            ("obs_on", 1, 1),
            ("obs_fmax", 1, 1),
        ),
    ),
    "MF fed with the stroke reference predicted preview_lead_s ahead from the road samples ahead (falls back to MF)",
    scheduled=True,
    n_preview=N_PREVIEW,
    preview_force=PREVIEW_FORCE,
    observer=True,
)
