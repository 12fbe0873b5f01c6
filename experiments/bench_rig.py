"""Benchmark of the rig path: the compiled step in C, the Python per-tick work, and wall-clock runs
at 4 kHz on the virtual bus against the in-process twin: idle and under two busy processes, each
with and without real-time scheduling (SCHED_FIFO + locked memory + frozen gc + spin tail).

Prints figures beside each other from one process; asserts nothing (this machine is shared with
other work: rerun and quote medians). The overrun watchdog is widened to its hard bound (0.1 s)
so that a run without real time is measured to its end instead of stopped.

    python experiments/bench_rig.py [--duration 20] [--repeats 3] [--rt-priority 50]
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from remsa_tune import params as P
from remsa_tune.codegen.build import generate
from remsa_tune.models import road
from remsa_tune.rig.rt import RtOptions
from remsa_tune.rig.safety import Watchdog
from remsa_tune.rig.workflow import prepare_step, run_rig
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning

BUSY = "while True: pass"


def wall_run(tuning, params, sc, folder: Path, name: str, rt: RtOptions) -> dict:
    res = run_rig(
        tuning,
        params,
        sc,
        clock="wall",
        log_path=folder / f"{name}.blf",
        build_dir=folder / "build",
        force=True,
        rt_options=rt,
        watchdog=Watchdog(overrun_late_s=0.1, overrun_misses=400),
    )
    s = res.summary
    lat = s["timing"]["latency"]
    worst = lat["worst_stretches"][0] if lat["worst_stretches"] else None
    line = (
        f"    {res.reason:<10} {res.ticks:>6} ticks  misses {lat['misses']:>5} ({lat['miss_pct']:6.3f} %)  "
        f"tick-to-command p50 {lat['p50_us']:5.0f} us p99 {lat['p99_us']:6.0f} us max {lat['max_us']:7.0f} us  "
        f"work median {s['timing']['work_us_median']:4.1f} us"
        + (f"  worst stretch {worst['ticks']} ticks from {worst['start_tick']} (max {worst['worst_latency_us']:.0f} us)" if worst else "")
        + ("" if not s["realtime"]["refused"] else f"  RT REFUSED: {s['realtime']['refused']}")
    )
    print(line, flush=True)
    return {"miss_pct": lat["miss_pct"], "p99_us": lat["p99_us"], "completed": res.reason == "completed"}


def configuration(tuning, params, sc, folder, name, rt, repeats) -> None:
    print(f"  {name}:", flush=True)
    runs = [wall_run(tuning, params, sc, folder, name.replace(" ", "_"), rt) for _ in range(repeats)]
    print(
        f"  {name}: median of {repeats}: misses {statistics.median(r['miss_pct'] for r in runs):.3f} %, "
        f"p99 {statistics.median(r['p99_us'] for r in runs):.0f} us; {sum(r['completed'] for r in runs)} of "
        f"{repeats} ran all their ticks",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rt-priority", type=int, default=50)
    args = ap.parse_args()
    params = P.nominal()
    tuning = Tuning.from_params(params, "mf", scheduled=True)
    sc = Scenario(road_convention="paper", duration_s=args.duration)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        b, om, _ = road.road_coefficients("B", 70, "paper", params.road.n0, params.road.n_min, params.controller.Ts)
        build = generate(tuning, params, tmp / "build", road_gain=b, omega0=om)
        ns = []
        for _ in range(args.repeats):
            out = subprocess.run([str(build.test_program), "2000000"], capture_output=True, text=True).stdout
            ns.append(float(re.search(r"ns_per_step ([0-9.]+)", out).group(1)))
        print(
            f"compiled step in a C loop (2,000,000 calls): median {statistics.median(ns) / 1e3:.3f} us per call "
            f"(target <= 2 us); runs {', '.join(f'{v / 1e3:.3f}' for v in ns)}"
        )

        rt = prepare_step(tuning, params, sc, tmp / "build")
        n = 200_000
        x = np.random.default_rng(0).standard_normal((n, 5)) * [1e-3, 10, 1e4, 1e4, 1] + [0, 0, 18e5, 18e5, 0]
        rows = x.tolist()
        t0 = time.perf_counter()
        for r in rows:
            rt.step(r[0], r[1], r[2], r[3], r[4])
        print(f"compiled step from Python (ctypes, preallocated buffers): {(time.perf_counter() - t0) / n * 1e6:.2f} us per call")

        res = run_rig(tuning, params, sc, clock="lockstep", log_path=tmp / "lockstep.blf", build_dir=tmp / "build", force=True)
        t = res.summary["timing"]
        print(
            f"lockstep, {args.duration:g} s: {res.reason}; elapsed {res.summary['elapsed_s']:.1f} s; per-tick work "
            f"median {t['work_us_median']:.1f} us, p99 {t['work_us_p99']:.1f} us; g {res.summary['fit_ratio_pct']:.2f} %"
        )

        print(
            f"wall clock, {args.duration:g} s = {int(args.duration * 4000)} ticks at 4 kHz each; a miss is a DRIVE_CMD "
            f"sent more than 250 us after its tick's deadline; load average before: {open('/proc/loadavg').read().split()[:3]}"
        )
        plain, fifo = RtOptions(), RtOptions(priority=args.rt_priority)
        for load in (0, 2):
            busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(load)]
            try:
                time.sleep(0.5 if load else 0)
                tag = "idle" if not load else f"{load} busy processes"
                configuration(tuning, params, sc, tmp, f"{tag}, no RT", plain, args.repeats)
                configuration(tuning, params, sc, tmp, f"{tag}, SCHED_FIFO {args.rt_priority}", fifo, args.repeats)
            finally:
                for p in busy:
                    p.kill()
                    p.wait()


if __name__ == "__main__":
    main()
