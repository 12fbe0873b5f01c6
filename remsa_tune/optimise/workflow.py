"""`remsa-tune optimise --robust` as a library function: optimise, check in time domain, report."""

from __future__ import annotations

import dataclasses
import math
import re
from datetime import datetime
from pathlib import Path

import numpy as np

from .. import analysis
from ..params import Params
from ..reports import plots
from ..reports.output import claim, write_text
from ..sim.simulate import Scenario, simulate
from ..tuning import Tuning
from ..verdict import Targets, evaluate, failures, summary_line, table_rows
from .robust import RobustOptions, optimise
from .scenarios import Case, run_cases


def _scenario(opts: RobustOptions, c_em: float, seed: int) -> Scenario:
    return Scenario(
        c_em_N_s_m=c_em,
        road_class=opts.road_class,
        speed_kmh=opts.speed_kmh,
        road_convention=opts.road_convention,
        duration_s=20.0,
        seed=seed,
        sensor_noise_deg=None if opts.sensor_noise is None else opts.sensor_noise[0],
        sensor_noise_N=None if opts.sensor_noise is None else opts.sensor_noise[1],
    )


def _interval(model: Params, name: str):
    """The 95 % interval that identification wrote into the file's [meta] (ci95_<name>), if any."""
    m = re.fullmatch(r"\[\s*([-+0-9.eE]+)\s*,\s*([-+0-9.eE]+)\s*\]", str(model.meta.get(f"ci95_{name}", "")))
    return (float(m.group(1)), float(m.group(2))) if m else None


def robustness_family(plant: Params, model: Params) -> list[tuple[str, Params]]:
    """Plant variants that identification cannot see, around ``plant`` (the truth, or the model):
    drive lag +0 / 0.25 / 0.5 ms, sensor noise x0.5 and x2, seal friction -/+50 %, and k_h and c_h
    at the ends of the model's identified 95 % intervals (when the model file carries them)."""
    out = [(f"drive lag +{lag * 1e3:g} ms", plant.replace(tau_drive=plant.bench.tau_drive + lag)) for lag in (0.0, 2.5e-4, 5e-4)]
    out += [(f"sensor noise x{f:g}", dataclasses.replace(plant, sensors=plant.sensors.scaled(f))) for f in (0.5, 2.0)]
    if plant.bench.F_c > 0:
        out += [(f"friction x{f:g}", plant.replace(F_c=plant.bench.F_c * f)) for f in (0.5, 1.5)]
    for name in ("k_h", "c_h"):
        ci = _interval(model, name)
        if ci:
            out += [
                (f"{name} at its interval's {end} ({v:.4g})", plant.replace(**{name: v}))
                for end, v in (("low end", ci[0]), ("high end", ci[1]))
                if v > 0
            ]
    return out


def _held_out_loads(cems) -> list:
    c = sorted(cems)
    return [0.5 * (a + b) for a, b in zip(c[:-1], c[1:])] or [c[0]]


def _table(results, label) -> dict:
    """c_em -> {mean and worst g, mean RMS current} over the seeds of one label."""
    out: dict[float, list[dict]] = {}
    for r in results:
        if r["label"] != label:
            continue
        out.setdefault(r["c_em_N_s_m"], []).append(r)
    return {
        c: {
            "fit_ratio_pct_mean": float(np.mean([x["fit_ratio_pct"] for x in rs])),
            "fit_ratio_pct_worst": float(np.min([x["fit_ratio_pct"] for x in rs])),
            "rms_current_A_mean": float(np.mean([x["rms_current_A"] for x in rs])),
            "rms_current_A_max": float(np.max([x["rms_current_A"] for x in rs])),
            "peak_command_A_max": _max_of(rs, "peak_command_A", "peak_current_demand_A"),
            "peak_current_A_max": _max_of(rs, "peak_current_A"),
            "saturated_pct_max": float(np.max([x["saturated_pct"] for x in rs])),
            "seeds": [x["seed"] for x in rs],
        }
        for c, rs in sorted(out.items())
    }


def _max_of(rows, *keys):
    """The largest of the first of ``keys`` each row carries (None when no row carries any)."""
    vals = [next((x[k] for k in keys if x.get(k) is not None), None) for x in rows]
    vals = [float(v) for v in vals if v is not None]
    return max(vals) if vals else None


def default_targets(opts: RobustOptions, i_sat_A: float | None = None) -> Targets:
    """The verdict's targets for a robust tuning: the defaults, with the RMS budget, the delay
    margin and (given ``i_sat_A``) the commanded peak the optimiser was given (``rms_max_A``,
    ``delay_margin_min_s``, ``peak_command_max_fraction``)."""
    peak = None if i_sat_A is None else opts.peak_command_max_fraction * i_sat_A
    return Targets(rms_current_max_A=opts.rms_max_A, delay_margin_min_ms=opts.delay_margin_min_s * 1e3, peak_command_max_A=peak)


def peak_table(tables: dict) -> list[dict]:
    """Per tuned load: the applied (``peak_current_A``) and commanded (``peak_command_A``) peak
    current of the optimised tuning, worst over the seeds, with the paper tuning's beside it."""
    out = []
    for c, v in tables.get("optimised", {}).items():
        p = tables.get("paper", {}).get(c, {})
        out.append(
            {
                "c_em_N_s_m": c,
                "peak_current_A": v.get("peak_current_A_max"),
                "peak_command_A": v.get("peak_command_A_max"),
                "saturated_pct": v.get("saturated_pct_max"),
                "paper": {
                    "peak_current_A": p.get("peak_current_A_max"),
                    "peak_command_A": p.get("peak_command_A_max"),
                    "saturated_pct": p.get("saturated_pct_max"),
                },
            }
        )
    return out


def tuning_verdict(tables: dict, margins: list[dict], targets: Targets, robustness: dict | None = None) -> dict:
    """The verdict (``verdict.evaluate``) of a robust tuning: each tuned load on its worst seed
    (worst g, largest RMS, commanded peak and time at the limit, the delay margin there), each
    held-out load likewise; the plant variants identification cannot see are judged on g, RMS
    and time at the limit in ``robustness`` (reported, not part of ``pass``)."""
    # Margins.as_dict writes an infinite margin (no gain crossover) as None
    dm = {m["c_em_N_s_m"]: (math.inf if m.get("delay_margin_s") is None else m["delay_margin_s"]) for m in margins}

    def row(c, v, label=None):
        return {
            "c_em_N_s_m": c,
            "label": label,
            "fit_ratio_pct": v["fit_ratio_pct_worst"],
            "rms_current_A": v.get("rms_current_A_max", v.get("rms_current_A_mean")),
            "peak_command_A": v.get("peak_command_A_max"),
            "saturated_pct": v.get("saturated_pct_max"),
            "delay_margin_s": dm.get(c),
        }

    loads = [row(c, v) for c, v in tables["optimised"].items()]
    loads += [row(c, v, f"{c:g} N·s/m (held out)") for c, v in tables.get("optimised held-out", {}).items()]
    out = evaluate(loads, targets)
    if robustness:
        rob = evaluate(
            [
                {
                    "label": name,
                    "fit_ratio_pct": v["fit_ratio_pct_worst"],
                    "rms_current_A": v["rms_current_A_max"],
                    "saturated_pct": v["saturated_pct_max"],
                }
                for name, v in robustness.items()
            ],
            targets,
        )
        out["robustness"] = rob["per_load"]
        out["robustness_pass"] = rob["pass"]
    return out


def run_robust(
    model: Params,
    out_path: str | Path,
    opts: RobustOptions | None = None,
    *,
    seeds: int = 5,
    truth: Params | None = None,
    scheduler: str | None = None,
    report_dir: str | Path | None = None,
    force: bool = False,
    bound: bool = True,
    targets: Targets | None = None,
) -> dict:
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
    family = robustness_family(truth if truth is not None else model, model)
    cases += [Case(pl, tuning, _scenario(opts, c, s), f"robustness: {name}") for name, pl in family for c in tuned for s in s_t[:2]]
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
        "peak_current": peak_table(tables),
        "peak_check": {k: info[k] for k in ("peak_command_max_A", "saturated_max_pct", "peak_rounds", "peak_current")},
    }
    if truth is not None:
        achieved["worst_fit_ratio_pct_on_truth"] = min(v["fit_ratio_pct_worst"] for v in tables["optimised on truth"].values())
    from ..margins import margins_over_loads

    achieved["margins"] = [m.as_dict() for m in margins_over_loads(model, tuning, tuned)]
    achieved["robustness"] = {
        lab[len("robustness: ") :]: {
            "fit_ratio_pct_worst": min(v["fit_ratio_pct_worst"] for v in t.values()),
            "rms_current_A_max": max(v["rms_current_A_mean"] for v in t.values()),
            "saturated_pct_max": max(v["saturated_pct_max"] for v in t.values()),
        }
        for lab, t in tables.items()
        if lab.startswith("robustness: ")
    }
    achieved["sensor_noise"] = info["sensor_noise"]
    targets = (targets or default_targets(opts, model.bench.i_sat)).resolved(model.bench.i_sat)
    verdict = tuning_verdict(tables, achieved["margins"], targets, achieved["robustness"])
    if bound:  # how far from the physical limit: the optimal-control bound over 1 s of the same demand
        from .bound import tracking_bound

        plant = truth if truth is not None else model
        achieved["tracking_bound"] = [
            tracking_bound(plant, c, tuning=tuning, horizon_s=1.0, seed=0, road_convention=opts.road_convention)
            for c in sorted({min(tuned), max(tuned)})
        ]
    tuning = tuning.with_values(
        scenarios={
            "c_em_N_s_m": tuned,
            "held_out_c_em_N_s_m": held,
            "seeds": s_t,
            "held_out_seeds": s_h,
            "road_class": opts.road_class,
            "speed_kmh": opts.speed_kmh,
            "road_convention": opts.road_convention,
            "duration_s": 20.0,
            "plant_variants_kh_ch": [list(v) for v in opts.variants],
        },
        objective={
            "kind": opts.objective,
            "rms_ratio_max": opts.rms_ratio,
            "rms_budget_A": info["rms_budget_A"],
            "peak_command_max_fraction": opts.peak_command_max_fraction,
            "peak_command_max_A": info["peak_command_max_A"],
            "saturated_max_pct": opts.saturated_max_pct,
            "delay_margin_min_s": opts.delay_margin_min_s,
            "sensor_noise": info["sensor_noise"],
            "current_weight": opts.current_weight,
            "variant_weight": opts.variant_weight,
            "min_damping": opts.min_damping,
            "scheduled": opts.scheduled,
            "created": datetime.now().isoformat(timespec="seconds"),
            "model": model.source,
        },
        achieved=achieved,
        baseline={"tables": {k: {f"{c:g}": v for c, v in t.items()} for k, t in tables.items()}},
    )
    tuning.write(out_path, force=True)
    files = write_report(model, paper, tuning, tables, report_dir, opts, truth, verdict)
    return {
        "verdict": verdict,
        "tuning": out_path,
        "report": files,
        "achieved": achieved,
        "tables": tables,
        "peak_current": achieved["peak_current"],
        "optimiser": info,
        "pid": tuning.pid,
        "gd": tuning.gd,
        "scheduled": tuning.scheduled,
        "gp_cem": tuning.gp_cem,
    }


def verdict_markdown(verdict: dict) -> list[str]:
    """The verdict as the report's first section (markdown lines)."""
    head, rows = table_rows(verdict)
    lines = ["## Verdict", "", f"**{'PASS' if verdict['pass'] else 'FAIL'}** — {summary_line(verdict)}", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    lines += ["", "Each load on its worst seed; — : not measured there (the delay margin is computed on the tuned loads only)."]
    if "robustness" in verdict:
        miss = failures({"per_load": verdict["robustness"]})
        lines += [
            "",
            "Plant variants identification cannot see (not part of the verdict): "
            + ("every one meets the g, RMS and saturation targets." if not miss else "; ".join(miss) + "."),
        ]
    return lines + [""]


def write_report(model, paper, tuning, tables, folder: Path, opts, truth=None, verdict: dict | None = None) -> dict:
    """Table 1-style comparison, tracking plots (Fig 8 / Fig 13) and the Bode plot (Fig 5)."""
    folder = Path(folder)
    files = {}
    for c in (min(opts.cems), max(opts.cems)):
        r = simulate(model, _scenario(opts, c, 0), tuning=tuning)
        files[f"tracking_cem{c:g}"] = plots.tracking(
            r,
            folder / f"tracking_optimised_cem{c:g}.png",
            title=f"optimised tuning: g = {r.metrics['fit_ratio_pct']:.1f} %",
            plant=plots.plant_label(model),
            i_sat_A=model.bench.i_sat,
            peak_target_A=verdict["targets"]["peak_command_max_A"] if verdict else None,
        )
    freqs = analysis.default_freqs(model)
    frfs = {}
    for lab, tun in (("paper MF", paper), ("optimised MF", tuning)):
        for c in (min(opts.cems), max(opts.cems)):
            plant, mdl = tun.plant(model), tun.model_params(model, at_load=c)
            frfs[f"{lab}, c_em = {c:g} N·s/m"] = (freqs, analysis.bench_frf(plant, "mf", c, freqs, model=mdl))
    files["bode"] = plots.bode(
        frfs, folder / "bode_fig5_tuning.png", title="Closed-loop bench θ_l/θ_l,ref (Fig 5), tunings", plant=plots.plant_label(model)
    )
    lines = [
        "# Robust tuning report",
        "",
        f"Model: `{model.source}`; scenario ISO-{opts.road_class} {opts.speed_kmh:g} km/h, "
        f"{opts.road_convention} road convention, 20 s; figures are means (worst) over the seeds.",
        "",
        *(verdict_markdown(verdict) if verdict else []),
        "## Table 1 style: paper tuning beside the optimised tuning",
        "",
        "| c_em [kN·s/m] | paper: RMS current [A] | paper: g [%] | paper: peak applied / commanded [A] "
        "| optimised: RMS current [A] | optimised: g [%] | optimised: peak applied / commanded [A] |",
        "|---|---|---|---|---|---|---|",
    ]

    def pk(v):
        a, b = v.get("peak_current_A_max"), v.get("peak_command_A_max")
        return "—" if a is None or b is None else f"{a:.1f} / {b:.1f}"

    for c, v in tables["optimised"].items():
        p = tables["paper"].get(c, {})
        lines.append(
            f"| {c / 1000:g} | {p.get('rms_current_A_mean', float('nan')):.2f} | "
            f"{p.get('fit_ratio_pct_mean', float('nan')):.1f} ({p.get('fit_ratio_pct_worst', float('nan')):.1f}) | {pk(p)} | "
            f"{v['rms_current_A_mean']:.2f} | {v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f}) | {pk(v)} |"
        )
    lim = tuning.limits
    if lim:
        lines += [
            "",
            f"The tuning was made under a commanded peak of at most {100 * lim['peak_command_max_fraction']:g} % of i_sat "
            f"({lim['peak_command_max_A']:.1f} A) and at most {lim['saturated_max_pct']:g} % of the time at the drive limit; "
            "the deployment gate holds its build to the same.",
        ]
    lines += ["", "Held-out loads and seeds (not tuned on):", "", "| c_em [kN·s/m] | RMS current [A] | g [%] |", "|---|---|---|"]
    for c, v in tables["optimised held-out"].items():
        lines.append(f"| {c / 1000:g} | {v['rms_current_A_mean']:.2f} | {v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f}) |")
    if truth is not None:
        lines += [
            "",
            f"On the true plant `{truth.source}`:",
            "",
            "| c_em [kN·s/m] | paper g [%] | optimised RMS [A] | optimised g [%] |",
            "|---|---|---|---|",
        ]
        held_note = False
        for c, v in tables["optimised on truth"].items():
            p = tables.get("paper on truth", {}).get(c)
            if p is None:
                held_note = True
            paper_g = f"{p['fit_ratio_pct_mean']:.1f}" if p else "—¹"
            lines.append(
                f"| {c / 1000:g}{'' if p else ' (held out)'} | {paper_g} | {v['rms_current_A_mean']:.2f} | "
                f"{v['fit_ratio_pct_mean']:.1f} ({v['fit_ratio_pct_worst']:.1f}) |"
            )
        if held_note:
            lines += ["", "¹ The paper's tuning is run on the tuned loads only; held-out loads test the optimised tuning between them."]
    ach = tuning.achieved
    sn = ach.get("sensor_noise", {})
    lines += [
        "",
        "## Margins at the drive input (python-control, on the model; friction left out)",
        "",
        f"Sensor noise assumed: angle {sn.get('angle_std_deg', float('nan')):.4g} deg, force "
        f"{sn.get('force_std_N', float('nan')):.4g} N (std, quantisation included).",
        "",
        "| c_em [kN·s/m] | gain margin [dB] | phase margin [deg] | delay margin [ms] | noise current [A/deg] | noise current [A/N] |",
        "|---|---|---|---|---|---|",
    ]
    for m in ach.get("margins", []):

        def f(v, scale=1.0, fmt=".2f"):
            return "∞" if v is None else format(v * scale, fmt)

        lines.append(
            f"| {m['c_em_N_s_m'] / 1000:g} | {f(m['gain_margin_db'])} | {f(m['phase_margin_deg'])} | "
            f"{f(m['delay_margin_s'], 1e3)} | {f(m['noise_current_A_per_deg'], fmt='.1f')} | "
            f"{f(m['noise_current_A_per_N'], fmt='.3f')} |"
        )
    from ..margins import phase_margin_note

    lines += [f"\n{n}" for n in (phase_margin_note(m) for m in ach.get("margins", [])) if n]
    lines += [
        "",
        f"## Robustness: plant variants identification cannot see (on {'the truth' if truth is not None else 'the model'}, "
        "tuned loads x 2 seeds)",
        "",
        "| variant | worst g [%] | max RMS current [A] | max saturated [%] |",
        "|---|---|---|---|",
    ]
    for name, v in ach.get("robustness", {}).items():
        lines.append(f"| {name} | {v['fit_ratio_pct_worst']:.1f} | {v['rms_current_A_max']:.2f} | {v['saturated_pct_max']:.2f} |")
    if ach.get("tracking_bound"):
        lines += [
            "",
            f"## Distance to the physical limit (on {'the truth' if truth is not None else 'the model'})",
            "",
            "The optimal-control bound: the best g any current sequence within ±i_sat reaches over the same 1 s "
            "of stroke demand, with full preview (`remsa_tune/optimise/bound.py`). A causal controller sees no "
            "preview: the gap is mostly the lag of G_d and of the loop, not the bench.",
            "",
            "| c_em [kN·s/m] | bound g [%] | bound RMS [A] | tuning g, same 1 s [%] | tuning RMS [A] | gap [points] |",
            "|---|---|---|---|---|---|",
        ]
        for b in ach["tracking_bound"]:
            lines.append(
                f"| {b['c_em_N_s_m'] / 1000:g} | {b['fit_ratio_pct']:.2f} | {b['rms_current_A']:.2f} | "
                f"{b['tuning_fit_ratio_pct']:.2f} | {b['tuning_rms_current_A']:.2f} | "
                f"{b['fit_ratio_pct'] - b['tuning_fit_ratio_pct']:.2f} |"
            )
    lines += [
        "",
        "## The tuning",
        "",
        "- PID: " + ", ".join(f"{k} = {v:.4g}" for k, v in tuning.pid.items()),
        "- G_d: " + ", ".join(f"{k} = {v:.5g}" for k, v in tuning.gd.items()),
        f"- G_p: {'scheduled on the commanded c_em' if tuning.scheduled else f'built at c_em = {tuning.gp_cem:g} N·s/m'}",
        "",
        "Figures: " + ", ".join(f"`{Path(p).name}`" for p in files.values()),
    ]
    files["report_md"] = write_text(folder / "report.md", "\n".join(lines) + "\n", force=True)  # run_robust checked force
    return files
