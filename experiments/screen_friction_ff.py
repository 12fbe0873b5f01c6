"""Screen MF's friction feed-forward forms on the hot twin: the paper's PID, one build each, beside the slew-limited default.

The model is the hot twin's own (40 N, 0.2 ms lag; ``twin.effective_params``), the plant the twin
with the rig's sensors (``bench_deployable.bench_truth``) or data/truth_variant.toml. Each form is
built once (the self-scheduling step) and driven at c_em 0, 1500 and 0 <-> 1500 at 10 Hz, seed 0.
Form 1's constants (T_r, the envelope's time constant) are module constants of
``remsa_tune.models.modes.mf``, traced once per process: each setting is its own process.

    python3 experiments/screen_friction_ff.py [--plant hot|variant] [--duration 10] [--reversal-s 0.005] [--envelope-s 0.01] [--no-baseline]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cem_profile import CemProfile
from remsa_tune.codegen.build import generate
from remsa_tune.models.modes import mf
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning
from remsa_tune.verify import drive_build

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_deployable import bench_truth  # noqa: E402

PROFILES = (CemProfile.constant(0.0), CemProfile.constant(1500.0), CemProfile("square", 0.0, 1500.0, 0.1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plant", choices=("hot", "variant"), default="hot")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--reversal-s", type=float, default=mf.FRICTION_REVERSAL_S, help="form 1's T_r [s]")
    ap.add_argument("--envelope-s", type=float, default=mf.FRICTION_ENVELOPE_S, help="form 1's envelope time constant [s]")
    ap.add_argument("--no-baseline", action="store_true", help="leave out the slew-limited form")
    args = ap.parse_args()
    mf.FRICTION_REVERSAL_S, mf.FRICTION_ENVELOPE_S = args.reversal_s, args.envelope_s  # before the first trace
    truth = bench_truth() if args.plant == "hot" else P.load_params(Path(__file__).resolve().parents[1] / "data" / "truth_variant.toml")
    model = twin.effective_params(bench_truth())
    forms = ([] if args.no_baseline else [("slew-limited, 8000 N/s", 0.0)]) + [
        (f"smoothing, T_r {args.reversal_s * 1e3:g} ms, envelope {args.envelope_s * 1e3:g} ms", 1.0)
    ]
    print(
        f"plant {args.plant}, {args.duration:g} s, seed 0; g [%] / RMS [A] / commanded peak [A] / at the limit [%] "
        "at c_em 0 | 1500 | 0 <-> 1500 at 10 Hz"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, form) in enumerate(forms):
            m = model.replace("screen_friction_ff", friction_ff_form=form)
            tun = Tuning.from_params(m, "mf", scheduled=True)
            folder = generate(tun, tun.params_for(), Path(tmp) / f"b{k}", force=True).folder
            cells = []
            for prof in PROFILES:
                r = drive_build(folder, truth, Scenario(cem_profile=prof, duration_s=args.duration, seed=0))
                cells.append(f"{r['fit_ratio_pct']:.2f} / {r['rms_current_A']:.2f} / {r['peak_command_A']:.1f} / {r['saturated_pct']:.2f}")
            print(f"{name:44s} | " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
