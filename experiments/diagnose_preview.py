"""Where the preview's tracking error and commanded peaks come from on the twin (issue 16).

One build per variant, driven tick by tick on the twin (``verify.drive_build``, its per-tick
signals), seed 0: the commanded current split into its feed-forward (``i_ff``: G_p^-1 G_d, damping
and friction) and feedback (PID) parts at the peak and in RMS; how many ticks exceed the 45 A
budget and whether they sit at a velocity reversal of the reference (+-3 ms) or a c_em switch;
and the tracking error split into the reference's part (theta_d against theta_ref: the lead's
and G_d's lag) and the loop's part (theta_l against theta_d: the plant the model does not have).

    python3 experiments/diagnose_preview.py --tuning mf.json [--duration 4] [--variants "mf;preview lead 2 ms"]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from tabulate import tabulate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_deployable import bench_truth  # noqa: E402

from remsa_tune import metrics  # noqa: E402
from remsa_tune.cem_profile import CemProfile  # noqa: E402
from remsa_tune.codegen.build import generate  # noqa: E402
from remsa_tune.params import params_tables  # noqa: E402
from remsa_tune.sim.simulate import Scenario  # noqa: E402
from remsa_tune.tuning import load_tuning  # noqa: E402
from remsa_tune.verify import drive_build  # noqa: E402

PROFILES = {
    "c_em 0": CemProfile.constant(0.0),
    "c_em 1500": CemProfile.constant(1500.0),
    "0 <-> 1500": CemProfile("square", 0.0, 1500.0, 0.1),
}
BUDGET_A = 45.0


def variants(mf, base):
    """name -> (tuning, design params)."""
    no_fric = {**mf.model, "F_c": 0.0}  # the step's design model is the tuning's (Tuning.model_params)
    out = {"mf": (mf, base), "mf, no friction ff": (mf.with_values(model=no_fric), base)}

    def carrying(t, p):  # a tuning carries its lead / weight (Tuning.carried_settings): the design params alone do not set it
        return t.with_values(carried=params_tables(p)), p

    pv = mf.with_values(compensation="preview")
    for lead in (1.0, 2.0, 3.0):
        out[f"preview lead {lead:g} ms"] = carrying(pv, base.replace("lead", preview_lead_s=lead * 1e-3))
    out["preview lead 2 ms, no friction ff"] = carrying(pv.with_values(model=no_fric), base.replace("lead", preview_lead_s=2e-3))
    if "preview_lq" in __import__("remsa_tune.models.modes", fromlist=["REGISTRY"]).REGISTRY:
        for rho in (1e-9, 1e-10, 1e-11):
            out[f"preview_lq rho {rho:g}"] = carrying(mf.with_values(compensation="preview_lq"), base.replace("rho", preview_lq_rho=rho))
    return out


def analyse(sig, cem, Ts):
    ref, th_d, th_l, i_cmd, i_ff = (sig[k] for k in ("theta_ref_rad", "theta_d_rad", "theta_l_rad", "i_cmd_A", "i_ff_A"))
    i_pid = i_cmd - i_ff
    k = int(np.argmax(np.abs(i_cmd)))
    v = np.gradient(ref)
    rev = np.flatnonzero(np.diff(np.sign(v)) != 0)
    sw = np.flatnonzero(np.diff(cem[: len(ref)]) != 0)
    over = np.flatnonzero(np.abs(i_cmd) > BUDGET_A)
    near = lambda idx, ev: bool(len(ev)) and np.min(np.abs(ev - idx)) <= int(0.003 / Ts)  # noqa: E731
    return {
        "g": metrics.fit_ratio_pct(ref, th_l),
        "g ref->d": metrics.fit_ratio_pct(ref, th_d),
        "g d->l": metrics.fit_ratio_pct(th_d, th_l),
        "peak": abs(i_cmd[k]),
        "t@peak [s]": k * Ts,
        "ff@peak": i_ff[k],
        "pid@peak": i_pid[k],
        "rms ff": metrics.rms(i_ff),
        "rms pid": metrics.rms(i_pid),
        "ticks>45": len(over),
        "at reversal %": 100 * np.mean([near(i, rev) for i in over]) if len(over) else 0.0,
        "at switch %": 100 * np.mean([near(i, sw) for i in over]) if len(over) else 0.0,
        "peak ff": float(np.max(np.abs(i_ff))),
        "peak pid": float(np.max(np.abs(i_pid))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tuning", required=True)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--variants", help="semicolon-separated names (default: all)")
    args = ap.parse_args()
    truth = bench_truth()
    mf = load_tuning(args.tuning)
    base = mf.params_for()
    vs = variants(mf, base)
    if args.variants:
        vs = {k: vs[k] for k in args.variants.split(";")}
    rows = []
    Ts = base.controller.Ts
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, (t, p)) in enumerate(vs.items()):
            folder = generate(t, p, Path(tmp) / f"v{i}", force=True).folder
            for pname, prof in PROFILES.items():
                sc = Scenario(cem_profile=prof, duration_s=args.duration, seed=0)
                sig: dict = {}
                drive_build(folder, truth, sc, signals=sig)
                cem = sc.validate().cem_samples(len(sig["i_cmd_A"]), Ts)
                a = analyse(sig, np.asarray(cem), Ts)
                rows.append([name, pname, *a.values()])
                print(tabulate([rows[-1]], ["variant", "c_em", *a.keys()], floatfmt=".2f"), flush=True)
    print(f"\nthe twin, seed 0, {args.duration:g} s per run")
    print(tabulate(rows, ["variant", "c_em", *a.keys()], floatfmt=".2f"))


if __name__ == "__main__":
    main()
