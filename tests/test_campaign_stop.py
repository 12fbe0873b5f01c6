# ruff: noqa: F811
"""A stop is never lost between bench runs (issue 20, U2 and D3).

A signal while a campaign's first verification run writes its files: that run's files are finished,
events.json records the stop, the campaign exits with the signal's code, and the second run never moves
the bench (seen by a second listener on the bus). The resume keeps the interrupted run's logs beside
the new ones. A stress test sends SIGINT, SIGTERM or SIGHUP at random moments of a campaign's
verification runs (over python-can-remote on 127.0.0.1, a twin process and a listener on the bus).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pandas as pd
import pytest
from test_rig import _remote_server, _stop
from test_rig_node_timeout import _twin, _wait_twin
from test_rig_safety import Listener

from remsa_tune.cli import main
from remsa_tune.rig.can_io import STATES, codecs
from remsa_tune.rig.safety import EXIT_CODES

BENCH = """
[bench]
interface = "{interface}"
channel = "{channel}"
arm = {arm}
clock = "lockstep"

[[sweeps]]
duration_s = 8.0
repeats = 2

[tune]
cems = [0.0]
seeds = 1
bound = false

[verify]
cems = [0.0]
seeds = {seeds}
duration_s = {duration}
"""

FINAL = (STATES["safe"], STATES["fault"])


def _status_states(frames: list[can.Message]) -> list[tuple[int, int]]:
    """(index, ST_State) of every STATUS frame."""
    st = codecs()["STATUS"]
    return [(j, st.decode(m.data)["ST_State"]) for j, m in enumerate(frames) if m.arbitration_id == st.frame_id]


def _no_motion_after_stop(frames: list[can.Message], sent_at: int) -> None:
    """After the frame index at which the signal was sent: at most one run ends (one final STATUS), and no
    DRIVE_CMD and no STATUS running follow that end."""
    drive = codecs()["DRIVE_CMD"].frame_id
    states = [(j, s) for j, s in _status_states(frames) if j >= sent_at]
    finals = [j for j, s in states if s in FINAL]
    assert len(finals) <= 1, f"{len(finals)} runs ended after the stop"
    if finals:
        end = finals[0]
        assert not any(m.arbitration_id == drive for m in frames[end + 1 :]), "a DRIVE_CMD after the stop's final STATUS"
        assert not any(s == STATES["running"] for j, s in states if j > end), "a run started after the stop"
    else:  # no run was moving: nothing may move after the stop
        assert not any(s == STATES["running"] for j, s in states), "a run started after the stop"


def _logs_complete(folder: Path) -> int:
    """Every verification run's files under folder (stages and superseded) are complete; how many runs."""
    n = 0
    for ev_f in folder.glob("*/verify-*/run.events.json"):
        ev = json.loads(ev_f.read_text())
        assert len(pd.read_csv(ev_f.with_name("run.csv"))) == ev["ticks"]
        with can.BLFReader(str(ev_f.with_name("run.blf"))) as r:
            assert len(list(r)) == r.object_count > 0
        n += 1
    return n


def test_a_stop_while_the_first_run_writes_its_files_ends_the_campaign(tmp_path, capsys):
    """SIGTERM while verify-0-0 writes its signal table: its files are finished and record the stop, exit 143,
    verify-0-1 never moves the bench; the resume keeps the stopped run's logs under superseded/."""
    channel = f"remsa-campaign-stop-{os.getpid()}"
    toml = tmp_path / "campaign.toml"
    toml.write_text(BENCH.format(interface="virtual", channel=channel, arm="false", seeds="[0, 1]", duration=10.0))
    out = tmp_path / "c"
    listener = Listener("virtual", channel)
    state: dict = {}

    def watch():
        bound = time.monotonic() + 900
        while time.monotonic() < bound and not state.get("done"):
            if list(out.glob("stages/verify-0-0-*/.run.partial-*.csv")):
                state["sent_at"] = len(listener.frames)
                os.kill(os.getpid(), signal.SIGTERM)  # the campaign's handlers are installed (main thread)
                return
            time.sleep(0.0005)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    try:
        code = main(["campaign", str(toml), "--out", str(out)])
    finally:
        state["done"] = True
        th.join(timeout=5)
        listener.close()
    err = capsys.readouterr().err
    if "sent_at" not in state:
        pytest.fail(f"the signal was never sent: {err[-500:]}")
    assert code == EXIT_CODES["terminated"] == 143, err
    assert "campaign stopped (terminated" in err.strip().splitlines()[-1] and "Traceback" not in err
    (v0,) = out.glob("stages/verify-0-0-*")
    ev = json.loads((v0 / "run.events.json").read_text())
    assert ev["reason"] == "terminated" and ev["exit_code"] == 143 and ev.get("completed") is True
    assert not list(out.glob("stages/verify-0-1-*")) and not (out / "report.html").exists()
    _no_motion_after_stop(listener.frames, state["sent_at"])
    assert _logs_complete(out) == 1
    blf = (v0 / "run.blf").read_bytes()
    # D3: the resume redoes verify-0-0 in a fresh folder and keeps the stopped run's logs
    assert main(["campaign", str(toml), "--out", str(out)]) == 0
    assert (out / "superseded" / f"{v0.name}.1" / "run.blf").read_bytes() == blf
    assert _logs_complete(out) == 3 and (out / "report.html").exists()


# ---------------------------------------------------------------- a stop at a precise moment, no bench

OFFLINE = """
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

#: runs the CLI as the program, with SIGINT sent from inside at the first lookup of a sympy module: asammdf
#: (which python-can imports) imports sympy in a bare ``try: ... except:``, which swallowed the interrupt
SIGINT_AT_SYMPY = """
import os, runpy, signal, sys

class AtSympy:
    @staticmethod
    def find_spec(name, path=None, target=None):
        if name.split(".")[0] == "sympy" and AtSympy in sys.meta_path:
            sys.meta_path.remove(AtSympy)
            print("SIGINT sent while importing", name, file=sys.stderr, flush=True)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, AtSympy)
runpy.run_module("remsa_tune.cli", run_name="__main__", alter_sys=True)
"""


def test_a_ctrl_c_while_a_library_imports_is_not_swallowed(tmp_path):
    """The defect of the stress test below (a SIGINT 1.02 s into a campaign, exit 0): a Ctrl-C while python-can's
    asammdf imports sympy is answered with one line and exit 130, not lost (the campaign planned to the end)."""
    toml = tmp_path / "campaign.toml"
    toml.write_text(OFFLINE, encoding="utf-8")
    hook = tmp_path / "at_sympy.py"
    hook.write_text(SIGINT_AT_SYMPY, encoding="utf-8")
    r = subprocess.run(
        [sys.executable, str(hook), "campaign", str(toml), "--out", str(tmp_path / "c"), "--dry-run"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "SIGINT sent while importing sympy" in r.stderr, r.stderr[-2000:]  # (asammdf imports sympy with python-can)
    assert r.returncode == 130, r.stderr[-2000:]
    assert r.stderr.strip().splitlines()[-1] == "remsa-tune: interrupted" and "Traceback" not in r.stderr
    assert r.stdout == "" and not (tmp_path / "c").exists()  # nothing planned, nothing written


@pytest.mark.parametrize("caught", [True, False], ids=["raised-and-caught-by-a-library", "requested-in-a-bench-stage"])
def test_a_stop_in_the_last_stage_is_never_lost(tmp_path, caught):
    """A stop during the campaign's last stage ends it with the signal's code. caught: a computing stage, where the
    handler raises CampaignStopped inside a library's ``except Exception``; else a bench stage, where the handler
    only requests the stop and the stage finishes (no stage check follows the last one)."""
    from remsa_tune.campaign import Campaign, CampaignStopped, Stage, load_campaign

    toml = tmp_path / "campaign.toml"
    toml.write_text(OFFLINE, encoding="utf-8")
    camp = Campaign(load_campaign(toml), tmp_path / "c")

    def last(d: Path, up: dict) -> dict:
        try:
            os.kill(os.getpid(), signal.SIGTERM)  # the campaign's handler runs here, in the main thread
            sum(range(1000))  # (at the next instructions at the latest)
        except Exception:  # as a library that catches everything
            pass
        return {"ran": True}

    camp.stages = []
    camp._add(Stage("last" if caught else "verify-last", {"n": 1}, (), last))
    with pytest.raises(CampaignStopped) as exc:
        camp.run(progress=lambda line: None)
    assert exc.value.exit_code == EXIT_CODES["terminated"] == 143
    assert "campaign stopped (terminated: SIGTERM)" in str(exc.value)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the campaign's handlers are gone again


# ---------------------------------------------------------------- the stress test over python-can-remote


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A bench on python-can-remote (127.0.0.1): the server, a twin process, a second listener; and a campaign
    folder whose sweeps, identification, tuning and build are done."""
    d = tmp_path_factory.mktemp("campaign-stress")
    with _remote_server(d) as channel:
        listener = Listener("remote", channel)
        twin = _twin(channel, d, d / "twin.err", max_seconds=7200)  # serves the whole module
        try:
            _wait_twin(listener, twin)
            toml = d / "campaign.toml"
            toml.write_text(BENCH.format(interface="remote", channel=channel, arm="true", seeds="[0]", duration=2.0))
            r = subprocess.run(
                [sys.executable, "-m", "remsa_tune.cli", "campaign", str(toml), "--out", str(d / "c")],
                capture_output=True,
                text=True,
                timeout=900,
            )
            assert r.returncode == 0, r.stderr
            yield d, channel, listener
        finally:
            _stop(twin)
            listener.close()


def _quiet(listener: Listener, quiet_s: float = 0.5, bound_s: float = 30.0) -> None:
    """Wait until the listener has seen no new frame for quiet_s (bounded)."""
    bound = time.monotonic() + bound_s
    n = -1
    while time.monotonic() < bound and len(listener.frames) != n:
        n = len(listener.frames)
        time.sleep(quiet_s)


def _stress(bench, n: int, seed: int) -> list[str]:
    d, channel, listener = bench
    rng = random.Random(seed)
    failures = []
    for j in range(n):
        sig = rng.choice([signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
        reason = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hangup"}[sig]
        delay = rng.uniform(0.3, 8.0)
        toml = d / f"stress-{seed}-{j}.toml"
        toml.write_text(
            BENCH.format(
                interface="remote",
                channel=channel,
                arm="true",
                seeds=f"[{1000 * seed + 2 * j + 1}, {1000 * seed + 2 * j + 2}]",
                duration=2.0,
            )
        )
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "remsa_tune.cli", "campaign", str(toml), "--out", str(d / "c")],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            time.sleep(delay)
            finished_first = proc.poll() is not None
            sent_at = len(listener.frames)
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=300)
            _quiet(listener)  # the last frames (in flight through the server) reach the listener
            if finished_first:
                assert proc.returncode == 0, err
            else:
                assert proc.returncode in (EXIT_CODES[reason], -sig), err  # -sig: before the package's first line ran
                assert "Traceback" not in err, err
                _no_motion_after_stop(list(listener.frames), sent_at)
            _logs_complete(d / "c")
        except AssertionError as exc:
            failures.append(f"campaign {j} ({reason} after {delay:.2f} s, exit {proc.returncode}): {str(exc)[:200]} ... {err[-800:]}")
    return failures


@pytest.mark.slow  # 5 minutes; its campaign 4 (SIGINT 1.02 s in) once ran to exit 0, fixed: see the sympy test above
def test_signals_at_random_moments_of_a_campaign(bench):
    """Five campaigns of two verification runs each, a random signal at a random moment: every time the right
    exit code, complete logs, and no bench motion after the stop (seen by the listener)."""
    assert _stress(bench, 5, seed=1) == []


@pytest.mark.slow
def test_one_hundred_signals_at_random_moments_of_a_campaign(bench):
    failures = _stress(bench, 100, seed=100)
    print(f"\n{100 - len(failures)} of 100 signalled campaigns ended safely")
    assert failures == []
