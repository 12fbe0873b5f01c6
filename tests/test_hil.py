"""HiL loop: poles (Fig 6), bench FRF (Fig 5), simulation anchors (Fig 8), compiled vs CasADi VM."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from remsa_tune import analysis, metrics
from remsa_tune.errors import UserError
from remsa_tune.models import road
from remsa_tune.models.hil import HIL_OUTPUTS, hil_model
from remsa_tune.sim import compiled
from remsa_tune.sim.compiled import CompiledLoop, compile_loop
from remsa_tune.sim.simulate import Scenario, gd_filtered_reference, simulate

from conftest import rms

CEMS = [0.0, 250.0, 500.0, 750.0, 1000.0, 1250.0, 1500.0]


# ---------------------------------------------------------------- poles (Fig 6)


def test_uncompensated_hil_has_one_unstable_pair_near_12_6_hz(nominal):
    """No compensation, c_em = 0: exactly one unstable complex pair, at 12.6 +- 0.3 Hz."""
    poles = analysis.hil_poles(nominal, "none", 0.0)
    up = analysis.unstable_poles(poles)
    assert len(up) == 1
    assert up[0].freq_hz == pytest.approx(12.6, abs=0.3)
    assert up[0].s.imag > 0 and up[0].real_per_s > 0
    rhp = [p.s for p in poles if p.s.real > 0]
    assert len(rhp) == 2 and rhp[0] == pytest.approx(np.conj(rhp[1]))
    assert analysis.stability_margin_per_s(poles) == pytest.approx(up[0].real_per_s)


@pytest.mark.parametrize("cem", CEMS)
def test_model_following_stabilises_the_hil_loop(nominal, cem):
    """With MF (G_p built at c_em = 0) the HiL loop is stable for c_em = 0 .. 1500 N s/m."""
    poles = analysis.hil_poles(nominal, "mf", cem)
    assert analysis.unstable_poles(poles) == []
    assert analysis.stability_margin_per_s(poles) < 0


def test_inverse_compensation_is_stable_at_zero_cem(nominal):
    """Inverse compensation: the HiL loop is stable at c_em = 0."""
    poles = analysis.hil_poles(nominal, "inverse", 0.0)
    assert analysis.unstable_poles(poles) == [] and analysis.stability_margin_per_s(poles) < 0


@pytest.mark.parametrize("speed", [30.0, 120.0])
def test_hil_poles_contain_the_road_pole(nominal, speed):
    """The road filter adds its real pole at -omega_0 = -2 pi n_min v (speed dependent)."""
    omega0 = 2 * np.pi * nominal.road.n_min * speed / 3.6
    s = np.array([p.s for p in analysis.hil_poles(nominal, "mf", 0.0, speed)])
    assert np.min(np.abs(s + omega0)) < 1e-6 * omega0


def test_pole_dict_fields_are_consistent():
    """Pole.as_dict: freq = |s|/2pi, damping = -Re/|s|."""
    d = analysis.Pole(complex(-3.0, 4.0)).as_dict()
    assert d["freq_hz"] == pytest.approx(5 / (2 * np.pi)) and d["real_per_s"] == -3.0
    assert d["imag_rad_s"] == 4.0 and d["damping_ratio"] == pytest.approx(0.6)


# ---------------------------------------------------------------- bench FRF (Fig 5)


@pytest.fixture(scope="module")
def frfs(nominal):
    freqs = analysis.default_freqs(nominal)
    return freqs, {m: analysis.bench_frf(nominal, m, 0.0, freqs) for m in ("none", "inverse", "mf")}


@pytest.mark.parametrize("mode", ["none", "inverse", "mf"])
def test_bench_frf_is_unity_at_low_frequency(nominal, mode):
    """theta_l/theta_l,ref at 0.1 Hz: |H| within 2 % of 1 (0 dB) for every mode."""
    H = analysis.bench_frf(nominal, mode, 0.0, [0.1])
    assert abs(H[0]) == pytest.approx(1.0, abs=0.02)
    assert abs(np.angle(H[0], deg=True)) < 5


@pytest.mark.parametrize("mode", ["mf", "inverse"])
def test_compensated_bench_is_flat_to_50_hz(frfs, mode):
    """With MF (and inverse) the bench magnitude stays within +-3 dB up to 50 Hz."""
    freqs, H = frfs
    db = 20 * np.log10(np.abs(H[mode][freqs <= 50.0]))
    assert db.max() < 3.0 and db.min() > -3.0


def test_uncompensated_bench_resonates_near_4_5_hz(frfs):
    """Appendices A + C: the PID-only bench peaks at ~4.5 Hz, about +9 dB (not the paper's 15 Hz)."""
    freqs, H = frfs
    pk = analysis.frf_peak(freqs, H["none"])
    assert 3.5 <= pk["freq_hz"] <= 5.5
    assert 6.0 <= pk["db"] <= 13.0


def test_bench_frf_agrees_with_a_time_domain_sine(nominal, Ts):
    """A small sine through the compiled bench loop has the gain and phase bench_frf predicts."""
    m = hil_model("none")
    loop = compile_loop(m.bench_loop_step)
    f = 4.5
    n = int(round(6.0 / Ts))
    t = np.arange(n) * Ts
    ref = 1e-3 * np.sin(2 * np.pi * f * t)  # 1 mrad: far from the current limit
    theta = np.array(nominal.vector())
    _, Y, done = loop.run(np.zeros(loop.nx), ref, [0.0], theta, analysis.design_coeffs(nominal, "none"))
    assert done == n
    assert np.max(np.abs(Y[:, 4])) < nominal.bench.i_sat
    last = t >= 4.0  # whole number of periods of steady state
    basis = np.exp(2j * np.pi * f * t[last])
    gain = 2 * np.mean(Y[last, 2] * np.conj(basis)) / (2 * np.mean(ref[last] * np.conj(basis)))
    H = analysis.bench_frf(nominal, "none", 0.0, [f])[0]
    assert abs(gain) == pytest.approx(abs(H), rel=0.01)
    assert np.angle(gain / H, deg=True) == pytest.approx(0.0, abs=1.0)


# ---------------------------------------------------------------- simulation anchors (Fig 8)


@pytest.fixture(scope="module")
def mf_paper_runs(nominal):
    """MF, c_em = 0, paper road, ISO-B 70 km/h, 20 s, seeds 0..4."""
    return [simulate(nominal, Scenario(compensation="mf", road_convention="paper", seed=s)) for s in range(5)]


def test_model_following_fit_ratio_reproduces_fig_8a(mf_paper_runs):
    """Mean fit ratio over seeds 0..4 is 95.5 +- 1.5 % (paper Fig 8a: 95.5 %); every run is stable."""
    g = [r.metrics["fit_ratio_pct"] for r in mf_paper_runs]
    assert np.mean(g) == pytest.approx(95.5, abs=1.5)
    assert all(r.metrics["stable"] and r.completed_steps == r.n_steps == 80000 for r in mf_paper_runs)
    assert all(r.metrics["saturated_pct"] == 0.0 for r in mf_paper_runs)


def test_simulation_metrics_are_recomputable_from_signals(mf_paper_runs, nominal):
    """fit ratio, RMS/peak current and road RMS in metrics equal those recomputed from the signals."""
    r = mf_paper_runs[0]
    s, m = r.signals, r.metrics
    assert m["fit_ratio_pct"] == metrics.fit_ratio_pct(s["theta_ref_rad"], s["theta_l_rad"])
    assert m["fit_ratio_gd_pct"] == metrics.fit_ratio_pct(s["theta_gd_rad"], s["theta_l_rad"])
    assert m["rms_current_A"] == pytest.approx(rms(s["i_in_A"]), rel=1e-12)
    assert m["peak_current_A"] == pytest.approx(np.max(np.abs(s["i_in_A"])), rel=1e-12)
    assert m["rms_road_mm"] == pytest.approx(rms(s["z_road_m"]) * 1e3, rel=1e-12)
    assert len(r.time_s) == len(s["theta_l_rad"]) == r.n_steps
    assert r.time_s[1] - r.time_s[0] == pytest.approx(nominal.controller.Ts)
    # MF tracks G_d theta_ref more closely than the raw stroke demand
    assert m["fit_ratio_gd_pct"] > m["fit_ratio_pct"]


def test_mf_target_is_the_gd_filtered_reference(mf_paper_runs, nominal):
    """The MF theta_d signal equals theta_ref through the discretised G_d (gd_filtered_reference)."""
    s = mf_paper_runs[0].signals
    k = 8000  # a 2 s prefix: both filters start at rest, so the prefix is exact
    gd = gd_filtered_reference(nominal, s["theta_ref_rad"][:k])
    np.testing.assert_allclose(s["theta_d_rad"][:k], gd, rtol=0, atol=1e-9 * np.max(np.abs(gd)))


def test_inverse_compensation_tracks_gd_like_model_following(nominal, mf_paper_runs):
    """Inverse compensation (target G_d) on the Fig 8a scenario: stable, g within 1 point of MF, >99 % vs G_d."""
    r = simulate(nominal, Scenario(compensation="inverse", road_convention="paper", seed=0))
    m = r.metrics
    assert m["stable"] and m["saturated_pct"] == 0.0
    assert m["fit_ratio_pct"] == pytest.approx(mf_paper_runs[0].metrics["fit_ratio_pct"], abs=1.0)
    assert m["fit_ratio_gd_pct"] > 99.0
    # its G_d reference is computed outside the loop, from the same theta_ref
    gd = gd_filtered_reference(nominal, r.signals["theta_ref_rad"][:4000])
    np.testing.assert_array_equal(r.signals["theta_gd_rad"][:4000], gd)


def test_fit_ratio_does_not_depend_on_road_amplitude_in_the_linear_regime(nominal):
    """Without saturation (and sensor noise) the loop is linear: paper vs iso8608 road give the same g, current x ratio."""
    p = nominal.replace(i_sat=1e9)
    runs = {
        c: simulate(p, Scenario(road_convention=c, duration_s=3.0, seed=2, sensor_noise_deg=0, sensor_noise_N=0)) for c in road.CONVENTIONS
    }
    assert runs["iso8608"].metrics["saturated_pct"] == 0.0
    assert runs["paper"].metrics["fit_ratio_pct"] == pytest.approx(runs["iso8608"].metrics["fit_ratio_pct"], abs=1e-7)
    ratio = road.amplitude_ratio_paper_to_iso(70.0, p.controller.Ts)
    assert runs["paper"].metrics["rms_current_A"] / runs["iso8608"].metrics["rms_current_A"] == pytest.approx(ratio, rel=1e-7)


def test_uncompensated_run_is_a_result_not_an_exception(nominal):
    """simulate with compensation 'none' returns stable False (limit cycle at the current limit)."""
    r = simulate(nominal, Scenario(compensation="none", road_convention="paper", duration_s=20.0))
    m = r.metrics
    assert m["stable"] is False and m["linear_stable"] is False
    assert len(m["unstable_poles"]) == 1 and m["unstable_poles"][0]["freq_hz"] == pytest.approx(12.6, abs=0.3)
    assert m["peak_current_A"] == nominal.bench.i_sat  # the growing oscillation runs into the drive limit
    assert r.completed_steps == r.n_steps and m["fit_ratio_pct"] < 50.0


def test_numerically_diverging_run_stops_early_and_reports_it(nominal):
    """A discrete PID with N Ts > 2 blows up: the run stops at the first non-finite state, stable False."""
    p = nominal.replace(N=1e4)  # forward Euler derivative filter: |1 - N Ts| = 1.5
    r = simulate(p, Scenario(road_convention="paper", duration_s=2.0))
    assert r.metrics["stable"] is False
    assert 0 < r.completed_steps < r.n_steps
    assert len(r.time_s) == len(r.signals["theta_l_rad"]) == r.completed_steps
    assert np.all(np.isfinite(r.signals["theta_ref_rad"]))


# ---------------------------------------------------------------- compiled C loop vs CasADi VM


@pytest.fixture(scope="module")
def mf_inputs(nominal):
    m = hil_model("mf")
    theta = np.array(nominal.vector())
    coeffs = analysis.design_coeffs(nominal, "mf")
    b, om, scale = road.road_coefficients("B", 70.0, "iso8608", 0.1, 0.01, nominal.controller.Ts)
    return m, theta, coeffs, np.array([500.0, b, om]), road.white_noise(4000, 3) * scale


def test_compiled_loop_equals_casadi_vm(mf_inputs):
    """compile_loop(hil_step).run == hil_step.mapaccum(N) in CasADi, to 1e-9 of each signal's scale."""
    m, theta, coeffs, scen, w = mf_inputs
    N = len(w)
    loop = compile_loop(m.hil_step)
    assert loop.native
    xf, Y, done = loop.run(np.zeros(m.nx), w, scen, theta, coeffs)
    X_vm, Y_vm = m.hil_step.mapaccum(N)(np.zeros(m.nx), w[None, :], scen, theta, coeffs)
    X_vm, Y_vm = np.array(X_vm), np.array(Y_vm).T
    assert done == N and Y.shape == Y_vm.shape == (N, len(HIL_OUTPUTS))
    scale = np.max(np.abs(Y_vm), axis=0)
    assert np.all(scale > 0)
    assert np.all(np.max(np.abs(Y - Y_vm), axis=0) <= 1e-9 * scale)
    np.testing.assert_allclose(xf, X_vm[:, -1], rtol=0, atol=1e-9 * np.max(np.abs(X_vm), axis=1).max())
    # the run exercised the nonlinear branch (drive saturation), not only the linear regime
    assert np.max(np.abs(Y[:, HIL_OUTPUTS.index("i_in_A")])) == 70.0


def test_vm_fallback_equals_native_loop_including_early_stop(nominal):
    """CompiledLoop without a library (CasADi VM path) gives the native results, also when diverging."""
    p = nominal.replace(N=1e4)
    m = hil_model("mf")
    theta, coeffs = np.array(p.vector()), analysis.design_coeffs(p, "mf")
    b, om, scale = road.road_coefficients("B", 70.0, "paper", 0.1, 0.01, p.controller.Ts)
    w = road.white_noise(3000, 0) * scale
    args = (np.zeros(m.nx), w, np.array([0.0, b, om]), theta, coeffs)
    xn, Yn, dn = compile_loop(m.hil_step).run(*args)
    xv, Yv, dv = CompiledLoop(m.hil_step, None).run(*args)
    assert dn == dv and 0 < dn < len(w)
    np.testing.assert_allclose(Yv[:dn], Yn[:dn], rtol=1e-9, atol=0)
    np.testing.assert_allclose(xv, xn, rtol=1e-9, atol=0)
    assert np.all(np.isfinite(xn))


def test_compile_cache_is_keyed_by_the_generated_code(tmp_path, monkeypatch):
    """compile_loop writes one library per distinct function into REMSA_TUNE_CACHE and reuses it."""
    monkeypatch.setenv("REMSA_TUNE_CACHE", str(tmp_path))
    x, u, a = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("a")

    def fn(coef):
        return ca.Function("tiny_step", [x, u, a], [coef * a * x + u, x])

    first = compile_loop(fn(1.0))
    again = compile_loop(fn(1.0))
    other = compile_loop(fn(2.0))
    assert first.native and first.lib_path.parent == tmp_path
    assert again.lib_path == first.lib_path and other.lib_path != first.lib_path
    assert sorted(p.name for p in tmp_path.glob("*.so")) == sorted({first.lib_path.name, other.lib_path.name})
    xf, Y, done = first.run([1.0], [0.0, 1.0, 0.0, 0.0], [0.5])
    assert done == 4 and Y[:, 0].tolist() == [1.0, 0.5, 1.25, 0.625] and xf[0] == 0.3125


def test_compiled_loop_registry_reuses_by_name(nominal):
    """compiled_loop returns the same object for the same step function."""
    fn = hil_model("mf").hil_step
    assert compiled.compiled_loop(fn) is compiled.compiled_loop(fn)


# ---------------------------------------------------------------- scenario validation


@pytest.mark.parametrize(
    "kwargs, field, option",
    [
        ({"compensation": "pid"}, "compensation", "--compensation"),
        ({"road_class": "Z"}, "road_class", "--road-class"),
        ({"speed_kmh": -5.0}, "speed_kmh", "--speed-kmh"),
        ({"road_convention": "eq14"}, "road_convention", "--road-convention"),
        ({"c_em_N_s_m": -1.0}, "c_em_N_s_m", "--cem"),
        ({"c_em_N_s_m": float("nan")}, "c_em_N_s_m", "--cem"),
        ({"duration_s": 0.0}, "duration_s", "--duration"),
        ({"duration_s": float("inf")}, "duration_s", "--duration"),
        ({"duration_s": 1e-4}, "duration_s", "--duration"),  # shorter than one 0.25 ms sample: zero steps
    ],
)
def test_bad_scenario_is_a_user_error(nominal, kwargs, field, option):
    """simulate refuses scenarios that cannot be run, with a message naming the field (the library's
    word), which the CLI says as its option."""
    from remsa_tune.cli import cli_message

    with pytest.raises(UserError, match=field) as exc:
        simulate(nominal, Scenario(**kwargs))
    assert exc.value.fields == (field,) and cli_message(exc.value).startswith(option)


# ---------------------------------------------------------------- metrics


def test_fit_ratio_perfect_tracking_is_100():
    """g = 100 % when the measurement equals the reference."""
    ref = np.sin(np.linspace(0, 10, 500))
    assert metrics.fit_ratio_pct(ref, ref) == 100.0


def test_fit_ratio_of_the_mean_is_0():
    """g = 0 % when the measurement is the constant mean of the reference."""
    ref = np.array([1.0, 3.0, -2.0, 6.0])
    assert metrics.fit_ratio_pct(ref, np.full(4, ref.mean())) == pytest.approx(0.0, abs=1e-12)


def test_fit_ratio_known_small_case():
    """ref = [0, 1, 2], meas = [0, 1, 3]: g = (1 - 1/sqrt(2)) 100 %; a 10 % gain error on a zero-mean ref gives 90 %."""
    assert metrics.fit_ratio_pct([0.0, 1.0, 2.0], [0.0, 1.0, 3.0]) == pytest.approx((1 - 1 / np.sqrt(2)) * 100, rel=1e-12)
    ref = np.array([1.0, -1.0, 1.0, -1.0])
    assert metrics.fit_ratio_pct(ref, 0.9 * ref) == pytest.approx(90.0, rel=1e-12)
    assert metrics.fit_ratio_pct(ref, -ref) == pytest.approx(-100.0, rel=1e-12)


def test_fit_ratio_bad_inputs():
    """Unequal or empty arrays are refused; a constant reference has no defined fit (nan)."""
    with pytest.raises(ValueError, match="equal length"):
        metrics.fit_ratio_pct([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        metrics.fit_ratio_pct([], [])
    assert np.isnan(metrics.fit_ratio_pct([2.0, 2.0], [1.0, 3.0]))


def test_rms_and_saturation_share():
    """rms of [3, -4] is sqrt(12.5); saturated_pct counts |i_cmd| > i_sat."""
    assert metrics.rms([3.0, -4.0]) == pytest.approx(np.sqrt(12.5))
    assert metrics.saturated_pct([0.0, 70.0, -71.0, 100.0], 70.0) == 50.0
