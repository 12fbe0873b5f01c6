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
    every load); ``description``: one line for help texts and reports.
    """

    name: str
    structure: Structure
    description: str
    scheduled: bool = False

    def design(self, p) -> dict:
        raise NotImplementedError

    def reference_and_feedforward(self, x, theta_ref, c_em, co: dict, p):
        raise NotImplementedError
