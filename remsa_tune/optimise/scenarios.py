"""Scenario sets as a map on Dask's distributed scheduler (local cluster by default).

Each case is (plant parameters, tuning or None, Scenario); evaluating it is one compiled
time-domain run. The same map runs on a laptop (a LocalCluster on 127.0.0.1, one worker per
core) or on a cluster (``--scheduler tcp://host:8786``). ``synchronous`` runs in-process (for
debugging).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass

from ..errors import UserError
from ..params import Params
from ..sim.simulate import Scenario, simulate
from ..tuning import Tuning

KEEP = ("fit_ratio_pct", "fit_ratio_gd_pct", "rms_current_A", "peak_current_A", "peak_current_demand_A",
        "saturated_pct", "stable", "rms_road_mm", "rms_stroke_demand_mm")


@dataclass(frozen=True)
class Case:
    plant: Params
    tuning: Tuning | None
    scenario: Scenario
    label: str = ""


def evaluate_case(case: Case) -> dict:
    """One time-domain run; the figures that scenario maps report."""
    r = simulate(case.plant, case.scenario, tuning=case.tuning)
    out = {k: r.metrics[k] for k in KEEP}
    out.update(label=case.label, c_em_N_s_m=case.scenario.c_em_N_s_m, seed=case.scenario.seed,
               road_class=case.scenario.road_class, speed_kmh=case.scenario.speed_kmh)
    return out


def run_cases(cases: list[Case], scheduler: str | None = None, progress: bool = True) -> list[dict]:
    """Evaluate every case through Dask; results in the order of ``cases``."""
    t0 = time.perf_counter()
    if scheduler == "synchronous":
        results = [evaluate_case(c) for c in cases]
    else:
        try:
            from dask.distributed import Client, LocalCluster, as_completed
        except ImportError:
            raise UserError("scenario maps need dask.distributed (pip install 'dask[distributed]')") from None
        if scheduler in (None, "", "local"):
            cluster = LocalCluster(n_workers=max(1, min(len(cases), os.cpu_count() or 1)), threads_per_worker=1,
                                   processes=True, host="127.0.0.1", dashboard_address=None,
                                   scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
        else:
            cluster = None
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise UserError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            futures = client.map(evaluate_case, cases, pure=False)
            done = 0
            for _ in as_completed(futures):
                done += 1
                if progress:
                    print(f"\r  scenarios {done}/{len(cases)}", end="", file=sys.stderr, flush=True)
            results = client.gather(futures)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    if progress:
        print(f"\r  scenarios {len(cases)}/{len(cases)} in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return results
