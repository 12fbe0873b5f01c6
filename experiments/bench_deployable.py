"""Deployable tuning: identify -> optimise -> ONE build -> verify it, as deployed, on plants that are not the model.

The truths are the twin with hot oil (60 degC), 40 N seal friction, a 0.2 ms drive lag and the
sensors of a real rig (angle noise 0.002 deg std, 0.001 deg quantisation, force noise 2 N,
pressures 0.05 bar), and, where the truth file data/truth_variant.toml is there, the same with
structural variants the model does not have. The chain is the user's: a closed-loop sweep recorded
on the twin, identified from scratch (30 % off), robust tuning on the identified model with its
sensor noise, ONE codegen build of that tuning (the self-scheduling step), and that build driven
tick by tick by a separately written bench (``remsa_tune.verify.drive_build``) at c_em 0, 750 and
1500 N*s/m, under c_em switching 0 <-> 1500 at 10 Hz, and under a skyhook-like continuous c_em.
Beside it: builds designed per load (G_p fixed at that load), and the paper tuning's one build.

    python3 experiments/bench_deployable.py [--seeds 3] [--duration 20] [--no-bound] [--peak-max-pct 60 [100 50 ...]]
        [--friction-ff slew [smooth]] [--variant-features] [--compensation mf [preview]] [--rig-leakage 0.004]

The tuning is made under each commanded-peak budget of ``--peak-max-pct`` (% of i_sat; default 60,
optimise's default): the first gets the whole tables, each further one its one build's rows, and
the closing table sets the budgets beside each other (worst g, RMS, commanded peak, time at the limit).
``--friction-ff`` tunes under each form of MF's friction feed-forward in turn (the identified
model's ``compensation.friction_ff_form``: ``slew`` 0, the slew-limited estimate, the default;
``smooth`` 1, the smoothing scheduled on the desired acceleration; ``models/modes/mf.py``).
``--variant-features`` runs the first tuning's one build on the hot twin with each structural
feature of data/truth_variant.toml switched on alone, to show which of them costs the variant its g.
``--compensation mf preview`` also scans the preview's lead on each MF tuning (as ``optimise
--compensation preview`` does, capped at the same commanded peak) and verifies its one build alike.
``--rig-leakage Q`` gives the hot twin (the rig the sweep is recorded on, and the first plant verified)
a pump leakage of Q L/(min*bar) (``[twin] leakage_L_min_bar``; data/truth_variant.toml's is 0.004): the
model has the term (``[bench] C_l``, eq 2), so identification can fit it and the build compensate it.

Prints the tables (worst over seeds where stated) and writes nothing but a temporary folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from tabulate import tabulate

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cem_profile import CemProfile
from remsa_tune.codegen.build import generate
from remsa_tune.errors import InfeasibleError
from remsa_tune.identify.fit import FitOptions
from remsa_tune.identify.workflow import record, run_identify
from remsa_tune.margins import margins_over_loads
from remsa_tune.optimise.preview_lead import choose_lead
from remsa_tune.optimise.robust import RobustOptions, optimise
from remsa_tune.resources import data_path
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning
from remsa_tune.verify import drive_build

LOADS = (0.0, 500.0, 1000.0, 1500.0)
#: --friction-ff names -> compensation.friction_ff_form
FRICTION_FF_FORMS = {"slew": 0.0, "smooth": 1.0}
#: the structural features of data/truth_variant.toml, each the [twin] keys that switch it on
VARIANT_FEATURES = {
    "Stribeck friction with stiction": ("breakaway_force_N", "stribeck_velocity_m_s"),
    "one tick of sensor latency": ("sensor_latency_ticks",),
    "second-order current loop": ("current_loop_hz", "current_loop_damping"),
    "lever backlash": ("backlash_deg",),
    "pressure-dependent leakage": ("leakage_L_min_bar",),
}


def bench_truth(leakage_L_min_bar: float = 0.0) -> P.Params:
    t = P.load_params(data_path("truth_hot.toml")).replace(tau_drive=2e-4)
    assert t.twin is not None
    tw = dataclasses.replace(t.twin, leakage_L_min_bar=leakage_L_min_bar)
    return dataclasses.replace(t, sensors=dataclasses.replace(t.sensors, angle_lsb_deg=0.001), twin=tw)


PROFILES = {
    "c_em 0": CemProfile.constant(0.0),
    "c_em 750": CemProfile.constant(750.0),
    "c_em 1500": CemProfile.constant(1500.0),
    "0 <-> 1500 at 10 Hz": CemProfile("square", 0.0, 1500.0, 0.1),
    "skyhook-like 0-1500": CemProfile("skyhook", 0.0, 1500.0, 0.5),
}


def verify_one_build(folder, truth, seeds, duration_s, per_load=None):
    """Rows: profile -> worst g, mean g, max RMS, max commanded peak, max applied peak, max time at the limit
    [, the per-load build's worst g]. ``per_load``: c_em -> folder of the build designed at that load."""
    rows = []
    for name, prof in PROFILES.items():
        ms = [drive_build(folder, truth, Scenario(cem_profile=prof, duration_s=duration_s, seed=s)) for s in seeds]
        row = [
            name,
            min(m["fit_ratio_pct"] for m in ms),
            float(np.mean([m["fit_ratio_pct"] for m in ms])),
            max(m["rms_current_A"] for m in ms),
            max(m["peak_command_A"] for m in ms),
            max(m["peak_current_A"] for m in ms),
            max(m["saturated_pct"] for m in ms),
        ]
        if per_load is not None:
            f = per_load.get(prof.low_N_s_m) if prof.kind == "constant" else None
            if f is None:
                row += ["—", "—"]
            else:
                g = min(drive_build(f, truth, Scenario(cem_profile=prof, duration_s=duration_s, seed=s))["fit_ratio_pct"] for s in seeds)
                row += [g, row[1] - g]
        rows.append(row)
    return rows


def feature_rows(folder, truth, truths, seeds, duration_s) -> None:
    """The one build on the hot twin with each structural feature of the variant switched on alone."""
    variant = next((t for n, t in truths.items() if n.startswith("structural")), None)
    if variant is None:
        return
    plants = {"none (the hot twin)": truth}
    for name, keys in VARIANT_FEATURES.items():
        plants[name] = dataclasses.replace(truth, twin=dataclasses.replace(truth.twin, **{k: getattr(variant.twin, k) for k in keys}))
    plants["the variant's sensors (angle LSB)"] = dataclasses.replace(truth, sensors=variant.sensors)
    plants["all (the variant)"] = variant
    rows = []
    for name, tr in plants.items():
        r = verify_one_build(folder, tr, seeds, duration_s)
        rows.append(
            [name, min(x[1] for x in r), min(r, key=lambda x: x[1])[0], max(x[3] for x in r), max(x[4] for x in r), max(x[6] for x in r)]
        )
    print("\nthe one build on the hot twin with one structural feature of the variant at a time (worst over profiles and seeds):")
    print(tabulate(rows, ["feature", "worst g [%]", "at", "RMS max [A]", "cmd peak [A]", "at limit [%]"], floatfmt=".2f"))


PER_LOAD_HEAD = ["per-load build worst g [%]", "one - per-load [points]"]
HEAD = ["c_em profile", "worst g [%]", "mean g [%]", "RMS max [A]", "cmd peak [A]", "applied peak [A]", "at limit [%]"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default 20)")
    ap.add_argument("--no-bound", action="store_true", help="skip the optimal-control bound")
    ap.add_argument(
        "--peak-max-pct", type=float, nargs="+", default=[60.0], help="commanded-peak budgets to tune under, %% of i_sat (default 60)"
    )
    ap.add_argument(
        "--friction-ff",
        nargs="+",
        choices=tuple(FRICTION_FF_FORMS),
        default=["slew"],
        help="forms of MF's friction feed-forward to tune under (default slew, the model's default)",
    )
    ap.add_argument("--variant-features", action="store_true", help="the variant's structural features one at a time")
    ap.add_argument(
        "--compensation",
        nargs="+",
        choices=("mf", "preview"),
        default=["mf"],
        help="modes to verify (default mf); preview: the lead scanned on each MF tuning, as optimise --compensation preview does",
    )
    ap.add_argument(
        "--rig-leakage", type=float, default=0.0, metavar="L/(min*bar)", help="pump leakage of the hot twin swept and verified (default 0)"
    )
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    truth = bench_truth(args.rig_leakage)
    leak = f", leaking {args.rig_leakage:g} L/(min*bar)" if args.rig_leakage > 0 else ""
    truths = {f"hot oil, 40 N, 0.2 ms lag, rig sensors{leak}": truth}
    variant = Path(__file__).resolve().parents[1] / "data" / "truth_variant.toml"
    if variant.exists():
        truths[f"structural variant ({variant.name})"] = P.load_params(variant)
    else:
        print(f"(no {variant.name}: the structural-variant plant is not in this checkout)")
    nominal = P.nominal()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sweep = record(truth, Path(tmp) / "sweep.csv", seed=7, duration_s=30.0)
        start = nominal.replace(k_h=nominal.bench.k_h * 0.7, c_h=nominal.bench.c_h * 1.3, c_p=800.0, F_c=28.0)
        rep = run_identify(start, [sweep], Path(tmp), opts=FitOptions(progress=False), truth=truth)
        ident = P.load_params(rep["files"]["identified"])
        print(
            f"identified in {time.perf_counter() - t0:.1f} s: "
            + ", ".join(
                f"{n} {v['value']:.4g} ({rep['error_pct'][n]:+.2f} %)" if rep["error_pct"][n] is not None else f"{n} {v['value']:.4g}"
                for n, v in rep["parameters"].items()
            )
            + f"; structure {rep['structure']['chosen']}"
        )
        trade: list[list] = []
        first = None
        runs = [(pct, form) for pct in args.peak_max_pct for form in args.friction_ff]
        for k, (pct, form) in enumerate(runs):
            t0 = time.perf_counter()
            model = ident.replace(f"{ident.source}, friction feed-forward {form}", friction_ff_form=FRICTION_FF_FORMS[form])
            try:
                tuning, info = optimise(model, RobustOptions(progress=False, peak_command_max_fraction=pct / 100))
            except InfeasibleError as exc:
                print(f"\nunder a commanded peak of {pct:g} % of i_sat, friction feed-forward {form}: {exc}")
                trade.append([pct, form, "(no tuning)", None, None, None, None])
                continue
            first = first or tuning
            print(
                f"\nfriction feed-forward {form}: optimised under a commanded peak of {pct:g} % of i_sat "
                f"({info['peak_command_max_A']:.1f} A) in "
                f"{time.perf_counter() - t0:.1f} s; RMS budget {info['rms_budget_A']:.2f} A; statistical peak budget "
                f"{info['peak_rounds'][-1]['statistical_peak_budget_A']:.1f} A after {len(info['peak_rounds']) - 1} re-solve(s); PID "
                + ", ".join(f"{k} {v:.4g}" for k, v in tuning.pid.items())
            )
            one = generate(tuning, tuning.params_for(), Path(tmp) / f"one{k}", force=True).folder
            full = tuning is first
            per_load = (
                {
                    c: generate(tuning.with_values(scheduled=False, gp_cem=c), model, Path(tmp) / f"load{c:g}", force=True).folder
                    for c in (0.0, 750.0, 1500.0)
                }
                if full
                else None
            )
            if full:
                paper = generate(Tuning.from_params(nominal, "mf", scheduled=True), nominal, Path(tmp) / "paper", force=True).folder
            print(f"one build of tuning {tuning.digest()} ({one}), carrying the identified model; {len(seeds)} seeds x {args.duration:g} s")
            for name, tr in truths.items():
                rows = verify_one_build(one, tr, seeds, args.duration, per_load)
                print(f"\nthe one build ({pct:g} % peak budget, friction feed-forward {form}) on the twin: {name}")
                print(tabulate(rows, HEAD + (PER_LOAD_HEAD if full else []), floatfmt=".2f"))
                if full:
                    base = verify_one_build(paper, tr, seeds, args.duration)
                    print(f"\nthe paper tuning's one build (nominal model, G_p scheduled) on the same twin: {name}")
                    print(tabulate(base, HEAD, floatfmt=".2f"))
                worst = min(r[1] for r in rows)
                summary = [pct, form, name, worst, max(r[3] for r in rows), max(r[4] for r in rows), max(r[6] for r in rows)]
                trade.append(summary)
                print(
                    f"\nverdict ({name}, {pct:g} %, {form}): worst g {worst:.2f} % (target >= 95), max RMS {summary[4]:.2f} A (<= 10), "
                    f"commanded peak {summary[5]:.1f} A (<= 45), at the limit {summary[6]:.3f} % (0)"
                )
            if "preview" in args.compensation:  # the lead on this MF tuning, capped as optimise caps it; ONE build
                pv, scan = choose_lead(model, tuning, (0.0, 750.0, 1500.0), seeds=(0, 1, 2), peak_max_A=info["peak_command_max_A"])
                pv_one = generate(pv, pv.params_for(), Path(tmp) / f"preview{k}", force=True).folder
                pv_per_load = (
                    {
                        c: generate(pv.with_values(scheduled=False, gp_cem=c), pv.params_for(), Path(tmp) / f"pv{c:g}", force=True).folder
                        for c in (0.0, 750.0, 1500.0)
                    }
                    if full
                    else None
                )
                print(f"\npreview: lead {scan['lead_s'] * 1e3:g} ms on tuning {tuning.digest()}; one build {pv.digest()}")
                for name, tr in truths.items():
                    rows = verify_one_build(pv_one, tr, seeds, args.duration, pv_per_load)
                    print(f"\nthe preview's one build ({pct:g} % peak budget, friction feed-forward {form}) on the twin: {name}")
                    print(tabulate(rows, HEAD + (PER_LOAD_HEAD if full else []), floatfmt=".2f"))
                    worst, rms = min(r[1] for r in rows), max(r[3] for r in rows)
                    trade.append([pct, f"{form}, preview", name, worst, rms, max(r[4] for r in rows), max(r[6] for r in rows)])
            if args.variant_features and full:
                feature_rows(one, truth, truths, seeds, args.duration)
        print(
            "\nthe commanded-peak budget and the friction feed-forward against what they cost",
            "(the one build, worst over the profiles and seeds):",
        )
        print(
            tabulate(
                trade,
                ["peak budget [% i_sat]", "friction ff", "twin", "worst g [%]", "RMS max [A]", "cmd peak [A]", "at limit [%]"],
                floatfmt=".2f",
            )
        )
        if first is None:
            return
        tuning = first
    print("\nmargins of the deployed loop on the truth (python-control, friction left out):")
    eff = twin.effective_params(truth)
    for m in margins_over_loads(eff, tuning, LOADS):
        print(
            f"  c_em {m.c_em_N_s_m:6.0f}: gain {m.gain_margin_db:6.2f} dB, phase {m.phase_margin_deg:7.2f} deg, delay "
            f"{m.delay_margin_s * 1e3:6.2f} ms, noise {m.noise_current_A_per_deg:7.1f} A/deg, {m.noise_current_A_per_N:.3f} A/N"
        )
    if not args.no_bound:
        from remsa_tune.optimise.bound import tracking_bound

        print()
        for c in (0.0, 1500.0):
            b = tracking_bound(eff, c, tuning=tuning, seed=0)
            print(
                f"optimal-control bound on the truth at c_em = {c:g}: g = {b['fit_ratio_pct']:.2f} % at "
                f"{b['rms_current_A']:.2f} A RMS over {b['horizon_s']:g} s; the tuning on the same stretch: "
                f"{b['tuning_fit_ratio_pct']:.2f} % at {b['tuning_rms_current_A']:.2f} A"
            )


if __name__ == "__main__":
    main()
