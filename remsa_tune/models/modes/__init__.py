"""The registry of compensation modes: each mode is one module that declares its blocks
(:class:`~remsa_tune.models.control.Structure`), its design from the model parameters and its
part of the real-time step (:class:`Compensation`). A new mode is a new module here plus one
line below; every consumer (simulation, analysis, tuning, codegen, the rig, the CLI) reads the
modes from this registry.
"""

from __future__ import annotations

from . import inverse, mf, none, preview
from .base import Compensation

REGISTRY: dict[str, Compensation] = {m.name: m for m in (none.MODE, inverse.MODE, mf.MODE, preview.MODE)}

__all__ = ["REGISTRY", "Compensation"]
