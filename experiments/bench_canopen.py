"""The CANopen transport beside the native frames, in one process: g and the per-tick work.

The same tuning (the paper's, G_p scheduled), scenario, seed and lockstep clock on the virtual bus
against the in-process twin, over the native DRIVE_CMD frame (the baseline) and over CANopen (the
twin's CiA 402 drive on data/remsa_drive.eds), alternating, ``--repeats`` times each.

    python experiments/bench_canopen.py [--duration 2] [--repeats 3]

Prints the medians over the repeats; writes nothing but a temporary folder.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from remsa_tune import params as P
from remsa_tune.resources import data_path
from remsa_tune.rig.workflow import run_rig
from remsa_tune.sim.simulate import Scenario
from remsa_tune.tuning import Tuning


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    params = P.nominal()
    tuning = Tuning.from_params(params, "mf", scheduled=True)
    sc = Scenario(c_em_N_s_m=0.0, compensation="mf", road_convention="paper", duration_s=a.duration, seed=a.seed)
    out: dict[str, dict[str, list[float]]] = {"native": {}, "canopen": {}}
    with tempfile.TemporaryDirectory(prefix="remsa-bench-canopen-") as tmp:
        folder = Path(tmp)
        for i in range(a.repeats):
            for transport in ("native", "canopen"):
                res = run_rig(
                    tuning,
                    params,
                    sc,
                    log_path=folder / f"{transport}-{i}.blf",
                    build_dir=folder / "build",
                    channel=f"bench-canopen-{transport}-{i}",
                    transport=transport,
                    eds=data_path("remsa_drive.eds") if transport == "canopen" else None,
                )
                assert res.reason == "completed", res.summary["detail"]
                s, t = res.summary, res.summary["timing"]
                for k, v in (
                    ("g_pct", s["fit_ratio_pct"]),
                    ("rms_current_A", s["rms_current_A"]),
                    ("work_us_median", t["work_us_median"]),
                    ("rt_factor", t["rt_factor"]),
                ):
                    out[transport].setdefault(k, []).append(v)
    print(f"{a.duration:g} s, seed {a.seed}, lockstep, virtual bus, medians over {a.repeats} runs each")
    for transport, figures in out.items():
        print(f"  {transport:8s}" + "  ".join(f"{k} {statistics.median(v):.3f}" for k, v in figures.items()))
    dg = statistics.median(out["canopen"]["g_pct"]) - statistics.median(out["native"]["g_pct"])
    print(f"  g canopen - native: {dg:+.3f} points")


if __name__ == "__main__":
    main()
