"""The monitor page as a bench engineer uses it, in a real headless Chromium at 1024 x 768: a live
run on the twin with an injected angle fault (the watchdog's angle limit lowered to 1.5 deg), then
the replay of its log. Screenshots go to $REMSA_MONITOR_ARTEFACTS (default: the test's tmp dir).

The page update rate is measured and reported (printed, and in page_figures.json beside the
screenshots); it is not asserted beyond "the page updated": this machine is shared, and a rate
threshold would fail under load, not because of the page."""
# ruff: noqa: F811 - the rig's module fixtures (rig_dir, tuning_file, build) are imported from test_rig

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from test_monitor import _tick, _until, _wait_line
from test_rig import _rig, _scenario, build, codegen_run, rig_dir, tuning, tuning_file  # noqa: F401 - fixtures

from remsa_tune import params as P
from remsa_tune.monitor import browser as B
from remsa_tune.monitor.bins import History
from remsa_tune.monitor.link import MonitorLink
from remsa_tune.monitor.process import Monitor, free_port
from remsa_tune.monitor.replay import run_history
from remsa_tune.rig.can_io import STATES, codecs
from remsa_tune.rig.loop import REST_SPEED_DEG_S
from remsa_tune.rig.safety import Limits, Watchdog

pytestmark = pytest.mark.skipif(not Path("/usr/bin/chromedriver").exists(), reason="needs chromedriver")
ANGLE_LIMIT_DEG = 1.5  # the injected fault: the twin's lever passes it after a few seconds of road B
WINDOW = "1024,768"


@pytest.fixture(scope="module")
def shots(rig_dir) -> Path:
    d = Path(os.environ.get("REMSA_MONITOR_ARTEFACTS") or rig_dir / "screens")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _fault_time(log: Path) -> float:
    """Epoch time of the loop's first STATUS "stopping" frame: when it acted on the fault."""
    st = codecs()["STATUS"]
    with can.BLFReader(str(log)) as reader:
        for m in reader:
            if m.arbitration_id == st.frame_id and st.decode(m.data)["ST_State"] == STATES["stopping"]:
                return m.timestamp
    raise AssertionError("no STATUS stopping frame in the log")


def _stop_box(drv) -> dict:
    return B.button_box(drv, "STOP")


def _visible(box: dict) -> bool:
    return box is not None and box["left"] >= 0 and box["top"] >= 0 and box["right"] <= box["vw"] and box["bottom"] <= box["vh"]


def _peak_in_page(drv) -> float:
    hi, lo = B.source_column(drv, "iin_hi"), B.source_column(drv, "iin_lo")
    return max(max(abs(v) for v in hi if v is not None), max(abs(v) for v in lo if v is not None))


@pytest.fixture(scope="module")
def live_page(rig_dir, tuning, build, shots):
    """The page open before the run starts; the run (lockstep, in a thread) faults on the angle."""
    log = rig_dir / "page" / "run.blf"
    log.parent.mkdir()
    obs: dict = {"log": log}
    mon = Monitor(0, title=str(log)).start()
    drv = B.chromium(WINDOW)
    result: dict = {}
    try:
        t0 = time.monotonic()
        B.open_page(drv, mon.url)
        obs["load_s"] = time.monotonic() - t0
        obs["stop_before_run"] = _stop_box(drv)
        B.watch_banner(drv, "FAULT")

        def run():
            result["res"] = _rig(
                tuning,
                build,
                log.parent,
                "run",
                _scenario(duration_s=60.0),
                telemetry=mon.link,
                stop_event=mon.link.stop_event,
                limits=Limits(angle_max_deg=ANGLE_LIMIT_DEG),
            )[0]

        th = threading.Thread(target=run)
        th.start()
        _until(lambda: _tick(drv) > 0, 60, "the first tick on the page")
        obs["rate_hz"] = B.page_rate_hz(drv, 2.0)
        drv.save_screenshot(str(shots / "live-running.png"))
        obs["stop_running"] = _stop_box(drv)
        drv.execute_script("window.scrollTo(0, document.body.scrollHeight)")
        obs["stop_scrolled"] = _stop_box(drv)
        drv.save_screenshot(str(shots / "live-running-scrolled.png"))
        drv.execute_script("window.scrollTo(0, 0)")
        th.join(120)
        _until(lambda: B.model_value(drv, "summary", "visible"), 30, "the end-of-run summary")
        obs["banner_ms"] = drv.execute_script("return window.remsa_banner_ms")
        obs["banner"] = B.model_value(drv, "banner")
        obs["banner_at_fault"] = drv.execute_script("return window.remsa_banner_text")
        obs["summary"] = B.model_value(drv, "summary")
        obs["state"] = B.model_value(drv, "watchdog_state")
        obs["peak_page_A"] = _peak_in_page(drv)
        drv.save_screenshot(str(shots / "live-fault-summary.png"))
        mon.close()  # the monitor ends with the run: the page must not show Bokeh's lost-connection box
        time.sleep(2.0)
        obs["notices_hidden"] = B.notices_hidden(drv)
        obs["summary_after_close"] = B.model_value(drv, "summary", "visible")
        drv.save_screenshot(str(shots / "live-after-close.png"))
    finally:
        B.quit_browser(drv)
        mon.close(0)
    obs["res"] = result["res"]
    obs["events"] = json.loads(log.with_suffix(".events.json").read_text())
    return obs


def test_live_envelope_max_is_the_runs_true_peak_current(live_page):
    true_peak = live_page["events"]["peak_current_A"]
    assert live_page["res"].reason == "angle_limit"
    assert live_page["peak_page_A"] == pytest.approx(true_peak, rel=0.01)  # the envelope, not a decimated sample
    assert f"peak |i_in| {true_peak:.2f} A" in live_page["summary"]


def test_live_fault_banner_latches_with_value_tick_and_exit_code(live_page, shots):
    ev = live_page["events"]
    tick = int(re.search(r"at tick (\d+)", ev["detail"]).group(1))
    text = live_page["banner_at_fault"]
    assert "FAULT: angle_limit" in text and f"beyond {ANGLE_LIMIT_DEG:.3f} deg" in text and re.search(r"lever angle 1\.5\d\d deg", text)
    assert f"tick {tick}" in text and "exit code <b>3</b>" in text
    assert live_page["banner"].startswith(text.split(" &nbsp;·&nbsp; safe stop")[0])  # latched: still there at the end
    latency = live_page["banner_ms"] / 1e3 - _fault_time(live_page["log"])
    (shots / "page_figures.json").write_text(
        json.dumps({"live_fault_banner_latency_s": latency, "live_page_rate_hz": live_page["rate_hz"], "live_load_s": live_page["load_s"]})
    )
    print(
        f"\nlive: fault banner {latency * 1e3:.0f} ms after the fault; page {live_page['rate_hz']:.1f} Hz; load {live_page['load_s']:.1f} s"
    )
    # the latency (the target: 0.5 s) is measured and reported, not asserted: the project keeps timed
    # assertions out of its tests, and on a shared machine it measures the scheduler as much as the page
    assert latency > 0  # the banner came after the fault, from the run


def test_live_operator_stop_and_completion_look_different_from_a_fault():
    from remsa_tune.monitor.bins import banner

    kinds = {
        r: banner({"reason": r, "detail": "x at tick 5", "exit_code": c})[0]
        for r, c in (("operator_stop", 10), ("completed", 0), ("overrun", 9))
    }
    assert kinds == {"operator_stop": "operator", "completed": "completed", "overrun": "fault"}
    from remsa_tune.monitor.server import banner_style

    assert len({banner_style(k)["background"] for k in kinds.values()}) == 3


def test_live_stop_stays_visible_at_1024x768(live_page):
    for key in ("stop_before_run", "stop_running", "stop_scrolled"):
        box = live_page[key]
        assert _visible(box), (key, box)
        assert box["scroll_w"] <= box["vw"], (key, box)  # no horizontal scroll


def test_live_end_of_run_summary_replaces_the_lost_connection_notice(live_page):
    s = live_page["summary"]
    assert "End of run" in s and "FAULT: angle_limit" in s and "plant at rest" in s
    assert live_page["summary_after_close"] and live_page["notices_hidden"]
    assert "stopped: angle_limit; safe stop done" in live_page["state"]


def test_live_page_updates(live_page):
    # measured and printed above; a rate on a shared machine is not asserted (see the module docstring)
    assert live_page["rate_hz"] > 0


# ---------------------------------------------------------------- the safe stop records until the plant is at rest


def test_safe_stop_records_until_the_lever_is_at_rest(live_page):
    ev = live_page["events"]
    rest = ev["safe_stop"]["at_rest"]
    assert rest["reached"] and rest["why"] == "at rest" and rest["lever_speed_deg_s"] < REST_SPEED_DEG_S
    assert rest["recorded_ticks"] > ev["safe_stop"]["ramp_ticks"]
    # the log carries the lever's SENSOR frames after the final STATUS, up to rest
    c = codecs()
    with can.BLFReader(str(live_page["log"])) as reader:
        msgs = list(reader)
    final = max(i for i, m in enumerate(msgs) if m.arbitration_id == c["STATUS"].frame_id)
    after = [c["SENSOR"].decode(m.data)["SNS_LeverAngle"] for m in msgs[final + 1 :] if m.arbitration_id == c["SENSOR"].frame_id]
    assert len(after) >= rest["recorded_ticks"] - ev["safe_stop"]["ramp_ticks"] - 2
    assert abs(after[-1] - after[-41]) / (40 * 2.5e-4) < 2 * REST_SPEED_DEG_S  # still at the end of the log


# ---------------------------------------------------------------- the replay of that run


@pytest.fixture(scope="module")
def replay_page(live_page, rig_dir, shots):
    port, err_path = free_port(), rig_dir / "page-replay.stderr"
    obs: dict = {}
    with open(err_path, "w") as err_f:
        proc = subprocess.Popen(
            [sys.executable, "-m", "remsa_tune.cli", "monitor", str(live_page["log"]), "--port", str(port), "--speed", "0.5"],
            stdout=subprocess.PIPE,
            stderr=err_f,
            text=True,
        )
    drv = None
    try:
        url = _wait_line(err_path, r"monitor replay: (http://127\.0\.0\.1:\d+/)", proc).group(1)
        t_served = time.monotonic()
        time.sleep(3.0)  # the replay must not start playing before a browser connects
        drv = B.chromium(WINDOW)
        t0 = time.monotonic()
        B.open_page(drv, url)
        obs["load_s"] = time.monotonic() - t0
        obs["first_tick"] = _tick(drv)
        obs["served_s"] = time.monotonic() - t_served
        B.watch_banner(drv, "FAULT")
        _until(lambda: _tick(drv) > 0, 60, "the replay playing")
        obs["rate_hz"] = B.page_rate_hz(drv, 2.0)
        obs["stop"] = _stop_box(drv)
        drv.save_screenshot(str(shots / "replay-playing.png"))
        _until(lambda: B.model_value(drv, "summary", "visible"), 60, "the replay's end-of-run summary")
        obs["banner_text"] = drv.execute_script("return window.remsa_banner_text")
        obs["banner_page_t"] = drv.execute_script("return window.remsa_banner_ms")
        obs["summary"] = B.model_value(drv, "summary")
        obs["peak_page_A"] = _peak_in_page(drv)
        obs["n_bins"] = len(B.source_column(drv, "t"))
        drv.save_screenshot(str(shots / "replay-end.png"))
        B.set_model(drv, "seek", "value_throttled", 1.0)  # seek back before the fault
        _until(lambda: "1.0" in (B.model_value(drv, "figures") or "")[:200] and not B.model_value(drv, "banner", "visible"), 30, "the seek")
        obs["seek_text"] = B.model_value(drv, "figures")
        obs["seek_range"] = drv.execute_script(
            "const f = Array.from(Bokeh.documents[0].all_models)"
            ".find(m => m.x_range && m.title && m.title.text && m.title.text.startsWith('Lever'));"
            "return [f.x_range.start, f.x_range.end];"
        )
        obs["summary_after_seek"] = B.model_value(drv, "summary", "visible")
        B.click(drv, "Pause") if "Pause" in (B.model_value(drv, "play", "label") or "") else None
        B.click(drv, "CSV")
        obs["export"] = _until(lambda: drv.execute_script("return window.remsa_export || null"), 10, "the CSV export")
        drv.save_screenshot(str(shots / "replay-seek.png"))
        B.press_stop(drv)
        obs["stdout"], _ = proc.communicate(timeout=30)
        obs["code"] = proc.returncode
    finally:
        if drv is not None:
            B.quit_browser(drv)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    obs["stderr"] = err_path.read_text()
    return obs


def test_replay_waits_for_the_browser(replay_page):
    # a replay that had started with the server would be served_s / 2 into the run (speed 0.5; > 1.5 s)
    assert 0 <= replay_page["first_tick"] * 2.5e-4 < replay_page["served_s"] / 4, replay_page


def test_replay_envelope_banner_and_counts_are_the_live_runs(replay_page, live_page):
    assert replay_page["peak_page_A"] == pytest.approx(live_page["events"]["peak_current_A"], rel=0.01)
    live_banner = live_page["banner_at_fault"].split(" &nbsp;·&nbsp; safe stop")[0]
    assert replay_page["banner_text"].startswith(live_banner)  # the same fault, value, tick and exit code

    def rows(summary: str) -> dict:
        return dict(re.findall(r"<tr><td><b>(\w[\w ]*)</b></td><td>(.*?)</td></tr>", summary))

    live, rep = rows(live_page["summary"]), rows(replay_page["summary"])
    for key in ("outcome", "run", "current", "tracking"):
        assert rep[key] == live[key], key
    assert rep["timing"].split(";")[0] == live["timing"].split(";")[0]  # missed ticks (the monitor's drops are its own)


def test_replay_seek_and_export_of_the_window(replay_page):
    assert "1.00 s" in replay_page["seek_text"] and not replay_page["summary_after_seek"]
    a, b = replay_page["seek_range"]
    assert a < 1.0 < b
    ex = replay_page["export"]
    assert ex["rows"] > 10 and ex["text"].splitlines()[0].startswith("t,t0,t1,ref_lo")
    ts = [float(line.split(",")[0]) for line in ex["text"].splitlines()[1:]]
    assert min(ts) >= ex["t0"] and max(ts) <= ex["t1"] and len(ts) == ex["rows"]


def test_replay_stop_visible_at_1024x768_and_stop_ends_it(replay_page):
    assert _visible(replay_page["stop"]) and replay_page["stop"]["scroll_w"] <= replay_page["stop"]["vw"]
    assert replay_page["code"] == 0, replay_page["stderr"]
    assert re.search(r"replayed \d+ snapshots", replay_page["stdout"])
    # the rate is reported, not asserted: under load the 12 s playback can end before it is measured
    print(f"\nreplay: page {replay_page['rate_hz']:.1f} Hz; load {replay_page['load_s']:.1f} s")


# ---------------------------------------------------------------- counts: live and replay the same, wall clock


def test_wall_clock_misses_and_figures_are_the_same_live_and_in_replay(rig_dir, tuning, build):
    """A wall-clock run (deadline misses likely on this shared machine): the monitor's figures from
    the link equal those the replay computes from the log, and the misses equal the run's own count."""
    link = MonitorLink(capacity=4096)
    res, log = _rig(
        tuning,
        build,
        rig_dir,
        "wallcount",
        _scenario(duration_s=1.0),
        clock="wall",
        telemetry=link,
        watchdog=Watchdog(overrun_late_s=0.1, overrun_misses=400),
    )
    live = History(link.context())
    for snap in link.drain():
        live.add(snap)
    rep = run_history(log, P.nominal())
    a, b = live.latest, rep.latest
    for key in ("missed", "peak_current_A", "rms_current_A", "saturated_pct", "ticks_seen"):
        assert a[key] == pytest.approx(b[key], rel=1e-6, abs=1e-12), key  # (the table's CSV has 9 digits)
    assert a["missed"] == res.summary["timing"]["deadline_misses"]
    n = res.ticks // 100  # the run's bins (the safe stop's come from the CAN log in the replay)
    np.testing.assert_allclose(live.bins["iin_hi"][:n], rep.bins["iin_hi"][:n], rtol=1e-6)


_SHOWN_JS = """const d = Bokeh.documents[0], m = d.get_model_by_name(arguments[0]), b = d.get_model_by_name(arguments[0] + '_box');
const v = b ? Bokeh.index.find_one(b) : null;
const e = document.createElement('div'); e.innerHTML = m ? m.text : '';  // the model's text as the browser writes it
return m && m.text && v && v.markup_el ? v.markup_el.innerHTML === e.innerHTML : false;"""


def test_every_readout_shows_on_the_page_what_the_server_set():
    """The readouts' boxes (server._SHOW_JS) show their models' text, the watchdog state too, which
    the server sets once, when the first snapshot comes, and which then does not change while the
    run goes on: a text set before the page had its views raised no change to show it by."""
    mon = Monitor(free_port(), title="readouts").start()
    mon.link.describe({"clock": "lockstep", "i_sat_A": 70.0, "peak_budget_A": 42.0, "angle_limit_deg": 8.0, "Ts_s": 2.5e-4})
    done = threading.Event()

    def feed() -> None:
        from remsa_tune.rig.loop import COL, COLUMNS

        k = 0
        while not done.is_set():
            rows = np.zeros((100, len(COLUMNS)))
            rows[:, COL.time_s], rows[:, COL.tick] = (k * 100 + np.arange(100)) * 2.5e-4, k * 100 + np.arange(100)
            snap = {c: float(rows[-1, getattr(COL, c)]) for c in ("time_s", "tick", "theta_ref_deg", "theta_meas_deg", "i_cmd_A", "i_in_A")}
            snap.update(p_a_bar=18.0, p_b_bar=19.0, i_limit_A=210.0, p_min_bar=2.0, p_max_bar=60.0, watchdog_state="running")
            mon.link.publish_rows(snap, rows, {})
            k += 1
            time.sleep(0.025)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    drv = B.chromium(WINDOW)
    try:
        B.open_page(drv, mon.url)
        _until(lambda: "running" in (B.model_value(drv, "watchdog_state") or ""), 30, "the watchdog state set by the server")
        for name in ("watchdog_state", "figures", "context"):
            _until(lambda name=name: drv.execute_script(_SHOWN_JS, name), 30, f"the {name} box showing its model's text")
    finally:
        done.set()
        th.join(5)
        B.quit_browser(drv)
        mon.close(0)
