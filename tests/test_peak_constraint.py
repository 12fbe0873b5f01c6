"""The commanded peak current as a constraint (issue 15, item 4): optimise --robust tunes under it, the
tuning records it under its digest, and the deployment gate refuses a build that exceeds it."""

from __future__ import annotations

import dataclasses
import json

import pytest

from remsa_tune import gate, twin
from remsa_tune import params as P
from remsa_tune.cem_profile import CemProfile
from remsa_tune.errors import UserError
from remsa_tune.optimise.robust import RobustOptions, optimise
from remsa_tune.resources import data_path
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning, load_tuning

from conftest import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def friction_model() -> P.Params:
    """The hot twin's bench at its oil temperature with 40 N seal friction and 0.2 ms drive lag, as
    identify writes it: the friction feed-forward's reversals make the commanded peak."""
    eff = twin.effective_params(P.load_params(data_path("truth_hot.toml")))
    return dataclasses.replace(eff, twin=None).replace("identified", tau_drive=2e-4)


@pytest.fixture(scope="module")
def paper_gate(friction_model):
    """The gate's report of the paper tuning (no limits of its own) on the friction model at c_em = 0."""
    paper = Tuning.from_params(friction_model, "mf", scheduled=True)
    return paper, gate.check(paper, friction_model, [0.0])


def _peak_check(rep: gate.GateReport) -> gate.Check:
    return next(c for c in rep.checks if c.name == "predicted commanded peak current [A]")


# ------------------------------------------------------------------ the tuning records its limits


def test_the_limits_are_in_the_digest_and_round_trip(friction_model, tmp_path):
    """A tuning made under a peak budget keeps it through its file; the budget is part of the digest
    (an edited budget is a different tuning), and a tuning without one keeps its old digest."""
    t = Tuning.from_params(friction_model, "mf", scheduled=True)
    lim = {"peak_command_max_fraction": 0.5, "peak_command_max_A": 35.0, "saturated_max_pct": 0.01}
    tl = t.with_values(limits=lim)
    assert tl.digest() != t.digest()
    assert "limits" not in t.as_dict(with_figures=False)
    back = load_tuning(tl.write(tmp_path / "t.json"))
    assert back.limits == lim and back.digest() == tl.digest()
    assert tl.with_values(limits={**lim, "peak_command_max_fraction": 0.9}).digest() != tl.digest()


@pytest.mark.parametrize(
    "key, value, needle",
    [("peak_command_max_fraction", 1.5, "limits.peak_command_max_fraction"), ("bogus", 1.0, "unknown key 'limits.bogus'")],
)
def test_a_bad_limit_in_a_tuning_file_is_one_line_exit_2(friction_model, tmp_path, capsys, key, value, needle):
    path = Tuning.from_params(friction_model, "mf", scheduled=True).write(tmp_path / "t.json")
    d = json.loads(path.read_text())
    d["limits"] = {key: value}
    path.write_text(json.dumps(d))
    with pytest.raises(UserError, match=needle.replace("'", ".")):
        load_tuning(path)
    code, out, err = run_cli(capsys, "codegen", path, "--out", tmp_path / "build")
    assert_one_line_error(code, err, needle)
    assert not (tmp_path / "build").exists()


# ------------------------------------------------------------------ the gate


def test_the_gate_holds_a_tuning_to_its_own_limit_or_60_percent(friction_model):
    """Which limit applies: the tuning's fraction of the plant's i_sat, else 60 % (42 A at 70 A)."""
    paper = Tuning.from_params(friction_model, "mf", scheduled=True)
    i_sat = friction_model.bench.i_sat
    assert gate.peak_limits(paper, friction_model) == pytest.approx((0.6 * i_sat, 0.01))
    own = paper.with_values(limits={"peak_command_max_fraction": 0.5, "saturated_max_pct": 0.001})
    assert gate.peak_limits(own, friction_model) == pytest.approx((0.5 * i_sat, 0.001))


def test_the_gate_refuses_the_paper_tuning_over_60_percent_with_friction(paper_gate, friction_model):
    """The paper tuning's friction feed-forward commands more than 42 A at the velocity reversals of a
    40 N plant: without a constraint of its own it is held to 60 % of i_sat and refused, in one line."""
    _, rep = paper_gate
    pk = _peak_check(rep)
    assert pk.limit == pytest.approx(0.6 * friction_model.bench.i_sat)
    assert pk.value > pk.limit and not pk.ok
    with pytest.raises(gate.GateRefused) as exc:
        gate.require(rep)
    msg = str(exc.value)
    assert "\n" not in msg and "predicted commanded peak current [A] at c_em = 0 N*s/m" in msg and "limit 42" in msg


def test_codegen_refuses_a_build_over_the_tunings_peak_budget(paper_gate, tmp_path, capsys):
    """A tuning that records a 50 % budget, whose build commands more: codegen exits with the gate's own
    code (1), one line naming the figure and the limit, and writes no build."""
    paper, rep = paper_gate
    tuned = paper.with_values(limits={"peak_command_max_fraction": 0.5, "saturated_max_pct": 0.01})
    path = tuned.write(tmp_path / "t.json")
    code, out, err = run_cli(capsys, "codegen", path, "--out", tmp_path / "build", "--cem", "0")
    lines = err.splitlines()
    assert code == 1 and len(lines) == 1, err
    assert "deployment refused: predicted commanded peak current [A] at c_em = 0 N*s/m" in lines[0]
    assert "limit 35" in lines[0] and "Traceback" not in err
    assert not (tmp_path / "build").exists()


# ------------------------------------------------------------------ optimise


@pytest.mark.parametrize("value", ["0", "-5", "150", "nan"])
def test_optimise_peak_max_pct_bad_values_are_one_line_exit_2(capsys, tmp_path, value):
    out = tmp_path / "never" / "tuning.json"
    code, stdout, err = run_cli(capsys, "optimise", "--robust", "--peak-max-pct", value, "--out", out, "--quiet")
    assert_one_line_error(code, err, "--peak-max-pct")
    assert stdout == "" and not out.parent.exists()


@pytest.mark.parametrize(
    "field, value", [("peak_command_max_fraction", 0.0), ("peak_command_max_fraction", 1.2), ("saturated_max_pct", -1)]
)
def test_optimise_refuses_bad_peak_options_before_any_work(friction_model, field, value):
    with pytest.raises(UserError, match=field):
        optimise(friction_model, RobustOptions(progress=False, **{field: value}))


def test_the_optimised_tuning_keeps_its_commanded_peak_within_the_budget(friction_model):
    """optimise --robust under the default 60 % budget (42 A) on the friction model, where the tuning made
    without it commands 45-49 A (experiments/bench_deployable.py, budget 100 %): the tuning records the
    budget, its time-domain runs (each load, and c_em switching 0 <-> 1500 at 10 Hz) command at most 42 A
    and never reach the drive limit, and the gate accepts its build there."""
    opts = RobustOptions(cems=(0.0, 1500.0), variants=((1.0, 1.0),), starts=(1.0,), max_iter=40, progress=False)
    tuning, info = optimise(friction_model, opts)
    budget = 0.6 * friction_model.bench.i_sat
    assert tuning.limits["peak_command_max_fraction"] == 0.6
    assert tuning.limits["peak_command_max_A"] == pytest.approx(budget)
    scenarios = [Scenario(c_em_N_s_m=c, duration_s=20.0, seed=0) for c in (0.0, 1500.0)]
    scenarios.append(Scenario(cem_profile=CemProfile("square", 0.0, 1500.0, 0.1), duration_s=20.0, seed=0))
    for sc in scenarios:
        m = simulate(friction_model, sc, tuning=tuning).metrics
        assert m["peak_command_A"] <= budget, (sc, m["peak_command_A"])
        assert m["saturated_pct"] == 0.0
    assert {r["case"] for r in info["peak_current"]} == {"0", "1500", "0 <-> 1500 at 10 Hz"}
    assert all(r["paper"]["peak_command_A"] > 0 for r in info["peak_current"])  # the paper tuning reported beside
    rep = gate.check(tuning, friction_model, [0.0, 1500.0])
    assert _peak_check(rep).ok and all(c.ok for c in rep.checks if "peak" in c.name or "limit" in c.name)
