"""Benchmark of the rig path: the compiled step in C, the Python per-tick work, and a 20 s
wall-clock run at 4 kHz on the virtual bus against the in-process twin.

Prints figures; asserts nothing (this machine is shared: rerun and quote medians).

    python experiments/bench_rig.py [--duration 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from remsa_tune import params as P
from remsa_tune.codegen.build import generate
from remsa_tune.models import road
from remsa_tune.rig.workflow import prepare_step, run_rig
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    params = P.nominal()
    tuning = Tuning.from_params(params, "mf", scheduled=True)
    sc = Scenario(road_convention="paper", duration_s=args.duration)
    with tempfile.TemporaryDirectory() as tmp:
        b, om, _ = road.road_coefficients("B", 70, "paper", params.road.n0, params.road.n_min, params.controller.Ts)
        build = generate(tuning, params, Path(tmp) / "build", road_gain=b, omega0=om)
        ns = []
        for _ in range(args.repeats):
            out = subprocess.run([str(build.test_program), "2000000"], capture_output=True, text=True).stdout
            ns.append(float(re.search(r"ns_per_step ([0-9.]+)", out).group(1)))
        print(f"compiled step in a C loop (2,000,000 calls): median {statistics.median(ns) / 1e3:.3f} us per call "
              f"(target <= 2 us); runs {', '.join(f'{v / 1e3:.3f}' for v in ns)}")

        rt = prepare_step(tuning, params, sc, Path(tmp) / "build")
        n = 200_000
        x = np.random.default_rng(0).standard_normal((n, 5)) * [1e-3, 10, 1e4, 1e4, 1] + [0, 0, 18e5, 18e5, 0]
        rows = x.tolist()
        t0 = time.perf_counter()
        for r in rows:
            rt.step(r[0], r[1], r[2], r[3], r[4])
        dt = (time.perf_counter() - t0) / n
        print(f"compiled step from Python (ctypes, preallocated buffers): {dt * 1e6:.2f} us per call")

        for clock in ("lockstep", "wall"):
            res = run_rig(tuning, params, sc, clock=clock, log_path=Path(tmp) / f"{clock}.blf", force=True)
            s = res.summary
            t = s["timing"]
            line = (f"{clock:>8} clock, {args.duration:g} s on the virtual bus: {res.reason}; elapsed {s['elapsed_s']:.1f} s; "
                    f"per-tick work median {t['work_us_median']:.1f} us (target <= 100), p99 {t['work_us_p99']:.1f} us, "
                    f"max {t['work_us_max']:.0f} us; g {s.get('fit_ratio_pct', float('nan')):.2f} %")
            if clock == "wall":
                line += (f"; deadline misses (late start + work > 250 us): {t['deadline_misses']} of {res.ticks}; "
                         f"p99 latency from scheduled tick to command sent {t['latency_us_p99']:.0f} us; "
                         f"real-time factor {t['rt_factor']:.3f}")
            print(line)


if __name__ == "__main__":
    main()
