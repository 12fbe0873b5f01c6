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

from functools import cache

import casadi as ca
import numpy as np

from .models.hil import HIL_OUTPUTS, design_coeffs, hil_model
from .params import Params

Y_ROWS = [HIL_OUTPUTS.index(n) for n in ("theta_ref_rad", "theta_l_rad", "i_cmd_A", "p_h_Pa")]
NZ = 4  # outputs carried as extra states: theta_ref, theta_ref - theta_l, i_cmd, p_h


@cache
def linearised_hil(mode: str) -> ca.Function:
    """(scenario, theta_plant, coeffs) -> (A, B, C_y, D_y) of the HiL step at rest.

    B and D have three columns: the road noise sample, and the sensor noise on the measured
    lever angle [rad] and load-cell force [N] (``hil_step_noisy``). C_y rows: theta_ref [rad],
    theta_l [rad], i_cmd [A], p_h [Pa].
    """
    m = hil_model(mode)
    x = ca.SX.sym("x", m.nx)
    w = ca.SX.sym("w", 3)
    scen = ca.SX.sym("scen", 3)
    th = ca.SX.sym("th", len(Params.names()))
    co = ca.SX.sym("co", m.n_coeffs)
    xn, y = m.hil_step_noisy(x, w[0], w[1:], scen, th, co)
    yo = ca.vertcat(*[y[i] for i in Y_ROWS])
    rest = (ca.vertcat(x, w), ca.DM.zeros(m.nx + 3))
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


def _zrows(C):
    return np.vstack([C[0], C[0] - C[1], C[2], C[3]])


def _augment(A, B, C):
    """Append the outputs z = [theta_ref, theta_ref - theta_l, i_cmd, p_h] as states: z+ = C_z (A x + B w).

    The current is a small difference of very large feedforward terms (G_d/G_p is s^3 up to the
    G_d bandwidth), so C P C' of a solved P loses all its digits; solving for the outputs' own
    covariance keeps them (checked against time-domain runs in the tests).
    """
    Cz = _zrows(C)
    n = A.shape[0]
    Aa = np.block([[A, np.zeros((n, NZ))], [Cz @ A, np.zeros((NZ, NZ))]])
    Ba = np.vstack([B, Cz @ B])
    return Aa, Ba, Cz


def stats_from_matrices(A, B, C, D, noise_var, dA=None, dB=None, dC=None, dD=None):
    """Expected g [%], RMS current [A], RMS stroke reference [rad] of the linear loop and, given
    the matrix derivatives along k directions (arrays [k, ...]), their exact gradients (one more
    Lyapunov solve per direction). ``noise_var``: the variances of B's input columns (a scalar
    applies to all)."""
    W = np.diag(np.broadcast_to(np.asarray(noise_var, dtype=float), (B.shape[1],)))
    Aa, Ba, Cz = _augment(A, B, C)
    Dz = _zrows(D)
    Pa = lyap_doubling(Aa, Ba @ W @ Ba.T)
    Y = Pa[-NZ:, -NZ:] + Dz @ W @ Dz.T
    var_ref, var_e, var_i, var_p = Y[0, 0], Y[1, 1], Y[2, 2], Y[3, 3]
    ratio = np.sqrt(max(var_e, 0.0) / var_ref) if var_ref > 0 else float("nan")
    out = {"g": 100 * (1 - ratio), "rms_i": np.sqrt(var_i), "rms_ref": np.sqrt(var_ref), "rms_p": np.sqrt(var_p)}
    if dA is None:
        return out
    k = dA.shape[0]
    dg, drms, drp = np.zeros(k), np.zeros(k), np.zeros(k)
    n = A.shape[0]
    for j in range(k):
        dCz = _zrows(dC[j])
        dDz = _zrows(dD[j])
        dAa = np.block([[dA[j], np.zeros((n, NZ))], [dCz @ A + Cz @ dA[j], np.zeros((NZ, NZ))]])
        dBa = np.vstack([dB[j], dCz @ B + Cz @ dB[j]])
        R = dAa @ Pa @ Aa.T + Aa @ Pa @ dAa.T + dBa @ W @ Ba.T + Ba @ W @ dBa.T
        dP = lyap_doubling(Aa, R)
        dY = dP[-NZ:, -NZ:] + dDz @ W @ Dz.T + Dz @ W @ dDz.T
        dratio = 0.5 / max(ratio, 1e-300) * (dY[1, 1] / var_ref - var_e * dY[0, 0] / var_ref**2)
        dg[j] = -100 * dratio
        drms[j] = 0.5 * dY[2, 2] / np.sqrt(var_i)
        drp[j] = 0.5 * dY[3, 3] / np.sqrt(var_p)
    out.update(dg=dg, drms_i=drms, drms_p=drp)
    return out


def expected_performance(
    plant: Params, model: Params, mode: str, c_em: float, road_gain: float, omega0: float, noise_scale: float, sensor_noise=(0.0, 0.0)
) -> dict:
    """Numeric expected g and RMS current of one scenario (linear regime, any seed).

    ``sensor_noise``: standard deviations of the lever-angle [rad] and force [N] readings."""
    from .analysis import linear_params

    co = design_coeffs(linear_params(model), mode)
    A, B, C, D = (np.array(M) for M in linearised_hil(mode)([c_em, road_gain, omega0], linear_params(plant).vector(), co))
    if max(abs(np.linalg.eigvals(A))) >= 1:
        return {"fit_ratio_pct": float("nan"), "rms_current_A": float("inf"), "stable": False}
    s = stats_from_matrices(A, B, C, D, [noise_scale**2, sensor_noise[0] ** 2, sensor_noise[1] ** 2])
    return {
        "fit_ratio_pct": float(s["g"]),
        "rms_current_A": float(s["rms_i"]),
        "rms_stroke_deg": float(np.degrees(s["rms_ref"])),
        "rms_pressure_delta_bar": float(s["rms_p"] / 1e5),
        "stable": True,
    }


def noise_current_gain(
    plant: Params, model: Params, mode: str, c_em: float, road_gain: float = 0.0, omega0: float = 1.0
) -> tuple[float, float]:
    """RMS current command per unit (std) of white sensor noise: [A/deg] on the lever-angle
    reading and [A/N] on the load-cell reading."""
    from .analysis import linear_params

    co = design_coeffs(linear_params(model), mode)
    A, B, C, D = (np.array(M) for M in linearised_hil(mode)([c_em, road_gain, omega0], linear_params(plant).vector(), co))
    if max(abs(np.linalg.eigvals(A))) >= 1:
        return float("inf"), float("inf")
    return (
        float(stats_from_matrices(A, B, C, D, [0.0, np.radians(1.0) ** 2, 0.0])["rms_i"]),
        float(stats_from_matrices(A, B, C, D, [0.0, 0.0, 1.0])["rms_i"]),
    )
