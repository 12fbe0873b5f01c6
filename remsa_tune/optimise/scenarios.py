"""Scenario sets as a map on Dask's distributed scheduler (local cluster by default).

Each case is (plant parameters, tuning or None, Scenario); evaluating it is one compiled
time-domain run. The same map runs on a laptop (a LocalCluster on 127.0.0.1, one worker per
core) or on a cluster (``scheduler="tcp://host:8786"``). ``synchronous`` runs in-process (for
debugging).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from dataclasses import dataclass

from ..errors import UserError
from ..params import Params
from ..progress import bar, log
from ..sim.simulate import Scenario, simulate
from ..tuning import Tuning

KEEP = (
    "fit_ratio_pct",
    "fit_ratio_gd_pct",
    "rms_current_A",
    "peak_current_A",
    "peak_current_demand_A",
    "peak_command_A",
    "saturated_pct",
    "stable",
    "rms_road_mm",
    "rms_stroke_demand_mm",
    "peak_lever_angle_deg",
    "warnings",
)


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
    out.update(
        label=case.label,
        c_em_N_s_m=case.scenario.c_em_N_s_m,
        seed=case.scenario.seed,
        road_class=case.scenario.road_class,
        speed_kmh=case.scenario.speed_kmh,
    )
    return out


#: how long a scheduler may take to answer a connection, and to get its first worker
CONNECT_TIMEOUT_S = 10.0
WORKER_WAIT_S = 120.0
#: the environment variable that sets the scheduler when none is given (a lab's shared Dask scheduler, or
#: "synchronous" where worker processes cost more than they give, as in a test session that already uses
#: every core); unset or empty: a local cluster
SCHEDULER_ENV = "REMSA_TUNE_SCHEDULER"


def default_scheduler() -> str | None:
    """The scheduler of $REMSA_TUNE_SCHEDULER (checked as --scheduler is, its message naming the variable), or
    None (a local cluster)."""
    value = os.environ.get(SCHEDULER_ENV, "").strip()
    if not value:
        return None
    try:
        check_scheduler(value)
    except UserError as exc:
        raise UserError(f"${SCHEDULER_ENV}: {exc}") from None
    return value


def check_scheduler(scheduler: str | None) -> None:
    """Refuse a scheduler that is neither None, "local", "synchronous" nor a Dask address with a host
    and a port (distributed's own parser; nothing is contacted): an empty or misspelt value is one
    UserError before anything runs, even where the scheduler is not used (a campaign's dry run)."""
    if scheduler is None or scheduler in ("local", "synchronous"):
        return
    from distributed.comm.addressing import get_address_host_port

    try:
        get_address_host_port(scheduler)
    except (ValueError, TypeError) as exc:
        raise UserError(
            f"scheduler {scheduler!r}: not 'local', 'synchronous' or a Dask address tcp://HOST:PORT ({exc})", "scheduler"
        ) from None


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Connect and handshake with a Dask scheduler within ``timeout_s`` (a port that answers
    HTTP, or anything else that accepts the connection and never handshakes, must not hang)."""
    import asyncio
    from concurrent.futures import ThreadPoolExecutor

    from distributed.comm import connect

    async def handshake():
        comm = await asyncio.wait_for(connect(address, timeout=timeout_s), timeout_s)
        await comm.close()

    with ThreadPoolExecutor(1) as ex:  # its own event loop: safe inside a notebook's running loop
        try:
            ex.submit(asyncio.run, handshake()).result(timeout=timeout_s + 5)
        except TimeoutError:  # asyncio.TimeoutError is TimeoutError since Python 3.11
            raise UserError(f"scheduler {address}: no Dask scheduler answered within {timeout_s:g} s", "scheduler") from None
        except (OSError, ValueError, TypeError) as exc:
            raise UserError(f"scheduler {address}: cannot connect ({exc})", "scheduler") from None


@contextlib.contextmanager
def _quiet_distributed():
    """Silence distributed's own loggers while a client and cluster shut down: a closed comm
    at shutdown is routine, not an error worth a traceback."""
    names = ("distributed", "tornado")
    old = [logging.getLogger(n).level for n in names]
    for n in names:
        logging.getLogger(n).setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for n, lvl in zip(names, old):
            logging.getLogger(n).setLevel(lvl)


def _client(scheduler: str | None, n_cases: int, worker_wait_s: float):
    """(client, cluster or None): a local cluster on 127.0.0.1, or a connection to ``scheduler``
    that has at least one worker (waiting up to ``worker_wait_s``, and saying so)."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise UserError("scenario maps need dask.distributed (pip install 'dask[distributed]')") from None
    if scheduler in (None, "local"):
        cluster = LocalCluster(
            n_workers=max(1, min(n_cases, os.cpu_count() or 1)),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
            silence_logs=logging.ERROR,
        )
        return Client(cluster), cluster
    _probe_scheduler(scheduler, CONNECT_TIMEOUT_S)
    try:
        client = Client(scheduler, timeout=f"{CONNECT_TIMEOUT_S:g}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise UserError(f"scheduler {scheduler}: cannot connect ({exc})", "scheduler") from None
    if not client.scheduler_info().get("workers"):
        log.warning("scheduler %s has no workers yet: waiting up to %g s for one", scheduler, worker_wait_s)
        try:
            client.wait_for_workers(1, timeout=worker_wait_s)
        except TimeoutError:
            with _quiet_distributed():
                client.close()
            raise UserError(
                f"scheduler {scheduler}: no worker joined within {worker_wait_s:g} s (start one with: dask worker <address>)", "scheduler"
            ) from None
    return client, None


def run_cases(cases: list[Case], scheduler: str | None = None, progress: bool = True, worker_wait_s: float = WORKER_WAIT_S) -> list[dict]:
    """Evaluate every case through Dask; results in the order of ``cases``.

    ``scheduler``: "local" (a local cluster), "synchronous" (in-process), the address of a running Dask
    scheduler, or None: $REMSA_TUNE_SCHEDULER if set, else a local cluster. Progress: one tqdm line on a terminal, a log line at the end.
    """
    check_scheduler(scheduler)
    if scheduler is None:
        scheduler = default_scheduler()
    t0 = time.perf_counter()
    with bar(len(cases), "scenarios", progress, unit="run") as pb:
        if scheduler == "synchronous":
            results = []
            for c in cases:
                results.append(evaluate_case(c))
                pb.update()
        else:
            from dask.distributed import as_completed

            client, cluster = _client(scheduler, len(cases), worker_wait_s)
            try:
                futures = client.map(evaluate_case, cases, pure=False)
                for _ in as_completed(futures):
                    pb.update()
                results = client.gather(futures)
            finally:
                with _quiet_distributed():
                    client.close()
                    if cluster is not None:
                        cluster.close()
    log.info("scenarios: %d runs in %.1f s", len(cases), time.perf_counter() - t0)
    return results
