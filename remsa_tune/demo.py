"""``remsa-tune demo``: the main job end to end on built-in defaults.

Linear analysis (Fig 5, Fig 6) and HiL simulations (Fig 8) of the nominal model; then the
default campaign (``data/campaign_twin.toml``, ``remsa_tune.campaign``) on the digital twin
(hot oil, seal friction, sensor noise) over the virtual CAN bus: closed-loop sweeps through the
rig loop, identification against the twin's truth (Fig 9), robust tuning on the identified model
with its identified sensor noise and friction (Table 1 style, checked on the twin's true plant),
code generation through the deployment gate, verification runs of the generated code on the
twin, and the campaign's HTML report. Every figure goes to one folder, and every table the
console shows goes to ``summary.md`` there.
"""

from __future__ import annotations

import dataclasses
import os
import time
from datetime import datetime
from pathlib import Path

from . import analysis
from .params import Params, load_params
from .reports import plots
from .reports.output import run_dir, write_table
from .sim.simulate import Scenario, simulate


class _Console:
    """The demo's console: each line printed and kept for summary.md."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def __call__(self, text: str = "") -> None:
        print(text, flush=True)
        self.lines.append(text)


say = _Console()


def _step(k: int, n: int, text: str) -> float:
    say(f"[{k}/{n}] {text}")
    return time.perf_counter()


def run_demo(params: Params, out: str | Path | None = None, bench_interface: str = "virtual") -> dict:
    """Run the demo; returns a dict of its figures and file paths."""
    out = run_dir(out or Path("remsa-demo") / datetime.now().strftime("%Y%m%d-%H%M%S"), "demo")
    say.lines.clear()
    n = 4
    result: dict = {"folder": out}
    t0 = _step(1, n, "linear analysis: closed-loop bench FRF (Fig 5) and HiL poles (Fig 6)")
    cems = (0.0, 500.0, 1000.0, 1500.0)
    freqs = analysis.default_freqs(params)
    frfs = {m: (freqs, analysis.bench_frf(params, m, 0.0, freqs)) for m in ("none", "inverse", "mf")}
    plots.bode(frfs, out / "bode_fig5.png")
    poles = {m: {c: analysis.hil_poles(params, m, c) for c in cems} for m in ("none", "mf")}
    plots.poles(poles, out / "poles_fig6.png")
    for mode in ("none", "mf"):
        for c in cems:
            up = analysis.unstable_poles(poles[mode][c])
            txt = ", ".join(f"{p.freq_hz:.2f} Hz (Re {p.real_per_s:+.2f}/s)" for p in up) or "stable"
            say(f"      {plots.LABELS[mode]:<16} c_em = {c:6g} N·s/m: {txt}")
    pk = analysis.frf_peak(freqs, frfs["none"][1])
    say(
        f"      uncompensated bench FRF peak: {pk['db']:+.1f} dB at {pk['freq_hz']:.2f} Hz "
        f"(paper Fig 5: 15 Hz; see the README on this discrepancy)  [{time.perf_counter() - t0:.1f} s]"
    )

    t0 = _step(2, n, "HiL simulation, model following, ISO-B 70 km/h, paper road convention, 20 s (Fig 8)")
    rows = []
    for c in (0.0, 500.0, 1000.0, 1500.0):
        r = simulate(params, Scenario(c_em_N_s_m=c, road_convention="paper"))
        m = r.metrics
        rows.append((c, m))
        if c in (0.0, 1500.0):
            plots.tracking(r, out / f"tracking_fig8_cem{c:g}.png")
            write_table(r.frame(), out / f"history_cem{c:g}.csv", force=False)
        say(
            f"      c_em = {c:6g} N·s/m: g = {m['fit_ratio_pct']:5.1f} %  (vs G_d ref {m['fit_ratio_gd_pct']:5.1f} %), "
            f"RMS current {m['rms_current_A']:5.2f} A, peak {m['peak_current_A']:5.1f} A"
        )
    say(f"      paper Fig 8: g = 95.5 % at 0 and 75.2 % at 1500 N·s/m  [{time.perf_counter() - t0:.1f} s]")
    result["paper_road"] = rows

    t0 = _step(3, n, "the same scenario on a correctly scaled ISO 8608 class B road")
    r = simulate(params, Scenario(road_convention="iso8608"))
    m = r.metrics
    plots.tracking(r, out / "tracking_iso8608_cem0.png")
    say(
        f"      RMS road {m['rms_road_mm']:.1f} mm: needs a current peak of {m['peak_current_demand_A']:.0f} A, "
        f"saturated {m['saturated_pct']:.0f} % of the time at ±{params.bench.i_sat:g} A -> g = "
        f"{m['fit_ratio_pct']:.1f} % is not meaningful: this bench cannot run this scenario  "
        f"[{time.perf_counter() - t0:.1f} s]"
    )
    result["iso8608"] = m

    t0 = _step(
        4,
        n,
        "the default campaign on the digital twin over the virtual CAN bus (data/campaign_twin.toml): "
        "sweeps, identify, tune, codegen, verification runs, report",
    )
    from .campaign import Campaign, load_campaign
    from .resources import data_path

    spec = load_campaign(data_path("campaign_twin.toml"))
    if bench_interface != spec.bench.interface:
        spec = dataclasses.replace(spec, bench=dataclasses.replace(spec.bench, interface=bench_interface))
    camp = Campaign(spec, out / "campaign")
    recs = camp.run(progress=lambda line: say("    " + line))
    result["campaign"] = recs
    rep = recs["identify"]["outputs"]["report"]
    say(f"      {'parameter':<6} {'identified':>11} {'truth':>11} {'error':>8}   95 % interval")
    for k, v in rep["parameters"].items():
        say(
            f"      {k:<6} {v['value']:>11.4g} {rep['truth'][k]:>11.4g} {rep['error_pct'][k]:>+7.2f}%   "
            f"[{v['ci95'][0]:.5g}, {v['ci95'][1]:.5g}]"
        )
    val = rep.get("validation_fit_pct")
    say(f"      fit {rep['fit_pct']:.2f} %" + (f", held-out validation fit {val:.2f} %" if isinstance(val, float) else ""))
    ident = load_params(recs["identify"]["outputs"]["identified"])
    say(
        f"      tuned with the identified sensor noise: angle {ident.sensors.angle_std_deg:.4g} deg, force "
        f"{ident.sensors.force_std_N:.3g} N (std, quantisation included), and the identified seal friction "
        f"F_c = {ident.bench.F_c:.3g} N (friction feed-forward)"
    )
    tabs = recs["tune"]["outputs"]["tables"]
    say(f"      {'c_em [kN·s/m]':>13}  {'paper tuning':>22}  {'optimised tuning':>22}  {'optimised, true plant':>22}")
    for c, v in tabs["optimised"].items():
        p_, t_ = tabs["paper"][c], tabs.get("optimised on truth", {}).get(c, {})
        say(
            f"      {float(c) / 1000:>13g}  {p_['fit_ratio_pct_mean']:>8.1f} % {p_['rms_current_A_mean']:>8.2f} A   "
            f"{v['fit_ratio_pct_mean']:>8.1f} % {v['rms_current_A_mean']:>8.2f} A   "
            f"{t_.get('fit_ratio_pct_mean', float('nan')):>8.1f} % {t_.get('rms_current_A_mean', float('nan')):>8.2f} A"
        )
    margins = recs["tune"]["outputs"]["achieved"].get("margins", [])
    if margins:
        say(
            f"      delay margin at the drive input: {min(m['delay_margin_s'] for m in margins) * 1e3:.1f} ms or more "
            "at every load (python-control)"
        )
    gate_ok = recs["codegen"]["outputs"]["gate"]["ok"]
    say(f"      deployment gate {'passed' if gate_ok else 'FAILED'}; generated code in {recs['codegen']['outputs']['build']}")
    say(f"      {'c_em [kN·s/m]':>13}  {'predicted (model)':>22}  {'measured on the twin':>22}")
    for name, r in recs.items():
        if name.startswith("verify-"):
            o = r["outputs"]
            pr, me = o["predicted"], o["measured"]
            say(
                f"      {o['c_em_N_s_m'] / 1000:>13g}  {pr['fit_ratio_pct']:>8.1f} % {pr['rms_current_A']:>8.2f} A   "
                f"{me['fit_ratio_pct']:>8.1f} % {me['rms_current_A']:>8.2f} A   {o['reason']}"
            )
    say(f"      campaign report: {recs['report']['outputs']['report']}  [{time.perf_counter() - t0:.1f} s]")
    say(f"figures and time histories in {out}/")
    summary = out / "summary.md"
    tmp = out / "summary.md.tmp"
    tmp.write_text("# remsa-tune demo\n\n```\n" + "\n".join(say.lines) + "\n```\n", encoding="utf-8")
    os.replace(tmp, summary)
    result["summary"] = summary
    return result
