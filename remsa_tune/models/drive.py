"""The drive's current loop: a first-order lag between the commanded and the applied current.

Not in the paper (eq 13 applies the commanded current at once). A real servo drive closes its
own current loop; seen from the 4 kHz controller it is a lag of a fraction of a millisecond:

    tau_drive d(i_m)/dt = i_in - i_m,

with i_in the saturated command (eq 13) held over the step. Over one step Ts it is integrated
exactly:

    i_m[k+1] = a i_m[k] + (1 - a) i_in[k],            a = exp(-Ts / tau_drive),
    mean over the step = i_in[k] + (i_m[k] - i_in[k]) (tau_drive / Ts) (1 - a),

and the bench (eqs 1-3) integrates with that mean current held. With tau_drive = 0 the applied
current is the command (a = 0), exactly the paper's model.
"""

from __future__ import annotations

import casadi as ca


def drive_lag_step(i_m, i_in, tau, Ts):
    """(i_m next [A], mean applied current over the step [A]) of the first-order drive lag."""
    on = tau > 0
    r = ca.fmax(tau, 1e-12) / Ts
    a = ca.if_else(on, ca.exp(-1 / r), 0)
    i_next = a * i_m + (1 - a) * i_in
    i_mean = i_in + ca.if_else(on, (i_m - i_in) * r * (1 - a), 0)
    return i_next, i_mean
