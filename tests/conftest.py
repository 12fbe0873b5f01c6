"""Shared fixtures and helpers for the remsa-tune test suite."""

from __future__ import annotations

import math
import os
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from remsa_tune import params as P
from remsa_tune.cli import main
from remsa_tune.models.symbols import ParamView
from remsa_tune.sim.compiled import compiler

# the scenario maps run in-process (the commands' and the subprocesses' default): the suite's two workers
# already use both cores, and a local Dask cluster per optimise would add its worker processes' start-up to
# every run. The tests of the cluster itself name scheduler="local".
os.environ.setdefault("REMSA_TUNE_SCHEDULER", "synchronous")


@pytest.fixture(scope="session")
def nominal() -> P.Params:
    """The built-in nominal parameters (immutable, so one copy serves the whole session)."""
    return P.nominal()


@pytest.fixture(scope="session")
def pv(nominal) -> ParamView:
    """Numeric ParamView of the nominal parameters (for the symbolic model functions)."""
    return ParamView(ca.DM(nominal.vector()))


@pytest.fixture(scope="session")
def Ts(nominal) -> float:
    return nominal.controller.Ts


def nominal_tables() -> dict:
    """The nominal parameter file as nested dicts (fresh copy each call, safe to mutate)."""
    return tomllib.loads(P.dumps_params(P.nominal()))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    return str(v)


def toml_text(tables: dict) -> str:
    """Minimal TOML writer for test fixtures: top-level scalars first, then one [table] per dict."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in tables.items() if not isinstance(v, dict)]
    for name, tab in tables.items():
        if isinstance(tab, dict):
            lines.append(f"[{name}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in tab.items()]
    return "\n".join(lines) + "\n"


def write_toml(path: Path, tables: dict) -> Path:
    path.write_text(toml_text(tables), encoding="utf-8")
    return path


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    """Run the real CLI entry point in-process; returns (exit code, stdout, stderr)."""
    capsys.readouterr()  # drop anything printed before
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *needles: str) -> str:
    """Exit 2, exactly one stderr line with the CLI's error prefix, no traceback, mentions needles."""
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("remsa-tune: error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, err)
    return lines[0]


def assert_preview_build_is_the_casadi_step(rt, mode: str, n_preview: int, seed: int, ticks: int = 300, relative: bool = False) -> None:
    """A preview build's library (``rt``, an RtStep) against the CasADi tick of ``mode``, fed the same
    random measurements and road samples ahead (the flag down every third tick): the same current and
    the same next state, tick after tick (1e-9; ``relative``: of the current's and the state's size)."""
    from remsa_tune.codegen.build import rt_tick

    rt.set_scenario(700.0, 0.1, 0.5)
    fn = rt_tick(mode)
    rng = np.random.default_rng(seed)
    theta, co, lim = rt.theta[:], rt.coeffs[:], rt.limits[:]
    for k in range(ticks):
        x = list(rt.x[:])
        meas = [rng.uniform(-3e-3, 3e-3), rng.uniform(-800, 800), 30e5, 30e5]
        w = list(rng.standard_normal(n_preview + 2) * 0.3)
        w[-1] = float(k % 3 != 0)
        i = rt.step(*meas, w)
        xn, i_ref, _, _ = fn(x, meas, w, [700.0, 0.1, 0.5], theta, co, lim)
        xn = np.array(xn).ravel()
        if relative:
            assert abs(float(i_ref) - i) <= 1e-9 * max(1.0, abs(i))
            np.testing.assert_allclose(rt.x[:], xn, rtol=1e-9, atol=1e-9 * np.abs(xn).max())
        else:
            assert abs(float(i_ref) - i) <= 1e-9
            np.testing.assert_allclose(xn, rt.x[:], atol=1e-9, rtol=0)


def rms(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x**2)))


# --- the fast tier ---------------------------------------------------------------------------
# `python3 -m pytest` (CI, "-m 'not slow'" from pyproject.toml) runs everything but the slow checks.
# `python3 -m pytest -m "not slow and not heavy"` is the fast tier for an edit-test loop: it leaves
# out the checks marked `heavy` here, the integration ones that each take seconds to minutes on 2
# cores: the rig loop over CAN and its processes, campaigns, the live monitor in Chromium, the
# README's commands, identification of damaged inputs, the bench formats end to end, and the tests
# that share a whole robust-tuning run. A file given by name runs in full unless -m says otherwise.
HEAVY_FILES = frozenset(
    {
        "test_rig.py",
        "test_rig_safety.py",
        "test_rig_sweep.py",
        "test_canopen.py",
        "test_campaign.py",
        "test_campaign_profiles.py",
        "test_monitor.py",
        "test_readme.py",
        "test_identify_bad_input.py",
        "test_formats.py",
    }
)
#: module fixtures that run a whole workflow (optimise --robust): every test using one is heavy
HEAVY_FIXTURES = frozenset({"robust_run", "infeasible_run", "no_zero_load_run"})
#: single tests of the other files that take a minute or more (by name), each with why the fast tier
#: still shows its behaviour
HEAVY_TESTS = frozenset(
    {
        "test_joint_fit_of_two_recordings",
        "test_the_optimised_tuning_keeps_its_commanded_peak_within_the_budget",
        # a whole campaign over the virtual bus, twice (sweeps, identify, tune, build, runs); the fast tier keeps its
        # parts: a campaign's stop exits with the signal's code (test_a_stop_in_the_last_stage_is_never_lost), a run's
        # files are finished on a signal (test_rig_files), a resume keeps the earlier logs (test_campaign_safety)
        "test_a_stop_while_the_first_run_writes_its_files_ends_the_campaign",
        # a bus server, a twin process and the loop process, one of them SIGKILLed; the fast tier keeps the node's own
        # time-out seen by a second listener (test_the_wall_clock_node_drops_its_current_after_its_time_out)
        "test_sigkill_of_the_loop_the_node_drops_its_current",
        "test_sigkill_of_the_bus_server_the_node_drops_its_current",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        heavy_fixture = HEAVY_FIXTURES.intersection(getattr(item, "fixturenames", ()))
        if item.path.name in HEAVY_FILES or heavy_fixture or getattr(item, "originalname", item.name) in HEAVY_TESTS:
            item.add_marker(pytest.mark.heavy)


# --- without a C compiler --------------------------------------------------------------------------
#: the library's refusal when gcc is missing (codegen, the twin): a test it stops is skipped with this reason
NEEDS_CC = "needs a C compiler"
HAVE_CC = compiler() is not None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Without gcc on PATH, a test that failed because the library refused to go on without one (its
    one-line message, raised or printed by a command the test ran) is reported as skipped, with the reason;
    with gcc every failure stays a failure."""
    outcome = yield
    rep = outcome.get_result()
    if HAVE_CC or not rep.failed or call.excinfo is None or NEEDS_CC not in str(call.excinfo.getrepr(style="short")):
        return
    rep.outcome = "skipped"
    rep.longrepr = (str(item.path), item.location[1] or 0, "Skipped: no C compiler (gcc) on PATH: install gcc to run this test")
