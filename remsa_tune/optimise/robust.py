"""Robust tuning of PID, G_d and G_p across the REmSA load range, with CasADi gradients.

Decision variables (log-scaled): the PID's P, I, D, N; G_d's two real poles and its complex
pair's frequency and damping (order and relative degree 4 fixed, so G_d/G_p stays causal); the
load at which G_p is built -- or, with ``scheduled`` (default), G_p
built at the commanded c_em of each test (the "adaptive model following" the paper names as
future work: the HiL model knows c_em at every step). G_d's DC gain is set to exactly 1.

Objective: the worst case (or the mean) over the loads of 100 - g, plus a small weight on the
RMS current, subject at every load to RMS current <= ratio x the paper tuning's RMS current at
c_em = 0, to line pressures that keep a cavitation margin (4.3 sigma of p_h/2 within
pre-charge - minimum), to a commanded peak current within ``peak_command_max_fraction`` of i_sat
(statistically: PEAK_SIGMA x the RMS of i_cmd, the friction feed-forward's share included), and to
a damping ratio >= min_damping for every pole of the HiL loop. g and the RMS
current are the stationary expectations of the linear covariance (``covariance.py``), exact for
the linear part of the same step function, so they hold for every road seed. The friction
feed-forward's reversals are not linear: after the solve, time-domain runs of the tuning on the
model (each load, and c_em switching 0 <-> the top load at 10 Hz) measure the commanded peak and
the time at the drive limit; where either is over its limit, the statistical peak budget is
tightened by the measured excess and the problem re-solved from there (``peak_rounds`` times at
most, then InfeasibleError). The time-domain check over seeds and unseen loads follows in
``workflow``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from ..analysis import linear_params
from ..covariance import linearised_hil, stats_from_matrices
from ..errors import InfeasibleError
from ..metrics import PEAK_SIGMA
from ..models import road
from ..models.hil import hil_model
from ..names import index_map
from ..params import PAPER_LOADS_N_S_M, Params, TwinParams
from ..progress import bar as progress_bar
from ..scenario import DEFAULT_ROAD
from ..tuning import Tuning
from ..verdict import PEAK_SHARE_OF_ISAT

VARS = ("P", "I", "D", "N", "gd_p3_scale", "gd_p4_scale", "gd_pair_freq_scale", "gd_pair_damping_scale", "gp_cem_kNs_m")
BOUNDS = {
    "P": (0.05, 30.0),
    "I": (1e-3, 10.0),
    "D": (1e-4, 1.0),
    "N": (20.0, None),
    "gd_p3_scale": (0.1, 4.0),
    "gd_p4_scale": (0.25, 8.0),
    "gd_pair_freq_scale": (0.1, 4.0),
    "gd_pair_damping_scale": (0.3, 3.0),
    "gp_cem_kNs_m": (0.0, 3.0),
}


@dataclass
class RobustOptions:
    cems: tuple = PAPER_LOADS_N_S_M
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
    road_class: str = DEFAULT_ROAD.road_class
    speed_kmh: float = DEFAULT_ROAD.speed_kmh
    road_convention: str = DEFAULT_ROAD.road_convention
    #: plant variants the tuning must hold on, as (k_h factor, c_h factor) of the model's values:
    #: the oil-temperature drift of section III-A (hot oil: stiffer, less damped) both ways
    variants: tuple = ((1.0, 1.0), (1.1, 0.7), (0.9, 1.3))
    #: sensor noise the real-time side sees: lever angle [deg] and load-cell force [N] (std);
    #: the feed-forward amplifies it into current, so a noisy rig wants a gentler G_d.
    #: None: the model's [sensors] table (noise and quantisation), as the rig will have it
    sensor_noise: tuple | None = None
    #: delay margin at the drive input [s]: at every load the loop must stay stable (pole
    #: damping >= min_damping) with this much extra drive lag (first order) on the model's;
    #: the delay margin itself is then computed with python-control and reported
    delay_margin_min_s: float = 1e-3
    #: absolute RMS current budget [A], beside rms_ratio x the paper tuning's
    rms_max_A: float = 12.0
    #: the PID's derivative filter (forward Euler) keeps N*Ts <= this (pole at 1 - N*Ts >= 0.5)
    max_n_ts: float = 0.5
    #: every G_d pole stays below this fraction of the Nyquist frequency pi/Ts
    max_gd_pole_nyquist: float = 0.5
    #: add the seal friction to G_p's model as statistical-linearisation damping (the friction
    #: feed-forward of models.control compensates it instead; True is the older design)
    friction_linearisation: bool = False
    #: line pressures stay within pre-charge -/+ p_h/2: keep PEAK_SIGMA x RMS(p_h)/2 below
    #: pre-charge - minimum (cavitation margin; the rig loop's watchdog trips at the minimum)
    precharge_bar: float = TwinParams().precharge_bar
    pressure_min_bar: float = 2.0
    peak_sigma: float = PEAK_SIGMA
    #: the commanded current's peak stays within this share of i_sat (0.6: 42 A at 70 A), in the NLP
    #: as PEAK_SIGMA x RMS(i_cmd) and in the time-domain check after it (the tuning records it, and
    #: the deployment gate holds the build to it)
    peak_command_max_fraction: float = PEAK_SHARE_OF_ISAT
    #: the largest share of the time-domain check's samples with the command beyond +-i_sat [%]
    saturated_max_pct: float = 0.01
    #: re-solves with a tightened statistical peak budget when the time-domain peak is over
    peak_rounds: int = 3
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


class Variant(NamedTuple):
    """A plant the design must hold on: the model's k_h and c_h scaled, plus extra drive lag."""

    k_h_factor: float = 1.0
    c_h_factor: float = 1.0
    extra_drive_lag_s: float = 0.0


VI = index_map("VariantIndex", Variant._fields)
NOMINAL_PLANT = Variant()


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
        var = ca.SX.sym("variant", len(Variant._fields))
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
        b, omega0, scale = road.coefficients(model, opts.road_class, opts.speed_kmh, opts.road_convention)
        self.sensor_noise = sensor_noise(model, opts)
        self.noise_var = [scale**2, math.radians(self.sensor_noise[0]) ** 2, self.sensor_noise[1] ** 2]
        th_plant[names.index("gp_cem")] = 0  # the plant's own gp_cem is irrelevant
        th_plant[names.index("k_h")] = base[names.index("k_h")] * var[VI.k_h_factor]
        th_plant[names.index("c_h")] = base[names.index("c_h")] * var[VI.c_h_factor]
        th_plant[names.index("tau_drive")] = base[names.index("tau_drive")] + var[VI.extra_drive_lag_s]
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
        x = {
            "P": math.log(m["P"]),
            "I": math.log(max(m["I"], 1e-3)),
            "D": math.log(max(m["D"], 1e-4)),
            "N": math.log(m["N"]),
            "gd_p3_scale": lb,
            "gd_p4_scale": lb,
            "gd_pair_freq_scale": lb,
            "gd_pair_damping_scale": 0.0,
            "gp_cem_kNs_m": m["gp_cem"] / 1000,
        }
        return np.array([x[n] for n in self.free])

    def bounds(self):
        out = []
        for n in self.free:
            lo, hi = BOUNDS[n]
            if n in ("P", "I", "D") and self.opts.pid_floor > 0:
                lo = max(lo, self.opts.pid_floor * self.model[n])
            if n == "N":
                hi = self.opts.max_n_ts / self.Ts  # forward-Euler derivative filter well damped
            if n in GD_POLE_OF:
                hi = min(hi, self.opts.max_gd_pole_nyquist * math.pi / self.Ts / self.gd_pole_rad_s(n))
                lo = min(lo, hi)
            if n in ("gp_cem_kNs_m",):
                out.append((lo, hi))
            else:
                out.append((math.log(lo), math.log(hi)))
        return out

    def gd_pole_rad_s(self, var: str) -> float:
        """The model's G_d pole (magnitude, rad/s) that a scale variable multiplies."""
        m = self.model
        return {"p3": m["p3"], "p4": m["p4"], "pair": m["a4"] ** 0.5}[GD_POLE_OF[var]]

    def at(self, v, cem, variant=NOMINAL_PLANT):
        variant = Variant(*variant)  # (k_h factor, c_h factor[, extra drive lag s])
        cf = float(np.mean(list(self.friction.values())))  # one value: the one build's step carries no load table of it
        res = self.fn(v, cem, variant, cf)
        mats = [np.array(M) for M in res[:4]]
        jacs = []
        for (r, c), J in zip(self.shapes, res[4:]):
            J = np.array(J)  # (r*c, nv), column-major vec
            jacs.append(np.stack([J[:, j].reshape(c, r).T for j in range(J.shape[1])]))
        return mats, jacs

    def evaluate(self, v, cem, grad=True, variant=NOMINAL_PLANT):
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


GD_POLE_OF = {"gd_p3_scale": "p3", "gd_p4_scale": "p4", "gd_pair_freq_scale": "pair"}


def sensor_noise(model: Params, opts: RobustOptions) -> tuple[float, float]:
    """(angle [deg], force [N]) white-noise std the design assumes: the options', or the model's
    [sensors] table (noise and quantisation)."""
    if opts.sensor_noise is not None:
        return float(opts.sensor_noise[0]), float(opts.sensor_noise[1])
    return model.sensors.angle_std_deg, model.sensors.force_std_N


def _load_scenario(opts: RobustOptions, c_em: float):
    """The time-domain run at one load that friction_damping and friction_current_var measure on:
    the tuning's road, 20 s, seed 0."""
    from ..sim.simulate import Scenario

    return Scenario(
        c_em_N_s_m=c_em, road_class=opts.road_class, speed_kmh=opts.speed_kmh, road_convention=opts.road_convention, duration_s=20.0, seed=0
    )


def friction_damping(model: Params, opts: RobustOptions) -> dict:
    """c_em -> equivalent viscous damping of the model's seal friction, sqrt(2/pi) F_c / sigma_v.

    Statistical linearisation for a Gaussian piston speed of RMS sigma_v, taken from a run of
    the scenario with the model's own tuning at each load. Zero when the model has no F_c.
    """
    from ..sim.simulate import simulate

    if model.bench.F_c <= 0 or not opts.friction_linearisation:
        return {c: 0.0 for c in opts.cems}
    out = {}
    for c in opts.cems:
        r = simulate(model, _load_scenario(opts, c))
        sv = float(np.sqrt(np.mean(r.signals["v_p_m_s"] ** 2)))
        out[c] = math.sqrt(2 / math.pi) * model.bench.F_c / max(sv, 1e-6)
    return out


def friction_current_var(model: Params, opts: RobustOptions) -> dict:
    """c_em -> the variance [A^2] that the seal friction and its feed-forward add to the drive
    current, which the linear covariance cannot see: two time-domain runs of the model's own
    tuning per load, with and without the friction (feed-forward and plant alike)."""
    from ..sim.simulate import simulate
    from ..tuning import Tuning

    if model.bench.F_c <= 0:
        return {c: 0.0 for c in opts.cems}
    out = {}
    for c in opts.cems:
        sc = _load_scenario(opts, c)
        rms = [
            simulate(m, sc, tuning=Tuning.from_params(m, "mf", scheduled=opts.scheduled)).metrics["rms_current_A"]
            for m in (model, model.replace(F_c=0.0))
        ]
        out[c] = max(rms[0] ** 2 - rms[1] ** 2, 0.0) if all(map(math.isfinite, rms)) else 0.0
    return out


def _baseline(prob: _Problem, model: Params):
    """The paper tuning (nominal PID/G_d, G_p at gp_cem, not scheduled) at c_em = 0 and each load."""
    from ..covariance import expected_performance

    b, omega0, scale = road.coefficients(model, prob.opts.road_class, prob.opts.speed_kmh, prob.opts.road_convention)
    sn = (math.radians(prob.sensor_noise[0]), prob.sensor_noise[1])
    return {c: expected_performance(model, model, "mf", c, b, omega0, scale, sn) for c in sorted({0.0, *prob.opts.cems})}


@dataclass(frozen=True)
class Case:
    """One linear case of the design: a load, a plant variant, and what it enters."""

    c_em: float
    variant: Variant
    performance: bool  # enters the objective and the current/pressure limits (else: stability only)

    @property
    def nominal(self) -> bool:
        return self.variant == NOMINAL_PLANT


class RobustNLP:
    """The nonlinear program of robust tuning over the cases, in SLSQP's terms.

    x = [decision variables v (log-scaled, see VARS), epigraph variables t (objective "worst":
    t_nominal >= 100 - g over the nominal-plant cases, t_variant over the variant cases)].
    Constraints (>= 0), per performance case: the epigraph rows, RMS current <= budget, the
    cavitation margin, the statistical commanded peak PEAK_SIGMA x sqrt(RMS(i_cmd)^2 + the friction
    feed-forward's variance) <= ``peak_budget_A``; per case (performance and delay-margin): pole
    damping >= min_damping.
    """

    def __init__(self, prob: _Problem, rms_budget_A: float, extra_var: dict | None = None, peak_budget_A: float = math.inf):
        opts = prob.opts
        self.prob, self.opts, self.budget = prob, opts, rms_budget_A
        #: the statistical commanded-peak budget [A]; ``optimise`` tightens it after a time-domain check
        self.peak_budget = peak_budget_A
        self.extra_var = {c: (extra_var or {}).get(c, 0.0) for c in opts.cems}
        #: per load, what the linear part may use: the budget less the friction feed-forward's share
        self.linear_budget = {
            c: math.sqrt(max(rms_budget_A**2 - (extra_var or {}).get(c, 0.0), (0.5 * rms_budget_A) ** 2)) for c in opts.cems
        }
        perf = [Case(c, Variant(*v), True) for c in opts.cems for v in opts.variants]
        lag = [Case(c, Variant(extra_drive_lag_s=opts.delay_margin_min_s), False) for c in opts.cems] if opts.delay_margin_min_s > 0 else []
        self.cases = perf + lag
        self.nv = len(prob.free)
        self.n_t = 2 if opts.objective == "worst" else 0
        self.p_budget = (opts.precharge_bar - opts.pressure_min_bar) * 1e5
        self._key, self._stats = None, None

    def stats(self, x):
        """Linear statistics of every case at x (cached for the last x: SLSQP asks f, g, c, J)."""
        key = np.asarray(x).tobytes()
        if key != self._key:
            self._key = key
            self._stats = [self.prob.evaluate(x[: self.nv], c.c_em, variant=c.variant) for c in self.cases]
        return self._stats

    def _perf(self, st):
        return [(c, s) for c, s in zip(self.cases, st) if c.performance]

    def objective(self, x) -> float:
        st = self.stats(x)
        if any(s is None for s in st):
            return 1e3
        perf = self._perf(st)
        rms = np.mean([s["rms_i"] for _, s in perf]) / self.budget
        if self.n_t:
            return x[self.nv] + self.opts.variant_weight * x[self.nv + 1] + self.opts.current_weight * rms
        w = np.array([1.0 if c.nominal else self.opts.variant_weight for c, _ in perf])
        return np.sum(w * [100 - s["g"] for _, s in perf]) / np.sum(w) + self.opts.current_weight * rms

    def gradient(self, x) -> np.ndarray:
        st = self.stats(x)
        g = np.zeros(len(x))
        if any(s is None for s in st):
            return g
        perf = self._perf(st)
        g[: self.nv] = self.opts.current_weight * np.mean([s["drms_i"] for _, s in perf], axis=0) / self.budget
        if self.n_t:
            g[self.nv], g[self.nv + 1] = 1.0, self.opts.variant_weight
        else:
            w = np.array([1.0 if c.nominal else self.opts.variant_weight for c, _ in perf])
            g[: self.nv] += np.sum([-wk * s["dg"] for wk, (_, s) in zip(w, perf)], axis=0) / np.sum(w)
        return g

    def rows(self, x):
        """(case index, kind, value, gradient) of every inequality constraint value >= 0."""
        st = self.stats(x)
        nv, o = self.nv, self.opts
        for k, (c, s) in enumerate(zip(self.cases, st)):

            def row(dv, extra=None):
                r = np.zeros(len(x))
                r[:nv] = dv
                if extra is not None:
                    r[extra] = 1
                return r

            if c.performance:
                if self.n_t:
                    it = nv + (0 if c.nominal else 1)
                    yield k, "fit ratio", x[it] - (100 - s["g"]), row(s["dg"], it)
                yield k, "RMS current", self.linear_budget[c.c_em] - s["rms_i"], row(-s["drms_i"])
                peak = o.peak_sigma * math.sqrt(s["rms_i"] ** 2 + self.extra_var[c.c_em])
                dpeak = o.peak_sigma**2 * s["rms_i"] * s["drms_i"] / max(peak, 1e-12)
                yield k, "commanded peak current", 1 - peak / self.peak_budget, row(-dpeak / self.peak_budget)
                yield (
                    k,
                    "cavitation",
                    1 - o.peak_sigma * s["rms_p"] / 2 / self.p_budget,
                    row(-o.peak_sigma * s["drms_p"] / 2 / self.p_budget),
                )
            for z, dz in zip(s["damping"], s["ddamping"]):
                yield k, "pole damping", z - o.min_damping, row(dz)

    @property
    def n_cons(self) -> int:
        per_perf = (1 if self.n_t else 0) + 3 + 3
        return sum(per_perf if c.performance else 3 for c in self.cases)

    def constraints(self, x) -> np.ndarray:
        if any(s is None for s in self.stats(x)):
            return -np.ones(self.n_cons)
        return np.array([v for _, _, v, _ in self.rows(x)])

    def jacobian(self, x) -> np.ndarray:
        if any(s is None for s in self.stats(x)):
            return np.zeros((self.n_cons, len(x)))
        return np.array([r for _, _, _, r in self.rows(x)])

    def statistical_peak_A(self, s, c_em: float) -> float:
        """PEAK_SIGMA x the RMS commanded current of one case's statistics, friction share included."""
        return self.opts.peak_sigma * math.sqrt(s["rms_i"] ** 2 + self.extra_var.get(c_em, 0.0))

    def worst_violation(self, x):
        """(case, constraint kind, value) of the most violated constraint at x."""
        k, kind, v, _ = min(self.rows(x), key=lambda r: r[2])
        return self.cases[k], kind, v

    def start(self, bandwidth: float):
        """x0 and bounds from the starting G_d bandwidth factor, or None if it is unstable somewhere."""
        v0 = self.prob.v0(bandwidth)
        bounds = self.prob.bounds()
        v0 = np.clip(v0, [b[0] for b in bounds], [b[1] for b in bounds])
        st0 = [self.prob.evaluate(v0, c.c_em, grad=False, variant=c.variant) for c in self.cases]
        if any(s is None for s in st0):
            return None
        t0 = max(100 - s["g"] for c, s in zip(self.cases, st0) if c.performance)
        return np.concatenate([v0, [t0 + 1.0] * self.n_t]), bounds + [(0.0, 100.0)] * self.n_t


def _check_options(opts: RobustOptions) -> None:
    """The peak and saturation limits in range (one UserError naming the field)."""
    from ..inputs import bounded

    bounded("peak_command_max_fraction", opts.peak_command_max_fraction, 0.0, 1.0, low_open=True)
    bounded("saturated_max_pct", opts.saturated_max_pct, 0.0, 100.0, "%")
    bounded("peak_rounds", opts.peak_rounds, 0, 20, integer=True)


def _solve(nlp: RobustNLP, x0, bounds, label: str, budget: float):
    """One SLSQP solve from x0: (result, worst constraint violation)."""
    opts = nlp.opts
    bar = progress_bar(opts.max_iter, label, opts.progress)

    def report(x):
        st = nlp.stats(x)
        if all(s is not None for s in st):
            gs = [s["g"] for c, s in zip(nlp.cases, st) if c.performance]
            bar.set_postfix_str(f"g {min(gs):.2f}..{max(gs):.2f} %, max RMS {max(s['rms_i'] for s in st):.2f} A of {budget:.2f} A")
        bar.update(1)

    res = minimize(
        nlp.objective,
        x0,
        jac=nlp.gradient,
        bounds=bounds,
        method="SLSQP",
        callback=report,
        constraints=[{"type": "ineq", "fun": nlp.constraints, "jac": nlp.jacobian}],
        options={"maxiter": opts.max_iter, "ftol": 1e-7},
    )
    bar.close()
    return res, float(max(0.0, -np.min(nlp.constraints(res.x))))


def peak_check_scenarios(opts: RobustOptions, model: Params) -> dict:
    """label -> the time-domain runs the commanded peak and the time at the limit are checked on:
    each load of the tuning, and c_em switching 0 <-> the top load at 10 Hz (seed 0, 20 s, the
    tuning's road and sensor noise)."""
    from dataclasses import replace

    from ..cem_profile import CemProfile
    from ..sim.simulate import Scenario

    base = Scenario(
        road_class=opts.road_class,
        speed_kmh=opts.speed_kmh,
        road_convention=opts.road_convention,
        duration_s=20.0,
        seed=0,
        sensor_noise_deg=None if opts.sensor_noise is None else float(opts.sensor_noise[0]),
        sensor_noise_N=None if opts.sensor_noise is None else float(opts.sensor_noise[1]),
    )
    out = {f"{c:g}": replace(base, c_em_N_s_m=c) for c in opts.cems}
    top = max(opts.cems)
    if top > 0:
        out[f"0 <-> {top:g} at 10 Hz"] = replace(base, cem_profile=CemProfile("square", 0.0, top, 0.1))
    return out


def time_domain_peaks(model: Params, tuning: Tuning, opts: RobustOptions) -> dict:
    """label -> applied and commanded peak [A] and time at the limit [%] of ``tuning`` on ``model``
    (``peak_check_scenarios``: the one build as deployed, friction feed-forward and drive limit in)."""
    from ..sim.simulate import simulate

    out = {}
    for label, sc in peak_check_scenarios(opts, model).items():
        m = simulate(model, sc, tuning=tuning).metrics
        out[label] = {k: float(m[k]) for k in ("peak_current_A", "peak_command_A", "saturated_pct", "rms_current_A", "fit_ratio_pct")}
    return out


def _peak_excess(td: dict, peak_max_A: float, sat_max_pct: float):
    """(label, figure, value, limit) of the worst time-domain miss, or None."""
    worst = None
    for label, m in td.items():
        pk, sat = m["peak_command_A"], m["saturated_pct"]
        if not (math.isfinite(pk) and pk <= peak_max_A):
            r = (pk / peak_max_A if math.isfinite(pk) else math.inf, label, "commanded peak current [A]", pk, peak_max_A)
            worst = max(worst or r, r)
        if not (math.isfinite(sat) and sat <= sat_max_pct):
            r = (math.inf, label, "time at the drive limit [%]", sat, sat_max_pct)
            worst = max(worst or r, r)
    return None if worst is None else worst[1:]


def optimise(model: Params, opts: RobustOptions | None = None) -> tuple[Tuning, dict]:
    """Robust tuning on ``model`` (nominal or identified). Raises InfeasibleError naming the
    load(s) where no stable tuning with the required damping was found, or where no tuning keeps
    the commanded peak and the time at the limit within theirs."""
    opts = opts or RobustOptions()
    _check_options(opts)
    t0 = time.perf_counter()
    prob = _Problem(model, opts)
    base = _baseline(prob, model)
    rms_base = base[0.0]["rms_current_A"]
    if not math.isfinite(rms_base):
        raise InfeasibleError("the starting (paper) tuning is unstable at c_em = 0 N*s/m; cannot set the current budget")
    budget = min(opts.rms_ratio * rms_base, opts.rms_max_A)
    peak_max = opts.peak_command_max_fraction * model.bench.i_sat
    fric_var = friction_current_var(model, opts)
    nlp = RobustNLP(prob, budget, fric_var, peak_budget_A=peak_max)
    log = logging.getLogger(__name__)
    best, best_viol, best_bounds, iters = None, math.inf, None, 0  # best_viol is read only once best is set
    for k, bw in enumerate(opts.starts):
        start = nlp.start(bw)
        if start is None:
            continue
        x0, bounds = start
        log.info("start %d/%d: G_d bandwidth x%g", k + 1, len(opts.starts), bw)
        res, viol = _solve(nlp, x0, bounds, f"tuning, start {k + 1}/{len(opts.starts)}", budget)
        iters += int(res.nit)
        # the feasible result with the best objective; failing any, the least violating one
        if (
            best is None
            or (viol <= 1e-6 and (best_viol > 1e-6 or nlp.objective(res.x) < nlp.objective(best.x)))
            or (best_viol > 1e-6 and viol < best_viol)
        ):
            best, best_viol, best_bounds = res, viol, bounds
    if best is None:
        raise InfeasibleError(
            f"every starting tuning is unstable at some load; cannot tune (loads {', '.join(f'{c:g}' for c in opts.cems)} N*s/m)"
        )
    res = best
    nv = nlp.nv
    rounds: list[dict] = []
    while True:
        _feasible_or_raise(nlp, prob, res, best_viol, budget, opts)
        v = res.x[:nv]
        tuning = _tuning_from(v, prob, model, opts)
        td = time_domain_peaks(model, tuning, opts)
        miss = _peak_excess(td, peak_max, opts.saturated_max_pct)
        rounds.append(
            {
                "statistical_peak_budget_A": nlp.peak_budget,
                "peak_command_A_max": max(m["peak_command_A"] for m in td.values()),
                "saturated_pct_max": max(m["saturated_pct"] for m in td.values()),
            }
        )
        if miss is None:
            break
        label, what, value, limit = miss
        if len(rounds) > opts.peak_rounds:
            raise InfeasibleError(
                f"no tuning keeps the {what} within {limit:.4g} in time domain: {value:.4g} at {label} "
                f"after {opts.peak_rounds} tightened re-solves (statistical peak budget {nlp.peak_budget:.1f} A); "
                f"raise peak_command_max_fraction, or lower the friction feed-forward's demand",
                "peak_command_max_fraction",
            )
        # the statistical peak underestimates the reversals' nonlinear peak by value/limit: tighten by it
        ratio = limit / value if what.startswith("commanded") and math.isfinite(value) and value > 0 else 0.9
        nlp.peak_budget *= 0.98 * ratio
        log.info("time-domain %s %.4g at %s > %.4g: peak budget -> %.1f A, re-solving", what, value, label, limit, nlp.peak_budget)
        res, best_viol = _solve(nlp, res.x, best_bounds, f"tuning, peak round {len(rounds)}", budget)
        iters += int(res.nit)
    final = [prob.evaluate(v, c.c_em, grad=False, variant=c.variant) for c in nlp.cases]
    paper = Tuning.from_params(model, "mf", scheduled=False)
    td_paper = time_domain_peaks(model, paper, opts)
    tuning = tuning.with_values(
        limits={
            "peak_command_max_fraction": opts.peak_command_max_fraction,
            "peak_command_max_A": peak_max,
            "saturated_max_pct": opts.saturated_max_pct,
        }
    )
    info = {
        "seconds": time.perf_counter() - t0,
        "iterations": iters,
        "optimizer": str(res.message),
        "sensor_noise": {"angle_std_deg": prob.sensor_noise[0], "force_std_N": prob.sensor_noise[1]},
        "expected": [
            {
                "c_em_N_s_m": c.c_em,
                **c.variant._asdict(),
                "fit_ratio_pct": s["g"],
                "rms_current_A": s["rms_i"],
                "statistical_peak_command_A": nlp.statistical_peak_A(s, c.c_em),
                "rms_pressure_delta_bar": s["rms_p"] / 1e5,
                "min_damping": float(min(s["damping"])),
            }
            for c, s in zip(nlp.cases, final)
        ],
        "baseline_expected": {f"{c:g}": b for c, b in base.items()},
        "rms_budget_A": budget,
        "linear_rms_budget_A": {f"{c:g}": v for c, v in nlp.linear_budget.items()},
        "friction_current_rms_A": {f"{c:g}": math.sqrt(v) for c, v in fric_var.items()},
        "peak_command_max_A": peak_max,
        "saturated_max_pct": opts.saturated_max_pct,
        "peak_rounds": rounds,
        #: the time-domain check (seed 0, 20 s, on the model): each load and the 10 Hz switching, paper tuning beside
        "peak_current": [{"case": label, **m, "paper": td_paper.get(label)} for label, m in td.items()],
    }
    return tuning, info


def _feasible_or_raise(nlp: RobustNLP, prob: _Problem, res, viol: float, budget: float, opts: RobustOptions) -> None:
    """InfeasibleError when the solve ``res`` left a load unstable or a constraint violated."""
    v = res.x[: nlp.nv]
    final = [prob.evaluate(v, c.c_em, grad=False, variant=c.variant) for c in nlp.cases]
    bad = sorted({c.c_em for c, s in zip(nlp.cases, final) if s is None or min(s["damping"]) < opts.min_damping - 1e-6})
    if bad:
        raise InfeasibleError(
            "no stable tuning with pole damping >= "
            f"{opts.min_damping:g} (and {opts.delay_margin_min_s * 1e3:g} ms of extra drive lag) "
            f"found at c_em = {', '.join(f'{c:g}' for c in bad)} N*s/m"
        )
    if viol > 1e-3:
        case, kind, _ = nlp.worst_violation(res.x)
        # every limit the solve left violated, the worst first (the epigraph row is a symptom, not a limit)
        kinds = list(dict.fromkeys([kind] + [k for _, k, val, _ in nlp.rows(res.x) if val < -1e-3]))
        kinds = [k for k in kinds if k != "fit ratio"] or kinds
        raise InfeasibleError(
            f"no tuning meets the {' and the '.join(kinds)} limit{'s' if len(kinds) > 1 else ''} (RMS budget {budget:.2f} A, "
            f"commanded peak budget {nlp.peak_budget:.1f} A) at c_em = {case.c_em:g} "
            f"N*s/m (plant variant k_h x{case.variant.k_h_factor:g}, c_h x{case.variant.c_h_factor:g})"
        )


def _tuning_from(v, prob: _Problem, model: Params, opts: RobustOptions) -> Tuning:
    val = dict(zip(prob.free, v))
    p3, p4, a3, a4 = gd_poles(model, *(math.exp(val[k]) for k in VARS[4:8]))
    base = Tuning.from_params(model, "mf", opts.scheduled)
    pid = {**base.pid, **{k: math.exp(val[k]) for k in ("P", "I", "D", "N")}}
    gd = {"k2": p3 * p4 * a4, "p3": p3, "p4": p4, "a3": a3, "a4": a4}
    gp_cem = 0.0 if opts.scheduled else 1000 * val["gp_cem_kNs_m"]
    if model.bench.F_c <= 0:
        fd = {}
    else:  # one build: one equivalent damping (the loads' mean), as the optimiser used it
        fd = {"0.0": float(np.mean(list(prob.friction.values())))}
    return base.with_values(pid=pid, gd=gd, gp_cem=gp_cem, friction_damping=fd)
