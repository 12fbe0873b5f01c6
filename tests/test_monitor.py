"""The live monitor: the snapshot queue and running fit, then a real `remsa-tune run --monitor`
against the twin on the virtual bus, watched and stopped from a headless Chromium (two tabs),
the logs it leaves, and the replay of that log in the same page."""
# ruff: noqa: F811 - the rig's module fixtures (rig_dir, tuning_file, build) are imported from test_rig

from __future__ import annotations

import contextlib
import json
import math
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_rig import (  # noqa: F401 - fixtures
    _assert_safe_tail,
    _frames,
    _rig,
    _scenario,
    build,
    codegen_run,
    rig_dir,
    tuning,
    tuning_file,
)

from remsa_tune import metrics
from remsa_tune import params as P
from remsa_tune.metrics import RunningFit
from remsa_tune.monitor.link import FIELDS, MonitorLink
from remsa_tune.monitor.process import free_port
from remsa_tune.monitor.replay import blf_snapshots
from remsa_tune.rig.can_io import FAULTS

from conftest import assert_one_line_error, run_cli

pytestmark = pytest.mark.skipif(
    shutil.which("chromedriver") is None and not Path("/usr/bin/chromedriver").exists(), reason="needs chromedriver"
)
TICK = re.compile(r"tick <b>(\d+)</b>")


def _snap(k: int, state: str = "running") -> dict:
    return {
        "time_s": k * 0.025,
        "tick": 100 * k,
        "theta_ref_deg": math.sin(k),
        "theta_meas_deg": math.cos(k),
        "i_cmd_A": 1.0,
        "i_in_A": 1.0,
        "i_limit_A": 210.0,
        "p_a_bar": 18.0,
        "p_b_bar": 19.0,
        "p_min_bar": 2.0,
        "p_max_bar": 60.0,
        "watchdog_state": state,
        "fit_ratio_pct": 50.0,
        "missed_ticks": k,
    }


# ---------------------------------------------------------------- the link and the running fit


def test_link_keeps_order_and_drops_when_full_without_blocking():
    link = MonitorLink(capacity=8)
    for k in range(12):
        link.publish(_snap(k, f"state {k}"))
    assert link.pending == 8 and link.dropped == 4  # the 4 newest did not fit: dropped, not waited for
    got = link.drain()
    assert [s["tick"] for s in got] == [100 * k for k in range(8)]
    assert got[3]["watchdog_state"] == "state 3" and set(FIELDS) <= set(got[0])
    link.publish(_snap(20, "é" * 200))  # room again; a long state is truncated, not an error
    (last,) = link.drain()
    assert last["tick"] == 2000 and last["watchdog_state"].startswith("é")
    assert not link.stop_event.is_set()
    link.stop_event.set()
    assert link.stop_event.is_set()


def test_running_fit_equals_eq17_on_every_prefix():
    rng = np.random.default_rng(1)
    ref = np.cumsum(rng.standard_normal(5000)) * 0.01 + 3.0  # offset: the running sums must not cancel
    meas = ref + 0.05 * rng.standard_normal(5000)
    fit = RunningFit()
    for a in range(0, 5000, 100):
        fit.update(ref[a : a + 100], meas[a : a + 100])
        assert fit.pct == pytest.approx(metrics.fit_ratio_pct(ref[: a + 100], meas[: a + 100]), abs=1e-9)
    flat = RunningFit()
    flat.update(np.ones(10), np.ones(10))
    assert math.isnan(flat.pct)  # eq 17 is undefined for a constant reference, as metrics says


# ---------------------------------------------------------------- the loop's side of the interface


class _Recorder:
    """Any object with publish() is a telemetry sink; this one sets a threading.Event at a tick."""

    def __init__(self, stop_at_tick=None):
        self.snaps, self.stop_at_tick, self.stop_event = [], stop_at_tick, threading.Event()

    def publish(self, snapshot: dict) -> None:
        self.snaps.append(dict(snapshot))
        if self.stop_at_tick is not None and snapshot["tick"] >= self.stop_at_tick:
            self.stop_event.set()


INTERFACE = {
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


def test_loop_publishes_every_100th_tick_with_the_named_si_fields(rig_dir, tuning, build):
    rec = _Recorder()
    res, log = _rig(tuning, build, rig_dir, "tele", _scenario(duration_s=1.0), telemetry=rec)
    assert res.reason == "completed"
    body, final = rec.snaps[:-1], rec.snaps[-1]
    assert all(set(s) == INTERFACE for s in rec.snaps)
    assert [s["tick"] for s in body] == list(range(0, res.ticks, 100))
    df = pd.read_csv(log.with_suffix(".csv"))
    for s in body[1::17]:  # the values are the recorded tick's, in the table's units
        row = df.iloc[s["tick"]]
        assert s["time_s"] == pytest.approx(row["time_s"]) and s["p_a_bar"] == pytest.approx(row["p_a_bar"])
        assert s["theta_meas_deg"] == pytest.approx(row["theta_meas_deg"]) and s["i_in_A"] == pytest.approx(row["i_in_A"])
    assert body[5]["i_limit_A"] == pytest.approx(P.nominal().drive.i_rated)
    assert (body[5]["p_min_bar"], body[5]["p_max_bar"]) == pytest.approx((2.0, 60.0))
    assert {s["watchdog_state"] for s in body} == {"running"} and final["watchdog_state"] == "safe: completed"
    assert final["fit_ratio_pct"] == pytest.approx(res.summary["fit_ratio_pct"], abs=1e-9)  # all ticks: eq 17
    assert all(s["missed_ticks"] == 0 for s in rec.snaps)  # lockstep has no deadlines


def test_stop_event_ends_the_run_at_the_next_tick_as_an_operator_stop(rig_dir, tuning, build):
    rec = _Recorder(stop_at_tick=1000)
    res, log = _rig(tuning, build, rig_dir, "opstop", _scenario(duration_s=2.0), telemetry=rec, stop_event=rec.stop_event)
    assert (res.reason, res.exit_code, res.ticks) == ("operator_stop", 10, 1001)
    _assert_safe_tail(_frames(log), "operator_stop")
    assert len(pd.read_csv(log.with_suffix(".csv"))) == 1001
    assert rec.snaps[-1]["watchdog_state"] == "stopped: operator_stop; safe stop done, REmSA off"


def test_a_dead_monitor_never_holds_the_loop(rig_dir, tuning, build):
    """The monitor process killed before the run: the queue fills, snapshots are dropped, the run completes."""
    from remsa_tune.monitor.process import Monitor

    mon = Monitor(0, capacity=16).start()
    mon.proc.kill()
    mon.proc.join(10)
    try:
        res, _ = _rig(tuning, build, rig_dir, "deadmon", _scenario(duration_s=1.0), telemetry=mon.link, stop_event=mon.link.stop_event)
    finally:
        mon.close(0)
    assert res.reason == "completed" and res.exit_code == 0
    # 40 ticks' snapshots, the stop, the safe stop's ramp and settling, the outcome: all beyond 16 dropped
    assert mon.link.pending == 16 and mon.link.dropped >= 40 + 1 + 1 - 16


# ---------------------------------------------------------------- bad input


def test_monitor_port_out_of_range_is_a_one_line_error(rig_dir, tuning_file, capsys):
    code, _, err = run_cli(
        capsys, "run", "--tuning", tuning_file, "--interface", "virtual", "--log", rig_dir / "bad-port.blf", "--monitor", "70000"
    )
    assert_one_line_error(code, err, "--monitor 70000", "0..65535")
    assert not (rig_dir / "bad-port.blf").exists()


def test_monitor_port_in_use_is_refused_before_the_loop_runs(rig_dir, tuning_file, build, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code, _, err = run_cli(
            capsys,
            "run",
            "--tuning",
            tuning_file,
            "--interface",
            "virtual",
            "--build",
            build,
            "--log",
            rig_dir / "busy.blf",
            "--monitor",
            port,
        )
    assert_one_line_error(code, err, f"--monitor {port}", "cannot serve on 127.0.0.1")
    assert not (rig_dir / "busy.blf").exists()  # nothing armed, nothing written


def test_replay_of_a_missing_log_is_a_one_line_error(rig_dir, capsys):
    code, _, err = run_cli(capsys, "monitor", rig_dir / "nope.blf", "--port", "0", "--exit-at-end")
    assert_one_line_error(code, err, "nope.blf", "CAN log not found")


# ---------------------------------------------------------------- a live run in Chromium


def _wait_line(path: Path, pattern: str, proc, bound_s: float = 60.0) -> re.Match:
    end = time.monotonic() + bound_s
    while time.monotonic() < end:
        m = re.search(pattern, path.read_text() if path.exists() else "")
        if m:
            return m
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"{pattern!r} not in {path}: {path.read_text() if path.exists() else ''}")


def _listening_on(port: int) -> set[str]:
    """The local addresses of the TCP sockets listening on ``port`` (from /proc/net/tcp and tcp6)."""
    found = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(FileNotFoundError), open(name) as f:
            for line in f.readlines()[1:]:
                local, state = line.split()[1], line.split()[3]
                addr, hexport = local.split(":")
                if state == "0A" and int(hexport, 16) == port:  # 0A: LISTEN
                    found.add(socket.inet_ntoa(bytes.fromhex(addr)[::-1]) if len(addr) == 8 else addr)
    return found


def _tick(drv) -> int:
    from remsa_tune.monitor.browser import model_value

    m = TICK.search(model_value(drv, "figures") or "")
    return int(m.group(1)) if m else -1


def _until(cond, bound_s: float = 30.0, what: str = ""):
    end = time.monotonic() + bound_s
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"not within {bound_s} s: {what}")


@contextlib.contextmanager
def _cli_and_chromium(args: list[str], err_path: Path):
    """A `remsa-tune` subprocess (stderr to a file) and a headless Chromium; both ended on exit."""
    from remsa_tune.monitor.browser import chromium, quit_browser

    with open(err_path, "w") as err_f:
        proc = subprocess.Popen([sys.executable, "-m", "remsa_tune.cli", *args], stdout=subprocess.PIPE, stderr=err_f, text=True)
    drv = None
    try:
        drv = chromium()
        yield proc, drv
    finally:
        if drv is not None:
            quit_browser(drv)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def live(rig_dir, tuning_file, build):
    """`remsa-tune run --monitor PORT` (lockstep, long enough), watched from two tabs, stopped
    with the page's Stop button. Returns what was observed."""
    from remsa_tune.monitor.browser import (
        model_value,
        open_page,
        press_stop,
        rows_plotted,
    )

    port, log, err_path = free_port(), rig_dir / "live" / "run.blf", rig_dir / "live.stderr"
    log.parent.mkdir()
    args = [
        "run",
        "--tuning",
        str(tuning_file),
        "--interface",
        "virtual",
        "--duration",
        "600",
        "--log",
        str(log),
        "--build",
        str(build),
        "--monitor",
        str(port),
    ]
    obs = {"log": log, "port": port}
    with _cli_and_chromium(args, err_path) as (proc, drv):
        url = _wait_line(err_path, r"live monitor on (http://127\.0\.0\.1:\d+/)", proc).group(1)
        obs["url"] = url
        obs["html"] = urllib.request.urlopen(url, timeout=10).read().decode()
        obs["listening"] = _listening_on(port)
        open_page(drv, url)
        first_tab = drv.current_window_handle
        t1 = _until(lambda: _tick(drv) if _tick(drv) > 0 else None, what="a first tick on the page")
        t2 = _until(lambda: _tick(drv) if _tick(drv) > t1 else None, what="the tick advancing")
        obs["ticks_tab1"] = (t1, t2)
        obs["state_tab1"] = model_value(drv, "watchdog_state")
        obs["rows_tab1"] = rows_plotted(drv)
        drv.switch_to.new_window("tab")  # a second tab: its own session on the same stream
        open_page(drv, url)
        u1 = _until(lambda: _tick(drv) if _tick(drv) > t2 else None, what="the second tab's tick")
        obs["ticks_tab2"] = (u1, _until(lambda: _tick(drv) if _tick(drv) > u1 else None, what="tab 2 advancing"))
        obs["rows_tab2"] = rows_plotted(drv)
        drv.close()
        drv.switch_to.window(first_tab)
        t3 = _tick(drv)
        obs["ticks_after_tab2"] = (t3, _until(lambda: _tick(drv) if _tick(drv) > t3 else None, what="tab 1 after"))
        drv.save_screenshot(str(rig_dir / "live.png"))  # for a look when this fails
        obs["running_before_stop"] = proc.poll() is None
        press_stop(drv)
        obs["stdout"], _ = proc.communicate(timeout=60)
        obs["code"] = proc.returncode
        obs["final_state"] = model_value(drv, "watchdog_state")  # the page keeps what it was sent last
    obs["stderr"] = err_path.read_text()
    return obs


def test_live_page_is_served_locally_and_updates(live):
    assert live["url"] == f"http://127.0.0.1:{live['port']}/"
    assert live["listening"] == {"127.0.0.1"}  # loopback only, no other interface
    scripts = re.findall(r'<script[^>]+src="([^"]+)"', live["html"])
    assert scripts and all(s.startswith("/static/") for s in scripts), scripts  # BokehJS from this server, no CDN
    assert "http://" not in " ".join(scripts) and "https://" not in live["html"]
    t1, t2 = live["ticks_tab1"]
    assert 0 < t1 < t2 and t1 % 100 == 0
    assert live["state_tab1"] and "running" in live["state_tab1"]
    assert live["rows_tab1"] > 0


def test_a_second_tab_sees_the_same_run_and_does_not_disturb_it(live):
    u1, u2 = live["ticks_tab2"]
    assert live["ticks_tab1"][1] < u1 < u2 and live["rows_tab2"] > 0
    a, b = live["ticks_after_tab2"]
    assert a < b and live["running_before_stop"]  # the run went on after the second tab came and went


def test_stop_button_is_a_safe_stop_with_its_own_fault_code(live):
    assert live["code"] == 10, live["stderr"]
    err = [
        ln
        for ln in live["stderr"].splitlines()
        if ln.startswith("remsa-tune:") and "live monitor on" not in ln and not ln.startswith("remsa-tune: warning:")  # (the verdict's)
    ]
    assert len(err) == 1 and "operator_stop" in err[0] and "Traceback" not in live["stderr"]
    frames = _frames(live["log"])  # the BLF decodes to its last frame with python-can and the DBC
    _assert_safe_tail(frames, "operator_stop")
    last_status = [d for n, d in frames if n == "STATUS"][-1]  # then the lever's frames until it is at rest
    assert last_status["ST_Fault"] == FAULTS["operator_stop"] and {n for n, _ in frames[frames.index(("STATUS", last_status)) + 1 :]} <= {
        "SENSOR"
    }
    ev = json.loads(live["log"].with_suffix(".events.json").read_text())
    assert ev["reason"] == "operator_stop" and ev["safe_stop"]["ok"]
    df = pd.read_csv(live["log"].with_suffix(".csv"))
    assert len(df) == ev["ticks"] and np.isfinite(df.to_numpy()).all()
    assert ev["ticks"] >= live["ticks_after_tab2"][1]
    assert "stopped: operator_stop; safe stop done" in live["final_state"]  # the outcome reached the page


# ---------------------------------------------------------------- replay of that log


def test_replay_snapshots_are_the_logged_run(live):
    snaps = blf_snapshots(live["log"], P.nominal())
    df = pd.read_csv(live["log"].with_suffix(".csv"))
    body, final = snaps[:-1], snaps[-1]
    assert [s["tick"] for s in body] == list(range(0, 100 * len(body), 100))
    k = np.array([s["tick"] for s in body])
    np.testing.assert_allclose([s["theta_meas_deg"] for s in body], df["theta_meas_deg"].to_numpy()[k], atol=1e-9)
    np.testing.assert_allclose([s["i_in_A"] for s in body], df["i_in_A"].to_numpy()[k], atol=0.021)  # 0.04 A LSB
    g = metrics.fit_ratio_pct(df["theta_ref_deg"][: k[-1] + 1], df["theta_meas_deg"][: k[-1] + 1])
    assert body[-1]["fit_ratio_pct"] == pytest.approx(g, abs=1e-6)
    assert "operator_stop" in final["watchdog_state"] and final["i_in_A"] == 0.0
    ev = json.loads(live["log"].with_suffix(".events.json").read_text())
    assert final["fit_ratio_pct"] == pytest.approx(ev["fit_ratio_pct"], abs=1e-9)  # every tick, as the summary


def test_replay_plays_the_log_in_the_same_page(live, rig_dir):
    from remsa_tune.monitor.browser import model_value, open_page, press_stop

    port, err_path = free_port(), rig_dir / "replay.stderr"
    args = ["monitor", str(live["log"]), "--port", str(port), "--speed", "100"]
    with _cli_and_chromium(args, err_path) as (proc, drv):
        url = _wait_line(err_path, r"monitor replay: (http://127\.0\.0\.1:\d+/)", proc).group(1)
        open_page(drv, url)
        _until(lambda: "operator_stop" in (model_value(drv, "watchdog_state") or ""), what="the log's outcome")
        assert "(replay)" in model_value(drv, "watchdog_state") and _tick(drv) > 0
        press_stop(drv)
        out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, err_path.read_text()
    assert re.search(r"replayed \d+ snapshots", out)


def test_the_run_context_has_the_gates_peak_limit_and_the_twins_noise_seed(live, tuning):
    """The monitor's peak line is the commanded peak the gate holds the build to (not a multiple of
    the RMS budget), and the scenario the run records names the noise seed its twin drew with."""
    from remsa_tune.gate import GateLimits, peak_limits

    ctx = json.loads(live["log"].with_suffix(".events.json").read_text())["run_context"]
    assert ctx["peak_budget_A"] == pytest.approx(peak_limits(tuning, P.nominal())[0])
    assert ctx["peak_budget_A"] == pytest.approx(GateLimits().peak_command_fraction * P.nominal().bench.i_sat)
    assert ctx["scenario"]["noise_seed"] == 0  # run's --noise-seed default, which the in-process twin used
