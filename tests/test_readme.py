"""Every command the README and the docs/ pages show is run by a test, or said not to be runnable here.

The commands are collected from README.md and every docs/*.md page (inline code, and the lines of
fenced blocks marked ``bash``/``sh``/``console`` or unmarked, that start with ``remsa-tune``,
``python3 experiments/`` or ``python3 -m``), so a command added to a page without an entry in
``COMMANDS`` fails ``test_every_documented_command_has_an_entry``, and an entry whose command left
every page fails it too. An entry says how its command is run:

* ``Run(argv)``: run here, in-process through the CLI entry point, in a fresh folder holding the
  files the examples name (``truth.toml``, ``tuning.json``, ``campaign.toml`` copied from the
  built-in data, ``data/`` the built-in data folder, ``sweep.csv`` and ``held.csv`` recorded by the
  README's walkthrough). Its argv must be the command's subcommand; a command that is not a
  synopsis (no ``[``, ``|``, ``{`` or ``...``) must be run with every option it names. A synopsis
  row runs as one concrete instance, and every option it names must exist in the parser.
* ``Slow(argv, code, needle)``: the same, in the slow tier (``-m slow``): a run too long for the
  default suite; ``code`` and ``needle`` are the exit code and the stderr the docs report.
* ``By(test, via)``: a test elsewhere in the suite runs it. The named function must exist, be
  collected by pytest (a fixture: a collected test of its file must use it), and the string
  literals of its body (and of the ``via`` functions of the same file it runs the command through)
  must hold the command's subcommand and each ``--option`` the command names. Several ``By`` of
  one command must hold them together.
* ``Walk()``: a command of the README walkthrough, run as written by the slow
  ``test_the_walkthrough_runs_as_written``, which reads the commands from the README itself.
* ``Ci(parts)``: ``.ci/run`` runs it.
* ``Tier(expr, path)``: a pytest selection; checked on the suite's collection (one
  ``--collect-only`` for the whole file, with the markers of every test).
* ``Script(args)``: an ``experiments/`` script; its ``--help`` runs here and must list every
  option the docs give it; the whole run, with the docs' arguments, is a slow test.
* ``NotHere(reason)``: cannot be run by the suite, and why.

The README's walkthrough is checked twice: its first two steps (sweeps and identify, whose inputs
are the walkthrough's own) print, here, every output line the README shows (times masked); the
slow ``test_the_walkthrough_runs_as_written`` runs all five steps in one folder, as written, and
checks every output line of each.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import re
import shlex
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

from remsa_tune import params as P
from remsa_tune.cli import build_parser, main
from remsa_tune.resources import data_path
from remsa_tune.tuning import Tuning

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
COMMAND = re.compile(r"^(remsa-tune [a-z]|python3? (-m |experiments/))")
SHELL_FENCES = {"", "bash", "sh", "console", "shell"}


PREVIEW_CHAIN = "tests/test_preview.py::test_the_preview_chain_optimise_simulate_codegen_run_as_a_user_runs_it"


@dataclass(frozen=True)
class Run:
    argv: tuple[str, ...]


@dataclass(frozen=True)
class Slow:
    argv: tuple[str, ...]
    code: int = 0
    needle: str = ""


@dataclass(frozen=True)
class By:
    test: str  # "tests/test_x.py::function": a collected test, or a fixture a collected test of that file uses
    via: tuple[str, ...] = ()  # functions of the same file the test runs the command through


@dataclass(frozen=True)
class Walk:
    """A command of the README walkthrough, run as written by the slow test_the_walkthrough_runs_as_written
    (which reads its commands from the README itself)."""


@dataclass(frozen=True)
class Ci:
    parts: tuple[str, ...]  # one line of .ci/run contains all of these


@dataclass(frozen=True)
class Tier:
    expr: str | None  # the -m expression (None: the default, "not slow" from pyproject.toml)
    path: str = ""  # a test file given by name


@dataclass(frozen=True)
class Script:
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class NotHere:
    reason: str


def page_commands(path: Path) -> list[str]:
    """One page's commands, in order, each once (table pipes unescaped, spaces collapsed)."""
    found: list[str] = []
    fence: str | None = None  # the language of the open fenced block
    for line in path.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^\s*```\s*([\w-]*)", line)
        if m:
            fence = None if fence is not None else m.group(1)
            continue
        if fence is None:
            found += re.findall(r"`([^`\n]+)`", line)
        elif fence in SHELL_FENCES:
            found.append(line)
    cmds = (" ".join(c.replace("\\|", "|").split()) for c in found)
    return list(dict.fromkeys(c for c in cmds if COMMAND.match(c)))


def documented_commands() -> dict[str, list[str]]:
    """{command: [the pages that show it]} over the README and docs/."""
    out: dict[str, list[str]] = {}
    for page in PAGES:
        for c in page_commands(page):
            out.setdefault(c, []).append(page.relative_to(ROOT).as_posix())
    return out


# ---------------------------------------------------------------- the entries

SWEEP1 = ("sweep", "--out", "sweep.csv", "--seed", "1")  # the walkthrough's sweeps (inputs of its identify)
SWEEP2 = ("sweep", "--out", "held.csv", "--seed", "2")
IDENTIFY = ("identify", "sweep.csv", "--validate", "held.csv", "--out", "ident")
CODEGEN = ("codegen", "tuning.json", "--out", "build/")
RUN_WALK = ("run", "--tuning", "tuning.json", "--interface", "virtual", "--clock", "lockstep", "--duration", "5")
SWEEP_CAN = ("sweep", "--interface", "virtual", "--out", "sweep.csv")
ANALYSE = ("analyse", "--cem", "0", "1500", "--json")
SIMULATE = ("simulate", "--road-class", "A", "--duration", "2", "--format", "parquet", "--plot", "--json")
SWEEP_TWIN = ("sweep", "--truth", "truth.toml", "--out", "twin.csv", "--seed", "3", "--duration", "6", "--chirp", "lin")
SWEEP_TWIN += ("--amplitude-deg", "0.4", "--f0-hz", "2", "--f1-hz", "40", "--cem", "0", "--json")
IDENTIFY_SYN = ("identify", "twin.csv", "--cem", "0", "--structure", "base", "--bound", "F_c=0:100", "--json")
CAPABILITY = ("capability", "--tuning", "tuning.json", "--classes", "A", "--speeds", "30", "--json")
BUSLOAD = ("busload", "--bitrate", "1000000", "--fd", "--data-bitrate", "5000000", "--json")
RUN = ("run", "--tuning", "tuning.json", "--interface", "virtual", "--clock", "lockstep", "--cem", "0", "--duration", "2", "--json")
RTCHECK = ("rtcheck", "--seconds", "0.3", "--rt-priority", "50")
CAMPAIGN = ("campaign", "campaign.toml", "--out", "camp", "--dry-run", "--json")
REMOTE = By("tests/test_rig.py::test_twin_and_loop_as_separate_processes", via=("_remote_server", "_twin_process"))
DEMO = By("tests/test_cli.py::test_demo_writes_all_figures")
INSTALL = Ci(("python3 -m pip install", '".[test]"'))  # CI installs the package with its test extras
CAMPAIGN_RUN = By("tests/test_campaign.py::test_a_killed_campaign_resumes_without_redoing_finished_stages")
ROBUST = By("tests/test_optimise.py::robust_run")
WALK = Walk()
REPLAY = By("tests/test_monitor.py::test_replay_plays_the_log_in_the_same_page", via=("_cli_and_chromium",))
MDF = "tests/test_mdf_log.py::"
TRIM = By("tests/test_trim.py::trimmed")
TRIMMED_DEPLOYED = By("tests/test_trim.py::test_codegen_and_run_accept_the_trimmed_tuning")
FMU = By("tests/test_codegen_fmu.py::fmu_build")
CANOPEN = By("tests/test_canopen.py::test_sigkill_of_the_loop_the_twin_drive_stops_its_current_within_its_timeout")
VARIANT_SWEEP = ("sweep", "--truth", "data/truth_variant.toml", "--out", "sv30.csv", "--duration", "30")

Entry = Run | Slow | By | Walk | Ci | Tier | Script | NotHere
COMMANDS: dict[str, Entry | tuple[Entry, ...]] = {
    # README: quickstart, test tiers, walkthrough, command table
    "python3 -m pip install . && remsa-tune demo": (INSTALL, DEMO),
    'python3 -m pip install ".[test]" && python3 -m pytest': (INSTALL, Ci(("python3 -m pytest",))),
    'python3 -m pytest -m "not slow and not heavy"': Tier("not slow and not heavy"),
    "python3 -m pytest": (Ci(("python3 -m pytest",)), Tier(None)),
    "python3 -m pytest -m slow": Tier("slow"),
    "remsa-tune sweep --out sweep.csv --seed 1": Run(SWEEP1),
    "remsa-tune sweep --out held.csv --seed 2": Run(SWEEP2),
    "remsa-tune identify sweep.csv --validate held.csv --out ident": Run(IDENTIFY),
    "remsa-tune optimise --robust --params ident/identified.toml --out tuning.json": WALK,
    "remsa-tune codegen tuning.json --out build/": Run(CODEGEN),
    "remsa-tune run --tuning tuning.json --interface virtual --clock lockstep --duration 5": Run(RUN_WALK),
    "remsa-tune campaign campaign.toml": CAMPAIGN_RUN,
    "remsa-tune demo": DEMO,
    "remsa-tune analyse": Run(("analyse",)),
    "remsa-tune simulate": Run(SIMULATE),
    "remsa-tune sweep": Run(SWEEP_CAN),
    "remsa-tune identify": Run(IDENTIFY),
    "remsa-tune optimise --robust": ROBUST,
    "remsa-tune capability": Run(CAPABILITY),
    "remsa-tune tuning set": TRIM,
    "remsa-tune busload": Run(("busload",)),
    "remsa-tune run": Run(RUN),
    "remsa-tune twin": REMOTE,
    "remsa-tune rtcheck": Run(RTCHECK),
    "remsa-tune monitor run.blf": REPLAY,
    # docs/canopen.md: the loop and the twin over CANopen, as separate processes on python-can-remote (127.0.0.1)
    "remsa-tune run --tuning tuning.json --transport canopen --eds data/remsa_drive.eds --interface virtual": CANOPEN,
    "remsa-tune run --transport canopen": CANOPEN,
    "remsa-tune twin --transport canopen --eds data/remsa_drive.eds --interface remote --channel 127.0.0.1:54701": CANOPEN,
    # docs/identify.md
    "python experiments/identify_coverage.py [--duration 10] [--fc 0,40,80]": Script(("--duration", "10", "--fc", "0,40,80")),
    "python experiments/identify_coverage.py --duration 6": Script(("--duration", "6")),
    "python experiments/identify_coverage.py --json cov.json": Script(("--json", "cov.json")),
    "remsa-tune identify sweep.csv --out A --force --quiet": Run(("identify", "sweep.csv", "--out", "A", "--force", "--quiet")),
    "python3 experiments/bench_identify_speed.py --repeats 3": Script(("--repeats", "3")),
    # docs/monitor.md
    "python experiments/bench_monitor.py --duration 10 --repeats 3": Script(("--duration", "10", "--repeats", "3")),
    "python3 experiments/bench_monitor.py --page-only --repeats 4 --baseline-ref 75f5dad": Script(
        ("--page-only", "--repeats", "4", "--baseline-ref", "75f5dad")
    ),
    "remsa-tune monitor run.blf [--speed X] [--port P] [--exit-at-end]": (
        REPLAY,
        By("tests/test_monitor.py::test_replay_of_a_missing_log_is_a_one_line_error"),
    ),
    # docs/preview.md: a robust optimisation with the lead scan (minutes): the slow tier
    "remsa-tune optimise --robust --compensation preview --out preview.json": Slow(
        ("optimise", "--robust", "--compensation", "preview", "--out", "preview.json"), 0, "preview"
    ),
    "remsa-tune optimise --robust --compensation preview --seeds 1 --no-bound --out preview.json": Slow(
        ("optimise", "--robust", "--compensation", "preview", "--seeds", "1", "--no-bound", "--out", "preview.json"), 0, "preview"
    ),
    "python3 experiments/bench_preview.py --tuning mf.json --seeds 3 --duration 20 --scan-duration 4 --bound": Script(
        ("--tuning", "mf.json", "--seeds", "3", "--duration", "20", "--scan-duration", "4", "--bound")
    ),
    "python3 experiments/bench_preview.py --tuning mf.json --seeds 3 --duration 10 --lead-ms 2 --rho 1e-9 --withdrawn": Script(
        ("--tuning", "mf.json", "--seeds", "3", "--duration", "10", "--lead-ms", "2", "--rho", "1e-9", "--withdrawn")
    ),
    "python3 experiments/diagnose_preview.py --tuning mf.json --duration 4": Script(("--tuning", "mf.json", "--duration", "4")),
    # docs/preview.md: the "Must show" chain as a user runs it (identify the twin's hot sweep, then the chain in one folder)
    "remsa-tune identify data/sweep_hot.csv.gz --out ident": Slow(("identify", "data/sweep_hot.csv.gz", "--out", "ident"), 0, "load-cell"),
    "remsa-tune optimise --robust --compensation preview --params ident/identified.toml --out preview.json": By(
        PREVIEW_CHAIN, via=("_optimise_preview",)
    ),
    "remsa-tune simulate --tuning preview.json --road data/road_pothole_10mm.csv --cem 0 --duration 3 --json": By(PREVIEW_CHAIN),
    "remsa-tune codegen preview.json --out build/": By(PREVIEW_CHAIN),
    "remsa-tune run --tuning preview.json --build build/ --interface virtual --road data/road_pothole_10mm.csv --cem 0 --duration 3 "
    "--json": By(PREVIEW_CHAIN),
    "python3 experiments/bench_preview.py --tuning mf.json --seeds 3 --duration 20 --lead-ms 3 --rho 1e-9 --bound": Script(
        ("--tuning", "mf.json", "--seeds", "3", "--duration", "20", "--lead-ms", "3", "--rho", "1e-9", "--bound")
    ),
    "python3 experiments/bench_preview.py --tuning mf.json --seeds 3 --duration 20 --lead-ms 3 --rho 1e-9 --withdrawn": Script(
        ("--tuning", "mf.json", "--seeds", "3", "--duration", "20", "--lead-ms", "3", "--rho", "1e-9", "--withdrawn")
    ),
    "python3 experiments/bench_preview.py --tuning mf.json --sharpen 2 --leads 2.5,3 --scan-only": Script(
        ("--tuning", "mf.json", "--sharpen", "2", "--leads", "2.5,3", "--scan-only")
    ),
    "python3 experiments/bench_observer.py --tuning mf.json --noise 30 --seeds 3 --duration 20": Script(
        ("--tuning", "mf.json", "--noise", "30", "--seeds", "3", "--duration", "20")
    ),
    "python3 experiments/bench_step_c.py --ticks 200000 --repeats 2": Script(("--ticks", "200000", "--repeats", "2")),
    "python3 experiments/bench_step_c.py --ticks 1000000 --repeats 3 --rt 80": Script(
        ("--ticks", "1000000", "--repeats", "3", "--rt", "80")
    ),
    "python3 experiments/bench_observer.py --tuning mf.json --noise 30 --features": Script(
        ("--tuning", "mf.json", "--noise", "30", "--features")
    ),
    "remsa-tune simulate --tuning preview.json --road data/road_pothole_10mm.csv --cem 1500 --duration 3 --json": By(
        "tests/test_preview_lq.py::test_simulate_with_a_preview_tuning_on_a_road_file"
    ),
    # docs/safety.md
    "python -m can_remote -i remote -c <bench>": NotHere(
        "python-can-remote's server on the bench's own CAN interface; the suite binds it to 127.0.0.1 only"
    ),
    "remsa-tune params": Run(("params",)),
    "python3 experiments/hostile_pass.py --budget-s 1500": Script(("--budget-s", "1500")),
    # docs/commands.md: the synopses, and the examples of the prose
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
    "[--structure auto] [--free/--fix/--bound] [--json]": Run(IDENTIFY_SYN),
    "remsa-tune optimise --robust [--params FILE] --out tuning.json [--json]": (ROBUST, WALK),
    "remsa-tune capability [--tuning FILE] [--json]": Run(CAPABILITY),
    "remsa-tune codegen tuning.json --out build/ [--json]": Run((*CODEGEN, "--json")),
    "remsa-tune busload [--bitrate B] [--fd --data-bitrate D] [--json]": Run(BUSLOAD),
    "remsa-tune run --tuning tuning.json --interface virtual [--clock wall|lockstep] [--rt-priority N] [--cpu K] --cem 0 "
    "--duration 20 [--json]": Run(RUN),
    "remsa-tune rtcheck [--seconds 3] [--rt-priority 50]": Run(RTCHECK),
    "remsa-tune twin --interface remote --channel 127.0.0.1:54701 [--truth truth.toml]": (
        REMOTE,
        By("tests/test_rig_sweep.py::test_twin_process_over_remote_equals_the_offline_sweep"),
    ),
    "remsa-tune monitor run.blf [--speed 4]": REPLAY,
    "remsa-tune params [--json]": Run(("params", "--json")),
    "remsa-tune tuning set --tuning tuning.json pid.P=3.2 --out trimmed.json": TRIM,
    "remsa-tune campaign campaign.toml [--out DIR] [--dry-run] [--scheduler ADDR] [--json]": Run(CAMPAIGN),
    "remsa-tune sweep --interface virtual --out sweep.csv": Run(SWEEP_CAN),
    "python3 -m can_remote -i virtual -c rig -H 127.0.0.1 -p 54701": REMOTE,
    "remsa-tune twin --interface remote --channel 127.0.0.1:54701": REMOTE,
    "remsa-tune run --interface remote --channel 127.0.0.1:54701 --no-twin --arm --clock lockstep ...": REMOTE,
    "remsa-tune run ... --monitor [PORT]": By("tests/test_monitor.py::live", via=("_cli_and_chromium",)),
    "python3 experiments/bench_rig.py --repeats 3": Script(("--repeats", "3")),
    "python3 experiments/bench_monitor.py [--clock lockstep] [--browser-nice N]": Script(("--clock", "lockstep")),
    # docs/architecture.md, docs/development.md
    "python3 -m pytest tests/test_rig.py": Tier(None, "tests/test_rig.py"),
    'python3 -m pip install -e ".[test]"': NotHere(
        "an editable install from inside the suite would re-point the interpreter that runs it at a "
        "temporary copy; CI installs the same checkout non-editable (the Ci entries)"
    ),
    # docs/CHANGELOG.md
    "remsa-tune tuning set tuning.json pid.P=3.2 ...": TRIM,
    # docs/fmu.md, docs/real-bench.md, docs/limits.md
    "remsa-tune codegen tuning.json --out build --fmu": FMU,
    "remsa-tune codegen tuning.json --out build/ --fmu": FMU,
    "remsa-tune run --tuning tuning.json --interface virtual --log run.mf4": By(MDF + "runs", via=("_cli",)),
    "remsa-tune sweep --interface virtual --out sweep.csv --log sweep.mf4": By(
        MDF + "test_identify_reads_a_sweep_logged_as_mf4_to_the_blf_parameters"
    ),
    "remsa-tune identify sweep.mf4": By(MDF + "test_identify_reads_a_sweep_logged_as_mf4_to_the_blf_parameters"),
    # the `monitor` command replays a BLF in Chromium; the .mf4 gives that replay the same snapshots
    "remsa-tune monitor run.mf4": (REPLAY, By(MDF + "test_monitor_replays_the_mf4_as_its_blf")),
    "remsa-tune busload --bitrate 1000000": Run(BUSLOAD),
    "remsa-tune campaign campaign.toml --dry-run": Run(CAMPAIGN),
    # docs/one-build.md
    "remsa-tune run --tuning tuning.json --interface virtual --cem-profile square:0:1500:0.1 --json": By(
        "tests/test_one_build.py::test_the_switching_c_em_is_sent_and_followed"
    ),
    "python3 experiments/bench_deployable.py [--seeds 3] [--duration 20]": Script(("--seeds", "3", "--duration", "20")),
    "python3 experiments/bench_deployable.py --seeds 3 --duration 20": Script(("--seeds", "3", "--duration", "20")),
    "python3 experiments/bench_deployable.py --seeds 1 --duration 20 --no-bound --peak-max-pct 60 100 70 50": Script(
        ("--seeds", "1", "--duration", "20", "--no-bound", "--peak-max-pct", "60", "100", "70", "50")
    ),
    "python3 experiments/bench_deployable.py --seeds 3 --duration 20 --no-bound --friction-ff slew smooth --variant-features": Script(
        ("--seeds", "3", "--duration", "20", "--no-bound", "--friction-ff", "slew", "smooth", "--variant-features")
    ),
    "python3 experiments/bench_deployable.py --seeds 3 --duration 20 --no-bound --rig-leakage 0.004 --compensation mf preview": Script(
        ("--seeds", "3", "--duration", "20", "--no-bound", "--rig-leakage", "0.004", "--compensation", "mf", "preview")
    ),
    "python3 experiments/bench_deployable.py --seeds 3 --duration 20 --no-bound --rig-leakage 0.004": Script(
        ("--seeds", "3", "--duration", "20", "--no-bound", "--rig-leakage", "0.004")
    ),
    "python3 experiments/screen_friction_ff.py --plant variant": Script(("--plant", "variant")),
    "python3 experiments/screen_friction_ff.py --reversal-s T_R --envelope-s ENV": Script(
        ("--reversal-s", "0.005", "--envelope-s", "0.01")
    ),
    # docs/results.md
    "python3 experiments/identify_coverage.py --twin matched --base": Script(("--twin", "matched", "--base")),
    "python3 experiments/bench_deployable.py": Script(),
    "python3 experiments/reproduce_paper.py": Script(),
    "python3 experiments/bench_simulate.py": Script(),
    "python3 experiments/bench_outputs.py": Script(),
    "remsa-tune simulate --sensor-noise 0 0 --seed N": Run(("simulate", "--sensor-noise", "0", "0", "--seed", "0")),
    "remsa-tune simulate --json": Run(("simulate", "--json")),
    # docs/trimming.md
    "remsa-tune tuning set --tuning tuning.json pid.P=3.2 gd.p4=600 --out trimmed.json": TRIM,
    "remsa-tune codegen trimmed.json --out build": TRIMMED_DEPLOYED,
    "remsa-tune run --tuning trimmed.json --interface virtual": TRIMMED_DEPLOYED,
    # docs/twin-variants.md: identify is refused there, as the page reports
    "remsa-tune sweep --truth data/truth_variant.toml --out sv30.csv --duration 30": Slow(VARIANT_SWEEP),
    "remsa-tune identify sv30.csv --out ident_v": Slow(("identify", "sv30.csv", "--out", "ident_v"), code=1, needle="its starting value"),
    # docs/verdicts.md
    "remsa-tune analyse --out figs": Run(("analyse", "--out", "figs")),
    "remsa-tune simulate --plot --out figs": Run(("simulate", "--plot", "--out", "figs")),
    "remsa-tune capability --scheduler synchronous --out figs": Run(("capability", "--scheduler", "synchronous", "--out", "figs")),
    "remsa-tune campaign data/campaign_twin.toml --out /tmp/vfig/twin": CAMPAIGN_RUN,
}


def entries(kind: type) -> list[tuple[str, Entry]]:
    """(documented command, entry) for every entry of one kind (a command with `&&` has several)."""
    return [(c, e) for c, es in COMMANDS.items() for e in (es if isinstance(es, tuple) else (es,)) if isinstance(e, kind)]


RUNS = list(dict.fromkeys(e.argv for _, e in entries(Run)))
SLOW = {e.argv: e for _, e in entries(Slow)}
SCRIPTS = {c.split()[1]: e for c, e in entries(Script)}


def _is_synopsis(cmd: str) -> bool:
    return any(ch in cmd for ch in "[|{") or "..." in cmd


def _options(cmd: str) -> list[str]:
    return re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", cmd)


def _subcommand(cmd: str) -> tuple[str, ...]:
    """The words that name what a command runs: `run`, `tuning set`, `can_remote`."""
    words = cmd.split()
    if words[0] == "remsa-tune":
        sub = _subparsers().get(words[1])
        nested = _nested(sub) if sub is not None else {}
        return (words[1], words[2]) if len(words) > 2 and words[2] in nested else (words[1],)
    return (words[2],) if words[1] == "-m" else (words[1],)


def test_every_documented_command_has_an_entry():
    """Each command of the README and docs/ has an entry, and each entry's command is still on a page."""
    cmds = documented_commands()
    assert len(cmds) >= 60 and len(page_commands(README)) >= 20, cmds  # the collector found the commands
    assert {c: p for c, p in cmds.items() if c not in COMMANDS} == {}, "documented commands without a test"
    assert [c for c in COMMANDS if c not in cmds] == [], "entries for commands no page shows any more"


def test_not_here_entries_say_why():
    for cmd, e in entries(NotHere):
        assert len(e.reason.split()) >= 8, f"{cmd}: say why it cannot run here"


def _nested(sub) -> dict:
    action = next((a for a in sub._actions if a.__class__.__name__ == "_SubParsersAction"), None)
    return action.choices if action is not None else {}  # type: ignore[attr-defined]


def _subparsers() -> dict:
    return _nested(build_parser())


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if c.startswith("remsa-tune ")])
def test_every_option_a_page_names_exists(cmd):
    """Every --option a documented command names is an option of that command's parser."""
    sub = _subparsers()[cmd.split()[1]]
    words = _subcommand(cmd)
    if len(words) == 2:
        sub = _nested(sub)[words[1]]
    known = {s for a in sub._actions for s in a.option_strings}
    assert set(_options(cmd)) - known == set(), f"{cmd}: options not in `remsa-tune {' '.join(words)} --help`"


def test_run_entries_run_the_command_they_stand_for():
    """A Run/Slow entry runs its command's subcommand, and a command that is not a synopsis with all its options."""
    for cmd, e in entries(Run) + entries(Slow):
        words = _subcommand(cmd)
        assert tuple(e.argv[: len(words)]) == words, f"{cmd}: the entry runs {e.argv[:2]}"
        if not _is_synopsis(cmd):
            assert set(_options(cmd)) <= set(e.argv), f"{cmd}: the entry leaves out {set(_options(cmd)) - set(e.argv)}"
            if isinstance(e, Slow) or cmd in _walk_commands():
                assert list(e.argv) == shlex.split(cmd)[1:], f"{cmd}: the walkthrough runs as written"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> tuple[Path, dict]:
    """The example files the docs name, and the walkthrough's two sweeps (sweep.csv, held.csv),
    recorded once: (folder, {argv: (exit code, stdout, stderr)} of the runs done here)."""
    ws = tmp_path_factory.mktemp("readme")
    shutil.copy(data_path("truth_hot.toml"), ws / "truth.toml")
    shutil.copy(data_path("campaign_twin.toml"), ws / "campaign.toml")
    (ws / "data").symlink_to(data_path("nominal.toml").parent)
    Tuning.from_params(P.nominal(), "mf", scheduled=True).write(ws / "tuning.json")
    done: dict = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(ws)
        for argv in (SWEEP1, SWEEP2, SWEEP_TWIN):  # the inputs of identify
            done[argv] = _main(argv)
    return ws, done


def _main(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _written(argv) -> set[str]:
    """The files and folders a command writes (the values of its --out/--log)."""
    return {Path(argv[i + 1]).parts[0] for i, a in enumerate(argv[:-1]) if a in ("--out", "--log")}


def _run_in(argv, workspace, folder: Path, monkeypatch) -> tuple[int, str, str]:
    """Run argv in `folder` beside the workspace's files (those it writes left out), once per session."""
    ws, done = workspace
    if argv not in done:
        for f in ws.iterdir():
            if f.name not in _written(argv):
                (folder / f.name).symlink_to(f)
        monkeypatch.chdir(folder)
        done[argv] = _main(argv)
    return done[argv]


@pytest.mark.parametrize("argv", RUNS, ids=[" ".join(a[:2]) + ("" if len(a) < 3 else " ...") for a in RUNS])
def test_documented_command_runs(argv, workspace, tmp_path, monkeypatch):
    """The command runs to exit 0 without a traceback; --json prints one JSON document."""
    code, out, err = _run_in(argv, workspace, tmp_path, monkeypatch)
    assert code == 0 and "Traceback" not in err, err
    if "--json" in argv:
        json.loads(out)
    CHECKS.get(argv, lambda out: None)(out)


@pytest.mark.slow
@pytest.mark.parametrize("argv", list(SLOW), ids=[" ".join(a[:2]) for a in SLOW])
def test_documented_long_command_runs(argv, workspace, tmp_path_factory, monkeypatch):
    """The docs' long runs, in one folder in order (the variant sweep, then identify on it): the exit code and
    the message the page reports."""
    folder = workspace[0] / "slow"
    if not folder.exists():
        folder.mkdir()
        (folder / "data").symlink_to(workspace[0] / "data")
    monkeypatch.chdir(folder)
    for before in SLOW:  # the runs this one reads
        if before == argv:
            break
        if before not in workspace[1]:
            workspace[1][before] = _main(before)
    if argv not in workspace[1]:
        workspace[1][argv] = _main(argv)
    code, _, err = workspace[1][argv]
    e = SLOW[argv]
    assert code == e.code and "Traceback" not in err and e.needle in err, err


def _seed0_fit(out: str) -> None:
    # docs/results.md: seed 0 of Fig 8a with ideal sensors, g = 95.67 %
    assert "fit ratio g vs quarter-car stroke demand : 95.67 %" in out, out


def _busload(out: str) -> None:
    # docs/formats.md: classic CAN at 1 Mbit/s with worst-case stuffing takes 77.7 % (SENSOR 46 %, DRIVE_CMD 30 %)
    assert "bus load 77.7 %" in out and " 46.0 %" in out and " 30.0 %" in out, out


CHECKS = {
    ("simulate", "--sensor-noise", "0", "0", "--seed", "0"): _seed0_fit,
    ("busload",): _busload,
}


# ---------------------------------------------------------------- the walkthrough's output

# masked in the comparison: times, the date-time of an output folder, a tuning digest (its model names the
# identified file, whose [meta] dates it)
TIME = re.compile(r"\d+(\.\d+)? s\b|\d{8}-\d{6}|[\d.]+ us\b|\b[0-9a-f]{16}\b")


def walkthrough() -> list[tuple[list[str], list[str]]]:
    """The README walkthrough's steps: (commands of a bash block, lines of the text block after it)."""
    text = README.read_text(encoding="utf-8")
    walk = text[text.index("## Walkthrough") : text.index("## Commands")]
    steps = re.findall(r"```bash\n(.*?)```\s*```text\n(.*?)```", walk, flags=re.S)
    return [([ln for ln in cmds.splitlines() if ln.strip()], out.splitlines()) for cmds, out in steps]


def _missing_lines(expected: list[str], printed: str) -> list[str]:
    seen = {TIME.sub("<t>", ln).rstrip() for ln in printed.splitlines()}
    return [ln for ln in expected if ln.strip() != "..." and TIME.sub("<t>", ln).rstrip() not in seen]


def test_the_walkthrough_has_its_five_steps():
    steps = walkthrough()
    assert [shlex.split(c[0])[1] for c, _ in steps] == ["sweep", "identify", "optimise", "codegen", "run"], steps
    assert all(out for _, out in steps)


def test_the_walkthrough_sweeps_and_identify_print_what_the_readme_shows(workspace, tmp_path, monkeypatch):
    """Steps 1 and 2 read only what the walkthrough wrote, so every output line the README shows is printed
    here (times masked); steps 3 to 5 are checked as written by the slow test below."""
    for cmds, expected in walkthrough()[:2]:
        printed = ""
        for c in cmds:
            argv = tuple(shlex.split(c)[1:])
            (tmp_path / argv[0]).mkdir(exist_ok=True)
            code, out, err = _run_in(argv, workspace, tmp_path / argv[0], monkeypatch)
            assert code == 0, err
            printed += out + err
        assert _missing_lines(expected, printed) == [], printed


@pytest.mark.slow
def test_the_walkthrough_runs_as_written(tmp_path, monkeypatch):
    """The README walkthrough's five steps in one empty folder, as written: sweep, sweep, identify,
    `optimise --robust --params ident/identified.toml --out tuning.json`, codegen, run; each prints
    every line the README shows."""
    monkeypatch.chdir(tmp_path)
    for cmds, expected in walkthrough():
        printed = ""
        for c in cmds:
            code, out, err = _main(shlex.split(c)[1:])
            assert code == 0, err
            printed += out + err
        assert _missing_lines(expected, printed) == [], printed


def _walk_commands() -> list[str]:
    return [" ".join(c.split()) for cmds, _ in walkthrough() for c in cmds]


def test_walk_entries_are_walkthrough_commands():
    """A Walk() entry's command is a line of the walkthrough, which the slow test runs as written; a synopsis
    mapped to Walk() is covered by the walkthrough's command of the same subcommand."""
    walk = _walk_commands()
    for cmd, _ in entries(Walk):
        if not _is_synopsis(cmd):
            assert cmd in walk, f"{cmd}: not a walkthrough command"
        else:
            assert any(_subcommand(w) == _subcommand(cmd) for w in walk), cmd


# ---------------------------------------------------------------- tests elsewhere, CI, tiers, scripts

COLLECTOR = textwrap.dedent(
    """
    import json, os
    import pytest

    @pytest.hookimpl(trylast=True)
    def pytest_collection_modifyitems(session, config, items):
        with open(os.environ["REMSA_README_COLLECTED"], "w", encoding="utf-8") as f:
            json.dump({i.nodeid: sorted({m.name for m in i.iter_markers()}) for i in items}, f)
    """
)


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> dict[str, list[str]]:
    """{node id: its markers} of the whole suite, every test collected (no -m), conftest's markers included."""
    d = tmp_path_factory.mktemp("collect")
    (d / "readme_collector.py").write_text(COLLECTOR, encoding="utf-8")
    out = d / "collected.json"
    env = {**__import__("os").environ, "REMSA_README_COLLECTED": str(out)}
    env["PYTHONPATH"] = f"{d}{':' + env['PYTHONPATH'] if env.get('PYTHONPATH') else ''}"
    argv = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-o", "addopts=", "-p", "no:cacheprovider"]
    r = subprocess.run([*argv, "-p", "readme_collector", "tests"], cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return json.loads(out.read_text(encoding="utf-8"))


def _functions(path: str) -> tuple[dict[str, ast.FunctionDef], ast.Module]:
    tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
    return {n.name: n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}, tree


def _literal_words(fn: ast.FunctionDef) -> set[str]:
    """The words of a function's string literals (its docstring left out)."""
    doc = ast.get_docstring(fn, clean=False)
    words: set[str] = set()
    for n in ast.walk(fn):
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value != doc:
            words |= set(re.split(r"[\s=]+", n.value))
    return words


def _is_fixture(fn: ast.FunctionDef) -> bool:
    return any("fixture" in ast.unparse(d) for d in fn.decorator_list)


def test_by_entries_name_collected_tests_that_run_their_command(collected):
    """Each By() names a collected test (or a fixture a collected test uses) whose literals hold the command."""
    by: dict[str, list[By]] = {}
    for cmd, e in entries(By):
        by.setdefault(cmd, []).append(e)
    for cmd, es in by.items():
        words: set[str] = set()
        for e in es:
            path, name = e.test.split("::")
            funcs, _ = _functions(path)
            assert name in funcs, f"{cmd}: {e.test} does not exist"
            fn = funcs[name]
            ids = [n for n in collected if n.split("[")[0].startswith(path + "::")]
            if _is_fixture(fn):
                users = [t for t, f in funcs.items() if t.startswith("test") and name in {a.arg for a in f.args.args}]
                assert any(i.split("::")[-1].split("[")[0] in users for i in ids), f"{cmd}: no collected test uses {e.test}"
            else:
                assert any(i.split("[")[0] == e.test for i in ids), f"{cmd}: {e.test} is not collected"
            words |= _literal_words(fn)
            for v in e.via:
                assert v in funcs and v in ast.unparse(fn), f"{cmd}: {e.test} does not go through {v}"
                words |= _literal_words(funcs[v])
        if any(isinstance(e, Walk) for e in (COMMANDS[cmd] if isinstance(COMMANDS[cmd], tuple) else ())):
            words |= {w for c in _walk_commands() if _subcommand(c) == _subcommand(cmd) for w in c.split()}
        run = [c.strip() for c in cmd.split("&&") if not re.match(r"python3 -m (pip|pytest)\b", c.strip())]
        needed = {w for c in run for w in (*_subcommand(c), *_options(c))}
        assert needed - words == set(), f"{cmd}: {[e.test for e in es]} do not run {sorted(needed - words)}"


def _selected(collected: dict[str, list[str]], expr: str) -> list[str]:
    return [n for n, marks in collected.items() if eval(expr, {}, {m: m in marks for m in ("slow", "heavy")})]  # noqa: S307


def test_tier_entries_select_what_the_docs_say(collected):
    """The fast tier leaves out the heavy and slow checks, the default leaves out the slow ones, -m slow picks
    the slow ones, and a file given by name has tests."""
    addopts = re.search(r"^addopts = \"-m '([^']+)'[^\"]*\"", (ROOT / "pyproject.toml").read_text(encoding="utf-8"), re.M)
    assert addopts is not None
    default = _selected(collected, addopts.group(1))
    for cmd, e in entries(Tier):
        picked = _selected(collected, e.expr or addopts.group(1))
        if e.path:
            picked = [n for n in picked if n.startswith(e.path + "::")]
        assert len(picked) >= 3, f"{cmd}: selects {picked}"
        if e.expr == "slow":
            assert any("test_demo_writes_all_figures" in n for n in picked), cmd
            assert not set(picked) & set(default), cmd
        elif e.expr is not None:
            assert set(picked) < set(default), f"{cmd}: not a smaller tier than the default"
            assert not any(n.startswith("tests/test_readme.py::") for n in picked), f"{cmd}: runs the heavy files"


def test_ci_runs_the_install_and_test_commands():
    lines = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    for cmd, e in entries(Ci):
        assert any(all(p in ln for p in e.parts) for ln in lines), f"{cmd}: .ci/run does not run {e.parts}"


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_experiment_scripts_accept_the_documented_options(script):
    """Each experiments/ script the docs run starts, and knows the options the docs give it."""
    r = subprocess.run([sys.executable, script, "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    for cmd, _ in (x for x in entries(Script) if x[0].split()[1] == script):
        for opt in _options(cmd):
            assert opt in r.stdout, f"{cmd}: {opt} not in its --help"


@pytest.mark.slow
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_experiment_scripts_run_as_the_docs_say(script):
    """The whole experiments/ run with the docs' arguments: exit 0, no traceback."""
    r = subprocess.run([sys.executable, script, *SCRIPTS[script].args], cwd=ROOT, capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]


def test_the_readme_links_every_docs_page_and_every_link_resolves():
    """The README links every docs/*.md page (a new page must be added to its list), and every relative
    link of the README and docs/ names a file that exists (anchors not checked)."""
    links = set(re.findall(r"\]\((docs/[^)#\s]+\.md)", README.read_text(encoding="utf-8")))
    pages = {p.relative_to(ROOT).as_posix() for p in PAGES[1:]}
    assert pages - links == set(), "docs pages the README does not link"
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s:]+)(?:#[^)]*)?\)", page.read_text(encoding="utf-8")):
            assert (page.parent / target).exists(), f"{page.relative_to(ROOT)}: link to {target} names no file"
