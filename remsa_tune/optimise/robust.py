"""Robust tuning of PID, G_d and G_p across the REmSA load range, with CasADi gradients.

Decision variables (log-scaled): the PID's P, I, D, N; G_d's two real poles and its complex
pair's frequency and damping (order and relative degree 4 fixed, so G_d/G_p stays causal); the
load at which G_p is built -- or, with ``scheduled`` (default), G_p
built at the commanded c_em of each test (the "adaptive model following" the paper names as
future work: the HiL model knows c_em at every step). G_d's DC gain is set to exactly 1.

Objective: the worst case (or the mean) over the loads of 100 - g, plus a small weight on the
RMS current, subject at every load to RMS current <= ratio x the paper tuning's RMS current at
c_em = 0, to line pressures that keep a cavitation margin (4.3 sigma of p_h/2 within
pre-charge - minimum), and to a damping ratio >= min_damping for every pole of the HiL loop. g and the RMS
current are the stationary expectations of the linear covariance (``covariance.py``), exact for
the linear part of the same step function, so they hold for every road seed; the time-domain
check over seeds and unseen loads follows in ``evaluate``.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from ..analysis import linear_params
from ..errors import InfeasibleError
from ..models import road
from ..models.hil import hil_model
from ..params import Params
from ..tuning import Tuning
from .covariance import linearised_hil, stats_from_matrices

VARS = ("P", "I", "D", "N", "gd_p3_scale", "gd_p4_scale", "gd_pair_freq_scale", "gd_pair_damping_scale",
        "gp_cem_kNs_m")
BOUNDS = {"P": (0.05, 30.0), "I": (1e-3, 10.0), "D": (1e-4, 1.0), "N": (20.0, None), "gd_p3_scale": (0.1, 4.0),
          "gd_p4_scale": (0.25, 8.0), "gd_pair_freq_scale": (0.1, 4.0), "gd_pair_damping_scale": (0.3, 3.0),
          "gp_cem_kNs_m": (0.0, 3.0)}


@dataclass
class RobustOptions:
    cems: tuple = (0.0, 500.0, 1000.0, 1500.0)
    scheduled: bool = True
    objective: str = "worst"  # or "mean"
    rms_ratio: float = 1.3
    current_weight: float = 0.05  # on mean RMS / baseline RMS, in points of g
    starts: tuple = (1.0, 1.5, 2.0)  # G_d bandwidth factors of the starting points (multi-start)
    #: lower bounds of the PID gains as a fraction of the model file's (paper's) gains: the linear
    #: covariance cannot see seal friction or unmodelled dynamics, which only feedback rejects;
    #: without a floor the optimiser trades the feedback away for current (0 = no floor)
    pid_floor: float = 1.0
    variant_weight: float = 0.3  # weight of the plant variants' worst case beside the nominal's
    min_damping: float = 0.01
    road_class: str = "B"
    speed_kmh: float = 70.0
    road_convention: str = "paper"
    #: plant variants the tuning must hold on, as (k_h factor, c_h factor) of the model's values:
    #: the oil-temperature drift of section III-A (hot oil: stiffer, less damped) both ways
    variants: tuple = ((1.0, 1.0), (1.1, 0.7), (0.9, 1.3))
    #: sensor noise the real-time side sees: lever angle [deg] and load-cell force [N] (std);
    #: the feed-forward amplifies it into current, so a noisy rig wants a gentler G_d
    sensor_noise: tuple = (0.0, 0.0)
    #: line pressures stay within pre-charge -/+ p_h/2: keep PEAK_SIGMA x RMS(p_h)/2 below
    #: pre-charge - minimum (cavitation margin; the rig loop's watchdog trips at the minimum)
    precharge_bar: float = 18.0
    pressure_min_bar: float = 2.0
    peak_sigma: float = 4.3
    max_iter: int = 80
    progress: bool = True
    extra: dict = field(default_factory=dict)


def gd_poles(model: Params, s3, s4, sw, sz):
    """G_d's poles scaled from the model's: p3 x s3, p4 x s4, the pair's frequency x sw and its
    damping x sz (eq 16: a4 = w^2, a3 = 2 zeta w). Order and relative degree stay 4."""
    w0 = model["a4"] ** 0.5
    z0 = model["a3"] / (2 * w0)
    w = w0 * sw
    return model["p3"] * s3, model["p4"] * s4, 2 * z0 * sz * w, w**2


class _Problem:
    """v -> (A, B, C, D) and their derivatives at each load, through design and hil_step."""

    def __init__(self, model: Params, opts: RobustOptions):
        self.model, self.opts = model, opts
        self.mode = "mf"
        self.free = [v for v in VARS if v != "gp_cem_kNs_m" or not opts.scheduled]
        names = Params.names()
        base = np.array(linear_params(model).vector())
        v = ca.SX.sym("v", len(self.free))
        cem = ca.SX.sym("cem")
        var = ca.SX.sym("variant", 2)  # plant k_h and c_h factors
        cf = ca.SX.sym("c_friction")  # statistical linearisation of the seal friction [N*s/m]
        val = {n: v[i] for i, n in enumerate(self.free)}
        th = [ca.SX(x) for x in base]
        for k in ("P", "I", "D", "N"):
            th[names.index(k)] = ca.exp(val[k])
        p3, p4, a3, a4 = gd_poles(model, *(ca.exp(val[k]) for k in VARS[4:8]))
        for k, e in (("p3", p3), ("p4", p4), ("a3", a3), ("a4", a4), ("k2", p3 * p4 * a4)):
            th[names.index(k)] = e
        th[names.index("gp_cem")] = cem if opts.scheduled else 1000 * val["gp_cem_kNs_m"]
        th[names.index("c_p")] = base[names.index("c_p")] + cf
        th_plant = ca.vertcat(*th)
        th_model = ca.vertcat(*th)
        th_model[names.index("gp_cem")] = th[names.index("gp_cem")]
        b, omega0, scale = road.road_coefficients(opts.road_class, opts.speed_kmh, opts.road_convention,
                                                  model.road.n0, model.road.n_min, model.controller.Ts)
        self.noise_var = [scale**2, math.radians(opts.sensor_noise[0]) ** 2, opts.sensor_noise[1] ** 2]
        th_plant[names.index("gp_cem")] = 0  # the plant's own gp_cem is irrelevant
        th_plant[names.index("k_h")] = base[names.index("k_h")] * var[0]
        th_plant[names.index("c_h")] = base[names.index("c_h")] * var[1]
        co = hil_model(self.mode).design(th_model)
        A, B, C, D = linearised_hil(self.mode)(ca.vertcat(cem, b, omega0), th_plant, co)
        mats = [A, B, C, D]
        jacs = [ca.jacobian(ca.vec(M), v) for M in mats]
        self.fn = ca.Function("robust_mats", [v, cem, var, cf], mats + jacs)
        self.friction = friction_damping(model, opts)
        self.shapes = [M.shape for M in mats]
        self.Ts = model.controller.Ts

    def v0(self, bandwidth: float = 1.0) -> np.ndarray:
        m = self.model
        lb = math.log(bandwidth)
        x = {"P": math.log(m["P"]), "I": math.log(max(m["I"], 1e-3)), "D": math.log(max(m["D"], 1e-4)),
             "N": math.log(m["N"]), "gd_p3_scale": lb, "gd_p4_scale": lb, "gd_pair_freq_scale": lb,
             "gd_pair_damping_scale": 0.0,
             "gp_cem_kNs_m": m["gp_cem"] / 1000}
        return np.array([x[n] for n in self.free])

    def bounds(self):
        out = []
        for n in self.free:
            lo, hi = BOUNDS[n]
            if n in ("P", "I", "D") and self.opts.pid_floor > 0:
                lo = max(lo, self.opts.pid_floor * self.model[n])
            if n == "N":
                hi = 1.9 / self.Ts  # forward-Euler derivative filter stays stable
            if n in ("gp_cem_kNs_m",):
                out.append((lo, hi))
            else:
                out.append((math.log(lo), math.log(hi)))
        return out

    def at(self, v, cem, variant=(1.0, 1.0)):
        load = cem if self.opts.scheduled else None
        cf = float(np.interp(load, *zip(*sorted(self.friction.items())))) if load is not None else \
            float(np.mean(list(self.friction.values())))
        res = self.fn(v, cem, variant, cf)
        mats = [np.array(M) for M in res[:4]]
        jacs = []
        for (r, c), J in zip(self.shapes, res[4:]):
            J = np.array(J)  # (r*c, nv), column-major vec
            jacs.append(np.stack([J[:, j].reshape(c, r).T for j in range(J.shape[1])]))
        return mats, jacs

    def evaluate(self, v, cem, grad=True, variant=(1.0, 1.0)):
        (A, B, C, D), (dA, dB, dC, dD) = self.at(v, cem, variant)
        z = np.linalg.eigvals(A)
        if np.max(np.abs(z)) >= 1:
            return None
        st = stats_from_matrices(A, B, C, D, self.noise_var, *((dA, dB, dC, dD) if grad else ()))
        st["damping"], st["ddamping"] = self._damping(A, dA if grad else None)
        return st

    def _damping(self, A, dA, k: int = 3):
        """The k smallest pole damping ratios (continuous equivalents) and their gradients."""
        lam, U = np.linalg.eig(A)
        W = np.linalg.inv(U)  # rows: left eigenvectors, W U = I
        keep = [i for i in range(len(lam)) if abs(lam[i]) > 1e-9 and lam[i].imag >= -1e-12]
        s = np.log(lam[keep].astype(complex)) / self.Ts
        zeta = -s.real / np.abs(s)
        order = np.argsort(zeta)[:k]
        out, grads = zeta[order], []
        if dA is None:
            return out, None
        for o in order:
            i = keep[o]
            dlam = np.array([W[i] @ dA[j] @ U[:, i] for j in range(dA.shape[0])])
            ds = dlam / (lam[i] * self.Ts)
            si = s[o]
            m = abs(si)
            dzeta = -ds.real / m + si.real * (si.real * ds.real + si.imag * ds.imag) / m**3
            grads.append(dzeta)
        return out, np.array(grads)


def friction_damping(model: Params, opts: RobustOptions) -> dict:
    """c_em -> equivalent viscous damping of the model's seal friction, sqrt(2/pi) F_c / sigma_v.

    Statistical linearisation for a Gaussian piston speed of RMS sigma_v, taken from a run of
    the scenario with the model's own tuning at each load. Zero when the model has no F_c.
    """
    from ..sim.simulate import Scenario, simulate

    if model.bench.F_c <= 0:
        return {c: 0.0 for c in opts.cems}
    out = {}
    for c in opts.cems:
        r = simulate(model, Scenario(c_em_N_s_m=c, road_class=opts.road_class, speed_kmh=opts.speed_kmh,
                                     road_convention=opts.road_convention, duration_s=20.0, seed=0))
        sv = float(np.sqrt(np.mean(r.signals["v_p_m_s"] ** 2)))
        out[c] = math.sqrt(2 / math.pi) * model.bench.F_c / max(sv, 1e-6)
    return out


def _baseline(prob: _Problem, model: Params):
    """The paper tuning (nominal PID/G_d, G_p at gp_cem, not scheduled) at c_em = 0 and each load."""
    from .covariance import expected_performance

    b, omega0, scale = road.road_coefficients(prob.opts.road_class, prob.opts.speed_kmh, prob.opts.road_convention,
                                              model.road.n0, model.road.n_min, model.controller.Ts)
    sn = (math.radians(prob.opts.sensor_noise[0]), prob.opts.sensor_noise[1])
    return {c: expected_performance(model, model, "mf", c, b, omega0, scale, sn) for c in sorted({0.0, *prob.opts.cems})}


def optimise(model: Params, opts: RobustOptions | None = None) -> tuple[Tuning, dict]:
    """Robust tuning on ``model`` (nominal or identified). Raises InfeasibleError naming the
    load(s) where no stable tuning with the required damping was found."""
    opts = opts or RobustOptions()
    t0 = time.perf_counter()
    prob = _Problem(model, opts)
    base = _baseline(prob, model)
    rms_base = base[0.0]["rms_current_A"]
    if not math.isfinite(rms_base):
        raise InfeasibleError("the starting (paper) tuning is unstable at c_em = 0 N*s/m; cannot set the current budget")
    cases = [(c, var) for c in opts.cems for var in opts.variants]
    cems = [c for c, _ in cases]
    nv = len(prob.free)
    cache: dict = {}

    def ev(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = [prob.evaluate(x[:nv], c, variant=var) for c, var in cases]
        return cache[key]

    big = 1e3

    # the nominal plant's cases and the variants' cases: two epigraph variables (worst) or means
    nominal = np.array([tuple(var) == (1.0, 1.0) for _, var in cases])
    wts = np.where(nominal, 1.0, opts.variant_weight)
    n_t = 2 if opts.objective == "worst" else 0

    def f(x):
        st = ev(x)
        if any(s is None for s in st):
            return big
        rms = np.mean([s["rms_i"] for s in st]) / rms_base
        if opts.objective == "worst":
            return x[nv] + opts.variant_weight * x[nv + 1] + opts.current_weight * rms
        return np.sum(wts * [100 - s["g"] for s in st]) / np.sum(wts) + opts.current_weight * rms

    def fgrad(x):
        st = ev(x)
        g = np.zeros(len(x))
        if any(s is None for s in st):
            return g
        g[:nv] = opts.current_weight * np.mean([s["drms_i"] for s in st], axis=0) / rms_base
        if opts.objective == "worst":
            g[nv], g[nv + 1] = 1.0, opts.variant_weight
        else:
            g[:nv] += np.sum([-w * s["dg"] for w, s in zip(wts, st)], axis=0) / np.sum(wts)
        return g

    def _rows(x, st):
        """(value, gradient) of every inequality constraint >= 0."""
        for k, s in enumerate(st):
            if opts.objective == "worst":
                r = np.zeros(len(x))
                r[:nv] = s["dg"]
                r[nv + (0 if nominal[k] else 1)] = 1
                yield x[nv + (0 if nominal[k] else 1)] - (100 - s["g"]), r
            r = np.zeros(len(x))
            r[:nv] = -s["drms_i"]
            yield opts.rms_ratio * rms_base - s["rms_i"], r
            r = np.zeros(len(x))
            r[:nv] = -opts.peak_sigma * s["drms_p"] / 2 / p_budget
            yield 1 - opts.peak_sigma * s["rms_p"] / 2 / p_budget, r
            for z, dz in zip(s["damping"], s["ddamping"]):
                r = np.zeros(len(x))
                r[:nv] = dz
                yield z - opts.min_damping, r

    n_cons = len(cases) * ((1 if n_t else 0) + 2 + 3)
    p_budget = (opts.precharge_bar - opts.pressure_min_bar) * 1e5

    def cons(x):
        st = ev(x)
        if any(s is None for s in st):
            return -np.ones(n_cons)
        return np.array([v for v, _ in _rows(x, st)])

    def cjac(x):
        st = ev(x)
        if any(s is None for s in st):
            return np.zeros((n_cons, len(x)))
        return np.array([r for _, r in _rows(x, st)])

    it = [0]

    def report(x):
        it[0] += 1
        if opts.progress:
            st = ev(x)
            if all(s is not None for s in st):
                gs = f"{min(s['g'] for s in st):.2f}..{max(s['g'] for s in st):.2f}"
                rm = max(s["rms_i"] for s in st)
                print(f"  iter {it[0]:2d}  expected g {gs} % over {len(st)} load x plant cases, max RMS {rm:.2f} A "
                      f"(budget {opts.rms_ratio * rms_base:.2f} A)", file=sys.stderr, flush=True)

    best, best_viol = None, None
    for k, bw in enumerate(opts.starts):
        v0 = prob.v0(bw)
        st0 = [prob.evaluate(v0, c, grad=False, variant=var) for c, var in cases]
        if any(s is None for s in st0):
            continue
        t_start = max(100 - s["g"] for s in st0)
        x0 = np.concatenate([v0, [t_start + 1.0] * n_t])
        bounds = prob.bounds() + [(0.0, 100.0)] * n_t
        if opts.progress:
            print(f"  start {k + 1}/{len(opts.starts)}: G_d bandwidth x{bw:g}", file=sys.stderr, flush=True)
        res = minimize(f, x0, jac=fgrad, bounds=bounds, constraints=[{"type": "ineq", "fun": cons, "jac": cjac}],
                       method="SLSQP", options={"maxiter": opts.max_iter, "ftol": 1e-7}, callback=report)
        viol = float(max(0.0, -np.min(cons(res.x))))
        # the feasible result with the best objective; failing any, the least violating one
        if best is None or (viol <= 1e-6 and (best_viol > 1e-6 or f(res.x) < f(best.x))) or \
                (best_viol > 1e-6 and viol < best_viol):
            best, best_viol = res, viol
    if best is None:
        raise InfeasibleError("every starting tuning is unstable at some load; cannot tune "
                              f"(loads {', '.join(f'{c:g}' for c in opts.cems)} N*s/m)")
    res = best
    v = res.x[:nv]
    final = [prob.evaluate(v, c, grad=False, variant=var) for c, var in cases]
    bad = sorted({c for c, s in zip(cems, final) if s is None or min(s["damping"]) < opts.min_damping - 1e-6})
    if bad:
        raise InfeasibleError("no stable tuning with pole damping >= "
                              f"{opts.min_damping:g} found at c_em = {', '.join(f'{c:g}' for c in bad)} N*s/m")
    if best_viol > 1e-3:
        worst = min(range(len(cases)), key=lambda i: min(cons(res.x)[i * (n_cons // len(cases)):
                                                                     (i + 1) * (n_cons // len(cases))]))
        raise InfeasibleError(f"no tuning meets the current ({opts.rms_ratio:g} x baseline) and pressure limits at "
                              f"c_em = {cases[worst][0]:g} N*s/m (plant variant k_h x{cases[worst][1][0]:g}, "
                              f"c_h x{cases[worst][1][1]:g})")
    tuning = _tuning_from(v, prob, model, opts)
    info = {"seconds": time.perf_counter() - t0, "iterations": it[0], "optimizer": str(res.message),
            "expected": [{"c_em_N_s_m": c, "k_h_factor": var[0], "c_h_factor": var[1], "fit_ratio_pct": s["g"],
                          "rms_current_A": s["rms_i"], "rms_pressure_delta_bar": s["rms_p"] / 1e5,
                          "min_damping": float(min(s["damping"]))}
                         for (c, var), s in zip(cases, final)],
            "baseline_expected": {f"{c:g}": b for c, b in base.items()}, "rms_budget_A": opts.rms_ratio * rms_base}
    return tuning, info


def _tuning_from(v, prob: _Problem, model: Params, opts: RobustOptions) -> Tuning:
    val = dict(zip(prob.free, v))
    p3, p4, a3, a4 = gd_poles(model, *(math.exp(val[k]) for k in VARS[4:8]))
    base = Tuning.from_params(model, "mf", opts.scheduled)
    pid = {**base.pid, **{k: math.exp(val[k]) for k in ("P", "I", "D", "N")}}
    gd = {"k2": p3 * p4 * a4, "p3": p3, "p4": p4, "a3": a3, "a4": a4}
    gp_cem = 0.0 if opts.scheduled else 1000 * val["gp_cem_kNs_m"]
    if model.bench.F_c <= 0:
        fd = {}
    elif opts.scheduled:
        fd = {str(float(c)): float(v) for c, v in prob.friction.items()}
    else:  # one G_p: one equivalent damping (the loads' mean), as the optimiser used it
        fd = {"0.0": float(np.mean(list(prob.friction.values())))}
    return base.with_values(pid=pid, gd=gd, gp_cem=gp_cem, friction_damping=fd)
