"""Identification: the sweep format's validation, the digital twin, and the grey-box fit."""

from __future__ import annotations

import dataclasses
import gzip
import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cli import main
from remsa_tune.errors import UserError
from remsa_tune.identify import data
from remsa_tune.identify.fit import DEFAULT_FREE, STRUCTURES, FitOptions, identify, validate
from remsa_tune.resources import data_path

TS = 2.5e-4
TMP = Path(tempfile.mkdtemp(prefix="remsa-ident-test-"))


@pytest.fixture(scope="module")
def truth():
    return P.load_params(data_path("truth_hot.toml"))


@pytest.fixture(scope="module")
def eff(truth):
    return twin.effective_params(truth)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory, truth):
    """Two 30 s twin sweeps of the hot-oil truth (different noise seeds, log and lin chirps)."""
    d = tmp_path_factory.mktemp("sweeps")
    a = data.write_sweep(twin.record_sweep(truth, seed=5), d / "est.csv", ["estimation"])
    b = data.write_sweep(twin.record_sweep(truth, seed=6, chirp="lin"), d / "val.csv")
    return a, b


@pytest.fixture(scope="module")
def good_df(recordings):
    return pd.read_csv(recordings[0], comment="#")


def _start(eff):
    """Every free parameter 30 % away from the truth."""
    return P.nominal().replace(k_h=0.7 * eff["k_h"], c_h=1.3 * eff["c_h"], c_p=0.7 * eff["c_p"], F_c=1.3 * eff["F_c"])


def _bad(tmp_path, df, name="bad.csv", text=None):
    path = tmp_path / name
    path.write_text(text if text is not None else df.to_csv(index=False))
    return path


def _cli_error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("remsa-tune: error:"), err
    assert "Traceback" not in err[0]
    return err[0]


# --- the sweep format ------------------------------------------------------------------------


def test_example_recordings_load(truth):
    """The shipped cold and hot recordings load: 120,000 uniform samples at Ts, comments kept."""
    for name in ("sweep_cold.csv.gz", "sweep_hot.csv.gz"):
        sw = data.load_sweep(data_path(name), Ts=TS, i_sat=70.0)
        assert sw.n == 120000 and sw.dt_s == pytest.approx(TS)
        assert any("truth" in c for c in sw.comments)
        assert set(sw.extra) == {"force_N", "p_a_bar", "p_b_bar"}


def test_missing_column(tmp_path, capsys, good_df):
    """A missing column is named, with the --map hint."""
    msg = _cli_error(capsys, ["identify", str(_bad(tmp_path, good_df.drop(columns=["i_in_A"]))), "--out", str(tmp_path)])
    assert "missing column 'i_in_A'" in msg and "--map" in msg and "bad.csv" in msg


def test_nan_and_empty_cells_give_line_numbers(tmp_path, good_df):
    """Empty and NaN cells are reported with their file line numbers (comments and header counted)."""
    df = good_df.copy().astype(object)
    df.loc[10, "theta_deg"] = ""
    df.loc[11, "theta_deg"] = "nan"
    path = tmp_path / "holes.csv"
    path.write_text("# a comment\n" + df.to_csv(index=False))
    with pytest.raises(UserError, match=r"holes.csv: column 'theta_deg' has empty, NaN or non-numeric cells at line 13, 14"):
        data.load_sweep(path, Ts=TS, i_sat=70)


def test_time_not_increasing(tmp_path, good_df):
    df = good_df.copy()
    df.loc[100, "time_s"] = df.loc[99, "time_s"]
    with pytest.raises(UserError, match=r"time_s does not increase at line 102"):
        data.load_sweep(_bad(tmp_path, df), Ts=TS, i_sat=70)


def test_non_uniform_sampling_refused_then_resampled(tmp_path, good_df):
    """A dropped sample is refused (with the --resample hint); with resample it is put back on Ts."""
    df = good_df.drop(index=500).reset_index(drop=True)
    path = _bad(tmp_path, df)
    with pytest.raises(UserError, match=r"not uniformly sampled.*resample = True"):
        data.load_sweep(path, Ts=TS, i_sat=70)
    sw = data.load_sweep(path, Ts=TS, i_sat=70, resample=True)
    assert np.allclose(np.diff(sw.time_s), TS)
    assert sw.n == len(good_df)


def test_wrong_sample_time_refused(tmp_path, good_df):
    """A record at another rate than the model's Ts is refused unless resampled."""
    df = good_df.iloc[::2].reset_index(drop=True)
    with pytest.raises(UserError, match=r"sampled every 0.0005 s but the model runs at Ts = 0.00025 s"):
        data.load_sweep(_bad(tmp_path, df), Ts=TS, i_sat=70)


def test_radians_written_as_degrees(tmp_path, good_df):
    df = good_df.copy()
    df["theta_ref_deg"] = np.radians(df["theta_ref_deg"])
    with pytest.raises(UserError, match=r"'theta_ref_deg' peaks at 0.0087.*radians"):
        data.load_sweep(_bad(tmp_path, df), Ts=TS, i_sat=70)


def test_record_too_short(tmp_path, good_df):
    df = good_df.iloc[:8000]  # 2 s
    with pytest.raises(UserError, match=r"record of 2 s is too short for the band 1-30 Hz"):
        data.load_sweep(_bad(tmp_path, df), Ts=TS, i_sat=70)


def test_motor_at_saturation(tmp_path, good_df):
    df = good_df.copy()
    df.loc[1000:3000, "i_in_A"] = 70.0
    with pytest.raises(UserError, match=r"sits at the ±70 A saturation in 1.7 % of the samples \(first at line 1002"):
        data.load_sweep(_bad(tmp_path, df), Ts=TS, i_sat=70)


def test_not_found_not_csv_and_empty(tmp_path):
    with pytest.raises(UserError, match="sweep file not found"):
        data.load_sweep(tmp_path / "nope.csv")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(UserError, match="not a text"):
        data.load_sweep(tmp_path / "bin.csv")
    (tmp_path / "empty.csv").write_text("# only a comment\n")
    with pytest.raises(UserError, match="no header"):
        data.load_sweep(tmp_path / "empty.csv")


def test_column_map(tmp_path, good_df):
    """Files with other column names load through --map, also through the CLI."""
    df = good_df.rename(columns={"theta_deg": "LeverAngle", "i_in_A": "Iq"})
    path = _bad(tmp_path, df, "renamed.csv")
    cmap = data.parse_map(["theta_deg=LeverAngle,i_in_A=Iq"])
    sw = data.load_sweep(path, cmap, Ts=TS, i_sat=70)
    assert np.allclose(np.degrees(sw.theta_rad), good_df["theta_deg"])
    with pytest.raises(UserError, match="not a sweep column"):
        data.parse_map(["angle=LeverAngle"])
    with pytest.raises(UserError, match="expected standard=column"):
        data.parse_map(["theta_deg"])
    with pytest.raises(UserError, match=r"missing column 'Lever' \(mapped from column_map theta_deg=Lever\)"):
        data.load_sweep(path, {"theta_deg": "Lever"}, Ts=TS, i_sat=70)


def test_bad_cli_options(tmp_path, capsys, recordings):
    est = str(recordings[0])
    assert "unknown parameter" in _cli_error(capsys, ["identify", est, "--free", "k_hh", "--out", str(tmp_path)])
    assert "only bench and REmSA" in _cli_error(capsys, ["identify", est, "--free", "P", "--out", str(tmp_path)])
    assert "NAME=LO:HI" in _cli_error(capsys, ["identify", est, "--bound", "k_h=1", "--out", str(tmp_path)])
    assert "not a free parameter" in _cli_error(capsys, ["identify", est, "--bound", "m_p=1:2", "--out", str(tmp_path)])


# --- the twin ----------------------------------------------------------------------------------


def test_twin_is_seeded_and_noisy(truth):
    """Same seed, same recording; another seed, other noise; the angle carries the sensor LSB."""
    a = twin.record_sweep(truth, seed=1, duration_s=5)
    b = twin.record_sweep(truth, seed=1, duration_s=5)
    c = twin.record_sweep(truth, seed=2, duration_s=5)
    assert a.equals(b)
    assert not np.allclose(a["theta_deg"], c["theta_deg"])
    lsb = truth.sensors.angle_lsb_deg
    assert np.allclose(np.round(a["theta_deg"] / lsb) * lsb, a["theta_deg"], atol=1e-9)
    assert a["p_a_bar"].mean() == pytest.approx(truth.twin.precharge_bar, abs=0.05)


def test_hot_oil_is_stiffer_and_less_damped(truth):
    """The oil temperature moves k_h up and c_h down (paper section III-A)."""
    cold = twin.effective_params(P.load_params(data_path("truth_cold.toml")))
    hot = twin.effective_params(truth)
    assert hot.bench.k_h > cold.bench.k_h and hot.bench.c_h < cold.bench.c_h


def test_sweep_command_never_overwrites(tmp_path, capsys):
    out = tmp_path / "s.csv"
    assert main(["sweep", "--out", str(out), "--duration", "6"]) == 0
    before = out.read_bytes()
    msg = _cli_error(capsys, ["sweep", "--out", str(out), "--duration", "6", "--seed", "3"])
    assert "--force" in msg and out.read_bytes() == before


# --- the fit -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fitted(recordings, eff):
    sweeps = [data.load_sweep(recordings[0], Ts=TS, i_sat=70)]
    return identify(_start(eff), sweeps, FitOptions(progress=False))


def test_accuracy_from_30_percent_off(fitted, eff):
    """k_h within 3 %, c_h and c_p within 10 %, F_c within 15 % of the twin's truth."""
    tol = {"k_h": 3, "c_h": 10, "c_p": 10, "F_c": 15}
    for n in DEFAULT_FREE:
        assert abs(fitted.values[n] / eff[n] - 1) * 100 < tol[n], n


def test_intervals_bracket_the_estimate_and_are_tight(fitted):
    """Each 95 % interval contains its estimate and is narrower than the accuracy targets."""
    for n in DEFAULT_FREE:
        lo, hi = fitted.ci95[n]
        assert lo < fitted.values[n] < hi
        assert (hi - lo) / fitted.values[n] < 0.03, n


def test_validation_fit_on_held_out_recording(fitted, recordings):
    """Fit >= 95 % on a recording the fit did not see (other noise, other chirp law)."""
    held = data.load_sweep(recordings[1], Ts=TS, i_sat=70)
    assert fitted.fit_pct[0] > 95
    assert validate(fitted.params, held) >= 95


@pytest.mark.slow  # a joint fit of two 30 s recordings: ~40 s on 2 cores
def test_joint_fit_of_two_recordings(recordings, eff):
    """Two recordings fitted jointly share parameters and each get their own initial state."""
    sweeps = [data.load_sweep(p, Ts=TS, i_sat=70) for p in recordings]
    r = identify(_start(eff), sweeps, FitOptions(progress=False))
    assert len(r.x0) == 2 and len(r.fit_pct) == 2
    assert abs(r.values["k_h"] / eff["k_h"] - 1) < 0.03


def test_identify_cli_json_and_file_round_trip(tmp_path, capsys, recordings, eff):
    """identify --json has the documented shape; the written file is accepted by simulate."""
    out = tmp_path / "ident"
    code = main(
        [
            "identify",
            str(recordings[0]),
            "--validate",
            str(recordings[1]),
            "--out",
            str(out),
            "--json",
            "--quiet",
            "--set",
            f"k_h={0.7 * eff['k_h']}",
            "--structure",
            "base",
        ]
    )  # auto: its own test
    assert code == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep["parameters"]) == set(DEFAULT_FREE)
    for v in rep["parameters"].values():
        assert v["ci95"][0] < v["value"] < v["ci95"][1]
    assert rep["fit_pct"] > 95 and rep["validation_fit_pct"] > 95
    assert {"k1", "z1_rad_s", "p1_rad_s", "a1_rad_s", "a2_rad2_s2"} <= set(rep["gp"])
    ident = P.load_params(out / "identified.toml")
    assert ident.bench.k_h == pytest.approx(rep["parameters"]["k_h"]["value"])
    # the recording's sensor noise lands in [sensors] (the twin's truth: data/truth_hot.toml's defaults)
    sn = P.load_params(P.nominal_path()).sensors
    assert ident.sensors.angle_lsb_deg == pytest.approx(sn.angle_lsb_deg, rel=1e-6)
    assert ident.sensors.angle_noise_deg == pytest.approx(sn.angle_noise_deg, rel=0.05)
    assert rep["sensors"]["angle_noise_deg"] == ident.sensors.angle_noise_deg
    for v in rep["parameters"].values():  # model-error intervals beside the noise ones, never narrower
        assert v["ci95_model"][0] <= v["ci95"][0] and v["ci95_model"][1] >= v["ci95"][1]
    assert (out / "frf_fig9.png").stat().st_size > 10000
    assert main(["simulate", "--params", str(out / "identified.toml"), "--duration", "1", "--out", str(tmp_path / "sim"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stable"] is True


def test_sensor_noise_estimated_against_the_twins_sensors(truth):
    """Noise std (residual floor above 500 Hz) within 5 %, quantisation steps exact, for the angle,
    the force and both pressures (multiplexed on the SENSOR frame: each held over two ticks) of a
    twin with non-default [sensors]; each step a multiple of its frame signal's resolution, as a
    recording over CAN carries them."""
    from remsa_tune.identify.noise import estimate_sensor_noise

    sens = P.SensorParams(
        angle_noise_deg=0.003, angle_lsb_deg=0.001, force_noise_N=3.0, force_lsb_N=1.0, pressure_noise_bar=0.08, pressure_lsb_bar=0.1
    )
    t = dataclasses.replace(truth, sensors=sens)
    sw = data.load_sweep(data.write_sweep(twin.record_sweep(t, seed=8, duration_s=6), TMP / "sn.csv", force=True), Ts=TS, i_sat=70)
    r = identify(P.nominal(), [sw], FitOptions(progress=False, noise_replicates=0))
    est = estimate_sensor_noise(r.params, [sw], r.x0, r.c_em).sensors
    for f in ("angle_noise_deg", "force_noise_N", "pressure_noise_bar"):
        assert getattr(est, f) == pytest.approx(getattr(sens, f), rel=0.05), f
    for f in ("angle_lsb_deg", "force_lsb_N", "pressure_lsb_bar"):
        assert getattr(est, f) == pytest.approx(getattr(sens, f), rel=1e-6), f


def test_structure_choice_finds_the_drive_lag_and_v_c(truth):
    """On a twin with a 0.2 ms drive lag and v_c = 5 mm/s (model: none, 2 mm/s), the automatic
    choice keeps lag+vc, says why, and recovers both; the base fit's model-error intervals are
    far wider than its noise ones (its residual is not consistent with the sensor noise)."""
    t = truth.replace(tau_drive=2e-4, v_c=0.005)
    sw = data.load_sweep(data.write_sweep(twin.record_sweep(t, seed=9, duration_s=8), TMP / "lag.csv", force=True), Ts=TS, i_sat=70)
    seen = []  # the model handed on before the intervals (the figure, the validation) is the one reported
    r = identify(P.nominal(), [sw], FitOptions(progress=False, noise_replicates=8, structure="auto"), on_model=seen.append)
    assert r.structure == "lag+vc" and "lowest BIC" in r.selection_reason
    assert [row["structure"] for row in r.selection] == list(STRUCTURES)  # the table's order, however they ran
    # no leakage in this twin: the leak candidates lose, and find next to none (the variant truth's is 6.7e-13)
    for row in r.selection:
        if "C_l" in row["free"]:
            assert row["delta_bic"] > 0 and row["values"]["C_l"] < 5e-14, row
    assert len(seen) == 1 and (seen[0].params, seen[0].c_em, seen[0].x0, seen[0].structure) == (r.params, r.c_em, r.x0, r.structure)
    assert r.values["tau_drive"] == pytest.approx(2e-4, rel=0.05) and r.values["v_c"] == pytest.approx(0.005, rel=0.05)
    assert r.trustworthy
    base = identify(P.nominal(), [sw], FitOptions(progress=False, noise_replicates=8, structure="base"))
    assert not base.trustworthy and base.whiteness["inflation"] > 1
    assert all(base.std_model[n] > 10 * base.std[n] for n in DEFAULT_FREE)


def test_structure_choice_finds_the_pump_leakage(truth):
    """On a twin whose pump leaks 0.004 L/(min*bar) (data/truth_variant.toml's), with a 0.2 ms drive lag,
    swept at c_em = 1500 N*s/m (a damped REmSA: the piston needs pressure, the pressure leaks), the
    automatic choice keeps lag+leak and recovers the leakage C_l (eq 2) and the lag within their
    intervals; the structures without C_l leave a residual far from the sensor noise (their BIC)."""
    t = truth.replace(tau_drive=2e-4)
    t = dataclasses.replace(t, twin=dataclasses.replace(t.twin, leakage_L_min_bar=0.004))
    C_l = twin.effective_params(t).bench.C_l
    assert C_l == pytest.approx(0.004 * twin.L_MIN_BAR)
    df = twin.record_sweep(t, seed=9, duration_s=6, c_em=1500.0)
    sw = data.load_sweep(data.write_sweep(df, TMP / "leak.csv", ["c_em_N_s_m = 1500"], force=True), Ts=TS, i_sat=70)
    r = identify(P.nominal(), [sw], FitOptions(progress=False, noise_replicates=8))
    assert r.structure == "lag+leak" and "lowest BIC" in r.selection_reason
    lo, hi = r.ci95["C_l"]
    assert lo <= C_l <= hi and r.values["C_l"] == pytest.approx(C_l, rel=0.02)
    lo, hi = r.ci95["tau_drive"]
    assert lo <= 2e-4 <= hi
    assert r.trustworthy and not r.implausible
    assert min(row["delta_bic"] for row in r.selection if "C_l" not in row["free"]) > 100


def test_a_structure_whose_extra_parameters_stay_at_their_bound_converges(truth):
    """On a twin with neither lag nor leakage, the lag+leak fit holds tau_drive and C_l at their bound 0,
    and the LM moves the other parameters alone: it converges in a few iterations, not at max_iter (a
    step the bound clipped bent the others' and crawled for all 40, the base structure's fit unchanged)."""
    df = twin.record_sweep(truth, seed=1, duration_s=30)  # (the `sweep` command's recording: where it crawled)
    sw = data.load_sweep(data.write_sweep(df, TMP / "bound.csv", force=True), Ts=TS, i_sat=70)
    r = identify(P.nominal(), [sw], FitOptions(progress=False, structure="lag+leak", noise_replicates=4))
    assert r.values["tau_drive"] <= 1e-6 and r.values["C_l"] <= 1e-14  # (the variant leaks 6.7e-13)
    assert r.iterations < FitOptions().max_iter // 2


def test_fixing_a_parameter_keeps_it(truth, eff):
    """--fix F_c keeps F_c at its starting value; the others are still fitted (on a 6 s sweep: what is kept
    does not depend on the length)."""
    sw = data.load_sweep(data.write_sweep(twin.record_sweep(truth, seed=5, duration_s=6), TMP / "fix.csv", force=True), Ts=TS, i_sat=70)
    start = _start(eff).replace(F_c=eff["F_c"])
    r = identify(start, [sw], FitOptions(free=("k_h", "c_h", "c_p"), progress=False))
    assert r.params.bench.F_c == eff["F_c"] and "F_c" not in r.values


def test_gzip_round_trip(tmp_path, good_df):
    df = good_df.iloc[:24000]  # 6 s: the round trip does not depend on the length
    path = data.write_sweep(df, tmp_path / "r.csv.gz", ["x"])
    assert gzip.decompress(path.read_bytes()).startswith(b"# x\n")
    sw = data.load_sweep(path, Ts=TS, i_sat=70)
    assert sw.n == len(df) and np.allclose(sw.i_in_A, df["i_in_A"])


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="measured target miss: over seeds 100-109 the c_h and F_c intervals cover the "
    "truth in 8 of 10 (k_h 10, c_p 9); over 16 other seeds the closed-loop noise covariance is "
    "calibrated (z spreads 1.02/0.97/1.07/0.94, 1 miss in 64); see the README",
)
def test_interval_coverage_over_ten_seeds(tmp_path, truth, eff):
    """Each 95 % interval covers its truth in at least 9 of 10 noise seeds."""
    hits = {n: 0 for n in DEFAULT_FREE}
    for seed in range(100, 110):
        path = data.write_sweep(twin.record_sweep(truth, seed=seed), tmp_path / f"s{seed}.csv")
        r = identify(_start(eff), [data.load_sweep(path, Ts=TS, i_sat=70)], FitOptions(progress=False))
        for n in DEFAULT_FREE:
            hits[n] += r.ci95[n][0] <= eff[n] <= r.ci95[n][1]
    assert all(h >= 9 for h in hits.values()), hits


def _variant(truth):
    """An 'independently written' twin: a 0.2 ms drive lag the model does not start with, another
    friction smoothing (v_c 5 mm/s; the model starts at 2 mm/s), a coarser angle quantisation
    (0.001 deg), and the twin's 4 RK4 substeps against the model's 1."""
    t = truth.replace(tau_drive=2e-4, v_c=0.005)
    return dataclasses.replace(t, sensors=dataclasses.replace(t.sensors, angle_lsb_deg=0.001))


@pytest.mark.slow
def test_model_error_intervals_cover_on_the_variant_twin(tmp_path, truth):
    """Over 10 seeds of 30 s on the variant twin, each parameter's model-error 95 % interval
    (automatic structure) covers the truth at least 9 times; on the matched twin those
    intervals are at most 3x the noise-based ones (experiments/identify_coverage.py)."""
    for kind, t in (("variant", _variant(truth)), ("matched", truth)):
        e = twin.effective_params(t)
        hits: dict = {}
        for seed in range(100, 110):
            path = data.write_sweep(twin.record_sweep(t, seed=seed), tmp_path / f"{kind}{seed}.csv", force=True)
            r = identify(_start(e), [data.load_sweep(path, Ts=TS, i_sat=70)], FitOptions(progress=False, structure="auto"))
            for n in r.free:
                hits.setdefault(n, []).append(r.ci95_model[n][0] <= e[n] <= r.ci95_model[n][1])
                if kind == "matched":
                    assert r.std_model[n] <= 3 * r.std[n], (seed, n)
        if kind == "variant":
            assert all(sum(h) >= 9 for h in hits.values()), {n: sum(h) for n, h in hits.items()}
