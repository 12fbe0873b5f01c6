"""Benchmark: the project's compiled HiL loop against a plain numpy/scipy loop of the same model.

Scenario: model-following compensation, c_em = 0, ISO class B at 70 km/h with the ``paper``
road convention, 20 s at Ts = 0.25 ms (80,000 steps).

The baseline copies no physics by hand. It linearises the project's own step function
``hil_model("mf").hil_step`` with CasADi. That step is affine in the state x and the road
noise w, except for the eq (13) clip of the commanded current i_cmd to +-i_sat. i_cmd itself
is linear in x, and the applied current i_in enters the bench integration and the PID's
back-calculation anti-windup only through (i_in - i_cmd). So, exactly,

    i_cmd = c_i x,   i_in = clip(i_cmd, -i_sat, i_sat),
    x_next = A x + b_w w + b_i (i_in - i_cmd),

with A = dx_next/dx and b_w = dx_next/dw where nothing saturates (at rest), and b_i the
response to the applied current with the command held. In the upper saturated region
i_in = i_sat, so b_i = dx_next/d(i_sat) there; i_sat is an entry of the parameter vector
the step function takes. The decomposition is checked (the Jacobian at the saturated point
must equal A - b_i c_i) and then used in two numpy loops (as written, x = A x + B u with
np.clip; and tuned, with fewer numpy calls per step), plus a scipy ``dlsim`` run of the
unsaturated linear system where that is valid (no sample saturates).

The script PRINTS timings (median over ``--repeats``) and the agreement of fit ratio and RMS
current with the project; it asserts nothing about time.

    python3 experiments/bench_simulate.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from contextlib import contextmanager

import casadi as ca
import numpy as np
from scipy.signal import dlsim

from remsa_tune import metrics
from remsa_tune.models import road
from remsa_tune.models.hil import HIL_OUTPUTS, hil_model
from remsa_tune.params import Params, nominal
from remsa_tune.sim.compiled import compile_loop, compiled_loop
from remsa_tune.sim.simulate import Scenario, simulate

MODE = "mf"
I_CMD = HIL_OUTPUTS.index("i_cmd_A")
I_IN = HIL_OUTPUTS.index("i_in_A")
THETA_REF = HIL_OUTPUTS.index("theta_ref_rad")
THETA_L = HIL_OUTPUTS.index("theta_l_rad")


def timed(fn, *args):
    """(result, wall time [s]) of one call."""
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def median_time(fn, repeats: int) -> float:
    """Median wall time [s] of ``repeats`` calls of fn()."""
    return statistics.median(timed(fn)[1] for _ in range(repeats))


@contextmanager
def fresh_compile_cache():
    """Point the project's compiled-library cache at an empty temporary folder (cold build)."""
    old = os.environ.get("REMSA_TUNE_CACHE")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["REMSA_TUNE_CACHE"] = tmp
        try:
            yield
        finally:
            if old is None:
                del os.environ["REMSA_TUNE_CACHE"]
            else:
                os.environ["REMSA_TUNE_CACHE"] = old


def loop_inputs(params: Params, sc: Scenario):
    """What simulate() feeds the compiled loop: noise sequence, scenario vector, theta, coeffs."""
    Ts = params.controller.Ts
    b, omega0, scale = road.road_coefficients(sc.road_class, sc.speed_kmh, sc.road_convention, params.road.n0, params.road.n_min, Ts)
    n = int(round(sc.duration_s / Ts))
    w = road.white_noise(n, sc.seed) * scale
    theta = np.array(params.vector())
    coeffs = np.array(hil_model(MODE).design(theta)).ravel()
    return w, np.array([sc.c_em_N_s_m, b, omega0]), theta, coeffs


class LinearisedStep:
    """The exact affine-plus-clip form of hil_step, from CasADi Jacobians of the project's step."""

    def __init__(self, scen, theta, coeffs):
        model = hil_model(MODE)
        i_sat_index = Params.names().index("i_sat")
        x = ca.SX.sym("x", model.nx)
        w = ca.SX.sym("w")
        th = ca.SX.sym("theta", len(theta))
        x_next, y = model.hil_step(x, w, scen, th, coeffs)
        jac = ca.Function(
            "hil_step_jacobians",
            [x, w, th],
            [ca.jacobian(x_next, x), ca.jacobian(x_next, w), ca.jacobian(x_next, th)[:, i_sat_index], ca.jacobian(y, x), ca.jacobian(y, w)],
        )
        self.i_sat = float(theta[i_sat_index])

        # unsaturated: at rest, i_cmd = 0
        A, b_w, _, C, D_w = (np.array(M) for M in jac(np.zeros(model.nx), 0.0, theta))
        self.A, self.b_w, self.C, self.c_i = A, b_w.ravel(), C, C[I_CMD].copy()
        if np.any(D_w != 0):
            raise RuntimeError("outputs depend on the current noise sample: the baseline assumes they do not")

        # upper saturated region: a state whose command is twice the limit
        x_sat = 2 * self.i_sat * self.c_i / (self.c_i @ self.c_i)
        A_sat, _, b_i, _, _ = (np.array(M) for M in jac(x_sat, 0.0, theta))
        self.b_i = b_i.ravel()
        # exactness check of the decomposition: d x_next/dx with i_in held = A - b_i c_i
        self.decomposition_residual = float(np.max(np.abs(A_sat - (self.A - np.outer(self.b_i, self.c_i)))) / np.max(np.abs(self.A)))

    def run_numpy(self, w):
        """Plain numpy loop, x = A x + B u with u = [w_k, i_in - i_cmd]: Y[n_steps, len(HIL_OUTPUTS)]."""
        A, B, c_i, i_sat = self.A, np.column_stack([self.b_w, self.b_i]), self.c_i, self.i_sat
        X = np.empty((len(w), A.shape[0]))
        x = np.zeros(A.shape[0])
        for k in range(len(w)):
            X[k] = x
            i_cmd = c_i @ x
            i_in = np.clip(i_cmd, -i_sat, i_sat)
            x = A @ x + B @ np.array([w[k], i_in - i_cmd])
        return self.outputs(X)

    def run_numpy_tuned(self, w):
        """The same loop with fewer numpy calls per step: road input precomputed, scalar clip."""
        A, b_i, c_i, i_sat = self.A, self.b_i, self.c_i, self.i_sat
        road_in = np.outer(w, self.b_w)
        X = np.empty((len(w), A.shape[0]))
        x = np.zeros(A.shape[0])
        for k in range(len(w)):
            X[k] = x
            i_cmd = c_i @ x
            i_in = min(max(i_cmd, -i_sat), i_sat)
            x = A @ x + road_in[k]
            if i_in != i_cmd:
                x += b_i * (i_in - i_cmd)
        return self.outputs(X)

    def run_dlsim(self, w, Ts):
        """scipy.signal.dlsim of the unsaturated linear loop (exact only if nothing saturates)."""
        _, _, X = dlsim((self.A, self.b_w[:, None], np.eye(self.A.shape[0]), np.zeros((self.A.shape[0], 1)), Ts), w[:, None])
        return self.outputs(X)

    def outputs(self, X):
        """All HIL_OUTPUTS rows from the state history; i_in is the clipped command."""
        Y = X @ self.C.T
        Y[:, I_IN] = np.clip(Y[:, I_CMD], -self.i_sat, self.i_sat)
        return Y


def figures(Y) -> tuple[float, float]:
    """(fit ratio g [%] against the stroke demand, RMS applied current [A]), as simulate() does."""
    return metrics.fit_ratio_pct(Y[:, THETA_REF], Y[:, THETA_L]), metrics.rms(Y[:, I_IN])


def rel(a: float, b: float) -> float:
    """Relative difference of a from the reference b."""
    return abs(a - b) / abs(b)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per variant; the median is printed (default 7)")
    ap.add_argument("--seed", type=int, default=0, help="road noise seed (default 0)")
    ap.add_argument(
        "--road-convention",
        choices=road.CONVENTIONS,
        default="paper",
        help="'paper' (default, no saturation) or 'iso8608' (saturates: exercises the clip path)",
    )
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    params = nominal()
    if params.bench.F_c != 0:
        print("bench_simulate: the baseline is exact only without Coulomb friction (F_c = 0)", file=sys.stderr)
        return 2
    sc = Scenario(
        c_em_N_s_m=0.0,
        compensation=MODE,
        road_convention=args.road_convention,
        road_class="B",
        speed_kmh=70.0,
        duration_s=20.0,
        seed=args.seed,
        sensor_noise_deg=0.0,
        sensor_noise_N=0.0,
    )
    Ts = params.controller.Ts

    # --- one-off costs ---
    model, t_build = timed(hil_model, MODE)
    with fresh_compile_cache():
        cold, t_compile = timed(compile_loop, model.hil_step)
    loop = compiled_loop(model.hil_step)
    project, t_first = timed(simulate, params, sc)
    w, scen, theta, coeffs = loop_inputs(params, sc)
    lin, t_lin = timed(LinearisedStep, scen, theta, coeffs)
    n, x0 = len(w), np.zeros(model.nx)
    saturated = project.metrics["saturated_pct"] > 0

    # every variant below returns Y[n_steps, len(HIL_OUTPUTS)] for the same loop
    variants = {
        "project compiled loop only": lambda: loop.run(x0, w, scen, theta, coeffs)[1],
        "baseline numpy loop": lambda: lin.run_numpy(w),
        "baseline numpy loop, tuned": lambda: lin.run_numpy_tuned(w),
    }
    if not saturated:
        variants["baseline scipy dlsim (linear)"] = lambda: lin.run_dlsim(w, Ts)

    print(
        f"remsa-tune HiL loop benchmark: {MODE} compensation, c_em = 0, ISO-{sc.road_class} "
        f"{sc.speed_kmh:g} km/h ({sc.road_convention} road), {sc.duration_s:g} s, seed {sc.seed}"
    )
    print(
        f"steps: {n} (Ts = {Ts * 1e3:g} ms), state size {model.nx}, repeats {args.repeats}, "
        f"compiled loop native: {loop.native}, completed steps {project.completed_steps}"
    )
    print()
    print("one-off costs (not in the timings below)")
    print(f"  build symbolic model hil_model('{MODE}')            {t_build * 1e3:8.1f} ms")
    print(f"  generate C + compile, cold cache (native: {cold.native})  {t_compile * 1e3:8.1f} ms")
    print(f"  first simulate() call (load library, Jacobians)   {t_first * 1e3:8.1f} ms")
    print(f"  baseline: CasADi Jacobians -> numpy matrices      {t_lin * 1e3:8.1f} ms")
    print(f"  decomposition check |A_sat - (A - b_i c_i)|/|A| = {lin.decomposition_residual:.1e}")
    print()

    # --- agreement (untimed runs) ---
    g_ref, rms_ref = project.metrics["fit_ratio_pct"], project.metrics["rms_current_A"]
    theta_l_ref = project.signals["theta_l_rad"]
    print(f"agreement with project simulate() (saturated samples: {project.metrics['saturated_pct']:.2f} %)")
    print(f"  {'variant':<32}{'g [%]':>15}{'RMS i_in [A]':>15}{'rel. diff g':>13}{'rel. diff RMS':>15}{'max|d theta_l|/max|theta_l|':>29}")
    print(f"  {'project simulate()':<32}{g_ref:15.10f}{rms_ref:15.10f}")
    for name, run in variants.items():
        Y = run()
        g, r = figures(Y)
        d_theta = np.max(np.abs(Y[:, THETA_L] - theta_l_ref)) / np.max(np.abs(theta_l_ref))
        print(f"  {name:<32}{g:15.10f}{r:15.10f}{rel(g, g_ref):13.1e}{rel(r, rms_ref):15.1e}{d_theta:29.1e}")
    if saturated:
        print("  (scipy dlsim skipped: the current saturates, so the linear system is not the model)")
    print()

    # --- timings, once the model is built ---
    t_sim = median_time(lambda: simulate(params, sc), args.repeats)
    times = {name: median_time(run, args.repeats) for name, run in variants.items()}
    print(f"wall time once the model is built (median of {args.repeats})")
    print(f"  {'variant':<32}{'total [ms]':>12}{'per step [us]':>15}{'x simulate()':>14}")
    for name, t in {"project simulate()": t_sim, **times}.items():
        print(f"  {name:<32}{t * 1e3:12.2f}{t / n * 1e6:15.3f}{t / t_sim:14.1f}")
    print()
    t_loop = times["project compiled loop only"]
    for name in ("baseline numpy loop", "baseline numpy loop, tuned"):
        print(
            f"speed ratio {name + ' / project':<37} simulate(): {times[name] / t_sim:5.1f}x (target >= 20x), "
            f"compiled loop: {times[name] / t_loop:5.1f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
