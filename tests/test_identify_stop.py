"""The LM's stopping rule: the Gauss-Newton step left is shorter than LM_STOP_SIGMA standard errors."""

from __future__ import annotations

import numpy as np

from remsa_tune.identify.fit import LM_STOP_SIGMA, _converged


def _problem(seed: int = 0, n: int = 4000):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, 3))
    b = A @ np.array([1.0, -2.0, 0.5]) + 0.3 * rng.standard_normal(n)
    z_hat = np.linalg.lstsq(A, b, rcond=None)[0]
    r_hat = A @ z_hat - b
    s2 = float(r_hat @ r_hat) / (n - 3)
    std = np.sqrt(np.diag(s2 * np.linalg.inv(A.T @ A)))
    return A, b, z_hat, std


def _at(A, b, z, at_bound=None):
    r = A @ z - b
    return _converged(A.T @ A, A.T @ r, 0.5 * float(r @ r), len(r), A.shape[1], np.zeros(3, bool) if at_bound is None else at_bound)


def test_the_lm_stops_within_a_hundredth_of_a_standard_error_and_not_beyond():
    A, b, z_hat, std = _problem()
    assert _at(A, b, z_hat)
    for k in range(3):
        e = np.eye(3)[k] * std[k]
        assert _at(A, b, z_hat + 0.5 * LM_STOP_SIGMA * e)  # (nearly uncorrelated columns: about half the bound)
        assert not _at(A, b, z_hat + 3 * LM_STOP_SIGMA * e)


def test_the_rule_does_not_depend_on_the_channel_weights():
    """Residuals scaled by any constant (pass 1's signal weights, pass 2's noise weights): the same verdict."""
    A, b, z_hat, std = _problem(1)
    for scale in (1e-3, 1.0, 1e3):
        assert _at(scale * A, scale * b, z_hat + 0.5 * LM_STOP_SIGMA * np.eye(3)[0] * std[0])
        assert not _at(scale * A, scale * b, z_hat + 3 * LM_STOP_SIGMA * np.eye(3)[0] * std[0])


def test_an_unknown_held_at_its_bound_is_left_out():
    """Far from the optimum in a parameter the bound holds: the others decide."""
    A, b, z_hat, std = _problem(2)
    z = z_hat.copy()
    z[0] -= 10 * std[0]  # held there by an upper bound: the step would push it beyond
    held = np.array([True, False, False])
    assert not _at(A, b, z)
    # the others at their optimum given z[0]
    rest = np.linalg.lstsq(A[:, 1:], b - A[:, 0] * z[0], rcond=None)[0]
    z[1:] = rest
    assert _at(A, b, z, held)
