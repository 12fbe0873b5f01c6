"""Grey-box time-domain fit of the bench model to closed-loop sweeps, in CasADi.

Method: **single shooting** of the closed-loop bench (the rig's own PID, no compensation, on
the model's lever angle) driven by the recorded reference, from an estimated initial state.
The residuals are the lever angle and the drive current, each weighted by its own residual
level (two passes: equal weights by signal spread, then by the first pass's residual RMS).
Exact derivatives come from forward sensitivities of the ONE discretised step function
(``HilModel.bench_loop_step``): CasADi differentiates the step symbolically, the step and its
sensitivities are generated to C and looped over in C, and a Levenberg-Marquardt iteration
with bounds runs in numpy on the small normal equations.

Why single shooting and why closed loop (measured by ``experiments/bench_identify.py``): the
bench integrates current into position (x_p), so a simulation driven open loop by the recorded
current turns any offset on the current reading into a position ramp: at the TRUE parameters
the open-loop fit falls from 99.6 % to -720 % with a 0.01 A offset (0.5 % of the RMS current).
Open loop would need multiple shooting (hundreds of node states) to stay usable. The
closed-loop simulation is stable by construction (the PID holds it on the reference), so one
shooting over the whole record has only the free parameters and 6 initial states as unknowns,
at the cost of one compiled pass of 120,000 steps per iteration. The recorded current enters
as a second output, which carries the open-loop plant information.

Confidence intervals: from the Jacobian, through the closed-loop noise covariance
(``_closed_loop_noise_covariance``): the angle sensor's noise also drives the PID, so the
residual carries the loop's response to it with the loop's slow modes, which block or kernel
estimators cannot see within one record. The fitted model is re-run with white angle noise at the
residual's level fed to its own PID (and, where the recorded current sits on a grid, the drive
command's rounding to it as a uniform disturbance at the plant input), and each replicate's
residual is mapped through the Gauss-Newton step. (``noise_replicates=0`` falls back to the sandwich H^-1 S H^-1 with 0.25 s
block-summed scores.) A whiteness check of the angle residual is reported alongside.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from functools import cache

import casadi as ca
import numpy as np

from ..errors import UserError
from ..metrics import fit_ratio_pct
from ..models import bench
from ..models.hil import BENCH_LOOP_OUTPUTS, design_coeffs, hil_model
from ..models.symbols import theta_symbol
from ..params import Params, param_info
from ..sim.compiled import compiled_loop
from .data import Sweep

log = logging.getLogger(__name__)

DEFAULT_FREE = ("k_h", "c_h", "c_p", "F_c")
FREEABLE_GROUPS = ("bench", "remsa")
#: typical magnitudes used to scale parameters that may start at 0
PARAM_FLOOR = {"F_c": 10.0, "c_p": 100.0, "c_theta": 0.01, "c_h": 1e9, "c_eq": 10.0, "m_eq": 0.1, "tau_drive": 1e-4, "v_c": 1e-3}
#: initial-state scales of the bench states (``bench.STATES``) and the PID's [int(e) deg s, filter deg]
BENCH_STATE_SCALE = {"x_p_m": 1e-3, "omega_m_rad_s": 1.0, "p_h_Pa": 1e5, "v_p_m_s": 1e-2, "i_m_A": 1.0}
PID_STATE_SCALE = (1e-2, 1.0)
#: rows of the bench-loop step's output, by name, and the two the fit compares with the recording
OUT = {n: i for i, n in enumerate(BENCH_LOOP_OUTPUTS)}
FIT_OUTPUTS = ("theta_l_rad", "i_in_A")
TH, CUR = FIT_OUTPUTS.index("theta_l_rad"), FIT_OUTPUTS.index("i_in_A")  # columns of the fit's simulations


def state_scale(nx: int) -> np.ndarray:
    sc = [BENCH_STATE_SCALE[n] for n in bench.STATES] + list(PID_STATE_SCALE)
    if len(sc) != nx:
        raise RuntimeError(f"bench-loop state has {nx} entries, the fit scales {len(sc)}: update STATE scales")
    return np.array(sc)


Z95 = 1.959963984540054


#: model structures the fit chooses among: extra free parameters on top of ``FitOptions.free``
STRUCTURES = {"base": (), "lag": ("tau_drive",), "vc": ("v_c",), "lag+vc": ("tau_drive", "v_c")}
#: where an extension starts when its parameter sits at 0 (d/d tau_drive vanishes at tau_drive = 0)
EXTENSION_START = {"tau_drive": 1e-4}
#: plausibility: a fit below this (lever angle, 1 - NRMSE) is refused without force
FIT_MIN_PCT = 90.0
#: plausibility: a parameter further than this factor from its starting value is refused without force
START_FACTOR = 2.0
WHITENESS_LAGS = 50
FIT_HOPELESS_PCT = 50.0  # below this after pass 1, pass 2 is skipped


@dataclass
class FitOptions:
    free: tuple = DEFAULT_FREE
    bounds: dict = field(default_factory=dict)  # name -> (lo, hi)
    max_iter: int = 40
    rtol: float = 1e-9
    use_current: bool = True
    hac_block_s: float = 0.25
    progress: bool = True
    c_em: float | None = None  # None: each recording's header c_em_N_s_m, else 0
    noise_replicates: int = 40  # closed-loop noise covariance (0: the sandwich alone)
    structure: str = "auto"  # one of STRUCTURES, or "auto" (the default, as on the CLI): chosen by BIC and whiteness
    model_error_s: float = 1.0  # Newey-West bandwidth of the model-error (HAC) covariance [s]


@dataclass
class FitResult:
    params: Params
    free: tuple
    values: dict
    ci95: dict  # from the sensor noise (closed-loop Monte Carlo)
    std: dict
    fit_pct: list  # per recording
    iterations: int
    seconds: float
    whiteness: dict
    x0: list
    residual_rms: dict
    cost_history: list
    ci95_model: dict = field(default_factory=dict)  # model-error (HAC sandwich) interval, widened if not white
    std_model: dict = field(default_factory=dict)
    structure: str = "base"
    selection: list = field(default_factory=list)  # one row per structure tried: BIC, AIC, whiteness, fit
    selection_reason: str = ""
    implausible: list = field(default_factory=list)  # reasons the result is plausibly wrong
    c_em: list = field(default_factory=list)  # per recording [N*s/m]
    sims: list = field(default_factory=list, repr=False)  # fitted model's (theta, i_in) per recording

    @property
    def trustworthy(self) -> bool:
        return bool(self.whiteness.get("trusted"))


def _check_free(free, bounds):
    info = param_info()
    for n in free:
        if n not in info:
            raise UserError(f"free {n}: unknown parameter", "free")
        if info[n]["group"] not in FREEABLE_GROUPS:
            raise UserError(f"free {n}: only bench and REmSA parameters ({', '.join(FREEABLE_GROUPS)}) can be identified", "free")
    for n, (lo, hi) in bounds.items():
        if n not in info:
            raise UserError(f"bounds {n}: unknown parameter", "bounds")
        if not lo < hi:
            raise UserError(f"bounds {n}={lo}:{hi}: need lower < upper", "bounds")
        if lo < 0 or (lo == 0 and info[n]["check"] == "positive"):
            raise UserError(
                f"bounds {n}={lo}:{hi}: {n} must stay {'> 0' if info[n]['check'] == 'positive' else '>= 0'} {info[n]['unit']}", "bounds"
            )


@cache
def sensitivity_step(free: tuple) -> ca.Function:
    """The bench-loop step augmented with forward sensitivities w.r.t. free params and x0.

    (x_aug = [x; vec(S)], theta_ref, c_em, theta, coeffs) -> (x_aug_next, [theta_l; i_in; vec(dy/dz)])
    with z = [free parameters, initial state]; everything derived from ``bench_loop_step``.
    """
    m = hil_model("none")
    nx = m.bench_loop_step.size1_in(0)
    nz = len(free) + nx
    names = Params.names()
    idx = [names.index(f) for f in free]
    theta = theta_symbol()
    x = ca.SX.sym("x", nx)
    S = ca.SX.sym("S", nx, nz)
    r = ca.SX.sym("theta_ref")
    cem = ca.SX.sym("c_em")
    co = ca.SX.sym("coeffs", m.n_coeffs)
    xn, y = m.bench_loop_step(x, r, cem, theta, co)
    yo = ca.vertcat(*(y[OUT[n]] for n in FIT_OUTPUTS))
    pad = ca.SX.zeros(nx, nx)
    fth = ca.jacobian(xn, theta)[:, idx] if idx else ca.SX.zeros(nx, 0)
    hth = ca.jacobian(yo, theta)[:, idx] if idx else ca.SX.zeros(len(FIT_OUTPUTS), 0)
    Sn = ca.mtimes(ca.jacobian(xn, x), S) + ca.horzcat(fth, pad)
    dy = ca.mtimes(ca.jacobian(yo, x), S) + ca.horzcat(hth, ca.SX.zeros(len(FIT_OUTPUTS), nx))
    name = "ident_sens_" + ("_".join(free) if free else "x0")
    return ca.Function(name, [ca.vertcat(x, ca.vec(S)), r, cem, theta, co], [ca.vertcat(xn, ca.vec(Sn)), ca.vertcat(yo, ca.vec(dy))])


class _Problem:
    """Residuals and Jacobian of one or several recordings for a set of free parameters."""

    def __init__(self, params: Params, sweeps: list[Sweep], opts: FitOptions):
        self.params, self.sweeps, self.opts = params, sweeps, opts
        self.free = tuple(opts.free)
        self.fn = sensitivity_step(self.free)
        self.loop = compiled_loop(self.fn)
        self.nx = hil_model("none").bench_loop_step.size1_in(0)
        self.np = len(self.free)
        self.names = Params.names()
        self.idx = [self.names.index(f) for f in self.free]
        p0 = np.array([params[f] for f in self.free])
        self.pscale = np.array([max(abs(v), PARAM_FLOOR.get(f, 0.0), 1e-12) for f, v in zip(self.free, p0)])
        self.xscale = state_scale(self.nx)
        self.c_em = [recording_c_em(sw, opts) for sw in sweeps]
        info = param_info()
        lo, hi = [], []
        for f in self.free:
            b = opts.bounds.get(f)
            floor = 0.0 if info[f]["check"] == "non-negative" else 1e-6 * max(abs(params[f]), PARAM_FLOOR.get(f, 1.0))
            lo.append(b[0] if b else floor)
            hi.append(b[1] if b else np.inf)
        self.lo = np.concatenate([np.array(lo) / self.pscale, -np.inf * np.ones(self.nx * len(sweeps))])
        self.hi = np.concatenate([np.array(hi) / self.pscale, np.inf * np.ones(self.nx * len(sweeps))])
        self.nz = self.np + self.nx * len(sweeps)
        self.sigma = [(np.std(s.theta_rad), np.std(s.i_in_A) if opts.use_current else np.inf) for s in sweeps]

    def z0(self) -> np.ndarray:
        p0 = np.array([self.params[f] for f in self.free]) / self.pscale
        return np.concatenate([p0, np.zeros(self.nx * len(self.sweeps))])

    def theta(self, z) -> np.ndarray:
        th = np.array(self.params.vector())
        th[self.idx] = z[: self.np] * self.pscale
        return th

    def simulate(self, z, k: int):
        """(y [n, 2], dy [n, 2, nz_local]) for recording k; dy w.r.t. unscaled (p, x0_k)."""
        sw = self.sweeps[k]
        th = self.theta(z)
        co = design_coeffs(th, "none")
        x0 = z[self.np + k * self.nx : self.np + (k + 1) * self.nx] * self.xscale
        nzl = self.np + self.nx
        S0 = np.zeros((self.nx, nzl))
        S0[:, self.np :] = np.eye(self.nx)
        xa0 = np.concatenate([x0, S0.ravel(order="F")])
        _, Y, done = self.loop.run(xa0, sw.theta_ref_rad, [self.c_em[k]], th, co)
        if done < sw.n:
            return None, None
        ny = len(FIT_OUTPUTS)
        y = Y[:, :ny]
        dy = Y[:, ny:].reshape(sw.n, ny, nzl, order="F")
        return y, dy

    def residuals(self, z, with_jac: bool = True):
        rs, Js, sims = [], [], []
        for k, sw in enumerate(self.sweeps):
            y, dy = self.simulate(z, k)
            if y is None:
                return None, None, None
            sims.append(y)
            s_th, s_i = self.sigma[k]
            chans = [(y[:, TH] - sw.theta_rad, dy[:, TH, :], s_th)]
            if self.opts.use_current:
                chans.append((y[:, CUR] - sw.i_in_A, dy[:, CUR, :], s_i))
            for res, d, s in chans:
                rs.append(res / s)
                if with_jac:
                    J = np.zeros((sw.n, self.nz))
                    J[:, : self.np] = d[:, : self.np] * self.pscale / s
                    sl = slice(self.np + k * self.nx, self.np + (k + 1) * self.nx)
                    J[:, sl] = d[:, self.np :] * self.xscale / s
                    Js.append(J)
        r = np.concatenate(rs)
        return r, (np.vstack(Js) if with_jac else None), sims


def _lm(prob: _Problem, z: np.ndarray, opts: FitOptions, label: str, history: list) -> tuple[np.ndarray, int]:
    r, J, _ = prob.residuals(z)
    if r is None:
        raise UserError("the model diverged at the starting parameters; start closer (sets NAME=VALUE)", "sets")
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    it = 0
    for it in range(1, opts.max_iter + 1):
        H = J.T @ J
        g = J.T @ r
        dH = np.diag(H).copy()
        dH[dH <= 0] = 1.0
        accepted = False
        for _ in range(12):
            try:
                step = np.linalg.solve(H + lam * np.diag(dH), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            z_new = np.clip(z + step, prob.lo, prob.hi)
            with np.errstate(over="ignore", invalid="ignore"):  # a diverging trial step is simply rejected
                r_new, J_new, _ = prob.residuals(z_new)
                trial = 0.5 * float(r_new @ r_new) if r_new is not None else math.inf
            if math.isfinite(trial) and trial < cost:
                accepted = True
                break
            lam *= 4
        if not accepted:
            break
        cost_new = 0.5 * float(r_new @ r_new)
        rel = (cost - cost_new) / max(cost, 1e-300)
        z, r, J, cost = z_new, r_new, J_new, cost_new
        lam = max(lam / 3, 1e-9)
        history.append(cost)
        if opts.progress:
            vals = ", ".join(f"{n}={v:.4g}" for n, v in zip(prob.free, z[: prob.np] * prob.pscale))
            log.info("  %s iter %2d  cost %.6g  %s", label, it, cost, vals)
        if rel < opts.rtol:
            break
    return z, it


def _autocorr(res: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocorrelation at lags 1..max_lag (by FFT)."""
    e = np.asarray(res, dtype=float) - np.mean(res)
    nfft = 1 << math.ceil(math.log2(2 * len(e)))
    ac = np.fft.irfft(np.abs(np.fft.rfft(e, nfft)) ** 2, nfft)[: max_lag + 1]
    return ac[1:] / ac[0]


def _whiteness(res: np.ndarray, max_lag: int = 50, reference: np.ndarray | None = None) -> dict:
    """Autocorrelation of the angle residual over ``max_lag`` lags: white (within +-1.96/sqrt(n)
    at 90 % of the lags; Ljung-Box Q) and, with ``reference`` (the residual autocorrelations the
    fitted model gives under its own closed-loop sensor noise, one row per replicate), whether it
    is consistent with that noise: the angle noise also drives the PID, so even the exact model
    leaves a slightly coloured residual, and only a departure from that colour is model error."""
    n = len(res)
    rho = _autocorr(res, max_lag)
    bound = Z95 / math.sqrt(n)
    frac = float(np.mean(np.abs(rho) > bound))
    q = n * (n + 2) * float(np.sum(rho**2 / (n - np.arange(1, max_lag + 1))))
    out = {
        "lags": max_lag,
        "max_abs_autocorr": float(np.max(np.abs(rho))),
        "bound_95": bound,
        "fraction_outside": frac,
        "ljung_box_Q": q,
        "white": frac <= 0.1,
    }
    if reference is not None and len(reference) > 1:
        mu, sd = reference.mean(axis=0), reference.std(axis=0, ddof=1)
        tol = np.maximum(bound, 3 * sd)
        off = float(np.mean(np.abs(rho - mu) > tol))
        out.update(noise_autocorr_max=float(np.max(np.abs(mu))), fraction_beyond_noise=off, consistent_with_noise=off <= 0.1)
    out["trusted"] = bool(out.get("consistent_with_noise", out["white"]))
    return out


def residual_colour(w: dict) -> str:
    """What the whiteness check (``_whiteness``) says of the angle residual, in words: the one
    verdict identify's summary, its console line and the campaign report all print. With the
    closed-loop noise reference, the residual is judged against the colour that sensor noise alone
    leaves (``consistent_with_noise``); without it, against white noise (``white``). ``trusted``
    is the same test as a flag."""
    if "consistent_with_noise" in w:
        return (
            "consistent with the closed-loop sensor noise"
            if w["consistent_with_noise"]
            else "NOT consistent with the closed-loop sensor noise (model error)"
        )
    return "white" if w["white"] else "NOT white"


def recording_c_em(sw: Sweep, opts: FitOptions) -> float:
    """The REmSA damping of a recording: its header's ``c_em_N_s_m``, else ``opts.c_em``, else 0.
    A stated value that contradicts ``opts.c_em`` is refused (a fit at the wrong load moves c_p)."""
    stated = sw.c_em_N_s_m
    if stated is not None and opts.c_em is not None and abs(stated - opts.c_em) > 1e-6 * max(1.0, abs(stated)):
        raise UserError(
            f"{sw.path}: recorded at c_em = {stated:g} N*s/m (its header), but c_em = {opts.c_em:g} "
            "was asked for; fitting at the wrong load biases c_p"
        )
    return stated if stated is not None else (opts.c_em or 0.0)


def _info_criteria(prob: _Problem, sims) -> dict:
    """-2 log L of Gaussian residuals with one variance per channel and recording, AIC and BIC."""
    m2ll, n_tot = 0.0, 0
    for k, sw in enumerate(prob.sweeps):
        chans = [sims[k][:, TH] - sw.theta_rad] + ([sims[k][:, CUR] - sw.i_in_A] if prob.opts.use_current else [])
        for res in chans:
            m2ll += len(res) * math.log(max(float(res @ res) / len(res), 1e-300))
            n_tot += len(res)
    kpar = prob.np + prob.nx * len(prob.sweeps)
    return {"m2loglik": m2ll, "n": n_tot, "k": kpar, "aic": m2ll + 2 * kpar, "bic": m2ll + kpar * math.log(n_tot)}


def _fitted(params: Params, values: dict) -> Params:
    """params with the fitted values; a fit outside the range a bench can have says what to check."""
    try:
        return params.replace("the fitted parameters", **values) if values else params
    except UserError as exc:
        raise UserError(
            f"{exc}; the recording does not look like a closed-loop sweep of this bench: check its columns, units "
            "(column_map) and c_em, or start closer (sets NAME=VALUE)",
            "column_map",
            "sets",
        ) from None


def _fit_one(params: Params, sweeps, opts: FitOptions, free: tuple, start=None):
    """LM fit of one structure; ``start`` = (values, x0 list, sigma) warm-starts from another fit."""
    o = FitOptions(**{**opts.__dict__, "free": free})
    prob = _Problem(params if start is None else _fitted(params, start[0]), sweeps, o)
    history: list = []
    if start is None:
        z, it1 = _lm(prob, prob.z0(), o, "pass 1", history)
        _, _, sims = prob.residuals(z, with_jac=False)
        if min(fit_ratio_pct(s.theta_rad, sims[k][:, TH]) for k, s in enumerate(sweeps)) < FIT_HOPELESS_PCT:
            return prob, z, it1, history  # re-weighting will not rescue it; the plausibility check reports it
        prob.sigma = [
            (max(np.std(sims[k][:, TH] - s.theta_rad), 1e-12), max(np.std(sims[k][:, CUR] - s.i_in_A), 1e-12) if o.use_current else np.inf)
            for k, s in enumerate(sweeps)
        ]
    else:  # same weights as the structure it extends, so that the criteria compare like with like
        z = prob.z0()
        for k, x0 in enumerate(start[1]):
            z[prob.np + k * prob.nx : prob.np + (k + 1) * prob.nx] = np.asarray(x0) / prob.xscale
        prob.sigma = start[2]
        it1 = 0
    z, it2 = _lm(prob, z, o, "pass 2" if start is None else "+".join(free[len(opts.free) :]) or "refit", history)
    return prob, z, it1 + it2, history


def identify(params: Params, sweeps: list[Sweep], opts: FitOptions | None = None) -> FitResult:
    """Fit the free parameters (and each recording's initial state) to the sweeps.

    ``opts.structure = "auto"`` fits the base structure and its extensions (``STRUCTURES``: a
    free drive lag tau_drive, a free friction smoothing speed v_c, both), warm-started from the
    base fit with the same channel weights, and keeps the one with the lowest BIC; the residual
    whiteness of each is reported beside it.
    """
    opts = opts or FitOptions()
    _check_free(opts.free, opts.bounds)
    if not sweeps:
        raise UserError("identify: no recording given")
    if opts.structure != "auto" and opts.structure not in STRUCTURES:
        raise UserError(f"structure {opts.structure!r}: unknown (use auto or one of {', '.join(STRUCTURES)})")
    t0 = time.perf_counter()
    base_free = tuple(opts.free)
    names = [opts.structure] if opts.structure != "auto" else list(STRUCTURES)
    friction = "F_c" in base_free or params.bench.F_c > 0
    names = [n for n in names if friction or "v_c" not in STRUCTURES[n]] or ["base"]
    fits = {}
    prob, z, iters, history = _fit_one(
        params, sweeps, opts, base_free + tuple(f for f in STRUCTURES[names[0]] if f not in base_free) if len(names) == 1 else base_free
    )
    fits["base" if len(names) > 1 else names[0]] = (prob, z, iters, history)
    if len(names) > 1:
        vals = dict(zip(prob.free, (z[: prob.np] * prob.pscale).tolist()))
        x0s = [z[prob.np + k * prob.nx : prob.np + (k + 1) * prob.nx] * prob.xscale for k in range(len(sweeps))]
        for name in names[1:]:
            extra = tuple(f for f in STRUCTURES[name] if f not in base_free)
            start = {**vals, **{f: max(params[f], EXTENSION_START.get(f, 0.0)) for f in extra}}
            fits[name] = _fit_one(params, sweeps, opts, base_free + extra, (start, x0s, prob.sigma))
    rows = []
    for name, (pr, zz, _, _) in fits.items():
        _, _, sims = pr.residuals(zz, with_jac=False)
        ic = _info_criteria(pr, sims)
        w = _whiteness(sims[0][:, TH] - sweeps[0].theta_rad)
        rows.append(
            {
                "structure": name,
                "free": list(pr.free),
                **ic,
                "white": w["white"],
                "fraction_outside": w["fraction_outside"],
                "fit_pct": fit_ratio_pct(sweeps[0].theta_rad, sims[0][:, TH]),
                "values": dict(zip(pr.free, (zz[: pr.np] * pr.pscale).tolist())),
            }
        )
    best = min(rows, key=lambda r: r["bic"])
    for r in rows:
        r["delta_bic"] = r["bic"] - best["bic"]
    prob, z, iters, history = fits[best["structure"]]
    res = _finish(params, sweeps, opts, prob, z, iters, history, t0)
    colour = residual_colour(res.whiteness)
    if len(rows) > 1:
        runner = sorted(rows, key=lambda r: r["bic"])[1]
        reason = (
            f"{best['structure']}: lowest BIC ({runner['delta_bic']:.4g} below {runner['structure']}, "
            f"AIC {runner['aic'] - best['aic']:.4g} below); residual {colour}"
        )
    else:
        reason = f"{best['structure']}: the structure asked for; residual {colour}"
    res.structure, res.selection, res.selection_reason = best["structure"], rows, reason
    return res


def _finish(params, sweeps, opts, prob, z, iters, history, t0) -> FitResult:
    """Intervals (noise and model error), fit figures and plausibility of one fitted structure."""
    r, J, sims = prob.residuals(z)
    H = J.T @ J
    Hinv = np.linalg.pinv(H)
    cov_hac = _newey_west_cov(prob, J, r, Hinv, opts.model_error_s)
    rho_noise = None
    failed = any(fit_ratio_pct(s.theta_rad, sims[k][:, TH]) < FIT_MIN_PCT for k, s in enumerate(sweeps))
    if opts.noise_replicates > 0 and prob.np and not failed:  # (a failed fit gets the cheap sandwich)
        cov, rho_noise = _closed_loop_noise_covariance(prob, z, J, Hinv, sims, opts)
    else:  # the sandwich with block-summed scores
        cov = Hinv @ _block_scores(prob, J, r, opts.hac_block_s) @ Hinv
    pvals = z[: prob.np] * prob.pscale
    pstd = np.sqrt(np.maximum(np.diag(cov)[: prob.np], 0)) * prob.pscale
    res_th = sims[0][:, TH] - sweeps[0].theta_rad
    white = _whiteness(res_th, WHITENESS_LAGS, rho_noise)
    # model error: the HAC sandwich (never below the noise interval); a residual that fails the
    # whiteness test carries structure the model misses: widen by the variance-inflation factor
    # of its autocorrelation (Bartlett, over the model-error bandwidth)
    mstd = np.maximum(np.sqrt(np.maximum(np.diag(cov_hac), 0)) * prob.pscale, pstd)
    white["inflation"] = 1.0
    if not white["trusted"]:
        white["inflation"] = _variance_inflation(res_th, round(opts.model_error_s / sweeps[0].dt_s))
        mstd = mstd * white["inflation"]
    values = dict(zip(prob.free, pvals.tolist()))
    ci = {f: [v - Z95 * s, v + Z95 * s] for f, v, s in zip(prob.free, pvals, pstd)}
    ci_m = {f: [v - Z95 * s, v + Z95 * s] for f, v, s in zip(prob.free, pvals, mstd)}
    fitted = _fitted(prob.params, values)
    fits = [fit_ratio_pct(s.theta_rad, sims[k][:, TH]) for k, s in enumerate(sweeps)]
    x0 = [(z[prob.np + k * prob.nx : prob.np + (k + 1) * prob.nx] * prob.xscale).tolist() for k in range(len(sweeps))]
    rms = {
        "theta_deg": [float(np.std(sims[k][:, TH] - s.theta_rad) * 180 / math.pi) for k, s in enumerate(sweeps)],
        "i_in_A": [float(np.std(sims[k][:, CUR] - s.i_in_A)) for k, s in enumerate(sweeps)],
    }
    implausible = []
    for k, f in enumerate(fits):
        if f < FIT_MIN_PCT:
            implausible.append(
                f"{sweeps[k].path}: fit {f:.1f} % of the lever angle, below {FIT_MIN_PCT:g} % "
                "(wrong sign or unit of a signal, or the wrong load c_em?)"
            )
    zp = z[: prob.np]
    for j, n in enumerate(prob.free):
        p0 = params[n]
        if p0 > 0 and n not in EXTENSION_START and not 1 / START_FACTOR <= pvals[j] / p0 <= START_FACTOR:
            why = (
                (
                    " (c_p absorbs the REmSA damping: was the sweep recorded at another c_em than "
                    f"{', '.join(f'{c:g}' for c in prob.c_em)} N*s/m?)"
                )
                if n == "c_p"
                else ""
            )
            implausible.append(f"{n} = {pvals[j]:.4g} is {pvals[j] / p0:.3g}x its starting value {p0:.4g}{why}")

        lo, hi = prob.lo[j], prob.hi[j]
        tol = 1e-6 * max(abs(zp[j]), 1.0)
        if (np.isfinite(lo) and zp[j] - lo <= tol and not (n in EXTENSION_START and lo == 0)) or (np.isfinite(hi) and hi - zp[j] <= tol):
            implausible.append(
                f"{n} = {pvals[j]:.6g} sits at its bound [{lo * prob.pscale[j]:.4g}, "
                f"{hi * prob.pscale[j]:.4g}]: the data push it beyond what is allowed"
            )
    return FitResult(
        fitted,
        prob.free,
        values,
        ci,
        dict(zip(prob.free, pstd.tolist())),
        fits,
        iters,
        time.perf_counter() - t0,
        white,
        x0,
        rms,
        history,
        ci_m,
        dict(zip(prob.free, mstd.tolist())),
        implausible=implausible,
        c_em=list(prob.c_em),
        sims=sims,
    )


def _scores(prob: _Problem, J, r):
    """Per recording, the scores g_t = sum over channels of J_t r_t [n, nz]."""
    n_ch = 2 if prob.opts.use_current else 1
    offset = 0
    for sw in prob.sweeps:
        yield (
            sw,
            sum(J[offset + c * sw.n : offset + (c + 1) * sw.n] * r[offset + c * sw.n : offset + (c + 1) * sw.n, None] for c in range(n_ch)),
        )
        offset += n_ch * sw.n


def _block_scores(prob: _Problem, J, r, block_s: float) -> np.ndarray:
    """Score covariance from scores summed over blocks of ``block_s``."""
    S = np.zeros((J.shape[1], J.shape[1]))
    for sw, g in _scores(prob, J, r):
        B = max(1, round(block_s / sw.dt_s))
        nb = -(-sw.n // B)
        G = np.vstack([g, np.zeros((nb * B - sw.n, g.shape[1]))]).reshape(nb, B, -1).sum(axis=1)
        S += G.T @ G
    return S


def _newey_west_cov(prob: _Problem, J, r, Hinv, bandwidth_s: float) -> np.ndarray:
    """Parameter block of the HAC sandwich H^-1 S H^-1, S the Newey-West long-run covariance of
    the scores (Bartlett weights up to ``bandwidth_s``; autocovariances by FFT, one pair at a time)."""
    npar = prob.np
    cov = np.zeros((npar, npar))
    for sw, g in _scores(prob, J, r):
        q = g @ Hinv[:npar].T  # each time step's contribution to the estimate
        L = max(1, round(bandwidth_s / sw.dt_s))
        nfft = 1 << math.ceil(math.log2(2 * sw.n))
        F = np.fft.rfft(q, nfft, axis=0)
        lags = np.arange(1, L + 1)
        w = 1 - lags / (L + 1)
        for i in range(npar):
            for j in range(i, npar):
                c = np.fft.irfft(np.conj(F[:, i]) * F[:, j], nfft)
                v = c[0] + float(w @ c[lags]) + float(w @ c[nfft - lags])
                cov[i, j] += v
                cov[j, i] = cov[i, j]
    return cov


def _variance_inflation(res: np.ndarray, max_lag: int) -> float:
    """sqrt(1 + 2 sum_k (1 - k/(L+1)) rho_k): how much correlated residuals inflate a mean's variance."""
    rho = _autocorr(res, max_lag)
    k = np.arange(1, max_lag + 1)
    return float(math.sqrt(max(1.0, 1 + 2 * np.sum((1 - k / (max_lag + 1)) * rho))))


def _closed_loop_noise_covariance(prob: _Problem, z, J, Hinv, sims, opts: FitOptions) -> tuple[np.ndarray, np.ndarray]:
    """Covariance of the estimate under the recording's own noise path, by Monte Carlo.

    On a closed-loop record the angle sensor's noise also drives the PID, so the residual holds
    the loop's response to it, with the loop's slow modes (tens of seconds): no block or kernel
    estimator sees that within one 30 s record. Here the fitted model is re-run with K white
    angle-noise sequences (the level read off the residual's sample-to-sample differences) fed
    to its PID; each replicate's residual r_k = (theta_noisy - theta_fit) + noise, and likewise
    for the current, maps to an estimate shift -H^-1 J' r_k (the Gauss-Newton step), whose
    second moment is the covariance.
    """
    fn = hil_model("none").bench_loop_step_noisy
    loop = compiled_loop(fn)
    th = prob.theta(z)
    co = design_coeffs(th, "none")
    rng = np.random.default_rng(20241213)
    levels = [float(np.std(np.diff(s.theta_rad - sims[k][:, TH])) / math.sqrt(2)) for k, s in enumerate(prob.sweeps)]
    deltas, rhos = [], []
    for _ in range(opts.noise_replicates):
        parts = []
        for k, sw in enumerate(prob.sweeps):
            x0 = z[prob.np + k * prob.nx : prob.np + (k + 1) * prob.nx] * prob.xscale
            n = rng.standard_normal(sw.n) * levels[k]
            q = sw.quantisation.get("i_in_A", 0.0)  # the drive command's resolution: what the plant gets is rounded
            qi = rng.uniform(-q / 2, q / 2, sw.n) if q else np.zeros(sw.n)
            _, Y, _ = loop.run(x0, np.column_stack([sw.theta_ref_rad, n, qi]), [prob.c_em[k]], th, co)
            s_th, s_i = prob.sigma[k]
            parts.append(((Y[:, OUT["theta_l_rad"]] - sims[k][:, TH]) + n) / s_th)
            if opts.use_current:
                parts.append((Y[:, OUT["i_in_A"]] + qi - sims[k][:, CUR]) / s_i)
        rhos.append(_autocorr(parts[0], WHITENESS_LAGS))
        r = np.concatenate(parts)
        deltas.append(-Hinv @ (J.T @ r))
    D = np.array(deltas)
    return D.T @ D / len(D), np.array(rhos)


def validate(params: Params, sweep: Sweep, c_em: float | None = None) -> float:
    """Fit % of the model (parameters fixed, initial state estimated) on a held-out recording."""
    opts = FitOptions(free=(), progress=False, c_em=c_em)
    prob = _Problem(params, [sweep], opts)
    z, _ = _lm(prob, prob.z0(), opts, "validate", [])
    _, _, sims = prob.residuals(z, with_jac=False)
    return fit_ratio_pct(sweep.theta_rad, sims[0][:, TH])
