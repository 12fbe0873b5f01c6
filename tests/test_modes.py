"""The registry of compensation modes, and the self-scheduling MF step: one build for every load."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from remsa_tune import params as P
from remsa_tune.models import control, modes
from remsa_tune.models.hil import design_coeffs, hil_model
from remsa_tune.models.modes import REGISTRY, mf
from remsa_tune.models.symbols import ParamView
from remsa_tune.resources import data_path
from remsa_tune.twin import L_MIN_BAR

LOADS = (0.0, 250.0, 500.0, 750.0, 1000.0, 1250.0, 1500.0, 333.0, 1111.0)


def _num(x) -> np.ndarray:
    return np.array(ca.evalf(ca.SX(x)), dtype=float)


def _plants():
    hot = P.load_params(data_path("truth_hot.toml"))
    return {
        "nominal": P.nominal(),
        "hot, 40 N friction": hot.replace("test", F_c=40.0),
        "stiff, lagging": P.nominal().replace("test", k_h=3e13, c_h=2e11, tau_drive=2e-4, c_p=900.0),
        # pump leakage (eq 2): 0.01 L/(min*bar), 2.5x the variant truth's
        "hot, 40 N friction, leaking": hot.replace("test", F_c=40.0, C_l=0.01 * L_MIN_BAR),
    }


def _linear_mode(params: P.Params, mode: str):
    """The mode's block theta_ref -> (theta_d, i_ff) as numeric matrices with c_em symbolic, linearised at rest
    with the damping filter at its steady state for that c_em (mf), and the state transition."""
    comp = modes.compensation(mode)
    st = comp.structure
    p = ParamView(ca.DM(params.vector()))
    co = st.layout.unpack(ca.DM(design_coeffs(params, mode))[: st.layout.size])
    x, r, c = ca.SX.sym("x", st.n_mode), ca.SX.sym("r"), ca.SX.sym("c")
    theta_d, i_ff, xn = comp.reference_and_feedforward(x, r, c, co, p)
    y = ca.vertcat(theta_d, i_ff)
    rest = ca.DM.zeros(st.n_mode)
    if mode == "mf":  # the damping filter at its steady state for c
        point = ca.vertcat(rest[: mf.N_REF + mf.N_FF], co["sched"] * (c - co["c0"]), rest[mf.N_REF + mf.N_FF + 1 :])
    else:
        point = rest
    jacs = [
        ca.substitute(ca.substitute(J, r, 0), x, point)
        for J in (ca.jacobian(xn, x), ca.jacobian(xn, r), ca.jacobian(y, x), ca.jacobian(y, r))
    ]
    return ca.Function("lin", [c], jacs), xn, x, c


def _response(mats, f_hz, Ts) -> np.ndarray:
    A, B, C, D = (np.array(m, dtype=float) for m in mats)
    z = np.exp(2j * np.pi * f_hz * Ts)
    return (C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B) + D).ravel()


def test_registry_holds_every_mode_once():
    """Every mode is one registry entry; the error for an unknown one lists them from the registry."""
    assert list(REGISTRY) == ["none", "inverse", "mf", "preview", "preview_lq"]
    assert all(m.name == k and m.structure.mode == k for k, m in REGISTRY.items())
    with pytest.raises(Exception, match="none, inverse, mf, preview, preview_lq"):
        modes.structure("preview2")


@pytest.mark.parametrize("plant", list(_plants()))
def test_gp_denominator_is_affine_in_c_em(plant):
    """What the scheduled step relies on: G_p's numerator is independent of c_em, its denominator affine in it."""
    p = ParamView(ca.DM(_plants()[plant].vector()))
    c = ca.SX.sym("c")
    num = ca.vertcat(*control.gp_tf(p, c)[0])
    for load in LOADS:  # the same numerator at every load (symbolically it still holds c, which cancels)
        np.testing.assert_allclose(_num(ca.substitute(num, c, load)), _num(ca.substitute(num, c, 0.0)), rtol=1e-12)
    d = ca.vertcat(*control.gp_tf(p, c)[1])
    d0, slope = _num(ca.substitute(d, c, 0.0)), _num(ca.substitute(ca.jacobian(d, c), c, 0.0))
    for load in LOADS:
        np.testing.assert_allclose(_num(ca.substitute(d, c, load)), d0 + slope * load, rtol=1e-12, atol=1e-9 * np.abs(d0).max())


@pytest.mark.parametrize("plant", list(_plants()))
def test_friction_feedforward_does_not_depend_on_c_em(plant):
    """H_F = G_thF / G_p: both share G_p's denominator, so H_F is the same at every load."""
    params = _plants()[plant]
    ref = [_num(ca.vertcat(*part)) for part in control.friction_ff_tf(ParamView(ca.DM(params.replace("x", gp_cem=0.0).vector())))]
    for load in (750.0, 1500.0):
        got = [_num(ca.vertcat(*part)) for part in control.friction_ff_tf(ParamView(ca.DM(params.replace("x", gp_cem=load).vector())))]
        for a, b in zip(ref, got):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(a).max())


@pytest.mark.parametrize("plant", list(_plants()))
def test_scheduled_mf_is_gd_over_gp_at_every_load(plant):
    """One scheduled design, built at c_em = 0: theta_d/theta_ref = G_d and i_ff/theta_ref = G_d/G_p(c_em)
    [A/rad] at every load, including loads between the grid points: the damping the step predicts and cancels
    as a piston force is exactly the per-load design (F_c = 0 here: the friction path is nonlinear)."""
    params = _plants()[plant].replace("test", gp_scheduled=1.0, gp_cem=0.0, F_c=0.0)
    fn, *_ = _linear_mode(params, "mf")
    p = ParamView(ca.DM(params.vector()))
    Ts = params.controller.Ts

    def per_load(load):
        return _linear_mode(params.replace("per load", gp_scheduled=0.0, gp_cem=load), "mf")[0](load)

    gd_num, gd_den = (_num(ca.vertcat(*c)).ravel() for c in control.gd_tf(p))
    for load in LOADS:
        gp_num, gp_den = (_num(ca.vertcat(*c)).ravel() for c in control.gp_tf(p, load))
        mats = fn(load)
        for f in (0.5, 5.0, 20.0):
            s = 2j * np.pi * f
            gd = np.polyval(gd_num, s) / np.polyval(gd_den, s)
            gp = np.polyval(gp_num, s) / np.polyval(gp_den, s)
            theta_d, i_ff = _response(mats, f, Ts)
            assert theta_d == pytest.approx(gd, rel=1e-3)  # Tustin's warping at 20 Hz: 1e-3
            assert i_ff == pytest.approx(gd / gp, rel=1e-3)
            np.testing.assert_allclose(i_ff, _response(per_load(load), f, Ts)[1], rtol=1e-6)  # the per-load design, to rounding


@pytest.mark.parametrize("c_em", [0.0, 1500.0])
def test_gp_at_dc_carries_the_leakage(c_em):
    """The DC behaviour with leakage, from the physics: at a held current i the piston settles at the
    speed of eqs (1)-(3) in steady state, where the pump must also deliver the leak C_l p_h,

        v_p / i = K_in / (c_theta A_p / D_p + c_theta C_l c / (D_p A_p (1 + c_h C_l)) + D_p c / A_p),

    c = c_p + c_eq + c_em, and G_p (the linearised bench, eq 15) has exactly that speed per ampere
    at DC: lim s G_p(s) = v_p / (l_r i). A damped REmSA needs pressure, the pressure leaks: less
    speed per ampere than without the leak."""
    base = P.load_params(data_path("truth_hot.toml")).replace("test", F_c=0.0, gp_cem=c_em)

    def dc_speed(params):  # lim s->0 of s G_p(s) [rad/(s*A)]: den has its root at 0 (the piston's position)
        num, den = (_num(ca.vertcat(*x)).ravel() for x in control.gp_tf(ParamView(ca.DM(params.vector()))))
        assert den[-1] == pytest.approx(0.0, abs=1e-12 * np.abs(den).max())
        return num[-1] / den[-2]

    def physics(params):
        b, r = params.bench, params.remsa
        c, C = b.c_p + r.c_eq + c_em, b.C_l
        return b.K_in / (b.c_theta * b.A_p / b.D_p + b.c_theta * C * c / (b.D_p * b.A_p * (1 + b.c_h * C)) + b.D_p * c / b.A_p) / r.l_r

    leak = base.replace("test", C_l=0.01 * L_MIN_BAR)
    assert dc_speed(base) == pytest.approx(physics(base), rel=1e-9)
    assert dc_speed(leak) == pytest.approx(physics(leak), rel=1e-9)
    if c_em > 0:
        assert dc_speed(leak) < 0.99 * dc_speed(base)


def test_unscheduled_mf_holds_gp_at_gp_cem():
    """gp_scheduled = 0 (the paper's): the feed-forward is G_d/G_p(gp_cem) whatever c_em the tick receives."""
    params = P.nominal().replace("test", gp_cem=600.0)
    fn, *_ = _linear_mode(params, "mf")
    ref = _response(fn(600.0), 5.0, params.controller.Ts)
    for load in (0.0, 1500.0):
        np.testing.assert_allclose(_response(fn(load), 5.0, params.controller.Ts), ref, rtol=1e-12)


def test_the_scheduled_filters_do_not_depend_on_c_em():
    """Why the scheduled step is stable whatever c_em does: its filters (G_d, G_d/G_p(c0), H_F and the damping
    filter) keep their poles at every load; c_em only sets the gains of the force it feeds to H_F. The
    transition matrix is block lower triangular at every load, with the same stable diagonal blocks."""
    params = P.nominal().replace("test", gp_scheduled=1.0, F_c=40.0)
    fn, *_ = _linear_mode(params, "mf")
    edges = np.cumsum([0, mf.N_REF, mf.N_FF, 1, 1, mf.N_FORCE])
    A0 = np.array(fn(0.0)[0], dtype=float)
    assert max(abs(np.linalg.eigvals(A0))) < 1
    for load in LOADS[1:]:
        A = np.array(fn(load)[0], dtype=float)
        for a, b in zip(edges[:-1], edges[1:]):
            np.testing.assert_array_equal(A[a:b, a:b], A0[a:b, a:b])  # the filters themselves: the same
            assert not A[a:b, b:].any()  # nothing feeds back from a later block
    assert not np.allclose(np.array(fn(1500.0)[0]), A0)  # c_em does set the force path's gains


@pytest.mark.parametrize("C_l", [0.0, 0.01 * L_MIN_BAR])
def test_scheduled_step_equals_the_per_load_design_in_closed_loop(C_l):
    """The whole HiL loop: a scheduled build at c_em gives the per-load design's trajectory at every load,
    with and without the pump's leakage (eq 2) in the model."""
    from remsa_tune.sim.simulate import Scenario, simulate

    model = P.nominal().replace("test", C_l=C_l)
    sched = model.replace("test", gp_scheduled=1.0, gp_cem=0.0)
    for load in (500.0, 1500.0):
        sc = Scenario(c_em_N_s_m=load, duration_s=1.0, sensor_noise_deg=0.0, sensor_noise_N=0.0)
        a = simulate(sched, sc)
        b = simulate(model.replace("per load", gp_cem=load), sc)
        # the one build starts its damping filter at c_em = 0: 2 ms of start-up, then the same loop
        late = a.time_s > 0.5
        np.testing.assert_allclose(
            a.signals["i_cmd_A"][late], b.signals["i_cmd_A"][late], rtol=0, atol=0.01 * np.abs(b.signals["i_cmd_A"]).max()
        )
        assert a.metrics["fit_ratio_pct"] == pytest.approx(b.metrics["fit_ratio_pct"], abs=0.05)


def test_mode_sizes_come_from_the_registry():
    for name, comp in REGISTRY.items():
        m = hil_model(name)
        assert m.n_coeffs == modes.n_coeffs(comp.structure)
        assert len(design_coeffs(P.nominal(), name)) == m.n_coeffs


def test_the_lists_outside_the_model_name_the_registry():
    """The CLI's --compensation choices and the tuning's fixed-load modes follow the registry."""
    from remsa_tune import cli, tuning

    assert set(cli.COMPENSATIONS) == set(REGISTRY)
    assert {n for n, m in REGISTRY.items() if not m.scheduled} == set(tuning.FIXED_LOAD_MODES)
