# ruff: noqa: F811
# (the rig's module fixtures are imported from test_rig by name, which is how pytest finds them)
"""Node-side protection (issue 20, U4/U5): no process can send after SIGKILL, so the drive itself must drop
its current when DRIVE_CMD stops. The twin node does it after safety.DRIVE_CMD_TIMEOUT_MS and sends its
own STATUS; a SECOND listener on the bench's bus sees it, after the loop process (mid-run, mid-ramp)
or the gateway's python-can-remote server (127.0.0.1 only) was killed."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from test_rig import _free_port, _remote_server, _stop, _wait_listening, build, codegen_run, rig_dir, tuning_file  # noqa: F401
from test_rig_safety import Listener

from remsa_tune.rig.can_io import FAULTS, STATES, codecs
from remsa_tune.rig.safety import LOCKSTEP_DRIVE_CMD_TIMEOUT_MS

LOOP = """
import sys
from remsa_tune import params as P
from remsa_tune.rig.safety import Watchdog
from remsa_tune.rig.workflow import load_verified_tuning, run_rig
from remsa_tune.sim.simulate import Scenario
tuning_file, build, channel, log, ramp_s = sys.argv[1:6]
sc = Scenario(c_em_N_s_m=0.0, compensation="mf", road_convention="paper", duration_s=60.0, seed=0)
res = run_rig(load_verified_tuning(tuning_file), P.nominal(), sc, interface="remote", channel=channel, arm=True,
              with_twin=False, log_path=log, build_dir=build, clock="lockstep", watchdog=Watchdog(ramp_s=float(ramp_s)))
print(res.reason)
"""


def _twin(channel: str, cwd: Path, err: Path, max_seconds: float = 120) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "remsa_tune.cli", "twin", "--interface", "remote", "--channel", channel, "--max-seconds", str(max_seconds)],
        stdout=subprocess.DEVNULL,
        stderr=err.open("w"),
        cwd=cwd,
    )


def _wait_twin(listener: Listener, twin) -> None:
    """Probe with 0 A commands until the twin answers (a twin at rest stays at rest, and 0 A never times out)."""
    drive = codecs()["DRIVE_CMD"]
    probe = can.Message(arbitration_id=drive.frame_id, data=drive.encode({"DRV_Current": 0.0, "DRV_Counter": 0}), is_extended_id=False)
    bound = time.monotonic() + 60
    while listener.count("SENSOR") == 0 and time.monotonic() < bound and twin.poll() is None:
        listener.bus.send(probe)
        time.sleep(0.2)
    assert listener.count("SENSOR") > 0, "the twin process never answered"


def _node_status_after_last_command(listener: Listener) -> tuple[float, float]:
    """(the last DRIVE_CMD's current, ms from it to the node's own STATUS fault) as the listener saw them;
    the node's STATUS is the first STATUS fault after the last DRIVE_CMD (a loop killed mid-ramp may
    have sent its own STATUS stopping, or running, after its last command: those are the loop's, not the node's)."""
    bound = time.monotonic() + 30  # a bound, not a timing assertion
    st = codecs()["STATUS"]
    drive = codecs()["DRIVE_CMD"]
    while time.monotonic() < bound:
        frames = list(listener.frames)
        last = max((j for j, m in enumerate(frames) if m.arbitration_id == drive.frame_id), default=-1)
        after = [m for m in frames[last + 1 :] if m.arbitration_id == st.frame_id]
        after = [m for m in after if st.decode(m.data)["ST_State"] not in (STATES["running"], STATES["stopping"])]
        if last >= 0 and after:
            d = st.decode(after[0].data)
            assert d["ST_State"] == STATES["fault"] and d["ST_Fault"] == FAULTS["bus_lost"], d
            current = drive.decode(frames[last].data)["DRV_Current"]
            return current, (after[0].timestamp - frames[last].timestamp) * 1e3
        time.sleep(0.05)
    raise AssertionError("no STATUS from the node after the last DRIVE_CMD")


def _loop(tuning_file, build, channel: str, log: Path, ramp_s: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", LOOP, str(tuning_file), str(build), channel, str(log), str(ramp_s)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=log.parent,
    )


def _check(listener: Listener, twin_err: Path, twin) -> tuple[float, float]:
    current, ms = _node_status_after_last_command(listener)
    assert current != 0.0  # the kill left a current commanded: only the node's own time-out removes it
    # the twin process runs lockstep (as the loop): its time-out is the lockstep one; it did not trip while
    # commands flowed (0.9: the listener's timestamps are taken on its side of the websocket)
    assert ms >= LOCKSTEP_DRIVE_CMD_TIMEOUT_MS * 0.9
    _stop(twin)
    line = [ln for ln in twin_err.read_text().splitlines() if "set to 0 A by the node" in ln]
    assert len(line) == 1, twin_err.read_text()
    print(f"\nnode time-out: last command {current:.2f} A, node STATUS {ms:.1f} ms later on the bus; twin: {line[0]}")
    return current, ms


@pytest.mark.parametrize("moment", ["mid-run", "mid-ramp"])
def test_sigkill_of_the_loop_the_node_drops_its_current(rig_dir, tuning_file, build, moment):
    """SIGKILL of the loop process mid-run, or mid-ramp (a 1 s safe-stop ramp after SIGTERM): the twin sets
    its current to 0 itself after the time-out and says so on the bus, seen by a second listener."""
    err = rig_dir / f"twin-timeout-{moment}.err"
    with _remote_server(rig_dir) as channel:
        listener = Listener("remote", channel)
        twin = _twin(channel, rig_dir, err)
        loop = None
        try:
            _wait_twin(listener, twin)
            loop = _loop(tuning_file, build, channel, rig_dir / f"killed-{moment}.blf", 1.0)
            listener.wait_for("DRIVE_CMD", 2000, bound_s=120)
            if moment == "mid-ramp":
                loop.send_signal(signal.SIGTERM)
                bound = time.monotonic() + 60
                st = codecs()["STATUS"]
                while time.monotonic() < bound and not any(
                    m.arbitration_id == st.frame_id and st.decode(m.data)["ST_State"] == STATES["stopping"] for m in list(listener.frames)
                ):
                    time.sleep(0.001)
                n = listener.count("DRIVE_CMD")
                listener.wait_for("DRIVE_CMD", n + 50, bound_s=60)  # well inside the 4000-command ramp
            loop.kill()
            loop.wait()
            _check(listener, err, twin)
        finally:
            _stop(loop)
            _stop(twin)
            listener.close()


def test_sigkill_of_the_bus_server_the_node_drops_its_current(rig_dir, tuning_file, build):
    """The loop reaches the bench through a gateway (a python-can-remote server bridging to the bench's bus
    server, both on 127.0.0.1); the gateway is SIGKILLed mid-run: the twin on the bench's bus drops its current
    after the time-out and sends its STATUS, seen by a second listener on the bench's bus."""
    err = rig_dir / "twin-timeout-gateway.err"
    with _remote_server(rig_dir) as bench:
        port = _free_port()
        gateway = subprocess.Popen(
            [sys.executable, "-m", "can_remote", "-i", "remote", "-c", bench, "-H", "127.0.0.1", "-p", str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            cwd=rig_dir,
        )
        listener = Listener("remote", bench)
        twin = _twin(bench, rig_dir, err)
        loop = None
        try:
            _wait_listening(port, gateway)
            _wait_twin(listener, twin)
            loop = _loop(tuning_file, build, f"127.0.0.1:{port}", rig_dir / "gateway-killed.blf", 0.05)
            listener.wait_for("DRIVE_CMD", 2000, bound_s=120)
            gateway.kill()
            gateway.wait()
            _check(listener, err, twin)
        finally:
            _stop(loop)
            _stop(gateway)
            _stop(twin)
            listener.close()


def test_the_wall_clock_node_drops_its_current_after_its_time_out():
    """The twin node on its own clock (as a real drive): DRIVE_CMD at 5 A, then silence: after
    DRIVE_CMD_TIMEOUT_MS its applied current is 0 and its own STATUS (fault, bus_lost) is on the bus, seen by
    a listener; while the commands flowed it never tripped. In-process, python-can's virtual bus."""
    from remsa_tune import params as P
    from remsa_tune.rig.safety import DRIVE_CMD_TIMEOUT_MS
    from remsa_tune.rig.twin_node import TwinNode

    channel = "remsa-node-timeout-wall"
    node = TwinNode(can.Bus(interface="virtual", channel=channel), P.nominal(), clock="wall")
    assert node.drive_timeout_s == DRIVE_CMD_TIMEOUT_MS * 1e-3
    listener = Listener("virtual", channel)
    ctrl = can.Bus(interface="virtual", channel=channel)
    drive = codecs()["DRIVE_CMD"]
    node.start()
    try:
        for k in range(200):  # 5 A every 1 ms for 0.2 s (well inside the time-out each time)
            ctrl.send(
                can.Message(
                    arbitration_id=drive.frame_id, data=drive.encode({"DRV_Current": 5.0, "DRV_Counter": k % 4}), is_extended_id=False
                )
            )
            time.sleep(0.001)
        assert node.timeouts == [] and node.current == 5.0
        bound = time.monotonic() + 30  # a bound, not a timing assertion
        while not node.timeouts and time.monotonic() < bound:
            time.sleep(0.01)
        listener.wait_for("STATUS", 1, bound_s=30)
    finally:
        node.stop()
        ctrl.shutdown()
        node.bus.shutdown()
        listener.close()
    (rec,) = node.timeouts
    assert node.current == 0.0 and rec["current_A"] == 5.0 and rec["silent_ms"] >= DRIVE_CMD_TIMEOUT_MS
    (name, status) = [(n, d) for n, d in listener.decoded() if n == "STATUS"][0]
    assert status["ST_State"] == STATES["fault"] and status["ST_Fault"] == FAULTS["bus_lost"]
    print(f"\nwall-clock node: 0 A after {rec['silent_ms']:.1f} ms without DRIVE_CMD (time-out {DRIVE_CMD_TIMEOUT_MS:g} ms)")
