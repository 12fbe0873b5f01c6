"""Mode "none": the PID alone on the stroke reference (the sweep's and the paper's baseline)."""

from __future__ import annotations

import casadi as ca

from ..control import Layout, Structure
from .base import Compensation


class NoCompensation(Compensation):
    def design(self, p) -> dict:
        return {}

    def reference_and_feedforward(self, x, theta_ref, c_em, co, p):
        return theta_ref, ca.SX(0), x


MODE = NoCompensation("none", Structure("none", 0, Layout()), "PID on the stroke reference, no compensation")
