"""The digital twin as a CAN node: it answers on the bus as the rig would.

It receives DRIVE_CMD (current), REMSA_CMD (damping) and ESTOP frames and sends SENSOR frames
(lever angle, load-cell force, line pressures multiplexed A/B, counter, checksum). ``lockstep``
steps the plant once per drive command (tests, twins slower than real time); ``wall`` steps at
4 kHz on its own clock with the latest command. Fault injection (for the watchdog's tests):
stop sending, freeze the counter, or corrupt the checksum after a given time, or (in-process)
hold the loop's thread once.

Node-side protection (served in its own thread: ``run``/``start``): when DRIVE_CMD frames stop for
``drive_timeout_s`` (``safety.DRIVE_CMD_TIMEOUT_MS`` on the wall clock; in lockstep, where time is the
commands' own, ``safety.LOCKSTEP_DRIVE_CMD_TIMEOUT_MS``, the loop's own wait) while a current other than 0 is applied, the
node sets its current to 0 by itself and sends its own STATUS (state fault, fault bus_lost), as
docs/real-bench.md requires of the real drive: a killed loop or a lost gateway leaves no current on.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from .. import twin as twin_model
from ..can_frames import FAULTS, STATES, codecs
from ..models.control import DEG_PER_RAD
from ..params import Params
from ..sim.compiled import NativeFunction
from .safety import DRIVE_CMD_TIMEOUT_MS, LOCKSTEP_DRIVE_CMD_TIMEOUT_MS

NOISE_BLOCK = 65536  # steps of sensor noise drawn at once
U, S = twin_model.U, twin_model.S  # twin.plant_step's input u and output sensors, by name


@dataclass
class TwinFaults:
    drop_after_s: float | None = None
    freeze_counter_after_s: float | None = None
    corrupt_checksum_after_s: float | None = None
    stall_at_s: float | None = None  # the in-process twin holds the loop's thread once, for stall_s
    stall_s: float = 0.0


class TwinNode:
    def __init__(
        self,
        bus: can.BusABC,
        truth: Params,
        seed: int = 0,
        clock: str = "lockstep",
        faults: TwinFaults | None = None,
        max_steps: int = 10_000_000,
        drive_timeout_s: float | None = None,
    ):
        self.bus, self.clock, self.faults = bus, clock, faults or TwinFaults()
        self.error: str | None = None  # why serving ended early
        self.bus_lost = False
        eff = twin_model.effective_params(truth)
        self.Ts = eff.controller.Ts
        self.nf = NativeFunction.of(twin_model.plant_step(twin_model.variants(eff)))  # the truth's structural variants
        self.x, self.u, self.cem, self.theta, self.tv = self.nf.inputs
        self.xn, self.sens = self.nf.outputs
        for i, v in enumerate(eff.vector()):
            self.theta[i] = v
        for i, v in enumerate(twin_model.twin_vector(eff)):
            self.tv[i] = v
        # the sensor noise: the seed's standard-normal stream in step order, drawn in blocks (the
        # offline sweep, twin.sweep_noise, draws the same stream at once: same numbers)
        self.rng = np.random.default_rng(seed)
        self.noise = self.rng.standard_normal((NOISE_BLOCK, 4))
        self._noise_block = 0
        self.codec = codecs()
        self.k = 0
        self.current = 0.0
        self.estopped = False
        self.cem_enable = False
        self.enabled_now = False
        self.stop_event = threading.Event()
        self.thread: threading.Thread | None = None
        self.max_steps = max_steps
        self.drive_checksum_errors = 0
        # the node's command time-out: DRIVE_CMD_TIMEOUT_MS on its own clock, the lockstep loop's wait in lockstep
        default_ms = LOCKSTEP_DRIVE_CMD_TIMEOUT_MS if clock == "lockstep" else DRIVE_CMD_TIMEOUT_MS
        self.drive_timeout_s = default_ms * 1e-3 if drive_timeout_s is None else drive_timeout_s
        self.last_cmd_t = 0.0  # perf_counter of the last DRIVE_CMD
        self.timeouts: list[dict] = []  # each command time-out: the current dropped, after how long
        self.on_timeout: Callable[[dict], None] | None = None  # called with each time-out's record (serve_twin logs it)

    # --- the plant ------------------------------------------------------------------------
    def _inputs(self, current: float) -> None:
        block, row = divmod(self.k, NOISE_BLOCK)
        if block != self._noise_block:  # every 16 s: the next block of the same stream
            self.noise = self.rng.standard_normal((NOISE_BLOCK, 4))
            self._noise_block = block
        nz = self.noise[row]
        u = self.u
        u[U.i_cmd_A] = current
        u[U.noise_angle], u[U.noise_force], u[U.noise_p_a], u[U.noise_p_b] = nz.tolist()

    def _step(self, current: float) -> None:
        self._inputs(0.0 if self.estopped else current)
        self.nf.call()
        for i in range(len(self.x)):
            self.x[i] = self.xn[i]
        self.k += 1
        f = self.faults
        if f.stall_at_s is not None and self.k == int(round(f.stall_at_s / self.Ts)):
            time.sleep(f.stall_s)

    def _sensor_frame(self) -> can.Message:
        # sensors of the current state: call the function for its outputs without advancing
        self._inputs(self.current)
        self.nf.call()
        sens = self.sens
        th, F, pa, pb = sens[S.theta_m_rad], sens[S.force_N], sens[S.p_a_Pa], sens[S.p_b_Pa]
        t = self.k * self.Ts
        f = self.faults
        counter = self.k % 16
        if f.freeze_counter_after_s is not None and t >= f.freeze_counter_after_s:
            counter = int(f.freeze_counter_after_s / self.Ts) % 16
        sel = twin_model.pressure_in_frame(self.k)
        vals = {
            "SNS_LeverAngle": th * DEG_PER_RAD,
            "SNS_Force": F,
            "SNS_Counter": counter,
            "SNS_PressureSel": sel,
            ("SNS_PressureB" if sel else "SNS_PressureA"): (pb if sel else pa) / 1e5,
        }
        c = self.codec["SENSOR"]
        data = bytearray(c.encode(vals))
        if f.corrupt_checksum_after_s is not None and t >= f.corrupt_checksum_after_s:
            data[4] ^= 0x0F
        return can.Message(arbitration_id=c.frame_id, data=bytes(data), is_extended_id=False)

    def _send_sensor(self) -> None:
        f = self.faults
        if f.drop_after_s is not None and self.k * self.Ts >= f.drop_after_s:
            return
        try:
            self.bus.send(self._sensor_frame())
        except can.CanError:
            pass

    def _handle(self, msg: can.Message) -> bool:
        """Process one received frame; True when it was a drive command."""
        fid = msg.arbitration_id
        if fid == self.codec["DRIVE_CMD"].frame_id:
            c = self.codec["DRIVE_CMD"]
            if c.checksum_ok(msg.data):
                self.current = c.decode(msg.data)["DRV_Current"]
                self.last_cmd_t = time.perf_counter()
            else:
                self.drive_checksum_errors += 1  # a real drive ignores a corrupt command
            return True
        if fid == self.codec["REMSA_CMD"].frame_id:
            d = self.codec["REMSA_CMD"].decode(msg.data)
            self.cem[0] = d["REM_Damping"] if d["REM_Enable"] else 0.0
            self.enabled_now = bool(d["REM_Enable"]) and not self.cem_enable  # a test starts
            self.cem_enable = bool(d["REM_Enable"])
        elif fid == self.codec["ESTOP"].frame_id:
            self.estopped = True
        return False

    def _check_command_timeout(self) -> None:
        """The node's own protection: no DRIVE_CMD for drive_timeout_s with a current applied -> 0 A, own STATUS."""
        if self.current == 0.0 or self.last_cmd_t == 0.0:
            return
        silent = time.perf_counter() - self.last_cmd_t
        if silent < self.drive_timeout_s:
            return
        rec = {"current_A": self.current, "silent_ms": silent * 1e3, "step": self.k}
        self.current = 0.0
        self.timeouts.append(rec)
        c = self.codec["STATUS"]
        data = c.encode({"ST_State": STATES["fault"], "ST_Fault": FAULTS["bus_lost"], "ST_Counter": len(self.timeouts) % 256})
        try:
            self.bus.send(can.Message(arbitration_id=c.frame_id, data=data, is_extended_id=False))
        except can.CanError:
            pass
        if self.on_timeout is not None:
            self.on_timeout(rec)

    # --- running ----------------------------------------------------------------------------
    def run(self) -> None:
        """Serve until stop() (or max_steps); a lost bus ends it with ``self.error`` set, never a traceback."""
        try:
            self._serve()
        except Exception as exc:  # noqa: BLE001 - reported by the caller in one line (serve_twin)
            self.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            # python-can's own errors, the OS's, and python-can-remote's closed websocket
            self.bus_lost = isinstance(exc, (can.CanError, OSError)) or type(exc).__name__ == "WebsocketClosed"

    def _serve(self) -> None:
        if self.clock != "lockstep":
            self._send_sensor()
        next_t = time.perf_counter()
        while not self.stop_event.is_set() and self.k < self.max_steps:
            if self.clock == "lockstep":
                wait = 0.2
                if self.current != 0.0:  # wake up in time for the command time-out
                    wait = max(0.0, min(wait, self.last_cmd_t + self.drive_timeout_s - time.perf_counter()))
                msg = self.bus.recv(timeout=wait)
                if msg is None:
                    self._check_command_timeout()
                    continue
                self._on_frame(msg)
            else:
                msg = self.bus.recv(timeout=0)
                while msg is not None:
                    self._handle(msg)
                    msg = self.bus.recv(timeout=0)
                next_t += self.Ts
                while True:
                    dt = next_t - time.perf_counter()
                    if dt <= 0:
                        break
                    time.sleep(dt - 3e-4 if dt > 4e-4 else 0)  # sleep(0) yields the GIL
                self._check_command_timeout()
                self._step(self.current)
                self._send_sensor()

    def service(self) -> None:
        """Answer every frame waiting on the bus, in the caller's thread (lockstep semantics).

        The rig loop calls it right after each frame it sends, so an in-process twin needs no
        thread of its own: no GIL hand-over between loop and twin inside a 250 us tick.
        """
        msg = self.bus.recv(timeout=0)
        while msg is not None:
            self._on_frame(msg)
            msg = self.bus.recv(timeout=0)

    def _on_frame(self, msg: can.Message) -> None:
        """Lockstep: a drive command steps the plant once and answers with the sensors of the new state;
        a test that starts (REmSA enabled) is answered with the sensors of the state at rest."""
        if self._handle(msg):
            self._step(self.current)
            self._send_sensor()
        elif self.enabled_now:
            self.enabled_now = False
            self._send_sensor()  # a test starts: the loop waits for the frame of this state

    def start(self) -> TwinNode:
        self.thread = threading.Thread(target=self.run, name="remsa-twin", daemon=True)
        self.thread.start()
        return self

    def stop(self) -> None:
        self.stop_event.set()
        if self.thread is not None:
            self.thread.join(timeout=2)
