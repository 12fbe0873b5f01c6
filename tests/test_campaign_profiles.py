"""The campaign verifies the ONE build at every load and under a changing c_em (switching at 10 Hz, skyhook-like),
on a twin that is not the model (the structural variants), each run's prediction beside its measurement."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from remsa_tune.campaign import Campaign, load_campaign
from remsa_tune.cli import main

from conftest import assert_one_line_error, run_cli

CAMPAIGN = """
[bench]
interface = "offline"

[[sweeps]]
duration_s = 8.0
repeats = 2

[tune]
cems = [0.0, 1500.0]
seeds = 1
bound = false

[verify]
cems = [0.0, 1500.0]
duration_s = 2.0
"""


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "campaign.toml"
    f.write_text(text, encoding="utf-8")
    return f


def test_the_verification_has_a_stage_per_load_and_per_profile(tmp_path):
    camp = Campaign(load_campaign(_write(tmp_path, CAMPAIGN)), tmp_path / "c")
    names = [s.name for s in camp.stages]
    assert [n for n in names if n.startswith("verify-")] == ["verify-0-0", "verify-1500-0", "verify-square-0", "verify-skyhook-0"]
    assert camp.spec.verify.cem_profiles() == {"square": "square:0:1500:0.1", "skyhook": "skyhook:0:1500:0.5"}
    assert camp.spec.verify.truth == "truth_variant.toml"
    sc = camp._verify_scenario(camp.stage("verify-square-0"))
    assert sc.cem_profile is not None and sc.cem_profile.kind == "square" and sc.cem_profile.period_s == 0.1
    single = CAMPAIGN.replace("cems = [0.0, 1500.0]\nduration_s", "cems = [0.0]\nduration_s")
    one_load = Campaign(load_campaign(_write(tmp_path, single)), tmp_path)
    assert not any(n.startswith(("verify-square", "verify-skyhook")) for n in (s.name for s in one_load.stages))  # no range to switch over


@pytest.mark.parametrize(
    "text, needle",
    [('profiles = ["sine"]', "verify.profiles 'sine'"), ('truth = "no_such_truth.toml"', "no_such_truth.toml")],
)
def test_a_bad_verify_profile_or_truth_is_one_line_exit_2(tmp_path, capsys, text, needle):
    f = _write(tmp_path, CAMPAIGN + text + "\n")
    code, _, err = run_cli(capsys, "campaign", f, "--out", tmp_path / "c", "--dry-run")
    assert_one_line_error(code, err, needle)


def test_the_one_build_is_verified_under_switching_and_skyhook_c_em_on_the_variant(tmp_path, capsys):
    """The whole campaign offline: the switching and skyhook runs are the codegen stage's build driven tick by tick on
    the structural-variant twin, each with its prediction on the identified model; the report lists them."""
    f = _write(tmp_path, CAMPAIGN)
    out = tmp_path / "c"
    assert main(["campaign", str(f), "--out", str(out)]) == 0, capsys.readouterr().err
    camp = Campaign(load_campaign(f), out)
    recs = {st.name: camp.record(st) for st in camp.stages}
    for name, kind in (("verify-square-0", "square"), ("verify-skyhook-0", "skyhook")):
        o = recs[name]["outputs"]
        assert o["c_em_N_s_m"] is None and o["cem_profile"].startswith(f"{kind} 0-1500 N*s/m")
        assert "the build as deployed" in o["reason"]
        for side in ("predicted", "measured"):
            assert 0 < o[side]["rms_current_A"] and 0 < o[side]["peak_command_A"], (name, side, o[side])
            assert o[side]["fit_ratio_pct"] > 50
        assert o["measured"] != o["predicted"]  # the variant twin is not the model
    report = (out / "report.html").read_text(encoding="utf-8")
    assert "square 0-1500 N*s/m, period 0.1 s" in report and "skyhook 0-1500 N*s/m, period 0.5 s" in report
    assert "truth_variant.toml" in report and "predicted peak applied / commanded [A]" in report
    assert json.loads(json.dumps(recs["verify-square-0"]))  # the record is plain JSON
