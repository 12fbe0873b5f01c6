"""The public API, the README's notebook example, packaging of the data files, warnings and progress."""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
import tomllib
from fnmatch import fnmatch
from pathlib import Path

import pytest

import remsa_tune
from remsa_tune import metrics
from remsa_tune.cli import FLAGS, cli_message
from remsa_tune.errors import UserError

from conftest import run_cli

ROOT = Path(__file__).resolve().parent.parent


def test_every_public_name_resolves():
    """Every name in remsa_tune.__all__ loads (lazily) and is what its module defines."""
    assert sorted(remsa_tune.__all__) == sorted(["__version__", *remsa_tune._EXPORTS])
    for name in remsa_tune.__all__:
        assert getattr(remsa_tune, name) is not None, name
    assert remsa_tune.simulate is remsa_tune.sim.simulate.simulate
    assert remsa_tune.fit_sweeps is remsa_tune.identify.fit.identify
    with pytest.raises(AttributeError):
        remsa_tune.no_such_name  # noqa: B018


def test_import_is_lean():
    """`import remsa_tune` and the CLI module load neither matplotlib, pandas, dask, scipy nor cantools."""
    code = (
        "import sys, remsa_tune, remsa_tune.cli; heavy = [m for m in ('matplotlib', 'pandas', 'dask', 'scipy', "
        "'cantools') if m in sys.modules]; print(heavy)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)


def test_no_module_selects_a_matplotlib_backend():
    """Importing every module leaves matplotlib's backend choice alone (no matplotlib.use at import)."""
    code = (
        "import importlib, pkgutil, remsa_tune, matplotlib; b = matplotlib.rcParams._get_backend_or_none(); "
        "[importlib.import_module(m.name) for m in pkgutil.walk_packages(remsa_tune.__path__, 'remsa_tune.')]; "
        "print(b == matplotlib.rcParams._get_backend_or_none())"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0 and r.stdout.strip() == "True", (r.stdout, r.stderr)


def _readme_notebook_block() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## From a notebook", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)


def test_readme_notebook_example_runs():
    """The README's 'From a notebook' block runs as written and gives the documented objects."""
    ns: dict = {}
    exec(compile(_readme_notebook_block(), "README.md", "exec"), ns)  # noqa: S102
    assert 70.0 < ns["g"] <= 100.0 and ns["warnings"] == []
    assert {"time_s", "theta_ref_deg", "theta_l_deg"} <= set(ns["history"].columns)
    assert len(ns["unstable"]) >= 1  # the uncompensated loop is unstable (Fig 6)


def test_data_files_are_installed():
    """Every file in data/ is matched by the package-data globs (so a wheel carries the .csv.gz too)."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]
    globs = cfg["package-data"]["remsa_tune.data"]
    for f in (ROOT / "data").iterdir():
        if f.is_file() and f.suffix != ".py":
            assert any(fnmatch(f.name, g) for g in globs), f.name


@pytest.mark.slow
def test_build_carries_the_data_files(tmp_path):
    """setuptools' build_py (what a wheel is made of) puts every data file into remsa_tune/data."""
    r = subprocess.run(
        [sys.executable, "-c", "from setuptools import setup; setup()", "build_py", "--build-lib", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    built = {p.name for p in (tmp_path / "remsa_tune" / "data").iterdir()}
    assert {p.name for p in (ROOT / "data").iterdir() if p.is_file()} <= built


def test_missing_data_file_is_a_clear_error():
    """A built-in data file that is not there is an incomplete installation, said so (no silent fallback)."""
    from remsa_tune.resources import data_path

    assert data_path("sweep_hot.csv.gz").is_file()
    with pytest.raises(UserError, match="missing.*reinstall"):
        data_path("no_such_file.toml")


# ------------------------------------------------------------------ library errors name fields


def test_library_errors_name_fields_and_the_cli_says_flags():
    """Scenario errors name the dataclass field; the CLI's mapping turns it into the option."""
    from remsa_tune.sim.simulate import Scenario

    with pytest.raises(UserError) as exc:
        Scenario(duration_s=1e7).validate()
    assert str(exc.value).startswith("duration_s = ") and "--" not in str(exc.value)
    assert cli_message(exc.value).startswith("--duration 10000000.0: ")
    assert set(exc.value.fields) <= set(FLAGS)


def test_field_mapping_leaves_other_words_alone():
    """Only the fields an error names are rewritten, whole words only (a path containing 'seed' stays)."""
    e = UserError("/data/seed_runs/out.csv: exists; set force to overwrite it", "force")
    assert cli_message(e) == "/data/seed_runs/out.csv: exists; set --force to overwrite it"


def test_field_mapping_turns_keyword_settings_into_flags():
    """``field = True`` is the bare flag, ``field = value`` the flag and its value (InfeasibleError too)."""
    from remsa_tune.errors import InfeasibleError

    e = UserError("build_dir b: stale; pass force = True to rebuild it", "build_dir", "force")
    assert cli_message(e) == "--build b: stale; pass --force to rebuild it"
    assert cli_message(UserError("no bus: pass interface = virtual", "interface")) == "no bus: pass --interface virtual"
    assert cli_message(InfeasibleError("refused; force = True deploys it", "force")) == "refused; --force deploys it"


#: strings in the library that are command lines of other programs, not messages to our user
NOT_OURS = {
    "monitor/browser.py": "Chromium's own options",
    "codegen/build.py": "gcc --version",
    "campaign.py": "the report's 'reproduce' command line",
    "campaign_report.py": "the report's 'reproduce' command line (moved here from campaign.py)",
}


def test_library_messages_name_fields_not_command_line_options():
    """No string of the library outside the CLI (cli/) names a --option (docstrings aside): its errors
    name fields, and the CLI says them as its flags (cli.FLAGS)."""
    import ast

    pat = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
    found = []
    for f in sorted((ROOT / "remsa_tune").rglob("*.py")):
        rel = f.relative_to(ROOT / "remsa_tune").as_posix()
        if rel.startswith("cli/") or rel in NOT_OURS:
            continue
        tree = ast.parse(f.read_text(encoding="utf-8"))
        docs = {
            id(n.body[0].value)
            for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body and isinstance(n.body[0], ast.Expr)
        }
        found += [
            f"{rel}:{n.lineno}: {n.value[:60]!r}"
            for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs and pat.search(n.value)
        ]
    assert found == [], "library strings naming command-line options"


def test_every_field_an_error_names_has_a_flag_or_is_a_file():
    """The fields the library passes to its errors are all in cli.FLAGS (or are a file's name)."""
    import ast

    missing = set()
    for f in sorted((ROOT / "remsa_tune").rglob("*.py")):
        for n in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(n, ast.Call) and getattr(n.func, "id", "") in ("UserError", "InfeasibleError", "GateRefused"):
                missing |= {a.value for a in n.args[1:] if isinstance(a, ast.Constant) and a.value not in FLAGS}
    assert missing == set()


# ------------------------------------------------------------------ warnings


@pytest.mark.parametrize(
    "m, expect",
    [
        ({"saturated_pct": 0.5, "peak_lever_angle_deg": 1.0}, []),
        ({"saturated_pct": 32.0, "peak_lever_angle_deg": 1.0}, ["saturates"]),
        ({"saturated_pct": 0.0, "peak_lever_angle_deg": 9.0}, ["lever angle of 9.0 deg"]),
        ({"saturated_pct": float("nan")}, []),
        ({"line_pressure_min_bar": 3.0, "line_pressure_max_bar": 33.0}, []),
        ({"line_pressure_min_bar": 1.5, "line_pressure_max_bar": 34.5}, ["pressure spans 1.5 to 34.5 bar"]),
        ({"line_pressure_min_bar": 2.5, "line_pressure_max_bar": 61.0}, ["beyond the watchdog's 2 to 60 bar"]),
    ],
)
def test_result_warnings(m, expect):
    """Saturation above 1 %, a stroke beyond the bench's lever travel and a line pressure beyond the
    watchdog's (cavitation, over-pressure) are flagged, one sentence each."""
    w = metrics.result_warnings(m, i_sat_A=70.0)
    assert len(w) == len(expect) and all(e in x for e, x in zip(expect, w))


def test_simulate_iso_road_warns_in_json_and_on_stderr(capsys, tmp_path):
    """A saturating scenario: 'warnings' in the JSON and one 'remsa-tune: warning:' line per warning."""
    code, out, err = run_cli(capsys, "simulate", "--road-convention", "iso8608", "--duration", "2", "--json", "--out", tmp_path)
    assert code == 0
    res = json.loads(out)
    assert any("saturates" in w for w in res["warnings"])
    assert [ln for ln in err.splitlines() if ln.startswith("remsa-tune: warning:")] == [
        f"remsa-tune: warning: {w}" for w in res["warnings"]
    ]


def test_default_scenario_is_the_papers(capsys, tmp_path):
    """simulate with no scenario options runs the paper's operating point: paper road, no warning."""
    code, out, err = run_cli(capsys, "simulate", "--duration", "2", "--json", "--out", tmp_path)
    res = json.loads(out)
    assert code == 0 and err == "" and res["warnings"] == []
    assert res["settings"]["road_convention"] == "paper" and res["saturated_pct"] == 0.0


# ------------------------------------------------------------------ progress


def test_scenario_map_logs_its_progress_and_draws_no_bar_off_a_terminal(caplog, capsys, nominal):
    """run_cases reports through logging (one line at the end), and draws no tqdm bar when stderr is not a TTY."""
    from remsa_tune.optimise.scenarios import Case, run_cases
    from remsa_tune.sim.simulate import Scenario

    cases = [Case(nominal, None, Scenario(duration_s=0.2, seed=s)) for s in range(3)]
    lg = logging.getLogger("remsa_tune")
    lg.addHandler(caplog.handler)  # the CLI may have stopped propagation to the root logger
    try:
        with caplog.at_level(logging.INFO, logger="remsa_tune"):
            run_cases(cases, scheduler="synchronous", progress=True)
    finally:
        lg.removeHandler(caplog.handler)
    assert {r.getMessage().split(" in ")[0] for r in caplog.records} == {"scenarios: 3 runs"}
    err = capsys.readouterr().err
    assert "\r" not in err and "run/s" not in err and "3/3" not in err  # no progress bar off a terminal


def test_progress_is_one_updating_line_on_a_terminal(tmp_path):
    """On a terminal (a real pseudo-terminal), a scenario map draws one tqdm line updated in place with '\\r',
    not one line per scenario."""
    import os
    import pty

    code = (
        "from remsa_tune.optimise.scenarios import Case, run_cases; from remsa_tune.params import nominal; "
        "from remsa_tune.sim.simulate import Scenario; "
        "run_cases([Case(nominal(), None, Scenario(duration_s=0.2, seed=s)) for s in range(5)], "
        "scheduler='synchronous')"
    )
    import fcntl
    import struct
    import termios

    main_fd, sub_fd = pty.openpty()
    fcntl.ioctl(sub_fd, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a terminal 100 columns wide
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=sub_fd, cwd=tmp_path)
    os.close(sub_fd)
    chunks = []
    while True:
        try:
            data = os.read(main_fd, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    proc.wait(timeout=120)
    os.close(main_fd)
    text = b"".join(chunks).decode("utf-8", "replace")
    assert proc.returncode == 0, text
    assert "scenarios" in text and "\r" in text and "0/5" in text, text
    assert text.count("\n") <= 2, text  # one bar (left=False clears it), no line per scenario


def test_params_json(capsys):
    """params --json prints every parameter with its value, unit and group; --set shows through."""
    code, out, err = run_cli(capsys, "params", "--json", "--set", "k_h=2e13")
    assert code == 0 and err == ""
    res = json.loads(out)
    assert res["parameters"]["k_h"] == {"value": 2e13, "unit": "N/m^5", "group": "bench"}
    assert set(res["parameters"]) == set(remsa_tune.nominal().as_dict())


def test_simulate_command_stays_lean(tmp_path):
    """A `simulate --json` (CSV, no plot) imports neither pandas, scipy, matplotlib nor dask: start-up is
    part of the command's wall time (experiments/bench_outputs.py measures it)."""
    code = (
        "import sys, io, contextlib; from remsa_tune.cli import main; buf = io.StringIO(); "
        f"ctx = contextlib.redirect_stdout(buf); ctx.__enter__(); rc = main(['simulate', '--duration', '0.5', "
        f"'--json', '--out', {str(tmp_path)!r}]); ctx.__exit__(None, None, None); "
        "print(rc, [m for m in ('pandas', 'scipy', 'matplotlib', 'dask') if m in sys.modules])"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0 and r.stdout.strip() == "0 []", (r.stdout, r.stderr)


def test_every_package_of_the_tree_is_installed():
    """pyproject lists its packages by hand: a new subpackage left out installs without it (found in a clean clone)."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "remsa_tune").rglob("__init__.py")}
    assert found - listed == set(), "packages missing from pyproject.toml [tool.setuptools] packages"


@pytest.mark.slow  # a second pytest session that collects the rig tests: ~40 s on 2 cores, for a check of the suite itself
def test_without_a_c_compiler_a_test_that_needs_one_is_skipped_with_the_reason(tmp_path):
    """No gcc on PATH (and no CC): a codegen test is skipped, saying why, instead of erroring; the library's
    own message says what is missing (one line; no raw RuntimeWarning)."""
    import os

    root = Path(__file__).resolve().parent.parent
    env = {k: v for k, v in os.environ.items() if k != "CC"}
    env["PATH"] = str(tmp_path)  # no compiler: the tests' own subprocesses use sys.executable
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-n",
            "0",
            "-p",
            "no:cacheprovider",
            "-q",
            "-rs",
            "-o",
            "addopts=",
            "tests/test_rig.py::test_codegen_manifest_records_the_build",
        ],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert "1 skipped" in r.stdout and "no C compiler (gcc) on PATH" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    assert r.returncode == 0, r.stdout[-2000:]
