"""The tracking bound: the best fit ratio any controller could reach on a bench model.

An optimal-control problem over a stretch of the stroke demand theta_ref (taken from a run of
the HiL loop, then held fixed: full preview, open loop): find the drive current sequence
|i| <= i_sat that makes the bench model's lever angle follow theta_ref best,

    min  sum_k (theta_ref[k] - theta_l[k])^2    s.t.  x[k+1] = bench_step(x[k], i[k])   (eqs 1-3, 11, 13),

with the one bench step of ``models.hil`` (seal friction, drive lag and all), the initial state
free. Multiple shooting, solved by IPOPT through CasADi (exact derivatives). g of the optimum
(eq 17 over the stretch) is the physical limit a tuning can be compared with.
"""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from .. import metrics
from ..models import bench
from ..models.hil import bench_step
from ..models.symbols import ParamView
from ..params import Params
from ..scenario import DEFAULT_ROAD

#: state scales for the NLP: x_p [m], omega_m [rad/s], p_h [Pa], v_p [m/s], i_m [A]
STATE_SCALE = (1e-3, 1.0, 1e6, 0.05, 10.0)


def tracking_bound(
    plant: Params,
    c_em: float,
    *,
    tuning=None,
    seed: int = 0,
    start_s: float = 5.0,
    horizon_s: float = 2.0,
    road_convention: str = DEFAULT_ROAD.road_convention,
    max_iter: int = 300,
) -> dict:
    """Best g [%] over ``horizon_s`` of the stroke demand of a run of ``plant`` (with ``tuning``).

    Returns the bound, the RMS current of the optimal sequence, and the tuning's own g over the
    same stretch of the same run (``tuning_fit_ratio_pct``), so the two compare directly.
    """
    from ..sim.simulate import Scenario, simulate

    Ts = plant.controller.Ts
    run = simulate(
        plant, Scenario(c_em_N_s_m=c_em, road_convention=road_convention, seed=seed, duration_s=start_s + horizon_s + 4 * Ts), tuning=tuning
    )
    k0, n = int(round(start_s / Ts)), int(round(horizon_s / Ts))
    ref = run.signals["theta_ref_rad"][k0 : k0 + n + 1]
    if len(ref) < n + 1:
        raise ArithmeticError("the run diverged before the bound's stretch")
    p = ParamView(ca.DM(plant.vector()))
    S = ca.DM(STATE_SCALE)
    xs, us = ca.SX.sym("x", bench.NX), ca.SX.sym("u")
    step = ca.Function("bound_step", [xs, us], [bench_step(S * xs, us, c_em, p) / S])
    X = ca.MX.sym("X", bench.NX, n + 1)
    U = ca.MX.sym("U", 1, n)
    th = X[bench.IX["x_p_m"], :] * STATE_SCALE[0] / plant.remsa.l_r
    scale = float(np.std(ref)) or 1.0
    f = ca.sumsqr((th - ca.DM(ref).T) / scale) / (n + 1)
    g = ca.vec(X[:, 1:] - step.map(n, "serial")(X[:, :-1], U))
    i_sat = plant.bench.i_sat
    lbx = np.concatenate([np.full(bench.NX * (n + 1), -np.inf), np.full(n, -i_sat)])
    ubx = -lbx
    x0 = np.zeros((bench.NX, n + 1))
    x0[bench.IX["x_p_m"], :] = ref * plant.remsa.l_r / STATE_SCALE[0]
    w0 = np.concatenate([x0.ravel(order="F"), run.signals["i_in_A"][k0 : k0 + n]])
    solver = ca.nlpsol(
        "tracking_bound",
        "ipopt",
        {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": f, "g": g},
        {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": max_iter, "ipopt.sb": "yes", "ipopt.tol": 1e-8},
    )
    logging.getLogger(__name__).info("tracking bound: %d steps at c_em = %g N*s/m", n, c_em)
    sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    w = np.array(sol["x"]).ravel()
    Xo = w[: bench.NX * (n + 1)].reshape((bench.NX, n + 1), order="F")
    Uo = w[bench.NX * (n + 1) :]
    th_opt = Xo[bench.IX["x_p_m"]] * STATE_SCALE[0] / plant.remsa.l_r
    stats = solver.stats()
    return {
        "fit_ratio_pct": metrics.fit_ratio_pct(ref, th_opt),
        "rms_current_A": metrics.rms(Uo),
        "peak_current_A": float(np.max(np.abs(Uo))),
        "horizon_s": horizon_s,
        "start_s": start_s,
        "c_em_N_s_m": c_em,
        "seed": seed,
        "solver": stats.get("return_status", ""),
        "converged": bool(stats.get("success", False)),
        "tuning_fit_ratio_pct": metrics.fit_ratio_pct(ref, run.signals["theta_l_rad"][k0 : k0 + n + 1]),
        "tuning_rms_current_A": metrics.rms(run.signals["i_in_A"][k0 : k0 + n]),
    }
