"""The two preview forms against MF (issue 16): ONE build of each, driven tick by tick on the twin.

The twin: hot oil, 40 N seal friction, 0.2 ms drive lag, rig sensors (bench_deployable.bench_truth).
The MF tuning: the robust optimiser (``optimise.robust``) on the twin's effective parameters (the
truth at its oil temperature: a known model, the identify step of bench_deployable is left out to
keep this benchmark short), or ``--tuning FILE``. The preview tunings: the same PID and G_d, mode
preview (MF fed with the reference ahead) with the lead (``preview_lead_s``) and mode preview_lq (an
LQ preview law on an internal bench model) with the weight (``preview_lq_rho``), each chosen by a
scan on short runs (the best worst g over the loads under RMS <= 10 A and commanded peak <= 45 A).
Then the three builds over c_em 0, 750, 1500 and the 0 <-> 1500 square at 10 Hz, seeds x duration;
the example road files (bump, pothole, ISO 8608 class B); the C step's time per tick (the build's
own test program, every call timed: median and worst); and, with --bound, the optimal-control
bound beside each form on its own 2 s stretches (simulate on the truth model).

    python3 experiments/bench_preview.py [--seeds 3] [--duration 20] [--tuning mf.json] [--lead-ms 2] [--rho 1e-9] [--bound]
    python3 experiments/bench_preview.py --tuning mf.json --lead-ms 2 --rho 1e-9 --withdrawn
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
from remsa_tune.params import params_tables  # noqa: E402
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
LEADS_MS = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5)
RHOS = (1e-8, 1e-9, 1e-10)  # mode preview_lq: the LQ cost's current weight [deg^2/A^2]
ROADS = ("road_bump_20mm.csv", "road_pothole_10mm.csv", "road_iso8608_B.csv")
RMS_MAX_A, PEAK_MAX_A = 10.0, 45.0
SCAN_HEAD = ("worst g [%]", "RMS max [A]", "cmd peak [A]")


def figures(folder, truth, seeds, duration_s, withdraw_preview=False, **sc):
    """profile -> (worst g, max RMS, max commanded peak) over seeds."""
    out = {}
    for name, prof in PROFILES.items():
        ms = [
            drive_build(folder, truth, Scenario(cem_profile=prof, duration_s=duration_s, seed=s, **sc), withdraw_preview=withdraw_preview)
            for s in seeds
        ]
        out[name] = (min(m["fit_ratio_pct"] for m in ms), max(m["rms_current_A"] for m in ms), max(m["peak_command_A"] for m in ms))
    return out


def step_time(folder: Path, n: int = 400_000) -> tuple[float, float]:
    """(median, worst) ns per call of the build's step, from its own test program."""
    r = subprocess.run([str(folder / "remsa_rt_test"), str(n), "per-call"], capture_output=True, text=True, check=True)
    m = re.search(r"median_ns (\S+) worst_ns (\S+)", r.stdout)
    assert m, r.stdout
    return float(m.group(1)), float(m.group(2))


def scan(build, values, truth, duration_s, rms_cap):
    """The scan of one preview parameter: rows, and the value with the best worst g whose RMS and
    commanded peak stay within rms_cap and PEAK_MAX_A (None if none does)."""
    rows, best = [], None
    for v in values:
        f = figures(build(v), truth, [0], duration_s)
        worst = min(x[0] for x in f.values())
        rms, peak = max(x[1] for x in f.values()), max(x[2] for x in f.values())
        ok = rms <= rms_cap and peak <= PEAK_MAX_A
        per = " / ".join(f"{x[0]:.2f}" for x in f.values())
        rows.append([f"{v:g}", f"{worst:.2f}", f"{rms:.2f}", f"{peak:.1f}", "yes" if ok else "no", per])
        if ok and (best is None or worst > best[1]):
            best = (v, worst)
    return rows, (best[0] if best else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scan-duration", type=float, default=4.0, help="seconds per run of the scans (one seed)")
    ap.add_argument("--tuning", help="an MF tuning.json (default: optimise on the truth)")
    ap.add_argument("--lead-ms", type=float, help="skip the lead scan: this lead")
    ap.add_argument("--rho", type=float, help="skip the LQ weight scan: this preview_lq_rho [deg^2/A^2]")
    ap.add_argument("--bound", action="store_true", help="the optimal-control bound beside each form on its stretches (slow)")
    ap.add_argument("--bound-seconds", type=float, default=2.0, help="the bound's stretch [s] (from 5 s into the run)")
    ap.add_argument(
        "--withdrawn", action="store_true", help="only: MF against the preview builds with the preview withdrawn (needs --lead-ms, --rho)"
    )
    ap.add_argument("--leads", help="the lead scan's leads [ms], comma-separated (default " + ",".join(f"{v:g}" for v in LEADS_MS) + ")")
    ap.add_argument("--sharpen", type=float, help="mode preview's friction sharpening (default preview.FRICTION_SHARPEN)")
    ap.add_argument("--scan-only", action="store_true", help="only MF's and the lead scan's runs")
    args = ap.parse_args()
    if args.sharpen is not None:  # before any build: the mode's design reads it
        from remsa_tune.models.modes import preview

        preview.FRICTION_SHARPEN = args.sharpen
    leads = tuple(float(v) for v in args.leads.split(",")) if args.leads else LEADS_MS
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
    pv, lq = mf.with_values(compensation="preview"), mf.with_values(compensation="preview_lq")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mf_build = generate(mf, base, tmp / "mf", force=True).folder

        def preview_build(lead_ms: float) -> Path:  # the tuning carries its lead (Tuning.carried_settings)
            p = base.replace(f"lead {lead_ms:g} ms", preview_lead_s=lead_ms * 1e-3)
            return generate(pv.with_values(carried=params_tables(p)), p, tmp / f"preview{lead_ms:g}", force=True).folder

        def lq_build(rho: float) -> Path:
            p = base.replace(f"rho {rho:g}", preview_lq_rho=rho)
            return generate(lq.with_values(carried=params_tables(p)), p, tmp / f"lq{rho:g}", force=True).folder

        # where MF itself runs above the RMS target, the scans allow 10 % above MF's RMS (the peak cap stays 45 A)
        mf_scan = figures(mf_build, truth, [0], args.scan_duration) if not args.withdrawn else {"-": (0, 0, 0)}
        rms_cap = max(RMS_MAX_A, 1.1 * max(v[1] for v in mf_scan.values()))
        print(f"MF in the scans' runs: worst g {min(v[0] for v in mf_scan.values()):.2f} %, RMS max {rms_cap / 1.1:.2f} A")
        caps = f"within {rms_cap:.1f} A / {PEAK_MAX_A:g} A"
        lead, rho = args.lead_ms, args.rho
        if args.withdrawn:
            builds = {"MF": mf_build, f"preview, lead {lead:g} ms": preview_build(lead), f"preview_lq, rho {rho:g}": lq_build(rho)}
            res = {n: figures(b, truth, seeds, args.duration, withdraw_preview=n != "MF") for n, b in builds.items()}
            print(f"\nthe preview withdrawn from the first tick (no samples ahead, flag down), {len(seeds)} seeds x {args.duration:g} s")
            rows = [[name, prof, *f[prof]] for name, f in res.items() for prof in PROFILES]
            print(tabulate(rows, ["form", "c_em profile", "worst g [%]", "RMS max [A]", "cmd peak max [A]"], floatfmt=".2f"))
            return
        if lead is None:
            rows, lead = scan(preview_build, leads, truth, args.scan_duration, rms_cap)
            print(f"\nlead scan, mode preview (seed 0, {args.scan_duration:g} s, worst over the four c_em profiles; 0: MF + the clip)")
            print(tabulate(rows, ["lead [ms]", *SCAN_HEAD, caps, "g per profile [%]"], disable_numparse=True))
            lead = 0.0 if lead is None else lead
            if args.scan_only:
                return
        if rho is None:
            rows, rho = scan(lq_build, RHOS, truth, args.scan_duration, rms_cap)
            print(f"\nLQ weight scan, mode preview_lq (seed 0, {args.scan_duration:g} s, worst over the four c_em profiles)")
            print(tabulate(rows, ["rho [deg^2/A^2]", *SCAN_HEAD, caps, "g per profile [%]"], disable_numparse=True))
            rho = RHOS[0] if rho is None else rho
        print(f"\nchosen: lead {lead:g} ms, rho {rho:g} (the steps take {REGISTRY['preview'].n_preview} road samples ahead)")
        builds = {"MF": mf_build, f"preview, lead {lead:g} ms": preview_build(lead), f"preview_lq, rho {rho:g}": lq_build(rho)}
        t1 = time.perf_counter()
        res = {name: figures(b, truth, seeds, args.duration) for name, b in builds.items()}
        took = time.perf_counter() - t1
        print(f"\nthe twin (40 N, noise, 0.2 ms lag), one build each, {len(seeds)} seeds x {args.duration:g} s ({took:.0f} s)")
        rows = [[name, prof, *f[prof]] for name, f in res.items() for prof in PROFILES]
        print(tabulate(rows, ["form", "c_em profile", "worst g [%]", "RMS max [A]", "cmd peak max [A]"], floatfmt=".2f"))
        for name, f in res.items():
            print(
                f"{name}: worst g {min(v[0] for v in f.values()):.2f} %, RMS max {max(v[1] for v in f.values()):.2f} A, "
                f"commanded peak max {max(v[2] for v in f.values()):.1f} A"
            )
        rows = []
        for road in ROADS:
            for c in (0.0, 1500.0):
                path = str(data_path(road))
                ms = [drive_build(f, truth, Scenario(c_em_N_s_m=c, duration_s=3.0, road_file=path)) for f in builds.values()]
                rows.append([road, c, *(f"{m['fit_ratio_pct']:.2f} / {m['rms_current_A']:.2f} / {m['peak_command_A']:.1f}" for m in ms)])
        print(
            "\nroad files on the twin (3 s, g % / RMS A / commanded peak A; the ISO 8608 profile is correctly scaled, ~10x the paper road)"
        )
        print(tabulate(rows, ["road", "c_em", *builds]))
        times = {name: step_time(b) for name, b in builds.items()}
        print(
            "\nC step per tick (400k calls, each timed): "
            + "; ".join(f"{name} median {t[0] / 1e3:.2f} us worst {t[1] / 1e3:.1f} us" for name, t in times.items())
        )
        if args.bound:
            from remsa_tune.optimise.bound import tracking_bound
            from remsa_tune.twin import effective_params

            plant = effective_params(truth).replace(f"lead {lead:g} ms, rho {rho:g}", preview_lead_s=lead * 1e-3, preview_lq_rho=rho)
            settings = base.replace(f"lead {lead:g} ms, rho {rho:g}", preview_lead_s=lead * 1e-3, preview_lq_rho=rho)
            carrying = [t.with_values(carried=params_tables(settings)) for t in (pv, lq)]  # each carries its lead / weight
            rows = []
            for c in (0.0, 1500.0):
                for name, t in zip(builds, (mf, *carrying)):
                    b = tracking_bound(plant, c, tuning=t, horizon_s=args.bound_seconds)
                    gap = b["fit_ratio_pct"] - b["tuning_fit_ratio_pct"]
                    rows.append(
                        [c, name, b["fit_ratio_pct"], b["rms_current_A"], b["tuning_fit_ratio_pct"], b["tuning_rms_current_A"], gap]
                    )
            print(
                f"\noptimal-control bound ({args.bound_seconds:g} s from 5 s of each form's own run, simulate on the twin's "
                "effective model, full preview, |i| <= i_sat) beside the form's g there"
            )
            print(
                tabulate(
                    rows, ["c_em", "form", "bound g [%]", "bound RMS [A]", "form g [%]", "form RMS [A]", "gap [points]"], floatfmt=".2f"
                )
            )


if __name__ == "__main__":
    main()
