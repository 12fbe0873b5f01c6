# ruff: noqa: F811
"""A stop is never lost between bench runs (issue 20, U2 and D3).

A signal while a campaign's first verification run writes its files: that run's files are finished,
events.json records the stop, the campaign exits with the signal's code, and the second run never moves
the bench (seen by a second listener on the bus). The resume keeps the interrupted run's logs beside
the new ones. A stress test sends SIGINT, SIGTERM or SIGHUP at a random moment of each window of a
campaign: its start, a verification run's ticks and ramp, that run's finalisation, between the runs, the
baseline runs and the report (over python-can-remote on 127.0.0.1, a twin process and a listener on the bus).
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


def _logs_complete(folder: Path, kinds: tuple[str, ...] = ("verify",)) -> int:
    """Every verification run's (or kinds' runs') files under folder (stages and superseded) are complete; how many runs."""
    n = 0
    for ev_f in (f for kind in kinds for f in folder.glob(f"*/{kind}-*/run.events.json")):
        ev = json.loads(ev_f.read_text())
        assert len(pd.read_csv(ev_f.with_name("run.csv"))) == ev["ticks"]
        with can.BLFReader(str(ev_f.with_name("run.blf"))) as r:
            assert len(list(r)) == r.object_count > 0
        n += 1
    return n


# slow tier (111 s, the default suite's longest test, which took it past 10 min): a whole campaign over the
# virtual bus, twice. The default suite keeps its parts: a campaign's stop exits with the signal's code
# (test_a_stop_in_the_last_stage_is_never_lost), a run's files are finished on a signal (test_rig_files), a
# resume keeps the earlier logs (test_campaign_safety); the 100-signal stress test aims at the same window
@pytest.mark.slow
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

#: the stress campaigns' verification runs (the shortest that still has a run, a ramp and files to finish):
#: their moments are drawn in ticks, so a shorter run is not a narrower window
STRESS_DURATION_S = 0.5

#: the stages whose runs' files are checked: the verification runs and the paper baseline's
KINDS = ("verify", "baseline")

#: the windows a signal is aimed at, each as often (shuffled in blocks); the moment inside is random
WINDOWS = ("start", "run 1", "finalising run 1", "between runs", "run 2", "finalising run 2", "baseline runs", "report")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A bench on python-can-remote (127.0.0.1): the server, a twin process, a second listener; and a campaign
    folder whose sweeps, identification, tuning and build are done."""
    d = tmp_path_factory.mktemp("campaign-stress")
    with _remote_server(d) as channel:
        listener = Listener("remote", channel)
        twins = [_twin(channel, d, d / "twin.err", max_seconds=7200)]  # serves the whole module

        def restart_twin() -> None:
            """A fresh twin process: a plant at rest (a lockstep twin steps only on commands, so between runs its
            plant stays where the last run left it; runs that begin there may fault by themselves)."""
            _stop(twins[-1])
            twins.append(_twin(channel, d, d / f"twin-{len(twins)}.err", max_seconds=7200))
            drive, sensor = codecs()["DRIVE_CMD"], codecs()["SENSOR"].frame_id
            probe = can.Message(
                arbitration_id=drive.frame_id, data=drive.encode({"DRV_Current": 0.0, "DRV_Counter": 0}), is_extended_id=False
            )
            n0, bound = len(listener.frames), time.monotonic() + 120

            def answered() -> bool:  # a SENSOR frame since the restart (the listener holds the old twin's too)
                return any(m.arbitration_id == sensor for m in listener.frames[n0:])

            while not answered() and time.monotonic() < bound and twins[-1].poll() is None:
                listener.bus.send(probe)  # 0 A: a plant at rest stays at rest
                time.sleep(0.2)
            assert answered(), "the restarted twin never answered"
            _quiet(listener)

        try:
            _wait_twin(listener, twins[0])
            toml = d / "campaign.toml"
            toml.write_text(BENCH.format(interface="remote", channel=channel, arm="true", seeds="[0]", duration=STRESS_DURATION_S))
            r = subprocess.run(
                [sys.executable, "-m", "remsa_tune.cli", "campaign", str(toml), "--out", str(d / "c")],
                capture_output=True,
                text=True,
                timeout=900,
            )
            assert r.returncode == 0, r.stderr
            yield d, channel, listener, restart_twin
        finally:
            _stop(twins[-1])
            listener.close()


def _quiet(listener: Listener, quiet_s: float = 0.5, bound_s: float = 30.0) -> None:
    """Wait until the listener has seen no new frame for quiet_s (bounded)."""
    bound = time.monotonic() + bound_s
    n = -1
    while time.monotonic() < bound and len(listener.frames) != n:
        n = len(listener.frames)
        time.sleep(quiet_s)


def _no_run_started_after(frames: list[can.Message], sent_at: int, t_sig: float) -> None:
    """No run begins after the stop: a STATUS running that follows a final STATUS (or is a campaign's first) and
    came after the signal (index and the bus's own timestamp, which is later than the loop's send) is a new run."""
    moving = False
    for j, s in _status_states(frames):
        if s == STATES["running"] and not moving:
            assert j < sent_at or frames[j].timestamp <= t_sig, (
                f"a run started {frames[j].timestamp - t_sig:.3f} s after the stop (frame {j}, the signal at frame {sent_at})"
            )
        moving = s not in FINAL


def _nothing_commanded_after_stop(frames: list[can.Message], t_sig: float) -> None:
    """When no run was moving at the signal (the last STATUS on the bus before it, by the bus's timestamps, is a
    final one, or there is none), no DRIVE_CMD reaches the bus after it: the stop commands nothing."""
    drive = codecs()["DRIVE_CMD"].frame_id
    before = [s for j, s in _status_states(frames) if frames[j].timestamp <= t_sig]
    if before and before[-1] not in FINAL:
        return  # a run was moving: it ends in its safe stop (_no_motion_after_stop)
    late = [m.timestamp - t_sig for m in frames if m.arbitration_id == drive and m.timestamp > t_sig]
    assert not late, f"{len(late)} DRIVE_CMD after the stop while no run was moving (the first {late[0]:.3f} s after the signal)"


class _Campaign:
    """One campaign process: its progress lines (stderr, with the time and the listener's frame count at which
    each was read) and the bus since it started (read as it comes: each STATUS with the time it was seen, the
    index of each DRIVE_CMD)."""

    def __init__(self, cmd: list[str], listener: Listener, stages: list[str]):
        self.listener, self.stages = listener, stages
        self.f0, self.t0 = len(listener.frames), time.monotonic()
        self.lines: list[tuple[str, float, int]] = []
        self.status: list[tuple[int, int, float]] = []  # (index since the start, ST_State, time seen)
        self.drives: list[int] = []
        self.pos = self.f0
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append((line.rstrip("\n"), time.monotonic(), len(self.listener.frames) - self.f0))

    def poll_bus(self) -> None:
        st, drive = codecs()["STATUS"], codecs()["DRIVE_CMD"].frame_id
        now, frames = time.monotonic(), self.listener.frames
        end = len(frames)
        for j in range(self.pos, end):
            m = frames[j]
            if m.arbitration_id == st.frame_id:
                self.status.append((j - self.f0, st.decode(m.data)["ST_State"], now))
            elif m.arbitration_id == drive:
                self.drives.append(j - self.f0)
        self.pos = end

    def frames(self) -> list[can.Message]:
        return list(self.listener.frames)[self.f0 :]

    def line(self, stage: str, what: str) -> tuple[float, int] | None:
        """(time, frame count) at which the line "<stage> <what>" was read, or None."""
        for text, t, f in list(self.lines):
            if text.split()[:2] == [stage, what]:
                return t, f
        return None

    def run_edges(self, k: int) -> tuple[tuple[int, float] | None, tuple[int, float] | None]:
        """Bench stage k's run on the bus: (index and time seen of its first STATUS running, of its final STATUS)
        (None: not yet)."""
        at = self.line(self.stages[k], "running")
        if at is None:
            return None, None
        begin = None
        for j, s, t in self.status:
            if j < at[1]:
                continue
            if begin is None and s == STATES["running"]:
                begin = (j, t)
            if s in FINAL:
                return begin, (j, t)
        return begin, None

    def moment(self) -> str:
        """Where the campaign is now, as seen from outside (its progress lines and the bus)."""
        if self.proc.poll() is not None:
            return "after the end"
        done = [k for k, st in enumerate(self.stages) if self.line(st, "done") is not None]
        inside = [k for k, st in enumerate(self.stages) if self.line(st, "running") is not None and k not in done]
        if inside:
            k = inside[-1]
            if self.stages[k] == "report":
                return "report"
            begin, end = self.run_edges(k)
            n = k + 1
            return f"preparing run {n}" if begin is None and end is None else f"run {n}" if end is None else f"finalising run {n}"
        if not done:
            return "start"
        k = done[-1]
        return "after the report" if self.stages[k] == "report" else f"between runs {k + 1}-{k + 2}"


def _due(c: _Campaign, window: str, u: float, span: dict, ticks: int) -> bool:
    """Whether the moment aimed at (the fraction u of window) has come."""
    now, stages = time.monotonic(), c.stages
    if window == "start":
        return now - c.t0 >= 0.05 + u * span.get("start", 3.0)
    if window in ("run 1", "run 2"):  # the m-th DRIVE_CMD of the run: a moment of its ticks or its ramp
        begin, _ = c.run_edges(int(window[-1]) - 1)
        return begin is not None and sum(j >= begin[0] for j in c.drives) >= 1 + int(u * ticks)
    if window.startswith("finalising"):
        _, end = c.run_edges(int(window[-1]) - 1)
        return end is not None and now - end[1] >= u * span[window]
    anchor = {"between runs": (stages[0], "done"), "baseline runs": (stages[2], "running"), "report": ("report", "running")}
    at = c.line(*anchor[window])
    return at is not None and now - at[0] >= u * span[window]


def _median(xs: list[float], default: float) -> float:
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else default


def _stress(bench, n: int, seed: int, progress=print) -> list[str]:
    """n campaigns, each stopped by a random signal at a random moment of a window of WINDOWS: every time the
    right exit code, complete logs, no run started and no DRIVE_CMD after the stop (seen by the listener)."""
    from collections import Counter

    from remsa_tune.params import nominal
    from remsa_tune.rig.safety import Watchdog

    d, channel, listener, restart_twin = bench
    rng = random.Random(seed)
    ts = nominal().controller.Ts
    ticks = round(STRESS_DURATION_S / ts) + round(Watchdog().ramp_s / ts)  # a run's DRIVE_CMDs: its ticks and its ramp
    failures: list[str] = []
    hit: Counter = Counter()
    aimed: Counter = Counter()
    signals: Counter = Counter()
    took: list[float] = []
    spans: dict[str, list[float]] = {}  # seconds from a window's anchor to its end, measured on every campaign

    serial = iter(range(10**6))

    def toml_for() -> tuple[Path, list[str]]:
        """A campaign file of the next two verification seeds (never used before: every stage after codegen runs)."""
        k = next(serial)
        a, b = 1000 * seed + 2 * k + 1, 1000 * seed + 2 * k + 2
        toml = d / f"stress-{seed}-{k}.toml"
        toml.write_text(BENCH.format(interface="remote", channel=channel, arm="true", seeds=f"[{a}, {b}]", duration=STRESS_DURATION_S))
        return toml, [f"verify-0-{a}", f"verify-0-{b}", f"baseline-0-{a}", f"baseline-0-{b}", "report"]

    def cmd(toml: Path) -> list[str]:
        return [sys.executable, "-m", "remsa_tune.cli", "campaign", str(toml), "--out", str(d / "c")]

    def learn(c: _Campaign) -> None:
        """The windows' lengths on this machine now: from the start to the first stage, a run's final STATUS to
        its stage's end, the first run's stage end to the second run's first STATUS running, the baselines, the
        report."""
        first, t_end = c.line(c.stages[0], "running"), time.monotonic()
        if first:
            spans.setdefault("start", []).append(first[0] - c.t0)
        for k in (0, 1):
            _, end = c.run_edges(k)
            fin = c.line(c.stages[k], "done")
            if end is not None and fin is not None:
                spans.setdefault(f"finalising run {k + 1}", []).append(fin[0] - end[1])
        a, (b, _) = c.line(c.stages[0], "done"), c.run_edges(1)
        if a and b:
            spans.setdefault("between runs", []).append(b[1] - a[0])
        b, e = c.line(c.stages[2], "running"), c.line(c.stages[3], "done")
        if b and e:
            spans.setdefault("baseline runs", []).append(e[0] - b[0])
        r = c.line("report", "running")
        if r:
            spans.setdefault("report", []).append((c.line("report", "done") or (t_end, 0))[0] - r[0])

    def faulted(c: _Campaign) -> str | None:
        """The fault a verification run ended with by itself (no signal sent: the campaign stopped on its own),
        checked as a safe end: exit 1, one line, its files complete, nothing sent after that run's final STATUS."""
        err = "\n".join(t for t, _, _ in c.lines)
        last = err.strip().splitlines()[-1] if err.strip() else ""
        if c.proc.returncode == 0 or "the run ended with '" not in last:
            return None
        assert c.proc.returncode == 1 and "Traceback" not in err, err[-2000:]
        _no_motion_after_stop(c.frames(), max((j for j, s, _ in c.status if s in FINAL), default=0))
        _logs_complete(d / "c", KINDS)
        return last.split("the run ended with '")[1].split("'")[0]

    def ended_by_itself(c: _Campaign) -> None:
        c.reader.join(timeout=30)
        _quiet(listener)
        c.poll_bus()

    # a reference campaign, not signalled: it ends with exit 0, and it measures the windows
    bench_faults: list[str] = []  # verification runs that ended in a fault of their own (a seed's road), redone
    for _ in range(5):
        toml, stages = toml_for()
        ref = _Campaign(cmd(toml), listener, stages)
        while ref.proc.poll() is None:
            ref.poll_bus()
            time.sleep(0.002)
        ended_by_itself(ref)
        fault = faulted(ref)
        if fault is None:
            break
        bench_faults.append(f"{toml.name}: {fault}")
        progress(f"reference campaign {toml.name}: a verification run ended in {fault} by itself (no signal); a fresh twin, new seeds")
        restart_twin()
    assert ref.proc.returncode == 0, "\n".join(t for t, _, _ in ref.lines)[-2000:]
    _logs_complete(d / "c", KINDS)
    learn(ref)
    windows = ", ".join(f"{k} {v[0]:.2f}" for k, v in spans.items())
    progress(f"reference campaign: {time.monotonic() - ref.t0:.1f} s; windows [s]: {windows}")

    order: list[str] = []
    j = again = 0
    while j < n:
        if not order:
            order = list(WINDOWS)
            rng.shuffle(order)
        window = order[-1]
        sig = rng.choice([signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
        reason = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hangup"}[sig]
        u = rng.random()  # where in the window
        toml, stages = toml_for()
        c = _Campaign(cmd(toml), listener, stages)
        span = {k: _median(v, 1.0) for k, v in spans.items()}

        finished_first = False
        while True:
            c.poll_bus()
            if c.proc.poll() is not None:
                finished_first = True
                break
            if _due(c, window, u, span, ticks):
                break
            time.sleep(0.001)
        moment = c.moment()
        sent_at, t_sig = len(c.frames()), time.time()
        if not finished_first:
            c.proc.send_signal(sig)
        err = ""
        try:
            c.proc.wait(timeout=300)
            if finished_first:  # it ended before the moment came: a run's own fault (checked, then redone), or exit 0
                ended_by_itself(c)
                fault = faulted(c)
                if fault is not None:
                    bench_faults.append(f"{toml.name}: {fault}")
                    again += 1
                    assert again <= 3, f"{again} campaigns in a row faulted by themselves, each on a fresh twin: {bench_faults[-again:]}"
                    progress(
                        f"campaign {j + 1}/{n} ({toml.name}): a verification run ended in {fault} by itself, before the signal; "
                        "a fresh twin, new seeds"
                    )
                    restart_twin()
                    continue
            c.reader.join(timeout=30)
            err = "\n".join(t for t, _, _ in c.lines)
            _quiet(listener)  # the last frames (in flight through the server) reach the listener
            if finished_first:
                assert c.proc.returncode == 0, err
            else:
                # -sig: a SIGINT before the package's first line ran, a SIGTERM or SIGHUP before the campaign installs its
                # handlers (the imports: nothing written, nothing moved), or any after the campaign returned (docs/safety.md);
                # and there, once its last stage is done, while the interpreter frees its modules, no handler runs: exit 0
                codes = (EXIT_CODES[reason], -sig) + ((0,) if c.line("report", "done") else ())
                assert c.proc.returncode in codes, err
                assert "Traceback" not in err, err
                frames = c.frames()
                _no_motion_after_stop(frames, sent_at)
                _no_run_started_after(frames, sent_at, t_sig)
                _nothing_commanded_after_stop(frames, t_sig)
            _logs_complete(d / "c", KINDS)
            ok = "safe"
        except AssertionError as exc:
            ok = "FAILED"
            what = f"campaign {j} ({reason} aimed at {window}, hit {moment}, exit {c.proc.returncode})"
            failures.append(f"{what}: {str(exc)[:300]} ... {err[-800:]}")
        order.pop()
        j, again = j + 1, 0
        c.poll_bus()
        learn(c)
        took.append(time.monotonic() - c.t0)
        aimed[window] += 1
        hit[moment] += 1
        signals[signal.Signals(sig).name] += 1
        progress(
            f"campaign {j}/{n}: {signal.Signals(sig).name} aimed at {window}, hit {moment}, exit {c.proc.returncode}: {ok} "
            f"({took[-1]:.1f} s; {len(failures)} failed so far)"
        )
    progress(f"signals: {dict(signals)}")
    progress(f"aimed at: {dict(aimed)}")
    progress(f"moments hit: {dict(sorted(hit.items()))}")
    progress(f"per campaign: median {_median(took, 0.0):.1f} s, max {max(took):.1f} s, total {sum(took):.0f} s")
    progress(f"verification runs that faulted by themselves before a signal (checked safe, campaign redone): {bench_faults}")
    return failures


def _flushed(line: str) -> None:
    print(line, flush=True)  # (run with -s to read a long run while it goes)


# 11 minutes with its bench (load 14); the 5-campaign version's campaign 4 (SIGINT 1.02 s in) once ran to exit 0:
# fixed, see the sympy test above
@pytest.mark.slow
def test_signals_at_random_moments_of_a_campaign(bench):
    """Eight campaigns of two verification runs and two baseline runs each, a random signal at a random moment
    of each window (start, a run, its finalisation, between runs, the baselines, the report): every time the
    right exit code, complete logs, and no bench motion after the stop (seen by the listener)."""
    assert _stress(bench, len(WINDOWS), seed=1, progress=_flushed) == []


@pytest.mark.slow
def test_one_hundred_signals_at_random_moments_of_a_campaign(bench):
    failures = _stress(bench, 100, seed=int(os.environ.get("REMSA_STRESS_SEED", "100")), progress=_flushed)
    print(f"\n{100 - len(failures)} of 100 signalled campaigns ended safely", flush=True)
    assert failures == []
