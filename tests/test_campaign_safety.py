"""A campaign never deploys an edited file and never loses a recording (issue 20: U1, D2, D3, U2).

The digest is the gate: a hand-edited tuning is refused by every stage that builds or runs it, as
``run --tuning`` refuses it; every file a resumed stage reuses is checked against its recorded
SHA-256 (identified.toml too); a deleted report is made again. A stage that must be redone keeps its
earlier folder under a new name, and the stages after it are redone when what they read changed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from remsa_tune.campaign import Campaign, load_campaign
from remsa_tune.cli import main

from conftest import assert_one_line_error

FAST = """
[bench]
interface = "offline"

[[sweeps]]
duration_s = 8.0
repeats = 2

[tune]
cems = [0.0]
seeds = 1
bound = false

[verify]
cems = [0.0]
duration_s = 2.0
"""


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """One finished offline campaign (its folder is copied by each test, never changed)."""
    base = tmp_path_factory.mktemp("campaign")
    (base / "campaign.toml").write_text(FAST, encoding="utf-8")
    assert main(["campaign", str(base / "campaign.toml"), "--out", str(base / "c")]) == 0
    return base


def _copy(finished: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the finished campaign, its records naming the copy's files (as if it had run there)."""
    shutil.copy(finished / "campaign.toml", tmp_path / "campaign.toml")
    shutil.copytree(finished / "c", tmp_path / "c")
    for f in (tmp_path / "c" / "stages").glob("*/stage.json"):
        f.write_text(f.read_text(encoding="utf-8").replace(str(finished / "c"), str(tmp_path / "c")), encoding="utf-8")
    return tmp_path / "campaign.toml", tmp_path / "c"


def _stage(out: Path, name: str) -> Path:
    (d,) = [p for p in (out / "stages").iterdir() if p.name.rsplit("-", 1)[0] == name]
    return d


def _resume(capsys, toml: Path, out: Path) -> tuple[int, str]:
    capsys.readouterr()
    code = main(["campaign", str(toml), "--out", str(out)])
    return code, capsys.readouterr().err


def _edit_tuning(out: Path) -> Path:
    """pid.P x 1.5 in the finished tuning, its recorded digest left as it was (the hostile edit of U1)."""
    f = _stage(out, "tune") / "tuning.json"
    t = json.loads(f.read_text(encoding="utf-8"))
    t["pid"]["P"] *= 1.5
    f.write_text(json.dumps(t, indent=2), encoding="utf-8")
    return f


def _drop_after(out: Path, stage: str) -> None:
    """Delete the stages after ``stage`` (codegen, verify, report) and the report."""
    order = ["codegen", "verify-0-0", "report"]
    for name in order[order.index(stage) + 1 :] if stage in order else order:
        shutil.rmtree(_stage(out, name))
    (out / "report.html").unlink()


def test_an_edited_tuning_is_refused_on_resume(finished, tmp_path, capsys):
    """U1: P x 1.5 in tuning.json, the later stages deleted, resume: one line naming the file, exit 2; nothing
    is built from it and nothing runs."""
    toml, out = _copy(finished, tmp_path)
    f = _edit_tuning(out)
    _drop_after(out, "tune")
    code, err = _resume(capsys, toml, out)
    assert_one_line_error(code, err.splitlines()[-1], str(f), "changed after it was recorded")
    assert not list((out / "stages").glob("codegen-*")) and not (out / "report.html").exists()


def test_codegen_and_verify_check_the_tuning_digest_as_run_does(finished, tmp_path, capsys):
    """U1: even with the tune stage's record edited to match the edited file, codegen refuses the tuning with
    the same message as `run --tuning` ("digest ... does not match"), and nothing is built."""
    toml, out = _copy(finished, tmp_path)
    f = _edit_tuning(out)
    rec_f = _stage(out, "tune") / "stage.json"
    rec = json.loads(rec_f.read_text(encoding="utf-8"))
    rel = str(f.relative_to(out))
    import hashlib

    rec["sha256_files"][rel] = hashlib.sha256(f.read_bytes()).hexdigest()
    rec_f.write_text(json.dumps(rec), encoding="utf-8")
    _drop_after(out, "tune")
    code, err = _resume(capsys, toml, out)
    line = assert_one_line_error(code, err.splitlines()[-1], str(f), "does not match")
    # the same refusal as the rig's own command
    code2 = main(["run", "--tuning", str(f), "--duration", "1", "--log", str(tmp_path / "r.blf")])
    err2 = capsys.readouterr().err
    assert code2 == 2 and "does not match" in err2 and line.split("digest")[1][:17] == err2.split("digest")[1][:17]
    assert not list((out / "stages").glob("codegen-*/build/manifest.json")) and not (tmp_path / "r.blf").exists()


def test_an_edited_identified_file_is_refused_on_resume(finished, tmp_path, capsys):
    """U1: k_h changed in identified.toml: the resume names the file, exit 2, and the tune stage is not
    redone from the edited value."""
    toml, out = _copy(finished, tmp_path)
    f = _stage(out, "identify") / "identified.toml"
    text = f.read_text(encoding="utf-8")
    f.write_text(text.replace("k_h = ", "k_h = 1.5e13 # was ", 1), encoding="utf-8")
    tune = _stage(out, "tune")
    shutil.rmtree(tune)
    code, err = _resume(capsys, toml, out)
    assert_one_line_error(code, err.splitlines()[-1], str(f), "changed after it was recorded")
    assert not tune.exists()


def test_a_deleted_report_is_made_again(finished, tmp_path, capsys):
    toml, out = _copy(finished, tmp_path)
    (out / "report.html").unlink()
    code, err = _resume(capsys, toml, out)
    assert code == 0, err
    assert "Verification runs" in (out / "report.html").read_text(encoding="utf-8")
    assert err.count("done before, reused") == 7 and "report           running" in err  # every stage but the report


def test_a_damaged_stage_record_keeps_the_recording_beside_the_new_one(finished, tmp_path, capsys):
    """D2: sweep-1's stage.json damaged: the sweep is recorded again into a fresh folder; the earlier recording
    is kept, byte for byte, under superseded/ (never overwritten)."""
    toml, out = _copy(finished, tmp_path)
    d = _stage(out, "sweep-1")
    before = (d / "sweep.csv").read_bytes()
    (d / "stage.json").write_text("{", encoding="utf-8")
    code, err = _resume(capsys, toml, out)
    assert code == 0, err
    kept = out / "superseded" / f"{d.name}.1"
    assert (kept / "sweep.csv").read_bytes() == before and (kept / "stage.json").read_text(encoding="utf-8") == "{"
    assert json.loads((d / "stage.json").read_text(encoding="utf-8"))["key"] == d.name.rsplit("-", 1)[1]


@pytest.mark.slow  # re-tunes and re-verifies (~60 s): slow tier; the redo of a damaged stage itself is the test above
def test_later_stages_are_redone_when_what_they_read_changed(finished, tmp_path, capsys):
    """D2: the identify record's outputs changed (as after a redone identification): tune and every stage
    after it are redone, each earlier folder kept under superseded/; the sweeps are reused."""
    toml, out = _copy(finished, tmp_path)
    rec_f = _stage(out, "identify") / "stage.json"
    rec = json.loads(rec_f.read_text(encoding="utf-8"))
    rec["outputs"]["report"]["fit_pct"] = 12.5
    rec_f.write_text(json.dumps(rec), encoding="utf-8")
    code, err = _resume(capsys, toml, out)
    assert code == 0, err
    for name in ("tune", "codegen", "verify-0-0", "baseline-0-0", "report"):  # the paper baseline reads identify too
        assert f"{name:<16} its inputs changed since it finished: redone" in err, err
    assert err.count("done before, reused") == 3  # sweep-1, sweep-2, identify
    kept = sorted(p.name.rsplit("-", 1)[0] for p in (out / "superseded").iterdir())
    assert kept == ["baseline-0-0", "codegen", "report", "tune", "verify-0-0"]


def test_a_plan_over_a_campaign_keys_stages_by_content(finished, tmp_path):
    """The upstream digest does not depend on where the folder is: a copied campaign is still done."""
    toml, out = _copy(finished, tmp_path)
    camp = Campaign(load_campaign(toml), out)
    assert all(camp.record(st) is not None for st in camp.stages)
