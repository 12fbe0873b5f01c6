"""Deployable tuning: identify -> optimise -> evaluate on a truth the model does not have.

The truth is the twin with hot oil (60 degC), 40 N seal friction, a 0.2 ms drive lag and the
sensors of a real rig (angle noise 0.002 deg std, 0.001 deg quantisation, force noise 2 N,
pressures 0.05 bar). The chain is the user's: a closed-loop sweep recorded on that twin,
identified from scratch (30 % off), robust tuning on the identified model with its sensor
noise, then a time-domain check of the tuning on the truth over c_em 0-1500 N*s/m and seeds,
beside the paper tuning on the same plant, with the margins (python-control) of the deployed
loop and the optimal-control tracking bound of the truth.

    python experiments/bench_deployable.py [--seeds 3] [--no-bound]

Prints the figures (medians over seeds where stated) and writes nothing but a temporary folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.identify.fit import FitOptions
from remsa_tune.identify.workflow import record, run_identify
from remsa_tune.margins import margins_over_loads
from remsa_tune.optimise.robust import RobustOptions, optimise
from remsa_tune.resources import data_path
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning

LOADS = (0.0, 500.0, 1000.0, 1500.0)


def bench_truth() -> P.Params:
    t = P.load_params(data_path("truth_hot.toml")).replace(tau_drive=2e-4)
    return dataclasses.replace(t, sensors=dataclasses.replace(t.sensors, angle_lsb_deg=0.001))


def evaluate(plant, tuning, seeds, noise=None):
    rows = {}
    for c in LOADS:
        ms = [
            simulate(
                plant,
                Scenario(
                    c_em_N_s_m=c,
                    road_convention="paper",
                    seed=s,
                    sensor_noise_deg=None if noise is None else noise[0],
                    sensor_noise_N=None if noise is None else noise[1],
                ),
                tuning=tuning,
            ).metrics
            for s in seeds
        ]
        rows[c] = (
            min(m["fit_ratio_pct"] for m in ms),
            float(np.mean([m["fit_ratio_pct"] for m in ms])),
            float(np.mean([m["rms_current_A"] for m in ms])),
            max(m["saturated_pct"] for m in ms),
        )
    return rows


def show(title, rows):
    print(f"\n{title}\n  c_em [N*s/m]   worst g [%]   mean g [%]   RMS current [A]   saturated max [%]")
    for c, (w, m, r, s) in rows.items():
        print(f"  {c:10.0f}   {w:11.2f}   {m:10.2f}   {r:15.2f}   {s:17.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--no-bound", action="store_true", help="skip the optimal-control bound")
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    truth = bench_truth()
    eff = twin.effective_params(truth)
    nominal = P.nominal()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sweep = record(truth, Path(tmp) / "sweep.csv", seed=7, duration_s=30.0)
        start = nominal.replace(k_h=nominal.bench.k_h * 0.7, c_h=nominal.bench.c_h * 1.3, c_p=800.0, F_c=28.0)
        rep = run_identify(start, [sweep], Path(tmp), opts=FitOptions(progress=False), truth=truth)
        ident = P.load_params(rep["files"]["identified"])
        t_id = time.perf_counter() - t0
    print(
        f"identified in {t_id:.1f} s: "
        + ", ".join(f"{n} {v['value']:.4g} ({rep['error_pct'][n]:+.2f} %)" for n, v in rep["parameters"].items())
    )
    print(
        f"identified sensors: angle std {ident.sensors.angle_std_deg:.5f} deg, force std {ident.sensors.force_std_N:.3f} N; "
        f"truth: {truth.sensors.angle_std_deg:.5f} deg, {truth.sensors.force_std_N:.3f} N"
    )
    t0 = time.perf_counter()
    tuning, info = optimise(ident, RobustOptions(progress=False))
    print(
        f"optimised in {time.perf_counter() - t0:.1f} s; budget {info['rms_budget_A']:.2f} A; PID "
        + ", ".join(f"{k} {v:.4g}" for k, v in tuning.pid.items())
    )
    paper = Tuning.from_params(nominal)
    show("paper tuning on the truth (hot oil, 40 N friction, 0.2 ms lag, rig sensors)", base := evaluate(eff, paper, seeds))
    show("tuning from the identified model, on the truth", tuned := evaluate(eff, tuning, seeds))
    worst = min(v[0] for v in tuned.values())
    ratio = max(v[2] for v in tuned.values()) / max(v[2] for v in base.values())
    print(
        f"\nworst g {worst:.2f} % (target >= 95); max RMS {max(v[2] for v in tuned.values()):.2f} A, "
        f"{ratio:.2f} x the paper tuning's (targets <= 12 A, <= 1.3 x)"
    )
    print("\nmargins of the deployed loop on the truth (python-control, friction left out):")
    for m in margins_over_loads(eff, tuning, LOADS):
        print(
            f"  c_em {m.c_em_N_s_m:6.0f}: gain {m.gain_margin_db:6.2f} dB, phase {m.phase_margin_deg:7.2f} deg, delay "
            f"{m.delay_margin_s * 1e3:6.2f} ms, noise {m.noise_current_A_per_deg:7.1f} A/deg, {m.noise_current_A_per_N:.3f} A/N"
        )
    print("\nfriction compensation compared (the same identified model, on the truth):")
    no_ff = tuning.with_values(model={**tuning.model, "F_c": 0.0})
    t_sl, _ = optimise(ident, RobustOptions(progress=False, friction_linearisation=True))
    t_sl = t_sl.with_values(model={**t_sl.model, "F_c": 0.0})  # its friction only as linearised damping
    for name, tn in (
        ("friction feed-forward (default)", tuning),
        ("the same tuning, feed-forward off", no_ff),
        ("statistical linearisation, no feed-forward", t_sl),
    ):
        rows = evaluate(eff, tn, seeds)
        print(
            f"  {name:<45} worst g {min(v[0] for v in rows.values()):6.2f} %, mean g "
            f"{np.mean([v[1] for v in rows.values()]):6.2f} %, max RMS {max(v[2] for v in rows.values()):5.2f} A"
        )
    # no regression: ideal sensors, no friction, nominal model
    ideal = nominal
    t_ideal, _ = optimise(ideal, RobustOptions(progress=False, sensor_noise=(0.0, 0.0)))
    show("ideal sensors, no friction: nominal tuning on the nominal model", rows := evaluate(ideal, t_ideal, seeds, (0.0, 0.0)))
    print(f"worst g {min(v[0] for v in rows.values()):.2f} % (target: no regression below 97 %)")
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
