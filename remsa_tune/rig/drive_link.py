"""How the rig loop commands the drive: the seam between the loop and its transport.

A drive link has four methods, called by :class:`~remsa_tune.rig.loop.RigLoop` from its own thread:
``start(log, receive)`` once before the test (bring the drive to the state that follows a current
command), ``send_current(current_A, log)`` every tick and every step of the safe stop's ramp,
``stop(reason, log)`` once at the end of the safe stop (the current is 0 by then), and
``on_frame(msg)`` for every received frame the loop does not know (True: it was the drive's).

* :class:`NativeDrive`: the tool's own DRIVE_CMD frame (data/remsa_rig.dbc).
* :class:`CanopenDrive`: a CiA 402 drive over CANopen with the ``canopen`` library: NMT start and
  stop, the 402 state machine (fault reset, shutdown, switch on, enable operation; disable
  operation or quick stop at the end), an RPDO with the controlword, the mode and the current
  target, then SYNC, every tick; the drive's TPDOs (statusword, actual current) and EMCYs read
  back. The PDO mapping is read from the drive's EDS file; the drive's own reaction to a lost
  master (0x6007 on a consumer-heartbeat time-out, 0x1016) is watched by the master's heartbeat,
  sent on the wall clock.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import can

from ..errors import UserError
from .safety import Fault

# --- CiA 402 ------------------------------------------------------------------------------------
#: controlword commands (CiA 402 / IEC 61800-7-201)
CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_FAULT_RESET = 0x00, 0x02, 0x06, 0x07, 0x0F, 0x80
CW_DISABLE_OPERATION = CW_SWITCH_ON
#: the 402 states, each with the (mask, value) of the statusword that means it
STATES_402 = {
    "NOT READY TO SWITCH ON": (0x4F, 0x00),
    "SWITCH ON DISABLED": (0x4F, 0x40),
    "READY TO SWITCH ON": (0x6F, 0x21),
    "SWITCHED ON": (0x6F, 0x23),
    "OPERATION ENABLED": (0x6F, 0x27),
    "QUICK STOP ACTIVE": (0x6F, 0x07),
    "FAULT REACTION ACTIVE": (0x4F, 0x0F),
    "FAULT": (0x4F, 0x08),
}
#: the controlword that moves the drive one step towards operation enabled, from each state
TOWARDS_ENABLED = {
    "FAULT": CW_FAULT_RESET,
    "SWITCH ON DISABLED": CW_SHUTDOWN,
    "READY TO SWITCH ON": CW_SWITCH_ON,
    "SWITCHED ON": CW_ENABLE_OPERATION,
    "QUICK STOP ACTIVE": CW_DISABLE_VOLTAGE,
}
#: modes of operation (0x6060): cyclic synchronous torque (CiA 402) and this drive's cyclic synchronous current
MODE_CST, MODE_CURRENT = 10, -1
#: the objects the link uses
TARGET_CURRENT, TARGET_TORQUE, CURRENT_ACTUAL, STATUSWORD, CONTROLWORD, MODES = 0x2071, 0x6071, 0x6078, 0x6041, 0x6040, 0x6060
NMT_START, NMT_STOP = 0x01, 0x02
MASTER_NODE_ID = 0x7F
HEARTBEAT_OPERATIONAL = 0x05


def state_402(statusword: int) -> str:
    """The CiA 402 state a statusword means."""
    for name, (mask, value) in STATES_402.items():
        if statusword & mask == value:
            return name
    return "NOT READY TO SWITCH ON"


def load_eds(eds: str | Path, node_id: int):
    """The drive's object dictionary from its EDS file (a missing or broken file: UserError naming ``eds``)."""
    import canopen

    path = Path(eds)
    if not path.is_file():
        raise UserError(f"EDS file {path}: no such file")
    try:
        return canopen.import_od(str(path), node_id)
    except Exception as exc:  # noqa: BLE001 - the parser raises all sorts on a broken file
        why = " ".join(str(exc).split())  # configparser's messages span lines (and quote the bad line): one line
        raise UserError(f"EDS file {path}: not a readable EDS file ({type(exc).__name__}: {why[:200]})") from None


def pdo_maps(pdo) -> list[Any]:
    """The PDO maps of a node's RPDO or TPDO (canopen's ``PdoBase.map``), in order."""
    return list((pdo.map or {}).values())


def od_default(od, index: int, sub: int | None = None) -> Any:
    """An object's default value in the EDS (KeyError: not there)."""
    obj: Any = od[index] if sub is None else od[index][sub]
    return obj.default


def heartbeat_timeout_s(od) -> float | None:
    """The drive's consumer-heartbeat time-out for the master (0x1016), in s (None: not monitored)."""
    try:
        n = int(od_default(od, 0x1016, 0))
        for sub in range(1, n + 1):
            v = int(od_default(od, 0x1016, sub))
            if (v >> 16) & 0x7F == MASTER_NODE_ID and v & 0xFFFF:
                return (v & 0xFFFF) / 1e3
    except (KeyError, TypeError, ValueError):
        pass
    return None


class NativeDrive:
    """The tool's own DRIVE_CMD frame (its counter and checksum), sent by the loop."""

    name = "native"

    def __init__(self, loop):
        self.loop = loop

    def start(self, log, receive) -> None:
        pass

    def send_current(self, current_A: float, log) -> None:
        self.loop._send("DRIVE_CMD", log, current_A)

    def stop(self, reason: str, log) -> None:
        pass

    def on_frame(self, msg: can.Message) -> bool:
        return False

    def report(self) -> dict:
        return {"transport": "native"}


class _LoopBus:
    """What the canopen Network sends through: the loop's own send (logged, the in-process peer served)."""

    def __init__(self, put):
        self.put, self.log = put, None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.put(msg, self.log)


class CanopenDrive:
    """A CiA 402 drive on ``node_id`` over CANopen, its PDOs read from ``eds`` (see the module docstring).

    ``put(msg, log)``: the loop's send of one frame. ``heartbeat_s``: the master's heartbeat period
    (wall clock; the drive's time-out in 0x1016 must be longer). ``cycle_s``: the loop's tick, which the
    drive's communication cycle period (0x1006) must equal when it gives one."""

    name = "canopen"

    def __init__(self, put, eds: str | Path, node_id: int = 1, heartbeat_s: float = 0.02, cycle_s: float | None = None):
        import canopen

        self.eds, self.node_id, self.heartbeat_s = Path(eds), node_id, heartbeat_s
        od = load_eds(eds, node_id)
        self.network = canopen.Network()
        self.bus = _LoopBus(put)
        self.network.bus = self.bus  # type: ignore[assignment] # no notifier: the loop feeds the frames it receives (on_frame)
        self.node = canopen.RemoteNode(node_id, od)
        self.network.add_node(self.node)
        self.node.rpdo.read(from_od=True)
        self.node.tpdo.read(from_od=True)
        self.timeout_s = heartbeat_timeout_s(od)
        period_us = self._default(0x1006, 1.0)
        if cycle_s is not None and period_us and abs(period_us - cycle_s * 1e6) > 0.5:
            raise UserError(
                f"EDS file {self.eds}: communication cycle period 0x1006 = {period_us:g} us, but the loop ticks every {cycle_s * 1e6:g} us"
            )
        if self.timeout_s is not None and self.timeout_s <= 2 * heartbeat_s:
            raise UserError(
                f"EDS file {self.eds}: the drive's heartbeat time-out {self.timeout_s * 1e3:g} ms (0x1016) must exceed twice "
                f"the master's heartbeat period {heartbeat_s * 1e3:g} ms",
            )
        # the RPDO carrying the current (or torque) target, and the controlword and mode beside it
        self.rpdo: Any = None
        self.target: Any = None
        self.controlword: Any = None
        self.mode: Any = None
        for m in pdo_maps(self.node.rpdo):
            if not m.enabled:
                continue
            by_index = {v.index: v for v in m.map}
            target = by_index.get(TARGET_CURRENT) or by_index.get(TARGET_TORQUE)
            if target is not None:
                self.rpdo, self.target = m, target
                self.controlword, self.mode = by_index.get(CONTROLWORD), by_index.get(MODES)
                break
        if self.rpdo is None or self.controlword is None:
            raise UserError(
                f"EDS file {self.eds}: no enabled RPDO maps the controlword 0x6040 with the target current 0x2071 or target torque 0x6071",
            )
        if self.rpdo.trans_type is None or self.rpdo.trans_type > 240:
            raise UserError(f"EDS file {self.eds}: the target's RPDO 0x{self.rpdo.cob_id:X} is not synchronous (0x1400 sub 2)")
        self.torque = self.target.index == TARGET_TORQUE
        self.rated_A = self._default(0x6075, 1e-3)  # mA -> A
        if self.torque and not self.rated_A:
            raise UserError(f"EDS file {self.eds}: a torque target needs the motor rated current 0x6075")
        self.statusword: int | None = None
        self.current_actual_A: float | None = None
        self.emcy: list[tuple[int, float]] = []
        self.transitions: list[str] = []  # every 402 state the drive reported, in order
        self._tpdo_ids = set()
        for m in pdo_maps(self.node.tpdo):
            if m.enabled and any(v.index == STATUSWORD for v in m.map):
                m.add_callback(self._on_tpdo)
                self._tpdo_ids.add(m.cob_id)
        if not self._tpdo_ids:
            raise UserError(f"EDS file {self.eds}: no enabled TPDO maps the statusword 0x6041")
        self._heartbeat = can.Message(arbitration_id=0x700 + MASTER_NODE_ID, data=bytes([HEARTBEAT_OPERATIONAL]), is_extended_id=False)
        self._t_heartbeat = -1e9
        self._cw = CW_DISABLE_VOLTAGE
        self.enabled = False

    def _default(self, index: int, scale: float) -> float | None:
        try:
            return int(od_default(self.node.object_dictionary, index)) * scale
        except (KeyError, TypeError, ValueError):
            return None

    # --- frames in ---------------------------------------------------------------------------
    def _on_tpdo(self, m) -> None:
        by_index = {v.index: v for v in m.map}
        sw = int(by_index[STATUSWORD].raw)
        state = state_402(sw)
        if not self.transitions or self.transitions[-1] != state:
            self.transitions.append(state)
        self.statusword = sw
        cur = by_index.get(CURRENT_ACTUAL)
        if cur is not None and self.rated_A:
            self.current_actual_A = int(cur.raw) * self.rated_A / 1e3

    def on_frame(self, msg: can.Message) -> bool:
        fid = msg.arbitration_id
        if fid == 0x80 + self.node_id and len(msg.data) >= 2:  # EMCY from the drive
            code = int.from_bytes(msg.data[:2], "little")
            self.emcy.append((code, msg.timestamp))
            if code and self.enabled:
                raise Fault("error", f"drive node {self.node_id}: EMCY 0x{code:04X} while enabled")
            return True
        if fid in self._tpdo_ids or fid == 0x700 + self.node_id or fid == 0x580 + self.node_id:
            self.network.notify(fid, msg.data, msg.timestamp)
            if self.enabled and self.statusword is not None and state_402(self.statusword) != "OPERATION ENABLED":
                raise Fault("error", f"drive node {self.node_id}: left operation enabled ({state_402(self.statusword)})")
            return True
        return False

    # --- frames out --------------------------------------------------------------------------
    def _cycle(self, cw: int, current_A: float, log) -> None:
        """One cycle: the master's heartbeat when due (wall clock), the RPDO, then SYNC (the drive applies the
        RPDO at this SYNC and answers with its synchronous TPDOs)."""
        self.bus.log = log
        now = time.perf_counter()
        if now - self._t_heartbeat >= self.heartbeat_s:
            self._t_heartbeat = now
            self.bus.send(can.Message(arbitration_id=self._heartbeat.arbitration_id, data=self._heartbeat.data, is_extended_id=False))
        self._cw = cw
        self.controlword.raw = cw
        if self.mode is not None:
            self.mode.raw = MODE_CST if self.torque else MODE_CURRENT
        if self.torque:
            assert self.rated_A
            self.target.raw = max(-32768, min(32767, round(current_A / self.rated_A * 1e3)))
        else:
            self.target.raw = max(-(2**31), min(2**31 - 1, round(current_A * 1e3)))
        self.rpdo.transmit()
        self.network.sync.transmit()

    def start(self, log, receive) -> None:
        """NMT start, then the 402 state machine to operation enabled (fault reset first if the drive is in
        fault), one controlword per SYNC cycle; ``receive(timeout_s)`` waits for the cycle's answer."""
        self.bus.log = log
        self.network.send_message(0x000, bytes([NMT_START, self.node_id]))
        self._cycle(CW_DISABLE_VOLTAGE, 0.0, log)  # a first statusword
        receive(0.2)
        prev = None
        for _ in range(32):
            state = state_402(self.statusword) if self.statusword is not None else None
            if state == "OPERATION ENABLED":
                self.enabled = True
                return
            if state is None:  # no answer yet (a drive that boots late): NMT start again
                self.network.send_message(0x000, bytes([NMT_START, self.node_id]))
            cw = TOWARDS_ENABLED.get(state, CW_DISABLE_VOLTAGE) if state is not None else CW_DISABLE_VOLTAGE
            if cw == CW_FAULT_RESET and prev == CW_FAULT_RESET:
                cw = CW_DISABLE_VOLTAGE  # the reset acts on a rising edge of bit 7
            prev = cw
            self._cycle(cw, 0.0, log)
            receive(0.2)
        raise Fault(
            "error", f"drive node {self.node_id}: not operation enabled after 32 SYNC cycles (402 state {state or 'unknown: no TPDO'})"
        )

    def send_current(self, current_A: float, log) -> None:
        self._cycle(CW_ENABLE_OPERATION if self.enabled else self._cw, current_A if self.enabled else 0.0, log)

    def stop(self, reason: str, log) -> None:
        """The current is 0: a completed run disables operation and shuts down, any other stop sends quick stop
        then disable voltage; then NMT stop."""
        self.enabled = False
        steps = (CW_DISABLE_OPERATION, CW_SHUTDOWN) if reason == "completed" else (CW_QUICK_STOP, CW_DISABLE_VOLTAGE)
        for cw in steps:
            self._cycle(cw, 0.0, log)
        self.network.send_message(0x000, bytes([NMT_STOP, self.node_id]))

    def report(self) -> dict:
        return {
            "transport": "canopen",
            "eds": str(self.eds),
            "node_id": self.node_id,
            "rpdo_cob_id": self.rpdo.cob_id if self.rpdo is not None else None,
            "target": "torque 0x6071" if self.torque else "current 0x2071",
            "heartbeat_timeout_s": self.timeout_s,
            "states_402": list(self.transitions),
            "emcy": [f"0x{c:04X}" for c, _ in self.emcy],
        }
