"""Verdicts: the targets of remsa_tune.verdict, their evaluation, and capability's and run's verdicts."""

from __future__ import annotations

import json
import math

import pytest

from remsa_tune import verdict as V
from remsa_tune.errors import UserError

from conftest import assert_one_line_error, run_cli

GOOD = {"fit_ratio_pct": 96.0, "rms_current_A": 8.0, "peak_command_A": 30.0, "saturated_pct": 0.0, "delay_margin_s": 2e-3}


def _targets():
    return V.Targets().resolved(70.0)


def test_default_targets_are_the_issue_s_and_the_peak_is_60_pct_of_i_sat():
    t = _targets()
    assert (t.fit_ratio_min_pct, t.rms_current_max_A, t.saturated_max_pct, t.delay_margin_min_ms) == (95.0, 12.0, 0.01, 1.0)
    assert t.peak_command_max_A == pytest.approx(42.0)
    assert V.Targets().resolved(50.0).peak_command_max_A == pytest.approx(30.0)
    assert V.Targets(peak_command_max_A=10.0).resolved(70.0).peak_command_max_A == 10.0


@pytest.mark.parametrize(
    ("key", "bad", "target"),
    [
        ("fit_ratio_pct", 94.2, "fit ratio g"),
        ("rms_current_A", 12.5, "RMS current"),
        ("peak_command_A", 43.0, "commanded peak current"),
        ("saturated_pct", 0.02, "time at the drive limit"),
        ("delay_margin_s", 0.9e-3, "delay margin"),
    ],
)
def test_each_missed_target_fails_its_load_and_the_whole(key, bad, target):
    v = V.evaluate([{**GOOD, "c_em_N_s_m": 0.0}, {**GOOD, key: bad, "c_em_N_s_m": 500.0}], _targets())
    assert [r["pass"] for r in v["per_load"]] == [True, False] and v["pass"] is False
    (miss,) = V.failures(v)
    assert miss.startswith("c_em = 500 N·s/m: " + target)
    assert "FAIL" in V.summary_line(v) and "1 of 2 loads" in V.summary_line(v)


def test_all_met_passes_and_the_json_shape_is_targets_per_load_pass():
    v = V.evaluate([{**GOOD, "c_em_N_s_m": c} for c in (0.0, 1500.0)], _targets())
    assert set(v) == {"targets", "per_load", "pass"} and v["pass"] is True
    assert v["targets"]["peak_command_max_A"] == pytest.approx(42.0)
    assert [c["key"] for c in v["per_load"][0]["checks"]] == [
        "fit_ratio_pct",
        "rms_current_A",
        "peak_command_A",
        "saturated_pct",
        "delay_margin_s",
    ]
    dm = v["per_load"][0]["checks"][-1]
    assert dm["value"] == pytest.approx(2.0) and dm["unit"] == "ms"


def test_a_missing_figure_is_not_measured_not_a_pass_or_a_fail():
    """Before metrics carries peak_command_A, the older peak_current_demand_A is read; with neither the
    peak is not measured (pass None) and does not decide the load."""
    m = {k: v for k, v in GOOD.items() if k != "peak_command_A"}
    v = V.evaluate([{**m, "c_em_N_s_m": 0.0}], _targets())
    peak = v["per_load"][0]["checks"][2]
    assert peak["pass"] is None and peak["value"] is None and v["pass"] is True
    assert "not measured: commanded peak current" in V.summary_line(v)
    v = V.evaluate([{**m, "peak_current_demand_A": 50.0, "c_em_N_s_m": 0.0}], _targets())
    assert v["per_load"][0]["checks"][2]["value"] == 50.0 and v["pass"] is False
    v = V.evaluate([{**m, "peak_command_A": float("nan"), "c_em_N_s_m": 0.0}], _targets())
    assert v["per_load"][0]["checks"][2]["pass"] is None


def test_nothing_measured_or_no_load_is_not_a_pass():
    assert V.evaluate([{"c_em_N_s_m": 0.0}], _targets())["pass"] is False
    assert V.evaluate([], _targets())["pass"] is False


def test_an_infinite_delay_margin_passes():
    v = V.evaluate([{**GOOD, "delay_margin_s": math.inf, "c_em_N_s_m": 0.0}], _targets())
    assert v["pass"] is True and v["per_load"][0]["checks"][-1]["note"].startswith("infinite")


@pytest.mark.parametrize("field", ["fit_ratio_min_pct", "rms_current_max_A", "saturated_max_pct", "delay_margin_min_ms"])
def test_bad_target_is_a_user_error_naming_the_field(field):
    with pytest.raises(UserError) as e:
        V.Targets(**{field: -1.0 if field != "fit_ratio_min_pct" else 101.0}).checked()
    assert e.value.fields == (f"target_{field}",)


def test_campaign_targets_table_refuses_unknown_keys_and_strings():
    assert V.Targets.from_table({"fit_ratio_min_pct": 90}, "c.toml: [targets]").fit_ratio_min_pct == 90.0
    with pytest.raises(UserError, match=r"c.toml: \[targets\]: unknown key 'g'"):
        V.Targets.from_table({"g": 90}, "c.toml: [targets]")
    with pytest.raises(UserError, match="is not a number"):
        V.Targets.from_table({"fit_ratio_min_pct": "high"}, "c.toml: [targets]")
    with pytest.raises(UserError, match=r"\[targets\]: fit_ratio_min_pct = 120.0"):
        V.Targets.from_table({"fit_ratio_min_pct": 120}, "c.toml: [targets]")


# ---------------------------------------------------------------- the commands


def _cap(capsys, tmp_path, *extra, convention="iso8608"):
    return run_cli(
        capsys,
        "capability",
        "--classes",
        "A",
        "B",
        "--speeds",
        "10",
        "70",
        "--road-convention",
        convention,
        "--scheduler",
        "synchronous",
        "--quiet",
        "--out",
        tmp_path,
        *extra,
    )


def test_capability_json_has_a_verdict_per_scenario(capsys, tmp_path):
    """ISO-B 70 km/h on an ISO 8608 road saturates the drive: it fails the time-at-the-limit and peak
    targets, and the whole fails, with exit code 0 (a map informs; refusing is the gate's job). Even
    ISO-A 10 km/h needs 12.5 A RMS and 56 A peaks there (measured), beyond the default targets."""
    code, out, err = _cap(capsys, tmp_path, "--json")
    assert code == 0, err
    res = json.loads(out)
    v = res["verdict"]
    by = {r["label"]: r for r in v["per_load"]}
    assert len(by) == 4 and v["pass"] is False
    b70 = by["ISO-B 70 km/h, c_em = 0 N·s/m"]
    checks = {c["key"]: c for c in b70["checks"]}
    assert b70["pass"] is False and checks["saturated_pct"]["pass"] is False and checks["peak_command_A"]["value"] > 42.0
    a10 = {c["key"]: c for c in by["ISO-A 10 km/h, c_em = 0 N·s/m"]["checks"]}
    assert a10["fit_ratio_pct"]["pass"] is True and a10["saturated_pct"]["pass"] is True
    assert a10["delay_margin_s"]["value"] > 1.0 and a10["delay_margin_s"]["pass"] is True


def test_capability_console_says_the_verdict_and_a_stricter_target_changes_it(capsys, tmp_path):
    """On the paper's road every one of the four scenarios meets the defaults (g 95.7 %, <= 6.6 A RMS,
    <= 30 A peak); asking g >= 99 % fails each, said on stdout and once on stderr."""
    code, out, err = _cap(capsys, tmp_path / "a", convention="paper")
    assert code == 0 and "verdict: PASS (4 of 4 scenarios" in out and err == ""
    code, out, err = _cap(capsys, tmp_path / "b", "--target-g", "99", convention="paper")
    assert code == 0 and "verdict: FAIL (0 of 4 scenarios" in out and "fit ratio g" in out
    assert "4 targets missed" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(
    ("option", "value", "needle"),
    [
        ("--target-g", "120", "--target-g 120"),
        ("--target-rms", "-1", "--target-rms -1"),
        ("--target-delay-ms", "nan", "--target-delay-ms nan"),
    ],
)
def test_bad_target_option_is_one_line_exit_2(capsys, tmp_path, option, value, needle):
    code, _, err = _cap(capsys, tmp_path, option, value)
    assert_one_line_error(code, err, needle)


def test_run_gives_a_verdict_in_json_and_on_the_console(capsys, tmp_path):
    """run on the twin: `verdict` in --json, its one load the run's c_em with the run's own g, RMS and
    time at the limit and the tuning's delay margin there; with i_sat lowered to 12 A (past the gate)
    the drive saturates, the peak target becomes 7.2 A and the console says FAIL, exit 0."""
    from remsa_tune import params as P
    from remsa_tune.tuning import Tuning

    tf = Tuning.from_params(P.nominal(), "mf", scheduled=True).write(tmp_path / "tuning.json")
    argv = ["run", "--tuning", tf, "--interface", "virtual", "--channel", "remsa-test-verdict", "--duration", "1"]
    code, out, err = run_cli(capsys, *argv, "--log", tmp_path / "a.blf", "--build", tmp_path / "build", "--json")
    assert code == 0, err
    rep = json.loads(out)
    (load,) = rep["verdict"]["per_load"]
    checks = {c["key"]: c for c in load["checks"]}
    assert load["c_em_N_s_m"] == 0.0 and checks["fit_ratio_pct"]["value"] == rep["fit_ratio_pct"]
    assert checks["rms_current_A"]["value"] == rep["rms_current_A"] and checks["delay_margin_s"]["value"] > 1.0
    assert rep["verdict"]["pass"] == all(c["pass"] is not False for c in checks.values())
    code, out, err = run_cli(
        capsys,
        *argv,
        "--set",
        "bench.i_sat=12",
        "--plant-differs",
        "--override-gate",
        "--log",
        tmp_path / "b.blf",
        "--build",
        tmp_path / "build2",
    )
    assert code == 0, err
    assert "verdict: FAIL (0 of 1 load meet every measured target)" in out and "time at the drive limit" in out
    assert "target" in err and "missed" in err
