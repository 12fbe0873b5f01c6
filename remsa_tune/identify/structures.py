"""The model structures identification chooses among (``fit.identify``): extra free parameters on top
of ``FitOptions.free``. A module of its own, with no imports, so that the command line lists them
without loading the fit."""

from __future__ import annotations

STRUCTURES: dict[str, tuple[str, ...]] = {
    "base": (),
    "lag": ("tau_drive",),
    "vc": ("v_c",),
    "lag+vc": ("tau_drive", "v_c"),
    "leak": ("C_l",),  # the pump's internal leakage (eq 2)
    "lag+leak": ("tau_drive", "C_l"),
}
