"""Mode "preview": model-predictive reference shaping on top of MF (issue 16).

In a HiL test the road is a test input, so the stroke demand of the next few milliseconds is
known up to the REmSA's force. The step receives the road samples ahead, [w_k, ..., w_{k+H}]
(H = ``N_PREVIEW`` ticks) and a "preview valid" flag, as its vector input ``road_preview``. The
HiL step (``models.hil``) predicts the stroke reference theta_ref at k, k+1, ..., k+H+1 by
integrating the SAME quarter car and road (``hil.vehicle_step``) from the current vehicle state with
those samples, holding the measured load-cell force F_p; this mode then feeds MF (G_d, the
G_p^-1 G_d feed-forward, the damping and friction forces; ``modes.mf``, unchanged) with the
predicted reference ``preview_lead_s`` ahead instead of the current one. The lead cancels G_d's and
the loop's lag: the bench then follows theta_ref itself, not G_d theta_ref.

The lead is interpolated linearly between ticks (weights ``lead_w`` on the H+2 predictions), so it
is a continuous tuning parameter (``gd.preview_lead_s``) bounded by the horizon. With a lead of 0,
or with the valid flag at 0 (a road file that ended, a gap), the step is causal MF exactly: the
fallback never holds the last command.
"""

from __future__ import annotations

import casadi as ca

from .. import control as C
from . import mf
from .base import Compensation

#: the horizon [ticks] of road samples the step takes ahead (4 ms at 4 kHz); the lead
#: (``preview_lead_s``) can use up to N_PREVIEW + 1 ticks of it.
N_PREVIEW = 16
N_REFS = N_PREVIEW + 2  # theta_ref at k .. k+H+1


class Preview(Compensation):
    def design(self, p) -> dict:
        lead = ca.fmin(ca.fmax(p.preview_lead_s / p.Ts, 0), N_REFS - 1)  # [ticks]
        w = ca.horzcat(*(ca.fmax(0, 1 - ca.fabs(j - lead)) for j in range(N_REFS)))
        return {**mf.MODE.design(p), "lead_w": w}

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p):
        if theta_ref.numel() == 1:  # no preview given (a sweep's reference): causal MF
            th = theta_ref
        else:  # [theta_ref at k .. k+H+1, valid]
            refs, valid = theta_ref[:N_REFS], theta_ref[N_REFS]
            th = valid * ca.mtimes(co["lead_w"], refs) + (1 - valid) * refs[0]
        return mf.MODE.reference_and_feedforward(x, th, c_em, co, p)


MODE = Preview(
    "preview",
    C.Structure("preview", mf.MODE.structure.n_mode, C.Layout(*mf.LAYOUT.fields, ("lead_w", 1, N_REFS))),
    "MF fed with the stroke reference predicted preview_lead_s ahead from the road samples ahead (falls back to MF)",
    scheduled=True,
    n_preview=N_PREVIEW,
)
