"""remsa-tune: hardware-in-the-loop testing of rotary electromagnetic shock absorbers.

The public API, for a notebook or a script (the CLI is a thin layer over it)::

    import remsa_tune as rt

    p = rt.nominal().replace(k_h=2.0e13)                    # parameters (validated)
    r = rt.simulate(p, rt.Scenario(c_em_N_s_m=1500, seed=3))  # a HiL run -> SimResult
    r.metrics["fit_ratio_pct"], r.frame()

Parameters: :class:`Params`, :func:`nominal`, :func:`load_params`, :func:`write_params`.
Scenario and simulation: :class:`Road`, :class:`Scenario`, :func:`simulate`, :class:`SimResult`, :func:`result_warnings`.
Linear analysis: :func:`hil_poles`, :func:`bench_frf`, :func:`analyse`.
Identification: :func:`load_sweep`, :func:`fit_sweeps` (``identify.fit.identify``), :class:`FitOptions`,
:class:`FitResult`, :func:`run_identify` (files in, ``identified.toml`` and figures out).
Robust tuning: :class:`RobustOptions`, :func:`run_robust`, :class:`Tuning`, :func:`load_tuning`.
Code generation: :func:`generate` (-> :class:`Build`). Rig loop: :func:`run_rig`.
Errors: :class:`UserError` (bad input, names the field or file), :class:`InfeasibleError`.

Names are imported on first use, so ``import remsa_tune`` stays fast. (``identify`` and
``optimise`` are the subpackages; their main functions are exported as ``fit_sweeps`` and
``run_robust``.)
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> module that defines it (or (module, name there))
_EXPORTS: dict[str, str | tuple[str, str]] = {
    "Params": "params",
    "nominal": "params",
    "load_params": "params",
    "write_params": "params",
    "Scenario": "scenario",
    "Road": "scenario",
    "simulate": "sim.simulate",
    "SimResult": "sim.simulate",
    "result_warnings": "metrics",
    "fit_ratio_pct": "metrics",
    "hil_poles": "analysis",
    "bench_frf": "analysis",
    "analyse": "analysis",
    "load_sweep": "identify.data",
    "fit_sweeps": ("identify.fit", "identify"),
    "FitOptions": "identify.fit",
    "FitResult": "identify.fit",
    "run_identify": "identify.workflow",
    "RobustOptions": "optimise.robust",
    "run_robust": "optimise.workflow",
    "Tuning": "tuning",
    "load_tuning": "tuning",
    "generate": "codegen.build",
    "Build": "codegen.build",
    "run_rig": "rig.workflow",
    "UserError": "errors",
    "InfeasibleError": "errors",
}

__all__ = [  # the keys of _EXPORTS (a test checks), spelt out for static tools
    "Build",
    "FitOptions",
    "FitResult",
    "InfeasibleError",
    "Params",
    "RobustOptions",
    "Road",
    "Scenario",
    "SimResult",
    "Tuning",
    "UserError",
    "__version__",
    "analyse",
    "bench_frf",
    "fit_ratio_pct",
    "fit_sweeps",
    "generate",
    "hil_poles",
    "load_params",
    "load_sweep",
    "load_tuning",
    "nominal",
    "result_warnings",
    "run_identify",
    "run_rig",
    "run_robust",
    "simulate",
    "write_params",
]


def __getattr__(name: str):
    if name in _EXPORTS:
        where = _EXPORTS[name]
        module, attr = where if isinstance(where, tuple) else (where, name)
        value = getattr(importlib.import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'remsa_tune' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
