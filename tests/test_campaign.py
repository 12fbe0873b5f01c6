"""remsa-tune campaign: the file, the plan, the stages, resuming after a kill, the report."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from remsa_tune.campaign import Campaign, load_campaign
from remsa_tune.cli import main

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


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "campaign.toml"
    f.write_text(text, encoding="utf-8")
    return f


@pytest.mark.parametrize(
    "text, needle",
    [
        ("[bench]\ninterface = 3\n", "[bench]: 'interface' = 3 is not a valid str"),
        ("[benchh]\n", "unknown table 'benchh'"),
        ("[bench]\nspeed = 1\n", "[bench]: unknown key 'speed'"),
        ('[[sweeps]]\nchirp = "sine"\n', "sweeps[0].chirp 'sine' unknown"),
        ("[[sweeps]]\nf0_hz = 30.0\nf1_hz = 1.0\n", "need 0 < f0_hz < f1_hz"),
        ("[tune]\ncems = [-1.0]\n", "tune.cems must list loads >= 0"),
        ("[verify]\nseeds = []\n", "verify.seeds must list 1 to 100 seeds"),
        ('[bench]\nclock = "fast"\n', "bench.clock 'fast' unknown"),
        ("not toml = = 1\n", "not a readable TOML campaign file"),
        ("[targets]\ng = 95\n", "[targets]: unknown key 'g'"),
        ("[targets]\nfit_ratio_min_pct = 120\n", "[targets]: fit_ratio_min_pct = 120.0: must be a number from"),
        ('[targets]\nrms_current_max_A = "low"\n', "[targets]: 'rms_current_max_A' = 'low' is not a number"),
    ],
)
def test_bad_campaign_files_are_one_line_exit_2(tmp_path, capsys, text, needle):
    f = _write(tmp_path, text)
    assert main(["campaign", str(f), "--out", str(tmp_path / "c"), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and str(f) in err[0]
    assert not (tmp_path / "c").exists()


def test_stage_keys_follow_their_inputs(tmp_path):
    a = Campaign(load_campaign(_write(tmp_path, FAST)), tmp_path / "c")
    b = Campaign(load_campaign(_write(tmp_path, FAST.replace("duration_s = 2.0", "duration_s = 3.0"))), tmp_path / "c")
    keys_a, keys_b = ({s.name: s.key for s in c.stages} for c in (a, b))
    assert [s.name for s in a.stages] == ["sweep-1", "sweep-2", "identify", "tune", "codegen", "verify-0-0", "baseline-0-0", "report"]
    assert all(keys_a[n] == keys_b[n] for n in ("sweep-1", "sweep-2", "identify", "tune", "codegen"))
    assert keys_a["verify-0-0"] != keys_b["verify-0-0"] and keys_a["report"] != keys_b["report"]


def test_dry_run_plans_with_predicted_current_and_moves_nothing(tmp_path, capsys):
    f = _write(tmp_path, FAST)
    assert main(["campaign", str(f), "--out", str(tmp_path / "c"), "--dry-run", "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)["plan"]
    assert [r["stage"] for r in plan][:2] == ["sweep-1", "sweep-2"] and not any(r["done"] for r in plan)
    moving = [r for r in plan if r["stage"].startswith(("sweep-", "verify-"))]
    assert all(0 < r["predicted_rms_current_A"] < r["predicted_peak_current_A"] < 70 and r["feasible"] for r in moving)
    assert not (tmp_path / "c" / "stages").exists()


def test_a_killed_campaign_resumes_without_redoing_finished_stages(tmp_path, capsys):
    f = _write(tmp_path, FAST)
    out = tmp_path / "c"
    proc = subprocess.Popen(
        [sys.executable, "-m", "remsa_tune.cli", "campaign", str(f), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.time() + 300
    try:
        while time.time() < deadline and not list(out.glob("stages/identify-*/stage.json")):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finished = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("stages/*/stage.json")}
    assert any(n.startswith("identify-") for n in finished) and not any(n.startswith("report-") for n in finished)
    assert main(["campaign", str(f), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    for name in finished:
        stage = name.rsplit("-", 1)[0]
        assert f"{stage:<16} done before, reused" in err, err
        assert (out / "stages" / name / "stage.json").stat().st_mtime_ns == finished[name]  # not redone
    report = (out / "report.html").read_text(encoding="utf-8")
    assert "Verification runs" in report and "data:image/png;base64," in report and "http" not in report.split("<body>")[1]
    _assert_report_opens_with_the_verdict(report, out)
    # a third call finds everything done
    assert main(["campaign", str(f), "--out", str(out)]) == 0
    assert capsys.readouterr().err.count("done before, reused") == 8


def _assert_report_opens_with_the_verdict(report: str, out: Path) -> None:
    """The summary box (deployable or not, why, what changed) comes first, then the verdict; the paper
    tuning's measured g stands beside the optimised one; the runs are said to be on the twin; units,
    a date and the bench ID; no nan anywhere."""
    import re

    from remsa_tune.campaign import Campaign, load_campaign
    from remsa_tune.campaign_report import campaign_verdict

    body = report.split("<body>")[1]
    first = body.index("<div class='box ")
    assert first < body.index("<h2>1. Verdict") < body.index("<h2>2. Verification runs on the twin")
    assert re.search(r"<h2>(NOT )?DEPLOYABLE</h2>", body) and "What changed against the paper's tuning" in body
    assert "on the digital twin" in body and "on the bench" not in body
    text = re.sub(r'src="data:[^"]*"', "", body)  # the page without its embedded figures
    assert not re.search(r"\bnan\b", text, re.IGNORECASE) and "value (SI)" not in text
    assert re.search(r"\d{4}-\d{2}-\d{2} \d{2}:\d{2} UTC; bench ID", body)
    assert "<th>unit</th>" in body and "paper g [%]" in body and "optimised g [%]" in body
    camp = Campaign(load_campaign(out.parent / "campaign.toml"), out)
    recs = {st.name: camp.record(st) for st in camp.stages}
    v = campaign_verdict(recs, camp.spec.targets.resolved(70.0))
    assert ("<h2>DEPLOYABLE</h2>" in body) == (v["pass"] and recs["codegen"]["outputs"]["gate"]["ok"])
    base = recs["baseline-0-0"]["outputs"]
    assert f"{base['measured']['fit_ratio_pct']:.1f}" in body  # the paper tuning measured on the same bench


def _finished_sweep(tmp_path: Path):
    """A campaign folder whose sweep-1 stage has finished (its record and recording written by hand)."""
    from remsa_tune.campaign import _file_digest

    camp = Campaign(load_campaign(_write(tmp_path, FAST)), tmp_path / "c")
    st = camp.stage("sweep-1")
    d = camp.stage_dir(st)
    d.mkdir(parents=True)
    sweep = d / "sweep.csv"
    sweep.write_text("time_s,theta_ref_deg\n0,0\n", encoding="utf-8")
    rec = {"name": st.name, "key": st.key, "outputs": {"sweep": str(sweep), "sha256": _file_digest(sweep)}}
    (d / "stage.json").write_text(json.dumps(rec), encoding="utf-8")
    return camp, d, sweep


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda d, s: s.write_text("time_s,theta_ref_deg\n0,1\n", encoding="utf-8"), "was changed after it was recorded"),
        (lambda d, s: s.unlink(), "is missing"),
        (
            lambda d, s: (d / "stage.json").write_text(
                json.dumps({**json.loads((d / "stage.json").read_text()), "outputs": {"sweep": "/elsewhere/sweep.csv"}})
            ),
            "outside",
        ),
    ],
    ids=["recording-edited", "recording-deleted", "record-points-elsewhere"],
)
def test_resuming_over_a_damaged_finished_stage_is_refused(tmp_path, capsys, damage, needle):
    """A finished stage whose files were edited, deleted or are not in the folder: one line naming the
    stage folder, exit 2; nothing reruns over it (a recording is never silently replaced or reused)."""
    camp, d, sweep = _finished_sweep(tmp_path)
    assert camp.record(camp.stage("sweep-1")) is not None  # intact: done
    damage(d, sweep)
    assert main(["campaign", camp.spec.source, "--out", str(camp.folder), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(d) in err[0] and "stage sweep-1 finished" in err[0] and needle in err[0], err


@pytest.mark.parametrize(
    "text", ["[]", '{"key": 1}', "{", '{"key": "KEY", "outputs": "x"}'], ids=["list", "wrong-key", "not-json", "outputs-text"]
)
def test_a_stage_record_that_is_not_one_is_not_done(tmp_path, text):
    """A stage.json that is not a finished record of this stage (a list, another key, half JSON): the stage is
    not done and runs again, without a traceback."""
    camp, d, _ = _finished_sweep(tmp_path)
    (d / "stage.json").write_text(text.replace("KEY", camp.stage("sweep-1").key), encoding="utf-8")
    assert camp.record(camp.stage("sweep-1")) is None
