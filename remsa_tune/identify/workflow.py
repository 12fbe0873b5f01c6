"""`remsa-tune sweep` and `remsa-tune identify` as library functions (usable from a notebook)."""

from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import numpy as np

from .. import analysis, twin
from ..errors import UserError
from ..params import Params, write_params
from ..reports import plots
from ..reports.output import claim
from .data import check_distinct, load_sweep, write_sweep
from .fit import FIT_MIN_PCT, VALIDATION_DROP_PCT, Z95, FitOptions, _prepare, _prepare_finish, identify, stated_c_em, validate_recording


class ImplausibleIdentification(UserError):
    """The evidence says the fit is plausibly wrong (below the fit threshold, a parameter pushed
    to a bound, a poor validation fit, two parameters the data do not separate, a current scale
    that contradicts K_in): identified.toml is not written unless the user accepts it
    (``accept_implausible``). Exit 1: well-formed input, unusable answer."""

    exit_code = 1

    def __init__(self, reasons: list[str], out_dir: Path):
        self.reasons = reasons
        super().__init__(f"{Path(out_dir) / 'identified.toml'} not written, the identification is plausibly wrong: " + "; ".join(reasons))


def record(
    truth: Params, out: str | Path, seed: int = 0, duration_s: float = 30.0, chirp: str = "log", force: bool = False, c_em: float = 0.0
) -> Path:
    """Record the closed-loop sweep of section III-A on the twin into a sweep file. Its header
    states the conditions (``c_em_N_s_m``, oil temperature) as ``key = value`` lines."""
    out = Path(out)
    claim(out, force)  # refuse before spending time on the run
    df = twin.record_sweep(truth, seed=seed, duration_s=duration_s, chirp=chirp, c_em=c_em)
    eff = twin.effective_params(truth)
    tw = twin.twin_settings(eff)
    comments = [
        f"remsa-tune sweep recorded on the digital twin, {datetime.now().isoformat(timespec='seconds')}",
        (
            f"truth: {truth.source}; oil {tw.oil_temp_C:g} degC -> k_h = {eff.bench.k_h:.6g} N/m^5, "
            f"c_h = {eff.bench.c_h:.6g} N*s/m^5, c_p = {eff.bench.c_p:.6g} N*s/m, F_c = {eff.bench.F_c:.6g} N"
        ),
        f"reference: 0.5 deg {chirp} chirp 1-30 Hz, {duration_s:g} s, Ts = {eff.controller.Ts:g} s, seed {seed}",
        f"c_em_N_s_m = {c_em:g}",
        f"oil_temp_C = {tw.oil_temp_C:g}",
    ]
    return write_sweep(df, out, comments, force=True)


def _warm_imports() -> None:
    """Import the figure's and the spectra's libraries (about 2 s) while the fit runs in C: the
    figure itself imports only what it draws with (the Figure, the SVG writer, the PNG encoder
    are otherwise imported by its first use, after the fit)."""
    try:
        import matplotlib.backends.backend_agg  # noqa: F401
        import matplotlib.backends.backend_svg  # noqa: F401
        import matplotlib.figure  # noqa: F401
        import scipy.signal  # noqa: F401
        from PIL import Image

        Image.preinit()  # (the image formats' plugins, which the first PNG written loads)
    except BaseException:  # the main thread imports them again and reports any failure
        pass


def _frf_spectra(params: Params, sw, truth, c_em: float) -> dict:
    """What the figure draws that the fit does not change: the measured FRFs and the model's at
    the starting parameters (and at the truth), at ``c_em``."""
    from . import frf

    out = {"c_em": c_em, "measured": frf.sweep_frfs(sw), "start": frf.simulated_frfs(params, sw, c_em=c_em)}
    if truth is not None:
        out["truth"] = frf.simulated_frfs(twin.effective_params(truth), sw, c_em=c_em)
    return out


def _frf_figure(params: Params, res, sw, truth, path: Path, name: str, early=None) -> dict:
    """The measured FRFs beside the model's (start, identified, truth), drawn to ``path``.
    ``early``: a future of ``_frf_spectra``, used if it was made at the fitted c_em."""
    from . import frf

    c0 = res.c_em[0]
    pre = early.result() if early is not None else None
    if pre is None or pre["c_em"] != c0:
        pre = _frf_spectra(params, sw, truth, c0)
    models = {"model, starting parameters": pre["start"], "model, identified": frf.simulated_frfs(res.params, sw, c_em=c0)}
    if truth is not None:
        models["model, truth"] = pre["truth"]
    meas = pre["measured"]
    plots.sweep_frf(meas, models, path, title=f"Closed-loop sweep {name} (Fig 9), c_em = {c0:.5g} N*s/m, structure {res.structure}")
    return meas


def run_identify(
    params: Params,
    sweep_paths,
    out_dir: Path,
    *,
    validation_paths=(),
    opts: FitOptions | None = None,
    truth: Params | None = None,
    column_map=None,
    resample: bool = False,
    force: bool = False,
    reference=None,
    accept_implausible: bool = False,
) -> dict:
    """Load, fit, validate; estimate the sensor noise; write identified.toml (with its [sensors]
    table) and the FRF plot into out_dir. Returns the report.

    ``force`` overwrites existing outputs. A plausibly wrong result (``FitResult.implausible``,
    or a validation fit that fails) raises :class:`ImplausibleIdentification` before
    identified.toml is written, unless ``accept_implausible``; then it is written and the reasons
    go into its [meta] and the report's ``warnings``. Recordings that share samples, with each
    other or with a validation recording, are refused."""
    opts = opts or FitOptions()
    if reference is not None:  # checked before any work, whatever the recordings' format (only CAN logs read it)
        from ..inputs import regular_file
        from .formats import parse_reference

        ref = parse_reference(reference)
        if "table" in ref:
            try:
                regular_file(ref["table"], "theta_ref_deg table", max_bytes=None)
            except UserError as exc:
                raise UserError(f"reference {exc}", "reference") from None
    threading.Thread(target=_warm_imports, daemon=True).start()
    kw = {"column_map": column_map, "Ts": params.controller.Ts, "i_sat": params.bench.i_sat, "resample": resample, "reference": reference}
    sweeps = [load_sweep(p, **kw) for p in sweep_paths]
    held = [load_sweep(p, **kw) for p in validation_paths]
    check_distinct(sweeps, held)
    ident_path = claim(Path(out_dir) / "identified.toml", force)
    frf_path = claim(Path(out_dir) / "frf_fig9.png", force)

    def checks(model):
        from .noise import estimate_sensor_noise

        vrep = [validate_recording(model.params, h, opts.c_em) for h in held]
        return vrep, estimate_sensor_noise(model.params, sweeps, model.x0, model.c_em)

    def after_fit(model):  # needs the fitted model only: runs beside identify's intervals
        if held:
            _prepare(())  # the validation's C is built in this thread
        jobs.append(pool.submit(_frf_figure, params, model, sweeps[0], truth, frf_path, Path(sweep_paths[0]).name, early))
        jobs.append(pool.submit(checks, model))

    def spectra():  # beside the base fit, at the c_em the recording states (redone if the fit moves it)
        try:
            return _frf_spectra(params, sweeps[0], truth, stated_c_em(sweeps[0], opts)[0] or 0.0)
        except Exception:  # (a bad input is reported by the fit; the figure then makes its own)
            return None

    jobs: list = []
    with ThreadPoolExecutor(max_workers=2) as pool:  # the figure, the validation and the noise estimate
        _prepare_finish(FitOptions(noise_replicates=0))  # the model loop the spectra run, built in this thread
        early = pool.submit(spectra)
        res = identify(params, sweeps, opts, on_model=after_fit)
        if not jobs:
            after_fit(res)
        figure, checked = jobs
        vrep, sn = checked.result()
        meas = figure.result()
    ident = dataclasses.replace(res.params, sensors=sn.sensors)
    val = [v["fit_pct"] for v in vrep]
    for h, v in zip(held, vrep):
        if v["fit_pct"] < FIT_MIN_PCT:
            res.implausible.append(
                f"{h.path}: validation fit {v['fit_pct']:.1f} % of the lever angle on held-out data "
                f"(the fit itself {min(res.fit_pct):.1f} %): the model does not carry over"
            )
        elif v["fit_pct"] < min(res.fit_pct) - VALIDATION_DROP_PCT:
            res.implausible.append(
                f"{h.path}: validation fit {v['fit_pct']:.1f} % of the lever angle, {min(res.fit_pct) - v['fit_pct']:.1f} "
                f"points below the fit itself: the model does not carry over to held-out data"
            )
    warnings = list(res.implausible)
    warnings += [
        f"{sw.path}: states no c_em_N_s_m and has no force channel; fitted at c_em = 0 (c_p absorbs any REmSA "
        "damping: state it in the recording or as an option)"
        for sw, src in zip(sweeps, res.c_em_source)
        if src == "default"
    ]
    notes = [
        f"{sw.path}: states no c_em; c_em = {c:.5g} +- {Z95 * e['std']:.2g} N*s/m estimated from the load-cell force (eq 10)"
        for sw, src, c, e in zip(sweeps, res.c_em_source, res.c_em, res.c_em_estimate)
        if src == "load cell"
    ]
    if not res.trustworthy:
        warnings.append(
            "the angle residual is not consistent with the sensor noise: the model misses part of the "
            f"bench; the model-error intervals are widened x{res.whiteness['inflation']:.3g} and "
            "the noise intervals are NOT trustworthy"
        )
    if res.implausible and not accept_implausible:
        raise ImplausibleIdentification(res.implausible, out_dir)
    meta = {
        "source": "remsa-tune identify",
        "date": datetime.now().isoformat(timespec="seconds"),
        "recordings": ", ".join(str(p) for p in sweep_paths),
        "c_em_N_s_m": ", ".join(f"{c:.6g}" for c in res.c_em),
        "c_em_source": ", ".join(res.c_em_source),
        "fit_pct": ", ".join(f"{v:.2f}" for v in res.fit_pct),
        "structure": res.selection_reason,
        "sensors": (
            "estimated from the recording (residual floor above "
            f"{next(iter(sn.measured.values()))['band_hz'][0]:g} Hz, quantisation from the values)"
            + (f"; defaults kept: {', '.join(sn.kept_default)}" if sn.kept_default else "")
        ),
    }
    for n in res.free:
        lo, hi = res.ci95[n]
        mlo, mhi = res.ci95_model[n]
        meta[f"ci95_{n}"] = f"[{lo:.6g}, {hi:.6g}]"
        meta[f"ci95_model_{n}"] = f"[{mlo:.6g}, {mhi:.6g}]"
    if warnings:
        meta["warnings"] = "; ".join(warnings)
    if res.implausible:
        meta["accept_implausible"] = "written although plausibly wrong (accept_implausible)"
    write_params(ident, ident_path, meta=meta, force=True)
    f_ref, H_ref, _ = meas["theta_over_ref"]
    k = int(np.argmax(np.abs(H_ref)))
    report = {
        "parameters": {
            n: {
                "value": res.values[n],
                "ci95": res.ci95[n],
                "std": res.std[n],
                "ci95_model": res.ci95_model[n],
                "std_model": res.std_model[n],
            }
            for n in res.free
        },
        "structure": {
            "chosen": res.structure,
            "reason": res.selection_reason,
            "candidates": [{k2: v for k2, v in row.items()} for row in res.selection],
        },
        "fit_pct": res.fit_pct[0] if len(res.fit_pct) == 1 else res.fit_pct,
        "validation_fit_pct": (val[0] if len(val) == 1 else val) if val else None,
        "c_em_N_s_m": res.c_em[0] if len(res.c_em) == 1 else res.c_em,
        "c_em_source": res.c_em_source[0] if len(res.c_em_source) == 1 else res.c_em_source,
        "c_em_load_cell": res.c_em_estimate[0] if len(res.c_em_estimate) == 1 else res.c_em_estimate,
        "notes": notes,
        "correlations": res.correlations,
        "current_scale": res.current_scale,
        "validation": vrep,
        "accepted_implausible": bool(res.implausible),
        "sensors": {**dataclasses.asdict(sn.sensors), "measured": sn.measured, "defaults_kept": sn.kept_default},
        "gp": analysis.gp_report(res.params),
        "whiteness": res.whiteness,
        "intervals_trustworthy": res.trustworthy,
        "warnings": warnings,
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
        report["ci95_model_covers_truth"] = {n: res.ci95_model[n][0] <= eff[n] <= res.ci95_model[n][1] for n in res.free}
        report["truth_sensors"] = dataclasses.asdict(eff.sensors)
    return report
