"""``remsa-tune demo``: the main job end to end on built-in defaults.

Linear analysis (Fig 5, Fig 6) and HiL simulations (Fig 8) of the nominal model; then the
bench characterisation of section III-A: a closed-loop sweep recorded on the digital twin (hot
oil, seal friction, sensor noise), identified, and compared with the twin's truth (Fig 9); then
robust tuning on the identified model, compared with the paper tuning in a Table 1-style table
and checked on the twin's true plant. Every figure goes to one folder.
"""

from __future__ import annotations

import math
import time
from datetime import datetime
from pathlib import Path

from . import analysis
from .params import Params
from .reports import plots
from .reports.output import run_dir, write_table
from .sim.simulate import Scenario, simulate


def _step(k: int, n: int, text: str) -> float:
    print(f"[{k}/{n}] {text}", flush=True)
    return time.perf_counter()


def run_demo(params: Params, out: str | Path | None = None) -> dict:
    """Run the demo; returns a dict of its figures and file paths."""
    out = run_dir(out or Path("remsa-demo") / datetime.now().strftime("%Y%m%d-%H%M%S"), "demo")
    n = 6
    result: dict = {"folder": out}
    t0 = _step(1, n, "linear analysis: closed-loop bench FRF (Fig 5) and HiL poles (Fig 6)")
    cems = (0.0, 500.0, 1000.0, 1500.0)
    freqs = analysis.default_freqs(params)
    frfs = {m: (freqs, analysis.bench_frf(params, m, 0.0, freqs)) for m in ("none", "inverse", "mf")}
    plots.bode(frfs, out / "bode_fig5.png")
    poles = {m: {c: analysis.hil_poles(params, m, c) for c in cems} for m in ("none", "mf")}
    plots.poles(poles, out / "poles_fig6.png")
    for m in ("none", "mf"):
        for c in cems:
            up = analysis.unstable_poles(poles[m][c])
            txt = ", ".join(f"{p.freq_hz:.2f} Hz (Re {p.real_per_s:+.2f}/s)" for p in up) or "stable"
            print(f"      {plots.LABELS[m]:<16} c_em = {c:6g} N·s/m: {txt}")
    pk = analysis.frf_peak(freqs, frfs["none"][1])
    print(f"      uncompensated bench FRF peak: {pk['db']:+.1f} dB at {pk['freq_hz']:.2f} Hz "
          f"(paper Fig 5: 15 Hz; see the README on this discrepancy)  [{time.perf_counter() - t0:.1f} s]")

    t0 = _step(2, n, "HiL simulation, model following, ISO-B 70 km/h, paper road convention, 20 s (Fig 8)")
    rows = []
    for c in (0.0, 500.0, 1000.0, 1500.0):
        r = simulate(params, Scenario(c_em_N_s_m=c, road_convention="paper"))
        m = r.metrics
        rows.append((c, m))
        if c in (0.0, 1500.0):
            plots.tracking(r, out / f"tracking_fig8_cem{c:g}.png")
            write_table(r.frame(), out / f"history_cem{c:g}.csv", force=False)
        print(f"      c_em = {c:6g} N·s/m: g = {m['fit_ratio_pct']:5.1f} %  (vs G_d ref {m['fit_ratio_gd_pct']:5.1f} %), "
              f"RMS current {m['rms_current_A']:5.2f} A, peak {m['peak_current_A']:5.1f} A")
    print(f"      paper Fig 8: g = 95.5 % at 0 and 75.2 % at 1500 N·s/m  [{time.perf_counter() - t0:.1f} s]")
    result["paper_road"] = rows

    t0 = _step(3, n, "the same scenario on a correctly scaled ISO 8608 class B road")
    r = simulate(params, Scenario(road_convention="iso8608"))
    m = r.metrics
    plots.tracking(r, out / "tracking_iso8608_cem0.png")
    print(f"      RMS road {m['rms_road_mm']:.1f} mm: needs a current peak of {m['peak_current_demand_A']:.0f} A, "
          f"saturated {m['saturated_pct']:.0f} % of the time at ±{params.bench.i_sat:g} A -> g = "
          f"{m['fit_ratio_pct']:.1f} % is not meaningful: this bench cannot run this scenario  "
          f"[{time.perf_counter() - t0:.1f} s]")
    result["iso8608"] = m

    t0 = _step(4, n, "bench characterisation: 30 s closed-loop sweep on the digital twin (hot oil), identification")
    from .identify.fit import FitOptions
    from .identify.workflow import record, run_identify
    from .params import load_params
    from .resources import data_path

    truth = load_params(data_path("truth_hot.toml"))
    sweep = record(truth, out / "sweep_hot_seed10.csv.gz", seed=10)
    held = record(truth, out / "sweep_hot_seed11_lin.csv.gz", seed=11, chirp="lin")
    rep = run_identify(params, [sweep], out, validation_paths=[held], truth=truth, opts=FitOptions(progress=False))
    print(f"      {'parameter':<6} {'start':>11} {'identified':>11} {'truth':>11} {'error':>8}   95 % interval")
    for k, v in rep["parameters"].items():
        print(f"      {k:<6} {params[k]:>11.4g} {v['value']:>11.4g} {rep['truth'][k]:>11.4g} "
              f"{rep['error_pct'][k]:>+7.2f}%   [{v['ci95'][0]:.4g}, {v['ci95'][1]:.4g}]")
    print(f"      fit {rep['fit_pct']:.2f} %, held-out validation fit {rep['validation_fit_pct']:.2f} %; "
          f"identified in {rep['seconds']:.1f} s -> {rep['files']['identified']}  [{time.perf_counter() - t0:.1f} s]")
    result["identify"] = rep

    t0 = _step(5, n, "robust tuning on the identified model (loads 0-1500 N·s/m), checked on the twin's true plant")
    from .optimise.robust import RobustOptions
    from .optimise.workflow import run_robust
    from .twin import effective_params

    ident = load_params(rep["files"]["identified"])
    sn = ident.sensors  # identified from the recording: the tuning must live with that noise
    print(f"      tuning with the identified sensor noise: angle {sn.angle_std_deg:.4g} deg, force {sn.force_std_N:.3g} N "
          f"(std, quantisation included), the identified seal friction F_c = {ident.bench.F_c:.3g} N "
          f"(friction feed-forward) and >= 1 ms of delay margin")
    rob = run_robust(ident, out / "tuning.json", RobustOptions(progress=False), seeds=3,
                     truth=effective_params(truth), report_dir=out / "tuning_report")
    print(f"      {'c_em [kN·s/m]':>13}  {'paper tuning':>22}  {'optimised tuning':>22}  {'optimised, true plant':>22}")
    for c, v in rob["tables"]["optimised"].items():
        p_ = rob["tables"]["paper"][c]
        t_ = rob["tables"]["optimised on truth"].get(c, {})
        print(f"      {c / 1000:>13g}  {p_['fit_ratio_pct_mean']:>8.1f} % {p_['rms_current_A_mean']:>8.2f} A   "
              f"{v['fit_ratio_pct_mean']:>8.1f} % {v['rms_current_A_mean']:>8.2f} A   "
              f"{t_.get('fit_ratio_pct_mean', float('nan')):>8.1f} % {t_.get('rms_current_A_mean', float('nan')):>8.2f} A")
    dms = [m["delay_margin_s"] for m in rob["achieved"]["margins"]]
    print(f"      (g mean over 3 road seeds, paper road convention; delay margin {min(dms) * 1e3:.1f} ms or more at "
          f"every load)  [{time.perf_counter() - t0:.1f} s]")
    result["robust"] = rob

    t0 = _step(6, n, "code generation of the real-time step, and the rig loop over the virtual CAN bus against the twin")
    from .codegen.build import generate
    from .rig.workflow import run_rig
    from .tuning import load_tuning

    from . import gate

    tuning = load_tuning(rob["tuning"])
    report = gate.check(tuning, ident, [0.0, 1500.0])
    gate.require(report)  # the demo deploys only what the deployment gate accepts
    print("      deployment gate passed: " + "; ".join(c.line() for c in report.checks if c.c_em_N_s_m == 0.0))
    build = generate(tuning, ident, out / "build", deployment={**report.as_dict(), "forced": False})
    print(f"      generated {build.manifest['function']} -> {build.library}")
    print(f"      {'c_em [kN·s/m]':>13}  {'simulate (true plant)':>22}  {'rig loop on the twin':>22}  {'median tick work':>16}")
    print(f"      {'':>13}  {'with its sensor noise':>22}")
    rows = []
    for c in (0.0, 500.0, 1000.0, 1500.0):
        sc = Scenario(c_em_N_s_m=c, road_convention="paper", duration_s=10.0)
        sim = simulate(effective_params(truth), Scenario(c_em_N_s_m=c, road_convention="paper", duration_s=10.0),
                       tuning=tuning).metrics
        res = run_rig(tuning, ident, sc, log_path=out / f"rig_cem{c:g}.blf", twin_truth=truth, build_dir=out / "build")
        s = res.summary
        rows.append((c, sim, s))
        print(f"      {c / 1000:>13g}  {sim['fit_ratio_pct']:>8.1f} % {sim['rms_current_A']:>8.2f} A   "
              f"{s['fit_ratio_pct']:>8.1f} % {s['rms_current_A']:>8.2f} A   {s['timing']['work_us_median']:>13.0f} us"
              + ("" if res.reason == "completed" else f"  stopped: {res.reason}"))
    print(f"      (10 s each, lockstep; the twin adds sensor noise and CAN quantisation)  [{time.perf_counter() - t0:.1f} s]")
    result["rig"] = rows
    print(f"figures and time histories in {out}/")
    return result
