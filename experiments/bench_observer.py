"""Mode preview with its disturbance observer on against off (issue 16 item 1, issue 15 item 4).

ONE build of each, from the same MF tuning (``--tuning``, e.g. the chain's mf.json of
experiments/bench_preview.py), driven tick by tick on two twins: the hot one (40 N seal friction,
0.2 ms drive lag, rig sensors; bench_deployable.bench_truth) and data/truth_variant.toml (Stribeck
friction with stiction, one tick of sensor latency, a second-order current loop, backlash and
leakage: what the model does not have). First a scan of the observer's process noise
(``dist_observer_noise_N_sqrt_s``) on short runs (one seed), then off against the chosen setting over
the four c_em profiles of bench_preview, seeds x duration. The same process, the same builds' code
but for the tuning field ``dist_observer``; the figures are worst g [%] / RMS max [A] / commanded
peak max [A] over the seeds.

    python3 experiments/bench_observer.py --tuning mf.json [--lead-ms 3] [--seeds 3] [--duration 20] [--noise 30,100,300]
    python3 experiments/bench_observer.py --tuning mf.json --noise 30 --features

``--features``: instead, the hot twin with each structural feature of the variant switched on alone
(bench_deployable.VARIANT_FEATURES), off against on, one seed of ``--scan-duration``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

from tabulate import tabulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_deployable import VARIANT_FEATURES, bench_truth  # noqa: E402
from bench_preview import PROFILES, figures  # noqa: E402

from remsa_tune import params as P  # noqa: E402
from remsa_tune.codegen.build import generate  # noqa: E402
from remsa_tune.params import params_tables  # noqa: E402
from remsa_tune.tuning import load_tuning  # noqa: E402

NOISES = (30.0, 100.0, 300.0, 1000.0)  # [N/sqrt(s)]


def worst(f: dict) -> tuple[float, float, float]:
    return min(v[0] for v in f.values()), max(v[1] for v in f.values()), max(v[2] for v in f.values())


def cell(f: tuple[float, float, float]) -> str:
    return f"{f[0]:.2f} / {f[1]:.2f} / {f[2]:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tuning", required=True, help="an MF tuning.json")
    ap.add_argument("--lead-ms", type=float, default=3.0, help="mode preview's lead [ms] (default 3)")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scan-duration", type=float, default=4.0)
    ap.add_argument("--noise", help="the scan's process noises [N/sqrt(s)], comma-separated; one value skips the scan")
    ap.add_argument("--features", action="store_true", help="the variant's structural features one at a time (one --noise)")
    args = ap.parse_args()
    noises = tuple(float(v) for v in args.noise.split(",")) if args.noise else NOISES
    mf = load_tuning(args.tuning)
    pv = mf.with_values(compensation="preview")
    base = mf.params_for().replace(f"lead {args.lead_ms:g} ms", preview_lead_s=args.lead_ms * 1e-3)
    truths = {"hot twin": bench_truth(), "variant": P.load_params(Path(__file__).resolve().parents[1] / "data" / "truth_variant.toml")}
    with tempfile.TemporaryDirectory() as tmp:

        def build(q: float | None) -> Path:
            p = base if q is None else base.replace(f"observer {q:g}", dist_observer=1.0, dist_observer_noise_N_sqrt_s=q)
            # the observer's settings are the tuning's (Tuning.plant): every build's tuning carries its p (lead too), as choose_lead's
            return generate(pv.with_values(carried=params_tables(p)), p, Path(tmp) / f"pv_{q}", force=True).folder

        off = build(None)
        if len(noises) > 1:
            rows = []
            for name, truth in truths.items():
                rows.append([name, "off", *worst(figures(off, truth, [0], args.scan_duration))])
                for q in noises:
                    rows.append([name, f"{q:g}", *worst(figures(build(q), truth, [0], args.scan_duration))])
            print(f"scan: seed 0, {args.scan_duration:g} s, worst over the c_em profiles")
            print(tabulate(rows, ["twin", "observer q [N/sqrt(s)]", "worst g [%]", "RMS max [A]", "cmd peak max [A]"], floatfmt=".2f"))
            return
        q = noises[0]
        on = build(q)
        if args.features:
            hot, variant = truths["hot twin"], truths["variant"]
            rows = []
            for name, keys in VARIANT_FEATURES.items():
                plant = dataclasses.replace(hot, twin=dataclasses.replace(hot.twin, **{k: getattr(variant.twin, k) for k in keys}))
                runs = [worst(figures(b, plant, [0], args.scan_duration)) for b in (off, on)]
                rows.append([name, *(cell(r) for r in runs)])
            print(f"the hot twin with one feature of the variant: seed 0, {args.scan_duration:g} s, worst over the profiles; q = {q:g}")
            print(tabulate(rows, ["feature alone", "observer off", "observer on"]))
            return
        seeds = list(range(args.seeds))
        print(f"mode preview, lead {args.lead_ms:g} ms, {len(seeds)} seeds x {args.duration:g} s; observer q = {q:g} N/sqrt(s)")
        for name, truth in truths.items():
            f_off, f_on = figures(off, truth, seeds, args.duration), figures(on, truth, seeds, args.duration)
            rows = [[prof, cell(f_off[prof]), cell(f_on[prof])] for prof in PROFILES]
            rows.append(["worst", cell(worst(f_off)), cell(worst(f_on))])
            print(f"\n{name}: worst g [%] / RMS max [A] / commanded peak max [A]")
            print(tabulate(rows, ["c_em profile", "observer off", "observer on"]))


if __name__ == "__main__":
    main()
