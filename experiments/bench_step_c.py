"""Time per tick of the generated real-time step in C: the self-scheduling MF build beside a build
with G_p fixed at one load (the baseline), measured in the same process.

A small C harness (written here, compiled with the build's own sources) calls ``rt_tick_<mode>``
``--ticks`` times with a c_em that switches 0 <-> 1500 N*s/m every 200 ticks, times every call with
CLOCK_MONOTONIC and prints the median, the 99th and 99.99th percentiles and the worst call.

    python3 experiments/bench_step_c.py [--ticks 1000000] [--repeats 3] [--rt 80]

Beside the builds, the same harness busy-waiting as long as the longest step's median instead of
calling it (compiled with -DEMPTY) gives the machine's own floor, with the same exposure to
preemption: a worst call that the floor shares is the machine preempting the process, not the step.
``--rt PRIORITY`` runs every harness under SCHED_FIFO, pinned to one core, with its memory locked
(as the rig loop runs; needs root). Also times mode preview's step (MF plus the road preview), without
and with its disturbance observer (``[compensation] dist_observer``).

Prints one row per build and repeat, then the medians over the repeats.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
from pathlib import Path

from remsa_tune import params as P
from remsa_tune.codegen.build import generate
from remsa_tune.sim.compiled import compiler
from remsa_tune.tuning import Tuning

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <sys/mman.h>
#include "@NAME@.h"
#include "remsa_rt_data.h"

static int cmp(const void* a, const void* b) { double d = *(const double*)a - *(const double*)b; return (d > 0) - (d < 0); }

int main(int argc, char** argv) {
  long n = argc > 1 ? atol(argv[1]) : 1000000;
  if (argc > 2 && atoi(argv[2]) && mlockall(MCL_CURRENT | MCL_FUTURE)) { perror("mlockall"); return 2; }  /* as the rig loop */
  double spin_ns = argc > 3 ? atof(argv[3]) : 0.0;
  (void)spin_ns;
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  @NAME@_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const casadi_real* arg[16]; casadi_real* res[16]; casadi_int iw[64];
  casadi_real* w = (casadi_real*)malloc(sizeof(casadi_real) * (size_t)(sz_w + 1));
  double x[REMSA_RT_NX] = {0}, xn[REMSA_RT_NX], meas[REMSA_RT_NMEAS] = {0}, wn = 0, i_in = 0, y[REMSA_RT_NY] = {0};
  double flags[REMSA_RT_NFLAG], scen[3] = {0, remsa_rt_scenario[1], remsa_rt_scenario[2]};
  double road[REMSA_RT_NROAD] = {0};
  double* dt = (double*)malloc(sizeof(double) * (size_t)n);
  meas[REMSA_RT_MEAS_P_A_PA] = meas[REMSA_RT_MEAS_P_B_PA] = REMSA_RT_PRECHARGE_PA;
  unsigned long long s = 88172645463325252ULL;
  double sum = 0;
  for (long k = 0; k < n; ++k) {
    if (k && k % 20000 == 0) { struct timespec z = {0, 20000000}; nanosleep(&z, 0); }  /* under SCHED_FIFO: stay below the
      kernel's real-time throttling (sched_rt_runtime_us), which stops a task that runs 0.95 s in every 1 s for 50 ms */
    s ^= s << 13; s ^= s >> 7; s ^= s << 17;
    wn = ((double)(s % 2000001) / 1000000.0 - 1.0);
    for (int j = 0; j + 2 < REMSA_RT_NROAD; ++j) road[j] = road[j + 1];  /* a preview step: the samples ahead move on */
    road[REMSA_RT_NROAD > 1 ? REMSA_RT_NROAD - 2 : 0] = wn;
    if (REMSA_RT_NROAD > 1) road[REMSA_RT_NROAD - 1] = 1.0;  /* preview valid */
    scen[0] = (k / 200) % 2 ? 1500.0 : 0.0;
    meas[REMSA_RT_MEAS_THETA_L_RAD] = 0.5 * y[REMSA_RT_Y_THETA_REF_RAD];
    arg[0] = x; arg[1] = meas; arg[2] = road; arg[3] = scen; arg[4] = remsa_rt_theta; arg[5] = remsa_rt_coeffs; arg[6] = remsa_rt_limits;
    res[0] = xn; res[1] = &i_in; res[2] = y; res[3] = flags;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
#ifndef EMPTY
    if (@NAME@(arg, res, iw, w, 0)) return 1;
#else
    do clock_gettime(CLOCK_MONOTONIC, &t1);  /* the machine's own floor: a busy wait as long as a step */
    while ((t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec) < spin_ns);
#endif
    clock_gettime(CLOCK_MONOTONIC, &t1);
    dt[k] = (t1.tv_sec - t0.tv_sec) * 1e9 + (t1.tv_nsec - t0.tv_nsec);
    for (int i = 0; i < REMSA_RT_NX; ++i) x[i] = xn[i];
    sum += i_in;
  }
  qsort(dt, (size_t)n, sizeof(double), cmp);
  printf("%.1f %.1f %.1f %.1f %.17g\n", dt[n / 2], dt[(long)(0.99 * (double)n)], dt[(long)(0.9999 * (double)n)], dt[n - 1], sum);
  return 0;
}
"""


def _realtime(priority: int):
    """preexec_fn: SCHED_FIFO at ``priority`` and the process pinned to the last core (as the rig loop runs)."""

    def set_() -> None:
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))

    return set_


def build_and_time(
    tuning: Tuning, params: P.Params, folder: Path, ticks: int, repeats: int, rt: int = 0, empty: bool = False, spin_us: float = 0.0
) -> list[tuple[float, float, float, float]]:
    """(median, p99, p99.99, worst) [us] per repeat. ``rt`` > 0: SCHED_FIFO at that priority, pinned, memory
    locked. ``empty``: the harness busy-waiting ``spin_us`` instead of calling the step (the machine's own floor:
    the same exposure to preemption as a step that long), compiled against the same build."""
    b = generate(tuning, params, folder, force=True)
    name = b.manifest["function"]
    (folder / "bench.c").write_text(HARNESS.replace("@NAME@", name))
    cc = compiler()
    assert cc is not None, "needs gcc"
    exe = folder / ("empty" if empty else "bench")
    flags = ["-DEMPTY"] if empty else []
    subprocess.run([cc, "-O2", *flags, "bench.c", f"{name}.c", "remsa_rt_data.c", "-o", exe.name, "-lm"], cwd=folder, check=True)
    out = []
    cmd = [str(exe), str(ticks), "1" if rt else "0", f"{spin_us * 1e3:.1f}"]
    for _ in range(repeats):
        run = subprocess.run(cmd, capture_output=True, text=True, check=True, preexec_fn=_realtime(rt) if rt else None)
        med, p99, p9999, worst, _ = run.stdout.split()
        out.append((float(med) / 1e3, float(p99) / 1e3, float(p9999) / 1e3, float(worst) / 1e3))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--rt", type=int, default=0, metavar="PRIORITY", help="run under SCHED_FIFO at this priority, pinned, memory locked (root)"
    )
    args = ap.parse_args()
    params = P.nominal().replace("bench", F_c=40.0)
    observed = params.replace("observer on", dist_observer=1.0)
    builds = {
        "MF, G_p fixed at c_em = 0 (baseline)": Tuning.from_params(params, "mf", scheduled=False),
        "MF, self-scheduling (deployed)": Tuning.from_params(params, "mf", scheduled=True),
        "preview (MF + road preview)": Tuning.from_params(params, "preview", scheduled=True),
        "preview with its disturbance observer": Tuning.from_params(observed, "preview", scheduled=True),
    }
    with tempfile.TemporaryDirectory() as tmp:
        rows = {}
        for i, (k, t) in enumerate(builds.items()):
            rows[k] = build_and_time(t, t.params_for(), Path(tmp) / str(i), args.ticks, args.repeats, args.rt)
        spin = max(statistics.median(r[0] for r in runs) for runs in rows.values())  # as long as the longest step
        t0 = builds["MF, G_p fixed at c_em = 0 (baseline)"]
        floor = build_and_time(t0, params, Path(tmp) / "e", args.ticks, args.repeats, args.rt, True, spin)
        rows[f"busy wait of {spin:.2f} us (the machine's floor)"] = floor
    how = f"SCHED_FIFO {args.rt}, pinned, mlockall" if args.rt else "ordinary scheduling"
    print(f"time per tick in C ({how}), {args.ticks} ticks per repeat, c_em switching 0 <-> 1500 N*s/m every 200 ticks [us]")
    print(f"  {'build':<40} {'median':>8} {'p99':>8} {'p99.99':>8} {'worst':>10}")
    for k, runs in rows.items():
        for med, p99, p9999, worst in runs:
            print(f"  {k:<40} {med:8.3f} {p99:8.3f} {p9999:8.3f} {worst:10.1f}")
    print("medians over the repeats:")
    for k, runs in rows.items():
        cols = [statistics.median(r[i] for r in runs) for i in range(4)]
        print(f"  {k:<40} {cols[0]:8.3f} {cols[1]:8.3f} {cols[2]:8.3f} {cols[3]:10.1f}")
    print(
        "(the worst call includes the machine preempting the process: compare it with the floor's, a busy wait as long"
        " as the longest step; the step itself has no loop and no branch)"
    )


if __name__ == "__main__":
    main()
