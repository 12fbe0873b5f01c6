"""Benchmark: the time `remsa-tune identify` takes, as a whole process, with the automatic
structure choice (the default) beside `--structure base`.

A 30 s twin sweep at 4 kHz is recorded once (`remsa-tune sweep --out sweep.csv --seed 1`), then
`remsa-tune identify sweep.csv --out ... --force --quiet` runs with each structure option in turn
(auto, base, auto, base, ...) after one warm-up run of each (the warm-up also compiles the C, which
is cached on disk). Each run is a fresh `python3 -m remsa_tune.cli` process: imports, data loading,
the fits, the intervals, the figure and the report are all in the figure. Printed: the median wall
time and CPU time (user + system of the child and its threads) with their range, and the ratio of
auto to base pair by pair.

`--other PATH` adds the same two commands run from another checkout of the project (a source tree
put first on PYTHONPATH, e.g. a `git worktree` of an older commit), in the same turns: the old code
path beside the new one, on the same recording. The warm-up runs then also write the `--json`
report, and the script says whether the two trees' results are the same: the reports (without the
timing and the output paths), identified.toml (without its date) and the figure's PNG, byte for
byte, with the first differences if not.

The machine's load average is printed before and after: on a shared machine the wall times say
more about the other processes than about this one; the CPU times and the ratios hold better.

    python3 experiments/bench_identify_speed.py [--repeats 3] [--seed 1] [--other PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], pythonpath: Path, out: list | None = None) -> tuple[float, float]:
    """(wall s, CPU s) of one whole process; its stdout appended to ``out`` if given."""
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        sys.exit(f"bench_identify_speed: {' '.join(cmd)} exited {r.returncode}:\n{r.stderr[-2000:]}")
    if out is not None:
        out.append(r.stdout)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _results(stdout: str, out_dir: Path) -> dict:
    """What must not change when only the speed does: the report without its timing and paths,
    identified.toml without its date, the PNG's bytes."""
    rep = json.loads(stdout)
    for k in ("seconds", "files"):
        rep.pop(k, None)
    toml = [ln for ln in (out_dir / "identified.toml").read_text().splitlines() if not ln.startswith('"date"')]
    return {"report": rep, "identified.toml": toml, "frf_fig9.png": (out_dir / "frf_fig9.png").read_bytes()}


def _differences(a, b, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{where}/{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{where}[{i}]")]
    return [] if a == b else [f"{where}: {str(a)[:60]} != {str(b)[:60]}"]


def spread(xs: list[float]) -> str:
    return f"{statistics.median(xs):7.2f} ({min(xs):.2f} to {max(xs):.2f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="counted runs of each command (default 3)")
    ap.add_argument("--seed", type=int, default=1, help="sensor-noise seed of the sweep (default 1)")
    ap.add_argument("--other", type=Path, metavar="PATH", help="another checkout (source tree) whose identify runs beside this one")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sweep = tmp / "sweep.csv"
        cli = [sys.executable, "-m", "remsa_tune.cli"]
        run([*cli, "sweep", "--out", str(sweep), "--seed", str(args.seed)], ROOT)
        variants = []
        trees = [("this", ROOT)] + ([("other", args.other.resolve())] if args.other else [])
        for tree, path in trees:
            for label, extra in (("auto", []), ("base", ["--structure", "base"])):
                out = tmp / f"{tree}-{label}"
                cmd = [*cli, "identify", str(sweep), "--out", str(out), "--force", "--quiet", *extra]
                variants.append((f"{label} ({tree} tree)" if args.other else label, cmd, path))
        print(f"recording: 30 s at 4 kHz (remsa-tune sweep --seed {args.seed}); load average before: {os.getloadavg()[0]:.2f}")
        results = {}
        for label, cmd, path in variants:  # warm-up: compiles and caches the C, fills the page cache
            if args.other:  # (and writes the report, to compare the two trees' results)
                printed: list[str] = []
                run([*cmd, "--json"], path, printed)
                results[label] = _results(printed[0], Path(cmd[cmd.index("--out") + 1]))
            else:
                run(cmd, path)
        for s in ("auto", "base") if args.other else ():
            diff = _differences(results[f"{s} (this tree)"], results[f"{s} (other tree)"])
            same = "the same results" if not diff else f"DIFFERENT results ({len(diff)}): " + "; ".join(diff[:5])
            print(f"{s}: this tree and the other tree give {same} (report, identified.toml, PNG)")
        walls: dict[str, list[float]] = {v[0]: [] for v in variants}
        cpus: dict[str, list[float]] = {v[0]: [] for v in variants}
        for _ in range(args.repeats):
            for label, cmd, path in variants:
                w, c = run(cmd, path)
                walls[label].append(w)
                cpus[label].append(c)
        print(f"load average after: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)\n")
        print(f"{'identify, whole process':<26} {'wall s, median (min to max)':>30} {'CPU s, median (min to max)':>30}")
        for label, *_ in variants:
            print(f"{label:<26} {spread(walls[label]):>30} {spread(cpus[label]):>30}")
        print()
        for tree, _ in trees:
            a, b = (f"{s} ({tree} tree)" if args.other else s for s in ("auto", "base"))
            ratio = [x / y for x, y in zip(walls[a], walls[b])]
            cratio = [x / y for x, y in zip(cpus[a], cpus[b])]
            print(f"{a} / {b}, pair by pair: wall {statistics.median(ratio):.3f}, CPU {statistics.median(cratio):.3f}")
        if args.other:
            for s in ("auto", "base"):
                ratio = [x / y for x, y in zip(walls[f"{s} (this tree)"], walls[f"{s} (other tree)"])]
                cratio = [x / y for x, y in zip(cpus[f"{s} (this tree)"], cpus[f"{s} (other tree)"])]
                print(f"{s}: this / other tree, pair by pair: wall {statistics.median(ratio):.3f}, CPU {statistics.median(cratio):.3f}")


if __name__ == "__main__":
    main()
