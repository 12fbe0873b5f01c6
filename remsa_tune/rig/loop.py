"""The rig loop: the compiled real-time step against the bench (or its twin) over CAN.

Every tick: wait for the tick's deadline (wall clock) or the next sensor frame (lockstep),
receive and decode the SENSOR frame, check it (:class:`Watch`), call the controller
(:meth:`RigLoop.tick`, the compiled step through ctypes), check the limit flags, send the
DRIVE_CMD frame, record the tick. STATUS and REMSA_CMD go out every 10 ms (the DBC's cycle
times). Every frame received or sent goes to a python-can log (BLF by default); the decoded
signals go to a CSV (or Parquet) file, the reason, timing and last ticks to an events file.

Safety: every way a run can end (completed, a watchdog fault, an ESTOP frame, a foreign
controller on the bus, an overrun, bus loss, a full disk, SIGINT/SIGTERM/SIGHUP, the monitor's
Stop, an internal error) goes through ONE safe stop: ramp the current to 0, REmSA off, STATUS
with the fault code, every log finished; one reason and a distinct exit code (safety.EXIT_CODES).
"""

from __future__ import annotations

import math
import os
import time
from array import array
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pandas as pd

from .. import metrics
from ..can_frames import FAULTS, MAX_BITRATE, OWN_FRAMES, STATES, codecs, cycle_ticks, database, transmit_table
from ..can_log import run_files
from ..errors import UserError
from ..limits import FLAGS, LIMITS
from ..metrics import RunningFit
from ..models.control import DEG_PER_RAD
from ..models.hil import RT_OUTPUTS
from ..names import index_map
from ..params import Params, TwinParams
from ..road_file import road_sequence
from ..sim.simulate import Scenario
from .drive_link import NativeDrive
from .recorder import Recorder, Reserve, reserve_sizes, write_events, write_table
from .rt import Pacer, RtOptions, latency_report, realtime
from .safety import EXIT_CODES, Fault, StopRequest, Watchdog, stop_on_signals

COLUMNS = (
    "time_s",
    "tick",
    "theta_ref_deg",
    "theta_d_deg",
    "theta_meas_deg",
    "force_N",
    "p_a_bar",
    "p_b_bar",
    "i_cmd_A",
    "i_in_A",
    "sensor_counter",
    "work_us",
    "late_us",
    "latency_us",
)


COL = index_map("Column", COLUMNS)
Y = index_map("Output", RT_OUTPUTS)
FLAG = index_map("Flag", FLAGS)
LIMIT = index_map("Limit", LIMITS)
#: SENSOR signal -> SensorReading field
SENSOR_FIELDS = {
    "SNS_LeverAngle": "angle_deg",
    "SNS_Force": "force_N",
    "SNS_PressureA": "p_a_bar",
    "SNS_PressureB": "p_b_bar",
    "SNS_Counter": "counter",
}
FRESH, BAD_CHECKSUM, NO_FRAME = 0, 1, 2  # what a tick received
TELEMETRY_EVERY = 100  # ticks between telemetry snapshots (40 Hz)
#: after the safe state, the loop records the rig's frames until the plant is at rest: the lever's
#: speed (over REST_WINDOW_S) below REST_SPEED_DEG_S for REST_HOLD_S, or REST_TIMEOUT_S at most
REST_SPEED_DEG_S, REST_WINDOW_S, REST_HOLD_S, REST_TIMEOUT_S = 1.0, 0.02, 0.1, 2.0
#: the telemetry snapshot's fields (SI units in the names; see RigLoop)
TELEMETRY_FIELDS = (
    "time_s",
    "tick",
    "theta_ref_deg",
    "theta_meas_deg",
    "i_cmd_A",
    "i_in_A",
    "i_limit_A",
    "p_a_bar",
    "p_b_bar",
    "p_min_bar",
    "p_max_bar",
    "watchdog_state",
    "fit_ratio_pct",
    "missed_ticks",
)


class SensorReading:
    """The last good SENSOR frame, decoded in place every tick (the multiplexed pressure not in
    this frame keeps its last value)."""

    __slots__ = tuple(SENSOR_FIELDS.values())

    def __init__(self, precharge_bar: float):
        self.angle_deg = self.force_N = 0.0
        self.p_a_bar = self.p_b_bar = precharge_bar
        self.counter = -1


class Watch:
    """The watchdog's checks and counters: each check raises :class:`Fault` when a limit trips."""

    def __init__(self, wd: Watchdog, lockstep: bool, Ts: float, limits):
        self.wd, self.lockstep, self.Ts, self.limits = wd, lockstep, Ts, limits
        self.missing = self.bad = self.stale = self.over_i = self.misses_in_row = self.missed = 0
        self.last_counter: int | None = None
        self.have_reading = False

    def sensor(self, k: int, status: int, counter: int) -> None:
        """No frame too long, checksum failures in a row, a frozen counter."""
        wd = self.wd
        if status == NO_FRAME:
            self.missing += 1
            if self.lockstep or self.missing >= wd.sensor_timeout_ticks or not self.have_reading:
                wait = f"{wd.lockstep_timeout_s * 1e3:.0f} ms" if self.lockstep else f"{self.missing} ticks"
                raise Fault("sensor_timeout", f"no sensor frame for {wait} at tick {k}")
            return  # the model keeps time: step on the last good reading
        self.missing = 0
        if status == BAD_CHECKSUM:
            self.bad += 1
            if self.bad >= wd.checksum_failures or not self.have_reading:
                raise Fault("checksum", f"{self.bad} consecutive sensor checksum failures at tick {k}")
            return
        self.bad = 0
        self.have_reading = True
        self.stale = self.stale + 1 if counter == self.last_counter else 0
        self.last_counter = counter
        if self.stale >= wd.stale_ticks:
            raise Fault("stale_counter", f"sensor counter frozen at {counter} for {self.stale + 1} frames at tick {k}")

    def flags(self, k: int, flags, s: SensorReading) -> None:
        """The compiled step's limit flags: lever angle, line pressures, current command."""
        lim = self.limits
        if flags[FLAG.angle_limit]:
            raise Fault(
                "angle_limit", f"lever angle {s.angle_deg:.3f} deg beyond {math.degrees(lim[LIMIT.angle_max_rad]):.3f} deg at tick {k}"
            )
        if flags[FLAG.pressure_high] or flags[FLAG.pressure_low]:
            raise Fault(
                "pressure_limit",
                f"line pressure {s.p_a_bar:.2f}/{s.p_b_bar:.2f} bar outside "
                f"{lim[LIMIT.pressure_min_Pa] / 1e5:g}..{lim[LIMIT.pressure_max_Pa] / 1e5:g} "
                f"bar at tick {k}",
            )
        self.over_i = self.over_i + 1 if flags[FLAG.current_limit] else 0
        if self.over_i >= self.wd.current_ticks:
            raise Fault("current_limit", f"current command beyond {lim[LIMIT.current_fault_A]:g} A for {self.over_i} ticks at tick {k}")

    def timing(self, k: int, late_s: float, latency_s: float) -> None:
        """Wall clock: a tick that starts too late, or too many commands in a row after their deadline."""
        if self.lockstep:
            return
        if latency_s > self.Ts:
            self.missed += 1
            self.misses_in_row += 1
        else:
            self.misses_in_row = 0
        if late_s > self.wd.overrun_late_s or self.misses_in_row >= self.wd.overrun_misses:
            raise Fault("overrun", f"tick {k} started {late_s * 1e3:.2f} ms late, {self.misses_in_row} deadline misses in a row")

    def state_text(self) -> str:
        """The watchdog's state for the live monitor: "running", with the counts that are on their way to a stop."""
        wd = self.wd
        warn = [
            f"current over limit {self.over_i}/{wd.current_ticks} ticks" if self.over_i else "",
            f"checksum failures {self.bad}/{wd.checksum_failures}" if self.bad else "",
            f"sensor counter frozen {self.stale}/{wd.stale_ticks}" if self.stale else "",
        ]
        warn = [w for w in warn if w]
        return "running" + (": " + "; ".join(warn) if warn else "")


class _TxFrame:
    """One frame the loop sends: its preallocated message, packer, rolling counter and its modulo."""

    __slots__ = ("counter", "modulo", "msg", "pack")

    def __init__(self, msg: can.Message, pack, modulo: int):
        self.msg, self.pack, self.counter, self.modulo = msg, pack, 0, modulo


class _RunningFit:
    """Eq (17) over the ticks recorded so far (``metrics.RunningFit``), for the telemetry."""

    def __init__(self):
        self.fit, self.rows = RunningFit(), 0

    def update(self, rec: np.ndarray, rows: int) -> float:
        new = rec[self.rows : rows]
        self.fit.update(new[:, COL.theta_ref_deg], new[:, COL.theta_meas_deg])
        self.rows = rows
        return self.fit.pct


@dataclass
class RunResult:
    reason: str
    exit_code: int
    ticks: int
    summary: dict
    files: dict = field(default_factory=dict)


class RigLoop:
    """The rig loop on an open python-can bus with a loaded :class:`~remsa_tune.codegen.binding.RtStep`.

    ``clock``: ``"lockstep"`` ticks on each sensor frame (twins, tests); ``"wall"`` runs its own
    4 kHz schedule (``rt_options``: SCHED_FIFO, locked memory, CPU, spin tail; see rig.rt).

    ``telemetry``: None, or an object with a non-blocking ``publish(snapshot: dict) -> None``,
    called from the loop's own thread between ticks, every 100th tick (40 Hz), and once after the
    safe stop, with the SI fields ``time_s, tick, theta_ref_deg, theta_meas_deg, i_cmd_A, i_in_A,
    i_limit_A, p_a_bar, p_b_bar, p_min_bar, p_max_bar, watchdog_state`` (str: "ok" while running,
    then the stop reason), ``fit_ratio_pct`` (running, eq 17 over the ticks so far) and
    ``missed_ticks`` (int, deadline misses so far). A publish that raises ends the telemetry,
    not the run.

    A telemetry object that also has ``publish_rows(snapshot, rows, extra)`` (the live monitor's
    link) gets every snapshot through it instead, with ``rows``: the record's rows since the last
    snapshot (a view of the ``COLUMNS`` array: the monitor draws each 25 ms bin's min/max from it,
    outside the loop), and ``extra``: {} while running; at the stop (before the ramp) and during
    the safe stop's ramp and settling, snapshots with ``{"phase": "stopping", "reason", "detail",
    "exit_code"}``; with the outcome, also the safe stop's record (``safe_stop``).

    ``stop_event``: None, or a ``threading.Event``-like object; when ``is_set()``, the loop makes
    the same safe stop as Ctrl-C, with reason ``operator_stop`` and exit code 10.

    ``stop_request``: a :class:`~remsa_tune.rig.safety.StopRequest` shared with the caller's own
    signal handlers (the CLI installs them for the whole command, so a signal while compiling or
    writing files is not lost); a request made before the loop starts stops it at tick 0.

    ``events_extra``: entries added to the run's events file (the CLI records the deployment gate there).
    ``external``: the compiled step's input ``w`` for every tick, instead of the road noise (the
    sweep passes its reference, see rig.sweep).
    """

    def __init__(
        self,
        bus: can.BusABC,
        rt,
        params: Params,
        scenario: Scenario,
        *,
        clock: str = "lockstep",
        log_path: str | Path = "run.blf",
        table_path: str | Path | None = None,
        watchdog: Watchdog | None = None,
        force: bool = False,
        interrupt_after_ticks: int | None = None,
        peer=None,
        peer_idle=None,
        gd_model: Params | None = None,
        rt_options: RtOptions | None = None,
        telemetry=None,
        stop_event=None,
        stop_request: StopRequest | None = None,
        external=None,
        events_extra: dict | None = None,
        drive=None,
    ):
        from ..reports.output import claim

        if clock not in ("lockstep", "wall"):
            raise UserError(f"clock {clock}: must be wall or lockstep", "clock")
        self.bus, self.rt, self.params, self.sc = bus, rt, params, scenario
        self.clock, self.lockstep = clock, clock == "lockstep"
        self.Ts = params.controller.Ts
        self.wd = (watchdog or Watchdog()).checked(self.Ts)
        self.rt_options = (rt_options or RtOptions()).checked()
        self.telemetry, self.stop_event = telemetry, stop_event
        self._publish_rows = getattr(telemetry, "publish_rows", None)
        self._pub_row = 0  # record rows handed to publish_rows so far
        self.n = int(round(scenario.duration_s / self.Ts))
        # the step's road input of every tick (the seeded road or a road file; a preview step's rows
        # [w_k .. w_{k+H}, valid] hold the samples ahead of the tick, zeros and valid 0 past the known road)
        self.n_preview = getattr(rt, "n_preview", 0)
        road_w, b, om, known = road_sequence(scenario, params, self.n, self.n_preview)
        #: the first tick whose preview is not valid (a road file that ends: the step is causal from then on)
        self.preview_lost_tick = int(np.argmin(road_w[:, -1])) if self.n_preview and self.n and road_w[-1, -1] == 0 else None
        rt.set_scenario(scenario.c_em_N_s_m, b, om)
        # the REmSA damping of every tick: sent in REMSA_CMD (when it changes, and every 10 ms) and
        # fed to the self-scheduling step in the same tick
        self.cem = array("d", scenario.cem_samples(self.n, self.Ts))
        self.cem_now = self.cem[0] if self.n else scenario.c_em_N_s_m
        self.events_extra = dict(events_extra or {})  # recorded in events.json (e.g. the deployment gate)
        # the step's scalar input w of every tick: the road's white noise (rt_tick), or ``external``
        # (a sweep: its reference theta_ref [rad], codegen.build.sweep_tick)
        if self.n_preview and external is None:
            self.noise = road_w.tolist()  # one row per tick
        else:
            self.noise = array("d", road_w if external is None else external)
        if len(self.noise) < self.n:
            raise UserError(f"external input of {len(self.noise)} ticks for a {self.n}-tick run")
        self.log_path = claim(log_path, force)
        files = run_files(self.log_path, table_path)
        self.table_path = claim(files.table, force)
        self.events_path = claim(files.events, force)
        if len({self.log_path.resolve(), self.table_path.resolve(), self.events_path.resolve()}) < 3:
            raise UserError(f"{self.log_path}: the CAN log, the signal table and the events file must be different files")
        self._held: list = []  # (path, descriptor, created): the outputs held for this run (see _hold_outputs)
        self._force = force
        self.interrupt_after_ticks = interrupt_after_ticks
        self.stop = stop_request or StopRequest()
        self.peer = peer  # called after each frame sent (an in-process twin answering in this thread)
        self.peer_idle = peer_idle  # steps an in-process twin without a command (settling after the safe stop)
        self.gd_model = gd_model  # inverse compensation: its G_d target comes from the MF design of this model
        self.precharge_bar = (params.twin or TwinParams()).precharge_bar
        # frames: codecs, preallocated messages, counters (modulo from the DBC)
        c = codecs()
        self._sensor_id, self._estop_id = c["SENSOR"].frame_id, c["ESTOP"].frame_id
        self._own_ids = frozenset(c[name].frame_id for name in OWN_FRAMES)
        self._unpack = c["SENSOR"].unpacker(SENSOR_FIELDS)
        self._tx = {}
        for name, tx in transmit_table("RT").items():  # the frames the DBC has RT send, their signals in its order
            msg = can.Message(arbitration_id=c[name].frame_id, data=bytes(c[name].length), is_extended_id=False, is_rx=False)
            self._tx[name] = _TxFrame(msg, c[name].packer((tx.counter, *tx.values)), tx.modulo)
        self._heartbeat_ticks = cycle_ticks("STATUS", self.Ts)
        # the record: one row per tick, written through a flat memoryview (no allocation per tick)
        self.rec = np.full((self.n + 1, len(COLUMNS)), np.nan)
        # numpy's stubs give ndarray the buffer protocol only for Python >= 3.12 (the project targets 3.11)
        self._mv: memoryview[float] = memoryview(self.rec.reshape(-1))  # type: ignore[arg-type]
        self.row = 0
        self.reading = SensorReading(self.precharge_bar)
        self.peer_s = 0.0
        self.t_sent = 0.0
        self._fit = _RunningFit()
        # the safe stop's ramp and settling, recorded like the ticks (not in the signal table: its
        # rows are the run's ticks; the CAN log has every frame, the events file the outcome)
        n_stop = max(1, int(round(self.wd.ramp_s / self.Ts))) + int(round(REST_TIMEOUT_S / self.Ts)) + 2
        self.stop_rec = np.full((n_stop, len(COLUMNS)), np.nan)
        self.stop_rows = 0
        self.started = False  # the run has sent its first frame (STATUS running): a stop before it commands nothing
        # how the current reaches the drive (rig.drive_link): the native DRIVE_CMD, or ``drive(put)`` (CANopen)
        self.drive = NativeDrive(self) if drive is None else drive(self._put)
        self._hold_outputs()  # last: nothing after it can fail

    # --- the output files ---------------------------------------------------------------------
    def _hold_outputs(self) -> None:
        """Claim the three outputs for this run (reports.output.hold): created exclusively, never through a
        symbolic link, locked: of two runs given the same log, exactly one runs; the other is refused."""
        from ..reports.output import hold

        try:
            for p in (self.log_path, self.table_path, self.events_path):
                fd, created = hold(p, self._force)
                self._held.append((p, fd, created))
        except BaseException:
            self._release(discard=True)
            raise

    def _release(self, discard: bool = False) -> None:
        """Let the outputs go; ``discard``: nothing was recorded, so the empty files this run created go too."""
        for p, fd, created in self._held:
            try:
                if discard and created and os.fstat(fd).st_size == 0 and os.path.samestat(os.fstat(fd), os.stat(p)):
                    p.unlink()
            except OSError:
                pass
            os.close(fd)
        self._held = []

    # --- frames -----------------------------------------------------------------------------
    def _send(self, name: str, log, v0: float, v1: float = 0.0) -> None:
        """Send one of our frames (its counter advanced, its checksum computed) and log it."""
        tx = self._tx[name]
        tx.counter = (tx.counter + 1) % tx.modulo
        msg = tx.msg
        tx.pack(msg.data, tx.counter, v0, v1)
        self._put(msg, log, name)

    def _put(self, msg: can.Message, log, name: str = "") -> None:
        """Send one frame, log it, serve the in-process peer (a send that fails: Fault bus_lost)."""
        msg.timestamp = time.time()
        try:
            self.bus.send(msg)
        except Exception as exc:  # noqa: BLE001 - any failure of the interface is a lost bus
            raise Fault("bus_lost", f"sending {name or hex(msg.arbitration_id)}: {type(exc).__name__}: {exc}") from None
        self.t_sent = time.perf_counter()
        log(msg)
        if self.peer is not None:
            t = time.perf_counter()
            self.peer()
            self.peer_s += time.perf_counter() - t

    def _drive(self, current_A: float, log) -> None:
        self.drive.send_current(current_A, log)

    def _status(self, state: str, fault: str, log) -> None:
        self._send("STATUS", log, STATES[state], FAULTS[fault])

    def _remsa(self, enable: bool, log) -> None:
        self._send("REMSA_CMD", log, self.cem_now if enable else 0.0, int(enable))

    def _recv(self, timeout: float):
        try:
            return self.bus.recv(timeout=timeout)
        except Exception as exc:  # noqa: BLE001
            raise Fault("bus_lost", f"receiving: {type(exc).__name__}: {exc}") from None

    def _receive(self, k: int, wait_s: float, log) -> can.Message | None:
        """Log every frame waiting; the newest SENSOR frame (lockstep: wait up to wait_s for the next one)."""
        newest = None
        end = time.perf_counter() + wait_s
        m = self._recv(wait_s)
        while m is not None:
            log(m)
            fid = m.arbitration_id
            if fid == self._sensor_id:
                newest = m
                if self.lockstep:
                    return m
            elif fid == self._estop_id:
                raise Fault("estop", f"emergency-stop frame received at tick {k}")
            elif self.drive.on_frame(m):
                pass
            elif fid in self._own_ids:
                raise Fault(
                    "foreign_controller",
                    f"a {database().get_message_by_frame_id(fid).name} frame from "
                    f"another node at tick {k}: a second controller is on the bus",
                )
            m = self._recv(0.0 if newest is not None else max(0.0, end - time.perf_counter()))
        return newest

    def _first_sensor(self, log) -> can.Message | None:
        """Start the test (STATUS running, REmSA on) and wait for the rig's first sensor frame;
        the start frames are repeated every 0.2 s (a twin may join late)."""
        self.started = True
        self.drive.start(log, lambda wait_s: self._receive(0, wait_s, log))
        end = time.perf_counter() + self.wd.lockstep_timeout_s
        while True:
            if self.stop.reason is not None:
                raise Fault(self.stop.reason, f"{self.stop.detail} while waiting for the rig's first frame")
            self._status("running", "none", log)
            self._remsa(True, log)
            m = self._receive(0, min(0.2, max(0.0, end - time.perf_counter())), log)
            if m is not None or time.perf_counter() >= end:
                return m

    # --- one tick ----------------------------------------------------------------------------
    def tick(self, k: int, s: SensorReading) -> float:
        """The controller for tick k on one decoded reading: the compiled step (quarter car and road,
        G_d, G_p^-1 feed-forward, PID with anti-windup, saturation). No bus, no clock, no log."""
        return self.rt.step(s.angle_deg / DEG_PER_RAD, s.force_N, s.p_a_bar * 1e5, s.p_b_bar * 1e5, self.noise[k])

    def _record(self, k: int, s: SensorReading, i_in: float, work_s: float, late_s: float, latency_s: float) -> None:
        mv, y, b = self._mv, self.rt.y, self.row * len(COLUMNS)
        mv[b + COL.time_s] = k * self.Ts
        mv[b + COL.tick] = k
        mv[b + COL.theta_ref_deg] = y[Y.theta_ref_rad] * DEG_PER_RAD
        mv[b + COL.theta_d_deg] = y[Y.theta_d_rad] * DEG_PER_RAD
        mv[b + COL.theta_meas_deg] = s.angle_deg
        mv[b + COL.force_N] = s.force_N
        mv[b + COL.p_a_bar] = s.p_a_bar
        mv[b + COL.p_b_bar] = s.p_b_bar
        mv[b + COL.i_cmd_A] = y[Y.i_cmd_A]
        mv[b + COL.i_in_A] = i_in
        mv[b + COL.sensor_counter] = s.counter
        mv[b + COL.work_us] = work_s * 1e6
        mv[b + COL.late_us] = late_s * 1e6
        mv[b + COL.latency_us] = latency_s * 1e6
        self.row += 1

    # --- the loop ----------------------------------------------------------------------------
    def _ticks(self, log, watch: Watch) -> tuple[str, str, float, int]:
        """Tick until the scenario ends or something stops the run: (reason, detail, last current, ticks
        done: each sent its command and is recorded)."""
        k, last_i = 0, 0.0
        s, rt, stop, stop_event, tel = self.reading, self.rt, self.stop, self.stop_event, self.telemetry
        pacer = Pacer(self.Ts, self.rt_options.spin_s, self.lockstep)
        wait_s = self.wd.lockstep_timeout_s if self.lockstep else 0.0
        perf = time.perf_counter
        try:
            if stop.reason is not None:  # before the first frame: stop before the test starts
                raise Fault(stop.reason, f"{stop.detail} before the first tick")
            frame = self._first_sensor(log)
            pacer.start()
            for k in range(self.n):
                if k == self.interrupt_after_ticks:
                    stop.request("interrupted", "stop requested by the caller")
                if stop_event is not None and stop_event.is_set():
                    stop.request("operator_stop", "Stop pressed on the monitor")
                if stop.reason is not None:
                    raise Fault(stop.reason, f"{stop.detail} at tick {k}")
                deadline = pacer.wait(k)
                late = perf() - deadline
                if k:
                    frame = self._receive(k, wait_s, log)
                t0 = perf()
                self.peer_s = 0.0
                watch.sensor(k, NO_FRAME if frame is None else FRESH if self._unpack(frame.data, s) else BAD_CHECKSUM, s.counter)
                changed = self.cem[k] != self.cem_now
                self.cem_now = rt.scen[0] = self.cem[k]
                i_in = self.tick(k, s)
                watch.flags(k, rt.flags, s)
                if changed or k % self._heartbeat_ticks == 0:
                    self._status("running", "none", log)
                    self._remsa(True, log)
                self._drive(i_in, log)
                last_i = i_in
                work = perf() - t0 - self.peer_s
                self._record(k, s, i_in, work, late, self.t_sent - deadline)
                watch.timing(k, late, self.t_sent - deadline)
                if tel is not None and k % TELEMETRY_EVERY == 0:
                    self._publish(k, watch.state_text(), watch)
            if log.error is not None:  # the last frames could not be logged
                raise Fault("disk_full", log.error)
            return "completed", "", last_i, self.row
        except Fault as f:
            return f.reason, f.detail, last_i, self.row
        except KeyboardInterrupt:  # a loop run outside the main thread cannot catch SIGINT itself
            return "interrupted", f"KeyboardInterrupt at tick {k}", last_i, self.row
        except Exception as exc:  # noqa: BLE001 - any error must still end in a safe state
            return "error", f"{type(exc).__name__}: {exc} at tick {k}", last_i, self.row

    def _drain(self, log) -> None:
        """Log the frames waiting (never waits; errors ignored: the bus may be gone)."""
        try:
            m = self.bus.recv(timeout=0)
            while m is not None:
                log(m)
                m = self.bus.recv(timeout=0)
        except Exception:  # noqa: BLE001
            pass

    def _safe_stop(self, last_i: float, reason: str, log, extra: dict | None = None) -> dict:
        """Ramp the current command to 0 over ramp_s, REmSA off, STATUS safe (completed) or fault with the
        fault code; STATUS stopping every 10 ms meanwhile. Never raises and never waits for the bus: a
        send that fails is counted and the next one is still tried."""
        fault = "none" if reason == "completed" else reason if reason in FAULTS else "error"
        n_ramp = max(1, int(round(self.wd.ramp_s / self.Ts)))
        failed = []

        def attempt(send, *args):
            try:
                send(*args, log)
            except Exception as exc:  # noqa: BLE001
                failed.append(f"{type(exc).__name__}: {exc}")

        pacer = Pacer(self.Ts, self.rt_options.spin_s, self.lockstep)
        pacer.start()
        k0 = self.row  # the stop's rows are numbered on from the run's ticks
        if not self.started:  # stopped before the test started: nothing was commanded, so no DRIVE_CMD, no REmSA
            attempt(self._status, "fault", fault)  # only the outcome, for the node and a second listener
            return {"ok": not failed, "ramp_from_A": 0.0, "ramp_ticks": 0, "final_current_A": 0.0, "failed_sends": len(failed)} | (
                {"error": failed[0]} if failed else {}
            )
        for j in range(n_ramp):
            pacer.wait(j)
            fresh = self._sense(log)  # what the rig sent meanwhile goes first in the log
            if j % self._heartbeat_ticks == 0:
                attempt(self._status, "stopping", fault)
                attempt(self._remsa, True)
            i_j = last_i * (1 - (j + 1) / n_ramp)
            attempt(self._drive, i_j)
            self._stop_row(k0, fresh, i_j, extra)
        pacer.wait(n_ramp)
        self._drain(log)
        attempt(self._drive, 0.0)
        attempt(self.drive.stop, reason)
        self._drain(log)
        attempt(self._remsa, False)
        attempt(self._status, "safe" if reason == "completed" else "fault", fault)
        out: dict[str, Any] = {"ok": not failed, "ramp_from_A": last_i, "ramp_ticks": n_ramp, "final_current_A": 0.0}
        out["failed_sends"] = len(failed)
        out["at_rest"] = self._settle(log, pacer, n_ramp, k0, extra)
        self._drain(log)
        if failed:
            out["error"] = failed[0]
        return out

    def _sense(self, log) -> bool:
        """Log the frames waiting (never waits; errors ignored: the bus may be gone); decode the
        newest good SENSOR frame into the reading. True when one came."""
        fresh = False
        try:
            m = self.bus.recv(timeout=0)
            while m is not None:
                log(m)
                if m.arbitration_id == self._sensor_id and self._unpack(m.data, self.reading):
                    fresh = True
                m = self.bus.recv(timeout=0)
        except Exception:  # noqa: BLE001
            pass
        return fresh

    def _stop_row(self, k0: int, fresh: bool, i_in: float, extra: dict | None) -> None:
        """One row of the safe stop's record (the reading, the current sent), published every 100 rows."""
        j = self.stop_rows
        if j >= len(self.stop_rec):
            return
        s, r = self.reading, self.stop_rec[j]
        r[COL.time_s], r[COL.tick] = (k0 + j) * self.Ts, k0 + j
        r[COL.theta_meas_deg], r[COL.force_N], r[COL.p_a_bar], r[COL.p_b_bar] = s.angle_deg, s.force_N, s.p_a_bar, s.p_b_bar
        r[COL.i_in_A], r[COL.sensor_counter] = i_in, s.counter if fresh else np.nan
        self.stop_rows = j + 1
        if extra is not None and self.stop_rows % TELEMETRY_EVERY == 0:
            a = self.stop_rows - TELEMETRY_EVERY
            self._publish(k0 + j, extra["state"], extra["watch"], self.stop_rec[a : self.stop_rows], extra["extra"])

    def _settle(self, log, pacer: Pacer, j0: int, k0: int, extra: dict | None) -> dict:
        """In the safe state, keep recording the rig's frames until the plant is at rest: the lever's
        speed over REST_WINDOW_S below REST_SPEED_DEG_S for REST_HOLD_S, at most REST_TIMEOUT_S
        (or until no sensor frame came for REST_HOLD_S). Never raises."""
        win, hold = max(1, int(round(REST_WINDOW_S / self.Ts))), int(round(REST_HOLD_S / self.Ts))
        n_max = int(round(REST_TIMEOUT_S / self.Ts))
        quiet, speed, last_frame, why = 0, math.nan, time.perf_counter(), "timeout"
        for j in range(n_max):
            pacer.wait(j0 + 1 + j)
            if self.peer_idle is not None:
                try:
                    self.peer_idle()
                except Exception:  # noqa: BLE001 - the twin is a view of the plant; its error ends the settling
                    why = "the twin stopped"
                    break
            fresh = self._sense(log)
            if not fresh and self.lockstep and self.peer_idle is None:
                time.sleep(min(self.Ts, 1e-3))  # a separate twin or the bench: wait for its frames
            now = time.perf_counter()
            if fresh:
                last_frame = now
            elif now - last_frame > REST_HOLD_S:
                why = "no sensor frames"
                break
            self._stop_row(k0, fresh, 0.0, extra)
            r = self.stop_rows - 1
            if r >= win:
                th = self.stop_rec[:, COL.theta_meas_deg]
                speed = abs(th[r] - th[r - win]) / (win * self.Ts)
                quiet = quiet + 1 if speed < REST_SPEED_DEG_S else 0
                if quiet >= hold:
                    why = "at rest"
                    break
        return {
            "reached": why == "at rest",
            "why": why,
            "after_s": self.stop_rows * self.Ts,
            "lever_speed_deg_s": None if math.isnan(speed) else float(speed),
            "lever_angle_deg": float(self.reading.angle_deg),
            "criterion": f"lever speed < {REST_SPEED_DEG_S:g} deg/s for {REST_HOLD_S * 1e3:g} ms (at most {REST_TIMEOUT_S:g} s)",
            "recorded_ticks": self.stop_rows,
        }

    def run(self) -> RunResult:
        """Run the scenario; whatever happens, end in the safe state and write every file."""
        try:
            return self._run()
        except BaseException:
            self._release(discard=True)  # refused before anything was recorded: the empty files this run made go
            raise

    def _run(self) -> RunResult:
        stop = self.stop
        t_start = time.perf_counter()
        with stop_on_signals(stop):
            with realtime(self.rt_options) as rt_report:  # refused with require: UserError, nothing armed yet
                rows, frames_per_row = self.n + 1, 2 + 2 / self._heartbeat_ticks
                tail, total = reserve_sizes(rows, len(COLUMNS), frames_per_row)
                reserve = Reserve(
                    self.log_path.with_name(f".{self.log_path.name}.reserve"),
                    tail,
                    total,
                    lambda: stop.request("disk_full", f"{self.log_path.parent}: the disk is full"),
                )
                if self.log_path.suffix.lower() == ".mf4":
                    from .mdf_log import mf4_support

                    mf4_support()
                try:
                    log = Recorder(self.log_path, reserve)
                except OSError as exc:
                    reserve.discard()
                    raise UserError(f"{self.log_path}: cannot write the CAN log ({exc.strerror})") from None
                watch = Watch(self.wd, self.lockstep, self.Ts, self.rt.limits)
                reason, detail, last_i, k = self._ticks(log, watch)
                stopping: dict[str, Any] | None = None
                if self._publish_rows is not None:  # the monitor shows the stop at once, not after the settling
                    info = {
                        "phase": "stopping",
                        "reason": reason,
                        "detail": detail,
                        "exit_code": EXIT_CODES.get(reason, EXIT_CODES["error"]),
                    }
                    stopping = {"state": f"stopping: {reason}", "watch": watch, "extra": info}
                    self._publish(k, stopping["state"], watch, extra=info)
                safe = self._safe_stop(last_i, reason, log, stopping)
            elapsed = time.perf_counter() - t_start
            log_error = log.close()
            reserve.discard()
            summary = self._summary(reason, detail, k, elapsed, watch)
            summary.update(
                safe_stop=safe,
                realtime=rt_report.as_dict(),
                later_stop_requests=list(stop.later),
                log={"timestamps_raised": log.clamped, "error": log_error},
            )
            code = EXIT_CODES.get(reason, EXIT_CODES["error"])
            if not safe["ok"] and code == 0:
                code = EXIT_CODES["safe_stop_failed"]  # never report success
            summary["exit_code"] = code
            if self.telemetry is not None:  # the outcome, once
                outcome = (
                    "safe: completed"
                    if reason == "completed" and safe["ok"]
                    else f"stopped: {reason}; " + ("safe stop done, REmSA off" if safe["ok"] else "SAFE STOP FAILED")
                )
                info = {"phase": "done", "reason": reason, "detail": detail, "exit_code": code, "safe_stop": safe}
                a = self.stop_rows - self.stop_rows % TELEMETRY_EVERY
                self._publish(k, outcome, watch, self.stop_rec[a : self.stop_rows], info)
            summary["drive"] = self.drive.report()
            summary.update(self.events_extra)
            if self.n_preview:  # a lost preview is an event: from that tick on the step is causal (MF)
                lost = self.preview_lost_tick is not None and k > self.preview_lost_tick
                summary["preview"] = {
                    "n_preview": self.n_preview,
                    "lost": lost,
                    "lost_at_tick": self.preview_lost_tick if lost else None,
                    "lost_at_s": self.preview_lost_tick * self.Ts if lost and self.preview_lost_tick is not None else None,
                    "fallback": "causal compensation for the rest of the run" if lost else None,
                }
            df = pd.DataFrame(self.rec[: self.row], columns=COLUMNS)
            mdf_errors = []
            if self.log_path.suffix.lower() == ".mf4" and log_error is None:  # MDF4: the decoded signals beside the frames
                from .mdf_log import add_signals

                mdf_errors = add_signals(self.log_path, df, {"reason": reason, "ticks": k, "Ts_s": self.Ts})
                summary["log"]["mdf_signals"] = mdf_errors[0] if mdf_errors else "added"
            errors = mdf_errors + write_table(self.table_path, df)
            # a stop that arrives after the last tick (the ramp, the files) still counts: it is recorded and it
            # sets the exit code; the events file is written again if one arrives while it is written
            while True:
                seen = (stop.reason, len(stop.later))
                if reason == "completed" and stop.reason is not None:
                    reason, code = stop.reason, EXIT_CODES.get(stop.reason, EXIT_CODES["error"])
                    summary.update(
                        reason=reason,
                        detail=f"{stop.detail} after the last tick (the run itself completed; its files are complete)",
                        exit_code=code,
                        completed=True,
                    )
                summary["later_stop_requests"] = list(stop.later)
                summary["write_errors"] = errors + write_events(self.events_path, summary)
                if (stop.reason, len(stop.later)) == seen:
                    break
            self._release()
        files = {"can_log": str(self.log_path), "table": str(self.table_path), "events": str(self.events_path)}
        return RunResult(reason, code, k, summary, files)

    # --- reporting ----------------------------------------------------------------------------
    def _publish(self, k: int, state: str, watch: Watch, rows=None, extra: dict | None = None) -> None:
        """One telemetry snapshot (named SI fields, see the class docstring); a failing publish ends the telemetry.
        ``rows`` (default: the ticks since the last snapshot) and ``extra`` go to ``publish_rows`` only."""
        if self.telemetry is None:
            return
        if rows is None:
            rows = self.rec[self._pub_row : self.row]
            self._pub_row = self.row
        r = rows[-1] if len(rows) else self.rec[max(self.row - 1, 0)]
        lim = self.rt.limits
        snap = {
            "time_s": k * self.Ts,
            "tick": k,
            "theta_ref_deg": float(r[COL.theta_ref_deg]),
            "theta_meas_deg": float(r[COL.theta_meas_deg]),
            "i_cmd_A": float(r[COL.i_cmd_A]),
            "i_in_A": float(r[COL.i_in_A]),
            "i_limit_A": float(lim[LIMIT.current_fault_A]),
            "p_a_bar": float(r[COL.p_a_bar]),
            "p_b_bar": float(r[COL.p_b_bar]),
            "p_min_bar": lim[LIMIT.pressure_min_Pa] / 1e5,
            "p_max_bar": lim[LIMIT.pressure_max_Pa] / 1e5,
            "watchdog_state": state,
            "fit_ratio_pct": self._fit.update(self.rec, self.row),
            "missed_ticks": int(watch.missed),
        }
        try:
            if self._publish_rows is not None:
                self._publish_rows(snap, rows, extra or {})
            elif extra is None or extra.get("phase") == "done":  # a plain sink: the ticks and the outcome
                self.telemetry.publish(snap)
        except Exception:  # noqa: BLE001 - the monitor is a view; the run goes on without it
            self.telemetry = None

    def _summary(self, reason: str, detail: str, ticks: int, elapsed: float, watch: Watch) -> dict:
        r = self.rec[: self.row]
        out: dict[str, Any] = {
            "reason": reason,
            "detail": detail,
            "ticks": ticks,
            "duration_s": ticks * self.Ts,
            "elapsed_s": elapsed,
            "clock": self.clock,
            "scenario": asdict(self.sc),
            "warnings": [],
        }
        if self.row > 10:
            gd_ref = r[:, COL.theta_d_deg]
            if self.sc.compensation == "inverse" and self.gd_model is not None:  # theta_d is pre-distorted there
                from ..sim.simulate import gd_filtered_reference

                gd_ref = np.degrees(gd_filtered_reference(self.gd_model, np.radians(r[:, COL.theta_ref_deg])))
            out.update(
                fit_ratio_pct=metrics.fit_ratio_pct(r[:, COL.theta_ref_deg], r[:, COL.theta_meas_deg]),
                fit_ratio_gd_pct=metrics.fit_ratio_pct(gd_ref, r[:, COL.theta_meas_deg]),
                **metrics.current_figures(r[:, COL.i_in_A], r[:, COL.i_cmd_A], self.params.bench.i_sat),
                peak_lever_angle_deg=float(np.max(np.abs(r[:, [COL.theta_ref_deg, COL.theta_meas_deg]]))),
            )
            out["warnings"] = metrics.result_warnings(out, i_sat_A=self.params.bench.i_sat)
            w = r[:, COL.work_us]
            out["timing"] = {
                "work_us_median": float(np.median(w)),
                "work_us_p99": float(np.percentile(w, 99)),
                "work_us_max": float(np.max(w)),
                "rt_factor": ticks * self.Ts / elapsed if elapsed else None,
            }
            if not self.lockstep:
                lat = latency_report(r[:, COL.latency_us], self.Ts * 1e6)
                out["timing"].update(
                    tick_us_mean=elapsed / max(ticks, 1) * 1e6,
                    deadline_misses=lat["misses"],
                    late_start_us_p99=float(np.percentile(r[:, COL.late_us], 99)),
                    latency_us_p99=lat["p99_us"],
                    latency=lat,
                )
        out["last_ticks"] = [dict(zip(COLUMNS, map(float, row))) for row in r[-10:]]
        return out


def open_bus(interface: str | None, channel: str | None, bitrate: int | None, arm: bool) -> can.BusABC:
    """A python-can bus from the usual configuration; a real interface needs ``arm``."""
    resolved = bus_config(interface, channel, bitrate, arm)
    iface = resolved["interface"]
    try:
        return can.Bus(**resolved)
    except Exception as exc:  # noqa: BLE001 - interfaces raise all sorts; each is one line for the user
        raise UserError(
            f"interface {iface} channel {resolved.get('channel')}: cannot open the bus ({exc})", "interface", "channel"
        ) from None


#: the refusal when no bus is given and python-can has none configured
NO_BUS = "no CAN bus configured: pass interface = virtual for the digital twin, or configure python-can"


def bus_config(interface, channel, bitrate, arm) -> dict:
    """The resolved python-can configuration; refuses a real interface without ``arm`` (opens nothing)."""
    cfg = {}
    if interface:
        cfg["interface"] = interface
    if channel:
        cfg["channel"] = channel
    if bitrate is not None and not 0 <= bitrate <= MAX_BITRATE:
        raise UserError(f"bitrate {bitrate}: must be 0 (the interface's default) to {MAX_BITRATE:g} bit/s", "bitrate")
    if bitrate:
        cfg["bitrate"] = bitrate
    try:
        resolved = can.util.load_config(config=cfg)
    except can.CanInterfaceNotImplementedError:
        if not interface:  # none given and none in python-can's configuration
            raise UserError(NO_BUS, "interface") from None
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise UserError(f"interface {interface!r}: python-can knows no such bus (it knows {known})", "interface") from None
    except (can.CanError, ValueError) as exc:  # a broken python-can configuration
        raise UserError(f"python-can configuration: {exc}") from None
    iface = resolved.get("interface")
    if iface is None:
        raise UserError(NO_BUS, "interface")
    if iface != "virtual" and not arm:
        raise UserError(f"interface {iface}: refusing to command current on a real bus without arm = True", "interface", "arm")
    return resolved


def shutdown_quietly(bus: can.BusABC, bound_s: float = 2.0) -> None:
    """Shut a bus down without letting a lost interface hang or raise (a daemon thread, bounded)."""
    import threading

    def close():
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 - the interface is gone; python-can would retry from __del__ and print
            bus._is_shutdown = True  # a traceback at exit: mark it shut down

    th = threading.Thread(target=close, name="remsa-bus-shutdown", daemon=True)
    th.start()
    th.join(bound_s)
