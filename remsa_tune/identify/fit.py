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
residual's level fed to its own PID, and each replicate's residual is mapped through the
Gauss-Newton step. (``noise_replicates=0`` falls back to the sandwich H^-1 S H^-1 with 0.25 s
block-summed scores.) A whiteness check of the angle residual is reported alongside.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from ..errors import UserError
from ..models.hil import design_coeffs, hil_model
from ..models.symbols import theta_symbol
from ..params import Params, param_info
from ..sim.compiled import compiled_loop
from .data import Sweep

DEFAULT_FREE = ("k_h", "c_h", "c_p", "F_c")
FREEABLE_GROUPS = ("bench", "remsa")
#: typical magnitudes used to scale parameters that may start at 0
PARAM_FLOOR = {"F_c": 10.0, "c_p": 100.0, "c_theta": 0.01, "c_h": 1e9, "c_eq": 10.0, "m_eq": 0.1}
#: initial-state scales: x_p [m], omega_m [rad/s], p_h [Pa], v_p [m/s], PID int(e) [deg s], filter [deg]
STATE_SCALE = np.array([1e-3, 1.0, 1e5, 1e-2, 1e-2, 1.0])
Z95 = 1.959963984540054


@dataclass
class FitOptions:
    free: tuple = DEFAULT_FREE
    bounds: dict = field(default_factory=dict)  # name -> (lo, hi)
    max_iter: int = 40
    rtol: float = 1e-9
    use_current: bool = True
    hac_block_s: float = 0.25
    progress: bool = True
    c_em: float = 0.0
    noise_replicates: int = 40  # closed-loop noise covariance (0: the sandwich alone)


@dataclass
class FitResult:
    params: Params
    free: tuple
    values: dict
    ci95: dict
    std: dict
    fit_pct: list  # per recording
    iterations: int
    seconds: float
    whiteness: dict
    x0: list
    residual_rms: dict
    cost_history: list


def _check_free(free, bounds):
    info = param_info()
    for n in free:
        if n not in info:
            raise UserError(f"--free {n}: unknown parameter")
        if info[n]["group"] not in FREEABLE_GROUPS:
            raise UserError(f"--free {n}: only bench and REmSA parameters ({', '.join(FREEABLE_GROUPS)}) can be identified")
    for n, (lo, hi) in bounds.items():
        if n not in info:
            raise UserError(f"--bound {n}: unknown parameter")
        if not lo < hi:
            raise UserError(f"--bound {n}={lo}:{hi}: need lower < upper")
        if lo < 0 or (lo == 0 and info[n]["check"] == "positive"):
            raise UserError(f"--bound {n}={lo}:{hi}: {n} must stay {'> 0' if info[n]['check'] == 'positive' else '>= 0'} "
                            f"{info[n]['unit']}")


@lru_cache(maxsize=None)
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
    yo = ca.vertcat(y[2], y[4])  # lever angle [rad], applied current [A]
    pad = ca.SX.zeros(nx, nx)
    fth = ca.jacobian(xn, theta)[:, idx] if idx else ca.SX.zeros(nx, 0)
    hth = ca.jacobian(yo, theta)[:, idx] if idx else ca.SX.zeros(2, 0)
    Sn = ca.mtimes(ca.jacobian(xn, x), S) + ca.horzcat(fth, pad)
    dy = ca.mtimes(ca.jacobian(yo, x), S) + ca.horzcat(hth, ca.SX.zeros(2, nx))
    name = "ident_sens_" + ("_".join(free) if free else "x0")
    return ca.Function(name, [ca.vertcat(x, ca.vec(S)), r, cem, theta, co],
                       [ca.vertcat(xn, ca.vec(Sn)), ca.vertcat(yo, ca.vec(dy))])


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
        self.xscale = STATE_SCALE[: self.nx] if self.nx <= len(STATE_SCALE) else np.ones(self.nx)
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
        x0 = z[self.np + k * self.nx: self.np + (k + 1) * self.nx] * self.xscale
        nzl = self.np + self.nx
        S0 = np.zeros((self.nx, nzl))
        S0[:, self.np:] = np.eye(self.nx)
        xa0 = np.concatenate([x0, S0.ravel(order="F")])
        _, Y, done = self.loop.run(xa0, sw.theta_ref_rad, [self.opts.c_em], th, co)
        if done < sw.n:
            return None, None
        y = Y[:, :2]
        dy = Y[:, 2:].reshape(sw.n, 2, nzl, order="F")
        return y, dy

    def residuals(self, z, with_jac: bool = True):
        rs, Js, sims = [], [], []
        for k, sw in enumerate(self.sweeps):
            y, dy = self.simulate(z, k)
            if y is None:
                return None, None, None
            sims.append(y)
            s_th, s_i = self.sigma[k]
            chans = [(y[:, 0] - sw.theta_rad, dy[:, 0, :], s_th)]
            if self.opts.use_current:
                chans.append((y[:, 1] - sw.i_in_A, dy[:, 1, :], s_i))
            for res, d, s in chans:
                rs.append(res / s)
                if with_jac:
                    J = np.zeros((sw.n, self.nz))
                    J[:, : self.np] = d[:, : self.np] * self.pscale / s
                    sl = slice(self.np + k * self.nx, self.np + (k + 1) * self.nx)
                    J[:, sl] = d[:, self.np:] * self.xscale / s
                    Js.append(J)
        r = np.concatenate(rs)
        return r, (np.vstack(Js) if with_jac else None), sims


def _lm(prob: _Problem, z: np.ndarray, opts: FitOptions, label: str, history: list) -> tuple[np.ndarray, int]:
    r, J, _ = prob.residuals(z)
    if r is None:
        raise UserError("the model diverged at the starting parameters; start closer (--set NAME=VALUE)")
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
            r_new, J_new, _ = prob.residuals(z_new)
            if r_new is not None and 0.5 * float(r_new @ r_new) < cost:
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
            print(f"  {label} iter {it:2d}  cost {cost:.6g}  {vals}", file=sys.stderr, flush=True)
        if rel < opts.rtol:
            break
    return z, it


def _whiteness(res: np.ndarray, max_lag: int = 50) -> dict:
    e = res - res.mean()
    n = len(e)
    c0 = float(e @ e)
    rho = np.array([float(e[:-k] @ e[k:]) / c0 for k in range(1, max_lag + 1)])
    bound = Z95 / math.sqrt(n)
    frac = float(np.mean(np.abs(rho) > bound))
    q = n * (n + 2) * float(np.sum(rho**2 / (n - np.arange(1, max_lag + 1))))
    return {"lags": max_lag, "max_abs_autocorr": float(np.max(np.abs(rho))), "bound_95": bound,
            "fraction_outside": frac, "ljung_box_Q": q, "white": frac <= 0.1}


def fit_pct(measured, simulated) -> float:
    """1 - NRMSE, in % (MATLAB ``compare``): 100 (1 - ||y - y_sim|| / ||y - mean(y)||)."""
    y = np.asarray(measured)
    return float(100 * (1 - np.linalg.norm(y - simulated) / np.linalg.norm(y - y.mean())))


def identify(params: Params, sweeps: list[Sweep], opts: FitOptions | None = None) -> FitResult:
    """Fit the free parameters (and each recording's initial state) to the sweeps."""
    opts = opts or FitOptions()
    _check_free(opts.free, opts.bounds)
    if not sweeps:
        raise UserError("identify: no recording given")
    t0 = time.perf_counter()
    prob = _Problem(params, sweeps, opts)
    history: list = []
    z, it1 = _lm(prob, prob.z0(), opts, "pass 1", history)
    # pass 2: weight each channel by its own residual level (maximum likelihood for Gaussian noise)
    _, _, sims = prob.residuals(z, with_jac=False)
    prob.sigma = [(max(np.std(sims[k][:, 0] - s.theta_rad), 1e-12),
                   max(np.std(sims[k][:, 1] - s.i_in_A), 1e-12) if opts.use_current else np.inf)
                  for k, s in enumerate(sweeps)]
    z, it2 = _lm(prob, z, opts, "pass 2", history)
    r, J, sims = prob.residuals(z)
    # sandwich covariance with block-summed scores (robust to coloured residuals): the score of
    # time t sums over the channels of its recording, then scores are summed over 0.25 s blocks
    H = J.T @ J
    Hinv = np.linalg.pinv(H)
    n_ch = 2 if opts.use_current else 1
    Smat = np.zeros_like(H)
    offset = 0
    for sw in sweeps:
        g = sum(J[offset + c * sw.n: offset + (c + 1) * sw.n] * r[offset + c * sw.n: offset + (c + 1) * sw.n, None]
                for c in range(n_ch))
        B = max(1, int(round(opts.hac_block_s / sw.dt_s)))
        nb = -(-sw.n // B)
        g = np.vstack([g, np.zeros((nb * B - sw.n, g.shape[1]))])
        G = g.reshape(nb, B, -1).sum(axis=1)
        Smat += G.T @ G
        offset += n_ch * sw.n
    cov = Hinv @ Smat @ Hinv
    if opts.noise_replicates > 0 and prob.np:
        cov = _closed_loop_noise_covariance(prob, z, J, Hinv, sims, opts)
    pvals = z[: prob.np] * prob.pscale
    pstd = np.sqrt(np.maximum(np.diag(cov)[: prob.np], 0)) * prob.pscale
    values = dict(zip(prob.free, pvals.tolist()))
    ci = {f: [v - Z95 * s, v + Z95 * s] for f, v, s in zip(prob.free, pvals, pstd)}
    fitted = params.replace(**values) if values else params
    fits = [fit_pct(s.theta_rad, sims[k][:, 0]) for k, s in enumerate(sweeps)]
    res_th = sims[0][:, 0] - sweeps[0].theta_rad
    x0 = [(z[prob.np + k * prob.nx: prob.np + (k + 1) * prob.nx] * prob.xscale).tolist() for k in range(len(sweeps))]
    rms = {"theta_deg": [float(np.std(sims[k][:, 0] - s.theta_rad) * 180 / math.pi) for k, s in enumerate(sweeps)],
           "i_in_A": [float(np.std(sims[k][:, 1] - s.i_in_A)) for k, s in enumerate(sweeps)]}
    return FitResult(fitted, prob.free, values, ci, dict(zip(prob.free, pstd.tolist())), fits, it1 + it2,
                     time.perf_counter() - t0, _whiteness(res_th), x0, rms, history)


def _closed_loop_noise_covariance(prob: _Problem, z, J, Hinv, sims, opts: FitOptions) -> np.ndarray:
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
    levels = [float(np.std(np.diff(s.theta_rad - sims[k][:, 0])) / math.sqrt(2)) for k, s in enumerate(prob.sweeps)]
    deltas = []
    for _ in range(opts.noise_replicates):
        parts = []
        for k, sw in enumerate(prob.sweeps):
            x0 = z[prob.np + k * prob.nx: prob.np + (k + 1) * prob.nx] * prob.xscale
            n = rng.standard_normal(sw.n) * levels[k]
            _, Y, _ = loop.run(x0, np.column_stack([sw.theta_ref_rad, n]), [opts.c_em], th, co)
            s_th, s_i = prob.sigma[k]
            parts.append(((Y[:, 2] - sims[k][:, 0]) + n) / s_th)
            if opts.use_current:
                parts.append((Y[:, 4] - sims[k][:, 1]) / s_i)
        r = np.concatenate(parts)
        deltas.append(-Hinv @ (J.T @ r))
    D = np.array(deltas)
    return D.T @ D / len(D)


def validate(params: Params, sweep: Sweep, c_em: float = 0.0) -> float:
    """Fit % of the model (parameters fixed, initial state estimated) on a held-out recording."""
    opts = FitOptions(free=(), progress=False, c_em=c_em)
    prob = _Problem(params, [sweep], opts)
    z, _ = _lm(prob, prob.z0(), opts, "validate", [])
    _, _, sims = prob.residuals(z, with_jac=False)
    return fit_pct(sweep.theta_rad, sims[0][:, 0])

