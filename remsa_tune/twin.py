"""Digital twin of the rig: the one symbolic bench model plus what a real rig adds.

On top of eqs (1)-(3), (10), (11), (13) (``models.bench``) the twin has

* Coulomb seal friction F_c on the piston, smoothed by tanh near zero speed (in ``bench_rhs``);
* oil temperature moving k_h and c_h (``[twin]`` table, see :class:`params.TwinParams`);
* sensor noise and quantisation on lever angle, load-cell force and both line pressures
  (the ``[sensors]`` table, :class:`params.SensorParams`);
* the drive's current-loop lag (``bench.tau_drive``, ``models.drive``; in the one bench step);
* the drive's +-i_sat saturation (eq 13);
* a finer integration (RK4 with substeps) than the 1-step model the tools fit.

``plant_step`` is the reusable part: bench + sensors, driven by the current command, as the rig
loop puts it on a CAN bus (``rig.twin_node``). ``sweep_step`` closes it with the rig's own position PID for the
closed-loop sine sweep of section III-A.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import casadi as ca
import numpy as np
import pandas as pd

from .errors import UserError
from .models import bench, control
from .models.control import DEG_PER_RAD
from .models.hil import bench_measurements, bench_step, design_coeffs
from .models.symbols import ParamView, theta_symbol
from .params import Params, TwinParams
from .sim.compiled import compiled_loop

SENSORS = ("theta_meas_rad", "F_meas_N", "p_a_Pa", "p_b_Pa", "i_in_A", "theta_true_rad")
TWIN_VECTOR = ("angle_noise_rad", "angle_lsb_rad", "force_noise_N", "force_lsb_N",
               "pressure_noise_Pa", "pressure_lsb_Pa", "precharge_Pa")
SUBSTEPS = 4
BAR = 1e5


def twin_settings(params: Params) -> TwinParams:
    return params.twin if params.twin is not None else TwinParams()


def effective_params(params: Params) -> Params:
    """The plant the twin really is at its oil temperature: k_h and c_h moved, [twin] kept."""
    tw = twin_settings(params)
    dT = tw.oil_temp_C - tw.ref_temp_C
    k_h = params.bench.k_h * (1 + tw.k_h_per_K * dT)
    c_h = params.bench.c_h * math.exp(-tw.c_h_per_K * dT)
    if k_h <= 0:
        raise UserError(f"{params.source}: twin.oil_temp_C = {tw.oil_temp_C} gives a non-physical k_h = {k_h:.3g}")
    eff = params.replace(k_h=k_h, c_h=c_h)
    return dataclasses.replace(eff, twin=tw)


def twin_vector(params: Params) -> np.ndarray:
    tw, sn = twin_settings(params), params.sensors
    return np.array([sn.angle_noise_deg / DEG_PER_RAD, sn.angle_lsb_deg / DEG_PER_RAD, sn.force_noise_N,
                     sn.force_lsb_N, sn.pressure_noise_bar * BAR, sn.pressure_lsb_bar * BAR, tw.precharge_bar * BAR])


def _quantise(x, lsb):
    safe = ca.fmax(lsb, 1e-300)
    return ca.if_else(lsb > 0, safe * ca.floor(x / safe + 0.5), x)


def sensors(xb, c_em, noise, tv, p):
    """Sensor readings of the rig at bench state xb: noisy, quantised angle, force, pressures."""
    th_l, F_p = bench_measurements(xb, c_em, p)
    th_m = _quantise(th_l + tv[0] * noise[0], tv[1])
    F_m = _quantise(F_p + tv[2] * noise[1], tv[3])
    p_a = _quantise(tv[6] + xb[2] / 2 + tv[4] * noise[2], tv[5])
    p_b = _quantise(tv[6] - xb[2] / 2 + tv[4] * noise[3], tv[5])
    return th_m, F_m, p_a, p_b, th_l


@lru_cache(maxsize=None)
def plant_step() -> ca.Function:
    """(x_b, [i_cmd, 4 noise samples], c_em, theta, twin) -> (x_b_next, sensors): the rig as seen from CAN."""
    theta = theta_symbol()
    p = ParamView(theta)
    xb = ca.SX.sym("x_b", bench.NX)
    u = ca.SX.sym("u", 5)
    cem = ca.SX.sym("c_em")
    tv = ca.SX.sym("twin", len(TWIN_VECTOR))
    th_m, F_m, p_a, p_b, th_l = sensors(xb, cem, u[1:], tv, p)
    i_in = bench.saturate_current(u[0], p)
    xn = bench_step(xb, i_in, cem, p, n_sub=SUBSTEPS)
    return ca.Function("twin_plant_step", [xb, u, cem, theta, tv], [xn, ca.vertcat(th_m, F_m, p_a, p_b, i_in, th_l)],
                       ["x_b", "u", "c_em", "theta", "twin"], ["x_b_next", "sensors"])


@lru_cache(maxsize=None)
def sweep_step() -> ca.Function:
    """Closed-loop sweep of section III-A: the rig's PID (no compensation) on the twin's sensors.

    (x, [theta_ref, 4 noise samples], c_em, theta, coeffs, twin) -> (x_next, [theta_ref, sensors...]).
    """
    st = control.structure("none")
    theta = theta_symbol()
    p = ParamView(theta)
    x = ca.SX.sym("x", bench.NX + st.nx)
    u = ca.SX.sym("u", 5)
    cem = ca.SX.sym("c_em")
    co = ca.SX.sym("coeffs", control.n_coeffs(st))
    tv = ca.SX.sym("twin", len(TWIN_VECTOR))
    xb = x[:bench.NX]
    th_m, F_m, p_a, p_b, th_l = sensors(xb, cem, u[1:], tv, p)
    xc_next, out = control.controller_step(x[bench.NX:], u[0], th_m, co, st, p)
    xn = bench_step(xb, out["i_in"], cem, p, n_sub=SUBSTEPS)
    y = ca.vertcat(u[0], th_m, F_m, p_a, p_b, out["i_in"], th_l)
    return ca.Function("twin_sweep_step", [x, u, cem, theta, co, tv], [ca.vertcat(xn, xc_next), y],
                       ["x", "u", "c_em", "theta", "coeffs", "twin"], ["x_next", "y"])


def chirp_reference_deg(t, amplitude_deg: float, f0_hz: float, f1_hz: float, kind: str) -> np.ndarray:
    """Sine sweep from f0 to f1 over the record: linear or logarithmic frequency law."""
    T = t[-1] if len(t) > 1 else 1.0
    if kind == "lin":
        phase = 2 * np.pi * (f0_hz * t + (f1_hz - f0_hz) * t**2 / (2 * T))
    elif kind == "log":
        k = np.log(f1_hz / f0_hz) / T
        phase = 2 * np.pi * f0_hz * (np.exp(k * t) - 1) / k
    else:
        raise UserError(f"--chirp {kind}: unknown (use lin or log)")
    return amplitude_deg * np.sin(phase)


def record_sweep(truth: Params, seed: int = 0, duration_s: float = 30.0, chirp: str = "log",
                 amplitude_deg: float = 0.5, f0_hz: float = 1.0, f1_hz: float = 30.0, c_em: float = 0.0) -> pd.DataFrame:
    """Run the closed-loop sweep on the twin; returns the recording in the sweep file format."""
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise UserError(f"--duration {duration_s}: must be > 0 s")
    if not (0 < f0_hz < f1_hz):
        raise UserError(f"sweep band {f0_hz}-{f1_hz} Hz: need 0 < f0 < f1")
    eff = effective_params(truth)
    Ts = eff.controller.Ts
    n = int(round(duration_s / Ts))
    t = np.arange(n) * Ts
    ref = chirp_reference_deg(t, amplitude_deg, f0_hz, f1_hz, chirp) / DEG_PER_RAD
    noise = np.random.default_rng(seed).standard_normal((n, 4))
    theta = np.array(eff.vector())
    coeffs = design_coeffs(theta, "none")
    loop = compiled_loop(sweep_step())
    x0 = np.zeros(sweep_step().size1_in(0))
    _, Y, done = loop.run(x0, np.column_stack([ref, noise]), [c_em], theta, coeffs, twin_vector(eff))
    if done < n:
        raise UserError(f"{truth.source}: the twin diverged after {done * Ts:.3f} s of the sweep")
    return pd.DataFrame({
        "time_s": t,
        "theta_ref_deg": Y[:, 0] * DEG_PER_RAD,
        "theta_deg": Y[:, 1] * DEG_PER_RAD,
        "i_in_A": Y[:, 5],
        "force_N": Y[:, 2],
        "p_a_bar": Y[:, 3] / BAR,
        "p_b_bar": Y[:, 4] / BAR,
    })
