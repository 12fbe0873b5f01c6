"""Linear covariance (discrete Lyapunov) view of the HiL loop: expected g and RMS current.

For the loop linearised at rest (no saturation), driven by the road's white noise w, the
stationary state covariance solves P = A P A' + B B' s_w^2. From it, in expectation over road
realisations (any seed):

    var(theta_ref), var(theta_ref - theta_l), var(i_in)
    g   = 100 (1 - sqrt(var(e) / var(theta_ref)))       (eq 17 for long stationary records)
    RMS = sqrt(var(i_in))

A, B and the output rows are the Jacobians of the SAME ``hil_step`` that ``simulate`` runs, so
this is exactly the linear part of the time-domain model; ``tests`` check it against runs.
CasADi gives the derivatives of A, B, C, D with respect to the tuning; the covariance's own
derivative is one more Lyapunov solve per direction (dP = A dP A' + dA P A' + A P dA' + ...).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from ..models.hil import HIL_OUTPUTS, hil_model
from ..params import Params

Y_ROWS = [HIL_OUTPUTS.index(n) for n in ("theta_ref_rad", "theta_l_rad", "i_cmd_A")]


@lru_cache(maxsize=None)
def linearised_hil(mode: str) -> ca.Function:
    """(scenario, theta_plant, coeffs) -> (A, B_w, C_y, D_y) of hil_step at rest.

    C_y rows: theta_ref [rad], theta_l [rad], i_cmd [A].
    """
    m = hil_model(mode)
    x = ca.SX.sym("x", m.nx)
    w = ca.SX.sym("w")
    scen = ca.SX.sym("scen", 3)
    th = ca.SX.sym("th", len(Params.names()))
    co = ca.SX.sym("co", m.n_coeffs)
    xn, y = m.hil_step(x, w, scen, th, co)
    yo = ca.vertcat(*[y[i] for i in Y_ROWS])
    rest = (ca.vertcat(x, w), ca.DM.zeros(m.nx + 1))
    mats = [ca.substitute(ca.jacobian(e, v), *rest) for e, v in ((xn, x), (xn, w), (yo, x), (yo, w))]
    return ca.Function("hil_linear_" + mode, [scen, th, co], mats, ["scenario", "theta", "coeffs"], ["A", "B", "C", "D"])


def lyap_doubling(A, Q, max_doublings: int = 80) -> np.ndarray:
    """Stationary covariance X = A X A' + Q of a stable discrete system, by doubling:
    X = sum_k A^k Q A'^k summed in 2^j blocks (X += A_j X A_j', A_j+1 = A_j^2).

    Unlike Bartels-Stewart on the bilinear transform, it stays accurate with poles next to
    z = 1 (the road filter, the PID's integrator) and with exactly deadbeat states.
    """
    X = np.array(Q, dtype=float)
    Ak = np.array(A, dtype=float)
    for _ in range(max_doublings):
        X = X + Ak @ X @ Ak.T
        Ak = Ak @ Ak
        if np.max(np.abs(Ak)) < 1e-20:
            return X
    raise ArithmeticError("covariance did not converge: the loop is not stable")


def _augment(A, B, C):
    """Append the outputs z = [theta_ref, theta_ref - theta_l, i_cmd] as states: z+ = C_z (A x + B w).

    The current is a small difference of very large feedforward terms (G_d/G_p is s^3 up to the
    G_d bandwidth), so C P C' of a solved P loses all its digits; solving for the outputs' own
    covariance keeps them (checked against time-domain runs in the tests).
    """
    Cz = np.vstack([C[0], C[0] - C[1], C[2]])
    n = A.shape[0]
    Aa = np.block([[A, np.zeros((n, 3))], [Cz @ A, np.zeros((3, 3))]])
    Ba = np.vstack([B, Cz @ B])
    return Aa, Ba, Cz


def stats_from_matrices(A, B, C, D, noise_var, dA=None, dB=None, dC=None, dD=None):
    """Expected g [%], RMS current [A], RMS stroke reference [rad] of the linear loop and, given
    the matrix derivatives along k directions (arrays [k, ...]), their exact gradients (one more
    Lyapunov solve per direction)."""
    Aa, Ba, Cz = _augment(A, B, C)
    Dz = np.vstack([D[0], D[0] - D[1], D[2]])
    Pa = lyap_doubling(Aa, Ba @ Ba.T * noise_var)
    Y = Pa[-3:, -3:] + Dz @ Dz.T * noise_var
    var_ref, var_e, var_i = Y[0, 0], Y[1, 1], Y[2, 2]
    ratio = np.sqrt(max(var_e, 0.0) / var_ref)
    out = {"g": 100 * (1 - ratio), "rms_i": np.sqrt(var_i), "rms_ref": np.sqrt(var_ref)}
    if dA is None:
        return out
    k = dA.shape[0]
    dg, drms = np.zeros(k), np.zeros(k)
    n = A.shape[0]
    for j in range(k):
        dCz = np.vstack([dC[j][0], dC[j][0] - dC[j][1], dC[j][2]])
        dDz = np.vstack([dD[j][0], dD[j][0] - dD[j][1], dD[j][2]])
        dAa = np.block([[dA[j], np.zeros((n, 3))], [dCz @ A + Cz @ dA[j], np.zeros((3, 3))]])
        dBa = np.vstack([dB[j], dCz @ B + Cz @ dB[j]])
        R = dAa @ Pa @ Aa.T + Aa @ Pa @ dAa.T + (dBa @ Ba.T + Ba @ dBa.T) * noise_var
        dP = lyap_doubling(Aa, R)
        dY = dP[-3:, -3:] + (dDz @ Dz.T + Dz @ dDz.T) * noise_var
        dratio = 0.5 / max(ratio, 1e-300) * (dY[1, 1] / var_ref - var_e * dY[0, 0] / var_ref**2)
        dg[j] = -100 * dratio
        drms[j] = 0.5 * dY[2, 2] / np.sqrt(var_i)
    out.update(dg=dg, drms_i=drms)
    return out


def expected_performance(plant: Params, model: Params, mode: str, c_em: float, road_gain: float,
                         omega0: float, noise_scale: float) -> dict:
    """Numeric expected g and RMS current of one scenario (linear regime, any seed)."""
    from ..analysis import linear_params

    co = np.array(hil_model(mode).design(model.vector())).ravel()
    A, B, C, D = (np.array(M) for M in linearised_hil(mode)([c_em, road_gain, omega0], linear_params(plant).vector(), co))
    if max(abs(np.linalg.eigvals(A))) >= 1:
        return {"fit_ratio_pct": float("nan"), "rms_current_A": float("inf"), "stable": False}
    s = stats_from_matrices(A, B, C, D, noise_scale**2)
    return {"fit_ratio_pct": float(s["g"]), "rms_current_A": float(s["rms_i"]),
            "rms_stroke_deg": float(np.degrees(s["rms_ref"])), "stable": True}
