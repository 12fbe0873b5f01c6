"""Symbolic parameter vector: one CasADi symbol per entry of :class:`remsa_tune.params.Params`."""

from __future__ import annotations

import casadi as ca

from ..params import Params


class ParamView:
    """Attribute access (``p.k_h``) to the entries of a parameter vector, symbolic or numeric."""

    def __init__(self, theta):
        names = Params.names()
        if theta.shape[0] != len(names):
            raise ValueError(f"parameter vector has {theta.shape[0]} entries, expected {len(names)}")
        self.theta = theta
        self._index = {n: i for i, n in enumerate(names)}

    def __getattr__(self, name: str):
        try:
            return self.theta[self._index[name]]
        except KeyError:
            raise AttributeError(name) from None

    def with_value(self, **values) -> ParamView:
        """A view in which some entries are replaced (symbolically), e.g. friction switched off."""
        th = ca.vertcat(*[self.theta[i] for i in range(self.theta.shape[0])])
        for k, v in values.items():
            th[self._index[k]] = v
        return ParamView(th)


def theta_symbol() -> ca.SX:
    return ca.SX.sym("theta", len(Params.names()))
