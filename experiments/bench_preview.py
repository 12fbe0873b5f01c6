"""Mode preview against MF (issue 16): ONE build of each, driven tick by tick on the twin.

The twin: hot oil, 40 N seal friction, 0.2 ms drive lag, rig sensors (bench_deployable.bench_truth).
The MF tuning: the robust optimiser (``optimise.robust``) on the twin's effective parameters (the
truth at its oil temperature: a known model, the identify step of bench_deployable is left out to
keep this benchmark short), or ``--tuning FILE``. The preview tuning: the same PID and G_d, mode preview, with the lead
(``preview_lead_s``) chosen by a scan on short runs (worst g over the loads, under RMS <= 10 A and
commanded peak <= 45 A, or 10 % above MF's own figure where MF misses them).
Then both builds over c_em 0, 750, 1500 and the 0 <-> 1500 square at 10 Hz,
seeds x duration; the example road files (bump, pothole, ISO 8608 class B); the C step's time per
tick (the build's own test program, every call timed: median and worst); and, with --bound, the
optimal-control bound beside MF and preview on the same 2 s stretches (simulate on the truth model).

    python3 experiments/bench_preview.py [--seeds 3] [--duration 20] [--tuning mf.json] [--bound]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tabulate import tabulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_deployable import bench_truth  # noqa: E402

from remsa_tune.cem_profile import CemProfile  # noqa: E402
from remsa_tune.codegen.build import generate  # noqa: E402
from remsa_tune.models.modes import REGISTRY  # noqa: E402
from remsa_tune.resources import data_path  # noqa: E402
from remsa_tune.sim.simulate import Scenario  # noqa: E402
from remsa_tune.tuning import load_tuning  # noqa: E402
from remsa_tune.verify import drive_build  # noqa: E402

PROFILES = {
    "c_em 0": CemProfile.constant(0.0),
    "c_em 750": CemProfile.constant(750.0),
    "c_em 1500": CemProfile.constant(1500.0),
    "0 <-> 1500 at 10 Hz": CemProfile("square", 0.0, 1500.0, 0.1),
}
LEADS_MS = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0)
ROADS = ("road_bump_20mm.csv", "road_pothole_10mm.csv", "road_iso8608_B.csv")
RMS_MAX_A, PEAK_MAX_A = 10.0, 45.0


def figures(folder, truth, seeds, duration_s, **sc):
    """profile -> (worst g, max RMS, max commanded peak) over seeds."""
    out = {}
    for name, prof in PROFILES.items():
        ms = [drive_build(folder, truth, Scenario(cem_profile=prof, duration_s=duration_s, seed=s, **sc)) for s in seeds]
        out[name] = (min(m["fit_ratio_pct"] for m in ms), max(m["rms_current_A"] for m in ms), max(m["peak_command_A"] for m in ms))
    return out


def step_time(folder: Path, n: int = 400_000) -> tuple[float, float]:
    """(median, worst) ns per call of the build's step, from its own test program."""
    r = subprocess.run([str(folder / "remsa_rt_test"), str(n), "per-call"], capture_output=True, text=True, check=True)
    m = re.search(r"median_ns (\S+) worst_ns (\S+)", r.stdout)
    assert m, r.stdout
    return float(m.group(1)), float(m.group(2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scan-duration", type=float, default=4.0, help="seconds per run of the lead scan (one seed)")
    ap.add_argument("--tuning", help="an MF tuning.json (default: optimise on the truth)")
    ap.add_argument("--lead-ms", type=float, help="skip the scan: this lead")
    ap.add_argument("--bound", action="store_true", help="the optimal-control bound beside MF and preview (slow)")
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    truth = bench_truth()
    t0 = time.perf_counter()
    if args.tuning:
        mf = load_tuning(args.tuning)
    else:
        from remsa_tune.optimise.robust import RobustOptions, optimise
        from remsa_tune.twin import effective_params

        mf, _ = optimise(effective_params(truth), RobustOptions(progress=False))
        print(f"MF optimised on the truth model in {time.perf_counter() - t0:.0f} s")
    print("MF PID " + ", ".join(f"{k} {v:.4g}" for k, v in mf.pid.items()) + "; G_d " + ", ".join(f"{k} {v:.4g}" for k, v in mf.gd.items()))
    base = mf.params_for()
    pv = mf.with_values(compensation="preview")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mf_build = generate(mf, base, tmp / "mf", force=True).folder

        def preview_build(lead_ms: float) -> Path:
            p = base.replace(f"lead {lead_ms:g} ms", preview_lead_s=lead_ms * 1e-3)
            return generate(pv, p, tmp / f"preview{lead_ms:g}", force=True).folder

        if args.lead_ms is None:
            rows, best = [], None
            rms_cap, peak_cap = RMS_MAX_A, PEAK_MAX_A
            for lead in LEADS_MS:
                f = figures(preview_build(lead), truth, [0], args.scan_duration)
                worst = min(v[0] for v in f.values())
                rms, peak = max(v[1] for v in f.values()), max(v[2] for v in f.values())
                if lead == 0:  # lead 0 is MF: where MF itself misses a target, allow 10 % above MF's figure
                    rms_cap, peak_cap = max(RMS_MAX_A, 1.1 * rms), max(PEAK_MAX_A, 1.1 * peak)
                ok = rms <= rms_cap and peak <= peak_cap
                rows.append([lead, worst, rms, peak, "yes" if ok else "no"])
                if ok and (best is None or worst > best[1]):
                    best = (lead, worst)
            print(f"\nlead scan (seed 0, {args.scan_duration:g} s, worst over the four c_em profiles)")
            caps = f"within {rms_cap:.1f} A / {peak_cap:.1f} A"
            print(tabulate(rows, ["lead [ms]", "worst g [%]", "RMS max [A]", "cmd peak [A]", caps], floatfmt=".2f"))
            lead = best[0] if best else 0.0
        else:
            lead = args.lead_ms
        print(f"\nchosen lead {lead:g} ms (the step takes {REGISTRY['preview'].n_preview} road samples ahead)")
        pv_build = preview_build(lead)
        t1 = time.perf_counter()
        a = figures(mf_build, truth, seeds, args.duration)
        b = figures(pv_build, truth, seeds, args.duration)
        rows = [[n, *a[n], *b[n], b[n][0] - a[n][0]] for n in PROFILES]
        took = time.perf_counter() - t1
        print(f"\nthe twin (40 N, noise, 0.2 ms lag), one build each, {len(seeds)} seeds x {args.duration:g} s ({took:.0f} s)")
        print(
            tabulate(
                rows,
                ["c_em profile", "MF worst g", "MF RMS", "MF peak", "preview worst g", "preview RMS", "preview peak", "gain [points]"],
                floatfmt=".2f",
            )
        )
        print(
            f"worst g: MF {min(r[1] for r in rows):.2f} %, preview {min(r[4] for r in rows):.2f} %; "
            f"RMS max {max(r[5] for r in rows):.2f} A, commanded peak max {max(r[6] for r in rows):.1f} A"
        )
        rows = []
        for road in ROADS:
            for c in (0.0, 1500.0):
                path = str(data_path(road))
                ms = [drive_build(f, truth, Scenario(c_em_N_s_m=c, duration_s=3.0, road_file=path)) for f in (mf_build, pv_build)]
                rows.append([road, c, *(v for m in ms for v in (m["fit_ratio_pct"], m["rms_current_A"], m["peak_command_A"]))])
        print("\nroad files on the twin (3 s; the ISO 8608 profile is correctly scaled, ~10x the paper road's amplitude)")
        print(tabulate(rows, ["road", "c_em", "MF g", "MF RMS", "MF peak", "preview g", "preview RMS", "preview peak"], floatfmt=".2f"))
        tm, tp = step_time(mf_build), step_time(pv_build)
        print(
            f"\nC step per tick (400k calls, each timed): MF median {tm[0] / 1e3:.2f} us worst {tm[1] / 1e3:.1f} us; "
            f"preview median {tp[0] / 1e3:.2f} us worst {tp[1] / 1e3:.1f} us"
        )
        if args.bound:
            from remsa_tune.optimise.bound import tracking_bound
            from remsa_tune.twin import effective_params

            rows = []
            plant = effective_params(truth)  # the twin's plant at its oil temperature
            truth_lead = plant.replace(f"lead {lead:g} ms", preview_lead_s=lead * 1e-3)  # the preview's lead rides on the plant
            for c in (0.0, 1500.0):
                bm = tracking_bound(plant, c, tuning=mf)
                bp = tracking_bound(truth_lead, c, tuning=pv)
                rows.append([c, bm["fit_ratio_pct"], bm["tuning_fit_ratio_pct"], bp["tuning_fit_ratio_pct"]])
            print("\noptimal-control bound (2 s from 5 s, simulate on the twin's effective model) beside the tunings' g there")
            print(tabulate(rows, ["c_em", "bound g [%]", "MF g [%]", "preview g [%]"], floatfmt=".2f"))


if __name__ == "__main__":
    main()
