"""Real-time execution of the 4 kHz loop on Linux: SCHED_FIFO, locked memory, CPU affinity, the
garbage collector frozen; tick pacing with a spin-wait tail; latency statistics; and the
cyclictest-like check of this machine's wake-up latency (``remsa-tune rtcheck``).

Everything acts on the calling thread (Linux schedules threads, ``pid 0`` is the caller) and is
undone when the ``realtime`` block ends, so a notebook that runs the loop gets its process back.
"""

from __future__ import annotations

import ctypes
import gc
import logging
import math
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ..errors import UserError

log = logging.getLogger(__name__)

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
#: upper edges of the latency histogram [us] (the last bin is everything later)
HISTOGRAM_US = (25, 50, 100, 150, 250, 500, 1000, 2500, 10000, math.inf)


@dataclass(frozen=True)
class RtOptions:
    """How the loop's thread asks for real time. ``priority`` None: the ordinary scheduler."""

    priority: int | None = None  # SCHED_FIFO priority, 1..99
    cpu: int | None = None  # pin the loop to this CPU
    lock_memory: bool | None = None  # mlockall; None: when a priority is given
    freeze_gc: bool = True  # gc.freeze() + gc.disable() for the loop
    spin_s: float = 1e-4  # wall clock: busy-wait this long before each deadline
    require: bool = False  # refused scheduling is an error (before anything is armed), not a warning

    def checked(self) -> RtOptions:
        if self.priority is not None:
            lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
            if isinstance(self.priority, bool) or not isinstance(self.priority, int) or not lo <= self.priority <= hi:
                raise UserError(f"priority {self.priority}: must be a whole number in {lo}..{hi} (SCHED_FIFO)", "priority")
        if self.cpu is not None:
            cpus = sorted(os.sched_getaffinity(0))
            if self.cpu not in cpus:
                raise UserError(f"cpu {self.cpu}: not one of this process's CPUs ({', '.join(map(str, cpus))})", "cpu")
        if not (isinstance(self.spin_s, (int, float)) and 0 <= self.spin_s <= 2.5e-4):
            raise UserError(f"spin_s {self.spin_s!r}: must be in 0..250 us (one tick)")
        return self


@dataclass
class RtReport:
    """What the loop got: granted and refused settings, one line each."""

    granted: list = field(default_factory=list)
    refused: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"granted": list(self.granted), "refused": list(self.refused)}


def _libc():
    return ctypes.CDLL(None, use_errno=True)


@contextmanager
def realtime(opts: RtOptions):
    """Apply ``opts`` to the calling thread for the block; yields an :class:`RtReport`.

    A refused setting is one warning line (or, with ``require``, a UserError before the block runs).
    """
    opts = opts.checked()
    rep = RtReport()
    undo = []
    try:
        if opts.cpu is not None:
            before = os.sched_getaffinity(0)
            try:
                os.sched_setaffinity(0, {opts.cpu})
                undo.append(lambda: os.sched_setaffinity(0, before))
                rep.granted.append(f"CPU {opts.cpu}")
            except OSError as exc:
                rep.refused.append(f"CPU affinity {opts.cpu} ({exc.strerror})")
        if opts.priority is not None:
            policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.priority))
                undo.append(lambda: os.sched_setscheduler(0, policy, param))
                rep.granted.append(f"SCHED_FIFO {opts.priority}")
            except OSError as exc:
                rep.refused.append(f"SCHED_FIFO {opts.priority} ({exc.strerror})")
        if opts.lock_memory or (opts.lock_memory is None and opts.priority is not None):
            libc = _libc()
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
                undo.append(libc.munlockall)
                rep.granted.append("memory locked")
            else:
                rep.refused.append(f"mlockall ({os.strerror(ctypes.get_errno())})")
        if rep.refused:
            line = "real-time setup refused: " + "; ".join(rep.refused)
            if opts.require:
                raise UserError(f"{line} (require = True)", "require")
            log.warning("remsa-tune: warning: %s; running without it", line)
        if opts.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()

            def _gc_back() -> None:
                gc.enable()
                gc.unfreeze()

            undo.append(_gc_back)
            rep.granted.append("gc frozen")
        yield rep
    finally:
        for f in reversed(undo):
            try:
                f()
            except OSError:
                pass


class Pacer:
    """Deadlines every ``Ts`` on the monotonic clock: sleep until ``spin_s`` before each, then spin.

    ``lockstep`` never waits: each tick starts now (the sensor frame sets the pace)."""

    def __init__(self, Ts: float, spin_s: float, lockstep: bool):
        self.Ts, self.spin_s, self.lockstep = Ts, spin_s, lockstep
        self.t0 = 0.0

    def start(self) -> None:
        self.t0 = time.perf_counter()

    def wait(self, k: int) -> float:
        """Block until tick k's deadline (or return at once when already late); the deadline."""
        if self.lockstep:
            return time.perf_counter()
        deadline = self.t0 + k * self.Ts
        dt = deadline - time.perf_counter()
        if dt > self.spin_s:
            time.sleep(dt - self.spin_s)
        while time.perf_counter() < deadline:
            pass
        return deadline


# --- latency statistics ----------------------------------------------------------------------


def worst_stretches(latency_us: np.ndarray, budget_us: float, top: int = 5) -> list[dict]:
    """The worst runs of consecutive ticks over budget (by their summed latency): start tick, length,
    worst and summed latency."""
    miss = np.asarray(latency_us) > budget_us
    if not miss.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], miss.astype(np.int8), [0]])))
    lat = np.asarray(latency_us, dtype=float)
    runs = [(int(a), int(b - a), float(np.max(lat[a:b])), float(np.sum(lat[a:b]))) for a, b in zip(edges[::2], edges[1::2])]
    runs.sort(key=lambda r: -r[3])
    return [{"start_tick": a, "ticks": n, "worst_latency_us": w, "summed_latency_us": t} for a, n, w, t in runs[:top]]


def latency_report(latency_us, budget_us: float) -> dict:
    """Percentiles, misses (latency > budget), the histogram over HISTOGRAM_US and the worst stretches."""
    lat = np.asarray(latency_us, dtype=float)
    if lat.size == 0:
        return {"ticks": 0}
    counts, _ = np.histogram(lat, bins=np.array((-math.inf, *HISTOGRAM_US)))
    misses = int(np.sum(lat > budget_us))
    return {
        "ticks": int(lat.size),
        "budget_us": budget_us,
        "p50_us": float(np.percentile(lat, 50)),
        "p99_us": float(np.percentile(lat, 99)),
        "p999_us": float(np.percentile(lat, 99.9)),
        "max_us": float(lat.max()),
        "misses": misses,
        "miss_pct": 100.0 * misses / lat.size,
        "histogram": [{"up_to_us": e, "ticks": int(c)} for e, c in zip(HISTOGRAM_US, counts)],
        "worst_stretches": worst_stretches(lat, budget_us),
    }


# --- rtcheck ---------------------------------------------------------------------------------


def wakeup_latencies(seconds: float, Ts: float, spin_s: float) -> np.ndarray:
    """cyclictest-like: wake at every tick deadline for ``seconds``; the lateness of each wake-up [us]."""
    n = max(1, int(round(seconds / Ts)))
    out = np.empty(n)
    pacer = Pacer(Ts, spin_s, lockstep=False)
    pacer.start()
    for k in range(n):
        deadline = pacer.wait(k + 1)
        out[k] = time.perf_counter() - deadline
    return out * 1e6


def rt_check(seconds: float = 3.0, Ts: float = 2.5e-4, opts: RtOptions | None = None, work_budget_us: float = 100.0) -> dict:
    """This machine's wake-up latency at 1/Ts, three ways: the ordinary scheduler with a plain
    sleep, the real-time options with a plain sleep, and with the loop's spin-wait tail. 4 kHz is
    realistic when, with the spin tail, wake-up latency + ``work_budget_us`` stays within one
    tick on at least 99.9 % of the ticks."""
    if not (isinstance(seconds, (int, float)) and 0.1 <= seconds <= 60):
        raise UserError(f"seconds {seconds:g}: must be 0.1 to 60 s (at least 400 ticks per mode)", "seconds")
    if not (isinstance(work_budget_us, (int, float)) and 0 <= work_budget_us < Ts * 1e6):
        raise UserError(f"work_budget_us {work_budget_us:g}: must be 0 up to one tick ({Ts * 1e6:g} us)", "work_budget_us")
    opts = (opts or RtOptions(priority=50)).checked()
    budget = Ts * 1e6 - work_budget_us
    modes = {}
    plain = RtOptions(freeze_gc=False, spin_s=0.0)
    for name, o in (
        ("ordinary", plain),
        ("realtime", RtOptions(opts.priority, opts.cpu, opts.lock_memory, True, 0.0)),
        ("realtime_spin", opts),
    ):
        with realtime(o) as rep:
            lat = wakeup_latencies(seconds, Ts, o.spin_s)
        modes[name] = {"options": rep.as_dict(), "spin_us": o.spin_s * 1e6, **latency_report(lat, budget)}
    best = modes["realtime_spin"]
    ok = best["miss_pct"] <= 0.1 and not best["options"]["refused"]
    return {
        "rate_hz": 1 / Ts,
        "seconds": seconds,
        "work_budget_us": work_budget_us,
        "modes": modes,
        "realistic": ok,
        "verdict": (
            f"4 kHz is {'realistic' if ok else 'NOT realistic'} here: with "
            f"{', '.join(best['options']['granted']) or 'no real-time settings'} and a "
            f"{best['spin_us']:.0f} us spin tail, wake-up p99 {best['p99_us']:.0f} us, max "
            f"{best['max_us']:.0f} us; {best['miss_pct']:.3f} % of ticks leave less than "
            f"{work_budget_us:.0f} us for the work (target <= 0.1 %)"
        ),
    }
