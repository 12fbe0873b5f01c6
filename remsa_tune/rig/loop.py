"""The rig loop: the compiled real-time step against the bench (or its twin) over CAN.

Every tick: receive the SENSOR frame, check it (checksum, counter, limits), call the compiled
step (ctypes, preallocated buffers), send the DRIVE_CMD frame. Every frame received or sent
goes to a python-can log (BLF by default); the decoded signals go to a CSV (or Parquet) file.

Safety: a non-virtual interface needs explicit arming; the watchdog stops the test when sensor
frames stop or go stale, checksums fail repeatedly, the lever angle, a line pressure or the
current command leave their limits, or an ESTOP frame arrives. Stopping ramps the current
command to 0, switches the REmSA command off and sends a status frame; the reason and the last
ticks are logged; both logs are flushed and closed on every exit path (normal end, Ctrl-C,
fault, error).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can
import numpy as np
import pandas as pd

from .. import metrics
from ..errors import UserError
from ..models import road
from ..models.control import DEG_PER_RAD
from ..params import Params
from ..sim.simulate import Scenario
from .can_io import FAULTS, STATES, codecs

COLUMNS = ("time_s", "tick", "theta_ref_deg", "theta_d_deg", "theta_meas_deg", "force_N", "p_a_bar", "p_b_bar",
           "i_cmd_A", "i_in_A", "sensor_counter", "work_us", "late_us")


@dataclass
class Watchdog:
    sensor_timeout_s: float = 0.05  # wall clock; lockstep waits lockstep_timeout_s
    lockstep_timeout_s: float = 1.0
    stale_ticks: int = 4
    checksum_failures: int = 3
    current_ticks: int = 40  # consecutive ticks over the current limit
    ramp_s: float = 0.05


@dataclass
class RunResult:
    reason: str
    exit_code: int
    ticks: int
    summary: dict
    files: dict = field(default_factory=dict)


class Fault(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


class OperatorStop(Exception):
    """The monitor's Stop button (``stop_event``): the same safe stop as Ctrl-C."""


class RigLoop:
    def __init__(self, bus: can.BusABC, rt, params: Params, scenario: Scenario, *, clock: str = "lockstep",
                 log_path: str | Path = "run.blf", table_path: str | Path | None = None,
                 watchdog: Watchdog | None = None, force: bool = False, interrupt_after_ticks: int | None = None,
                 peer=None, gd_model: Params | None = None, telemetry=None, stop_event=None):
        from ..reports.output import claim

        self.bus, self.rt, self.params, self.sc = bus, rt, params, scenario
        self.clock = clock
        self.wd = watchdog or Watchdog()
        self.Ts = params.controller.Ts
        self.n = int(round(scenario.duration_s / self.Ts))
        b, om, scale = road.road_coefficients(scenario.road_class, scenario.speed_kmh, scenario.road_convention,
                                              params.road.n0, params.road.n_min, self.Ts)
        rt.set_scenario(scenario.c_em_N_s_m, b, om)
        self.noise = road.white_noise(self.n, scenario.seed) * scale
        self.log_path = claim(log_path, force)
        default_table = self.log_path.with_name(self.log_path.stem + (".signals.csv" if self.log_path.suffix == ".csv"
                                                                      else ".csv"))
        self.table_path = claim(table_path or default_table, force)
        self.events_path = claim(self.log_path.with_suffix(".events.json"), force)
        if len({self.log_path.resolve(), self.table_path.resolve(), self.events_path.resolve()}) < 3:
            raise UserError(f"{self.log_path}: the CAN log, the signal table and the events file must be different files")
        self.codec = codecs()
        self._sensor_id, self._estop_id = self.codec["SENSOR"].frame_id, self.codec["ESTOP"].frame_id
        self.rec = np.full((self.n + int(self.wd.ramp_s / self.Ts) + 8, len(COLUMNS)), np.nan)
        self.row = 0
        self.interrupt_after_ticks = interrupt_after_ticks
        self._status_counter = 0
        self._drive_counter = 0
        self.peer = peer  # called after each frame sent (an in-process twin answering in this thread)
        self.peer_ns = 0  # time spent in the peer: the plant's, not the loop's work
        self.gd_model = gd_model  # inverse compensation: its G_d target comes from the MF design of this model
        # --- live monitor hook (issue 10.4): telemetry.publish() every 100th tick; stop_event.is_set() stops
        from ..monitor.feed import TelemetryFeed

        self.stop_event = stop_event
        self.telemetry = TelemetryFeed(self, telemetry, COLUMNS) if telemetry is not None else None

    # --- frames -----------------------------------------------------------------------------
    def _send(self, name: str, values: dict, logger) -> None:
        c = self.codec[name]
        msg = can.Message(arbitration_id=c.frame_id, data=c.encode(values), is_extended_id=False, is_rx=False,
                          timestamp=time.time())
        self.bus.send(msg)
        logger.on_message_received(msg)
        if self.peer is not None:
            t = time.perf_counter_ns()
            self.peer()
            self.peer_ns += time.perf_counter_ns() - t

    def _take(self, m: can.Message, k: int, logger) -> bool:
        """Log a received frame; stop on ESTOP; True when it is a sensor frame."""
        logger.on_message_received(m)
        if m.arbitration_id == self._estop_id:
            raise Fault("estop", f"emergency-stop frame received at tick {k}")
        return m.arbitration_id == self._sensor_id

    def _next_sensor_frame(self, k: int, timeout: float, logger) -> can.Message | None:
        """This tick's sensor frame (lockstep: the next one; wall clock: the newest one waiting)."""
        deadline = time.perf_counter() + timeout
        while True:
            wait = max(0.0, deadline - time.perf_counter())
            if k == 0 and self.clock == "lockstep":
                wait = min(wait, 0.2)
            m = self.bus.recv(timeout=wait)
            if m is None and k == 0 and self.clock == "lockstep" and time.perf_counter() < deadline:
                self._remsa(self.sc.c_em_N_s_m, True, logger)  # the twin may have joined late
                continue
            if m is None:
                return None
            if not self._take(m, k, logger):
                continue
            if self.clock == "wall":
                m2 = self.bus.recv(timeout=0)
                while m2 is not None:
                    if self._take(m2, k, logger):
                        m = m2
                    m2 = self.bus.recv(timeout=0)
            return m

    def _drive(self, current: float, logger) -> None:
        self._drive_counter = (self._drive_counter + 1) % 4
        self._send("DRIVE_CMD", {"DRV_Current": current, "DRV_Counter": self._drive_counter}, logger)

    def _status(self, state: str, fault: str, logger) -> None:
        self._status_counter = (self._status_counter + 1) % 256
        self._send("STATUS", {"ST_State": STATES[state], "ST_Fault": FAULTS[fault], "ST_Counter": self._status_counter},
                   logger)

    def _remsa(self, c_em: float, enable: bool, logger) -> None:
        self._send("REMSA_CMD", {"REM_Damping": c_em, "REM_Enable": int(enable), "REM_Counter": self._status_counter % 16},
                   logger)

    # --- the loop ---------------------------------------------------------------------------
    def run(self) -> RunResult:
        import sys

        switch = sys.getswitchinterval()
        if self.clock == "wall":
            sys.setswitchinterval(5e-5)  # threads (bus, twin) hand over within a tick, not every 5 ms
        try:
            return self._run()
        finally:
            sys.setswitchinterval(switch)

    def _run(self) -> RunResult:
        logger = can.Logger(str(self.log_path))
        reason, detail, code = "completed", "", 0
        last_i = 0.0
        k = 0
        t_start = time.perf_counter()
        try:
            self._status("running", "none", logger)
            self._remsa(self.sc.c_em_N_s_m, True, logger)
            last_counter, stale, bad_ck, over_i, last_d = None, 0, 0, 0, None
            p_a = p_b = self.params.twin.precharge_bar * 1e5 if self.params.twin else 18e5
            sens = self.codec["SENSOR"]
            timeout = self.wd.lockstep_timeout_s if self.clock == "lockstep" else self.wd.sensor_timeout_s
            next_tick = time.perf_counter()
            rt, rec = self.rt, self.rec
            while k < self.n:
                if self.interrupt_after_ticks is not None and k >= self.interrupt_after_ticks:
                    raise KeyboardInterrupt
                if self.stop_event is not None and k % 100 == 0 and self.stop_event.is_set():  # monitor hook
                    raise OperatorStop(f"Stop pressed on the monitor at tick {k}")
                msg = self._next_sensor_frame(k, timeout, logger)
                if msg is None:
                    raise Fault("sensor_timeout", f"no sensor frame for {timeout * 1e3:.0f} ms at tick {k}")
                t0 = time.perf_counter_ns()
                self.peer_ns = 0
                late = (t0 / 1e9 - next_tick) * 1e6 if self.clock == "wall" else 0.0
                if not sens.checksum_ok(msg.data):
                    bad_ck += 1
                    if bad_ck >= self.wd.checksum_failures:
                        raise Fault("checksum", f"{bad_ck} consecutive sensor checksum failures at tick {k}")
                    if last_d is None:
                        raise Fault("checksum", f"the first sensor frame fails its checksum (tick {k})")
                    d = last_d  # the model keeps time: step it on the last good reading
                else:
                    bad_ck = 0
                    d = sens.decode(msg.data)
                    last_d = d
                ctr = d["SNS_Counter"]
                stale = stale + 1 if (ctr == last_counter and not bad_ck) else 0
                last_counter = ctr
                if stale >= self.wd.stale_ticks:
                    raise Fault("stale_counter", f"sensor counter frozen at {ctr} for {stale + 1} frames at tick {k}")
                if d["SNS_PressureSel"]:
                    p_b = d["SNS_PressureB"] * 1e5
                else:
                    p_a = d["SNS_PressureA"] * 1e5
                th = d["SNS_LeverAngle"] / DEG_PER_RAD
                i_in = rt.step(th, d["SNS_Force"], p_a, p_b, self.noise[k])
                fl = rt.flags
                if fl[0]:
                    raise Fault("angle_limit", f"lever angle {d['SNS_LeverAngle']:.3f} deg beyond "
                                               f"{math.degrees(rt.limits[0]):.3f} deg at tick {k}")
                if fl[1] or fl[2]:
                    raise Fault("pressure_limit", f"line pressure {p_a / 1e5:.2f}/{p_b / 1e5:.2f} bar outside "
                                                  f"{rt.limits[2] / 1e5:g}..{rt.limits[1] / 1e5:g} bar at tick {k}")
                over_i = over_i + 1 if fl[3] else 0
                if over_i >= self.wd.current_ticks:
                    raise Fault("current_limit", f"current command beyond {rt.limits[3]:g} A for {over_i} ticks at tick {k}")
                self._drive(i_in, logger)
                last_i = i_in
                work = (time.perf_counter_ns() - t0 - self.peer_ns) / 1e3  # the loop's own work
                y = rt.y
                rec[self.row] = (k * self.Ts, k, y[0] * DEG_PER_RAD, y[1] * DEG_PER_RAD, d["SNS_LeverAngle"],
                                 d["SNS_Force"], p_a / 1e5, p_b / 1e5, y[2], i_in, ctr, work, late)
                self.row += 1
                if k % 40 == 0:
                    self._status("running", "none", logger)
                if self.telemetry is not None and k % 100 == 0:  # live monitor hook (issue 10.4)
                    self.telemetry.tick(k, over_i, bad_ck, stale)
                k += 1
                if self.clock == "wall":
                    next_tick += self.Ts
                    while True:
                        dt = next_tick - time.perf_counter()
                        if dt <= 0:
                            break
                        time.sleep(dt - 3e-4 if dt > 4e-4 else 0)  # sleep(0) yields the GIL to the bus threads
        except Fault as f:
            reason, detail, code = f.reason, f.detail, 3
        except KeyboardInterrupt:
            reason, detail, code = "interrupted", f"Ctrl-C at tick {k}", 130
        except OperatorStop as stop:  # live monitor hook (issue 10.4): as Ctrl-C
            reason, detail, code = "operator_stop", str(stop), 130
        except Exception as exc:  # noqa: BLE001 - any error must still end in a safe state
            reason, detail, code = "error", f"{type(exc).__name__}: {exc}", 4
        finally:
            try:
                safe_detail = self._safe_stop(last_i, reason, logger)
                if self.telemetry is not None:  # live monitor hook (issue 10.4): the outcome
                    self.telemetry.final(reason, safe_detail)
            finally:
                try:
                    logger.stop()
                finally:
                    elapsed = time.perf_counter() - t_start
                    summary = self._summary(reason, detail, k, elapsed)
                    summary["safe_stop"] = safe_detail if "safe_detail" in locals() else {"ok": False}
                    files = self._write_tables(summary)
        if not summary["safe_stop"].get("ok"):
            code = code or 5  # the safe stop itself failed: never report success
        return RunResult(reason, code, k, summary, files)

    def _safe_stop(self, last_i: float, reason: str, logger) -> dict:
        """Ramp the current command to 0, REmSA off, status frame. Never raises."""
        n_ramp = max(1, int(round(self.wd.ramp_s / self.Ts)))
        sent = []
        try:
            self._status("stopping", "none" if reason == "completed" else (reason if reason in FAULTS else "error"), logger)
            for j in range(1, n_ramp + 1):
                i = last_i * (1 - j / n_ramp)
                self._drive(i, logger)
                sent.append(i)
                time.sleep(self.Ts if self.clock == "wall" else 0)
            self._drive(0.0, logger)
            self._remsa(0.0, False, logger)
            ok = reason == "completed"
            self._status("safe" if ok else "fault", "none" if ok else (reason if reason in FAULTS else "error"), logger)
        except BaseException as exc:  # noqa: BLE001 - even a second Ctrl-C: try zero current, REmSA off
            for name, vals in (("DRIVE_CMD", {"DRV_Current": 0.0, "DRV_Counter": 0}),
                               ("REMSA_CMD", {"REM_Damping": 0.0, "REM_Enable": 0, "REM_Counter": 0})):
                try:
                    self._send(name, vals, logger)
                except BaseException:  # noqa: BLE001
                    pass
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "ramp": sent}
        return {"ok": True, "ramp_from_A": last_i, "ramp_ticks": n_ramp, "final_current_A": 0.0}

    def _summary(self, reason: str, detail: str, ticks: int, elapsed: float) -> dict:
        r = self.rec[: self.row]
        out = {"reason": reason, "detail": detail, "ticks": ticks, "duration_s": ticks * self.Ts, "elapsed_s": elapsed,
               "clock": self.clock, "scenario": asdict(self.sc)}
        if self.row > 10:
            gd_ref = r[:, 3]
            if self.sc.compensation == "inverse" and self.gd_model is not None:  # theta_d is pre-distorted there
                from ..sim.simulate import gd_filtered_reference

                gd_ref = np.degrees(gd_filtered_reference(self.gd_model, np.radians(r[:, 2])))
            out.update(fit_ratio_pct=metrics.fit_ratio_pct(r[:, 2], r[:, 4]),
                       fit_ratio_gd_pct=metrics.fit_ratio_pct(gd_ref, r[:, 4]),
                       rms_current_A=metrics.rms(r[:, 9]), peak_current_A=float(np.max(np.abs(r[:, 9]))))
            w = r[:, 11]
            out["timing"] = {"work_us_median": float(np.median(w)), "work_us_p99": float(np.percentile(w, 99)),
                             "work_us_max": float(np.max(w)), "rt_factor": ticks * self.Ts / elapsed if elapsed else None}
            if self.clock == "wall":
                per_tick = elapsed / max(ticks, 1)
                late = r[:, 12]
                out["timing"].update(tick_us_mean=per_tick * 1e6,
                                     deadline_misses=int(np.sum(w + np.clip(late, 0, None) > self.Ts * 1e6)),
                                     late_start_us_p99=float(np.percentile(late, 99)),
                                     latency_us_p99=float(np.percentile(w + np.clip(late, 0, None), 99)))
        out["last_ticks"] = [dict(zip(COLUMNS, map(float, row))) for row in r[-10:]]
        return out

    def _write_tables(self, summary: dict) -> dict:
        df = pd.DataFrame(self.rec[: self.row], columns=COLUMNS)
        if self.table_path.suffix == ".parquet":
            df.to_parquet(self.table_path, index=False)
        else:
            df.to_csv(self.table_path, index=False, float_format="%.9g")
        self.events_path.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        return {"can_log": str(self.log_path), "table": str(self.table_path), "events": str(self.events_path)}


def open_bus(interface: str | None, channel: str | None, bitrate: int | None, arm: bool) -> can.BusABC:
    """A python-can bus from the usual configuration; a real interface needs ``arm``."""
    resolved = bus_config(interface, channel, bitrate, arm)
    iface = resolved["interface"]
    try:
        return can.Bus(**resolved)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise UserError(f"--interface {iface} --channel {resolved.get('channel')}: cannot open the bus ({exc})") from None


def bus_config(interface, channel, bitrate, arm) -> dict:
    """The resolved python-can configuration; refuses a real interface without ``arm`` (opens nothing)."""
    cfg = {}
    if interface:
        cfg["interface"] = interface
    if channel:
        cfg["channel"] = channel
    if bitrate:
        cfg["bitrate"] = bitrate
    resolved = can.util.load_config(config=cfg)
    iface = resolved.get("interface")
    if iface is None:
        raise UserError("no CAN interface: pass --interface (virtual for the digital twin) or configure python-can")
    if iface != "virtual" and not arm:
        raise UserError(f"--interface {iface}: refusing to command current on a real bus without --arm")
    return resolved
