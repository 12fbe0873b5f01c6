# ruff: noqa: F811
# (the rig's module fixtures are imported from test_rig by name, which is how pytest finds them)
"""The CANopen transport (rig.drive_link, rig.canopen_node): the whole loop over CANopen against the
twin's CiA 402 drive on the virtual bus, with g as over the native frames; NMT and 402 transitions,
fault reset and quick stop seen by a second listener; the drive's own reaction to a master killed
with SIGKILL (0x6007 on its consumer-heartbeat time-out), seen on python-can-remote on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from test_rig import (  # noqa: F401 - fixtures, found by name
    FAULT_CASES,
    RAMP_TICKS,
    _estop_after,
    _remote_server,
    _scenario,
    _stop,
    build,
    codegen_run,
    rig_dir,
    tuning,
    tuning_file,
)

from remsa_tune import params as P
from remsa_tune.resources import data_path
from remsa_tune.rig import drive_link as dl
from remsa_tune.rig.can_io import FAULTS, STATES, codecs
from remsa_tune.rig.canopen_node import EMCY_HEARTBEAT, CanopenTwinNode
from remsa_tune.rig.safety import EXIT_CODES
from remsa_tune.rig.workflow import run_rig

from conftest import assert_one_line_error, run_cli

EDS = data_path("remsa_drive.eds")
NODE = 1
TPDO1, TPDO2, RPDO1, EMCY, SYNC, NMT, MASTER_HB = 0x181, 0x281, 0x201, 0x81, 0x80, 0x000, 0x77F


def _drain(bus: can.BusABC) -> list[can.Message]:
    out, m = [], bus.recv(timeout=0)
    while m is not None:
        out.append(m)
        m = bus.recv(timeout=0)
    return out


def _statusword(m: can.Message) -> int:
    return int.from_bytes(m.data[:2], "little")


def _states(frames) -> list[str]:
    """The drive's 402 states as its TPDOs report them, each change once."""
    seq: list[str] = []
    for m in frames:
        if m.arbitration_id in (TPDO1, TPDO2):
            s = dl.state_402(_statusword(m))
            if not seq or seq[-1] != s:
                seq.append(s)
    return seq


def _tpdo1_current_permille(m: can.Message) -> int:
    return int.from_bytes(m.data[3:5], "little", signed=True)  # statusword 16, mode 8, current actual 16


def _controlwords(frames) -> list[int]:
    seq: list[int] = []
    for m in frames:
        if m.arbitration_id == RPDO1:
            cw = int.from_bytes(m.data[:2], "little")
            if not seq or seq[-1] != cw:
                seq.append(cw)
    return seq


def _run(tuning, build, folder: Path, name: str, transport: str, **kw):
    """run_rig on its own virtual channel with a second listener on it: (result, frames the listener saw)."""
    channel = f"remsa-canopen-{name}"
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        res = run_rig(
            tuning,
            P.nominal(),
            kw.pop("scenario", _scenario(duration_s=2.0, seed=3)),
            log_path=folder / f"{name}.blf",
            build_dir=build,
            channel=channel,
            transport=transport,
            eds=EDS if transport == "canopen" else None,
            **kw,
        )
        return res, _drain(listener)
    finally:
        listener.shutdown()


def test_canopen_run_matches_native_and_its_start_and_stop_are_on_the_bus(tuning, build, rig_dir):
    """The same tuning, scenario, seed and lockstep clock over the native frames and over CANopen: g within
    0.3 points; the listener sees NMT start, the 402 states to operation enabled, current flowing, then (a
    completed run) disable operation, shutdown and NMT stop with the drive's current at 0."""
    native, nframes = _run(tuning, build, rig_dir, "native", "native")
    co, frames = _run(tuning, build, rig_dir, "canopen", "canopen")
    assert native.reason == co.reason == "completed", (native.summary["detail"], co.summary["detail"])
    g_n, g_c = native.summary["fit_ratio_pct"], co.summary["fit_ratio_pct"]
    assert abs(g_c - g_n) <= 0.3, (g_n, g_c)
    assert g_n > 50  # a loop that tracks, not two equally broken runs
    assert not any(m.arbitration_id in (RPDO1, NMT, MASTER_HB) for m in nframes)  # native: no CANopen
    ids = [m.arbitration_id for m in frames]
    assert not any(m.arbitration_id == SYNC and m.data for m in frames)  # 0x80 is SYNC here, never a DRIVE_CMD
    # NMT start first and NMT stop last, for this node
    nmt = [bytes(m.data) for m in frames if m.arbitration_id == NMT]
    assert nmt[0] == bytes([dl.NMT_START, NODE]) and nmt[-1] == bytes([dl.NMT_STOP, NODE])
    assert ids.index(NMT) < ids.index(RPDO1) < ids.index(SYNC) < ids.index(TPDO1)
    states = _states(frames)
    assert states == [
        "SWITCH ON DISABLED",
        "READY TO SWITCH ON",
        "SWITCHED ON",
        "OPERATION ENABLED",
        "SWITCHED ON",
        "READY TO SWITCH ON",
    ], states
    cws = _controlwords(frames)
    assert cws[:4] == [dl.CW_DISABLE_VOLTAGE, dl.CW_SHUTDOWN, dl.CW_SWITCH_ON, dl.CW_ENABLE_OPERATION], cws
    assert cws[-2:] == [dl.CW_DISABLE_OPERATION, dl.CW_SHUTDOWN], cws
    # one SYNC per tick (and per step of the start and of the safe stop), a TPDO answering each
    n_sync = ids.count(SYNC)
    assert n_sync >= co.ticks + co.summary["safe_stop"]["ramp_ticks"]
    assert ids.count(TPDO1) == n_sync
    tp = [m for m in frames if m.arbitration_id == TPDO1]
    enabled = [m for m in tp if dl.state_402(_statusword(m)) == "OPERATION ENABLED"]
    assert max(abs(_tpdo1_current_permille(m)) for m in enabled) > 10  # the drive carried current
    assert _tpdo1_current_permille(tp[-1]) == 0 and dl.state_402(_statusword(tp[-1])) == "READY TO SWITCH ON"
    # after NMT stop the drive answers no SYNC
    assert TPDO1 not in ids[len(ids) - 1 - ids[::-1].index(NMT) :]
    drive = co.summary["drive"]
    assert drive["transport"] == "canopen" and drive["target"] == "current 0x2071"
    assert drive["states_402"][:4] == states[:4]


def test_canopen_fault_stop_sends_quick_stop(tuning, build, rig_dir):
    """A stop that is not a completion (here an interrupt) ends with quick stop, then disable voltage: the
    drive's quick stop active, switch on disabled, its current 0, then NMT stop; exit code of the interrupt."""
    res, frames = _run(tuning, build, rig_dir, "quickstop", "canopen", interrupt_after_ticks=800)
    assert res.reason == "interrupted" and res.exit_code == EXIT_CODES["interrupted"]
    assert _controlwords(frames)[-2:] == [dl.CW_QUICK_STOP, dl.CW_DISABLE_VOLTAGE]
    states = _states(frames)
    assert states[-3:] == ["OPERATION ENABLED", "QUICK STOP ACTIVE", "SWITCH ON DISABLED"], states
    tp = [m for m in frames if m.arbitration_id == TPDO1]
    assert _tpdo1_current_permille(tp[-1]) == 0
    assert bytes([m for m in frames if m.arbitration_id == NMT][-1].data) == bytes([dl.NMT_STOP, NODE])


@pytest.mark.parametrize("reason", [r for r in FAULT_CASES if r != "interrupted"])
def test_every_watchdog_stop_over_canopen_is_on_the_bus(tuning, build, rig_dir, reason):
    """Each watchdog fault of the native tests (sensor time-out, stale counter, checksum, angle, pressure and
    current limits), now over CANopen: a listener sees the loop's ramp of the RPDO target to exactly 0 A (one
    SYNC per step, the drive still enabled), then quick stop and disable voltage, the drive's quick stop active
    and switch on disabled with its current 0, NMT stop, and the bench's REmSA off and STATUS fault with the
    reason's code."""
    kw = dict(FAULT_CASES[reason])
    res, frames = _run(tuning, build, rig_dir, f"fault-{reason}", "canopen", scenario=_scenario(duration_s=2.0), **kw)
    assert res.reason == reason, res.summary["detail"]
    assert res.exit_code == EXIT_CODES[reason] == 3 and 0 < res.ticks < 8000
    assert res.summary["safe_stop"]["ok"] is True
    _assert_quick_stop_on_the_bus(frames, reason)


def test_an_estop_frame_over_canopen_is_a_quick_stop_on_the_bus(tuning, build, rig_dir):
    """An ESTOP frame from a third node while the loop drives over CANopen: reason estop, and the same safe
    tail on the bus (ramp, quick stop, disable voltage, NMT stop, REmSA off, STATUS fault estop)."""
    channel, done = "remsa-canopen-fault-estop", {}  # _run's channel for the name fault-estop
    operator = can.Bus(interface="virtual", channel=channel)

    def target():
        done["result"] = _run(tuning, build, rig_dir, "fault-estop", "canopen", scenario=_scenario(duration_s=10.0))  # on channel

    th = threading.Thread(target=target, daemon=True)
    th.start()
    _estop_after(operator, th, TPDO1)
    res, frames = done["result"]
    assert res.reason == "estop" and res.exit_code == 3 and res.summary["safe_stop"]["ok"] is True
    _assert_quick_stop_on_the_bus(frames, "estop")


def _assert_quick_stop_on_the_bus(frames, reason: str) -> None:
    """A stop that is not a completion, as a second listener saw it (see the two tests above)."""
    # the ramp: the last RPDOs with enable operation carry the target current (mA) down to exactly 0
    rpdo = [m for m in frames if m.arbitration_id == RPDO1]
    cw = [int.from_bytes(m.data[:2], "little") for m in rpdo]
    last_enabled = max(i for i, c in enumerate(cw) if c == dl.CW_ENABLE_OPERATION)
    ramp = [int.from_bytes(m.data[3:7], "little", signed=True) for m in rpdo[last_enabled - RAMP_TICKS : last_enabled + 1]]
    assert ramp[-1] == 0 and all(abs(b) <= abs(a) for a, b in zip(ramp, ramp[1:])), ramp
    assert cw[last_enabled + 1 :] == [dl.CW_QUICK_STOP, dl.CW_DISABLE_VOLTAGE]
    ids = [m.arbitration_id for m in frames]
    assert ids.count(SYNC) == ids.count(TPDO1)  # every step of the ramp and of the stop is a SYNC cycle
    states = _states(frames)
    assert states[-3:] == ["OPERATION ENABLED", "QUICK STOP ACTIVE", "SWITCH ON DISABLED"], states
    tp = [m for m in frames if m.arbitration_id == TPDO1]
    assert _tpdo1_current_permille(tp[-1]) == 0
    assert bytes([m for m in frames if m.arbitration_id == NMT][-1].data) == bytes([dl.NMT_STOP, NODE])
    assert TPDO1 not in ids[len(ids) - 1 - ids[::-1].index(NMT) :]  # a stopped node answers no SYNC
    # the bench side: REmSA off, then STATUS fault with this reason's code
    remsa, status = codecs()["REMSA_CMD"], codecs()["STATUS"]
    last_remsa = [remsa.decode(m.data) for m in frames if m.arbitration_id == remsa.frame_id][-1]
    last_status = [status.decode(m.data) for m in frames if m.arbitration_id == status.frame_id][-1]
    assert last_remsa["REM_Enable"] == 0 and last_remsa["REM_Damping"] == 0.0
    assert last_status["ST_State"] == STATES["fault"] and last_status["ST_Fault"] == FAULTS[reason]


def test_fault_reset_brings_a_faulted_drive_to_operation_enabled():
    """A drive that powers up in FAULT: the master's start sends fault reset (a rising bit 7), then the 402
    sequence; a listener sees fault -> switch on disabled -> ... -> operation enabled, and the drive's error
    code cleared."""
    ch = "remsa-canopen-faultreset"
    twin_bus, master_bus, listener = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    try:
        twin = CanopenTwinNode(twin_bus, P.nominal(), EDS, start_in_fault=True)
        log: list[can.Message] = []

        def put(msg, _log):
            master_bus.send(msg)
            twin.service()

        drive = dl.CanopenDrive(put, EDS)

        def receive(timeout_s):
            for m in _drain(master_bus):
                log.append(m)
                drive.on_frame(m)

        drive.start(log, receive)
        assert drive.enabled and twin.state == "OPERATION ENABLED" and twin.error_code == 0
        frames = _drain(listener)
        states = _states(frames)
        assert states == ["FAULT", "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"], states
        assert dl.CW_FAULT_RESET in _controlwords(frames)
    finally:
        twin.stop()
        for b in (twin_bus, master_bus, listener):
            b.shutdown()


def test_lost_master_in_process_reacts_as_0x6007_says():
    """No master heartbeat for longer than 0x1016's time-out: the drive's current 0 at once, FAULT (0x6007 = 1),
    an EMCY 0x8130 and the event TPDO, on the bus; no reaction while the heartbeats come."""
    ch = "remsa-canopen-lost"
    twin_bus, master_bus, listener = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    try:
        twin = CanopenTwinNode(twin_bus, P.nominal(), EDS)
        assert twin.timeout_s == pytest.approx(0.2) and twin.abort_option == 1

        def put(msg, _log):
            master_bus.send(msg)
            twin.service()

        drive = dl.CanopenDrive(put, EDS)
        drive.start(None, lambda t: [drive.on_frame(m) for m in _drain(master_bus)])
        for _ in range(50):
            drive.send_current(5.0, None)
        assert twin.current == pytest.approx(5.0) and twin.state == "OPERATION ENABLED"
        t_hb = twin.t_master
        assert t_hb is not None
        assert not twin.watch_master(t_hb + twin.timeout_s * 0.9)
        assert twin.watch_master(t_hb + twin.timeout_s * 1.1)  # the clock of the check, not a sleep
        assert twin.current == 0.0 and twin.state == "FAULT"
        frames = _drain(listener)
        emcy = [m for m in frames if m.arbitration_id == EMCY]
        assert int.from_bytes(emcy[-1].data[:2], "little") == EMCY_HEARTBEAT
        ev = [m for m in frames if m.arbitration_id == TPDO2][-1]
        assert dl.state_402(_statusword(ev)) == "FAULT" and int.from_bytes(ev.data[2:4], "little", signed=True) == 0
        assert int.from_bytes(ev.data[4:6], "little") == EMCY_HEARTBEAT
    finally:
        twin.stop()
        for b in (twin_bus, master_bus, listener):
            b.shutdown()


@pytest.mark.parametrize(("option", "states"), [(2, ["SWITCH ON DISABLED"]), (3, ["QUICK STOP ACTIVE", "SWITCH ON DISABLED"])])
def test_lost_master_with_another_abort_option(tmp_path, option, states):
    """0x6007 = 2 (disable voltage) or 3 (quick stop) in the EDS: on the lost master the drive's current is 0 at
    once and it goes through those states (not FAULT), with the heartbeat EMCY 0x8130 on the bus."""
    eds = tmp_path / f"abort{option}.eds"
    old = "[6007]\nParameterName=Abort connection option code\nObjectType=0x7\nDataType=0x0003\nAccessType=rw\nDefaultValue=1\n"
    assert old in EDS.read_text()
    eds.write_text(EDS.read_text().replace(old, old.replace("DefaultValue=1", f"DefaultValue={option}")))
    ch = f"remsa-canopen-abort{option}"
    twin_bus, master_bus, listener = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    try:
        twin = CanopenTwinNode(twin_bus, P.nominal(), eds)
        assert twin.abort_option == option

        def put(msg, _log):
            master_bus.send(msg)
            twin.service()

        drive = dl.CanopenDrive(put, eds)
        drive.start(None, lambda t: [drive.on_frame(m) for m in _drain(master_bus)])
        for _ in range(50):
            drive.send_current(5.0, None)
        assert twin.current == pytest.approx(5.0) and twin.state == "OPERATION ENABLED"
        _drain(listener)
        assert twin.watch_master(twin.t_master + twin.timeout_s * 1.1)  # the clock of the check, not a sleep
        assert twin.current == 0.0 and twin.state == states[-1]
        frames = _drain(listener)
        assert _states(frames) == states
        assert all(int.from_bytes(m.data[2:4], "little", signed=True) == 0 for m in frames if m.arbitration_id == TPDO2)
        emcy = [m for m in frames if m.arbitration_id == EMCY]
        assert len(emcy) == 1 and int.from_bytes(emcy[0].data[:2], "little") == EMCY_HEARTBEAT
    finally:
        twin.stop()
        for b in (twin_bus, master_bus, listener):
            b.shutdown()


def test_a_torque_target_carries_the_current_in_per_mille_of_the_rated_current(tmp_path):
    """An EDS whose RPDO maps the target torque 0x6071 instead of 0x2071: the master sends mode 10 (cyclic
    synchronous torque) and per mille of 0x6075, the drive applies it (to its 70 mA resolution)."""
    eds = tmp_path / "torque.eds"
    eds.write_text(EDS.read_text().replace("DefaultValue=0x20710020", "DefaultValue=0x60710010"))
    ch = "remsa-canopen-torque"
    twin_bus, master_bus = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    try:
        twin = CanopenTwinNode(twin_bus, P.nominal(), eds)

        def put(msg, _log):
            master_bus.send(msg)
            twin.service()

        drive = dl.CanopenDrive(put, eds)
        assert drive.torque and drive.report()["target"] == "torque 0x6071"
        drive.start(None, lambda t: [drive.on_frame(m) for m in _drain(master_bus)])
        drive.send_current(5.0, None)
        rated = int(dl.od_default(dl.load_eds(eds, NODE), 0x6075)) * 1e-3
        assert twin.mode == dl.MODE_CST and twin.current == pytest.approx(round(5.0 / rated * 1e3) * rated / 1e3)
        assert abs(twin.current - 5.0) <= rated / 2e3
    finally:
        twin.stop()
        for b in (twin_bus, master_bus):
            b.shutdown()


def test_an_eds_for_another_cycle_period_is_refused(capsys, tmp_path, tuning_file):
    eds = tmp_path / "slow.eds"
    old = "ParameterName=Communication cycle period\nObjectType=0x7\nDataType=0x0007\nAccessType=rw\nDefaultValue=250\n"
    assert old in EDS.read_text()
    eds.write_text(EDS.read_text().replace(old, old.replace("=250", "=1000")))
    assert "DefaultValue=1000" in eds.read_text()
    argv = ("--interface", "virtual", "--transport", "canopen", "--eds", str(eds))
    code, _, err = run_cli(capsys, "run", "--tuning", str(tuning_file), *argv)
    assert_one_line_error(code, err, "0x1006 = 1000 us", "250 us")


class _TimedListener:
    """A second node on the remote bus: every frame with the monotonic time it arrived (its own thread)."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="remote", channel=channel)
        self.frames: list[tuple[float, can.Message]] = []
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
                self.frames.append((time.monotonic(), m))

    def wait_for(self, pred, bound_s: float) -> bool:
        end = time.monotonic() + bound_s
        while time.monotonic() < end:
            if any(pred(m) for _, m in list(self.frames)):
                return True
            time.sleep(0.05)
        return False

    def close(self):
        self._run = False
        self.thread.join(timeout=2)
        self.bus.shutdown()


def test_sigkill_of_the_loop_the_twin_drive_stops_its_current_within_its_timeout(build, tuning_file, rig_dir):
    """The loop (`remsa-tune run --transport canopen`) and the twin (`remsa-tune twin --transport canopen`) as
    their own processes on python-can-remote (127.0.0.1); the loop is SIGKILLed while the drive carries
    current. A listener sees the drive react by itself: no master heartbeat for 0x1016's 200 ms, then its
    event TPDO with FAULT and current 0 and an EMCY 0x8130, and no current after it."""
    with _remote_server(rig_dir) as channel:
        lis = _TimedListener(channel)
        twin = loop = None
        try:
            cli = [sys.executable, "-m", "remsa_tune.cli"]
            co = ["--transport", "canopen", "--eds", str(EDS), "--interface", "remote", "--channel", channel]
            twin = subprocess.Popen(
                [*cli, "twin", *co, "--max-seconds", "120"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=rig_dir
            )
            assert lis.wait_for(lambda m: m.arbitration_id == 0x700 + NODE, 60), "the twin's drive never sent a heartbeat"
            loop = subprocess.Popen(
                [*cli, "run", "--tuning", str(tuning_file), "--build", str(build), "--no-twin", "--arm", "--clock", "lockstep"]
                + [*co, "--duration", "120", "--log", str(rig_dir / "killed.blf"), "--force"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                cwd=rig_dir,
            )

            def carrying(m):
                return (
                    m.arbitration_id == TPDO1
                    and dl.state_402(_statusword(m)) == "OPERATION ENABLED"
                    and abs(_tpdo1_current_permille(m)) > 10
                )

            assert lis.wait_for(carrying, 120), f"the drive never carried current; loop: {loop.poll()}"
            os.kill(loop.pid, signal.SIGKILL)
            loop.wait(timeout=10)
            assert loop.returncode == -signal.SIGKILL

            def reacted(m):
                return m.arbitration_id == TPDO2 and dl.state_402(_statusword(m)) == "FAULT"

            assert lis.wait_for(reacted, 10), "the drive did not react to the lost master"
            frames = list(lis.frames)
            t_hb = max(t for t, m in frames if m.arbitration_id == MASTER_HB)
            t_react, ev = next((t, m) for t, m in frames if reacted(m))
            timeout_s = dl.heartbeat_timeout_s(dl.load_eds(EDS, NODE))
            assert timeout_s == pytest.approx(0.2)
            delay = t_react - t_hb
            print(f"drive reaction {delay * 1e3:.0f} ms after the master's last heartbeat (time-out {timeout_s * 1e3:.0f} ms)")
            # no earlier than the time-out (less the remote bus's jitter), and within it plus the node's 5 ms check
            # and the two remote hops (bounded generously: the machine is shared)
            assert timeout_s - 0.03 <= delay <= timeout_s + 0.5, delay
            assert int.from_bytes(ev.data[2:4], "little", signed=True) == 0  # the current actual: 0
            emcy = [m for t, m in frames if m.arbitration_id == EMCY and t >= t_hb]
            assert emcy and int.from_bytes(emcy[0].data[:2], "little") == EMCY_HEARTBEAT
            after = [m for t, m in frames if t > t_react and m.arbitration_id in (TPDO1, TPDO2)]
            assert all(int.from_bytes(m.data[3:5] if m.arbitration_id == TPDO1 else m.data[2:4], "little", signed=True) == 0 for m in after)
        finally:
            if loop is not None and loop.poll() is None:
                loop.kill()
                loop.wait()
            _stop(twin)
            lis.close()


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (("--transport", "canopen"), ("--eds",)),
        (("--eds", "data/remsa_drive.eds"), ("--eds", "--transport")),
        (("--transport", "canopen", "--eds", "missing.eds"), ("EDS file missing.eds: no such file",)),
    ],
)
def test_bad_transport_options_are_one_line(capsys, tmp_path, tuning_file, argv, needles):
    code, _, err = run_cli(capsys, "run", "--tuning", str(tuning_file), "--interface", "virtual", "--log", str(tmp_path / "r.blf"), *argv)
    assert_one_line_error(code, err, *needles)


def test_an_eds_without_the_target_is_refused(capsys, tmp_path, tuning_file):
    broken = tmp_path / "drive.eds"
    broken.write_text(EDS.read_text().replace("DefaultValue=0x20710020", "DefaultValue=0x00000000"))
    code, _, err = run_cli(
        capsys, "run", "--tuning", str(tuning_file), "--interface", "virtual", "--transport", "canopen", "--eds", str(broken)
    )
    assert_one_line_error(code, err, f"EDS file {broken}", "0x2071")


def test_the_canopen_twin_refuses_a_wall_clock(capsys):
    code, _, err = run_cli(capsys, "twin", "--interface", "virtual", "--transport", "canopen", "--eds", str(EDS), "--clock", "wall")
    assert_one_line_error(code, err, "--transport canopen", "--clock lockstep")
