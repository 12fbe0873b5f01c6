"""Coverage of the identification intervals when the model is not exactly the bench.

Two twins, over noise seeds:

* **variant**: the hot-oil truth with an unmodelled 0.2 ms drive lag (``tau_drive``), another
  friction smoothing speed (v_c = 5 mm/s; the model starts at 2 mm/s) and a coarser angle
  quantisation (0.001 deg); the twin also integrates with 4 RK4 substeps, the model with 1;
* **matched**: the hot-oil truth as the model assumes it.

Each recording is fitted from 30 % off the truth (k_h, c_h, c_p, F_c) with the structure chosen
automatically (``FitOptions(structure="auto")``). Printed per seed: the structure chosen, the
errors, and whether the noise (closed-loop Monte Carlo) and model-error (Newey-West, widened when
the residual is not consistent with the sensor noise) 95 % intervals cover the truth; then the
coverage per parameter and, on the matched twin, the width of the model-error intervals
relative to the noise ones (the target: at most 3x). ``--base`` also fits the base structure
alone (the model without the lag and with v_c fixed), the situation of the issue.

    python experiments/identify_coverage.py [--seeds 10] [--first 100] [--duration 30] [--twin variant|matched]
                                            [--base] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
from pathlib import Path

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.identify import data
from remsa_tune.identify.fit import DEFAULT_FREE, FitOptions, identify
from remsa_tune.resources import data_path


def variant_truth() -> P.Params:
    t = P.load_params(data_path("truth_hot.toml")).replace(tau_drive=2e-4, v_c=0.005)
    return dataclasses.replace(t, sensors=dataclasses.replace(t.sensors, angle_lsb_deg=0.001))


def matched_truth() -> P.Params:
    return P.load_params(data_path("truth_hot.toml"))


def start_from(eff: P.Params) -> P.Params:
    """30 % off the truth; the lag and v_c at the model's defaults (0 and 2 mm/s)."""
    return P.nominal().replace(k_h=0.7 * eff["k_h"], c_h=1.3 * eff["c_h"], c_p=0.7 * eff["c_p"], F_c=1.3 * eff["F_c"])


def run_seed(truth: P.Params, seed: int, duration_s: float, structure: str, folder: Path) -> dict:
    eff = twin.effective_params(truth)
    path = data.write_sweep(
        twin.record_sweep(truth, seed=seed, duration_s=duration_s), folder / f"s{seed}.csv", ["c_em_N_s_m = 0"], force=True
    )
    sw = data.load_sweep(path, Ts=eff.controller.Ts, i_sat=eff.bench.i_sat)
    r = identify(start_from(eff), [sw], FitOptions(progress=False, structure=structure))
    row = {
        "seed": seed,
        "structure": r.structure,
        "trusted": bool(r.trustworthy),
        "inflation": r.whiteness["inflation"],
        "fit_pct": r.fit_pct[0],
        "seconds": r.seconds,
        "params": {},
    }
    for n in r.free:
        tv = eff[n]
        row["params"][n] = {
            "value": r.values[n],
            "truth": tv,
            "error_pct": 100 * (r.values[n] / tv - 1) if tv else None,
            "noise_covers": bool(r.ci95[n][0] <= tv <= r.ci95[n][1]),
            "model_covers": bool(r.ci95_model[n][0] <= tv <= r.ci95_model[n][1]),
            "width_ratio": r.std_model[n] / r.std[n] if r.std[n] else None,
        }
    return row


def summary(rows: list[dict]) -> dict:
    names = sorted({n for r in rows for n in r["params"]}, key=lambda n: (n not in DEFAULT_FREE, n))
    out = {}
    for n in names:
        rs = [r["params"][n] for r in rows if n in r["params"]]
        out[n] = {
            "seeds": len(rs),
            "noise_covers": sum(p["noise_covers"] for p in rs),
            "model_covers": sum(p["model_covers"] for p in rs),
            "width_ratio_median": statistics.median(p["width_ratio"] for p in rs if p["width_ratio"]),
            "width_ratio_max": max(p["width_ratio"] for p in rs if p["width_ratio"]),
            "abs_error_pct_median": statistics.median(abs(p["error_pct"]) for p in rs if p["error_pct"] is not None),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=100)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--twin", choices=("variant", "matched"), default="variant")
    ap.add_argument("--base", action="store_true", help="fit the base structure only (no lag, v_c fixed)")
    ap.add_argument("--json", help="append the per-seed rows to this JSON file")
    args = ap.parse_args()
    truth = variant_truth() if args.twin == "variant" else matched_truth()
    structure = "base" if args.base else "auto"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first, args.first + args.seeds):
            row = run_seed(truth, seed, args.duration, structure, Path(tmp))
            rows.append(row)
            cells = "  ".join(
                f"{n} {p['error_pct']:+.2f}% {'N' if p['noise_covers'] else '-'}{'M' if p['model_covers'] else '-'} x{p['width_ratio']:.2f}"
                for n, p in row["params"].items()
            )
            print(
                f"seed {seed}: {row['structure']:<7} fit {row['fit_pct']:.2f} %  trusted {row['trusted']!s:<5} "
                f"{row['seconds']:.0f} s  {cells}",
                flush=True,
            )
    if args.json:
        p = Path(args.json)
        old = json.loads(p.read_text()) if p.exists() else []
        p.write_text(
            json.dumps(old + [{"twin": args.twin, "structure": structure, "duration_s": args.duration, **r} for r in rows], indent=1)
        )
    print(
        f"\n{args.twin} twin, {len(rows)} seeds of {args.duration:g} s, structure {structure}; "
        "95 % intervals covering the truth (noise | model error), model-error width / noise width:"
    )
    for n, s in summary(rows).items():
        print(
            f"  {n:<10} {s['noise_covers']:>2}/{s['seeds']} | {s['model_covers']:>2}/{s['seeds']}   "
            f"width x{s['width_ratio_median']:.2f} median, x{s['width_ratio_max']:.2f} max   "
            f"|error| {s['abs_error_pct_median']:.3f} % median"
        )


if __name__ == "__main__":
    main()
