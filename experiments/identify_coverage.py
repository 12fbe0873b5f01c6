"""Coverage of the identification intervals: the twin recording matrix, and noise seeds.

**matrix** (the default; issue 15 item 3): twin sweeps (``twin.record_sweep``, the `sweep`
command's recording) with the friction smoothing v_c of 0.5, 1, 2 and 5 mm/s, the seal friction
F_c of 0, 40 and 80 N (``--fc`` changes the list) and the REmSA damping c_em of 0, 500 and
1500 N*s/m, each written with its ``c_em_N_s_m`` header and without it (then c_em comes from the
load-cell force). Each is identified from the nominal parameters (what `remsa-tune identify`
starts from) with the automatic structure choice, as `identify` does without --force: a case
passes when nothing refuses it (no contradicting c_em, no implausible reason). Printed: one row
per case (structure, c_em and its source, errors, which intervals cover the truth), then the
refusals and the coverage: per parameter, over all (case, parameter) pairs, and the cases whose
every parameter is covered.

    python experiments/identify_coverage.py [--duration 10] [--fc 0,40,80] [--seed 7] [--json out.json]

**seeds** (``--seeds N``): two twins, over noise seeds:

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

    python experiments/identify_coverage.py --seeds 10 [--first 100] [--duration 30] [--twin variant|matched]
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
from remsa_tune.errors import UserError
from remsa_tune.identify import data
from remsa_tune.identify.fit import DEFAULT_FREE, Z95, FitOptions, identify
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


V_C_MM_S = (0.5, 1.0, 2.0, 5.0)
C_EM = (0.0, 500.0, 1500.0)


def matrix_cases(f_c=(0.0, 40.0, 80.0), v_c=V_C_MM_S, c_em=C_EM, header=(True, False)):
    return [
        {"v_c": v / 1000, "F_c": f, "c_em": c, "header": h, "seed": k}
        for k, (v, f, c, h) in enumerate((v, f, c, h) for v in v_c for f in f_c for c in c_em for h in header)
    ]


def matrix_case(case: dict, folder: Path, duration_s: float, seed0: int = 7, start: P.Params | None = None) -> dict:
    """Record one twin sweep of the matrix and identify it as `remsa-tune identify` does."""
    truth = matched_truth().replace(v_c=case["v_c"], F_c=case["F_c"])
    eff = twin.effective_params(truth)
    seed = seed0 + case["seed"] // 2  # the pair with and without the header: one recording
    df = twin.record_sweep(truth, seed=seed, duration_s=duration_s, c_em=case["c_em"])
    head = [f"c_em_N_s_m = {case['c_em']:g}"] if case["header"] else []
    path = data.write_sweep(df, folder / f"m{case['seed']}.csv", head, force=True)
    sw = data.load_sweep(path, Ts=eff.controller.Ts, i_sat=eff.bench.i_sat)
    row = {**case, "seed": seed, "refused": None, "params": {}}
    try:
        r = identify(start or P.nominal(), [sw], FitOptions(progress=False))
    except UserError as exc:
        row["refused"] = str(exc)
        return row
    if r.implausible:
        row["refused"] = "; ".join(r.implausible)
    est = r.c_em_estimate[0]
    row.update(
        structure=r.structure,
        c_em_used=r.c_em[0],
        c_em_source=r.c_em_source[0],
        c_em_load_cell=est["value"] if est else None,
        c_em_covers=bool(est and abs(est["value"] - case["c_em"]) <= Z95 * est["std"]),
        fit_pct=r.fit_pct[0],
        seconds=r.seconds,
        trusted=bool(r.trustworthy),
    )
    for n in r.free:
        tv = eff[n]
        row["params"][n] = {
            "value": r.values[n],
            "truth": tv,
            "error_pct": 100 * (r.values[n] / tv - 1) if tv else None,
            "noise_covers": bool(r.ci95[n][0] <= tv <= r.ci95[n][1]),
            "model_covers": bool(r.ci95_model[n][0] <= tv <= r.ci95_model[n][1]),
        }
    return row


def matrix_summary(rows: list[dict]) -> dict:
    done = [r for r in rows if r["params"]]
    pairs = [p for r in done for p in r["params"].values()]
    out = {
        "cases": len(rows),
        "refused": sum(r["refused"] is not None for r in rows),
        "pairs": len(pairs),
        "noise_covers": sum(p["noise_covers"] for p in pairs),
        "model_covers": sum(p["model_covers"] for p in pairs),
        "cases_all_model_covered": sum(all(p["model_covers"] for p in r["params"].values()) for r in done),
        "c_em_estimates": sum(r["c_em_load_cell"] is not None for r in done),
        "c_em_covers": sum(r["c_em_covers"] for r in done),
        "per_parameter": {},
    }
    for n in sorted({n for r in done for n in r["params"]}, key=lambda n: (n not in DEFAULT_FREE, n)):
        ps = [r["params"][n] for r in done if n in r["params"]]
        out["per_parameter"][n] = {
            "cases": len(ps),
            "noise_covers": sum(p["noise_covers"] for p in ps),
            "model_covers": sum(p["model_covers"] for p in ps),
        }
    return out


def print_matrix_row(r: dict) -> None:
    head = f"v_c {r['v_c'] * 1000:>3g} mm/s  F_c {r['F_c']:>3g} N  c_em {r['c_em']:>5g} {'header' if r['header'] else 'none  '}"
    if not r["params"]:
        print(f"{head}  REFUSED: {r['refused']}", flush=True)
        return

    def cell(n, p):
        cover = ("N" if p["noise_covers"] else "-") + ("M" if p["model_covers"] else "-")
        return f"{n} {p['error_pct']:+.2f}% {cover}" if p["error_pct"] is not None else f"{n} {p['value']:.3g} {cover}"

    cells = "  ".join(cell(n, p) for n, p in r["params"].items())
    cem = f"c_em {r['c_em_used']:.5g} ({r['c_em_source']})"
    refused = f"  REFUSED: {r['refused']}" if r["refused"] else ""
    print(f"{head}  {r['structure']:<6} fit {r['fit_pct']:.2f} %  {cem:<28} {r['seconds']:5.1f} s  {cells}{refused}", flush=True)


def print_matrix_summary(s: dict) -> None:
    print(
        f"\n{s['cases']} cases, {s['refused']} refused (identify without --force); 95 % intervals covering the truth, "
        f"(case, parameter) pairs: noise {s['noise_covers']}/{s['pairs']} ({100 * s['noise_covers'] / max(s['pairs'], 1):.1f} %), "
        f"model error {s['model_covers']}/{s['pairs']} ({100 * s['model_covers'] / max(s['pairs'], 1):.1f} %); "
        f"cases with every parameter covered (model error): {s['cases_all_model_covered']}/{s['cases'] - s['refused']}; "
        f"c_em from the load cell within its 95 % interval: {s['c_em_covers']}/{s['c_em_estimates']}"
    )
    for n, p in s["per_parameter"].items():
        print(f"  {n:<10} noise {p['noise_covers']:>3}/{p['cases']}   model error {p['model_covers']:>3}/{p['cases']}")


def run_matrix(args) -> None:
    f_c = tuple(float(v) for v in args.fc.split(","))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in matrix_cases(f_c):
            row = matrix_case(case, Path(tmp), args.duration, args.seed)
            rows.append(row)
            print_matrix_row(row)
    s = matrix_summary(rows)
    print_matrix_summary(s)
    if args.json:
        Path(args.json).write_text(json.dumps({"duration_s": args.duration, "rows": rows, "summary": s}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=0, help="the seeds study on the variant/matched twin (default: the matrix)")
    ap.add_argument("--fc", default="0,40,80", help="matrix: the F_c values [N]")
    ap.add_argument("--seed", type=int, default=7, help="matrix: the first noise seed")
    ap.add_argument("--first", type=int, default=100)
    ap.add_argument("--duration", type=float, default=None, help="record length [s] (default: 10 for the matrix, 30 for seeds)")
    ap.add_argument("--twin", choices=("variant", "matched"), default="variant")
    ap.add_argument("--base", action="store_true", help="fit the base structure only (no lag, v_c fixed)")
    ap.add_argument("--json", help="append the per-seed rows to this JSON file")
    args = ap.parse_args()
    if not args.seeds:
        args.duration = args.duration or 10.0
        run_matrix(args)
        return
    args.duration = args.duration or 30.0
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
