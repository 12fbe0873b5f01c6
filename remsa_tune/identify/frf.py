"""Frequency-domain view of a sweep: H1 FRF estimates with coherence, and the model's FRFs."""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy import signal

from ..models import control
from ..models.hil import BENCH_LOOP_OUTPUTS, design_coeffs, hil_model
from ..models.symbols import ParamView
from ..params import Params
from ..sim.compiled import compiled_loop
from .data import Sweep


def h1(x, y, fs: float, seg_s: float = 2.0):
    """H1 estimate Y/X = S_xy / S_xx and coherence, Welch-averaged with Hann windows."""
    nper = int(min(len(x), round(seg_s * fs)))
    f, Sxy = signal.csd(x, y, fs=fs, nperseg=nper)
    _, Sxx = signal.welch(x, fs=fs, nperseg=nper)
    _, coh = signal.coherence(x, y, fs=fs, nperseg=nper)
    with np.errstate(divide="ignore", invalid="ignore"):
        H = Sxy / Sxx
    return f, H, coh


def sweep_frfs(sw: Sweep, band_hz=(1.0, 30.0)) -> dict:
    """theta/theta_ref and theta/i_in (rad/A) of a recording, within the band."""
    fs = 1.0 / sw.dt_s
    out = {}
    for key, x in (("theta_over_ref", sw.theta_ref_rad), ("theta_over_current", sw.i_in_A)):
        f, H, coh = h1(x, sw.theta_rad, fs)
        sel = (f >= band_hz[0]) & (f <= band_hz[1])
        out[key] = (f[sel], H[sel], coh[sel])
    return out


def gp_frf(params: Params, freqs_hz) -> np.ndarray:
    """G_p(j w) = theta_l[rad]/i_in[A] of the (linearised) model, eq (15) form."""
    num, den = control.gp_tf(ParamView(ca.DM(params.vector())))
    s = 2j * np.pi * np.asarray(freqs_hz)
    return np.polyval([float(c) for c in num], s) / np.polyval([float(c) for c in den], s)


def simulated_sweep(params: Params, sw: Sweep, c_em: float = 0.0) -> Sweep:
    """The model's noise-free closed-loop response to the recorded reference (friction included)."""
    m = hil_model("none")
    theta = np.array(params.vector())
    co = design_coeffs(theta, "none")
    _, Y, _ = compiled_loop(m.bench_loop_step).run(np.zeros(m.bench_loop_step.size1_in(0)), sw.theta_ref_rad, [c_em], theta, co)
    out = BENCH_LOOP_OUTPUTS.index
    return Sweep(f"{sw.path} (model)", sw.time_s, sw.theta_ref_rad, Y[:, out("theta_l_rad")], Y[:, out("i_in_A")])


def simulated_frfs(params: Params, sw: Sweep, band_hz=(1.0, 30.0), c_em: float = 0.0) -> dict:
    """H1 estimates from the model's simulated response to the recorded reference: the same
    estimator on the same excitation as the measurement, so nonlinear friction is accounted for."""
    sim = sweep_frfs(simulated_sweep(params, sw, c_em), band_hz)
    return {k: v[1] for k, v in sim.items()}
