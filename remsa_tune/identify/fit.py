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

import dataclasses
import logging
import math
import time
from concurrent.futures import ThreadPoolExecutor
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
from . import structures
from .data import Sweep

log = logging.getLogger(__name__)

DEFAULT_FREE = ("k_h", "c_h", "c_p", "F_c")
FREEABLE_GROUPS = ("bench", "remsa")
#: typical magnitudes used to scale parameters that may start at 0
PARAM_FLOOR = {
    "F_c": 10.0,
    "c_p": 100.0,
    "c_theta": 0.01,
    "c_h": 1e9,
    "c_eq": 10.0,
    "m_eq": 0.1,
    "tau_drive": 1e-4,
    "v_c": 1e-3,
    "C_l": 1e-12,  # m^3/(s*Pa): 0.006 L/(min*bar)
}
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


#: model structures the fit chooses among (``identify.structures``)
STRUCTURES = structures.STRUCTURES
#: where an extension starts when its parameter sits at 0 (d/d tau_drive vanishes at tau_drive = 0)
EXTENSION_START = {"tau_drive": 1e-4}
#: plausibility: a fit below this (lever angle, 1 - NRMSE) is refused without force
FIT_MIN_PCT = 90.0
#: evidence: two free parameters correlated beyond this (noise covariance) are not separated by the data
CORRELATION_MAX = 0.999
#: evidence: a held-out recording fitted this many points below the estimation fit is refused
VALIDATION_DROP_PCT = 5.0
#: the load-cell estimate of c_em contradicts a stated c_em beyond max(Z95 * this * its std, the floors)
CEM_TOL_SIGMA = 3.0
CEM_TOL_ABS = 25.0  # N*s/m
CEM_TOL_REL = 0.05
#: the diagnostic fit with K_in free: a current scale beyond this factor (and outside its interval) contradicts K_in
K_IN_FACTOR = 1.2
WHITENESS_LAGS = 50
#: the LM stops when the Gauss-Newton step left to take moves the estimate by less than this many
#: of its own standard errors (``_lm``): the iterations after it change the point by less than the
#: intervals can resolve, and each costs a simulation with sensitivities
LM_STOP_SIGMA = 0.01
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
    correlations: dict = field(default_factory=dict)  # "a/b" -> correlation of the two estimates (noise covariance)
    c_em_source: list = field(default_factory=list)  # per recording: "header", "option", "load cell" or "default"
    c_em_estimate: list = field(default_factory=list)  # per recording: {value, std, offset_N} from the force, or None
    current_scale: dict = field(default_factory=dict)  # the diagnostic fit with K_in free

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

    def __init__(self, params: Params, sweeps: list[Sweep], opts: FitOptions, c_em=None, current_gain: bool = False):
        self.params, self.sweeps, self.opts = params, sweeps, opts
        self.gain = current_gain and opts.use_current  # one more unknown, last in z: the current channel's scale
        self.extra_var: dict[str, float] = {}  # variance added to a parameter's intervals (the load cell's c_em in c_p)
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
        self.c_em = list(c_em) if c_em is not None else [recording_c_em(sw, opts) for sw in sweeps]
        info = param_info()
        lo, hi = [], []
        for f in self.free:
            b = opts.bounds.get(f)
            floor = 0.0 if info[f]["check"] == "non-negative" else 1e-6 * max(abs(params[f]), PARAM_FLOOR.get(f, 1.0))
            lo.append(b[0] if b else floor)
            hi.append(b[1] if b else np.inf)
        g = [1e-3] * self.gain, [1e3] * self.gain
        self.lo = np.concatenate([np.array(lo) / self.pscale, -np.inf * np.ones(self.nx * len(sweeps)), g[0]])
        self.hi = np.concatenate([np.array(hi) / self.pscale, np.inf * np.ones(self.nx * len(sweeps)), g[1]])
        self.nz = self.np + self.nx * len(sweeps) + self.gain
        #: which unknowns are a structure extension's parameters (STRUCTURES: the lag, v_c, the leak)
        ext = {n for extra in STRUCTURES.values() for n in extra}
        self.extension = np.zeros(self.nz, dtype=bool)
        self.extension[: self.np] = [f in ext for f in self.free]
        self.sigma = [(np.std(s.theta_rad), np.std(s.i_in_A) if opts.use_current else np.inf) for s in sweeps]
        #: per recording, the last simulation (inputs, y, dy): a point simulated again (the LM's
        #: accepted point, re-read by the next pass, the structure table, the c_em check and the
        #: intervals) is not re-run; the loop is deterministic, so the numbers are the same
        self.memo: dict[int, tuple] = {}

    def z0(self) -> np.ndarray:
        p0 = np.array([self.params[f] for f in self.free]) / self.pscale
        return np.concatenate([p0, np.zeros(self.nx * len(self.sweeps)), [1.0] * self.gain])

    def theta(self, z) -> np.ndarray:
        th = np.array(self.params.vector())
        th[self.idx] = z[: self.np] * self.pscale
        return th

    def simulate(self, z, k: int):
        """(y [n, 2], dy [n, 2, nz_local]) for recording k; dy w.r.t. unscaled (p, x0_k)."""
        sw = self.sweeps[k]
        th = self.theta(z)
        x0 = z[self.np + k * self.nx : self.np + (k + 1) * self.nx] * self.xscale
        key = (th.tobytes(), x0.tobytes(), float(self.c_em[k]))
        hit = self.memo.get(k)
        if hit is not None and hit[0] == key:
            return hit[1], hit[2]
        co = design_coeffs(th, "none")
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
        y.flags.writeable = dy.flags.writeable = False  # shared by every reader of this point
        self.memo[k] = (key, y, dy)
        return y, dy

    def residuals(self, z, with_jac: bool = True):
        rs, sims = [], []
        n_ch = 2 if self.opts.use_current else 1
        J = np.zeros((n_ch * sum(sw.n for sw in self.sweeps), self.nz)) if with_jac else None
        row = 0
        for k, sw in enumerate(self.sweeps):
            y, dy = self.simulate(z, k)
            if y is None:
                return None, None, None
            sims.append(y)
            s_th, s_i = self.sigma[k]
            gain = z[-1] if self.gain else 1.0
            chans = [(y[:, TH] - sw.theta_rad, TH, s_th, None)]
            if self.opts.use_current:
                chans.append((gain * y[:, CUR] - sw.i_in_A, CUR, s_i, y[:, CUR]))
            for res, c, s, dgain in chans:
                rs.append(res / s)
                if J is not None:  # filled in place, block by block (no stacking copy)
                    d = dy[:, TH, :] if c == TH else gain * dy[:, CUR, :]
                    Jb = J[row : row + sw.n]
                    Jb[:, : self.np] = d[:, : self.np] * self.pscale / s
                    sl = slice(self.np + k * self.nx, self.np + (k + 1) * self.nx)
                    Jb[:, sl] = d[:, self.np :] * self.xscale / s
                    if self.gain and dgain is not None:
                        Jb[:, -1] = dgain / s
                row += sw.n
        r = np.concatenate(rs)
        return r, J, sims


def _converged(H: np.ndarray, g: np.ndarray, cost: float, n_res: int, nz: int, at_bound: np.ndarray) -> bool:
    """Whether the Gauss-Newton step left, d = -H^-1 g, is shorter than LM_STOP_SIGMA standard
    errors: its Mahalanobis length d' H d / s^2 = -g' d / s^2 under the covariance s^2 H^-1,
    s^2 = 2 cost / (n - nz) the residual variance (so the test holds under any channel weights).
    An unknown held at a bound that the step would push beyond it (``at_bound``) is left out."""
    k = ~at_bound
    try:  # (an initial state the data do not see leaves H singular: the least-squares step ignores it)
        d = np.linalg.lstsq(H[np.ix_(k, k)], -g[k], rcond=1e-12)[0]
    except np.linalg.LinAlgError:
        return False
    g = g[k]
    s2 = 2.0 * cost / max(n_res - nz, 1)
    m2 = float(-g @ d) / max(s2, 1e-300)
    return bool(np.isfinite(m2)) and 0.0 <= m2 < LM_STOP_SIGMA**2


def _lm(prob: _Problem, z: np.ndarray, opts: FitOptions, label: str, history: list) -> tuple[np.ndarray, int]:
    r, J, _ = prob.residuals(z)
    if r is None:
        raise UserError("the model diverged at the starting parameters; start closer (sets NAME=VALUE)", "sets")
    cost = 0.5 * float(r @ r)
    lam = 1e-3
    it = 0
    accepted_memo = dict(prob.memo)  # the simulations at z (a rejected trial replaces them)
    for it in range(1, opts.max_iter + 1):
        H = J.T @ J
        g = J.T @ r
        held = ((z <= prob.lo) & (g > 0)) | ((z >= prob.hi) & (g < 0))  # at a bound the step would push beyond
        if _converged(H, g, cost, len(r), prob.nz, held):
            it -= 1  # (no step taken in this one)
            break
        dH = np.diag(H).copy()
        dH[dH <= 0] = 1.0
        # an extension's parameter held at its bound (a lag or a leak at 0: the extension absent) is out of the
        # step, which then moves the others only: the step the bound clipped bent theirs, and the fit crawled.
        # A base parameter keeps the plain step: where the data push it to a bound, that is the evidence the
        # plausibility check reads (a recording that is no bench sweep)
        free = ~(held & prob.extension)
        accepted = False
        for _ in range(12):
            try:
                step = np.zeros_like(z)
                step[free] = np.linalg.solve((H + lam * np.diag(dH))[np.ix_(free, free)], -g[free])
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            z_new = np.clip(z + step, prob.lo, prob.hi)
            with np.errstate(over="ignore", invalid="ignore"):  # a diverging trial step is simply rejected
                r_new, _, _ = prob.residuals(z_new, with_jac=False)
                trial = 0.5 * float(r_new @ r_new) if r_new is not None else math.inf
                if math.isfinite(trial) and trial < cost:
                    _, J_new, _ = prob.residuals(z_new)  # the Jacobian of an accepted step only (its simulation is kept)
                    accepted = True
            if accepted:
                break
            lam *= 4
        if not accepted:
            break
        cost_new = 0.5 * float(r_new @ r_new)
        rel = (cost - cost_new) / max(cost, 1e-300)
        z, r, J, cost = z_new, r_new, J_new, cost_new
        accepted_memo = dict(prob.memo)
        lam = max(lam / 3, 1e-9)
        history.append(cost)
        if opts.progress:
            vals = ", ".join(f"{n}={v:.4g}" for n, v in zip(prob.free, z[: prob.np] * prob.pscale))
            log.info("  %s iter %2d  cost %.6g  %s", label, it, cost, vals)
        if rel < opts.rtol:
            break
    prob.memo = accepted_memo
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


def stated_c_em(sw: Sweep, opts: FitOptions) -> tuple[float | None, str]:
    """The REmSA damping a recording is said to have been made at, and who says so: its header's
    ``c_em_N_s_m`` ("header"), else ``opts.c_em`` ("option"), else (None, "load cell"): the load
    cell will tell. A header that contradicts ``opts.c_em`` is refused."""
    stated = sw.c_em_N_s_m
    if stated is not None and opts.c_em is not None and abs(stated - opts.c_em) > 1e-6 * max(1.0, abs(stated)):
        raise UserError(
            f"{sw.path}: recorded at c_em = {stated:g} N*s/m (its header), but c_em = {opts.c_em:g} "
            "was asked for; fitting at the wrong load biases c_p"
        )
    if stated is not None:
        return stated, "header"
    if opts.c_em is not None:
        return opts.c_em, "option"
    return None, "load cell"


def recording_c_em(sw: Sweep, opts: FitOptions) -> float:
    """The stated c_em of a recording (``stated_c_em``), 0 when none is stated."""
    return stated_c_em(sw, opts)[0] or 0.0


def check_c_em(sw: Sweep, stated: float, source: str, est: CemEstimate) -> None:
    """Refuse a stated c_em the recorded force contradicts (one line, both values)."""
    tol = max(CEM_TOL_SIGMA * Z95 * est.std, CEM_TOL_ABS, CEM_TOL_REL * abs(stated))
    if abs(est.value - stated) > tol:
        said = f"c_em = {stated:g} N*s/m (its header)" if source == "header" else f"c_em_N_s_m {stated:g} N*s/m"
        raise UserError(
            f"{sw.path}: {said} contradicts the load-cell force, which gives c_em = {est.value:.5g} "
            f"+- {Z95 * est.std:.2g} N*s/m (eq 10); state the c_em the sweep was recorded at",
            *(("c_em_N_s_m",) if source == "option" else ()),
        )


@dataclass
class CemEstimate:
    """c_em of one recording from its load-cell force (eq 10, ``bench.load_cell_force``)."""

    value: float  # [N*s/m]
    std: float  # [N*s/m], Newey-West over the force residual's correlation
    offset_N: float  # the load cell's zero offset, fitted beside it


def estimate_c_em(params: Params, sw: Sweep, x0, c_em: float, bandwidth_s: float = 0.05) -> CemEstimate | None:
    """c_em from the recorded force, by the model's own load-cell equation (eq 10).

    In the bench dynamics (eq 3) c_em only appears beside c_p (their sum damps the piston), so
    the angle and the current fix c_p + c_em, and the load cell, F_p = -(c_em + c_eq) v_p -
    m_eq dv_p (``bench.load_cell_force``, the loop's ``F_p_N`` output), splits it. The fitted
    model is run twice on the recording, at (c_p, c_em) and at (c_p + d, c_em - d): the same
    motion, and a force that differs by exactly d * dF_p/dc_em. The recorded force minus the
    model's is regressed on that sensitivity (with a zero offset), which moves ``c_em`` to the
    value the force says. None when the recording has no force channel."""
    F = sw.extra.get("force_N")
    if F is None:
        return None
    from .noise import model_response

    d = 100.0
    Y0 = model_response(params, sw, x0, c_em)
    Y1 = model_response(params.replace("the load-cell sensitivity", c_p=params.bench.c_p + d), sw, x0, c_em - d)
    g = (Y0[:, OUT["F_p_N"]] - Y1[:, OUT["F_p_N"]]) / d  # dF_p/dc_em along the fitted motion
    r = F - Y0[:, OUT["F_p_N"]]
    A = np.column_stack([g, np.ones_like(g)])
    coef, *_ = np.linalg.lstsq(A, r, rcond=None)
    e = r - A @ coef
    # long-run variance of the score (Bartlett weights up to bandwidth_s), through (A'A)^-1
    q = (A * e[:, None]) @ np.linalg.inv(A.T @ A)[0]
    L = max(1, round(bandwidth_s / sw.dt_s))
    nfft = 1 << math.ceil(math.log2(2 * len(q)))
    c = np.fft.irfft(np.abs(np.fft.rfft(q, nfft)) ** 2, nfft)
    lags = np.arange(1, L + 1)
    var = c[0] + 2 * float((1 - lags / (L + 1)) @ c[lags])
    return CemEstimate(c_em + float(coef[0]), math.sqrt(max(var, 0.0)), float(coef[1]))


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


def _fit_one(params: Params, sweeps, opts: FitOptions, free: tuple, start=None, c_em=None, current_gain: bool = False):
    """LM fit of one structure; ``start`` = (values, x0 list, sigma) warm-starts from another fit."""
    o = FitOptions(**{**opts.__dict__, "free": free})
    prob = _Problem(params if start is None else _fitted(params, start[0]), sweeps, o, c_em, current_gain)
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


def _start_of(prob: _Problem, z) -> tuple[dict, list, list]:
    """(values, initial states, channel weights) of a fit: the warm start of another one."""
    vals = dict(zip(prob.free, (z[: prob.np] * prob.pscale).tolist()))
    x0s = [z[prob.np + k * prob.nx : prob.np + (k + 1) * prob.nx] * prob.xscale for k in range(len(prob.sweeps))]
    return vals, x0s, prob.sigma


def _prepare(free: tuple) -> None:
    """Build and compile a structure's sensitivity step in this thread (CasADi's symbolic layer
    is not for threads; the compiled loop is, and releases the GIL while it runs)."""
    compiled_loop(sensitivity_step(tuple(free)))


def _current_scale(params: Params, sweeps, opts: FitOptions, base, c_em) -> dict:
    """The diagnostic fit with the motor constant free, warm-started from the base fit: K_in free
    and a free scale on the recorded current (what one recorded ampere is in the model's amperes).

    In closed loop the PID commands the current the angle needs, so the model's current is fixed
    by the angle and K_in: a current channel read with the wrong scale (a unit, a shunt, a gain)
    cannot be matched, leaves the angle fit intact and pulls the other parameters instead. The
    diagnostic fit says how far the recorded current's scale, or the K_in the dynamics need, is
    from the parameter file's K_in (``K_IN_FACTOR``, outside its 95 % interval)."""
    vals, x0s, sigma = base
    prob, z, _, _ = _fit_one(params, sweeps, opts, (*opts.free, "K_in"), ({**vals, "K_in": params.bench.K_in}, x0s, sigma), c_em, True)
    r, J, _ = prob.residuals(z)
    cov = np.linalg.pinv(J.T @ J) * float(r @ r) / max(len(r) - prob.nz, 1)
    j = prob.free.index("K_in")
    k_hat, k_std = float(z[j] * prob.pscale[j]), float(math.sqrt(max(cov[j, j], 0.0)) * prob.pscale[j])
    g_hat, g_std = float(z[-1]), float(math.sqrt(max(cov[-1, -1], 0.0)))
    k0 = params.bench.K_in
    # the torque per recorded ampere: K_in_fit / gain (a current read x3 carries a third of K_in per ampere)
    per_amp = k_hat / g_hat
    off_k = max(k_hat / k0, k0 / k_hat) > K_IN_FACTOR and abs(k_hat - k0) > Z95 * k_std
    off_g = max(g_hat, 1 / g_hat) > K_IN_FACTOR and abs(g_hat - 1) > Z95 * g_std
    return {
        "K_in_stated": k0,
        "K_in_fitted": k_hat,
        "K_in_std": k_std,
        "current_scale": g_hat,
        "current_scale_std": g_std,
        "K_in_per_recorded_A": per_amp,
        "diagnostic_values": dict(zip(prob.free, (z[: prob.np] * prob.pscale).tolist())),
        "contradicts_K_in": bool(off_k or off_g),
    }


@dataclass
class Model:
    """The identified model before its intervals: what ``identify``'s ``on_model`` callback gets."""

    params: Params  # the fitted parameters
    c_em: list  # per recording [N*s/m], as fitted
    x0: list  # per recording, the fitted initial state
    structure: str  # the structure chosen


def _model_of(prob: _Problem, z, structure: str) -> Model:
    vals, x0s, _ = _start_of(prob, z)
    return Model(_fitted(prob.params, vals), list(prob.c_em), [x.tolist() for x in x0s], structure)


def _prepare_finish(opts: FitOptions) -> None:
    """Build the loops the intervals and the figures run, in this thread (see ``_prepare``)."""
    m = hil_model("none")
    compiled_loop(m.bench_loop_step)
    if opts.noise_replicates > 0:
        compiled_loop(m.bench_loop_step_noisy)


def identify(params: Params, sweeps: list[Sweep], opts: FitOptions | None = None, on_model=None) -> FitResult:
    """Fit the free parameters (and each recording's initial state) to the sweeps.

    ``opts.structure = "auto"`` fits the base structure and its extensions (``STRUCTURES``: a
    free drive lag tau_drive, a free friction smoothing speed v_c, both, a free pump leakage C_l,
    the lag and the leakage), warm-started from the
    base fit with the same channel weights, and keeps the one with the lowest BIC; the residual
    whiteness of each is reported beside it. The extensions, and the diagnostic fit with K_in
    free (``_current_scale``), run in parallel threads (the compiled loops release the GIL).

    c_em: each recording's stated value (header, else ``opts.c_em``) is checked against its
    load-cell force (``estimate_c_em``) and refused if the force contradicts it; a recording that
    states none is fitted at the force's estimate.

    ``on_model``, if given, is called once in this thread with the chosen, fitted :class:`Model`
    before its intervals are computed (the closed-loop noise covariance, a few seconds): work
    that needs only the fitted model (a figure, a validation) can start beside them. It should
    return at once.
    """
    opts = opts or FitOptions()
    _check_free(opts.free, opts.bounds)
    if not sweeps:
        raise UserError("identify: no recording given")
    if opts.structure != "auto" and opts.structure not in STRUCTURES:
        raise UserError(f"structure {opts.structure!r}: unknown (use auto or one of {', '.join(STRUCTURES)})")
    t0 = time.perf_counter()
    stated = [stated_c_em(sw, opts) for sw in sweeps]
    c_em = [v if v is not None else 0.0 for v, _ in stated]  # an unstated c_em: fitted at 0, then moved to the force's
    base_free = tuple(opts.free)
    names = [opts.structure] if opts.structure != "auto" else list(STRUCTURES)
    friction = "F_c" in base_free or params.bench.F_c > 0
    names = [n for n in names if friction or "v_c" not in STRUCTURES[n]] or ["base"]
    first = base_free + tuple(f for f in STRUCTURES[names[0]] if f not in base_free) if len(names) == 1 else base_free
    _prepare(first)
    fits = {}
    prob, z, iters, history = _fit_one(params, sweeps, opts, first, c_em=c_em)
    fits["base" if len(names) > 1 else names[0]] = (prob, z, iters, history)
    base = _start_of(prob, z)
    diagnose = opts.use_current and "K_in" not in base_free
    jobs = {}
    pool = ThreadPoolExecutor(max_workers=2)
    try:
        # the largest extension first: the two workers finish the candidates together, and the
        # diagnostic fit (needed only at the end) runs on beside the table, the c_em check and the intervals
        for name in sorted(names[1:], key=lambda n: -len(STRUCTURES[n])):
            extra = tuple(f for f in STRUCTURES[name] if f not in base_free)
            _prepare(base_free + extra)
            start = {**base[0], **{f: max(params[f], EXTENSION_START.get(f, 0.0)) for f in extra}}
            jobs[name] = pool.submit(_fit_one, params, sweeps, opts, base_free + extra, (start, base[1], base[2]), c_em)
        if diagnose:
            _prepare((*base_free, "K_in"))
            scale_job = pool.submit(_current_scale, params, sweeps, opts, base, c_em)
        for name in names[1:]:  # the table in the order of STRUCTURES, whatever order they ran in
            fits[name] = jobs[name].result()
        rows = []
        for name, (pr, zz, _, _) in fits.items():
            _, _, sims = pr.residuals(zz, with_jac=False)  # the fit's last point: its simulation is kept (no re-run)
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
        for name, (pr, _, _, _) in fits.items():
            if name != best["structure"]:
                pr.memo.clear()  # (the structures not chosen: their simulations are no longer read)
        prob, z, iters, history = fits[best["structure"]]
        prob, z, iters, estimates, sources = _settle_c_em(params, sweeps, opts, prob, z, iters, history, stated)
        if on_model is not None:
            _prepare_finish(opts)  # (the C the intervals need is built here, before the callback's threads start)
            on_model(_model_of(prob, z, best["structure"]))
        res = _finish(params, sweeps, opts, prob, z, iters, history, t0)
        current_scale = scale_job.result() if diagnose else {}
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    res.c_em_source, res.c_em_estimate = sources, [dataclasses.asdict(e) if e else None for e in estimates]
    res.current_scale = current_scale
    if current_scale.get("contradicts_K_in"):
        res.implausible.append(
            f"the recorded current contradicts K_in = {current_scale['K_in_stated']:g} N*m/A: a fit with the motor constant "
            f"free reads the current x{current_scale['current_scale']:.3g} the model's, K_in = {current_scale['K_in_fitted']:.4g} "
            f"({current_scale['K_in_per_recorded_A']:.4g} N*m per recorded A): a current channel in the wrong unit or "
            "scale, or a wrong K_in"
        )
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


def _settle_c_em(params, sweeps, opts, prob: _Problem, z, iters, history, stated):
    """Check each stated c_em against the load cell, and move each unstated one to the force's
    estimate: with one recording and c_p free, by moving c_em and c_p by the same amount (the
    motion depends on their sum only, eq 3), else by a warm-started refit."""
    _, _, sims = prob.residuals(z, with_jac=False)
    if any(fit_ratio_pct(sw.theta_rad, sims[k][:, TH]) < FIT_MIN_PCT for k, sw in enumerate(sweeps)):
        # a fit that failed moves nothing the load cell could check: the fit's refusal says why
        return prob, z, iters, [None] * len(sweeps), [src if v is not None else "default" for v, src in stated]
    estimates = [
        estimate_c_em(_fitted(prob.params, dict(zip(prob.free, (z[: prob.np] * prob.pscale).tolist()))), sw, x0, c)
        for sw, x0, c in zip(sweeps, _start_of(prob, z)[1], prob.c_em)
    ]
    sources = []
    for sw, (value, source), est in zip(sweeps, stated, estimates):
        if value is not None and est is not None:
            check_c_em(sw, value, source, est)
        sources.append(source if value is not None else ("load cell" if est is not None else "default"))
    moved = {k: e for k, ((value, _), e) in enumerate(zip(stated, estimates)) if value is None and e is not None}
    if not moved:
        return prob, z, iters, estimates, sources
    new_c = list(prob.c_em)
    for k, e in moved.items():  # (a damping is never below 0: an estimate a noise's width below it is 0)
        new_c[k] = max(e.value, 0.0)
    var = sum(e.std**2 for e in moved.values()) / len(sweeps) ** 2
    if len(sweeps) == 1 and "c_p" in prob.free:
        j = prob.free.index("c_p")
        z = z.copy()
        z[j] -= (new_c[0] - prob.c_em[0]) / prob.pscale[j]
        prob.c_em = new_c
    else:
        vals, x0s, sigma = _start_of(prob, z)
        prob, z, it, _ = _fit_one(params, sweeps, opts, prob.free, (vals, x0s, sigma), new_c)
        iters += it
    prob.extra_var = {"c_p": var} if "c_p" in prob.free else {}
    return prob, z, iters, estimates, sources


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
    extra = np.array([prob.extra_var.get(f, 0.0) for f in prob.free])  # the load cell's c_em, moved into c_p
    pstd = np.sqrt(pstd**2 + extra)
    res_th = sims[0][:, TH] - sweeps[0].theta_rad
    white = _whiteness(res_th, WHITENESS_LAGS, rho_noise)
    # model error: the HAC sandwich (never below the noise interval); a residual that fails the
    # whiteness test carries structure the model misses: widen by the variance-inflation factor
    # of its autocorrelation (Bartlett, over the model-error bandwidth)
    mstd = np.maximum(np.sqrt(np.maximum(np.diag(cov_hac), 0) * prob.pscale**2 + extra), pstd)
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
        lo, hi = prob.lo[j], prob.hi[j]
        tol = 1e-6 * max(abs(zp[j]), 1.0)
        # 0 is a value a non-negative parameter may have (no friction, no lag): at 0 is not pushed beyond
        if (np.isfinite(lo) and zp[j] - lo <= tol and lo != 0) or (np.isfinite(hi) and hi - zp[j] <= tol):
            implausible.append(
                f"{n} = {pvals[j]:.6g} sits at its bound [{lo * prob.pscale[j]:.4g}, "
                f"{hi * prob.pscale[j]:.4g}]: the data push it beyond what is allowed"
            )
    corr = _correlations(cov[: prob.np, : prob.np], prob.free)
    for (a, b), rho in corr.items():
        if abs(rho) > CORRELATION_MAX:
            implausible.append(
                f"{a} and {b} are correlated at {rho:+.5f}: the recording does not separate them "
                f"(fix one of them, or record a richer sweep)"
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
        correlations={f"{a}/{b}": rho for (a, b), rho in corr.items()},
    )


def _correlations(cov: np.ndarray, free) -> dict:
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    out = {}
    for i in range(len(free)):
        for j in range(i + 1, len(free)):
            if sd[i] > 0 and sd[j] > 0:
                out[(free[i], free[j])] = float(cov[i, j] / (sd[i] * sd[j]))
    return out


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

    def draw():  # in the main thread, in order: the same replicates however they are run
        out = []
        for sw in prob.sweeps:
            n = rng.standard_normal(sw.n) * levels[len(out)]
            q = sw.quantisation.get("i_in_A", 0.0)  # the drive command's resolution: what the plant gets is rounded
            out.append((n, rng.uniform(-q / 2, q / 2, sw.n) if q else np.zeros(sw.n)))
        return out

    def replicate(noise):
        parts = []
        for k, (sw, (n, qi)) in enumerate(zip(prob.sweeps, noise)):
            x0 = z[prob.np + k * prob.nx : prob.np + (k + 1) * prob.nx] * prob.xscale
            _, Y, _ = loop.run(x0, np.column_stack([sw.theta_ref_rad, n, qi]), [prob.c_em[k]], th, co)
            s_th, s_i = prob.sigma[k]
            parts.append(((Y[:, OUT["theta_l_rad"]] - sims[k][:, TH]) + n) / s_th)
            if opts.use_current:
                parts.append((Y[:, OUT["i_in_A"]] + qi - sims[k][:, CUR]) / s_i)
        return -Hinv @ (J.T @ np.concatenate(parts)), _autocorr(parts[0], WHITENESS_LAGS)

    deltas: list[np.ndarray] = []
    rhos: list[np.ndarray] = []
    with ThreadPoolExecutor(max_workers=2) as pool:  # the compiled loop releases the GIL: both cores
        for _ in range(0, opts.noise_replicates, 2):
            batch = [draw() for _ in range(min(2, opts.noise_replicates - len(deltas)))]
            for d, rho in pool.map(replicate, batch):
                deltas.append(d)
                rhos.append(rho)
    D = np.array(deltas)
    return D.T @ D / len(D), np.array(rhos)


def validate(params: Params, sweep: Sweep, c_em: float | None = None) -> float:
    """Fit % of the model (parameters fixed, initial state estimated) on a held-out recording."""
    return validate_recording(params, sweep, c_em)["fit_pct"]


def validate_recording(params: Params, sweep: Sweep, c_em: float | None = None) -> dict:
    """The validation fit of a held-out recording (``validate``), with the c_em it was run at.

    Its c_em: the one stated (header, else ``c_em``), checked against its load-cell force; or,
    when none is stated, the force's estimate (one more pass at it). Returns {fit_pct, c_em,
    c_em_source}."""
    opts = FitOptions(free=(), progress=False, c_em=c_em)
    value, source = stated_c_em(sweep, opts)
    c = value if value is not None else 0.0

    def fit_x0(c):
        prob = _Problem(params, [sweep], opts, [c])
        z, _ = _lm(prob, prob.z0(), opts, "validate", [])
        return prob, z, estimate_c_em(params, sweep, _start_of(prob, z)[1][0], c)

    prob, z, est = fit_x0(c)
    if est is None:
        source = source if value is not None else "default"
    elif value is not None:
        check_c_em(sweep, value, source, est)
    else:  # fitted at 0 first: the motion is close enough for the force to tell; then at the estimate
        c = est.value
        prob, z, _ = fit_x0(c)
    _, _, sims = prob.residuals(z, with_jac=False)
    return {"fit_pct": fit_ratio_pct(sweep.theta_rad, sims[0][:, TH]), "c_em": c, "c_em_source": source}
