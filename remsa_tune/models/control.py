"""Position PID (Appendix C) and the three compensation schemes (section II-D, Fig 7).

Every block is defined once as a continuous-time system from the model's parameters and then
discretised at Ts:

* the PID with filtered derivative, ``u = P e + I int(e) + D N (e - x_f)``, dx_f = N (e - x_f),
  on the lever-angle error in DEGREES, discretised by forward Euler (MATLAB's default for its
  discrete PID; it keeps the integrator state physical for back-calculation anti-windup and
  is stable for N*Ts < 2);
* G_d (eq 16) and the feedforward G_d/G_p (Fig 7), discretised by Tustin;
* G_p (eq 15) is NOT copied from Appendix D: it is the transfer function theta_l[rad]/i_in[A]
  of the linearised bench model (eqs 1-3, 11, 13) at c_em = ``gp_cem``, by Faddeev-LeVerrier;
* friction feed-forward (MF, not in the paper): the current that cancels the design model's
  Coulomb seal friction along the DESIRED motion, i_fr = H_F(s) [F_c tanh(v_d / v_c)], with
  v_d = l_r (d/dt + T_p d^2/dt^2) theta_d read exactly off G_d's state (same Tustin state,
  outputs C A and C A^2; T_p a short preview) and H_F = G_thF / G_p the current that moves the lever as a piston force does
  (G_thF: theta_l/f_ext of the same linearised bench), low-passed at FRICTION_FF_BANDWIDTH so
  that it is proper. Zero when the model has no friction (F_c = 0);
* inverse compensation replaces G_d by "the inverse of the closed-loop model". The causal
  approximation used here is G_d / G_cl: the exact inverse of the closed-loop bench model
  (continuous PID + G_p) low-passed by G_d itself, which has the relative degree (4) that
  makes it proper. Its ideal closed loop is therefore G_d, the same target as MF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import bench
from .lti import forward_euler, poly_mul, ss2tf, tf2ss, trim, tustin

DEG_PER_RAD = 180.0 / math.pi
GP_RELATIVE_DEGREE = 3  # theta_l/i_in: 4 states (x_p, omega_m, p_h, v_p), one zero (k_h/c_h)
GF_RELATIVE_DEGREE = 2  # theta_l/f_ext: the force acts on the piston speed
# Friction feed-forward settings, chosen by time-domain runs on the twin (hot oil, 40 N, 0.2 ms lag,
# rig sensor noise; experiments/bench_deployable.py): a sharper or earlier one chatters on noise
FRICTION_FF_BANDWIDTH = 2 * math.pi * 100.0  # [rad/s] low-pass that makes H_F = G_thF/G_p proper
FRICTION_FF_PREVIEW_S = 0.003  # [s] the speed is taken this far ahead (v_d + T a_d): pressure takes time to build
FRICTION_FF_VC_FACTOR = (5.0, 2.0)  # the tanh is smoothed over this many times the model's v_c, at c_em = 0 and
FRICTION_FF_VC_CEM = 1500.0  # at (and above) this c_em [N*s/m], linear in between: a damped REmSA moves the piston
#                              slower, so it needs a sharper friction model; an undamped one chatters on a sharp one


def pid_continuous(p):
    """Appendix C PID as a continuous state space, states [int(e) (deg*s), x_f (deg)], e in deg."""
    A = ca.SX.zeros(2, 2)
    A[1, 1] = -p.N
    B = ca.vertcat(1, p.N)
    C = ca.horzcat(p.I, -p.D * p.N)
    D = p.P + p.D * p.N
    return A, B, C, D


def gd_tf(p):
    """Eq (16): G_d(s) = k2 / ((s + p3)(s + p4)(s^2 + a3 s + a4)), unit DC gain ~ 1."""
    den = poly_mul(poly_mul([1, p.p3], [1, p.p4]), [1, p.a3, p.a4])
    return [p.k2], den


def gp_tf(p, c_em=None):
    """Eq (15) form: G_p(s) = theta_l[rad]/i_in[A] of the linearised bench at c_em (default gp_cem).

    Returns (num, den): num of degree 1 (k1 (s + z1)), den monic of degree 4 with a root at 0.
    Coulomb friction is left out (it has no linear part at rest that a feedforward could use).
    """
    A, B, C = bench.linearise(p, p.gp_cem if c_em is None else c_em, friction=False)
    num, den = ss2tf(A, B, C)
    return trim(num, bench.NX_MECH - GP_RELATIVE_DEGREE), den


def force_ff_tf(p) -> tuple[list, list]:
    """H_F(s): the current [A] per newton of a force that resists the piston's motion, which makes
    the bench move as if that force were not there.

    H_F = G_thF / G_p (both from the linearised bench at gp_cem; they share the denominator, so
    H_F does not depend on c_em), times the low-pass w_f/(s + w_f) that makes it proper. The MF
    step drives it with the seal friction the model predicts along the desired motion, and with
    the REmSA damping beyond the load G_p was built at (``models.modes.mf``).
    """
    A, B, C = bench.linearise(p, p.gp_cem, friction=False, input_="force")
    f_num, _ = ss2tf(A, B, C)
    f_num = trim(f_num, bench.NX_MECH - GF_RELATIVE_DEGREE)
    gp_num, _ = gp_tf(p)
    wf = FRICTION_FF_BANDWIDTH
    return [wf * c for c in f_num], poly_mul(gp_num, [1, wf])


def friction_ff_tf(p) -> tuple[list, list]:
    """H_F(s) F_c: the current [A] per unit of tanh(v_d/v_c) that cancels the seal friction."""
    num, den = force_ff_tf(p)
    return [p.F_c * c for c in num], den


class Layout:
    """Named matrices packed into one coefficient vector (column-major per matrix), in order."""

    def __init__(self, *fields: tuple[str, int, int]):
        self.fields = tuple(fields)
        self.size = sum(r * c for _, r, c in fields)

    def pack(self, mats: dict) -> ca.SX:
        for name, r, c in self.fields:
            if ca.SX(mats[name]).shape != (r, c):
                raise ValueError(f"coefficient {name}: shape {ca.SX(mats[name]).shape}, expected {(r, c)}")
        return ca.vertcat(*[ca.vec(ca.SX(mats[name])) for name, _, _ in self.fields])

    def spans(self) -> dict[str, tuple[slice, int, int]]:
        """name -> (its slice of the coefficient vector, rows, columns)."""
        out, k = {}, 0
        for name, r, c in self.fields:
            out[name] = (slice(k, k + r * c), r, c)
            k += r * c
        return out

    def unpack(self, coeffs) -> dict:
        return {name: ca.reshape(coeffs[sl], r, c) for name, (sl, r, c) in self.spans().items()}

    def put(self, coeffs: np.ndarray, name: str, value) -> np.ndarray:
        """A copy of the numeric vector ``coeffs`` with the matrix ``name`` set to ``value`` (packed
        column-major, as ``pack``)."""
        sl, r, c = self.spans()[name]
        value = np.asarray(value, dtype=float)
        if value.shape != (r, c):
            raise ValueError(f"coefficient {name}: shape {value.shape}, expected {(r, c)}")
        out = np.array(coeffs, dtype=float)
        out[sl] = value.ravel(order="F")
        return out


def block_fields(prefix: str, n: int) -> tuple[tuple[str, int, int], ...]:
    """The (A, B, C, D) fields of an n-state discrete SISO block, named prefix + A/B/C/D."""
    return ((prefix + "A", n, n), (prefix + "B", n, 1), (prefix + "C", 1, n), (prefix + "D", 1, 1))


def block_values(prefix: str, blk) -> dict:
    return dict(zip((prefix + k for k in "ABCD"), blk))


def block_step(co: dict, prefix: str, x, u):
    """(y, x_next) of the discrete block ``prefix`` of ``co`` at state x and input u."""
    A, B, C, D = (co[prefix + k] for k in "ABCD")
    if A.shape[0] == 0:
        return D * u, x
    return ca.mtimes(C, x) + D * u, ca.mtimes(A, x) + B * u


@dataclass(frozen=True)
class Structure:
    """State and coefficient sizes of one compensation mode's controller: the mode's own states
    (reference filter, feed-forward, ...) first, then the PID's two."""

    mode: str
    n_mode: int  # states of the mode's own blocks
    layout: Layout  # the mode's own coefficients (the PID's follow them)
    n_pid: int = 2

    @property
    def nx(self) -> int:
        return self.n_mode + self.n_pid


PID_LAYOUT = Layout(*block_fields("pid", 2))


def pid_block(p):
    """The PID of Appendix C discretised by forward Euler: (Ad, Bd, C, D), e in degrees."""
    Ap, Bp, Cp, Dp = pid_continuous(p)
    Apd, Bpd = forward_euler(Ap, Bp, p.Ts)
    return Apd, Bpd, Cp, ca.SX(Dp)


def tustin_tf(tf: tuple, Ts):
    """Tustin discretisation of a proper SISO transfer function (num, den), frequency-scaled realisation."""
    num, den = tf
    return tustin(*tf2ss(num, den, 2 / Ts), Ts)


def gp_coefficients(num, den) -> dict:
    """G_p (numeric num/den) in the form of eq (15): k1 (s+z1) / (s (s+p1) (s^2 + a1 s + a2))."""
    num = np.asarray(num, dtype=float).ravel()
    den = np.asarray(den, dtype=float).ravel()
    k1 = num[0] / den[0]
    z1 = num[1] / num[0]
    roots = np.roots(den)
    roots = roots[np.argsort(np.abs(roots))]
    real = [r.real for r in roots[1:] if abs(r.imag) < 1e-9 * max(1, abs(r))]
    cplx = [r for r in roots if r.imag > 1e-9 * max(1, abs(r))]
    out: dict[str, float | list[list[float]]] = {"k1": float(k1), "z1_rad_s": float(z1), "integrator_root": float(roots[0].real)}
    if len(real) == 1 and len(cplx) == 1:
        r = cplx[0]
        out.update(p1_rad_s=float(-real[0]), a1_rad_s=float(-2 * r.real), a2_rad2_s2=float(abs(r) ** 2))
    else:
        out["poles"] = [[float(r.real), float(r.imag)] for r in roots]
    return out
