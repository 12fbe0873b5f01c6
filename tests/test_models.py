"""Physics of the symbolic models: quarter car, bench, G_p / G_d, and the LTI tools."""

from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np
import pytest
from scipy import signal

from remsa_tune.errors import UserError
from remsa_tune.models import bench, control, lti, modes
from remsa_tune.models import quarter_car as qc
from remsa_tune.models.symbols import ParamView


def _np(x) -> np.ndarray:
    return np.array(ca.evalf(ca.SX(x)) if isinstance(x, ca.SX) else ca.DM(x), dtype=float)


def _poly(coeffs) -> np.ndarray:
    return np.array([float(ca.evalf(ca.SX(c))) for c in coeffs])


# ---------------------------------------------------------------- quarter car


def test_quarter_car_natural_frequencies_eqs_6_7(nominal):
    """Eqs (6)-(7) with the Appendix B values give f_s = 1.13 Hz and f_u = 12.5 Hz (paper's rounding)."""
    f_s = qc.sprung_frequency_hz(nominal.quarter_car)
    f_u = qc.unsprung_frequency_hz(nominal.quarter_car)
    assert f_s == pytest.approx(1.13, abs=0.01)
    # eq (7) evaluates to 12.488 Hz: the paper prints it to three figures as 12.5 Hz
    assert f_u == pytest.approx(12.5, abs=0.015) and f"{f_u:.3g}" == "12.5"
    assert f_u == pytest.approx(math.sqrt(246260.0 / 40.0) / (2 * math.pi), rel=1e-15)


def _two_dof(q, c_s=0.0, c_u=0.0):
    """Reference 2-DOF state matrix for state [z_s, dz_s, z_u, dz_u], built by hand in numpy."""
    M = np.diag([q.m_s, q.m_u])
    K = np.array([[q.k_s, -q.k_s], [-q.k_s, q.k_s + q.k_u]])
    C = np.array([[c_s, -c_s], [-c_s, c_s + c_u]])
    A2 = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    perm = [0, 2, 1, 3]  # [z_s, z_u, dz_s, dz_u] -> [z_s, dz_s, z_u, dz_u]
    return A2[np.ix_(perm, perm)], M, K


def _qc_jacobian(params):
    pv = ParamView(ca.DM(params.vector()))
    x = ca.SX.sym("x", qc.NX)
    f = qc.quarter_car_rhs(x, 0, 0, 0, pv)
    return np.array(ca.evalf(ca.substitute(ca.jacobian(f, x), x, ca.DM.zeros(qc.NX))))


def test_linearised_quarter_car_has_the_exact_2dof_eigenfrequencies(nominal):
    """Jacobian of quarter_car_rhs (undamped) has eigenvalues +-j w1, +-j w2 of the 2-DOF M^-1 K."""
    q = nominal.quarter_car
    A = _qc_jacobian(nominal)
    A_ref, M, K = _two_dof(q)
    np.testing.assert_allclose(A, A_ref, rtol=1e-14, atol=0)
    lam = np.linalg.eigvals(A)
    assert np.max(np.abs(lam.real)) < 1e-9 * np.max(np.abs(lam))  # undamped: on the imaginary axis
    f_model = np.sort(np.abs(lam.imag[lam.imag > 0])) / (2 * np.pi)
    f_exact = np.sort(np.sqrt(np.linalg.eigvals(np.linalg.solve(M, K)).real)) / (2 * np.pi)
    np.testing.assert_allclose(f_model, f_exact, rtol=1e-10)
    assert 1.07 <= f_model[0] <= 1.14 and f_model[1] == pytest.approx(12.5, abs=0.05)
    # eqs (6)-(7) are the decoupled approximations of these exact values
    assert f_model[0] == pytest.approx(qc.sprung_frequency_hz(q), rel=0.01)
    assert f_model[1] == pytest.approx(qc.unsprung_frequency_hz(q), rel=0.01)


def test_damped_quarter_car_matches_2dof_with_damping_matrix(nominal):
    """With c_s, c_u > 0 the Jacobian equals the hand-built damped 2-DOF model and decays."""
    p = nominal.replace(c_s=1500.0, c_u=100.0)
    A = _qc_jacobian(p)
    A_ref, _, _ = _two_dof(p.quarter_car, 1500.0, 100.0)
    np.testing.assert_allclose(A, A_ref, rtol=1e-14, atol=0)
    assert np.all(np.linalg.eigvals(A).real < 0)


def test_remsa_force_acts_as_a_passive_damper_on_the_quarter_car(nominal):
    """F_p = -c (dz_s - dz_u) in eqs (4)-(5) is the same as a suspension damper c_s = c."""
    c = 700.0
    pv0 = ParamView(ca.DM(nominal.vector()))
    pvc = ParamView(ca.DM(nominal.replace(c_s=c).vector()))
    x = ca.DM([0.01, 0.3, -0.004, -0.7])
    zr, dzr = 0.002, 0.05
    with_force = qc.quarter_car_rhs(x, -c * (x[1] - x[3]), zr, dzr, pv0)
    with_cs = qc.quarter_car_rhs(x, 0, zr, dzr, pvc)
    np.testing.assert_allclose(np.array(with_force), np.array(with_cs), rtol=1e-13)


def test_stroke_reference_is_suspension_stroke_over_lever(pv, nominal):
    """Eq (12): theta_l,ref = (z_s - z_u)/l_r."""
    x = ca.DM([0.03, 0.0, 0.01, 0.0])
    assert float(qc.stroke_reference(x, pv)) == pytest.approx(0.02 / nominal.remsa.l_r, rel=1e-15)


# ---------------------------------------------------------------- bench, G_p


@pytest.fixture(scope="module")
def gp(pv):
    num, den = control.gp_tf(pv)
    return _poly(num), _poly(den)


def test_gp_has_the_structure_of_eq_15(gp, nominal):
    """G_p = k1 (s + z1)/(s (s + p1)(s^2 + a1 s + a2)): z1 = k_h/c_h, pair -56.4+-85.8j, p1 6.35, pole at 0."""
    num, den = gp
    assert len(num) == 2 and len(den) == 5 and den[0] == 1.0
    z = np.roots(num)
    assert z[0] == pytest.approx(-nominal.bench.k_h / nominal.bench.c_h, rel=1e-9)
    assert -z[0] == pytest.approx(211.9, abs=0.05)
    poles = np.roots(den)
    poles = poles[np.argsort(np.abs(poles))]
    assert abs(poles[0]) < 1e-6  # the integrator (position output of a speed-driven pump)
    assert poles[1].imag == 0 and poles[1].real == pytest.approx(-6.35, abs=0.01)
    pair = poles[2:]
    assert np.all(pair.real == pytest.approx(-56.4, abs=0.1))
    assert sorted(pair.imag) == [pytest.approx(-85.8, abs=0.1), pytest.approx(85.8, abs=0.1)]


def test_gp_coefficients_match_roots_and_appendix_d_pair(gp):
    """gp_coefficients returns the eq (15) numbers; the complex pair agrees with Appendix D within 3 %."""
    c = control.gp_coefficients(*gp)
    assert c["z1_rad_s"] == pytest.approx(211.875, rel=1e-9)
    assert c["p1_rad_s"] == pytest.approx(6.347, abs=1e-3)
    assert c["a1_rad_s"] == pytest.approx(2 * 56.398, rel=1e-3)
    assert c["a2_rad2_s2"] == pytest.approx(56.398**2 + 85.791**2, rel=1e-3)
    assert c["a1_rad_s"] == pytest.approx(114.9, rel=0.03)  # Appendix D a1
    assert c["a2_rad2_s2"] == pytest.approx(1.082e4, rel=0.03)  # Appendix D a2
    s = 1j * 30.0
    gp_form = c["k1"] * (s + c["z1_rad_s"]) / (s * (s + c["p1_rad_s"]) * (s**2 + c["a1_rad_s"] * s + c["a2_rad2_s2"]))
    assert gp_form == pytest.approx(np.polyval(gp[0], s) / np.polyval(gp[1], s), rel=1e-6)


@pytest.mark.parametrize("w", [0.3, 5.0, 60.0, 211.9, 1e3, 3e4])
def test_gp_equals_state_space_frequency_response(gp, pv, w):
    """G_p(jw) from Faddeev-LeVerrier equals C (jwI - A)^-1 B of bench.linearise."""
    A, B, C = (np.array(ca.evalf(M)) for M in bench.linearise(pv, 0.0))
    s = 1j * w
    ss = (C @ np.linalg.solve(s * np.eye(bench.NX_MECH) - A, B)).item()
    tf = np.polyval(gp[0], s) / np.polyval(gp[1], s)
    assert abs(tf - ss) / abs(ss) < 1e-9


def test_gp_depends_on_cem_through_the_piston_damping(pv, nominal):
    """G_p at c_em = 1500 equals G_p at 0 with the same damping added to c_p (eq 3)."""
    n1, d1 = control.gp_tf(pv, c_em=1500.0)
    pv2 = ParamView(ca.DM(nominal.replace(c_p=nominal.bench.c_p + 1500.0).vector()))
    n2, d2 = control.gp_tf(pv2, c_em=0.0)
    np.testing.assert_allclose(_poly(n1), _poly(n2), rtol=1e-12)
    np.testing.assert_allclose(_poly(d1)[:-1], _poly(d2)[:-1], rtol=1e-12)


def test_load_cell_force_sign_eq_10(pv, nominal):
    """F_p = -(c_em + c_eq) v_p - m_eq dv_p, with dv_p from bench_rhs; it opposes a positive speed."""
    c_em = 800.0
    b, r = nominal.bench, nominal.remsa
    x = ca.DM([0.003, 12.0, 2.0e5, 0.04])
    dv = float(bench.bench_rhs(x, 0, c_em, pv)[3])
    F = float(bench.load_cell_force(x, 0, c_em, pv))
    assert F == pytest.approx(-(c_em + r.c_eq) * 0.04 - r.m_eq * dv, rel=1e-12)
    # a state with v_p > 0 where the piston does not accelerate: pure damping force, negative
    v = 0.05
    p_h = (b.A_p**2 * b.c_h + b.c_p + r.c_eq + c_em) * v / b.A_p
    x0 = ca.DM([0.0, 0.0, p_h, v])
    assert abs(float(bench.bench_rhs(x0, 0, c_em, pv)[3])) < 1e-9
    F0 = float(bench.load_cell_force(x0, 0, c_em, pv))
    assert F0 == pytest.approx(-(c_em + r.c_eq) * v, rel=1e-9) and F0 < 0


def test_load_cell_force_does_not_depend_on_input_current(pv):
    """dv_p/dt (eq 3) has no current term, so the load-cell reading is a function of the state."""
    x = ca.DM([0.001, 5.0, 1e5, -0.02])
    assert float(bench.load_cell_force(x, 50.0, 300.0, pv)) == float(bench.load_cell_force(x, 0.0, 300.0, pv))


def test_bench_rhs_eqs_1_to_3_at_a_state(pv, nominal):
    """bench_rhs reproduces eqs (1)-(3), (11) term by term at an arbitrary state and current."""
    b, r = nominal.bench, nominal.remsa
    x_p, w, ph, v, i, cem = 0.002, 8.0, 3e5, 0.03, 12.0, 400.0
    got = np.array(bench.bench_rhs(ca.DM([x_p, w, ph, v]), i, cem, pv)).ravel()
    dw = (-(b.c_theta + b.D_p**2 * b.c_h) * w - b.D_p * ph + b.D_p * b.A_p * b.c_h * v + b.K_in * i) / b.J_theta
    dp = b.D_p * b.k_h * w - b.A_p * b.k_h * v
    dv = (b.D_p * b.A_p * b.c_h * w + b.A_p * ph - (b.A_p**2 * b.c_h + b.c_p + r.c_eq + cem) * v) / (b.m_p + r.m_eq)
    np.testing.assert_allclose(got, [v, dw, dp, dv], rtol=1e-12)
    assert float(bench.lever_angle(ca.DM([x_p, w, ph, v]), pv)) == pytest.approx(x_p / r.l_r)


def test_coulomb_friction_is_smoothed_and_switchable(pv, nominal):
    """F_c tanh(v_p/v_c) opposes motion; friction=False removes it; F_c = 0 nominal changes nothing."""
    pf = ParamView(ca.DM(nominal.replace(F_c=50.0).vector()))
    x = ca.DM([0.0, 0.0, 0.0, 0.01])  # v_p = 5 v_c: tanh ~ 1
    m = nominal.bench.m_p + nominal.remsa.m_eq
    dv_on = float(bench.bench_rhs(x, 0, 0, pf)[3])
    dv_off = float(bench.bench_rhs(x, 0, 0, pf, friction=False)[3])
    assert (dv_off - dv_on) * m == pytest.approx(50.0 * math.tanh(5.0), rel=1e-12)
    assert float(bench.bench_rhs(x, 0, 0, pv)[3]) == float(bench.bench_rhs(x, 0, 0, pv, friction=False)[3])


def test_remsa_current_eqs_8_9(pv, nominal):
    """i_r = -c_em,theta omega_r / K_r with omega_r = v_p/(tau_r l_r), c_em,theta = c_em (tau_r l_r)^2."""
    r = nominal.remsa
    v, cem = 0.2, 1000.0
    expected = -cem * (r.tau_r * r.l_r) * v / r.K_r
    assert float(bench.remsa_current(ca.DM([0, 0, 0, v]), cem, pv)) == pytest.approx(expected, rel=1e-12)


def test_current_saturation_eq_13(pv):
    """The drive clips the current at +-i_sat and passes it unchanged inside."""
    assert [float(bench.saturate_current(i, pv)) for i in (-500.0, -70.0, 12.5, 70.0, 1e6)] == [-70.0, -70.0, 12.5, 70.0, 70.0]


# ---------------------------------------------------------------- G_d, compensation blocks


def test_gd_dc_gain_and_poles(pv):
    """G_d (eq 16): DC gain 1.0066, poles at 613 and 8516 rad/s and a pair |p| = 6389 rad/s, zeta 0.52."""
    num, den = (_poly(c) for c in control.gd_tf(pv))
    assert num[-1] / den[-1] == pytest.approx(1.0066, abs=1e-4)
    p = np.roots(den)
    real = np.sort(-p[np.abs(p.imag) < 1e-6].real)
    np.testing.assert_allclose(real, [613.0, 8516.0], rtol=1e-9)
    pair = p[p.imag > 1e-6][0]
    assert abs(pair) == pytest.approx(6389, rel=1e-3)
    assert -pair.real / abs(pair) == pytest.approx(0.52, abs=0.01)


def _discrete_response(blk, f_hz, Ts):
    A, B, C, D = (np.array(ca.evalf(ca.SX(M)), dtype=float) for M in blk)
    z = np.exp(2j * np.pi * f_hz * Ts)
    if A.shape[0] == 0:
        return D.item()
    return (C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B)).item() + D.item()


def test_pid_is_appendix_c_on_degrees(pv, nominal):
    """Continuous PID: P + I/s + D N s/(s + N), in A per degree of error."""
    c = nominal.controller
    A, B, C, D = (np.array(ca.evalf(ca.SX(M)), dtype=float) for M in control.pid_continuous(pv))
    for w in (0.1, 10.0, 1000.0):
        s = 1j * w
        got = (C @ np.linalg.solve(s * np.eye(2) - A, B)).item() + D.item()
        assert got == pytest.approx(c.P + c.I / s + c.D * c.N * s / (s + c.N), rel=1e-12)


def test_unknown_compensation_is_a_user_error():
    """structure('pid2') raises UserError listing the valid modes."""
    with pytest.raises(UserError, match="none, inverse, mf"):
        modes.structure("pid2")


def test_paramview_rejects_wrong_length():
    """A parameter vector of the wrong size is refused."""
    with pytest.raises(ValueError, match="expected"):
        ParamView(ca.DM.zeros(3))


# ---------------------------------------------------------------- LTI tools vs scipy


def test_ss2tf_matches_scipy_on_random_stable_system():
    """Faddeev-LeVerrier ss2tf equals scipy.signal.ss2tf (with a direct term)."""
    rng = np.random.default_rng(7)
    n = 5
    A = rng.standard_normal((n, n))
    A -= (np.max(np.linalg.eigvals(A).real) + 0.5) * np.eye(n)
    B, C, D = rng.standard_normal((n, 1)), rng.standard_normal((1, n)), 0.7
    assert np.all(np.linalg.eigvals(A).real < 0)
    num, den = lti.ss2tf(ca.DM(A), ca.DM(B), ca.DM(C), D)
    ref_num, ref_den = signal.ss2tf(A, B, C, np.array([[D]]))
    np.testing.assert_allclose(_poly(den), ref_den, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(_poly(num), ref_num[0], rtol=1e-9, atol=1e-10)


def test_tf2ss_tustin_matches_scipy_bilinear_on_gd(pv, Ts):
    """tf2ss + tustin of G_d has the frequency response of scipy cont2discrete(bilinear)."""
    num, den = (_poly(c) for c in control.gd_tf(pv))
    blk = lti.tustin(*lti.tf2ss(list(num), list(den), 2 / Ts), Ts)
    with warnings.catch_warnings():  # scipy warns about the conditioning of its own realisation
        warnings.simplefilter("ignore")
        numd, dend, _ = signal.cont2discrete((num, den), Ts, method="bilinear")
    freqs = np.array([0.0, 0.1, 3.0, 30.0, 97.6, 300.0, 1000.0, 1900.0])
    _, h_ref = signal.freqz(np.ravel(numd), dend, worN=freqs, fs=1 / Ts)
    h = np.array([_discrete_response(blk, f, Ts) for f in freqs])
    np.testing.assert_allclose(h, h_ref, rtol=1e-8)


def test_tf2ss_realises_a_biproper_transfer_function():
    """tf2ss gives C (sI-A)^-1 B + D = num/den, including the direct term, for any w_scale."""
    num, den = [2.0, 3.0, 5.0], [1.0, 4.0, 6.0]
    for w_scale in (1.0, 1e3):
        A, B, C, D = (np.array(ca.evalf(M), dtype=float) for M in lti.tf2ss(num, den, w_scale))
        for s in (0.5j, 3.0 + 2j, 40j):
            got = (C @ np.linalg.solve(s * np.eye(2) - A, B)).item() + D.item()
            assert got == pytest.approx(np.polyval(num, s) / np.polyval(den, s), rel=1e-12)


def test_tf2ss_rejects_improper():
    """A numerator of higher degree than the denominator is refused."""
    with pytest.raises(ValueError, match="improper"):
        lti.tf2ss([1.0, 0.0, 0.0], [1.0, 1.0], 1.0)


def test_poly_helpers_match_numpy():
    """poly_mul / poly_add agree with numpy.polymul / polyadd."""
    a, b = [1.0, -2.0, 3.0], [4.0, 0.5]
    np.testing.assert_array_equal(lti.poly_mul(a, b), np.polymul(a, b))
    np.testing.assert_array_equal(lti.poly_add(a, b), np.polyadd(a, b))


def test_rk4_is_the_fourth_order_taylor_step_on_a_linear_system():
    """One RK4 step of dx = -x equals 1 - h + h^2/2 - h^3/6 + h^4/24; substeps compose."""
    h = 0.3
    one = float(lti.rk4(lambda x: -x, ca.DM(1.0), h))
    assert one == pytest.approx(1 - h + h**2 / 2 - h**3 / 6 + h**4 / 24, rel=1e-15)
    two = float(lti.rk4(lambda x: -x, ca.DM(1.0), h, n_sub=2))
    g = h / 2
    assert two == pytest.approx((1 - g + g**2 / 2 - g**3 / 6 + g**4 / 24) ** 2, rel=1e-15)
    assert abs(two - math.exp(-h)) < abs(one - math.exp(-h)) / 10
