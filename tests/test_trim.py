"""`remsa-tune tuning set`: hand trimming re-checked by the deployment gate and the robustness checks; the
trimmed tuning has its own digest and a history entry, and codegen and run accept it."""

import getpass
import json
import re
from datetime import UTC, datetime, timedelta

import pytest

from remsa_tune import params as P
from remsa_tune.rig.workflow import load_verified_tuning
from remsa_tune.tuning import Tuning, load_tuning

from conftest import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    d = tmp_path_factory.mktemp("trim")
    return Tuning.from_params(P.nominal(), "mf", scheduled=True).write(d / "tuning.json")


@pytest.fixture(scope="module")
def trimmed(original, tmp_path_factory):
    """`tuning set --tuning tuning.json pid.P=3.2 gd.p4=600 --out trimmed.json`: (exit code, stdout, stderr, path, start time)."""
    import contextlib
    import io

    from remsa_tune.cli import main

    out = tmp_path_factory.mktemp("trimmed") / "trimmed.json"
    t0 = datetime.now(UTC).replace(microsecond=0)
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        code = main(["tuning", "set", "--tuning", str(original), "pid.P=3.2", "gd.p4=600", "--out", str(out)])
    return code, o.getvalue(), e.getvalue(), out, t0


def test_trim_writes_a_new_digest_and_a_history_entry(original, trimmed):
    code, out, err, path, t0 = trimmed
    assert code == 0, err
    orig, new = load_tuning(original), load_verified_tuning(path)  # its digest is its own
    assert new.pid["P"] == 3.2 and new.gd["p4"] == 600.0 and new.digest() != orig.digest()
    assert {k: v for k, v in new.pid.items() if k != "P"} == {k: v for k, v in orig.pid.items() if k != "P"}
    raw = json.loads(path.read_text())
    assert raw["digest"] == new.digest()
    (h,) = raw["history"]
    assert h["changed"] == {"pid.P": {"from": orig.pid["P"], "to": 3.2}, "gd.p4": {"from": orig.gd["p4"], "to": 600.0}}
    assert h["by"] == getpass.getuser() and h["from_digest"] == orig.digest() and h["to_digest"] == new.digest()
    at = datetime.fromisoformat(h["at"])
    assert at.utcoffset() == timedelta(0) and t0 <= at <= datetime.now(UTC)
    # the printed change in g, RMS and peak current at every load the gate checked
    lines = out.splitlines()
    assert "pid.P 3 -> 3.2" in lines[0] and "gd.p4 613 -> 600" in lines[0] and "gate passed" in lines[0]
    rows = [re.findall(r"[-+]?\d+(?:\.\d+)?", ln) for ln in lines[2:6]]  # load, g, its change, RMS, ..., peak, ...
    assert [r[0] for r in rows] == ["0", "500", "1000", "1500"] and all(len(r) == 7 for r in rows)
    fig = raw["achieved"]["figures"]
    for r in rows:
        assert float(r[1]) == pytest.approx(fig[r[0]]["fit_ratio_pct"], abs=0.005)
        assert float(r[3]) == pytest.approx(fig[r[0]]["rms_current_A"], abs=0.005)
        assert float(r[5]) == pytest.approx(fig[r[0]]["peak_current_A"], abs=0.005)
    assert any(float(r[2]) != 0.0 for r in rows)  # the trim changed g
    assert raw["achieved"]["gate"]["ok"] is True
    assert any(c["name"].startswith("least pole damping (k_h x1.1") for c in raw["achieved"]["gate"]["checks"])


def test_codegen_and_run_accept_the_trimmed_tuning(trimmed, tmp_path, capsys):
    path = trimmed[3]
    code, out, err = run_cli(capsys, "codegen", path, "--out", tmp_path / "b", "--json")
    assert code == 0, err
    assert json.loads(out)["manifest"]["tuning_digest"] == load_tuning(path).digest()
    argv = ["run", "--tuning", path, "--interface", "virtual", "--channel", "remsa-test-trim", "--duration", "0.2"]
    code, out, err = run_cli(capsys, *argv, "--log", tmp_path / "r.blf", "--build", tmp_path / "b", "--json")
    assert code == 0, err
    assert json.loads(out)["reason"] == "completed"


def test_a_trim_of_a_trim_keeps_the_history(trimmed, tmp_path, capsys):
    path = trimmed[3]
    code, _, err = run_cli(capsys, "tuning", "set", path, "pid.D=0.031", "--out", tmp_path / "t2.json", "--json")
    assert code == 0, err
    hist = json.loads((tmp_path / "t2.json").read_text())["history"]
    assert [list(h["changed"]) for h in hist] == [["pid.P", "gd.p4"], ["pid.D"]]
    assert hist[1]["from_digest"] == hist[0]["to_digest"]


def test_the_positional_tuning_is_the_same_as_tuning(original, trimmed, tmp_path, capsys):
    """`tuning set TUNING ...` (the older spelling) trims the same controller as `--tuning TUNING ...`."""
    code, _, err = run_cli(capsys, "tuning", "set", original, "pid.P=3.2", "gd.p4=600", "--out", tmp_path / "t.json")
    assert code == 0, err
    assert load_verified_tuning(tmp_path / "t.json").digest() == load_verified_tuning(trimmed[3]).digest()


@pytest.mark.parametrize(
    "argv, needles",
    [
        (("--tuning", "{o}", "{t}", "pid.P=3.2"), ["tuning set: two tunings", "and --tuning", "give one"]),
        (("pid.P=3.2",), ["tuning set: the following arguments are required: TUNING or --tuning FILE"]),
        (("--tuning", "{o}", "{o}"), ["tuning set: the following arguments are required: NAME=VALUE"]),
        (("--tuning", "", "pid.P=3.2"), ["argument --tuning: an empty path"]),
    ],
)
def test_two_tunings_or_none_are_refused_in_one_line(argv, needles, original, trimmed, tmp_path, capsys):
    out = tmp_path / "t.json"
    args = [a.replace("{o}", str(original)).replace("{t}", str(trimmed[3])) for a in argv]
    code, stdout, err = run_cli(capsys, "tuning", "set", *args, "--out", out)
    assert_one_line_error(code, err, *needles)
    assert stdout == "" and not out.exists()


def test_a_trim_that_makes_the_loop_unstable_is_refused_by_the_gate(original, tmp_path, capsys):
    out = tmp_path / "bad.json"
    code, stdout, err = run_cli(capsys, "tuning", "set", original, "pid.P=15", "--out", out)
    assert code == 1, err
    (line,) = err.splitlines()
    assert "trim refused by the deployment gate" in line and "unstable poles" in line and "at c_em = 0 N*s/m" in line
    assert "Traceback" not in err and not out.exists()


@pytest.mark.parametrize(
    "change, needles",
    [
        ("pid.X=3", ["unknown name 'pid.X'"]),
        ("bench.k_h=2e13", ["unknown name 'bench.k_h'"]),
        ("pid.P=-3", ["pid.P", "must be >= 0"]),
        ("gd.p4=1e300", ["gd.p4"]),
        ("pid.P=nan", ["pid.P", "finite"]),
        ("gp.c_em_N_s_m=-1", ["gp.c_em_N_s_m", "must be 0 to"]),
        ("pid.P", ["expected NAME=VALUE"]),
        ("pid.P=three", ["'three' is not a number"]),
    ],
)
def test_bad_trims_are_refused_in_one_line(change, needles, original, tmp_path, capsys):
    out = tmp_path / "t.json"
    code, _, err = run_cli(capsys, "tuning", "set", original, change, "--out", out)
    assert_one_line_error(code, err, *needles)
    assert not out.exists()


def test_a_hand_edited_tuning_is_not_trimmed(original, tmp_path, capsys):
    """tuning set starts from a verified tuning: a file edited by hand (digest no longer its own) is refused."""
    d = json.loads(original.read_text())
    d["pid"]["P"] = 9.0
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(d))
    code, _, err = run_cli(capsys, "tuning", "set", edited, "pid.P=3.2", "--out", tmp_path / "t.json")
    assert_one_line_error(code, err, "digest")
