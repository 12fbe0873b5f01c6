"""Benchmark: the wall time of a whole `remsa-tune simulate --json` (start-up, simulation, CSV),
beside a plain numpy loop of the same run, each as its own process, start-up included.

Scenario: the command's defaults (model following, c_em = 0, ISO-B 70 km/h, paper road
convention, 20 s at Ts = 0.25 ms: 80,000 steps, 16 columns of time history).

* project: ``python -m remsa_tune.cli simulate --json --out DIR --force`` (CSV, no plot), and
  the same with ``--plot`` for comparison;
* baseline: a process that builds the same loop as plain numpy matrices from the project's own
  Jacobians (``experiments/bench_simulate.py``'s ``LinearisedStep``: identical results to 1e-12),
  runs ``x = A @ x + B @ u`` with ``np.clip`` step by step, and writes the same history with
  ``np.savetxt``.

Every variant runs ``--repeats`` times as a fresh subprocess; the script PRINTS the median wall
time of each and their ratio, plus where the project's time goes (in this process), and
asserts nothing about time. Targets (issue 11): <= 1.0 s for the project command, and >= 3x
faster than the baseline.

    python3 experiments/bench_outputs.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def wall(cmd: list[str]) -> tuple[float, str]:
    """(wall time [s], stdout) of one subprocess run; a failure stops the benchmark."""
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"bench_outputs: {' '.join(cmd)} failed ({r.returncode}): {r.stderr.strip()[-400:]}")
    return dt, r.stdout


def baseline_child(out_dir: str) -> int:
    """The baseline process: numpy loop of the same run + np.savetxt; prints its figures as JSON."""
    import numpy as np

    sys.path.insert(0, str(HERE))
    from bench_simulate import LinearisedStep, figures, loop_inputs

    from remsa_tune.models.hil import HIL_OUTPUTS
    from remsa_tune.params import nominal
    from remsa_tune.sim.simulate import Scenario

    params, sc = nominal(), Scenario()
    w, scen, theta, coeffs = loop_inputs(params, sc)
    Y = LinearisedStep(scen, theta, coeffs).run_numpy(w)
    t = np.arange(len(w)) * params.controller.Ts
    np.savetxt(
        Path(out_dir) / "baseline.csv",
        np.column_stack([t, Y]),
        delimiter=",",
        fmt="%.17g",
        header=",".join(("time_s", *HIL_OUTPUTS)),
        comments="",
    )
    g, rms = figures(Y)
    print(json.dumps({"fit_ratio_pct": g, "rms_current_A": rms}))
    return 0


def breakdown(out: Path) -> dict:
    """Where the project command's time goes, measured in this process (after its imports)."""
    t0 = time.perf_counter()
    from remsa_tune.params import nominal
    from remsa_tune.reports.output import write_table
    from remsa_tune.sim.simulate import Scenario, simulate

    t_import = time.perf_counter() - t0
    p = nominal()
    simulate(p, Scenario(duration_s=0.01))  # builds the model and loads the compiled loop
    t1 = time.perf_counter()
    r = simulate(p, Scenario())
    t2 = time.perf_counter()
    write_table(r.columns(), out / "history.csv", True)
    t3 = time.perf_counter()
    return {"imports": t_import, "simulate()": t2 - t1, "CSV (pyarrow)": t3 - t2}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="subprocess runs per variant (default 5)")
    ap.add_argument("--baseline-child", metavar="DIR", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.baseline_child:
        return baseline_child(args.baseline_child)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cli = [py, "-m", "remsa_tune.cli", "simulate", "--json", "--out", str(tmp / "sim"), "--force"]
        variants = {
            "remsa-tune simulate --json (CSV)": cli,
            "remsa-tune simulate --json --plot": [*cli, "--plot"],
            "baseline: numpy loop + np.savetxt": [py, str(Path(__file__).resolve()), "--baseline-child", str(tmp)],
        }
        wall(cli)  # warm the compiled-library cache and the OS file cache; not timed
        times, outputs = {}, {}
        for _ in range(args.repeats):  # interleaved, so that load from other processes hits all alike
            for name, cmd in variants.items():
                dt, out = wall(cmd)
                times.setdefault(name, []).append(dt)
                outputs[name] = json.loads(out)
        parts = breakdown(tmp)
    med = {k: statistics.median(v) for k, v in times.items()}
    print("remsa-tune output benchmark: simulate defaults (MF, c_em = 0, ISO-B 70 km/h, paper road, 20 s, 80,000 steps)")
    print(f"wall time per process, start-up included (median of {args.repeats}; min-max)")
    for name, t in med.items():
        o = outputs[name]
        print(
            f"  {name:<38}{t:7.2f} s  ({min(times[name]):.2f}-{max(times[name]):.2f})   g = {o['fit_ratio_pct']:.6f} %, "
            f"RMS {o['rms_current_A']:.6f} A"
        )
    proj, base = med["remsa-tune simulate --json (CSV)"], med["baseline: numpy loop + np.savetxt"]
    print(f"project command: {proj:.2f} s (target <= 1.0 s); baseline / project = {base / proj:.1f}x (target >= 3x)")
    print("project, in this process: " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in parts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
