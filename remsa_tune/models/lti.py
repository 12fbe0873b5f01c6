"""Generic symbolic tools for linear time-invariant blocks and integration.

Everything here works on CasADi expressions (SX/MX/DM) so that a filter designed from the
model's parameters stays differentiable with respect to them (identification, optimisation).
Polynomials are lists of coefficients in DESCENDING powers of s.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import cache

import casadi as ca

StateSpace = tuple[ca.SX, ca.SX, ca.SX, ca.SX]  # (A, B, C, D)


def poly_mul(a: Sequence, b: Sequence) -> list:
    """Product of two polynomials (descending coefficients)."""
    out = [0] * (len(a) + len(b) - 1)
    for i, ai in enumerate(a):
        for j, bj in enumerate(b):
            out[i + j] = out[i + j] + ai * bj
    return out


def poly_add(a: Sequence, b: Sequence) -> list:
    """Sum of two polynomials (descending coefficients), padded on the left."""
    n = max(len(a), len(b))
    a = [0] * (n - len(a)) + list(a)
    b = [0] * (n - len(b)) + list(b)
    return [x + y for x, y in zip(a, b)]


def ss2tf(A, B, C, D=0) -> tuple[list, list]:
    """SISO state space -> (num, den) by the Faddeev-LeVerrier recursion.

    ``den`` is monic of degree n; ``num`` has n+1 coefficients (leading ones may be zero,
    structurally or numerically: trim them with :func:`trim` when the relative degree is known).
    """
    A = ca.SX(A) if not isinstance(A, (ca.SX, ca.MX, ca.DM)) else A
    n = A.shape[0]
    Id = ca.DM.eye(n)
    M = Id
    den = [1]
    adj_terms = [M]  # M_0 .. M_{n-1}: (sI - A)^-1 = sum_k s^(n-1-k) M_k / det
    for k in range(1, n + 1):
        AM = ca.mtimes(A, M)
        c = -ca.trace(AM) / k
        den.append(c)
        M = AM + c * Id
        if k < n:
            adj_terms.append(M)
    strict = [ca.mtimes(ca.mtimes(C, Mk), B) for Mk in adj_terms]  # degree n-1 .. 0
    num = poly_add([D * ck for ck in den], [0] + strict)
    return num, den


def trim(poly: Sequence, degree: int) -> list:
    """Keep the last ``degree + 1`` coefficients (drop known-zero leading terms)."""
    return list(poly[len(poly) - degree - 1 :])


def tf2ss(num: Sequence, den: Sequence, w_scale: float) -> StateSpace:
    """Proper SISO transfer function -> controllable canonical state space (A, B, C, D).

    The realisation is frequency-scaled by ``w_scale`` [rad/s] (state ``x_k`` carries the
    k-th derivative divided by w_scale^k) so that filters with poles spread over decades stay
    well conditioned.
    """
    n = len(den) - 1
    if len(num) > n + 1:
        raise ValueError("tf2ss: improper transfer function (numerator degree > denominator degree)")
    num = [0] * (n + 1 - len(num)) + list(num)
    lead = den[0]
    # scale s = w*sigma and make the denominator monic in sigma
    d = [den[i] * w_scale ** (-i) / lead for i in range(n + 1)]
    b = [num[i] * w_scale ** (-i) / lead for i in range(n + 1)]
    Dm = b[0]
    r = [b[i] - Dm * d[i] for i in range(n + 1)]  # strictly proper remainder
    if n == 0:
        return ca.SX.zeros(0, 0), ca.SX.zeros(0, 1), ca.SX.zeros(1, 0), ca.SX(Dm)
    A = ca.SX.zeros(n, n)
    for i in range(n - 1):
        A[i, i + 1] = 1
    for j in range(n):
        A[n - 1, j] = -d[n - j]
    B = ca.SX.zeros(n, 1)
    B[n - 1] = 1
    C = ca.SX.zeros(1, n)
    for j in range(n):
        C[0, j] = r[n - j]
    return w_scale * A, w_scale * B, C, ca.SX(Dm)


def tustin(A, B, C, D, Ts) -> StateSpace:
    """Bilinear (Tustin) discretisation: (Ad, Bd, Cd, Dd) for x+ = Ad x + Bd u, y = Cd x + Dd u."""
    n = A.shape[0]
    if n == 0:
        return A, B, C, D
    Id = ca.SX.eye(n)
    ima = Id - A * (Ts / 2)
    Ad = ca.solve(ima, Id + A * (Ts / 2))
    Bd = ca.solve(ima, B * Ts)
    Cd = ca.solve(ima.T, C.T).T
    Dd = D + ca.mtimes(C, Bd) / 2
    return Ad, Bd, Cd, Dd


def forward_euler(A, B, Ts):
    """Forward-Euler discretisation (Ad, Bd) = (I + A Ts, B Ts); keeps the states physical."""
    return ca.SX.eye(A.shape[0]) + A * Ts, B * Ts


def rk4(f: Callable, x, h, n_sub: int = 1):
    """Classic Runge-Kutta 4 over one step h, with inputs held (zero-order hold), n_sub substeps."""
    dt = h / n_sub
    for _ in range(n_sub):
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def dare(A, B, Q, R, iterations: int = 30):
    """Stabilising solution P of the discrete algebraic Riccati equation
    P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q, as a CasADi expression of A, B, Q, R.

    By the structured doubling algorithm (Chu, Fan, Lin, Wang 2004): with A_0 = A, G_0 = B R^-1 B',
    H_0 = Q, W = I + G_k H_k,

        A_{k+1} = A_k W^-1 A_k,  G_{k+1} = G_k + A_k W^-1 G_k A_k',  H_{k+1} = H_k + A_k' H_k W^-1 A_k,

    H_k -> P quadratically: after k steps the error is of order rho^(2^k), rho the spectral
    radius of the closed loop, so ``iterations`` = 30 covers any rho < 1 - 3e-8. Written out
    here (not a library call) because the step's design is a CasADi expression of the model
    parameters that code generation emits; ``tests/test_preview_lq.py`` checks it against
    python-control's ``dlqr``.
    """
    n = A.shape[0]
    step = _sda_step(n)
    Ak, Gk, Hk = A, ca.mtimes(B, ca.solve(R, B.T)) if B.shape[1] > 1 else ca.mtimes(B, B.T) / R, Q
    for _ in range(iterations):
        Ak, Gk, Hk = step.call([Ak, Gk, Hk], False, True)  # a call node: generated code holds the step once
    return 0.5 * (Hk + Hk.T)


@cache
def _sda_step(n: int) -> ca.Function:
    """One step of the structured doubling algorithm of :func:`dare` on n x n matrices."""
    Ak, Gk, Hk = (ca.SX.sym(k, n, n) for k in "AGH")
    W = ca.DM.eye(n) + ca.mtimes(Gk, Hk)
    WAG = ca.solve(W, ca.horzcat(Ak, Gk))  # one factorisation of W for both
    WA, WG = WAG[:, :n], WAG[:, n:]
    out = [ca.mtimes(Ak, WA), Gk + ca.mtimes(ca.mtimes(Ak, WG), Ak.T), Hk + ca.mtimes(ca.mtimes(Ak.T, Hk), WA)]
    return ca.Function(f"sda_step_{n}", [Ak, Gk, Hk], out)
