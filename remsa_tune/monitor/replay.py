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
from ..rig.loop import COL, COLUMNS
from ..rig.loop import TELEMETRY_EVERY as EVERY_TICKS
from ..rig.safety import Limits
from .bins import History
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


def _events(log: Path) -> dict:
    p = run_files(log).events
    if not p.exists():
        return {}
    try:
        ev = json.loads(regular_file(p, "events file").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UserError(f"{p}: the events file beside the log is not readable JSON ({exc})") from None
    if not isinstance(ev, dict):
        raise UserError(f"{p}: the events file beside the log is not a JSON object")
    return ev


def _bus_rows(log: Path) -> tuple[np.ndarray, int | None]:
    """One row per good SENSOR frame of the log, in rig.loop.COLUMNS (the reading, and the current
    of the DRIVE_CMD that answered it); and the index of the first SENSOR frame after the loop's
    first STATUS "stopping" (None: no stop in the log)."""
    rows: list[list[float]] = []
    theta = force = p_a = p_b = i_in = math.nan
    stop_at = None
    try:
        for f in CanLog(log, skip_bad_checksums=True):
            if f.name == "SENSOR":
                d = f.signals
                theta, force = d["SNS_LeverAngle"], d["SNS_Force"]
                if d["SNS_PressureSel"]:
                    p_b = d["SNS_PressureB"]
                else:
                    p_a = d["SNS_PressureA"]
                r = [math.nan] * len(COLUMNS)
                r[COL.theta_meas_deg], r[COL.force_N], r[COL.p_a_bar], r[COL.p_b_bar], r[COL.i_in_A] = theta, force, p_a, p_b, i_in
                rows.append(r)
            elif f.name == "DRIVE_CMD":
                i_in = f.signals["DRV_Current"]
                if rows:
                    rows[-1][COL.i_in_A] = i_in
            elif f.name == "STATUS" and stop_at is None and _STATE_NAMES.get(f.signals["ST_State"]) == "stopping":
                stop_at = len(rows)
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged log: one line
        raise UserError(f"{log}: cannot read the CAN log ({type(exc).__name__}: {exc})") from None
    if not rows:
        raise UserError(f"{log}: no SENSOR frame in the log (is it a remsa-tune run log?)")
    return np.array(rows, dtype=float), stop_at


def run_history(log_path: str | Path, params: Params) -> History:
    """The whole logged run as the live monitor saw it: the same snapshots (every 100th tick, the
    stop, the safe stop's ramp and settling, the outcome) with the same record rows, so the replay
    draws the same envelopes and counts the same misses. The run's ticks come from the signal
    table beside the log (the loop's own record), the safe stop's from the CAN log; without a
    table, everything comes from the CAN log (no reference, no PID command, no timing)."""
    log = regular_file(log_path, "CAN log", max_bytes=None)
    Ts = params.controller.Ts
    lim = Limits().checked(params)
    table, ev = _table(log), _events(log)
    bus, stop_at = _bus_rows(log)
    ctx = dict(ev.get("run_context") or {})
    sc = ev.get("scenario") or {}
    ctx.setdefault("scenario", sc)
    ctx.setdefault("clock", ev.get("clock"))
    ctx.setdefault("Ts_s", Ts)
    ctx.setdefault("ticks_total", int(round(float(sc.get("duration_s", 0.0)) / Ts)) if sc else 0)
    ctx.setdefault("i_sat_A", params.bench.i_sat)
    ctx.setdefault("angle_limit_deg", lim.angle_max_deg)
    ctx.setdefault("pressure_min_bar", lim.pressure_min_bar)
    ctx.setdefault("pressure_max_bar", lim.pressure_max_bar)
    ctx.setdefault("ramp_ticks", (ev.get("safe_stop") or {}).get("ramp_ticks", 200))
    ctx["log"] = str(log)
    hist = History(ctx)
    if table is not None and set(COLUMNS) <= set(table.columns):
        run = table[list(COLUMNS)].to_numpy(dtype=float)
    else:
        run = bus[: stop_at if stop_at is not None else len(bus)].copy()
        run[:, COL.time_s] = np.arange(len(run)) * Ts
        run[:, COL.tick] = np.arange(len(run))
    n = len(run)
    if ctx.get("clock") == "wall" and stop_at is not None:
        stop_rows = bus[stop_at:]
    else:  # lockstep: the loop's tick k read the log's SENSOR frame k
        stop_rows = bus[n:]
    stop_rows = stop_rows.copy()
    stop_rows[:, COL.time_s] = (n + np.arange(len(stop_rows))) * Ts
    stop_rows[:, COL.tick] = n + np.arange(len(stop_rows))
    base = {"i_limit_A": lim.current_fault_A, "p_min_bar": lim.pressure_min_bar, "p_max_bar": lim.pressure_max_bar}
    fit = RunningFit()

    def snap(rows: np.ndarray, k: int, state: str, **extra) -> dict:
        r = rows[-1] if len(rows) else (run[-1] if n else bus[-1])
        out = {
            **base,
            "time_s": k * Ts,
            "tick": k,
            **{
                f: float(r[getattr(COL, f)])
                for f in ("theta_ref_deg", "theta_meas_deg", "i_cmd_A", "i_in_A", "p_a_bar", "p_b_bar", "force_N")
            },
            "watchdog_state": state,
            "fit_ratio_pct": fit.pct,
            "rows": rows,
        }
        out.update(extra)
        return out

    has_ref = np.isfinite(run[:, COL.theta_ref_deg]).all() if n else False
    last = 0
    for b in range(1, n + 1, EVERY_TICKS):  # the loop's snapshots: ticks 0, 100, ..., each with the rows since the last
        if has_ref:
            fit.update(run[last:b, COL.theta_ref_deg], run[last:b, COL.theta_meas_deg])
        hist.add(snap(run[last:b], b - 1, "running (replay)"))
        last = b
    reason = ev.get("reason") or "unknown"
    detail = ev.get("detail") or ""
    code = ev.get("exit_code", math.nan)
    if has_ref:
        fit.update(run[last:, COL.theta_ref_deg], run[last:, COL.theta_meas_deg])
    stop_info = {"phase": "stopping", "reason": reason, "detail": detail, "exit_code": code}
    hist.add(snap(run[last:], n, f"stopping: {reason} (replay)", **stop_info))
    for a in range(0, len(stop_rows) - len(stop_rows) % EVERY_TICKS, EVERY_TICKS):
        hist.add(snap(stop_rows[a : a + EVERY_TICKS], n + a + EVERY_TICKS - 1, f"stopping: {reason} (replay)", **stop_info))
    safe = ev.get("safe_stop") or {}
    ok = safe.get("ok", True)
    outcome = (
        "safe: completed"
        if reason == "completed" and ok
        else f"stopped: {reason}; " + ("safe stop done, REmSA off" if ok else "SAFE STOP FAILED")
    )
    rest = len(stop_rows) % EVERY_TICKS
    done = snap(
        stop_rows[len(stop_rows) - rest :],
        n,
        outcome + " (replay)",
        phase="done",
        reason=reason,
        detail=detail,
        exit_code=code,
        safe_stop=safe,
    )
    if not ev:
        done["watchdog_state"] = f"log ends; last STATUS {'stopping' if stop_at is not None else 'running'} (replay; no events file)"
    hist.add(done)
    return hist


def replay(log_path: str | Path, params: Params, port: int = 5006, speed: float = 1.0, exit_at_end: bool = False) -> int:
    """Serve the replay page of a logged run: each tab plays it from its start when it connects
    (pause, seek, speed, whole-run overview, CSV export of the window). Returns the snapshots the
    furthest tab has played. Ends on Stop, Ctrl-C or (exit_at_end) when a tab has played to the end."""
    if not (MIN_SPEED <= speed <= MAX_SPEED):
        raise UserError(f"speed {speed:g}: must be {MIN_SPEED:g} to {MAX_SPEED:g} x real time", "speed")
    Monitor(port, live=False)  # a bad port is refused before the log is read
    hist = run_history(log_path, params)
    mon = Monitor(port, title=f"{log_path} (replay)", live=False, history=hist, speed=speed).start()
    import sys

    print(f"monitor replay: {mon.url} (plays when a browser connects)", file=sys.stderr, flush=True)
    try:
        while not mon.link.stop_event.is_set() and not (exit_at_end and mon.link.ended):
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        played = mon.link.played
        mon.close(0)
    return played
