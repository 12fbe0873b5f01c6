"""Mode "preview" (issue 16): MF fed with the stroke reference predicted from the road samples
ahead; road profiles from files; the fallback to causal MF when the preview is lost."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pandas as pd
import pytest

from remsa_tune import params as P
from remsa_tune.cli import main
from remsa_tune.codegen.binding import RtStep
from remsa_tune.codegen.build import generate
from remsa_tune.models.hil import RT_OUTPUTS, design_coeffs, hil_model
from remsa_tune.models.modes import REGISTRY
from remsa_tune.models.modes.preview import FF_BUDGET_A
from remsa_tune.resources import data_path
from remsa_tune.rig.workflow import run_rig
from remsa_tune.road_file import load_profile, road_sequence
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning

from conftest import assert_one_line_error, assert_preview_build_is_the_casadi_step, run_cli

H = REGISTRY["preview"].n_preview
A_AT = 5 + REGISTRY["mf"].structure.n_mode  # the preview's fade state in x_rt: after the vehicle's and MF's
N_PREDICTOR = 5  # then the PID's, then the predictor's quarter car + road and its two damping filters, then the observer's
QUIET = dict(sensor_noise_deg=0.0, sensor_noise_N=0.0)


def _params(lead_s: float) -> P.Params:
    return P.nominal().replace("preview test", preview_lead_s=lead_s)


def _tuning(mode: str, lead_s: float = 0.002) -> Tuning:
    return Tuning.from_params(_params(lead_s), mode, scheduled=True)


def _bump(path, duration_s: float = 1.0, height_m: float = 0.004):
    t = np.arange(0, duration_s + 5e-4, 1e-3)
    z = np.where((t > 0.2) & (t < 0.5), height_m / 2 * (1 - np.cos(2 * np.pi * (t - 0.2) / 0.3)), 0.0)
    pd.DataFrame({"time_s": t, "z_road_m": z}).to_csv(path, index=False)
    return path


def assert_mf_within_the_budget(a, b, budget):
    """a: rt_step's outputs (x_next less the mode's own states, i_in, y) of a preview mode, b: MF's on
    the same inputs. Where MF's feed-forward is within the budget, a is b to rounding; beyond it, the
    mode's feed-forward is the budget's clip of MF's and the rest of the command (the PID's) is MF's.
    Returns whether the clip was active."""
    y = RT_OUTPUTS.index("i_ff_A")
    if abs(b[2][y]) <= budget:
        for u, v in zip(a, b):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-15)
        return False
    assert a[2][y] == np.clip(b[2][y], -budget, budget)
    icmd, th_d = RT_OUTPUTS.index("i_cmd_A"), RT_OUTPUTS.index("theta_d_rad")
    assert a[2][icmd] - a[2][y] == pytest.approx(b[2][icmd] - b[2][y], abs=1e-12 * abs(b[2][y]))  # MF's i_cmd - i_ff: rounding of i_ff
    assert a[2][th_d] == pytest.approx(b[2][th_d], rel=1e-12, abs=1e-15)
    return True


def test_preview_step_with_the_flag_down_or_no_lead_is_the_mf_step():
    """rt_step of mode preview equals MF's to rounding on random states and inputs, whatever the
    samples ahead, on a model with seal friction: when the preview is not valid (its fade out), MF
    exactly, its feed-forward within the mode's budget or beyond it; when the lead is 0 with it valid
    and the friction's sharpening at 1, wherever MF's feed-forward is within the budget (beyond it,
    the feed-forward is clipped to it: the budget comes with the preview, as the sharpening does)."""
    clipped, beyond = [], []
    y = RT_OUTPUTS.index("i_ff_A")
    pv, mf = hil_model("preview"), hil_model("mf")
    assert pv.n_road == H + 2 and mf.n_road == 1 and pv.rt_step.name_in(2) == "road_preview"
    rng = np.random.default_rng(3)
    for lead, valid in ((0.002, 0.0), (0.0, 1.0)):
        p = _params(lead).replace("friction", F_c=40.0)
        theta = np.array(p.vector())
        co_pv, co_mf = np.array(pv.design(theta)).ravel(), np.array(mf.design(theta)).ravel()
        if valid:  # the friction's sharpening off: MF's friction path
            layout = REGISTRY["preview"].structure.layout
            co = layout.unpack(ca.DM(co_pv[: layout.size]))
            co_pv[: layout.size] = np.array(ca.evalf(layout.pack({**co, "sharpen": ca.DM(1.0)}))).ravel()
        for i in range(20):
            x = rng.standard_normal(mf.nx_rt) * (1e-3 if i % 2 else 1e-7)  # MF's feed-forward beyond the budget, or within
            fade = 0.0 if valid == 0 else rng.uniform(0, 1)  # the preview's fade state: out, or anywhere with no lead
            x_pv = np.r_[np.insert(x, A_AT, fade), rng.standard_normal(N_PREDICTOR) * 1e-3, rng.uniform(0, 1500, 2), np.zeros(pv.n_obs)]
            meas = [rng.uniform(-0.01, 0.01), rng.uniform(-500, 500)]
            w = rng.standard_normal(H + 2)
            w[-1] = valid
            scen = [rng.uniform(0, 1500), 0.1, 0.5]
            a = [np.array(v).ravel() for v in pv.rt_step(x_pv, meas, w, scen, theta, co_pv)]
            b = [np.array(v).ravel() for v in mf.rt_step(x, meas, w[0], scen, theta, co_mf)]
            a[0] = np.delete(a[0][: mf.nx_rt + 1], A_AT)  # less the fade and the predictor's states
            if valid:
                clipped.append(assert_mf_within_the_budget(a, b, FF_BUDGET_A))
            else:  # withdrawn: no budget of its own, MF's law
                assert not assert_mf_within_the_budget(a, b, np.inf)
                beyond.append(abs(b[2][y]) > FF_BUDGET_A)
    assert any(clipped) and not all(clipped) and any(beyond) and not all(beyond)  # both cases were seen


def test_the_lead_improves_tracking_over_mf_on_the_model():
    """On the design model (paper tuning, c_em 0 and 1500, 1 s), a 2 ms lead tracks theta_ref closer than MF."""
    for c_em in (0.0, 1500.0):
        sc = Scenario(c_em_N_s_m=c_em, duration_s=1.0, **QUIET)
        g_mf = simulate(_params(0.002), sc, tuning=_tuning("mf")).metrics["fit_ratio_pct"]
        g_pv = simulate(_params(0.002), sc, tuning=_tuning("preview")).metrics["fit_ratio_pct"]
        assert g_pv > g_mf + 2, (c_em, g_mf, g_pv)


@pytest.mark.parametrize("kind", ["time", "distance"])
def test_a_road_file_is_what_the_quarter_car_sees(tmp_path, kind):
    """With road_gain 1 and omega0 0 the step integrates w_k = (z_{k+1} - z_k)/Ts exactly: the
    simulated z_road equals the file's profile resampled at the tick, to rounding."""
    rng = np.random.default_rng(1)
    x = np.linspace(0, 10, 401)
    z = np.cumsum(rng.standard_normal(401)) * 1e-4
    z -= z[0]
    if kind == "time":
        df, speed = pd.DataFrame({"time_s": x / 10, "z_road_m": z}), 70.0
    else:
        df, speed = pd.DataFrame({"distance_m": x, "z_road_m": z}), 36.0
    path = tmp_path / "road.csv"
    df.to_csv(path, index=False)
    t, zf = load_profile(path, speed)
    r = simulate(P.nominal(), Scenario(duration_s=0.9, speed_kmh=speed, road_file=str(path), compensation="mf", **QUIET))
    expect = np.interp(r.time_s, t, zf)
    assert np.max(np.abs(r.signals["z_road_m"] - expect)) < 1e-12 * max(1, np.max(np.abs(zf)))
    assert np.std(expect) > 1e-4  # a road that moves


def test_road_sequence_rows_are_the_samples_ahead_and_the_flag(tmp_path):
    path = _bump(tmp_path / "b.csv", duration_s=0.05)  # 200 ticks of road
    sc = Scenario(road_file=str(path), duration_s=0.1)
    W, b, om, known = road_sequence(sc, P.nominal(), 400, H)
    w, *_ = road_sequence(sc, P.nominal(), 400, 0)
    assert (b, om, known) == (1.0, 0.0, 200) and W.shape == (400, H + 2)
    for j in range(H + 1):
        np.testing.assert_array_equal(W[: 400 - j, j], w[j:])
    np.testing.assert_array_equal(W[:, -1], (np.arange(400) + H < 200).astype(float))
    assert np.isfinite(W).all() and not W[200:, :-1].any()


def test_a_road_file_that_ends_falls_back_to_causal_and_stays_stable(tmp_path):
    """A road file shorter than the run: from the tick its preview runs out the step fades to causal MF,
    simulate reports when, and the run stays stable without a current spike."""
    path = _bump(tmp_path / "short.csv", duration_s=0.6)
    sc = Scenario(road_file=str(path), duration_s=1.2, **QUIET)
    r = simulate(_params(0.002), sc, tuning=_tuning("preview"))
    m = r.metrics
    lost = round(0.6 / 2.5e-4) - H
    assert m["stable"] and m["preview_lost_at_s"] == pytest.approx(lost * 2.5e-4)
    # no spike at the fallback (G_p^-1 G_d rings on a kink of its input: the fade is smooth): past the
    # loss the current stays within that of causal MF over the same stretch, plus 1 A
    mf = simulate(_params(0.002), sc, tuning=_tuning("mf"))
    assert np.max(np.abs(r.signals["i_in_A"][lost:])) < np.max(np.abs(mf.signals["i_in_A"][lost:])) + 1.0
    assert np.all(np.isfinite(r.signals["theta_l_rad"]))


@pytest.fixture(scope="module")
def preview_build(tmp_path_factory):
    out = tmp_path_factory.mktemp("preview") / "build"
    return generate(_tuning("preview"), _params(0.002), out, force=True)


def test_generated_preview_step_equals_the_casadi_step(preview_build):
    """RtStep of a preview build over random inputs (preview valid and not) equals rt_tick('preview') to 1e-9."""
    man = preview_build.manifest
    assert man["n_preview"] == H
    assert f"#define REMSA_RT_NPREVIEW {H}" in (preview_build.folder / "remsa_rt_data.h").read_text()
    rt = RtStep.from_build(preview_build.folder)
    assert rt.n_preview == H
    assert_preview_build_is_the_casadi_step(rt, "preview", H, seed=5)


def test_rig_run_with_a_road_file_that_ends_logs_the_lost_preview(tmp_path, preview_build):
    """The rig loop (lockstep on the twin, virtual bus) feeds the step the samples ahead; a road file
    shorter than the run ends the preview: the events file says when, and the run completes."""
    path = _bump(tmp_path / "short.csv", duration_s=0.3)
    sc = Scenario(road_file=str(path), duration_s=0.6, compensation="preview", seed=0)
    log = tmp_path / "run.blf"
    res = run_rig(_tuning("preview"), _params(0.002), sc, log_path=log, build_dir=preview_build.folder, channel="remsa-test-preview")
    ev = json.loads(log.with_suffix(".events.json").read_text())
    assert res.reason == "completed", ev
    lost = round(0.3 / 2.5e-4) - H
    assert ev["preview"]["lost"] and ev["preview"]["lost_at_tick"] == lost
    df = pd.read_csv(log.with_suffix(".csv"))
    assert np.isfinite(df.to_numpy()).all()


def test_a_road_file_without_its_columns_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,z\n0,0\n1,0\n")
    code = main(["simulate", "--road", str(bad), "--duration", "0.1"])
    assert_one_line_error(code, capsys.readouterr().err, "--road", "z_road_m")


def test_choose_lead_takes_the_best_lead_within_the_caps_and_carries_it():
    """The lead scan of optimise --compensation preview: on the paper tuning a 1.5 ms lead beats lead 0
    (MF) on the model; the preview tuning carries its lead, and a cap MF itself meets rules out a lead
    that needs more current."""
    from remsa_tune.optimise.preview_lead import choose_lead

    mf = Tuning.from_params(P.nominal(), "mf", scheduled=True)
    pv, info = choose_lead(P.nominal(), mf, (0.0,), duration_s=0.5, leads=(0.0, 0.0015), **QUIET)
    assert pv.compensation == "preview" and info["lead_s"] == 0.0015
    assert pv.params_for().compensation.preview_lead_s == 0.0015
    g = {lead: per[0.0]["fit_ratio_pct_worst"] for lead, per in info["scan"].items()}
    assert g[0.0015] > g[0.0]
    tight, info = choose_lead(P.nominal(), mf, (0.0,), duration_s=0.5, leads=(0.0, 0.02), peak_max_A=1e-3, rms_max_A=1e-3, **QUIET)
    assert info["lead_s"] == 0.0 or info["scan"][0.02][0.0]["peak_current_demand_A_max"] <= info["caps_A"]["peak"]


def test_a_withdrawn_preview_on_the_twin_is_the_mf_build(tmp_path, preview_build):
    """verify.drive_build with the preview withdrawn (no samples ahead, the flag down from the first
    tick): the preview build commands what the MF build of the same tuning commands, tick by tick,
    beyond the budget too (the budget comes with the preview), and the per-tick signals say so."""
    from remsa_tune.verify import drive_build

    truth = P.load_params(data_path("truth_hot.toml"))
    mf_build = generate(_tuning("mf"), _params(0.002), tmp_path / "mf", force=True)
    sc = Scenario(c_em_N_s_m=1500.0, duration_s=0.5)
    a, b = {}, {}
    ma = drive_build(preview_build.folder, truth, sc, signals=a, withdraw_preview=True)
    mb = drive_build(mf_build.folder, truth, sc, signals=b)
    assert ma["stable"] and mb["stable"] and len(a["i_cmd_A"]) == len(b["i_cmd_A"]) == 2000
    np.testing.assert_allclose(a["i_cmd_A"], b["i_cmd_A"], atol=1e-9)
    np.testing.assert_allclose(a["theta_d_rad"], b["theta_d_rad"], atol=1e-12)
    assert ma["fit_ratio_pct"] == pytest.approx(mb["fit_ratio_pct"], abs=1e-9)


def test_simulate_reports_the_line_pressures_and_warns_where_the_watchdog_would_stop():
    """The 10 mm pothole at c_em 1500 pulls one line below the watchdog's 2 bar (the rig stops there on
    pressure_low): simulate reports the lines' lowest and highest pressure, the pre-charge +- |p_h| / 2
    as the twin reads them, and says in one warning that the rig's watchdog would stop the test."""
    p = P.nominal()
    sc = Scenario(road_file=str(data_path("road_pothole_10mm.csv")), c_em_N_s_m=1500.0, duration_s=1.0, compensation="mf", **QUIET)
    r = simulate(p, sc)
    half = np.max(np.abs(r.signals["p_h_Pa"])) / 2e5
    p0 = P.TwinParams().precharge_bar
    m = r.metrics
    assert m["line_pressure_min_bar"] == pytest.approx(p0 - half) and m["line_pressure_max_bar"] == pytest.approx(p0 + half)
    assert m["line_pressure_min_bar"] < 2.0
    assert [w for w in m["warnings"] if "pressure" in w] == [
        f"the lines' pressure spans {p0 - half:.1f} to {p0 + half:.1f} bar, beyond the watchdog's 2 to 60 bar: "
        "the rig's watchdog would stop this test"
    ]


FOUR_WAY_HEAD = "| c_em [kN·s/m] | bound | causal MF | preview | paper | preview to bound [points] |"


def _optimise_preview(capsys, out) -> str:
    """The shortest run of `optimise --robust --compensation preview --params FILE --out FILE` (one
    load, one seed, no variants, no bound) on the built-in parameters with 40 N of seal friction, a
    file with no [twin] table: the in-process twin of the tuning is then its model, with the rig's
    sensors."""
    argv = ("optimise", "--robust", "--compensation", "preview", "--params", data_path("nominal.toml"), "--set", "F_c=40")
    short = ("--cem", "0", "--seeds", "1", "--no-variants", "--no-bound", "--scheduler", "synchronous", "--quiet")
    code, text, err = run_cli(capsys, *argv, *short, "--out", out)
    assert code == 0, err
    return text


@pytest.mark.heavy
def test_optimise_robust_with_the_preview_prints_and_reports_the_four_way_table(tmp_path, capsys, monkeypatch):
    """`remsa-tune optimise --robust --compensation preview --params FILE --out preview.json` end to
    end: the tuning it writes is mode preview with the lead the scan chose carried in its model; the
    four-way section (bound, causal MF, preview, the paper's tuning) is printed and appended to the
    report, one row per load, and the preview tracks closer than causal MF on its stretch."""
    from remsa_tune.tuning import load_tuning

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "preview.json"
    text = _optimise_preview(capsys, out)
    t = load_tuning(out)
    assert t.compensation == "preview"
    lead_ms = t.params_for().compensation.preview_lead_s * 1e3
    assert f"preview: lead {lead_ms:g} ms" in text and "verdict above are the causal MF tuning's" in text
    assert "## Preview: the bound, causal MF, preview and the paper's tuning at every load" in text and FOUR_WAY_HEAD in text
    (row,) = [ln for ln in text.splitlines() if ln.startswith("| 0 |")]
    cells = row.strip("|").split("|")
    assert cells[1].strip() == "—" and cells[5].strip() == "—"  # --no-bound
    g = {k: float(c.split("(")[0]) for k, c in zip(("mf", "preview", "paper"), cells[2:5])}
    assert 90.0 < g["mf"] < g["preview"] <= 100.0 and 50.0 < g["paper"] <= 100.0
    report = (tmp_path / "preview_report" / "report.md").read_text(encoding="utf-8")
    assert report.count(FOUR_WAY_HEAD) == 1 and row in report


@pytest.mark.slow
def test_the_preview_chain_optimise_simulate_codegen_run_as_a_user_runs_it(tmp_path, capsys, monkeypatch):
    """docs/preview.md's chain as a user runs it, in one folder: optimise --compensation preview, then
    `simulate --tuning preview.json --road FILE --json`, `codegen preview.json --out build/` and
    `run --tuning preview.json --build build/ --interface virtual --road FILE` on the twin of the same
    parameter file: the rig's g is within 0.3 points of simulate's on the same road, and the preview
    was there for the whole road (lost only where the file ends)."""
    monkeypatch.chdir(tmp_path)
    _optimise_preview(capsys, tmp_path / "preview.json")
    road = str(data_path("road_pothole_10mm.csv"))
    scen = ("--road", road, "--cem", "0", "--duration", "1")
    code, out, err = run_cli(capsys, "simulate", "--tuning", "preview.json", *scen, "--json")
    assert code == 0, err
    sim = json.loads(out)
    assert sim["settings"]["compensation"] == "preview" and sim["warnings"] == [] and sim["preview_lost_at_s"] is None
    code, _, err = run_cli(capsys, "codegen", "preview.json", "--out", "build/")
    assert code == 0, err
    code, out, err = run_cli(
        capsys, "run", "--tuning", "preview.json", "--build", "build/", "--interface", "virtual", *scen, "--log", "r.blf", "--json"
    )
    assert code == 0, err
    rig = json.loads(out)
    assert rig["reason"] == "completed" and rig["preview"]["lost"] is False
    assert abs(rig["fit_ratio_pct"] - sim["fit_ratio_pct"]) <= 0.3, (rig["fit_ratio_pct"], sim["fit_ratio_pct"])
    assert 95.0 < sim["fit_ratio_pct"] <= 100.0


@pytest.mark.parametrize(
    "mode, key, carried, file_value", [("preview", "preview_lead_s", 0.003, 0.001), ("preview_lq", "preview_lq_rho", 1e-9, 1e-6)]
)
def test_the_step_follows_the_tunings_own_lead_not_the_plant_files(mode, key, carried, file_value):
    """A tuning carries its lead (preview_lq: its weight) under its digest: run with another plant file
    (another rig's, or identified.toml, which states the default), the design and so the build are the
    tuning's, not the file's (the file's value used to win, the digest unchanged)."""
    tuning = Tuning.from_params(P.nominal().replace("carried", **{key: carried}), mode, scheduled=True)
    plant = P.nominal().replace("another plant file", k_h=1.1 * P.nominal().bench.k_h, **{key: file_value})
    assert getattr(tuning.model_params(plant).compensation, key) == carried
    own = tuning.model_params(plant.replace("the tuning's value", **{key: carried}))
    np.testing.assert_array_equal(design_coeffs(tuning.model_params(plant), mode), design_coeffs(own, mode))
    file_s = tuning.model_params(plant).replace("the file's value", **{key: file_value})
    assert not np.array_equal(design_coeffs(file_s, mode), design_coeffs(own, mode))  # the setting matters to the design
