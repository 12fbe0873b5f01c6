"""What the monitor page draws, computed in the monitor's process from the rig's record rows:
each 25 ms bin's min/max envelope of every signal, and the run's figures so far (peak and RMS
current, saturation, tracking error, deadline misses). The live page and the replay both feed
their snapshots through :class:`History`, so a replay shows the same envelopes and counts as
the live run did."""

from __future__ import annotations

import math
import re

import numpy as np

from ..rig.loop import COL

#: bin column prefix -> the record column it is the envelope of ("err": θ - θ_ref)
SIGNALS = {
    "ref": "theta_ref_deg",
    "th": "theta_meas_deg",
    "err": None,
    "icmd": "i_cmd_A",
    "iin": "i_in_A",
    "f": "force_N",
    "pa": "p_a_bar",
    "pb": "p_b_bar",
}
BIN_COLUMNS = ("t", "t0", "t1", *(f"{p}_{e}" for p in SIGNALS for e in ("lo", "hi")))


def envelope(rows: np.ndarray) -> dict:
    """One bin's min/max of every signal over its record rows (NaN where the signal is absent)."""
    err = rows[:, COL.theta_meas_deg] - rows[:, COL.theta_ref_deg]
    out = {"t": float(rows[-1, COL.time_s]), "t0": float(rows[0, COL.time_s]), "t1": float(rows[-1, COL.time_s])}
    for p, col in SIGNALS.items():
        x = err if col is None else rows[:, getattr(COL, col)]
        out[f"{p}_lo"], out[f"{p}_hi"] = float(np.fmin.reduce(x)), float(np.fmax.reduce(x))  # fmin: NaN only if all are
    return out


class Figures:
    """The run's figures over every row seen so far (the run's ticks: those with a reference)."""

    def __init__(self, i_sat_A: float, Ts: float, wall: bool):
        self.i_sat, self.budget_us, self.wall = i_sat_A, Ts * 1e6, wall
        self.n = self.n_sat = self.missed = 0
        self.sum_i2 = self.sum_e2 = 0.0
        self.peak_i, self.peak_i_t, self.peak_f, self.peak_e = 0.0, math.nan, 0.0, 0.0

    def update(self, rows: np.ndarray) -> None:
        run = rows[np.isfinite(rows[:, COL.theta_ref_deg])]
        i_all = np.abs(rows[:, COL.i_in_A])
        if np.isfinite(i_all).any():
            j = int(np.nanargmax(i_all))
            if i_all[j] > self.peak_i:
                self.peak_i, self.peak_i_t = float(i_all[j]), float(rows[j, COL.time_s])
        f = np.abs(rows[:, COL.force_N])
        if np.isfinite(f).any():
            self.peak_f = max(self.peak_f, float(np.nanmax(f)))
        if not len(run):
            return
        self.n += len(run)
        i, e = run[:, COL.i_in_A], run[:, COL.theta_meas_deg] - run[:, COL.theta_ref_deg]
        self.sum_i2 += float(i @ i)
        self.sum_e2 += float(e @ e)
        self.peak_e = max(self.peak_e, float(np.max(np.abs(e))))
        self.n_sat += int(np.count_nonzero(np.abs(run[:, COL.i_cmd_A]) > self.i_sat))
        if self.wall:  # as the watchdog counts them (rig.loop.Watch.timing): command later than one tick
            self.missed += int(np.count_nonzero(run[:, COL.latency_us] > self.budget_us))

    def as_dict(self) -> dict:
        n = max(self.n, 1)
        return {
            "ticks_seen": self.n,
            "rms_current_A": math.sqrt(self.sum_i2 / n) if self.n else math.nan,
            "peak_current_A": self.peak_i,
            "peak_current_t_s": self.peak_i_t,
            "saturated_pct": 100 * self.n_sat / n if self.n else math.nan,
            "rms_error_deg": math.sqrt(self.sum_e2 / n) if self.n else math.nan,
            "peak_error_deg": self.peak_e,
            "peak_force_N": self.peak_f,
            "missed": self.missed,
            "missed_pct": 100 * self.missed / n if self.n else 0.0,
        }


class History:
    """Every snapshot of a run, numbered, with its bin's envelope and the figures so far; shared by
    every browser session (live: filled as the loop publishes; replay: filled from the log at once)."""

    def __init__(self, context: dict | None = None):
        self.bins: dict[str, list] = {c: [] for c in BIN_COLUMNS}
        self.snaps: list[dict] = []
        self.figures: Figures | None = None
        self.context: dict = {}
        self.set_context(context or {})

    def set_context(self, context: dict) -> None:
        self.context = dict(context)
        c = self.context
        self.figures = Figures(float(c.get("i_sat_A", math.inf)), float(c.get("Ts_s", 2.5e-4)), c.get("clock") == "wall")

    @property
    def latest(self) -> dict | None:
        return self.snaps[-1] if self.snaps else None

    @property
    def n_bins(self) -> int:
        return len(self.bins["t"])

    def add(self, snap: dict) -> dict:
        rows = snap.pop("rows", None)
        assert self.figures is not None
        if rows is not None and len(rows):
            for k, v in envelope(rows).items():
                self.bins[k].append(v)
            self.figures.update(rows)
        snap.update(self.figures.as_dict())
        snap["seq"], snap["n_bins"] = len(self.snaps) + 1, self.n_bins
        prev = self.snaps[-1]["t_view"] if self.snaps else -math.inf
        snap["t_view"] = max(prev, float(snap.get("time_s", math.nan)), self.bins["t1"][-1] if self.n_bins else -math.inf)
        if snap.get("phase") == "stopping" and self.snaps and self.snaps[-1].get("phase") != "running":
            snap.setdefault("stop_tick", self.snaps[-1].get("stop_tick"))
        elif snap.get("phase") == "stopping":
            snap["stop_tick"] = snap.get("tick")
        if snap.get("phase") == "done" and self.snaps:
            snap.setdefault("stop_tick", self.snaps[-1].get("stop_tick", snap.get("tick")))
        self.snaps.append(snap)
        return snap

    def since(self, seq: int) -> list[dict]:
        return self.snaps[seq:]

    def bins_slice(self, a: int, b: int) -> dict:
        return {k: v[a:b] for k, v in self.bins.items()}

    def at_time(self, t: float) -> dict | None:
        """The last snapshot at or before run time t (the replay's cursor)."""
        import bisect

        times = [s["t_view"] for s in self.snaps]  # (small: 40 per second of run)
        j = bisect.bisect_right(times, t)
        return self.snaps[max(j - 1, 0)] if self.snaps else None


# --- what the banner says --------------------------------------------------------------------

#: stops the operator asked for (the Stop button, Ctrl-C, a terminal closed): not faults
OPERATOR_STOPS = ("operator_stop", "interrupted", "terminated", "hangup")


def stop_kind(reason: str) -> str:
    """completed, operator or fault."""
    return "completed" if reason == "completed" else "operator" if reason in OPERATOR_STOPS else "fault"


def banner(snap: dict, Ts: float = 2.5e-4) -> tuple[str, str]:
    """(kind, text) of the stop banner for a snapshot in a stop phase: the fault, its value, the tick
    and the exit code; kind: completed, operator or fault."""
    reason, detail = snap.get("reason") or "", snap.get("detail") or ""
    kind = stop_kind(reason)
    m = re.search(r"\s*at tick (\d+)", detail)
    tick = int(m.group(1)) if m else snap.get("stop_tick")
    value = (detail[: m.start()] + detail[m.end() :]).strip(" ,;") if m else detail
    code = snap.get("exit_code")
    code_s = "–" if code is None or (isinstance(code, float) and math.isnan(code)) else f"{int(code)}"
    at = f"tick {tick} (t = {tick * Ts:.3f} s)" if tick is not None else ""
    head = {"completed": "RUN COMPLETED", "operator": "OPERATOR STOP", "fault": "FAULT"}[kind]
    parts = [f"<b>{head}: {reason}</b>", value, at, f"exit code <b>{code_s}</b>"]
    return kind, " &nbsp;·&nbsp; ".join(p for p in parts if p)
