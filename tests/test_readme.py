"""Every command the README shows is run by a test.

The commands are collected from the README itself (inline code and bash blocks that start with
``remsa-tune``, ``python3 experiments/`` or ``python3 -m``), so a command added to the README
without an entry in ``COMMANDS`` fails ``test_every_readme_command_has_a_test``, and an entry
whose command left the README fails it too. An entry says how its command is run:

* ``Run(argv)``: run here, in-process through the CLI entry point, in a fresh folder holding the
  files the README's examples name (``truth.toml``, ``tuning.json``, ``campaign.toml`` copied
  from the built-in data, ``sweep.csv`` recorded by the README's own sweep-over-CAN command).
  A synopsis row of the command table runs as one concrete instance with short durations, and
  every option the row names must exist in that command's parser.
* ``By(test)``: a test elsewhere in the suite runs it (the robust optimisation, the two-process
  twin, the live monitor in Chromium, the demo and the whole campaign, the last two under
  ``-m slow``); the test must exist and name the command.
* ``Ci(text)``: ``.ci/run`` runs it.
* ``Script(args)``: an ``experiments/`` script; its ``--help`` runs here and must list every
  option the README gives it; the whole run, with the README's arguments, is a slow test.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from remsa_tune import params as P
from remsa_tune.cli import build_parser, main
from remsa_tune.resources import data_path
from remsa_tune.tuning import Tuning

from conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
COMMAND = re.compile(r"^(remsa-tune [a-z]|python3? (-m |experiments/))")


@dataclass(frozen=True)
class Run:
    argv: tuple[str, ...]


@dataclass(frozen=True)
class By:
    test: str  # "tests/test_x.py::function" (a test or the fixture that runs the command)
    word: str  # what the function's source must name: the subcommand, or the module it runs


@dataclass(frozen=True)
class Ci:
    parts: tuple[str, ...]  # one line of .ci/run contains all of these


@dataclass(frozen=True)
class Script:
    args: tuple[str, ...] = ()


def readme_commands() -> list[str]:
    """The README's commands, in order, each once (table pipes unescaped, spaces collapsed)."""
    text = README.read_text(encoding="utf-8")
    found = re.findall(r"`([^`\n]+)`", text)
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        found += block.splitlines()
    cmds = (" ".join(c.replace("\\|", "|").split()) for c in found)
    return list(dict.fromkeys(c for c in cmds if COMMAND.match(c)))


SWEEP_CAN = ("sweep", "--interface", "virtual", "--out", "sweep.csv")
ANALYSE = ("analyse", "--cem", "0", "1500", "--json")
SIMULATE = ("simulate", "--road-class", "A", "--duration", "2", "--format", "parquet", "--plot", "--json")
SWEEP_TWIN = ("sweep", "--truth", "truth.toml", "--out", "twin.csv", "--seed", "3", "--duration", "6", "--chirp", "lin")
SWEEP_TWIN += ("--amplitude-deg", "0.4", "--f0-hz", "2", "--f1-hz", "40", "--cem", "0", "--json")
IDENTIFY = ("identify", "sweep.csv", "--validate", "twin.csv", "--cem", "0", "--structure", "auto", "--bound", "F_c=0:100", "--json")
CAPABILITY = ("capability", "--tuning", "tuning.json", "--classes", "A", "--speeds", "30", "--json")
CODEGEN = ("codegen", "tuning.json", "--out", "build/")
BUSLOAD = ("busload", "--bitrate", "1000000", "--fd", "--data-bitrate", "5000000", "--json")
RUN = ("run", "--tuning", "tuning.json", "--interface", "virtual", "--clock", "lockstep", "--cem", "0", "--duration", "2", "--json")
RTCHECK = ("rtcheck", "--seconds", "0.3", "--rt-priority", "50")
CAMPAIGN = ("campaign", "campaign.toml", "--out", "camp", "--dry-run", "--json")
REMOTE = By("tests/test_rig.py::test_twin_and_loop_as_separate_processes", "twin")
DEMO = By("tests/test_cli.py::test_demo_writes_all_figures", "demo")
INSTALL = Ci(("python3 -m pip install", '".[test]"'))  # CI installs the package with its test extras
CAMPAIGN_RUN = By("tests/test_campaign.py::test_a_killed_campaign_resumes_without_redoing_finished_stages", "campaign")
ROBUST = By("tests/test_optimise.py::robust_run", "--robust")

Entry = Run | By | Ci | Script
COMMANDS: dict[str, Entry | tuple[Entry, ...]] = {
    "python3 -m pip install . && remsa-tune demo": (INSTALL, DEMO),
    'python3 -m pip install ".[test]" && python3 -m pytest': (INSTALL, Ci(("python3 -m pytest",))),
    "python3 -m pytest -m slow": By("tests/test_readme.py::test_the_slow_suite_is_selected_by_its_marker", "slow"),
    "remsa-tune demo [--out DIR]": DEMO,
    "remsa-tune analyse [--cem N·s/m ...] [--json]": Run(ANALYSE),
    "remsa-tune simulate [scenario] [--format csv|parquet] [--plot] [--json]": Run(SIMULATE),
    "remsa-tune sweep --truth truth.toml --out sweep.csv [--seed N] [--duration S] [--chirp lin|log] "
    "[--amplitude-deg A] [--f0-hz F0] [--f1-hz F1] [--cem C] [--json]": Run(SWEEP_TWIN),
    "remsa-tune sweep --interface virtual|remote|socketcan|... [--arm] [--clock wall|lockstep] [--log PATH] "
    "--out sweep.csv [sweep options]": Run(
        ("sweep", "--interface", "virtual", "--arm", "--clock", "lockstep", "--log", "s.blf")
        + ("--out", "s.csv", "--duration", "2", "--json")
    ),
    "remsa-tune identify sweep.{csv,parquet,mat,mf4,blf,asc} [...] [--validate held] [--map STD=NAME:UNIT] [--cem N*s/m] "
    "[--structure auto] [--free/--fix/--bound] [--json]": Run(IDENTIFY),
    "remsa-tune optimise --robust [--params FILE] --out tuning.json [--truth FILE] [--json]": ROBUST,
    "remsa-tune capability [--tuning FILE] [--json]": Run(CAPABILITY),
    "remsa-tune codegen tuning.json --out build/ [--json]": Run((*CODEGEN, "--json")),
    "remsa-tune busload [--bitrate B] [--fd --data-bitrate D] [--json]": Run(BUSLOAD),
    "remsa-tune run --tuning tuning.json --interface virtual [--clock wall|lockstep] [--rt-priority N] [--cpu K] --cem 0 "
    "--duration 20 [--json]": Run(RUN),
    "remsa-tune rtcheck [--seconds 3] [--rt-priority 50]": Run(RTCHECK),
    "remsa-tune twin --interface remote --channel 127.0.0.1:54701 [--truth truth.toml] [--json]": REMOTE,
    "remsa-tune params [--json]": Run(("params", "--json")),
    "remsa-tune campaign campaign.toml [--out DIR] [--dry-run] [--scheduler ADDR] [--json]": Run(CAMPAIGN),
    "remsa-tune sweep": Run(SWEEP_CAN),
    "remsa-tune sweep --interface virtual --out sweep.csv": Run(SWEEP_CAN),
    "remsa-tune identify": Run(IDENTIFY),
    "remsa-tune demo": DEMO,
    "remsa-tune optimise --robust": ROBUST,
    "remsa-tune campaign campaign.toml": By(
        "tests/test_campaign.py::test_a_killed_campaign_resumes_without_redoing_finished_stages", "campaign"
    ),
    "remsa-tune capability": Run(CAPABILITY),
    "remsa-tune codegen tuning.json --out build/": Run(CODEGEN),
    "remsa-tune busload": Run(("busload",)),
    "remsa-tune run": Run(RUN),
    "remsa-tune rtcheck": Run(RTCHECK),
    "remsa-tune twin": REMOTE,
    "python3 -m can_remote -i virtual -c rig -H 127.0.0.1 -p 54701": By(REMOTE.test, "can_remote"),
    "remsa-tune twin --interface remote --channel 127.0.0.1:54701": REMOTE,
    "remsa-tune run --interface remote --channel 127.0.0.1:54701 --no-twin --arm --clock lockstep ...": REMOTE,
    "remsa-tune run ... --monitor [PORT]": By("tests/test_monitor.py::live", "--monitor"),
    "remsa-tune monitor run.blf [--speed 4]": By("tests/test_monitor.py::test_replay_plays_the_log_in_the_same_page", "replay"),
    "python3 experiments/identify_coverage.py --twin matched --base": Script(("--twin", "matched", "--base")),
    "python3 experiments/bench_deployable.py": Script(),
    "python3 experiments/bench_monitor.py [--clock lockstep] [--browser-nice N]": Script(("--clock", "lockstep")),
    "python3 experiments/bench_rig.py --repeats 3": Script(("--repeats", "3")),
    "python3 experiments/reproduce_paper.py": Script(),
    "python3 experiments/bench_simulate.py": Script(),
    "python3 experiments/bench_outputs.py": Script(),
    "remsa-tune params": Run(("params",)),
    "remsa-tune analyse": Run(("analyse",)),
    "remsa-tune simulate --sensor-noise 0 0 --seed N": Run(("simulate", "--sensor-noise", "0", "0", "--seed", "0")),
    "remsa-tune simulate --json": Run(("simulate", "--json")),
    'python3 -m pip install -e ".[test]"': INSTALL,  # CI installs it as a user would, not editable
    "python3 -m pytest": Ci(("python3 -m pytest",)),
}


def entries(kind: type) -> list[tuple[str, Entry]]:
    """(README command, entry) for every entry of one kind (a command with `&&` has several)."""
    return [(c, e) for c, es in COMMANDS.items() for e in (es if isinstance(es, tuple) else (es,)) if isinstance(e, kind)]


RUNS = list(dict.fromkeys(e.argv for _, e in entries(Run)))
SCRIPTS = {c.split()[1]: e for c, e in entries(Script)}


def test_every_readme_command_has_a_test():
    """Each README command has an entry, and each entry's command is still in the README."""
    cmds = readme_commands()
    assert len(cmds) >= 40, cmds  # the collector found the README's commands
    assert [c for c in cmds if c not in COMMANDS] == [], "README commands without a test"
    assert [c for c in COMMANDS if c not in cmds] == [], "entries for commands no longer in the README"


def _subparsers() -> dict:
    ap = build_parser()
    action = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
    return action.choices  # type: ignore[attr-defined]


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if c.startswith("remsa-tune ")])
def test_every_option_the_readme_names_exists(cmd):
    """Every --option a README command names is an option of that command's parser."""
    sub = _subparsers()[cmd.split()[1]]
    known = {s for a in sub._actions for s in a.option_strings}
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", cmd))
    assert named - known == set(), f"{cmd}: options not in `remsa-tune {cmd.split()[1]} --help`"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> tuple[Path, dict]:
    """The example files the README names, and the README's own sweep over CAN (sweep.csv),
    recorded once: (folder, {argv: (exit code, stdout, stderr)} of the runs done here)."""
    ws = tmp_path_factory.mktemp("readme")
    shutil.copy(data_path("truth_hot.toml"), ws / "truth.toml")
    shutil.copy(data_path("campaign_twin.toml"), ws / "campaign.toml")
    Tuning.from_params(P.nominal(), "mf", scheduled=True).write(ws / "tuning.json")
    done: dict = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(ws)
        for argv in (SWEEP_CAN, SWEEP_TWIN):  # the inputs of identify
            out, err = io.StringIO(), io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = main(list(argv))
            done[argv] = (code, out.getvalue(), err.getvalue())
    return ws, done


@pytest.mark.parametrize("argv", RUNS, ids=[" ".join(a[:2]) + ("" if len(a) < 3 else " ...") for a in RUNS])
def test_readme_command_runs(argv, workspace, tmp_path, monkeypatch, capsys):
    """The command runs to exit 0 without a traceback; --json prints one JSON document."""
    ws, done = workspace
    if argv in done:
        code, out, err = done[argv]
    else:
        for f in ws.iterdir():
            if f.is_file():
                (tmp_path / f.name).symlink_to(f)
        monkeypatch.chdir(tmp_path)
        code, out, err = run_cli(capsys, *argv)
    assert code == 0 and "Traceback" not in err, err
    if "--json" in argv:
        json.loads(out)
    CHECKS.get(argv, lambda out: None)(out)


def _seed0_fit(out: str) -> None:
    # the README's paper-reproduction table: seed 0 of Fig 8a with ideal sensors, g = 95.67 %
    assert "fit ratio g vs quarter-car stroke demand : 95.67 %" in out, out


def _busload(out: str) -> None:
    # the README: classic CAN at 1 Mbit/s with worst-case stuffing takes 77.7 % (SENSOR 46 %, DRIVE_CMD 30 %)
    assert "bus load 77.7 %" in out and " 46.0 %" in out and " 30.0 %" in out, out


CHECKS = {
    ("simulate", "--sensor-noise", "0", "0", "--seed", "0"): _seed0_fit,
    ("busload",): _busload,
}


def test_by_entries_name_tests_that_run_their_command():
    """Each By() entry names a function of the suite that exists and runs its command."""
    for cmd, e in entries(By):
        path, name = e.test.split("::")
        src = (ROOT / path).read_text(encoding="utf-8")
        funcs = {n.name: ast.get_source_segment(src, n) for n in ast.walk(ast.parse(src)) if isinstance(n, ast.FunctionDef)}
        assert name in funcs, f"{cmd}: {e.test} does not exist"
        assert e.word in (funcs[name] or ""), f"{cmd}: {e.test} does not run `{e.word}`"


def test_ci_runs_the_install_and_test_commands():
    lines = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    for cmd, e in entries(Ci):
        assert any(all(p in ln for p in e.parts) for ln in lines), f"{cmd}: .ci/run does not run {e.parts}"


def test_the_slow_suite_is_selected_by_its_marker():
    """`python3 -m pytest -m slow` selects the slow checks (collected here, not run)."""
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-m", "slow", "--collect-only", "-q", "-p", "no:cacheprovider"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    picked = [ln for ln in r.stdout.splitlines() if "::" in ln]
    assert any("test_demo_writes_all_figures" in ln for ln in picked) and len(picked) >= 3, r.stdout[-2000:]


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_experiment_scripts_accept_the_readme_options(script):
    """Each experiments/ script the README runs starts, and knows the options the README gives it."""
    r = subprocess.run([sys.executable, script, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    cmd = next(c for c, _ in entries(Script) if c.split()[1] == script)
    for opt in re.findall(r"--[a-z][a-z0-9-]*", cmd):
        assert opt in r.stdout, f"{cmd}: {opt} not in its --help"


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_experiment_scripts_run_as_the_readme_says(script):
    """The whole experiments/ run with the README's arguments: exit 0, no traceback."""
    r = subprocess.run([sys.executable, script, *SCRIPTS[script].args], cwd=ROOT, capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
