"""Mode preview's disturbance observer (models.observer): the steady-state Kalman filter's gain, the
step with the observer off (the step of before), its estimate of a seal friction the model does not
have, the loop's stability and delay margin with it on, and the generated C against the CasADi step."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from remsa_tune import params as P
from remsa_tune.analysis import hil_poles, unstable_poles
from remsa_tune.codegen.binding import RtStep
from remsa_tune.codegen.build import generate
from remsa_tune.margins import margins
from remsa_tune.models import bench, observer
from remsa_tune.models.hil import HilModel, bench_measurements, design_coeffs, hil_model
from remsa_tune.models.modes import REGISTRY
from remsa_tune.models.symbols import ParamView
from remsa_tune.road_file import road_sequence
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning

from conftest import assert_preview_build_is_the_casadi_step

H = REGISTRY["preview"].n_preview


def _params(**kw) -> P.Params:
    return P.nominal().replace("observer test", preview_lead_s=0.002, **kw)


def test_the_gain_is_python_controls_kalman_filter_and_its_error_dynamics_are_stable():
    """M = P C' (C P C' + R)^-1 with dlqe's P, so A M is dlqe's predictor gain L; eig(A - L C) inside the
    unit circle; R from [sensors] (std^2 + lsb^2/12)."""
    import control as ct

    p = _params(dist_observer=1.0, dist_observer_noise_N_sqrt_s=300.0)
    A, B, C = (np.array(m) for m in observer.discrete_model()(p.vector()))
    S = np.array(observer.STATE_SCALE)
    M = observer.kalman_gain(p) / S[:, None]
    G = np.column_stack([B[:, 0], np.eye(observer.NX)[:, -1]])
    QN = np.diag([observer.CURRENT_NOISE_A**2, (300.0 * np.sqrt(p.controller.Ts) / S[-1]) ** 2])
    RN = observer.measurement_noise(p.sensors)
    assert RN[1, 1] == pytest.approx(p.sensors.force_noise_N**2 + p.sensors.force_lsb_N**2 / 12)
    assert RN[0, 0] == pytest.approx(np.deg2rad(p.sensors.angle_std_deg) ** 2)
    L, _, E = ct.dlqe(A, G, C, QN, RN)
    np.testing.assert_allclose(A @ M, L, rtol=1e-6, atol=1e-9 * np.abs(L).max())
    assert np.abs(np.linalg.eigvals(A - L @ C)).max() < 1
    assert np.abs(E).max() < 1
    noisy = dataclasses.replace(p, sensors=dataclasses.replace(p.sensors, force_noise_N=20.0))
    assert abs(observer.kalman_gain(noisy)[-1, 1]) < abs(observer.kalman_gain(p)[-1, 1])  # a noisier load cell: trusted less


def test_with_the_observer_off_the_step_is_the_step_without_one(monkeypatch):
    """dist_observer = 0: x_rt_next (less the observer's states), i_in and y equal, exactly, those of the
    same mode with no observer, whatever the observer's state; with 1 they differ."""
    no_obs = dataclasses.replace(REGISTRY["preview"], name="preview_no_observer", observer=False)
    no_obs = dataclasses.replace(no_obs, structure=dataclasses.replace(no_obs.structure, mode="preview_no_observer"))
    monkeypatch.setitem(REGISTRY, "preview_no_observer", no_obs)
    ref = HilModel("preview_no_observer")
    m = hil_model("preview")
    assert m.nx_rt == ref.nx_rt + observer.NX
    rng = np.random.default_rng(3)
    for on in (0.0, 1.0):
        p = _params(dist_observer=on, F_c=30.0)
        th, co = np.array(p.vector()), design_coeffs(p, "preview")
        same = True
        for _ in range(20):
            x = rng.standard_normal(m.nx_rt) * 1e-3
            x[-1] = rng.uniform(-50, 50)  # the observer's disturbance estimate
            meas = [rng.uniform(-3e-3, 3e-3), rng.uniform(-500, 500)]
            w = list(rng.standard_normal(H + 2))
            w[-1] = 1.0
            scen = [rng.uniform(0, 1500), 0.1, 0.5]
            a = m.rt_step(x, meas, w, scen, th, co)
            b = ref.rt_step(x[: ref.nx_rt], meas, w, scen, th, co)
            same &= bool(np.array_equal(np.array(a[0])[: ref.nx_rt], np.array(b[0])) and float(a[1]) == float(b[1]))
            same &= bool(np.array_equal(np.array(a[2]), np.array(b[2])))
        assert same == (on == 0.0)


def _closed_loop(model: P.Params, plant: P.Params, c_em: float, duration_s: float, seed: int = 0):
    """The preview step (its theta: ``model``) on a bench of ``plant`` (models.bench: the plant's seal
    friction), on the seeded ISO road; returns (d estimate [N], piston speed [m/s], plant friction [N]) per tick."""
    m = hil_model("preview")
    th_m, co = np.array(model.vector()), design_coeffs(model, "preview")
    pp = ParamView(ca.DM(plant.vector()))
    xb, xr = ca.SX.sym("xb", bench.NX), ca.SX.sym("xr", m.nx_rt)
    w, c = ca.SX.sym("w", H + 2), ca.SX.sym("c")
    sc = Scenario(compensation="preview", c_em_N_s_m=c_em, duration_s=duration_s, seed=seed, sensor_noise_deg=0, sensor_noise_N=0)
    n = int(round(duration_s / model.controller.Ts))
    W, b, om, _ = road_sequence(sc.validate(), plant, n, H)
    meas = ca.vertcat(*bench_measurements(xb, c, pp))
    xr_next, i_in, _ = m.rt_step(xr, meas, w, ca.vertcat(c, b, om), th_m, co)
    xb_next = bench.bench_step(xb, i_in, c, pp)
    f_fric = plant.bench.F_c * ca.tanh(xb[3] / plant.bench.v_c)
    step = ca.Function("loop", [ca.vertcat(xb, xr), ca.vertcat(w, c)], [ca.vertcat(xb_next, xr_next), ca.vertcat(xr[-1], xb[3], f_fric)])
    X, Y = step.mapaccum(n)(np.zeros(bench.NX + m.nx_rt), np.column_stack([W, np.full(n, c_em)]).T)
    return np.array(Y)


@pytest.mark.parametrize("c_em", [0.0, 1500.0])
def test_on_a_bench_with_seal_friction_the_model_lacks_the_estimate_is_that_friction(c_em):
    """Design model without friction, bench with 40 N: once the piston slides (|v| > 10 v_c, past the
    first 0.2 s), the observer's d is the bench's -F_c sign(v) within 25 %; its sign is right at every
    such tick. With the bench's friction in the model too, d stays within 10 N (nothing left to estimate)."""
    plant = _params(F_c=40.0)
    model = _params(F_c=0.0, dist_observer=1.0, dist_observer_noise_N_sqrt_s=300.0)
    d, v, f = _closed_loop(model, plant, c_em, 1.0)
    sliding = (np.abs(v) > 10 * plant.bench.v_c) & (np.arange(d.size) * plant.controller.Ts > 0.2)
    assert sliding.sum() > 200  # enough sliding ticks to judge by
    assert np.all(np.sign(d[sliding]) == -np.sign(v[sliding]))
    assert np.median(np.abs(d[sliding] + f[sliding])) < 0.25 * plant.bench.F_c
    d_known, _, _ = _closed_loop(plant.replace("known friction", dist_observer=1.0, dist_observer_noise_N_sqrt_s=300.0), plant, c_em, 1.0)
    assert np.abs(d_known[sliding]).max() < 10.0


@pytest.mark.parametrize(("c_em", "noise"), [(0.0, None), (1500.0, None), (0.0, 300.0), (1500.0, 300.0)])
def test_with_the_observer_on_the_loop_is_stable_with_a_millisecond_of_delay_margin(c_em, noise):
    """The gate's checks (gate.check): no unstable pole of the linearised loop, delay margin >= 1 ms, at
    the default process noise and ten times it."""
    p = _params(dist_observer=1.0, **({} if noise is None else {"dist_observer_noise_N_sqrt_s": noise}))
    assert not unstable_poles(hil_poles(p, "preview", c_em, model=p))
    assert margins(p, p, "preview", c_em).delay_margin_s >= 1e-3


def test_generated_step_with_the_observer_equals_the_casadi_step(tmp_path):
    """RtStep of a build with the observer on, over random inputs, equals rt_tick('preview'); the
    manifest's coefficients carry the Kalman gain of the tuning's [sensors]."""
    p = _params(dist_observer=1.0, dist_observer_noise_N_sqrt_s=300.0)
    tuning = Tuning.from_params(p, "preview", scheduled=True)
    b = generate(tuning, p, tmp_path / "build", force=True)
    rt = RtStep.from_build(b.folder)
    np.testing.assert_allclose(rt.coeffs[:], design_coeffs(tuning.model_params(p), "preview"), rtol=1e-15)
    without_gain = np.array(hil_model("preview").design(tuning.model_params(p).vector())).ravel()  # obs_L left 0
    assert np.count_nonzero(rt.coeffs[:] != without_gain) == observer.NX * observer.NY
    assert_preview_build_is_the_casadi_step(rt, "preview", H, seed=5, relative=True)  # the observer's states are in Pa


def test_a_tuning_made_with_the_observer_keeps_it_on_a_plant_whose_file_has_it_off():
    """The switch and the process noise are the tuning's (its carried model, under its digest), like
    friction_ff_form: a plant file without them (a twin's truth, an identified bench: dist_observer 0)
    neither turns the observer off nor changes its gain; a tuning made before they existed keeps 0."""
    p = _params(dist_observer=1.0, dist_observer_noise_N_sqrt_s=300.0)
    tuning = Tuning.from_params(p, "preview", scheduled=True)
    plant = P.nominal().replace("another plant", k_h=1.1 * P.nominal().bench.k_h)
    assert plant.compensation.dist_observer == 0.0
    model = tuning.model_params(plant)
    assert (model.compensation.dist_observer, model.compensation.dist_observer_noise_N_sqrt_s) == (1.0, 300.0)
    assert tuning.plant(plant).compensation.dist_observer == 1.0
    gain = observer.fill_gain(np.zeros_like(design_coeffs(model, "preview")), model, hil_model("preview").structure.layout)
    assert np.count_nonzero(design_coeffs(model, "preview") * (gain != 0)) == observer.NX * observer.NY
    old = dataclasses.replace(tuning, carried={**tuning.carried, "compensation": {"gp_cem": p.compensation.gp_cem}})
    assert old.model_params(plant.replace("on", dist_observer=1.0)).compensation.dist_observer == 0.0


def test_the_observers_prediction_is_the_one_bench_step_with_its_force():
    """predict runs models.bench's bench_step (the drive lag, RK4, its n_sub) with d on the piston: with
    d = 0 it is the bench the simulation steps, exactly; with d the step of bench_rhs's f_ext = d."""
    p = _params(dist_observer=1.0, F_c=30.0)
    pv = ParamView(ca.DM(p.vector()))
    co = {"obs_on": 1.0}
    rng = np.random.default_rng(7)
    for d in (0.0, 80.0, -40.0):
        xb = rng.standard_normal(bench.NX) * np.array([1e-3, 1.0, 1e5, 0.05, 5.0])
        i_in, c_em = rng.uniform(-30, 30), rng.uniform(0, 1500)
        got = np.array(ca.evalf(observer.predict(ca.DM([*xb, d]), i_in, c_em, co, pv))).ravel()
        want = np.array(ca.evalf(bench.bench_step(ca.DM(xb), i_in, c_em, pv, f_ext=d))).ravel()
        np.testing.assert_array_equal(got, [*want, d])
        if d == 0.0:
            np.testing.assert_array_equal(want, np.array(ca.evalf(bench.bench_step(ca.DM(xb), i_in, c_em, pv))).ravel())
