"""MF's two forms of the seal-friction feed-forward (compensation.friction_ff_form): the smoothing
scheduled on the desired acceleration bounds the force's rate at a reversal, the form travels with
the tuning under its digest, and the generated C step computes it as the CasADi step does."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest

from remsa_tune import params as P
from remsa_tune.codegen.binding import RtStep
from remsa_tune.codegen.build import generate, rt_tick
from remsa_tune.models import control
from remsa_tune.models.hil import design_coeffs
from remsa_tune.models.modes import mf
from remsa_tune.tuning import Tuning, load_tuning

from conftest import assert_one_line_error, run_cli

F_C = 40.0


def _params(form: float) -> P.Params:
    return P.nominal().replace("friction ff test", F_c=F_C, friction_ff_form=form)


@functools.cache
def _smoothing_fn() -> ca.Function:
    """(v, a) -> form 1's force and envelope, the envelope settled at T_r |a| (a_d = D_a theta_ref, theta_ref = 1)."""
    co = mf.LAYOUT.unpack(ca.DM(design_coeffs(_params(1.0), "mf"))[: mf.LAYOUT.size])
    v, a = ca.SX.sym("v"), ca.SX.sym("a")
    co = {**co, "Cap": ca.DM.zeros(1, mf.N_REF), "Dap": a}
    f, env = mf.ModelFollowing.friction_smoothed(mf.FRICTION_REVERSAL_S * ca.fabs(a), ca.DM.zeros(mf.N_REF), 1.0, v, 0.0, co)
    return ca.Function("smoothed", [v, a], [f, env])


def _smoothed(v, a):
    f, env = _smoothing_fn()(np.atleast_1d(v)[None, :], np.broadcast_to(a, np.shape(np.atleast_1d(v)))[None, :])
    return np.array(f).ravel(), np.array(env).ravel()


@pytest.mark.parametrize("a", [0.2, 2.0, 20.0, 200.0])
def test_the_smoothed_friction_turns_at_most_at_F_c_over_T_r_through_a_reversal(a):
    """Through a reversal v = a t the force rises at F_c a / w <= F_c / T_r whatever a, and is odd in t:
    centred on the reversal (the slew-limited estimate lags it)."""
    Ts = 1e-5
    t = np.arange(-0.05, 0.05 + Ts / 2, Ts)
    f = _smoothed(a * t, a)[0]
    rate = np.abs(np.diff(f)) / Ts
    assert rate.max() <= F_C / mf.FRICTION_REVERSAL_S * (1 + 1e-6)
    np.testing.assert_allclose(f, -f[::-1], atol=1e-9)
    assert _smoothed(a * 0.05, a)[1][0] == pytest.approx(mf.FRICTION_REVERSAL_S * a)  # the envelope holds at T_r |a|
    if a >= 20.0:  # a fast reversal: the bound is what limits the rate
        assert rate.max() == pytest.approx(F_C / np.hypot(control.FRICTION_FF_VC_FACTOR[0] * 0.002 / a, mf.FRICTION_REVERSAL_S), rel=1e-3)


def test_a_slow_reversal_keeps_the_models_own_smoothing():
    """At a -> 0 the width is k v_c: the force is F_c tanh(v / (k v_c)), as the slew-limited form's target."""
    k = control.FRICTION_FF_VC_FACTOR[0]
    v = np.array([-0.02, -0.004, 0.001, 0.01])
    np.testing.assert_allclose(_smoothed(v, 1e-9)[0], F_C * np.tanh(v / (k * 0.002)), rtol=1e-9)


def test_the_form_travels_with_the_tuning_under_its_digest(tmp_path):
    t0 = Tuning.from_params(_params(0.0), "mf", scheduled=True)
    t1 = Tuning.from_params(_params(1.0), "mf", scheduled=True)
    assert t0.friction_ff_form == 0.0 and t1.friction_ff_form == 1.0
    assert t0.digest() != t1.digest()
    back = load_tuning(t1.write(tmp_path / "tuning.json"))
    assert back.digest() == t1.digest() and back.friction_ff_form == 1.0
    # a plant that says form 0 (a twin's truth, --plant-differs) does not change the tuning's form
    model = back.model_params(_params(0.0))
    assert model.compensation.friction_ff_form == 1.0
    co = mf.LAYOUT.unpack(ca.DM(design_coeffs(model, "mf"))[: mf.LAYOUT.size])
    assert float(co["fr_form"]) == 1.0


def test_the_generated_step_computes_the_smoothed_friction_as_the_casadi_step(tmp_path):
    """One build with form 1: RtStep over random inputs equals rt_tick('mf') to 1e-9, and its feed-forward
    is not the slew-limited build's on the same inputs."""
    builds = {
        form: generate(Tuning.from_params(_params(form), "mf", scheduled=True), _params(form), tmp_path / f"b{form:g}")
        for form in (0.0, 1.0)
    }
    assert builds[1.0].manifest["n_coeffs"] == builds[0.0].manifest["n_coeffs"]
    fn = rt_tick("mf")
    steps = {form: RtStep.from_build(b.folder) for form, b in builds.items()}
    for rt in steps.values():
        rt.set_scenario(700.0, 0.1, 0.5)
    rt = steps[1.0]
    rng = np.random.default_rng(3)
    differs = 0.0
    for _ in range(400):
        x = list(rt.x[:])
        meas = [rng.uniform(-3e-3, 3e-3), rng.uniform(-800, 800), 30e5, 30e5]
        w = float(rng.standard_normal() * 0.3)
        i = rt.step(*meas, w)
        i0 = steps[0.0].step(*meas, w)
        xn, i_ref, _, _ = fn(x, meas, w, [700.0, 0.1, 0.5], rt.theta[:], rt.coeffs[:], rt.limits[:])
        assert abs(float(i_ref) - i) <= 1e-9
        np.testing.assert_allclose(np.array(xn).ravel(), rt.x[:], atol=1e-9, rtol=0)
        differs = max(differs, abs(i - i0))
    assert differs > 1.0  # [A]: the two forms are two feed-forwards


def test_a_form_that_is_not_0_or_1_is_refused_in_one_line(capsys):
    code, out, err = run_cli(capsys, "simulate", "--duration", "0.1", "--set", "friction_ff_form=2")
    assert_one_line_error(code, err, "friction_ff_form = 2")
    assert out == ""
