"""`remsa-tune optimise --robust` as a library function: optimise, check in time domain, report."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import numpy as np

from .. import analysis
from ..params import Params
from ..reports import plots
from ..reports.output import claim, write_text
from ..sim.simulate import Scenario, simulate
from ..tuning import Tuning
from .robust import RobustOptions, optimise
from .scenarios import Case, run_cases


def _scenario(opts: RobustOptions, c_em: float, seed: int) -> Scenario:
    return Scenario(c_em_N_s_m=c_em, road_class=opts.road_class, speed_kmh=opts.speed_kmh,
                    road_convention=opts.road_convention, duration_s=20.0, seed=seed,
                    sensor_noise_deg=opts.sensor_noise[0], sensor_noise_N=opts.sensor_noise[1])


def _held_out_loads(cems) -> list:
    c = sorted(cems)
    return [0.5 * (a + b) for a, b in zip(c[:-1], c[1:])] or [c[0]]


def _table(results, label) -> dict:
    """c_em -> {mean and worst g, mean RMS current} over the seeds of one label."""
    out = {}
    for r in results:
        if r["label"] != label:
            continue
        out.setdefault(r["c_em_N_s_m"], []).append(r)
    return {c: {"fit_ratio_pct_mean": float(np.mean([x["fit_ratio_pct"] for x in rs])),
                "fit_ratio_pct_worst": float(np.min([x["fit_ratio_pct"] for x in rs])),
                "rms_current_A_mean": float(np.mean([x["rms_current_A"] for x in rs])),
                "saturated_pct_max": float(np.max([x["saturated_pct"] for x in rs])),
                "seeds": [x["seed"] for x in rs]} for c, rs in sorted(out.items())}


def run_robust(model: Params, out_path: str | Path, opts: RobustOptions | None = None, *, seeds: int = 5,
               truth: Params | None = None, scheduler: str | None = None, report_dir: str | Path | None = None,
               force: bool = False) -> dict:
    """Optimise on ``model``; evaluate (Dask map) on the tuned loads/seeds, on held-out loads and
    seeds, and on ``truth`` if given; write tuning.json and the report. Returns the summary."""
    opts = opts or RobustOptions()
    out_path = claim(out_path, force)
    report_dir = Path(report_dir) if report_dir else out_path.with_name(out_path.stem + "_report")
    if (report_dir / "report.md").exists() and not force:
        claim(report_dir / "report.md", force)  # refuse before spending minutes on the run
    tuning, info = optimise(model, opts)
    report_dir.mkdir(parents=True, exist_ok=True)
    paper = Tuning.from_params(model, "mf", scheduled=False)
    tuned, held = list(opts.cems), _held_out_loads(opts.cems)
    s_t, s_h = list(range(seeds)), list(range(100, 100 + seeds))
    cases = [Case(model, tuning, _scenario(opts, c, s), "optimised") for c in tuned for s in s_t]
    cases += [Case(model, tuning, _scenario(opts, c, s), "optimised held-out") for c in held for s in s_h]
    cases += [Case(model, paper, _scenario(opts, c, s), "paper") for c in sorted({0.0, *tuned}) for s in s_t]
    if truth is not None:
        cases += [Case(truth, tuning, _scenario(opts, c, s), "optimised on truth") for c in sorted(tuned + held) for s in s_t]
        cases += [Case(truth, paper, _scenario(opts, c, s), "paper on truth") for c in tuned for s in s_t]
    results = run_cases(cases, scheduler=scheduler, progress=opts.progress)
    tables = {lab: _table(results, lab) for lab in dict.fromkeys(c.label for c in cases)}
    base_rms = tables["paper"][0.0]["rms_current_A_mean"] if 0.0 in tables["paper"] else float("nan")
    achieved = {
        "worst_fit_ratio_pct_tuned": min(v["fit_ratio_pct_worst"] for v in tables["optimised"].values()),
        "worst_fit_ratio_pct_held_out": min(v["fit_ratio_pct_worst"] for v in tables["optimised held-out"].values()),
        "max_rms_current_A": max(v["rms_current_A_mean"] for v in tables["optimised"].values()),
        "baseline_rms_current_A_cem0": base_rms,
        "max_rms_ratio_to_baseline_cem0": max(v["rms_current_A_mean"] for v in tables["optimised"].values()) / base_rms,
        "expected_linear": info["expected"],
    }
    if truth is not None:
        achieved["worst_fit_ratio_pct_on_truth"] = min(v["fit_ratio_pct_worst"] for v in tables["optimised on truth"].values())
    tuning = tuning.with_values(
        scenarios={"c_em_N_s_m": tuned, "held_out_c_em_N_s_m": held, "seeds": s_t, "held_out_seeds": s_h,
                   "road_class": opts.road_class, "speed_kmh": opts.speed_kmh, "road_convention": opts.road_convention,
                   "duration_s": 20.0, "plant_variants_kh_ch": [list(v) for v in opts.variants]},
        objective={"kind": opts.objective, "rms_ratio_max": opts.rms_ratio, "current_weight": opts.current_weight,
                   "variant_weight": opts.variant_weight, "min_damping": opts.min_damping, "scheduled": opts.scheduled,
                   "created": datetime.now().isoformat(timespec="seconds"), "model": model.source},
        achieved=achieved, baseline={"tables": {k: {f"{c:g}": v for c, v in t.items()} for k, t in tables.items()}})
    tuning.write(out_path, force=True)
    files = write_report(model, paper, tuning, tables, report_dir, opts, truth)
    return {"tuning": out_path, "report": files, "achieved": achieved, "tables": tables, "optimiser": info,
            "pid": tuning.pid, "gd": tuning.gd, "scheduled": tuning.scheduled, "gp_cem": tuning.gp_cem}


def write_report(model, paper, tuning, tables, folder: Path, opts, truth=None) -> dict:
    """Table 1-style comparison, tracking plots (Fig 8 / Fig 13) and the Bode plot (Fig 5)."""
    folder = Path(folder)
    files = {}
    for c in (min(opts.cems), max(opts.cems)):
        r = simulate(model, _scenario(opts, c, 0), tuning=tuning)
        files[f"tracking_cem{c:g}"] = plots.tracking(r, folder / f"tracking_optimised_cem{c:g}.png",
                                                     title=f"optimised tuning: g = {r.metrics['fit_ratio_pct']:.1f} %",
                                                     plant=plots.plant_label(model))
    freqs = analysis.default_freqs(model)
    frfs = {}
    for lab, tun in (("paper MF", paper), ("optimised MF", tuning)):
        for c in (min(opts.cems), max(opts.cems)):
            plant, mdl = tun.plant(model), tun.model_params(model, c)
            frfs[f"{lab}, c_em={c:g}"] = (freqs, analysis.bench_frf(plant, "mf", c, freqs, model=mdl))
    files["bode"] = plots.bode(frfs, folder / "bode_fig5_tuning.png", title="Closed-loop bench θ_l/θ_l,ref (Fig 5), tunings",
                               plant=plots.plant_label(model))
    lines = ["# Robust tuning report", "", f"Model: `{model.source}`; scenario ISO-{opts.road_class} {opts.speed_kmh:g} km/h, "
             f"{opts.road_convention} road convention, 20 s; figures are means (worst) over the seeds.", "",
             "## Table 1 style: paper tuning beside the optimised tuning", "",
             "| c_em [kN·s/m] | paper: RMS current [A] | paper: g [%] | optimised: RMS current [A] | optimised: g [%] |",
             "|---|---|---|---|---|"]
    for c, v in tables["optimised"].items():
        p = tables["paper"].get(c, {})
        lines.append(f"| {c / 1000:g} | {p.get('rms_current_A_mean', float('nan')):.2f} | "
                     f"{p.get('fit_ratio_pct_mean', float('nan')):.1f} ({p.get('fit_ratio_pct_worst', float('nan')):.1f}) | "
                     f"{v['rms_current_A_mean']:.2f} | {v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f}) |")
    lines += ["", "Held-out loads and seeds (not tuned on):", "", "| c_em [kN·s/m] | RMS current [A] | g [%] |", "|---|---|---|"]
    for c, v in tables["optimised held-out"].items():
        lines.append(f"| {c / 1000:g} | {v['rms_current_A_mean']:.2f} | {v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f}) |")
    if truth is not None:
        lines += ["", f"On the true plant `{truth.source}`:", "", "| c_em [kN·s/m] | paper g [%] | optimised RMS [A] | optimised g [%] |",
                  "|---|---|---|---|"]
        for c, v in tables["optimised on truth"].items():
            p = tables.get("paper on truth", {}).get(c, {})
            lines.append(f"| {c / 1000:g} | {p.get('fit_ratio_pct_mean', float('nan')):.1f} | {v['rms_current_A_mean']:.2f} | "
                         f"{v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f}) |")
    lines += ["", "## The tuning", "", "- PID: " + ", ".join(f"{k} = {v:.4g}" for k, v in tuning.pid.items()),
              "- G_d: " + ", ".join(f"{k} = {v:.5g}" for k, v in tuning.gd.items()),
              f"- G_p: {'scheduled on the commanded c_em' if tuning.scheduled else f'built at c_em = {tuning.gp_cem:g} N·s/m'}",
              "", "Figures: " + ", ".join(f"`{Path(p).name}`" for p in files.values())]
    files["report_md"] = write_text(folder / "report.md", "\n".join(lines) + "\n", force=True)  # run_robust checked force
    return files
