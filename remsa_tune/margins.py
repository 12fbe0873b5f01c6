"""Stability margins of the HiL loop at the drive input, and the noise-to-current gain.

The loop is broken where the drive applies the current: the bench (``hil.bench_step``, with the
drive lag of ``models.drive``) maps the applied current to what the sensors read (lever angle
and load-cell force, ``hil.bench_measurements``), and the real-time step (``rt_step``: quarter car
and road, compensation, PID) maps those readings back to the current command. Both halves are
the Jacobians at rest of the same CasADi functions that ``simulate`` runs (the discrete-time
systems at Ts), so the margins are those of the one model. python-control computes the gain,
phase and stability margins of L = -K P (negative-feedback convention); the delay margin is the
smallest phase margin over all gain crossovers divided by its frequency: the extra transport
delay at the drive input that the loop tolerates before it goes unstable.

Seal friction and the friction feed-forward are left out (``analysis.linear_params``): the tanh
linearised at rest would be a damper of F_c/v_c, which a sliding piston never sees.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from functools import cache

import casadi as ca
import numpy as np

from .models import bench
from .models.hil import MEASUREMENTS, RT_OUTPUTS, SCENARIO, bench_measurements, bench_step, design_coeffs, hil_model
from .models.symbols import ParamView, theta_symbol
from .params import Params


@dataclass(frozen=True)
class Margins:
    """Margins of the loop at the drive input at one load (SI units; inf: no crossover)."""

    c_em_N_s_m: float
    gain_margin_db: float
    phase_margin_deg: float
    delay_margin_s: float
    stability_margin: float  # smallest distance of L(e^jw) to -1 (1/peak sensitivity)
    crossover_hz: float  # gain crossover of the smallest delay margin
    noise_current_A_per_deg: float  # RMS drive current per degree (std) of white angle-sensor noise
    noise_current_A_per_N: float  # RMS drive current per newton (std) of white load-cell noise
    closed_loop_stable: bool

    def as_dict(self) -> dict:
        return {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in asdict(self).items()}


@cache
def loop_halves(mode: str) -> ca.Function:
    """(scenario, theta_plant, coeffs) -> plant (A, B, C, D) and controller (A, B, C, D) at rest."""
    m = hil_model(mode)
    theta = theta_symbol()
    p = ParamView(theta)
    scen = ca.SX.sym("scenario", len(SCENARIO))
    co = ca.SX.sym("coeffs", m.n_coeffs)
    xb, i = ca.SX.sym("x_b", bench.NX), ca.SX.sym("i_in")
    c_em = scen[SCENARIO.index("c_em_N_s_m")]
    yb = ca.vertcat(*bench_measurements(xb, c_em, p))
    xb_next = bench_step(xb, i, c_em, p)
    xr, meas = ca.SX.sym("x_rt", m.nx_rt), ca.SX.sym("meas", len(MEASUREMENTS))
    xr_next, _, y_rt = m.rt_step(xr, meas, 0, scen, theta, co)
    i_cmd = y_rt[RT_OUTPUTS.index("i_cmd_A")]
    jac = ca.jacobian
    mats = [
        jac(xb_next, xb),
        jac(xb_next, i),
        jac(yb, xb),
        jac(yb, i),
        jac(xr_next, xr),
        jac(xr_next, meas),
        jac(i_cmd, xr),
        jac(i_cmd, meas),
    ]
    rest = (ca.vertcat(xb, i, xr, meas), ca.DM.zeros(bench.NX + 1 + m.nx_rt + len(MEASUREMENTS)))
    mats = [ca.substitute(M, *rest) for M in mats]
    return ca.Function("loop_halves_" + mode, [scen, theta, co], mats)


def loop_transfer(plant: Params, model: Params, mode: str, c_em: float, road_gain: float = 0.0, omega0: float = 1.0):
    """python-control StateSpace L(z) = -K(z) P(z) of the loop broken at the drive input."""
    import control as ct

    from .analysis import linear_params

    co = design_coeffs(linear_params(model), mode)
    mats = [np.array(M) for M in loop_halves(mode)([c_em, road_gain, omega0], linear_params(plant).vector(), co)]
    Ts = plant.controller.Ts
    P = ct.ss(*mats[:4], Ts)
    K = ct.ss(*mats[4:], Ts)
    return -(K * P)


def frequency_response(L, n: int = 4000):
    """L on a dense log grid from 0.01 Hz to just below Nyquist, as a python-control FRD.

    The loop is of order ~25 with large cancelling feed-forward terms: its polynomial form loses
    its digits, while (zI - A)^-1 B evaluated at each frequency keeps them.
    """
    import control as ct

    w = np.logspace(np.log10(2 * np.pi * 0.01), np.log10(0.999 * np.pi / L.dt), n)
    return ct.frd(L(np.exp(1j * w * L.dt)), w, dt=L.dt)


def all_margins(F) -> tuple:
    """python-control's ``stability_margins(F, returnall=True)``: every crossing's (GM, PM, SM, w_180, w_c,
    w_stab). One search of the response serves the smallest margins and the delay margin."""
    import control as ct

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ct.stability_margins(F, returnall=True)


def smallest_margins(every: tuple) -> tuple[float, float, float]:
    """(gain margin, phase margin [deg], stability margin) as ``stability_margins(F)`` reduces them from
    ``every`` = ``all_margins(F)``: the gain margin closest to 1 in log, the phase margin smallest in
    magnitude, the smallest stability margin; inf where there is no crossing."""
    GM, PM, SM = (np.atleast_1d(np.asarray(v, dtype=float)) for v in every[:3])
    gm = math.inf
    if GM.size and not np.isinf(GM).all():
        with np.errstate(all="ignore"):
            lg = np.abs(np.log(GM))
        gm = float(GM[np.where(lg == np.min(lg))][0])
    pm = float(PM[np.where(np.abs(PM) == np.amin(np.abs(PM)))[0]][0]) if PM.size else math.inf
    sm = float(np.amin(SM)) if SM.size else math.inf
    return gm, pm, sm


def delay_margin_s(F, every: tuple | None = None) -> tuple[float, float]:
    """(smallest phase margin / crossover frequency over all gain crossovers [s], that crossover [Hz]);
    ``every``: ``all_margins(F)`` if already computed."""
    _, pm, _, _, wcp, _ = all_margins(F) if every is None else every
    best = (math.inf, math.nan)
    for p_deg, w in zip(np.atleast_1d(pm), np.atleast_1d(wcp)):
        if not (np.isfinite(p_deg) and w > 0):
            continue
        d = math.radians(p_deg % 360.0) / w
        if d < best[0]:
            best = (d, w / (2 * math.pi))
    return best


def margins(plant: Params, model: Params, mode: str, c_em: float, b: float = 0.0, omega0: float = 1.0) -> Margins:
    """Margins and noise-to-current gain at one load c_em (plant: the bench; model: the design)."""
    import control as ct

    from .covariance import noise_current_gain

    L = loop_transfer(plant, model, mode, c_em, b, omega0)
    F = frequency_response(L)
    every = all_margins(F)
    gm, pm, sm = smallest_margins(every)
    cl = ct.feedback(L, 1)
    stable = bool(np.all(np.abs(np.linalg.eigvals(cl.A)) < 1)) if cl.A.size else True
    dm, f_c = delay_margin_s(F, every)
    gm_db = 20 * math.log10(gm) if gm is not None and np.isfinite(gm) and gm > 0 else math.inf
    return Margins(
        float(c_em),
        float(gm_db),
        float(pm) if np.isfinite(pm) else math.inf,
        float(dm),
        float(sm) if np.isfinite(sm) else math.inf,
        float(f_c),
        *noise_current_gain(plant, model, mode, c_em, b, omega0),
        stable,
    )


def margins_over_loads(plant: Params, tuning, c_ems) -> list[Margins]:
    """Margins of a tuning (or, with ``tuning=None``, the plant's own controller) at each load."""
    from .tuning import controller_setup

    mode = tuning.compensation if tuning is not None else "mf"
    out = []
    for c in c_ems:
        pl, md = controller_setup(plant, mode, c, tuning)
        out.append(margins(pl, md, mode, c))
    return out


def phase_margin_note(m: dict) -> str:
    """Beside a negative phase margin (``Margins.as_dict``), what it means; '' for any other."""
    pm = m.get("phase_margin_deg")
    if pm is None or pm >= 0:
        return ""
    stable = "stable" if m.get("closed_loop_stable") else "UNSTABLE"
    return (
        f"At c_em = {m['c_em_N_s_m']:g} N·s/m the phase margin is {pm:.2f}°: at the gain crossover python-control "
        "reports, the phase of the loop at the drive input lies that far beyond −180°. That alone does not make the "
        f"loop unstable: the closed loop's own poles say it is {stable}. A loop that crosses 0 dB more than once, "
        "or that has unstable open-loop poles (Nyquist then asks for encirclements of −1), can be stable with a "
        "negative margin at one crossover. The delay margin (the phase counted modulo 360° over the crossover "
        "frequency: the extra lag the loop takes before it goes unstable) is the figure the verdict uses."
    )
