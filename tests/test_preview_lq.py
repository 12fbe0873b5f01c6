"""Mode "preview_lq" (issue 16): the LQ preview law on an internal bench model, with a current
budget, beside mode preview's lead; and mode preview's own budget."""

from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest
from test_preview import assert_mf_within_the_budget

from remsa_tune import metrics
from remsa_tune import params as P
from remsa_tune.models.hil import RT_OUTPUTS, hil_model
from remsa_tune.models.lti import dare
from remsa_tune.models.modes import REGISTRY, preview, preview_lq
from remsa_tune.models.symbols import ParamView
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning

from conftest import assert_preview_build_is_the_casadi_step

H = REGISTRY["preview_lq"].n_preview
N_MF = REGISTRY["mf"].structure.n_mode
QUIET = dict(sensor_noise_deg=0.0, sensor_noise_N=0.0)


def _params(rho: float = 1e-10, **kw) -> P.Params:
    return P.nominal().replace("preview_lq test", preview_lq_rho=rho, **kw)


def _bench(p: P.Params):
    pv = ParamView(ca.DM(p.vector()))
    return [np.array(ca.evalf(m)) for m in preview_lq.discrete_bench(pv, pv.gp_cem)]


@pytest.mark.parametrize("rho", [1e-6, 1e-10, 1e-12])
def test_the_riccati_solution_is_python_controls_dlqr_on_the_one_bench_step(rho):
    """lti.dare (structured doubling, a CasADi expression) gives python-control's dlqr gain on the
    bench step of models.hil linearised at rest, and the closed loop is stable."""
    p = _params(rho)
    A, B, Cy = _bench(p)
    K_ref, _, E = control.dlqr(A, B, Cy.T @ Cy, np.array([[rho]]))
    K, _ = preview_lq.lq_preview_gains(ca.DM(A), ca.DM(B), ca.DM(Cy), rho, preview_lq.N_REFS)
    np.testing.assert_allclose(np.array(ca.evalf(K)), K_ref, rtol=1e-6)
    assert np.max(np.abs(E)) < 1
    co = REGISTRY["preview_lq"].structure.layout.unpack(ca.DM(hil_model("preview_lq").design(p.vector())))
    np.testing.assert_allclose(np.array(co["K"]), K_ref, rtol=1e-6)  # the step's design is the same law


def test_dare_is_the_riccati_solution_on_a_random_system():
    rng = np.random.default_rng(5)
    A = 0.4 * rng.standard_normal((4, 4)) + 0.8 * np.eye(4)  # possibly unstable: the law must stabilise it
    B, Q, R = rng.standard_normal((4, 1)), np.diag([1.0, 0, 0.5, 0]), np.array([[0.1]])
    _, S, _ = control.dlqr(A, B, Q, R)
    np.testing.assert_allclose(np.array(ca.evalf(dare(ca.DM(A), ca.DM(B), ca.DM(Q), ca.DM(R)))), S, rtol=1e-9, atol=1e-12)


def test_with_zero_horizon_the_preview_law_is_the_causal_lq_servo():
    """With no samples ahead (n_refs = 1, the reference held) the feed-forward gain is the causal LQ
    servo gain (R + B'PB)^-1 B'(I - A_c')^-1 C'q, which tracks a constant reference with no offset
    (the bench integrates current to position); with any horizon the gains sum to it, so a
    constant reference gets the same command whatever the horizon."""
    rho = 1e-10
    A, B, Cy = _bench(_params(rho))
    K, _, _ = control.dlqr(A, B, Cy.T @ Cy, np.array([[rho]]))
    _, S, _ = control.dlqr(A, B, Cy.T @ Cy, np.array([[rho]]))
    Ac = A - B @ K
    servo = ((B.T @ np.linalg.solve(np.eye(len(A)) - Ac.T, Cy.T)) / (rho + B.T @ S @ B)).item()
    _, kf0 = preview_lq.lq_preview_gains(ca.DM(A), ca.DM(B), ca.DM(Cy), rho, 1)
    assert float(ca.evalf(kf0)) == pytest.approx(float(servo), rel=1e-6)
    dc = (Cy @ np.linalg.solve(np.eye(len(A)) - Ac, B)).item() * servo  # y/r at DC in closed loop
    assert dc == pytest.approx(1.0, abs=1e-6)
    for n in (2, 5, preview_lq.N_REFS):
        _, kf = preview_lq.lq_preview_gains(ca.DM(A), ca.DM(B), ca.DM(Cy), rho, n)
        kf = np.array(ca.evalf(kf)).ravel()
        assert kf[0] == 0 and kf.sum() == pytest.approx(float(servo), rel=1e-6)


def test_preview_lq_step_with_the_flag_down_is_the_mf_step():
    """rt_step of mode preview_lq equals MF's to rounding when the preview is not valid (its fade at
    0), MF's feed-forward within the budget or beyond it (the budget comes with the preview)."""
    beyond = []
    lq, mf = hil_model("preview_lq"), hil_model("mf")
    assert lq.n_road == H + 2 and lq.rt_step.name_in(2) == "road_preview"
    p = _params()
    theta = np.array(p.vector())
    co_lq, co_mf = np.array(lq.design(theta)).ravel(), np.array(mf.design(theta)).ravel()
    rng = np.random.default_rng(4)
    n_lq = preview_lq.N_LQ  # the LQ path's states (internal model, friction, H_F, fade) after MF's
    at = 5 + N_MF
    for i in range(20):
        x = rng.standard_normal(mf.nx_rt) * (1e-3 if i % 2 else 1e-7)  # MF's feed-forward beyond the budget, or within
        lq_states = np.r_[rng.standard_normal(n_lq - 1) * 1e-3, 0.0]  # the fade at 0: the preview is out
        x_lq = np.r_[x[:at], lq_states, x[at:], rng.standard_normal(5) * 1e-3, rng.uniform(0, 1500, 2)]
        meas = [rng.uniform(-0.01, 0.01), rng.uniform(-500, 500)]
        w = rng.standard_normal(H + 2)
        w[-1] = 0.0
        scen = [rng.uniform(0, 1500), 0.1, 0.5]
        a = [np.array(v).ravel() for v in lq.rt_step(x_lq, meas, w, scen, theta, co_lq)]
        b = [np.array(v).ravel() for v in mf.rt_step(x, meas, w[0], scen, theta, co_mf)]
        a[0] = np.r_[a[0][:at], a[0][at + n_lq : mf.nx_rt + n_lq]]  # less the LQ path's and the predictor's states
        assert not assert_mf_within_the_budget(a, b, np.inf)
        beyond.append(abs(b[2][RT_OUTPUTS.index("i_ff_A")]) > preview_lq.FF_BUDGET_A)
    assert any(beyond) and not all(beyond)  # both cases were seen


def _run(mode: str, p: P.Params, c_em: float, duration_s: float = 1.0):
    t = Tuning.from_params(p, mode, scheduled=True)
    return simulate(p, Scenario(c_em_N_s_m=c_em, duration_s=duration_s, seed=0, **QUIET), tuning=t)


def test_the_internal_model_follows_the_reference_and_the_feedforward_keeps_its_budget():
    """On the design model with seal friction (40 N), the LQ law makes its internal bench follow the
    stroke reference (theta_d against theta_ref, g >= 98 %), the bench follows it, and after the
    fade-in the feed-forward stays within FF_BUDGET_A."""
    p = _params(F_c=40.0, v_c=0.002)
    for c_em in (0.0, 1500.0):
        s = _run("preview_lq", p, c_em).signals
        assert metrics.fit_ratio_pct(s["theta_ref_rad"], s["theta_d_rad"]) >= 98.0, c_em
        assert metrics.fit_ratio_pct(s["theta_ref_rad"], s["theta_l_rad"]) >= 90.0, c_em
        k0 = int(preview.FADE_S / p.controller.Ts) + 1
        assert np.max(np.abs(s["i_ff_A"][k0:])) <= preview_lq.FF_BUDGET_A + 1e-9, c_em


def test_mode_preview_clips_its_feedforward_to_the_budget_where_mf_does_not():
    """A class C road (the paper's is A): MF's feed-forward exceeds the budget; mode preview's, with
    a 2 ms lead and MF otherwise, stays within it after the fade-in."""
    p = P.nominal().replace("a rough road", preview_lead_s=0.002)
    t_mf, t_pv = Tuning.from_params(p, "mf", scheduled=True), Tuning.from_params(p, "preview", scheduled=True)
    sc = Scenario(c_em_N_s_m=1500.0, duration_s=1.0, seed=0, road_class="C", **QUIET)
    mf_ff = simulate(p, sc, tuning=t_mf).signals["i_ff_A"]
    pv_ff = simulate(p, sc, tuning=t_pv).signals["i_ff_A"]
    k0 = int(preview.FADE_S / p.controller.Ts) + 1
    assert np.max(np.abs(mf_ff[k0:])) > preview.FF_BUDGET_A  # the case tests the clip
    assert np.max(np.abs(pv_ff[k0:])) <= preview.FF_BUDGET_A + 1e-9


def test_the_four_way_table_has_the_bound_above_every_tuning_at_every_load(tmp_path):
    """optimise --compensation preview's report table: at every load the bound (full preview, on the
    preview's stretch) is at least the preview's g there; the paper's and MF's g are beside it; the
    section is appended to the report, the report's own text kept."""
    from remsa_tune.optimise.preview_lead import append_four_way, four_way

    p = P.nominal().replace("four-way", preview_lead_s=0.0015)
    mf = Tuning.from_params(p, "mf", scheduled=True)
    pv = Tuning.from_params(p, "preview", scheduled=True)
    rows = four_way(p, mf, pv, (0.0, 1500.0), start_s=0.3, horizon_s=0.1)
    assert [r["c_em_N_s_m"] for r in rows] == [0.0, 1500.0]
    for r in rows:
        assert r["bound_converged"] and r["bound_g_pct"] >= r["preview_g_pct"] - 1e-6
        assert all(np.isfinite(r[f"{k}_g_pct"]) for k in ("mf", "preview", "paper"))
    md = tmp_path / "report.md"
    md.write_text("# report\n\nkept\n")
    append_four_way(md, rows)
    text = md.read_text()
    assert text.startswith("# report\n\nkept\n") and "| bound | causal MF | preview | paper |" in text
    assert text.count("\n| 0 |") == 1 and text.count("\n| 1.5 |") == 1


@pytest.mark.parametrize("mode", ["preview", "preview_lq"])
def test_simulate_with_a_preview_tuning_on_a_road_file(tmp_path, capsys, monkeypatch, mode):
    """`remsa-tune simulate --tuning preview.json --road FILE --json` with either preview form: g, RMS and
    the commanded peak of the road file's run, the peak within the feed-forward budget plus the PID's."""
    import json

    from remsa_tune.cli import main
    from remsa_tune.resources import data_path

    monkeypatch.chdir(tmp_path)  # its history file goes to remsa-out/ here
    tuning = tmp_path / "preview.json"
    Tuning.from_params(P.nominal().replace("road", preview_lead_s=0.0015), mode, scheduled=True).write(tuning)
    road = str(data_path("road_pothole_10mm.csv"))
    code = main(["simulate", "--tuning", str(tuning), "--road", road, "--cem", "1500", "--duration", "1", "--json"])
    assert code == 0
    m = json.loads(capsys.readouterr().out)
    assert m["settings"]["compensation"] == mode and m["preview_lost_at_s"] is None
    assert 90.0 < m["fit_ratio_pct"] <= 100.0
    assert 0 < m["rms_current_A"] < m["peak_current_demand_A"] <= preview.FF_BUDGET_A + 3.0


def test_generated_preview_lq_step_equals_the_casadi_step(tmp_path):
    """A preview_lq build: its C holds the design with the doubling step emitted once (a call node),
    it carries the design's coefficients for its theta, and RtStep over random inputs (preview valid
    and not) equals rt_tick('preview_lq') to 1e-9."""
    from remsa_tune.codegen.binding import RtStep
    from remsa_tune.codegen.build import generate

    p = _params()
    b = generate(Tuning.from_params(p, "preview_lq", scheduled=True), p, tmp_path / "build", force=True)
    assert b.manifest["n_preview"] == H and b.manifest["design_function"] == "design_preview_lq"
    assert "sda_step_5" in (b.folder / "rt_tick_preview_lq.c").read_text()  # the doubling step, once, called
    rt = RtStep.from_build(b.folder)
    np.testing.assert_allclose(rt.coeffs[:], np.array(hil_model("preview_lq").design(rt.theta[:])).ravel(), rtol=1e-12)
    assert_preview_build_is_the_casadi_step(rt, "preview_lq", H, seed=6)
