"""One artefact from the tuning to the bench: the tuning carries its model, one build serves every load and
a c_em that changes every tick, and the rig sends that c_em in REMSA_CMD and feeds it to the step."""

from __future__ import annotations

import dataclasses
import json
import threading

import can
import numpy as np
import pytest

from remsa_tune import params as P
from remsa_tune import twin
from remsa_tune.cem_profile import CemProfile
from remsa_tune.codegen.build import generate
from remsa_tune.resources import data_path
from remsa_tune.rig.can_io import codecs
from remsa_tune.sim.simulate import Scenario, simulate
from remsa_tune.tuning import Tuning, load_tuning
from remsa_tune.verify import drive_build

from conftest import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def identified() -> P.Params:
    """A parameter set that is not the nominal one (the hot twin's bench at its oil temperature, 40 N friction, 0.2 ms
    lag; no [twin] table, so a twin of it is this plant): what identify writes."""
    eff = twin.effective_params(P.load_params(data_path("truth_hot.toml")))
    return dataclasses.replace(eff, twin=None).replace("identified", tau_drive=2e-4)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory, identified):
    folder = tmp_path_factory.mktemp("one_build")
    # the paper tuning's friction feed-forward commands about 46 A on this 40 N plant, over the gate's 60 %
    # default for a tuning without limits of its own (tests/test_peak_constraint.py): this tuning states
    # the budget it is held to, 90 % of i_sat, so that these tests exercise the model it carries
    paper = Tuning.from_params(identified, "mf", scheduled=True)
    stated = paper.with_values(limits={"peak_command_max_fraction": 0.9, "saturated_max_pct": 0.01})
    return stated.write(folder / "tuning.json"), folder


def test_tuning_carries_its_whole_model_under_its_digest(tuned, identified):
    path, _ = tuned
    t = load_tuning(path)
    assert t.carried_params().as_dict() == identified.as_dict()
    d = json.loads(path.read_text())
    d["model"]["params"]["quarter_car"]["m_s"] *= 1.1  # any part of the model, not only G_p's bench
    edited = path.with_name("edited.json")
    edited.write_text(json.dumps(d))
    assert load_tuning(edited).digest() != t.digest()


def test_a_model_key_added_later_keeps_the_digest_of_a_tuning_without_it(tuned, identified, tmp_path):
    """The pump leakage C_l (eq 2) came after tunings were written: at 0, the value they all had, a tuning
    leaves it out of its file, so a file written before it has the digest a tuning made now gets; a
    leaking model carries its C_l under the digest, and reads back with it."""
    path, _ = tuned
    d = json.loads(path.read_text())
    assert "C_l" not in d["gp"]["params"] and "C_l" not in d["model"]["params"]["bench"]
    t = load_tuning(path)
    assert t.carried_params().bench.C_l == 0.0 and t.digest() == d["digest"]
    leaking = Tuning.from_params(identified.replace("leaking", C_l=6.7e-13), "mf", scheduled=True)
    back = load_tuning(leaking.write(tmp_path / "leaking.json"))
    assert back.carried_params().bench.C_l == 6.7e-13 and back.model["C_l"] == 6.7e-13
    assert back.digest() == leaking.digest() != Tuning.from_params(identified, "mf", scheduled=True).digest()


def test_codegen_without_params_builds_the_tuning_model(tuned, identified, capsys):
    path, folder = tuned
    code, out, err = run_cli(capsys, "codegen", path, "--out", folder / "build")
    assert code == 0, err
    man = json.loads((folder / "build" / "manifest.json").read_text())
    for k in ("k_h", "c_h", "F_c", "tau_drive"):
        assert man["parameters"][k] == pytest.approx(identified[k], rel=1e-12), k
    assert man["model"]["carried_by_tuning"] is True and man["scheduled"] is True
    assert "model:" in out and "the model the tuning carries" in out and "scheduled on the c_em of each tick" in out


def test_codegen_refuses_params_that_are_not_the_tuning_model(tuned, capsys):
    path, folder = tuned
    out_dir = folder / "refused"
    code, _, err = run_cli(capsys, "codegen", path, "--out", out_dir, "--params", data_path("nominal.toml"))
    assert_one_line_error(code, err, "--params", "not the model tuning", "--plant-differs")
    assert not out_dir.exists()


def test_codegen_with_plant_differs_says_so_in_the_manifest(tuned, capsys):
    path, folder = tuned
    code, out, err = run_cli(
        capsys, "codegen", path, "--out", folder / "differs", "--params", data_path("nominal.toml"), "--plant-differs", "--override-gate"
    )
    assert code == 0, err
    man = json.loads((folder / "differs" / "manifest.json").read_text())
    assert man["model"]["carried_by_tuning"] is False and "differs" in out


@pytest.mark.parametrize(
    "spec, needle",
    [("square:0:1500", "square:LOW:HIGH:PERIOD_S"), ("square:0:99999:0.1", "REMSA_CMD range"), ("skyhook:0:1500:0", "period_s")],
)
def test_a_bad_cem_profile_is_one_line(spec, needle, capsys, tmp_path):
    code, _, err = run_cli(capsys, "simulate", "--cem-profile", spec, "--duration", "0.1", "--out", tmp_path / "o")
    assert_one_line_error(code, err, needle)


def test_cem_profile_samples():
    Ts = 2.5e-4
    sq = CemProfile.parse("square:0:1500:0.1").samples(800, Ts)
    assert sq[0] == 0 and sq[199] == 0 and sq[200] == 1500 and sq[399] == 1500 and sq[400] == 0
    sky = CemProfile.parse("skyhook:0:1500:0.5").samples(2000, Ts)
    assert sky.min() >= 0 and sky.max() <= 1500 and sky[0] == pytest.approx(750)


def test_one_build_on_the_twin_matches_per_load_builds(tuned, identified, tmp_path):
    """The deployed step on a plant that is not the model (the twin's truth, driven tick by tick): the one build
    equals a build designed at the load, at every load."""
    path, _ = tuned
    t = load_tuning(path)
    truth = P.load_params(data_path("truth_hot.toml")).replace("test truth", tau_drive=2e-4)
    one = generate(t, identified, tmp_path / "one", force=True).folder
    for c in (750.0, 1500.0):
        per_load = generate(t.with_values(scheduled=False, gp_cem=c), identified, tmp_path / f"at{c:g}", force=True).folder
        sc = Scenario(c_em_N_s_m=c, duration_s=2.0)
        a, b = drive_build(one, truth, sc), drive_build(per_load, truth, sc)
        assert a["stable"] and b["stable"]
        assert abs(a["fit_ratio_pct"] - b["fit_ratio_pct"]) <= 0.2, (c, a["fit_ratio_pct"], b["fit_ratio_pct"])


def test_the_switching_c_em_is_sent_and_followed(tuned, tmp_path, capsys):
    """run with a square-wave c_em on one build: REMSA_CMD carries both levels (seen by a second listener on the
    bus), and the run's g is within 0.3 points of simulate with the same profile, model and seed."""
    path, _ = tuned
    channel = "remsa-test-cem-profile"
    seen, stop = [], threading.Event()
    rem = codecs()["REMSA_CMD"]
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)

    def listen():
        while not stop.is_set():
            m = listener.recv(0.05)
            if m is not None and m.arbitration_id == rem.frame_id:
                seen.append(rem.decode(m.data)["REM_Damping"])

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        argv = ["run", "--tuning", path, "--interface", "virtual", "--channel", channel, "--duration", "1", "--seed", "3"]
        code, out, err = run_cli(capsys, *argv, "--cem-profile", "square:0:1500:0.1", "--log", tmp_path / "sq.blf", "--json")
    finally:
        stop.set()
        th.join(1)
        listener.shutdown()
    assert code == 0, err
    rep = json.loads(out)
    assert {0.0, 1500.0} <= set(np.round(seen, 1))
    t = load_tuning(path)
    sim = simulate(t.carried_params(), Scenario(cem_profile=CemProfile.parse("square:0:1500:0.1"), duration_s=1.0, seed=3), tuning=t)
    assert rep["fit_ratio_pct"] == pytest.approx(sim.metrics["fit_ratio_pct"], abs=0.3)
