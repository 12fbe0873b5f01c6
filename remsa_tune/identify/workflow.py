"""`remsa-tune sweep` and `remsa-tune identify` as library functions (usable from a notebook)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np

from .. import analysis, twin
from ..params import Params, write_params
from ..reports import plots
from ..reports.output import claim
from . import frf
from .data import load_sweep, write_sweep
from .fit import FitOptions, identify, validate


def record(truth: Params, out: str | Path, seed: int = 0, duration_s: float = 30.0, chirp: str = "log",
           force: bool = False) -> Path:
    """Record the closed-loop sweep of section III-A on the twin into a sweep file."""
    out = Path(out)
    claim(out, force)  # refuse before spending time on the run
    df = twin.record_sweep(truth, seed=seed, duration_s=duration_s, chirp=chirp)
    eff = twin.effective_params(truth)
    comments = [f"remsa-tune sweep recorded on the digital twin, {datetime.now().isoformat(timespec='seconds')}",
                f"truth: {truth.source}; oil {eff.twin.oil_temp_C:g} degC -> k_h = {eff.bench.k_h:.6g} N/m^5, "
                f"c_h = {eff.bench.c_h:.6g} N*s/m^5, c_p = {eff.bench.c_p:.6g} N*s/m, F_c = {eff.bench.F_c:.6g} N",
                f"reference: 0.5 deg {chirp} chirp 1-30 Hz, {duration_s:g} s, Ts = {eff.controller.Ts:g} s, seed {seed}"]
    return write_sweep(df, out, comments, force=True)


def run_identify(params: Params, sweep_paths, out_dir: Path, *, validation_paths=(), opts: FitOptions | None = None,
                 truth: Params | None = None, column_map=None, resample: bool = False, force: bool = False) -> dict:
    """Load, fit, validate; write identified.toml and the FRF plot into out_dir. Returns the report."""
    opts = opts or FitOptions()
    kw = dict(column_map=column_map, Ts=params.controller.Ts, i_sat=params.bench.i_sat, resample=resample)
    sweeps = [load_sweep(p, **kw) for p in sweep_paths]
    held = [load_sweep(p, **kw) for p in validation_paths]
    ident_path = claim(Path(out_dir) / "identified.toml", force)
    frf_path = claim(Path(out_dir) / "frf_fig9.png", force)
    res = identify(params, sweeps, opts)
    val = [validate(res.params, h, opts.c_em) for h in held]
    meta = {"source": "remsa-tune identify", "date": datetime.now().isoformat(timespec="seconds"),
            "recordings": ", ".join(str(p) for p in sweep_paths),
            "fit_pct": ", ".join(f"{v:.2f}" for v in res.fit_pct)}
    for n in res.free:
        lo, hi = res.ci95[n]
        meta[f"ci95_{n}"] = f"[{lo:.6g}, {hi:.6g}]"
    write_params(res.params, ident_path, meta=meta, force=True)
    meas = frf.sweep_frfs(sweeps[0])
    models = {}
    for label, p in (("model, starting parameters", params), ("model, identified", res.params)):
        models[label] = frf.simulated_frfs(p, sweeps[0], c_em=opts.c_em)
    if truth is not None:
        eff = twin.effective_params(truth)
        models["model, truth"] = frf.simulated_frfs(eff, sweeps[0], c_em=opts.c_em)
    plots.sweep_frf(meas, models, frf_path, title=f"Closed-loop sweep {Path(sweep_paths[0]).name} (Fig 9)")
    f_ref, H_ref, _ = meas["theta_over_ref"]
    k = int(np.argmax(np.abs(H_ref)))
    report = {
        "parameters": {n: {"value": res.values[n], "ci95": res.ci95[n], "std": res.std[n]} for n in res.free},
        "fit_pct": res.fit_pct[0] if len(res.fit_pct) == 1 else res.fit_pct,
        "validation_fit_pct": (val[0] if len(val) == 1 else val) if val else None,
        "gp": analysis.gp_report(res.params),
        "whiteness": res.whiteness,
        "residual_rms": res.residual_rms,
        "initial_states": res.x0,
        "iterations": res.iterations,
        "seconds": res.seconds,
        "measured_frf_peak": {"freq_hz": float(f_ref[k]), "db": float(20 * np.log10(np.abs(H_ref[k])))},
        "files": {"identified": ident_path, "frf_png": frf_path},
    }
    if truth is not None:
        eff = twin.effective_params(truth)
        report["truth"] = {n: eff[n] for n in res.free}
        report["error_pct"] = {n: 100 * (res.values[n] / eff[n] - 1) if eff[n] else None for n in res.free}
        report["ci95_covers_truth"] = {n: res.ci95[n][0] <= eff[n] <= res.ci95[n][1] for n in res.free}
    return report
