"""Disturbance observer: a steady-state Kalman filter of the bench and of a lumped force on the piston
(issue 16 item 1, issue 15 item 4; docs/preview.md, "Disturbance observer").

The step's measurements (``hil.MEASUREMENTS``) are the lever angle theta_l (eq 11) and the load-cell
force F_p = -(c_em + c_eq) v_p - m_eq dv_p/dt (eq 10), which carries the piston's speed and
acceleration. The observer runs the ONE bench of ``models.bench`` beside the real one:

* its state: the bench's (``bench.STATES``) and d [N], a force on the piston that the model does
  not have (bench_rhs's ``f_ext``; a random walk): seal friction beyond the model's, leakage, a
  c_em or c_h mismatch, lumped;
* each tick, correct then predict. Correct with this tick's readings: x += M (y - h(x)), h = the
  sensors of the model (``bench.lever_angle``, ``bench.load_cell_force`` with d); predict over Ts with
  the current the step applies (the saturated command) and the tick's c_em, the known inputs, by the
  model's bench over one tick (``bench.bench_step`` with d as its ``f_ext``, and its seal friction: d is what the
  model does not know);
* the gain M is the steady-state Kalman filter's, from python-control's ``dlqe`` on the bench over
  one tick linearised at rest (friction off, at the design load gp_cem; :func:`discrete_model`):
  M = P C' (C P C' + R)^-1, P the a-priori covariance. R from ``[sensors]``: std^2 + lsb^2/12 per
  channel. The process noise: d's random walk, ``[compensation] dist_observer_noise_N_sqrt_s``
  [N/sqrt(s)] (var q^2 Ts a tick), and the applied current's uncertainty CURRENT_NOISE_A on the
  current input.

The gain depends on ``[sensors]``, which the parameter vector theta does not carry, so it is not a
CasADi expression of theta: :func:`fill_gain` (called by ``hil.design_coeffs``) writes it into the
coefficient vector. ``design_<mode>(theta)`` alone leaves it 0: an observer that never corrects,
whose d stays 0 (the step of ``dist_observer`` = 0).

The mode (``modes.preview``) cancels -d, clipped to ``obs_fmax``, through MF's H_F (the current per
newton of piston force, ``control.force_ff_tf``), when ``dist_observer`` = 1; with 0 the cancelled
force is 0 exactly and the observer's states stay 0: the step of before.
"""

from __future__ import annotations

from functools import cache

import casadi as ca
import numpy as np

from . import bench
from .symbols import ParamView, theta_symbol

#: the observer's state: the bench's and the lumped disturbance force d [N] on the piston
STATES = (*bench.STATES, "d_N")
NX = len(STATES)
NY = 2  # theta_l [rad], F_p [N]: hil.MEASUREMENTS
#: std [A] of the applied current about the command in the observer's process noise (the drive's
#: current ripple and the command's rounding on the bus): with d's random walk, it sets how much the
#: filter trusts the model's bench over one tick
CURRENT_NOISE_A = 0.5
#: state scales of the gain's design [x_p m, omega_m rad/s, p_h Pa, v_p m/s, i_m A, d N] (conditioning)
STATE_SCALE = (1e-3, 1.0, 1e6, 0.05, 10.0, 10.0)


def measure(xo, c_em, p):
    """What the rig's sensors would read from the observer's state: (theta_l [rad], F_p [N]) (eqs 10, 11)."""
    xb, d = xo[: bench.NX], xo[bench.NX]
    return ca.vertcat(bench.lever_angle(xb, p), bench.load_cell_force(xb, 0, c_em, p, f_ext=d))


def correct(xo, meas, c_em, co, p):
    """The observer's state after this tick's readings ``meas`` = [theta_l, F_p]."""
    return xo + ca.mtimes(co["obs_L"], meas - measure(xo, c_em, p))


def predict(xo, i_in, c_em, co, p):
    """The observer's state at the next tick: the model's bench with the applied current i_in [A], the
    tick's c_em and the force d held (a random walk: its prediction is itself). Off (``obs_on`` = 0) the
    state stays 0: the model's bench has a free integrator (x_p), which a current would drive without
    bound in a linear analysis (the covariance's RMS) although nothing reads it."""
    d = xo[bench.NX]
    return ca.if_else(co["obs_on"] > 0.5, ca.vertcat(bench.bench_step(xo[: bench.NX], i_in, c_em, p, f_ext=d), d), ca.DM.zeros(NX))


def cancelled_force(xo, co):
    """The force [N] resisting the piston's motion that the step cancels through H_F: -d, clipped to
    +-obs_fmax; exactly 0 when the observer is off (``obs_on`` = 0)."""
    f = ca.fmin(ca.fmax(-xo[bench.NX], -co["obs_fmax"]), co["obs_fmax"])
    return ca.if_else(co["obs_on"] > 0.5, f, 0)


@cache
def discrete_model() -> ca.Function:
    """theta -> (A, B, G_d, C) of the observer's model over one tick, linearised at rest, friction off,
    at c_em = gp_cem, in the scaled state x / STATE_SCALE: x+ = A x + B i_in (+ G_d w_d), y = C x."""
    theta = theta_symbol()
    p = ParamView(theta).with_value(F_c=0)
    S = ca.DM(STATE_SCALE)
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u")
    xs = S * x
    f = ca.vertcat(bench.bench_step(xs[: bench.NX], u, p.gp_cem, p, f_ext=xs[bench.NX]), xs[bench.NX]) / S
    y = measure(xs, p.gp_cem, p)
    rest = (ca.vertcat(x, u), ca.DM.zeros(NX + 1))
    A = ca.substitute(ca.jacobian(f, x), *rest)
    B = ca.substitute(ca.jacobian(f, u), *rest)
    C = ca.substitute(ca.jacobian(y, x), *rest)
    return ca.Function("observer_model", [theta], [A, B, C], ["theta"], ["A", "B", "C"])


def measurement_noise(sensors) -> np.ndarray:
    """R: the readings' white-noise variances [rad^2, N^2] from [sensors] (std^2 + lsb^2/12 each)."""
    return np.diag([np.deg2rad(sensors.angle_std_deg) ** 2, sensors.force_std_N**2])


def kalman_gain(params) -> np.ndarray:
    """M (NX x 2, physical units): the steady-state Kalman filter's correction gain for ``params`` (the
    design model with its [sensors] and ``dist_observer_noise_N_sqrt_s``), by python-control's ``dlqe``."""
    import control as ct

    A, B, C = (np.array(m) for m in discrete_model()(params.vector()))
    Ts = params.controller.Ts
    S = np.array(STATE_SCALE)
    G = np.column_stack([B[:, 0], np.eye(NX)[:, -1]])  # the current's noise, d's random walk (scaled)
    q_d = params.compensation.dist_observer_noise_N_sqrt_s * np.sqrt(Ts) / S[-1]
    QN = np.diag([CURRENT_NOISE_A**2, q_d**2])
    RN = measurement_noise(params.sensors)
    _, P, _ = ct.dlqe(A, G, C, QN, RN)
    M = P @ C.T @ np.linalg.inv(C @ P @ C.T + RN)  # the filter's (correction) gain on the a-priori estimate
    return S[:, None] * M


def fill_gain(coeffs: np.ndarray, params, layout) -> np.ndarray:
    """``coeffs`` with the observer gain ``obs_L`` of ``layout`` set to :func:`kalman_gain` of ``params``
    when its ``dist_observer`` is on (off: left 0, nothing reads it)."""
    if not params.compensation.dist_observer:
        return coeffs
    return layout.put(coeffs, "obs_L", kalman_gain(params))
