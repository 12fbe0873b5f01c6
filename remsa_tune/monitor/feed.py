"""What the rig loop tells the monitor: one snapshot every 100th tick (40 Hz at 4 kHz).

:class:`TelemetryFeed` is called from the loop's own thread, between ticks. It reads the row
the loop has just recorded (``loop.rec[loop.row - 1]``, columns of ``rig.loop.COLUMNS``), the
watchdog limits of the compiled step (``loop.rt.limits``: angle, p_max, p_min, current) and the
watchdog counters; it keeps the running fit ratio and the deadline misses over the rows since
the last snapshot (numpy over <= 100 rows), and hands a dict of SI fields to
``telemetry.publish``, which must not block.
"""

from __future__ import annotations

import logging
import math

import numpy as np

# columns of rig.loop.COLUMNS the feed reads (kept by name here so a refactor of the loop fails loudly)
_COLS = ("time_s", "tick", "theta_ref_deg", "theta_meas_deg", "p_a_bar", "p_b_bar", "i_cmd_A", "i_in_A",
         "work_us", "late_us")
EVERY_TICKS = 100
log = logging.getLogger(__name__)


class RunningFit:
    """The fit ratio g of eq (17), ``metrics.fit_ratio_pct``, of every sample seen so far,
    updated block by block from running sums (shifted by the first reference sample, so the
    spread is not lost to cancellation)."""

    def __init__(self):
        self.n, self.shift, self.s1, self.s2, self.e2 = 0, None, 0.0, 0.0, 0.0

    def update(self, ref: np.ndarray, meas: np.ndarray) -> None:
        if ref.size == 0:
            return
        if self.shift is None:
            self.shift = float(ref[0])
        r = ref - self.shift
        self.n += ref.size
        self.s1 += float(r.sum())
        self.s2 += float(r @ r)
        e = ref - meas
        self.e2 += float(e @ e)

    @property
    def pct(self) -> float:
        spread2 = self.s2 - self.s1 * self.s1 / self.n if self.n else 0.0
        if spread2 <= 0:
            return math.nan
        return (1.0 - math.sqrt(self.e2 / spread2)) * 100.0


class TelemetryFeed:
    def __init__(self, loop, telemetry, columns):
        self.loop, self.telemetry = loop, telemetry
        self.col = {name: columns.index(name) for name in _COLS}
        self.fit = RunningFit()
        self.missed = 0
        self.done_rows = 0
        self.wall = loop.clock == "wall"
        self.Ts_us = loop.Ts * 1e6
        self.last: dict | None = None

    def _account(self) -> None:
        loop, c = self.loop, self.col
        block = loop.rec[self.done_rows: loop.row]
        self.done_rows = loop.row
        if len(block):
            self.fit.update(block[:, c["theta_ref_deg"]], block[:, c["theta_meas_deg"]])
            if self.wall:  # the run summary's rule: late start + own work beyond one period
                late = np.clip(block[:, c["late_us"]], 0, None)
                self.missed += int(np.count_nonzero(block[:, c["work_us"]] + late > self.Ts_us))

    def _snapshot(self, state: str) -> dict:
        loop, c = self.loop, self.col
        row = loop.rec[loop.row - 1] if loop.row else np.full(len(loop.rec[0]), np.nan)
        lim = loop.rt.limits
        snap = {"time_s": float(row[c["time_s"]]), "tick": int(row[c["tick"]]) if loop.row else 0,
                "theta_ref_deg": float(row[c["theta_ref_deg"]]), "theta_meas_deg": float(row[c["theta_meas_deg"]]),
                "i_cmd_A": float(row[c["i_cmd_A"]]), "i_in_A": float(row[c["i_in_A"]]), "i_limit_A": float(lim[3]),
                "p_a_bar": float(row[c["p_a_bar"]]), "p_b_bar": float(row[c["p_b_bar"]]),
                "p_min_bar": float(lim[2]) / 1e5, "p_max_bar": float(lim[1]) / 1e5, "watchdog_state": state,
                "fit_ratio_pct": self.fit.pct, "missed_ticks": self.missed}
        self.last = snap
        return snap

    def tick(self, k: int, over_i: int, bad_ck: int, stale: int) -> None:
        """Between ticks (every 100th): publish the state after tick k."""
        self._account()
        wd = self.loop.wd
        warn = [f"current over limit {over_i}/{wd.current_ticks} ticks" if over_i else "",
                f"checksum failures {bad_ck}/{wd.checksum_failures}" if bad_ck else "",
                f"sensor counter frozen {stale}/{wd.stale_ticks}" if stale else ""]
        warn = [w for w in warn if w]
        self.telemetry.publish(self._snapshot("running" + (": " + "; ".join(warn) if warn else "")))

    def final(self, reason: str, safe_stop: dict | None) -> None:
        """After the safe stop: the outcome, once."""
        self._account()
        ok = bool(safe_stop and safe_stop.get("ok"))
        if reason == "completed" and ok:
            state = "safe: completed"
        else:
            state = f"stopped: {reason}; " + ("safe stop done, REmSA off" if ok else "SAFE STOP FAILED")
        try:
            self.telemetry.publish(self._snapshot(state))
        except Exception as exc:  # noqa: BLE001 - the monitor must never change how a run ends
            log.warning("monitor: the final snapshot was not published (%s)", exc)
