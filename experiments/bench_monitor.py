"""Benchmark of the live monitor: the rig loop's per-tick work without the monitor, with the
monitor process serving but no browser, and with a headless Chromium showing the page.

The configurations alternate in one process (A, B, C, A, B, C, ...), each a wall-clock run on the
virtual bus against the in-process twin; the figures are medians over the repeats. Prints
figures; asserts nothing (this machine is shared: rerun and quote medians).

    python experiments/bench_monitor.py [--duration 10] [--repeats 3] [--clock wall]

The page alone (the synthetic 40 Hz feed, no loop), beside a baseline commit's monitor in the same
run (alternating; each measurement in its own process with that tree's remsa_tune):

    python experiments/bench_monitor.py --page-only --repeats 5 --baseline-ref 75f5dad
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from remsa_tune import params as P
from remsa_tune.monitor.browser import chromium, open_page, page_rate_hz, quit_browser
from remsa_tune.monitor.process import Monitor
from remsa_tune.rig.workflow import run_rig
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning


def hook_cost_us(n: int = 2000) -> tuple[float, float]:
    """The loop-side cost of one telemetry call (every 100th tick): RigLoop._publish (the running
    fit over 100 new rows, the snapshot and a copy of its 100 record rows into the shared-memory
    queue; the envelopes are computed in the monitor's process), median us; and the Stop flag's is_set()."""
    from types import SimpleNamespace

    from remsa_tune.monitor.link import MonitorLink
    from remsa_tune.rig.loop import COLUMNS, TELEMETRY_EVERY, RigLoop, _RunningFit

    rec = np.random.default_rng(0).standard_normal((n * TELEMETRY_EVERY + 1, len(COLUMNS)))
    link = MonitorLink(capacity=1024)
    loop = SimpleNamespace(
        rec=rec,
        row=0,
        rt=SimpleNamespace(limits=[0.14, 60e5, 2e5, 210.0]),
        Ts=2.5e-4,
        params=P.nominal(),
        _fit=_RunningFit(),
        telemetry=link,
        _publish_rows=link.publish_rows,  # the monitor's link: the snapshot and its 100 record rows
        _pub_row=0,
    )
    watch = SimpleNamespace(missed=0)
    t_tick, t_flag = [], []
    for j in range(n):
        loop.row = (j + 1) * TELEMETRY_EVERY
        t0 = time.perf_counter_ns()
        RigLoop._publish(loop, loop.row - 1, "running", watch)
        t1 = time.perf_counter_ns()
        link.stop_event.is_set()
        t2 = time.perf_counter_ns()
        t_tick.append((t1 - t0) / 1e3)
        t_flag.append((t2 - t1) / 1e3)
        if link.pending > 500:
            link.drain()
    return statistics.median(t_tick), statistics.median(t_flag)


_RATES_JS = """const done = arguments[arguments.length - 1], secs = arguments[0];
const doc = Bokeh.documents[0], fig = doc.get_model_by_name('figures');
const src = Array.from(doc.all_models).find(m => m.data && m.data.iin_hi);
const last_t = () => src.data.t.length ? src.data.t[src.data.t.length - 1] : null;
let text = fig.text, t = last_t(), n_text = 0, n_plot = 0, worst = 0, prev = performance.now();
const t0 = prev;
const poll = () => { const now = performance.now();
  if (fig.text !== text) { text = fig.text; n_text++; worst = Math.max(worst, now - prev); prev = now; }
  if (last_t() !== t) { t = last_t(); n_plot++; }
  if (now - t0 < secs * 1000) setTimeout(poll, 5); else done({text_hz: n_text / secs, plot_hz: n_plot / secs, worst_gap_ms: worst}); };
poll();"""


def page_rates(drv, seconds: float) -> dict:
    """The page's update rate (the readouts' changes), its plots' (new bins drawn) and the longest
    gap between updates, over ``seconds`` in the browser."""
    drv.set_script_timeout(seconds + 30)
    return drv.execute_async_script(_RATES_JS, seconds)


def browser_process(url: str, seconds: float, nice: int) -> None:
    """The browser side, in its own process (selenium is not in the loop's process): open the
    page, say so, measure the page's update rate for ``seconds``, print it, stay until stdin ends."""
    os.nice(nice)  # Chromium inherits it
    drv = chromium()
    try:
        open_page(drv, url)
        print("ready", flush=True)
        _wait_for_updates(drv)
        print(json.dumps(page_rates(drv, seconds)), flush=True)
        sys.stdin.read()
    finally:
        quit_browser(drv)


def open_browser(url: str, seconds: float, nice: int = 0) -> subprocess.Popen:
    browser = subprocess.Popen(
        [sys.executable, __file__, "--browser", url, "--rate-seconds", str(seconds), "--browser-nice", str(nice)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert browser.stdout.readline().strip() == "ready"
    return browser


def _wait_for_updates(drv, bound_s: float = 30.0) -> None:
    """Until the page has had its first update (the run may start after the page)."""
    page_rate_hz(drv, 0.05, bound_s)


def page_rate_without_loop(seconds: float = 4.0) -> dict:
    """The page's update rates (see page_rates) with a synthetic 40 Hz feed and no rig loop competing for the CPU."""
    import threading

    mon = Monitor(0, title="bench, synthetic feed").start()
    mon.link.describe({"clock": "lockstep", "i_sat_A": 70.0, "peak_budget_A": 51.6, "angle_limit_deg": 8.0, "Ts_s": 2.5e-4})
    done = threading.Event()

    def feed() -> None:
        """40 snapshots a second, each with its 100 record rows (the page draws their envelopes)."""
        from remsa_tune.rig.loop import COL, COLUMNS

        k = 0
        while not done.is_set():
            t = (k * 100 + np.arange(100)) * 2.5e-4
            rows = np.zeros((100, len(COLUMNS)))
            rows[:, COL.time_s], rows[:, COL.tick] = t, k * 100 + np.arange(100)
            rows[:, COL.theta_ref_deg], rows[:, COL.theta_meas_deg] = np.sin(t), np.sin(t - 0.05)
            rows[:, COL.i_in_A], rows[:, COL.i_cmd_A] = 30 * np.sin(37 * t), 33 * np.sin(37 * t)
            rows[:, COL.force_N], rows[:, COL.p_a_bar], rows[:, COL.p_b_bar] = 100 * np.sin(3 * t), 18 + np.sin(50 * t), 19 + np.sin(50 * t)
            snap = {c: float(rows[-1, getattr(COL, c)]) for c in ("time_s", "tick", "theta_ref_deg", "theta_meas_deg", "i_cmd_A", "i_in_A")}
            snap.update(p_a_bar=18.0, p_b_bar=19.0, i_limit_A=210.0, p_min_bar=2.0, p_max_bar=60.0, watchdog_state="running")
            snap.update(fit_ratio_pct=90.0, missed_ticks=0)
            mon.link.publish_rows(snap, rows, {})
            k += 1
            time.sleep(0.025)

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    browser = open_browser(mon.url, seconds)
    try:
        return json.loads(browser.stdout.readline() or "{}")
    finally:
        done.set()
        browser.stdin.close()
        browser.wait(30)
        mon.close(0)


def page_only(args) -> None:
    """The page's rates with the synthetic feed, this tree's monitor and (with --baseline-ref) a
    baseline commit's, alternating, each measurement in a fresh process; medians."""
    here = Path(__file__).resolve().parents[1]
    trees = {"this tree": here}
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline_ref:
            base = Path(tmp) / "baseline"
            base.mkdir()
            archive = subprocess.run(["git", "-C", str(here), "archive", args.baseline_ref, "remsa_tune"], capture_output=True, check=True)
            subprocess.run(["tar", "-x", "-C", str(base)], input=archive.stdout, check=True)
            trees = {f"baseline {args.baseline_ref}": base, **trees}
        res: dict[str, list[dict]] = {k: [] for k in trees}
        for rep in range(args.repeats):
            for name, tree in trees.items():
                env = dict(os.environ, PYTHONPATH=str(tree))
                out = subprocess.run(
                    [sys.executable, __file__, "--page-rate", "--page-seconds", str(args.page_seconds)],
                    env=env,
                    capture_output=True,
                    text=True,
                    cwd=tmp,
                )
                r = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else {}
                res[name].append(r)
                print(f"  repeat {rep + 1}, {name}: {r} (load average {os.getloadavg()[0]:.1f})", flush=True)
    print(
        f"\npage with a synthetic 40 Hz feed, no loop, {args.repeats} measurements of {args.page_seconds:g} s each, "
        f"medians (load average now {os.getloadavg()[0]:.1f}; other processes share this machine):"
    )
    first = None
    for name, rs in res.items():
        med = {k: statistics.median(r.get(k, math.nan) for r in rs) for k in ("text_hz", "plot_hz", "worst_gap_ms")}
        first = first or med
        print(
            f"  {name:<22} page updates {med['text_hz']:5.1f} Hz (x{med['text_hz'] / first['text_hz']:.2f}; target >= 10), "
            f"plots redrawn {med['plot_hz']:4.1f} Hz (x{med['plot_hz'] / max(first['plot_hz'], 1e-9):.2f}), "
            f"longest gap {med['worst_gap_ms']:5.0f} ms"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--browser", metavar="URL", help=argparse.SUPPRESS)  # the browser process
    ap.add_argument("--rate-seconds", type=float, default=2.0, help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--clock", default="wall", choices=("wall", "lockstep"))
    ap.add_argument("--browser-nice", type=int, default=0, help="run Chromium at this nice value (default 0)")
    ap.add_argument("--page-only", action="store_true", help="only the page's rates with the synthetic feed (no loop runs)")
    ap.add_argument("--baseline-ref", help="with --page-only: alternate with this commit's monitor (git ref)")
    ap.add_argument("--page-seconds", type=float, default=5.0, help="how long each page-rate measurement counts")
    ap.add_argument("--page-rate", action="store_true", help=argparse.SUPPRESS)  # one measurement, JSON on stdout
    args = ap.parse_args()
    if args.browser:
        return browser_process(args.browser, args.rate_seconds, args.browser_nice)
    if args.page_rate:
        print(json.dumps(page_rate_without_loop(args.page_seconds)), flush=True)
        return None
    if args.page_only:
        return page_only(args)
    params = P.nominal()
    tuning = Tuning.from_params(params, "mf", scheduled=True)
    sc = Scenario(road_convention="paper", duration_s=args.duration)
    hook, flag = hook_cost_us()
    print(
        f"loop-side hook, every 100th tick: {hook:.1f} us per call (median of 2000), i.e. {hook / 100:.2f} us "
        f"per tick on average; Stop flag is_set() {flag:.2f} us",
        flush=True,
    )
    r = page_rate_without_loop()
    print(
        f"page update rate in Chromium with a synthetic 40 Hz feed, no loop running: {r['text_hz']:.1f} Hz (target >= 10); "
        f"plots {r['plot_hz']:.1f} Hz; longest gap {r['worst_gap_ms']:.0f} ms",
        flush=True,
    )
    names = ("no monitor", "monitor, no browser", "monitor + Chromium")
    res = {n: [] for n in names}
    rates = []
    with tempfile.TemporaryDirectory() as tmp:
        build = Path(tmp) / "build"
        for rep in range(args.repeats):
            for j, name in enumerate(names):
                mon, browser = None, None
                try:
                    if j:
                        mon = Monitor(0, title="bench").start()
                    if j == 2:
                        browser = open_browser(mon.url, max(1.0, args.duration - 3), args.browser_nice)
                        time.sleep(1.0)
                    r = run_rig(
                        tuning,
                        params,
                        sc,
                        clock=args.clock,
                        log_path=Path(tmp) / f"{rep}-{j}.blf",
                        build_dir=build,
                        force=True,
                        telemetry=mon.link if mon else None,
                        stop_event=mon.link.stop_event if mon else None,
                    )
                    if browser is not None:
                        rates.append(json.loads(browser.stdout.readline() or "{}").get("text_hz", math.nan))
                finally:
                    if browser is not None:
                        browser.stdin.close()
                        browser.wait(30)
                    if mon is not None:
                        mon.close(0.2)
                t = r.summary["timing"]
                res[name].append((t["work_us_median"], t["work_us_p99"], t.get("deadline_misses", 0), r.ticks))
                print(
                    f"  repeat {rep + 1}, {name}: median {t['work_us_median']:.1f} us, p99 {t['work_us_p99']:.1f} us, "
                    f"misses {t.get('deadline_misses', 0)} of {r.ticks}",
                    flush=True,
                )
    print(
        f"\n{args.clock} clock, {args.duration:g} s runs, {args.repeats} repeats each (medians over repeats); "
        f"Chromium at nice {args.browser_nice}; "
        f"load average {os.getloadavg()[0]:.1f} (other processes share this machine):"
    )
    base = statistics.median(v[0] for v in res[names[0]])
    for name in names:
        med = statistics.median(v[0] for v in res[name])
        p99 = statistics.median(v[1] for v in res[name])
        miss = statistics.median(100 * v[2] / v[3] for v in res[name])
        print(
            f"  {name:<22} tick work median {med:6.2f} us (rise {med - base:+5.2f} us; target <= +5), "
            f"p99 {p99:6.1f} us, deadline misses {miss:5.2f} %"
        )
    if rates:
        print(
            f"  page update rate seen in Chromium (its own process): median {statistics.median(rates):.1f} Hz "
            f"(target >= 10); runs {', '.join(f'{v:.1f}' for v in rates)}"
        )


if __name__ == "__main__":
    main()
