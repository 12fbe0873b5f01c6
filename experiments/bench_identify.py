"""Benchmark: remsa-tune's identification against scipy.optimize.least_squares.

Same model (the project's discretised closed-loop bench), same data (a 30 s twin sweep at
4 kHz, 120,000 samples), same scaled unknowns (k_h, c_h, c_p, F_c and the 6 initial states),
same start (each parameter 30 % off the truth). Printed side by side: wall time (median of
--repeats) and the parameter errors against the twin's truth.

* remsa-tune: Levenberg-Marquardt, exact Jacobian from forward sensitivities in C, 2 passes;
* scipy TRF, 2-point finite differences (the default a user would reach for);
* scipy TRF with the project's exact Jacobian (separates solver from derivatives).

It also prints the measurement behind the choice of a closed-loop single shooting: the fit of
the model simulated open loop from the recorded current against the same model simulated in
closed loop, with and without a small offset on the current reading.

    python experiments/bench_identify.py [--repeats 3] [--seed 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.identify import data
from remsa_tune.identify.fit import DEFAULT_FREE, FitOptions, _Problem, identify
from remsa_tune.metrics import fit_ratio_pct as fit_pct
from remsa_tune.models import bench
from remsa_tune.models.hil import bench_step
from remsa_tune.models.symbols import ParamView, theta_symbol
from remsa_tune.sim.compiled import compiled_loop


def open_loop_fit(params, sw) -> float:
    """Fit % of the bench model driven open loop by the recorded current (no controller)."""
    theta = theta_symbol()
    p = ParamView(theta)
    x = ca.SX.sym("x", bench.NX)
    i = ca.SX.sym("i")
    f = ca.Function("open_loop_bench", [x, i, theta], [bench_step(x, i, 0, p), bench.lever_angle(x, p)])
    _, Y, done = compiled_loop(f).run(np.zeros(bench.NX), sw.i_in_A, np.array(params.vector()))
    return fit_pct(sw.theta_rad[:done], Y[:done, 0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()

    truth = P.load_params(__import__("remsa_tune.resources", fromlist=["data_path"]).data_path("truth_hot.toml"))
    eff = twin.effective_params(truth)
    df = twin.record_sweep(truth, seed=args.seed)
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        path = data.write_sweep(df, Path(tmp) / "sweep.csv")
        sw = data.load_sweep(path, Ts=eff.controller.Ts, i_sat=eff.bench.i_sat)
    nominal = P.nominal()
    start = nominal.replace(k_h=0.7 * eff["k_h"], c_h=1.3 * eff["c_h"], c_p=0.7 * eff["c_p"], F_c=1.3 * eff["F_c"])
    truth_v = np.array([eff[n] for n in DEFAULT_FREE])
    print(f"data: {sw.n} samples ({sw.duration_s:g} s at {1 / sw.dt_s:g} Hz); start 30 % off the truth")

    identify(start, [sw], FitOptions(progress=False))  # warm-up: builds and compiles once
    rows = []
    times, res = [], None
    for _ in range(args.repeats):  # the fit alone, as scipy does it (no covariance)
        t0 = time.perf_counter()
        res = identify(start, [sw], FitOptions(progress=False, noise_replicates=0))
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    identify(start, [sw], FitOptions(progress=False))
    print(f"with the closed-loop noise covariance (40 replicates): {time.perf_counter() - t0:.2f} s in all")
    rows.append(
        ("remsa-tune LM, exact sensitivities", statistics.median(times), np.array([res.values[n] for n in DEFAULT_FREE]), res.iterations)
    )

    prob = _Problem(start, [sw], FitOptions(progress=False))
    z0 = prob.z0()
    fun = lambda z: prob.residuals(z, with_jac=False)[0]  # noqa: E731
    jac = lambda z: prob.residuals(z)[1]  # noqa: E731
    for label, kw in (
        ("scipy least_squares TRF, 2-point FD", {"jac": "2-point"}),
        ("scipy least_squares TRF, exact Jacobian", {"jac": jac}),
    ):
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            sol = least_squares(fun, z0, bounds=(prob.lo, prob.hi), x_scale="jac", method="trf", **kw)
            times.append(time.perf_counter() - t0)
        rows.append((label, statistics.median(times), sol.x[: prob.np] * prob.pscale, sol.nfev))

    base = rows[0][1]
    print(f"\n{'method':<42} {'median s':>9} {'x slower':>9} {'evals':>6}  " + "  ".join(f"{n + ' err':>10}" for n in DEFAULT_FREE))
    for label, t, vals, nev in rows:
        errs = 100 * (vals / truth_v - 1)
        print(f"{label:<42} {t:>9.2f} {t / base:>9.1f} {nev:>6}  " + "  ".join(f"{e:>+9.3f}%" for e in errs))

    print("\nwhy closed-loop single shooting (fit % of the START model on this record):")
    r, _, sims = prob.residuals(z0, with_jac=False)
    print(f"  closed loop (the rig's PID on the model), from rest : {fit_pct(sw.theta_rad, sims[0][:, 0]):8.2f} %")
    print(f"  open loop from the recorded current, from rest      : {open_loop_fit(start, sw):8.2f} %")
    print(f"  open loop at the TRUE parameters                    : {open_loop_fit(eff, sw):8.2f} %")
    import copy

    biased = copy.copy(sw)
    biased.i_in_A = sw.i_in_A + 0.01
    print(
        f"  open loop at the TRUE parameters, current +0.01 A   : {open_loop_fit(eff, biased):8.2f} %"
        "   (a 0.5 %-of-RMS current offset: the bench integrates it into position)"
    )


if __name__ == "__main__":
    main()
