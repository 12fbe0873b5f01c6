"""`remsa-tune monitor run.blf`: a finished run's CAN log, decoded through the DBC, played in
the live monitor's page.

The bus carries what the rig saw (lever angle, line pressures, the applied current, the STATUS
state and fault); the reference θ_ref, the PID command and the loop's timing are not on the bus
and come from the run's signal table beside the log (``run.csv`` / ``run.parquet``) when it is
there. The watchdog limits are those of the parameter file (``rig.safety.Limits``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..can_frames import FAULTS, STATES
from ..can_log import CanLog, run_files, signal_table_beside
from ..errors import UserError
from ..inputs import regular_file
from ..metrics import RunningFit
from ..params import Params
from ..rig.loop import TELEMETRY_EVERY as EVERY_TICKS
from ..rig.safety import Limits
from .process import Monitor

#: replay speeds, x real time (slower than 1/100 is a still picture; faster than 1e4 is as fast as it goes)
MIN_SPEED, MAX_SPEED = 0.01, 1e4

_STATE_NAMES = {v: k for k, v in STATES.items()}
_FAULT_NAMES = {v: k for k, v in FAULTS.items()}


#: the signal-table columns the replay reads (the rig loop writes them, rig.recorder)
TABLE_COLUMNS = ("theta_ref_deg", "theta_meas_deg", "i_cmd_A")


def _table(log: Path) -> pd.DataFrame | None:
    """The run's signal table beside the log, or None; a damaged one is one UserError naming it."""
    p = signal_table_beside(log)
    if p is None:
        return None
    regular_file(p, "signal table", max_bytes=None)
    try:
        t = pd.read_parquet(p) if p.suffix == ".parquet" else pd.read_csv(p)
    except Exception as exc:  # noqa: BLE001 - pandas and pyarrow raise many kinds: one line
        first = (str(exc).strip().splitlines() or [""])[0][:160]
        raise UserError(f"{p}: the signal table beside the log is not readable ({type(exc).__name__}: {first})") from None
    missing = [c for c in TABLE_COLUMNS if c not in t.columns]
    if missing:
        raise UserError(f"{p}: the signal table beside the log has no column '{missing[0]}' (not a remsa-tune run table?)")
    return t


def _clock(ev_path: Path) -> str | None:
    """The clock the run's events file records (None without one); a damaged file is one UserError."""
    if not ev_path.exists():
        return None
    try:
        ev = json.loads(regular_file(ev_path, "events file").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UserError(f"{ev_path}: the events file beside the log is not readable JSON ({exc})") from None
    if not isinstance(ev, dict):
        raise UserError(f"{ev_path}: the events file beside the log is not a JSON object")
    return ev.get("clock")


def blf_snapshots(log_path: str | Path, params: Params) -> list[dict]:
    """The snapshots the live loop would have published (every 100th tick, plus the outcome)."""
    log = regular_file(log_path, "CAN log", max_bytes=None)
    Ts = params.controller.Ts
    lim = Limits().checked(params)
    table = _table(log)
    wall = _clock(run_files(log).events) == "wall"
    ref = table["theta_ref_deg"].to_numpy() if table is not None else None
    fit, missed, done = RunningFit(), 0, 0
    base = {"i_limit_A": lim.current_fault_A, "p_min_bar": lim.pressure_min_bar, "p_max_bar": lim.pressure_max_bar}
    out: list[dict] = []

    def account(a: int, b: int) -> int:
        """Rows a..b of the table into the running fit; their deadline misses (wall clock)."""
        assert table is not None and ref is not None  # called only when there is a signal table
        fit.update(ref[a:b], table["theta_meas_deg"].to_numpy()[a:b])
        if not wall:
            return 0
        if "work_us" not in table.columns or "late_us" not in table.columns:
            return 0
        w = table["work_us"].to_numpy()[a:b] + np.clip(table["late_us"].to_numpy()[a:b], 0, None)
        return int(np.count_nonzero(w > Ts * 1e6))

    k, theta, p_a, p_b, i_in, pending = -1, math.nan, math.nan, math.nan, 0.0, False

    def bus_readings() -> dict:
        """The snapshot's fields read off the bus so far, and the running fit (at this tick k)."""
        return {
            "time_s": k * Ts,
            "tick": k,
            "theta_meas_deg": theta,
            "p_a_bar": p_a,
            "p_b_bar": p_b,
            "i_in_A": i_in,
            "fit_ratio_pct": fit.pct,
            "missed_ticks": missed,
        }

    st_state, st_fault = "idle", "none"
    try:
        frames = CanLog(log, skip_bad_checksums=True)  # skipped and counted: the outcome says how many
        for f in frames:
            name = f.name
            if name == "SENSOR":
                d = f.signals
                k += 1
                theta = d["SNS_LeverAngle"]
                if d["SNS_PressureSel"]:
                    p_b = d["SNS_PressureB"]
                else:
                    p_a = d["SNS_PressureA"]
                pending = k % EVERY_TICKS == 0
            elif name == "DRIVE_CMD":
                i_in = f.signals["DRV_Current"]
                if pending and st_state == "running":
                    pending = False
                    row = table.iloc[k] if table is not None and k < len(table) else None
                    if table is not None:  # (and so ref, read from it)
                        missed += account(done, min(k + 1, len(table)))
                        done = min(k + 1, len(table))
                    out.append(
                        {
                            **base,
                            **bus_readings(),
                            "theta_ref_deg": float(row["theta_ref_deg"]) if row is not None else math.nan,
                            "i_cmd_A": float(row["i_cmd_A"]) if row is not None else math.nan,
                            "watchdog_state": "running (replay)",
                        }
                    )
            elif name == "STATUS":
                d = f.signals
                st_state = _STATE_NAMES.get(d["ST_State"], str(d["ST_State"]))
                st_fault = _FAULT_NAMES.get(d["ST_Fault"], str(d["ST_Fault"]))
    except Exception as exc:  # noqa: BLE001 - a damaged log: one line
        raise UserError(f"{log}: cannot read the CAN log ({type(exc).__name__}: {exc})") from None
    if k < 0:
        raise UserError(f"{log}: no SENSOR frame in the log (is it a remsa-tune run log?)")
    if table is not None:  # the outcome counts every recorded tick
        missed += account(done, len(table))
    final = "safe: completed" if st_state == "safe" else f"stopped: {st_fault}; last STATUS {st_state}"
    if frames.skipped_checksums:
        final += f"; {frames.skipped_checksums} SENSOR frames failing their checksum skipped"
    last = out[-1] if out else {**base, "theta_ref_deg": math.nan, "i_cmd_A": math.nan, "fit_ratio_pct": math.nan, "missed_ticks": 0}
    out.append({**last, **bus_readings(), "watchdog_state": final + " (replay)"})
    return out


def replay(log_path: str | Path, params: Params, port: int = 5006, speed: float = 1.0, exit_at_end: bool = False) -> int:
    """Serve the monitor page and play the log into it at ``speed`` x real time; returns the
    number of snapshots played. Ends on Stop, Ctrl-C or (exit_at_end) the end of the log."""
    if not (MIN_SPEED <= speed <= MAX_SPEED):
        raise UserError(f"speed {speed:g}: must be {MIN_SPEED:g} to {MAX_SPEED:g} x real time", "speed")
    mon = Monitor(port, title=f"{log_path} (replay)", live=False)  # a bad port is refused before the log is read
    snaps = blf_snapshots(log_path, params)
    mon.start()
    import sys

    print(f"monitor replay: {mon.url}", file=sys.stderr, flush=True)
    played = 0
    try:
        t0, s0 = time.monotonic(), snaps[0]["time_s"]
        for snap in snaps:
            if mon.link.stop_event.is_set():
                break
            wait = t0 + (snap["time_s"] - s0) / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            while mon.link.pending >= mon.link.capacity and not mon.link.stop_event.is_set():
                time.sleep(0.01)  # a replay may wait for the page; the live loop never does
            mon.link.publish(snap)
            played += 1
        while not exit_at_end and not mon.link.stop_event.is_set():
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        mon.close()
    return played
