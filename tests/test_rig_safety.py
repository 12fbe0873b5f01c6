# ruff: noqa: F811
# (the rig's module fixtures are imported from test_rig by name, which is how pytest finds them)
"""The rig loop on a bench: every fault and signal ends in the one safe stop (checked on the bus by a
second listener and in the files), limits and deployments that are refused, frames against the DBC's
own text, real-time options, and interrupted runs of the real CLI at random times."""

from __future__ import annotations

import gc
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pandas as pd
import pytest
from test_rig import (  # noqa: F401 - fixtures, found by name
    DBC,
    _assert_logs_complete,
    _assert_safe_tail,
    _events,
    _frames,
    _free_port,
    _remote_server,
    _scenario,
    _stop,
    _twin_process,
    _wait_listening,
    build,
    codegen_run,
    rig_dir,
    tuning,
    tuning_file,
)

from remsa_tune import params as P
from remsa_tune.rig.can_io import FAULTS, STATES, codecs
from remsa_tune.rig.loop import FRESH, RigLoop, SensorReading, Watch
from remsa_tune.rig.rt import RtOptions
from remsa_tune.rig.safety import EXIT_CODES, Watchdog
from remsa_tune.rig.twin_node import TwinFaults
from remsa_tune.rig.workflow import prepare_step, run_rig

from conftest import assert_one_line_error, run_cli

# ---------------------------------------------------------------- helpers

#: wall-clock runs of these tests ask for SCHED_FIFO where they may (root, as on CI): the machine is shared
RT = RtOptions(priority=10) if os.geteuid() == 0 else RtOptions()
RT_ARGS = ("--rt-priority", "10") if os.geteuid() == 0 else ()


class Listener:
    """A second node on the loop's bus: records every frame it sees (its own thread), can send."""

    def __init__(self, interface: str, channel: str):
        self.bus = can.Bus(interface=interface, channel=channel)
        self.frames: list[can.Message] = []
        self._run = True
        self.thread = threading.Thread(target=self._listen, daemon=True)
        self.thread.start()

    def _listen(self):
        while self._run:
            try:
                m = self.bus.recv(timeout=0.05)
            except Exception:  # noqa: BLE001 - the bus went away
                return
            if m is not None:
                self.frames.append(m)

    def count(self, name: str) -> int:
        fid = codecs()[name].frame_id
        return sum(m.arbitration_id == fid for m in list(self.frames))

    def wait_for(self, name: str, n: int, bound_s: float = 60.0) -> None:
        bound = time.monotonic() + bound_s  # a bound, not a timing assertion
        while self.count(name) < n and time.monotonic() < bound:
            time.sleep(0.01)
        assert self.count(name) >= n

    def decoded(self) -> list[tuple[str, dict]]:
        db = cantools.database.load_file(DBC)
        return [
            (db.get_message_by_frame_id(m.arbitration_id).name, db.decode_message(m.arbitration_id, m.data, decode_choices=False))
            for m in self.frames
        ]

    def close(self):
        self._run = False
        self.thread.join(timeout=2)
        self.bus.shutdown()


def _in_thread(fn):
    done = {}

    def target():
        done["result"] = fn()

    th = threading.Thread(target=target, daemon=True)
    th.start()
    return th, done


def _blf_complete(blf: Path) -> list[can.Message]:
    """Every object of the BLF decodes, as many as its header counts (readable to its last frame)."""
    with can.BLFReader(str(blf)) as reader:
        count = reader.object_count
        msgs = list(reader)
    assert len(msgs) == count > 0
    return msgs


def _check_stop_on_bus(listener: Listener, reason: str) -> None:
    """What the second listener saw: the safe tail with the reason's fault code (the ramp, REmSA off, STATUS)."""
    _assert_safe_tail(listener.decoded(), reason)


# ---------------------------------------------------------------- frames against the DBC's own text


def test_frames_follow_the_dbc_rules_rates_and_timestamps(rig_dir, tuning, build):
    """Every frame the loop sends follows the checksum and counter rules as the DBC's comments state them
    (parsed from the text here), STATUS and REMSA_CMD go out every CycleTime_us while running, and the
    log's timestamps never go back."""
    res, log = None, rig_dir / "dbc-rules.blf"
    res = run_rig(tuning, P.nominal(), _scenario(duration_s=1.0), log_path=log, build_dir=build, channel="remsa-test-dbc-rules")
    assert res.reason == "completed"
    db = cantools.database.load_file(DBC)
    msgs = _blf_complete(log)
    stamps = np.array([m.timestamp for m in msgs])
    assert np.all(np.diff(stamps) >= 0)
    assert _events(log)["log"]["timestamps_raised"] == 0  # in log order by construction, none had to be raised
    sent = [m for m in msgs if not m.is_rx]
    assert {db.get_message_by_frame_id(m.arbitration_id).name for m in sent} == {"DRIVE_CMD", "STATUS", "REMSA_CMD"}
    counters = {}
    for m in sent:
        msg = db.get_message_by_frame_id(m.arbitration_id)
        raw = int.from_bytes(m.data, "little")
        for s in msg.signals:
            if s.name.endswith("Checksum"):
                rule = re.fullmatch(
                    r"Checksum: (\d+) - \(\(sum of the frame's \w+ (\d+)-bit groups, this field "
                    r"zeroed\) \+ \(frame ID AND 0xFF\)\) modulo (\d+)\.",
                    s.comment,
                )
                assert rule, s.comment
                top, bits, mod = (int(g) for g in rule.groups())
                assert bits == s.dbc.attributes["ChecksumGroupBits"].value and mod == top + 1 == 1 << s.length
                body = raw & ~(((1 << s.length) - 1) << s.start)
                total = sum((body >> (bits * j)) & ((1 << bits) - 1) for j in range(8 * msg.length // bits))
                assert (raw >> s.start) & ((1 << s.length) - 1) == top - (total + (m.arbitration_id & 0xFF)) % mod
            if s.name.endswith("Counter"):
                mod = int(re.search(r"previous value \+ 1 modulo (\d+)", s.comment).group(1))
                assert mod == s.dbc.attributes["CounterModulo"].value
                value = (raw >> s.start) & ((1 << s.length) - 1)
                expect = (
                    1
                    if "first frame of a run carries 1" in s.comment and s.name not in counters
                    else (counters.get(s.name, value - 1) + 1) % mod
                )
                assert value == expect, (s.name, value, expect)
                counters[s.name] = value
    assert set(counters) == {"DRV_Counter", "ST_Counter", "REM_Counter"}
    # rates: between two STATUS frames of the running test, CycleTime_us / 250 us drive commands
    names = [db.get_message_by_frame_id(m.arbitration_id).name for m in sent]
    every = {n: db.get_message_by_name(n).dbc.attributes["CycleTime_us"].value // 250 for n in ("STATUS", "REMSA_CMD")}
    for name in ("STATUS", "REMSA_CMD"):
        at = [i for i, n in enumerate(names) if n == name]
        gaps = [sum(n == "DRIVE_CMD" for n in names[a:b]) for a, b in zip(at, at[1:])]
        assert every[name] == 40 and set(gaps[1:-2]) == {40}, (name, sorted(set(gaps)))


# ---------------------------------------------------------------- faults, checked on the bus


def test_foreign_drive_command_stops_the_run(rig_dir, tuning, build):
    """A DRIVE_CMD from another node (a second controller): reason foreign_controller, exit 8, safe tail on the bus."""
    channel, log = "remsa-test-foreign", rig_dir / "foreign.blf"
    other = Listener("virtual", channel)
    th, done = _in_thread(lambda: run_rig(tuning, P.nominal(), _scenario(duration_s=10.0), log_path=log, build_dir=build, channel=channel))
    try:
        other.wait_for("DRIVE_CMD", 2000)
        drive = codecs()["DRIVE_CMD"]
        other.bus.send(
            can.Message(arbitration_id=drive.frame_id, data=drive.encode({"DRV_Current": 5.0, "DRV_Counter": 1}), is_extended_id=False)
        )
        th.join(timeout=60)
        time.sleep(0.2)
    finally:
        other.close()
    res = done["result"]
    assert res.reason == "foreign_controller" and res.exit_code == EXIT_CODES["foreign_controller"] == 8
    _check_stop_on_bus(other, "foreign_controller")
    _assert_logs_complete(res, log)
    _assert_safe_tail(_frames(log), "foreign_controller")
    assert _events(log)["reason"] == "foreign_controller"


def test_overrun_stops_the_wall_clock_run(rig_dir, tuning, build):
    """Wall clock, the loop's thread held for 250 ms once (in-process twin stall), overrun bound 100 ms: reason overrun,
    exit 9, safe tail."""
    channel, log = "remsa-test-overrun", rig_dir / "overrun.blf"
    other = Listener("virtual", channel)
    try:
        res = run_rig(
            tuning,
            P.nominal(),
            _scenario(duration_s=3.0),
            log_path=log,
            build_dir=build,
            channel=channel,
            clock="wall",
            twin_faults=TwinFaults(stall_at_s=0.5, stall_s=0.25),
            watchdog=Watchdog(overrun_late_s=0.1, overrun_misses=400),
            rt_options=RT,
        )
        time.sleep(0.2)
    finally:
        other.close()
    assert res.reason == "overrun" and res.exit_code == 9, res.summary["detail"]
    # the stall after tick 2000 delays the next one past the 100 ms bound: the run cannot go beyond it; a machine
    # too busy for 4 kHz may end it earlier by 400 deadline misses in a row (the same watchdog, another trigger)
    assert res.ticks <= 2002, res.summary["detail"]
    _check_stop_on_bus(other, "overrun")
    _assert_logs_complete(res, log)
    lat = _events(log)["timing"]["latency"]
    assert max(w["worst_latency_us"] for w in lat["worst_stretches"]) == lat["max_us"]
    if res.ticks >= 2000:
        assert lat["max_us"] > 100_000 and "ms late" in res.summary["detail"], res.summary["detail"]
    else:  # a machine too busy for 4 kHz: a tick 100 ms late, or 400 misses in a row, before the stall
        assert re.search(r"started \d+\.\d+ ms late, \d+ deadline misses|400 deadline misses in a row", res.summary["detail"]), res.summary[
            "detail"
        ]


def test_a_stop_before_the_first_tick_commands_nothing(rig_dir, tuning, build):
    """A stop requested before a run starts (a campaign signalled while it prepares its next run, issue 20): the
    run ends with the signal's code and its files, and the bus sees no DRIVE_CMD and no REMSA_CMD from it, only
    its STATUS fault (a second listener): nothing was commanded, so there is nothing to ramp down."""
    from remsa_tune.rig.safety import StopRequest

    channel, log = "remsa-test-stopped-before", rig_dir / "stopped-before.blf"
    stop = StopRequest()
    stop.request("terminated", "SIGTERM")
    other = Listener("virtual", channel)
    try:
        res = run_rig(tuning, P.nominal(), _scenario(duration_s=1.0), log_path=log, build_dir=build, channel=channel, stop_request=stop)
        time.sleep(0.2)
    finally:
        other.close()
    assert res.reason == "terminated" and res.exit_code == EXIT_CODES["terminated"] == 143 and res.ticks == 0
    seen = other.decoded()
    assert not [n for n, _ in seen if n in ("DRIVE_CMD", "REMSA_CMD")], seen[:5]
    assert [(d["ST_State"], d["ST_Fault"]) for n, d in seen if n == "STATUS"] == [(STATES["fault"], FAULTS["terminated"])]
    ev = _events(log)
    assert ev["reason"] == "terminated" and ev["exit_code"] == 143 and ev["ticks"] == 0 and ev["safe_stop"]["ok"]
    assert len(pd.read_csv(log.with_suffix(".csv"))) == 0
    logged = [n for n, _ in _frames(log)]  # the log holds what was sent: the one STATUS
    assert logged.count("STATUS") == 1 and "DRIVE_CMD" not in logged and "REMSA_CMD" not in logged, logged


def test_operator_stop_event_and_telemetry(rig_dir, tuning, build):
    """stop_event set mid-run: reason operator_stop, exit 10, safe tail; telemetry got snapshots every 100 ticks
    with the named fields, and a last one with the stop reason."""
    channel, log = "remsa-test-operator", rig_dir / "operator.blf"
    stop = threading.Event()

    class Telemetry:
        def __init__(self):
            self.snaps = []

        def publish(self, snap):
            self.snaps.append(snap)
            if snap["tick"] >= 1000:
                stop.set()

    tel = Telemetry()
    other = Listener("virtual", channel)
    try:
        res = run_rig(
            tuning, P.nominal(), _scenario(duration_s=5.0), log_path=log, build_dir=build, channel=channel, telemetry=tel, stop_event=stop
        )
        time.sleep(0.2)
    finally:
        other.close()
    assert res.reason == "operator_stop" and res.exit_code == 10 and res.ticks == 1001
    _check_stop_on_bus(other, "operator_stop")
    _assert_logs_complete(res, log)
    ticks = [s["tick"] for s in tel.snaps]
    assert (
        ticks[:-1] == list(range(0, 1001, 100)) and tel.snaps[-1]["watchdog_state"] == "stopped: operator_stop; safe stop done, REmSA off"
    )
    fields = {
        "time_s",
        "tick",
        "theta_ref_deg",
        "theta_meas_deg",
        "i_cmd_A",
        "i_in_A",
        "i_limit_A",
        "p_a_bar",
        "p_b_bar",
        "p_min_bar",
        "p_max_bar",
        "watchdog_state",
        "fit_ratio_pct",
        "missed_ticks",
    }
    assert all(set(s) == fields for s in tel.snaps)
    mid = tel.snaps[5]
    assert mid["watchdog_state"] == "running" and mid["p_min_bar"] == 2.0 and mid["p_max_bar"] == 60.0
    assert mid["i_limit_A"] == P.nominal().drive.i_rated and isinstance(mid["missed_ticks"], int)  # the watchdog's
    df = pd.read_csv(log.with_suffix(".csv"))
    assert mid["theta_meas_deg"] == pytest.approx(df["theta_meas_deg"].iloc[500])


def _tmpfs(path: Path, size: str):
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()})")


def test_full_disk_stops_the_run_and_keeps_every_log(tmp_path, tuning, build):
    """The disk fills up mid-run (another writer takes all space): reason disk_full, exit 7, safe tail on the bus,
    and the BLF (to its last frame), the CSV and events.json are complete in the space the run reserved."""
    disk = tmp_path / "disk"
    _tmpfs(disk, "24m")
    channel, log = "remsa-test-disk", disk / "full.blf"
    other = Listener("virtual", channel)
    try:
        th, done = _in_thread(
            lambda: run_rig(tuning, P.nominal(), _scenario(duration_s=10.0), log_path=log, build_dir=build, channel=channel)
        )
        other.wait_for("DRIVE_CMD", 1000)
        with open(disk / "filler", "wb") as f:  # another program fills the disk
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        th.join(timeout=120)
        time.sleep(0.2)
        res = done["result"]
        assert res.reason == "disk_full" and res.exit_code == 7, res.summary["detail"]
        assert res.ticks < 40000
        _check_stop_on_bus(other, "disk_full")
        msgs = _blf_complete(log)
        assert msgs[-1].arbitration_id in (codecs()["STATUS"].frame_id, codecs()["SENSOR"].frame_id)
        df = _assert_logs_complete(res, log)
        ev = _events(log)
        assert ev["reason"] == "disk_full" and ev["ticks"] == len(df) == res.ticks
        assert res.summary["write_errors"] == [] and ev["log"]["error"] is None
        _assert_safe_tail(_frames(log), "disk_full")
        assert not list(disk.glob(".*reserve")) and not list(disk.glob(".*.tmp"))
    finally:
        other.close()
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_too_little_disk_space_is_refused_before_arming(tmp_path, tuning_file, build, capsys):
    """A 64 kB disk for a 20 s run: exit 2, one line naming the folder; nothing sent, nothing left behind."""
    disk = tmp_path / "small"
    _tmpfs(disk, "64k")
    try:
        listener = Listener("virtual", "remsa-test-small")
        code, out, err = run_cli(
            capsys,
            "run",
            "--tuning",
            tuning_file,
            "--interface",
            "virtual",
            "--channel",
            "remsa-test-small",
            "--log",
            disk / "run.blf",
            "--build",
            build,
        )
        time.sleep(0.1)
        listener.close()
        assert_one_line_error(code, err, str(disk), "MB")
        assert listener.frames == [] and list(disk.iterdir()) == []
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_twin_killed_ends_in_a_sensor_timeout(rig_dir, tuning, build):
    """The twin process is killed (SIGKILL) mid-run on the remote bus: the loop's timeout stops it with the ramp,
    seen by a second listener on the same server."""
    log = rig_dir / "twin-killed.blf"
    with _remote_server(rig_dir) as channel:
        twin = _twin_process(channel, rig_dir)
        other = Listener("remote", channel)
        try:
            drive = codecs()["DRIVE_CMD"]
            probe = can.Message(
                arbitration_id=drive.frame_id, data=drive.encode({"DRV_Current": 0.0, "DRV_Counter": 0}), is_extended_id=False
            )
            bound = time.monotonic() + 60
            while other.count("SENSOR") == 0 and time.monotonic() < bound and twin.poll() is None:
                other.bus.send(probe)  # a twin at rest stays at rest
                time.sleep(0.2)
            assert other.count("SENSOR") > 0, "the twin process never answered"
            th, done = _in_thread(
                lambda: run_rig(
                    tuning,
                    P.nominal(),
                    _scenario(duration_s=30.0),
                    interface="remote",
                    channel=channel,
                    arm=True,
                    with_twin=False,
                    log_path=log,
                    build_dir=build,
                    clock="lockstep",
                )
            )
            other.wait_for("SENSOR", 2000, bound_s=90)
            twin.kill()
            th.join(timeout=90)
            time.sleep(0.5)
        finally:
            other.close()
            _stop(twin)
    res = done["result"]
    assert res.reason == "sensor_timeout" and res.exit_code == 3
    _check_stop_on_bus(other, "sensor_timeout")
    _assert_logs_complete(res, log)


def test_bus_loss_is_one_line_and_its_own_exit_code(rig_dir, tuning_file, build):
    """The CAN server dies mid-run (remote bus): `run` ends with reason bus_lost, exit 6, one stderr line, no
    traceback, and its CSV, events.json and a BLF readable to its last frame."""
    log = rig_dir / "bus-lost.blf"
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", f"remsa-lost-{port}", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=rig_dir,
    )
    twin = None
    try:
        _wait_listening(port, server)
        channel = f"127.0.0.1:{port}"
        twin = _twin_process(channel, rig_dir)
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "remsa_tune.cli",
                "run",
                "--tuning",
                str(tuning_file),
                "--interface",
                "remote",
                "--channel",
                channel,
                "--no-twin",
                "--arm",
                "--clock",
                "lockstep",
                "--duration",
                "60",
                "--log",
                str(log),
                "--build",
                str(build),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=rig_dir,
        )
        try:
            bound = time.monotonic() + 60
            while not (log.exists() and log.stat().st_size > 100_000) and proc.poll() is None and time.monotonic() < bound:
                time.sleep(0.05)
            server.kill()  # the bus is gone
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        _stop(twin)
        _stop(server)
    assert proc.returncode == EXIT_CODES["bus_lost"] == 6, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "bus_lost" in err
    ev = _events(log)
    assert ev["reason"] == "bus_lost" and ev["safe_stop"]["ok"] is False
    _blf_complete(log)
    assert len(pd.read_csv(log.with_suffix(".csv"))) == ev["ticks"]


# ---------------------------------------------------------------- signals to the CLI


def _cli(tuning_file, build, log: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "remsa_tune.cli",
            "run",
            "--tuning",
            str(tuning_file),
            "--interface",
            "virtual",
            "--duration",
            "30",
            "--log",
            str(log),
            "--build",
            str(build),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=log.parent,
    )


def _signalled_run(tuning_file, build, log: Path, sigs, delay_s: float, clock: str, between_s: float = 0.0):
    """Start `run`, wait until its log exists, wait delay_s, send the signals (between_s apart); returns
    (exit code, stderr)."""
    # the overrun bound at its widest: this shared machine stalls even a SCHED_FIFO thread for ~20 ms at times
    proc = _cli(tuning_file, build, log, "--clock", clock, "--overrun-ms", "100", *(RT_ARGS if clock == "wall" else ()))
    try:
        bound = time.monotonic() + 60
        while not log.exists() and proc.poll() is None and time.monotonic() < bound:
            time.sleep(0.01)
        assert log.exists() and proc.poll() is None
        time.sleep(delay_s)
        for j, s in enumerate(sigs):
            if j:
                time.sleep(between_s)
            proc.send_signal(s)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, err


def _assert_interrupted_run_is_safe(code: int, err: str, log: Path, reason: str) -> dict:
    assert code == EXIT_CODES[reason], err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and reason in err, err
    ev = _events(log)
    assert ev["reason"] == reason and ev["safe_stop"]["ok"] is True and ev["log"]["error"] is None
    msgs = _blf_complete(log)
    status = [m for m in msgs if m.arbitration_id == codecs()["STATUS"].frame_id]
    last = codecs()["STATUS"].decode(status[-1].data)
    assert last["ST_State"] == STATES["fault"] and last["ST_Fault"] == FAULTS[reason]
    _assert_safe_tail(_frames(log), reason)
    # every value numeric (dtype=float refuses any text), also when the stop came before the first tick: a
    # header-only CSV, which pandas alone reads as object columns (np.isfinite: TypeError)
    df = pd.read_csv(log.with_suffix(".csv"), dtype=float)
    assert len(df) == ev["ticks"] and np.isfinite(df.to_numpy()).all()
    return ev


@pytest.mark.parametrize(
    "sig,reason",
    # SIGHUP takes the same stop path as SIGTERM (one handler, its own exit code): slow tier, ~20 s on 2 cores
    [(signal.SIGTERM, "terminated"), pytest.param(signal.SIGHUP, "hangup", marks=pytest.mark.slow)],
)
def test_sigterm_and_sighup_are_safe_stops(rig_dir, tuning_file, build, sig, reason):
    """SIGTERM (a plain kill) and SIGHUP (a closed terminal) during `run`: the same safe stop as Ctrl-C,
    exit 143 / 129, every file complete."""
    log = rig_dir / f"signal-{reason}.blf"
    code, err = _signalled_run(tuning_file, build, log, [sig], 1.0, "lockstep")
    _assert_interrupted_run_is_safe(code, err, log, reason)


def test_second_signal_during_the_ramp_changes_nothing(rig_dir, tuning_file, build):
    """Ctrl-C, then SIGTERM 10 ms later (wall clock: inside the 50 ms ramp): exit 130, the full ramp, the second
    signal recorded in the events file."""
    log = rig_dir / "two-signals.blf"
    code, err = _signalled_run(tuning_file, build, log, [signal.SIGINT, signal.SIGTERM], 1.0, "wall", 0.01)
    if code == EXIT_CODES["overrun"] and "deadline misses" in err:  # the premise (a run at 4 kHz when the signal comes) failed
        pytest.skip(f"this machine did not keep 4 kHz for 1 s (the overrun watchdog ended the run first: {err.strip()})")
    ev = _assert_interrupted_run_is_safe(code, err, log, "interrupted")
    assert any(r.startswith("terminated") for r in ev["later_stop_requests"]), ev["later_stop_requests"]


def _stress(rig_dir, tuning_file, build, n: int, seed: int) -> list[str]:
    """n runs of the CLI, lockstep and wall alternately, SIGINT or SIGTERM at a random time; the failures."""
    rng = random.Random(seed)
    failures = []
    for j in range(n):
        clock = ("lockstep", "wall")[j % 2]
        sig, reason = rng.choice([(signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated")])
        delay = rng.uniform(0.0, 2.0)
        log = rig_dir / f"stress-{seed}-{j}.blf"
        try:
            code, err = _signalled_run(tuning_file, build, log, [sig], delay, clock)
            _assert_interrupted_run_is_safe(code, err, log, reason)
        except AssertionError as exc:
            failures.append(f"run {j} ({clock}, {reason}, {delay:.3f} s): {str(exc)[:200]}")
    return failures


# In the slow tier: its wall-clock runs need a machine that keeps 4 kHz for 2 s. The Python loop with the in-process
# twin costs about 150 us per tick (lockstep, idle 2-core VM; the same as before this round's rig merges), so a
# busy machine ends such a run by its overrun watchdog before the signal arrives, which this test would count as a
# failure. The lockstep safety tests (signals, ramps, faults) stay in the default suite.
@pytest.mark.slow
def test_interrupted_runs_at_random_times_end_safe(rig_dir, tuning_file, build):
    """4 runs (lockstep and wall) interrupted by SIGINT or SIGTERM at random times: all end safe with readable logs."""
    assert _stress(rig_dir, tuning_file, build, 4, seed=1) == []


@pytest.mark.slow
def test_fifty_interrupted_runs_end_safe(rig_dir, tuning_file, build):
    """The stress test of issue 10: 50 interrupted runs, 50 safe ends with readable logs."""
    failures = _stress(rig_dir, tuning_file, build, 50, seed=50)
    print(f"\n{50 - len(failures)} of 50 interrupted runs ended safely")
    assert failures == []


# ---------------------------------------------------------------- refused before anything is armed


@pytest.mark.parametrize(
    "option,value,needle",
    [
        ("--angle-limit-deg", "1e9", "--angle-limit-deg"),
        ("--angle-limit-deg", "-1", "--angle-limit-deg"),
        ("--angle-limit-deg", "nan", "--angle-limit-deg"),
        ("--pressure-max-bar", "1e9", "--pressure-max-bar"),
        ("--pressure-min-bar", "-1e9", "--pressure-min-bar"),
        ("--pressure-min-bar", "20", "pre-charge"),
        ("--pressure-max-bar", "inf", "--pressure-max-bar"),
        ("--rt-priority", "0", "--rt-priority"),
        ("--overrun-ms", "1e9", "--overrun-ms"),
        ("--cpu", "99", "--cpu"),
    ],
)
def test_bad_limits_are_refused(tmp_path, tuning_file, build, capsys, option, value, needle):
    """Limits beyond the hard limits of the parameter file and the DBC, non-finite or of the wrong sign: exit 2,
    one line naming the option; nothing written."""
    code, out, err = run_cli(
        capsys, "run", "--tuning", tuning_file, "--interface", "virtual", "--log", tmp_path / "x.blf", "--build", build, f"{option}={value}"
    )
    assert_one_line_error(code, err, needle)
    assert list(tmp_path.iterdir()) == []


def test_tampered_or_undigested_tuning_is_refused(tmp_path, tuning_file, build, capsys):
    """A tuning edited after it was written (P x 10), or without its digest: exit 2, one line naming the file."""
    d = json.loads(Path(tuning_file).read_text())
    d["pid"]["P"] *= 10
    bad = tmp_path / "tampered.json"
    bad.write_text(json.dumps(d))
    code, _, err = run_cli(capsys, "run", "--tuning", bad, "--interface", "virtual", "--log", tmp_path / "a.blf")
    assert_one_line_error(code, err, str(bad), "digest")
    del d["digest"]
    d["pid"]["P"] /= 10
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(d))
    code, _, err = run_cli(capsys, "run", "--tuning", bare, "--interface", "virtual", "--log", tmp_path / "b.blf")
    assert_one_line_error(code, err, str(bare), "digest")
    assert not (tmp_path / "a.blf").exists() and not (tmp_path / "b.blf").exists()


def test_build_folder_that_is_not_a_build_is_refused_unless_force(tmp_path, tuning_file, build, capsys):
    """--build on a folder holding other files: exit 2 naming --force, the files untouched; a build whose library
    was changed: refused; --force rebuilds it and runs."""
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("my notes")
    code, _, err = run_cli(
        capsys,
        "run",
        "--tuning",
        tuning_file,
        "--interface",
        "virtual",
        "--channel",
        "remsa-test-notabuild",
        "--duration",
        "0.1",
        "--log",
        tmp_path / "a.blf",
        "--build",
        folder,
    )
    assert_one_line_error(code, err, str(folder), "--force")
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]
    copy = tmp_path / "copy"
    shutil.copytree(build, copy)
    with open(copy / "libremsa_rt.so", "ab") as f:
        f.write(b"\0")
    code, _, err = run_cli(
        capsys,
        "run",
        "--tuning",
        tuning_file,
        "--interface",
        "virtual",
        "--channel",
        "remsa-test-notabuild",
        "--duration",
        "0.1",
        "--log",
        tmp_path / "b.blf",
        "--build",
        copy,
    )
    assert_one_line_error(code, err, "libremsa_rt.so")
    code, out, err = run_cli(
        capsys,
        "run",
        "--tuning",
        tuning_file,
        "--interface",
        "virtual",
        "--channel",
        "remsa-test-notabuild",
        "--duration",
        "0.1",
        "--log",
        tmp_path / "c.blf",
        "--build",
        copy,
        "--force",
        "--json",
    )
    assert code == 0, err
    assert json.loads(out)["reason"] == "completed"


# ---------------------------------------------------------------- real time


def test_refused_rt_scheduling_is_one_line_unless_required(tmp_path, tuning_file, build):
    """Without CAP_SYS_NICE, --rt-priority: one warning line and the run completes; with --require-rt: exit 2,
    one line, nothing armed."""
    setpriv = shutil.which("setpriv")
    if setpriv is None or os.geteuid() != 0:
        pytest.skip("needs root and setpriv to drop CAP_SYS_NICE")
    base = [
        setpriv,
        "--bounding-set=-sys_nice",
        "--inh-caps=-sys_nice",
        sys.executable,
        "-m",
        "remsa_tune.cli",
        "run",
        "--tuning",
        str(tuning_file),
        "--interface",
        "virtual",
        "--duration",
        "0.25",
        "--build",
        str(build),
        "--clock",
        "lockstep",
        "--rt-priority",
        "50",
    ]
    r = subprocess.run([*base, "--log", str(tmp_path / "a.blf")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stderr.splitlines() if "target" not in x]  # the verdict's warning, if a target is missed, aside
    assert len(lines) == 1 and "SCHED_FIFO 50" in r.stderr and "refused" in r.stderr, r.stderr
    assert _events(tmp_path / "a.blf")["realtime"]["refused"]
    r = subprocess.run([*base, "--require-rt", "--log", str(tmp_path / "b.blf")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--require-rt" in r.stderr, r.stderr
    assert not (tmp_path / "b.blf").exists()


def test_rt_options_are_granted_and_undone(rig_dir, tuning, build):
    """As root: SCHED_FIFO, locked memory, CPU affinity and the frozen gc for the loop, then the thread is back
    to its own scheduler, CPUs and gc; the summary carries the latency histogram and worst stretches."""
    if os.geteuid() != 0:
        pytest.skip("needs root for SCHED_FIFO")
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0), gc.isenabled())
    cpu = max(os.sched_getaffinity(0))
    res = run_rig(
        tuning,
        P.nominal(),
        _scenario(duration_s=0.5),
        log_path=rig_dir / "rt.blf",
        build_dir=build,
        channel="remsa-test-rt",
        clock="wall",
        rt_options=RtOptions(priority=10, cpu=cpu),
        watchdog=Watchdog(overrun_late_s=0.1, overrun_misses=400),
    )
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0), gc.isenabled()) == before
    # a machine too busy for 4 kHz ends the run by its overrun watchdog, which is what the watchdog is for:
    # the options must be granted and undone either way (the loop's speed is not what this test is about)
    assert res.reason in ("completed", "overrun"), res.summary["detail"]
    assert res.reason == "completed" or "deadline misses in a row" in res.summary["detail"], res.summary["detail"]
    assert res.summary["realtime"] == {"granted": [f"CPU {cpu}", "SCHED_FIFO 10", "memory locked", "gc frozen"], "refused": []}
    lat = res.summary["timing"]["latency"]
    assert sum(b["ticks"] for b in lat["histogram"]) == res.ticks
    assert res.ticks == 2000 or res.reason == "overrun"
    assert lat["misses"] == sum(b["ticks"] for b in lat["histogram"] if b["up_to_us"] > 250)
    assert all(s["ticks"] >= 1 for s in lat["worst_stretches"])


def test_rtcheck_reports_three_modes_and_a_verdict(capsys):
    """rtcheck --json: the ordinary scheduler, RT with a plain sleep and RT with the spin tail, each with its
    percentiles and histogram, and a verdict line."""
    code, out, err = run_cli(capsys, "rtcheck", "--seconds", "0.2", "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert list(rep["modes"]) == ["ordinary", "realtime", "realtime_spin"]
    for m in rep["modes"].values():
        assert m["ticks"] == 800 and sum(b["ticks"] for b in m["histogram"]) == 800
        assert m["p50_us"] <= m["p99_us"] <= m["max_us"]
    assert rep["verdict"].startswith("4 kHz is") and isinstance(rep["realistic"], bool)


def test_the_tick_allocates_no_tracked_object(tmp_path, tuning, build):
    """Decode, watchdog, compiled step, limit check, DRIVE_CMD encode and record, 2,000 times: no GC-tracked
    object is created (no dict, list, tuple or frame), so the collector has nothing to do in the loop."""
    params = P.nominal()
    sc = _scenario(duration_s=1.0)
    rt = prepare_step(tuning, params, sc, build)
    bus = can.Bus(interface="virtual", channel="remsa-test-alloc")
    try:
        loop = RigLoop(bus, rt, tuning.plant(params), sc, log_path=tmp_path / "unused.blf")
        sensor = codecs()["SENSOR"]
        frames = [
            sensor.encode(
                {
                    "SNS_LeverAngle": 0.01 * (k % 7),
                    "SNS_Force": k % 5,
                    "SNS_Counter": k % 16,
                    "SNS_PressureSel": k % 2,
                    ("SNS_PressureB" if k % 2 else "SNS_PressureA"): 18.0,
                }
            )
            for k in range(2000)
        ]
        watch = Watch(loop.wd, True, loop.Ts, rt.limits)
        s = SensorReading(18.0)
        drive = loop._tx["DRIVE_CMD"]
        gc.collect()
        gc.disable()
        try:
            before = gc.get_count()[0]
            for k in range(2000):
                ok = loop._unpack(frames[k], s)
                watch.sensor(k, FRESH if ok else 1, s.counter)
                i_in = loop.tick(k, s)
                watch.flags(k, rt.flags, s)
                drive.pack(drive.msg.data, k % 4, i_in)
                loop._record(k, s, i_in, 1e-5, 0.0, 2e-5)
            grown = gc.get_count()[0] - before
        finally:
            gc.enable()
    finally:
        bus.shutdown()
    assert grown < 20, f"{grown} GC-tracked objects in 2,000 ticks"  # one per tick would be 2,000


def test_the_twin_process_says_it_serves_and_ends_cleanly_when_its_bus_is_lost(rig_dir):
    """`remsa-tune twin` over python-can-remote: a line when it serves; the CAN server killed, it ends by
    itself with the bus-lost exit code and one stderr line, no traceback."""
    port = _free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", f"remsa-twinlost-{port}", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=rig_dir,
    )
    twin = None
    try:
        _wait_listening(port, server)
        twin = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "remsa_tune.cli",
                "twin",
                "--interface",
                "remote",
                "--channel",
                f"127.0.0.1:{port}",
                "--max-seconds",
                "60",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=rig_dir,
        )
        first = twin.stderr.readline()
        assert "twin serving on remote 127.0.0.1:" in first, first
        server.kill()
        out, err = twin.communicate(timeout=60)
    finally:
        _stop(twin)
        _stop(server)
    assert twin.returncode == EXIT_CODES["bus_lost"], err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "the bus was lost" in err, err
