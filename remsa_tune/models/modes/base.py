"""What a compensation mode declares (see the registry in ``models.modes``)."""

from __future__ import annotations

from dataclasses import dataclass

from ..control import Structure


@dataclass(frozen=True)
class Compensation:
    """One compensation mode of the position controller.

    ``design(p)`` gives the mode's coefficients (a dict of the ``structure.layout`` fields) from
    the model parameters ``p`` (a :class:`~remsa_tune.models.symbols.ParamView`);
    ``reference_and_feedforward(x, theta_ref, c_em, co, p)`` is the mode's part of one Ts step:
    (theta_d [rad], i_ff [A], x_next) from its states x, the stroke reference theta_ref [rad], the
    REmSA damping c_em [N*s/m] commanded this tick, and its unpacked coefficients ``co``.
    ``scheduled``: whether the mode can design itself from the c_em of each tick (one build for
    every load); ``description``: one line for help texts and reports. ``n_preview``: how many
    road samples ahead the step takes (0: causal; H > 0: the step's road input is the vector
    [w_k .. w_{k+H}, preview valid] and the mode's theta_ref is the vector of predicted references
    [theta_ref at k .. k+H+1, preview valid], see ``models.hil``).
    """

    name: str
    structure: Structure
    description: str
    scheduled: bool = False
    n_preview: int = 0
    #: the force the preview's prediction applies to the quarter car: "measured" (F_p held) or
    #: "model" (the force of a bench that follows, ``hil.followed_force``)
    preview_force: str = "measured"
    #: whether the step runs the disturbance observer (``models.observer``) and hands the mode its
    #: force to cancel (``f_dist`` of reference_and_feedforward; the tuning's dist_observer switches it)
    observer: bool = False

    def design(self, p) -> dict:
        raise NotImplementedError

    def reference_and_feedforward(self, x, theta_ref, c_em, co: dict, p):
        raise NotImplementedError
