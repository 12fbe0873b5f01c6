"""The digital twin's drive as a CiA 402 node on CANopen (canopen's LocalNode with the drive's EDS).

The bench side is the twin of rig.twin_node (the same plant, ``twin.plant_step``, the same SENSOR
frames and REMSA_CMD / ESTOP handling); only the drive speaks CANopen:

* NMT: start (operational) and stop; the producer heartbeat (0x1017) from canopen's NmtSlave.
* The RPDO (0x1400/0x1600: controlword, mode, target current or torque) is applied at the next SYNC
  (0x1005); each SYNC steps the plant one period, then the node sends its synchronous TPDO
  (0x1800/0x1A00: statusword, mode display, actual current and torque) and the SENSOR frame.
* The CiA 402 state machine (switch on disabled, ready to switch on, switched on, operation enabled,
  quick stop active, fault; fault reset on a rising bit 7). Current flows only in operation
  enabled and NMT operational; every state change also goes out on the event TPDO (0x1801/0x1A01).
* A lost master: the consumer heartbeat (0x1016) times out, and the node reacts as its abort
  connection option code (0x6007) says: 1 fault, 2 disable voltage, 3 quick stop; the current is 0
  at once, an EMCY 0x8130 and the event TPDO say so.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import can

from ..errors import UserError
from ..params import Params
from . import drive_link as dl
from .twin_node import TwinFaults, TwinNode

#: statusword of each state (bit 9 remote, bit 4 voltage enabled where the power stage is on)
STATUSWORD = {
    "SWITCH ON DISABLED": 0x0240,
    "READY TO SWITCH ON": 0x0231,
    "SWITCHED ON": 0x0233,
    "OPERATION ENABLED": 0x0237,
    "QUICK STOP ACTIVE": 0x0217,
    "FAULT": 0x0208,
}
EMCY_HEARTBEAT = 0x8130  # life guard error or heartbeat error
ERROR_REGISTER_COMMUNICATION = 0x11  # generic + communication


def next_state(state: str, cw: int, prev_cw: int) -> str:
    """The 402 state after controlword ``cw`` (the previous one ``prev_cw``, for the fault reset's edge)."""
    if state == "FAULT":
        return "SWITCH ON DISABLED" if cw & 0x80 and not prev_cw & 0x80 else "FAULT"
    if not cw & 0x02:  # disable voltage
        return "SWITCH ON DISABLED"
    if not cw & 0x04:  # quick stop (active low)
        return "QUICK STOP ACTIVE" if state == "OPERATION ENABLED" else "SWITCH ON DISABLED"
    if state == "QUICK STOP ACTIVE":
        return state
    if cw & 0x07 == 0x06:  # shutdown
        return "READY TO SWITCH ON" if state in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED", "READY TO SWITCH ON") else state
    if cw & 0x0F == 0x07:  # switch on / disable operation
        return "SWITCHED ON" if state in ("READY TO SWITCH ON", "OPERATION ENABLED", "SWITCHED ON") else state
    if cw & 0x0F == 0x0F:  # enable operation
        return {"SWITCHED ON": "OPERATION ENABLED", "READY TO SWITCH ON": "SWITCHED ON"}.get(state, state)
    return state


class CanopenTwinNode(TwinNode):
    """The twin with its drive on CANopen: node ``node_id`` of ``eds``. ``start_in_fault``: the drive powers up
    in FAULT (the master must reset it). Lockstep only: a SYNC is one period of the plant."""

    def __init__(
        self,
        bus: can.BusABC,
        truth: Params,
        eds: str | Path,
        node_id: int = 1,
        seed: int = 0,
        faults: TwinFaults | None = None,
        start_in_fault: bool = False,
        max_steps: int = 10_000_000,
    ):
        import canopen

        super().__init__(bus, truth, seed=seed, clock="lockstep", faults=faults, max_steps=max_steps)
        od = dl.load_eds(eds, node_id)
        self.node_id = node_id
        self.network = canopen.Network()
        self.network.bus = bus  # no notifier: frames are fed by _handle (this node's thread or the loop's)
        self.local = canopen.LocalNode(node_id, od)
        self.network.add_node(self.local)
        self.local.rpdo.read(from_od=True)
        self.local.tpdo.read(from_od=True)
        self.sync_id = int(dl.od_default(od, 0x1005)) & 0x7FF if 0x1005 in od else 0x80
        self.timeout_s = dl.heartbeat_timeout_s(od)
        self.abort_option = int(dl.od_default(od, 0x6007)) if 0x6007 in od else 1
        self.rated_A = int(dl.od_default(od, 0x6075)) * 1e-3 if 0x6075 in od else None
        self.rpdo: Any = next((m for m in dl.pdo_maps(self.local.rpdo) if m.enabled), None)
        self.tpdo_sync = [m for m in dl.pdo_maps(self.local.tpdo) if m.enabled and m.trans_type is not None and m.trans_type <= 240]
        self.tpdo_event = [m for m in dl.pdo_maps(self.local.tpdo) if m.enabled and m.trans_type is not None and m.trans_type >= 254]
        if self.rpdo is None:
            raise UserError(f"EDS file {eds}: no enabled RPDO")
        self._rx = {v.index: v for v in self.rpdo.map}
        self._rx_pending: bytes | None = None  # the RPDO received since the last SYNC
        self.rpdo_id = self.rpdo.cob_id
        self.state = "FAULT" if start_in_fault else "SWITCH ON DISABLED"
        self.error_code = 0x1000 if start_in_fault else 0
        self.cw = self.prev_cw = 0
        self.target_A = 0.0
        self.mode = 0
        self.t_master: float | None = None  # when the master's last heartbeat came (monotonic)
        self.lost_master_at: float | None = None
        self.states_seen = [self.state]
        # boot: to pre-operational. canopen's NmtSlave would produce the heartbeat (0x1017) with the bus's
        # send_periodic, which python-can-remote lacks: the node sends it itself (heartbeat())
        canopen.nmt.NmtBase.send_command(self.local.nmt, 0x80)
        self.heartbeat_s = int(dl.od_default(od, 0x1017)) * 1e-3 if 0x1017 in od else 0.0
        self._t_heartbeat = -1e9
        self._nmt_code = {name: code for code, name in canopen.nmt.NMT_STATES.items()}
        self._send_bootup()
        self.current = 0.0
        self._synced = False  # a SYNC came: the next SENSOR frame follows the synchronous TPDOs

    # --- CANopen -----------------------------------------------------------------------------
    @property
    def nmt_state(self) -> str:
        return self.local.nmt.state

    def _set_state(self, state: str) -> None:
        if state != self.state:
            self.state = state
            self.states_seen.append(state)
            self._fill_tpdos()
            for m in self.tpdo_event:
                self._transmit(m)

    def _flowing(self) -> bool:
        return self.state == "OPERATION ENABLED" and self.nmt_state == "OPERATIONAL"

    def _fill_tpdos(self) -> None:
        sw = STATUSWORD[self.state]
        cur = self.current if self._flowing() else 0.0
        permille = 0 if not self.rated_A else max(-32768, min(32767, round(cur / self.rated_A * 1e3)))
        values = {dl.STATUSWORD: sw, 0x6061: self.mode, dl.CURRENT_ACTUAL: permille, 0x6077: permille, 0x603F: self.error_code, 0x1001: 0}
        for m in self.tpdo_sync + self.tpdo_event:
            for v in m.map:
                if v.index in values:
                    v.raw = values[v.index]

    def _transmit(self, m) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=m.cob_id, data=bytes(m.data), is_extended_id=False))
        except can.CanError:
            pass

    def _apply_rpdo(self) -> None:
        if self._rx_pending is None:
            return
        self.rpdo.on_message(self.rpdo_id, self._rx_pending, 0.0)  # decode into the map's variables
        self._rx_pending = None
        cw = int(self._rx[dl.CONTROLWORD].raw) if dl.CONTROLWORD in self._rx else self.cw
        self.prev_cw, self.cw = self.cw, cw
        if dl.MODES in self._rx:
            self.mode = int(self._rx[dl.MODES].raw)
        if dl.TARGET_CURRENT in self._rx:
            self.target_A = int(self._rx[dl.TARGET_CURRENT].raw) * 1e-3
        elif dl.TARGET_TORQUE in self._rx and self.rated_A:
            self.target_A = int(self._rx[dl.TARGET_TORQUE].raw) * self.rated_A / 1e3
        new = next_state(self.state, cw, self.prev_cw)
        if self.state == "FAULT" and new != "FAULT":
            self.error_code = 0
        self._set_state(new)

    def _lost_master(self) -> None:
        """The consumer heartbeat timed out: 0x6007's reaction, the current 0 at once."""
        self.t_master = None  # monitoring restarts with the master's next heartbeat
        self.lost_master_at = time.monotonic()
        if self.abort_option == 0:
            return
        self.current = self.target_A = 0.0
        try:  # the heartbeat error is reported whatever the reaction (CiA 301: EMCY 0x8130)
            self.local.emcy.send(EMCY_HEARTBEAT, ERROR_REGISTER_COMMUNICATION)
        except can.CanError:
            pass
        if self.abort_option == 1:
            self.error_code = EMCY_HEARTBEAT
            self._set_state("FAULT")
        elif self.abort_option == 3 and self.state == "OPERATION ENABLED":
            self._set_state("QUICK STOP ACTIVE")
            self._set_state("SWITCH ON DISABLED")
        else:
            self._set_state("SWITCH ON DISABLED")

    def _send_bootup(self) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=0x700 + self.node_id, data=b"\x00", is_extended_id=False))
        except can.CanError:
            pass

    def heartbeat(self, now: float) -> None:
        """The producer heartbeat (0x1017): the NMT state every period."""
        if self.heartbeat_s and now - self._t_heartbeat >= self.heartbeat_s:
            self._t_heartbeat = now
            try:
                self.bus.send(
                    can.Message(arbitration_id=0x700 + self.node_id, data=bytes([self._nmt_code[self.nmt_state]]), is_extended_id=False)
                )
            except can.CanError:
                pass

    def watch_master(self, now: float | None = None) -> bool:
        """Send the heartbeat when due, check the consumer heartbeat; True when it timed out now."""
        now = time.monotonic() if now is None else now
        self.heartbeat(now)
        if self.timeout_s is None or self.t_master is None:
            return False
        if now - self.t_master > self.timeout_s:
            self._lost_master()
            return True
        return False

    # --- the twin's frame handling -----------------------------------------------------------
    def _handle(self, msg: can.Message) -> bool:
        """One received frame; True when it was a SYNC that stepped the plant (the caller then sends SENSOR)."""
        fid = msg.arbitration_id
        if fid == self.sync_id and not msg.data:
            if self.nmt_state != "OPERATIONAL":
                return False
            self._apply_rpdo()
            if self.state == "QUICK STOP ACTIVE":  # the quick-stop ramp is the loop's: done at once (0x605A 2)
                self._set_state("SWITCH ON DISABLED")
            self.current = self.target_A if self._flowing() else 0.0
            self._synced = True
            return True
        if fid == self.rpdo_id:
            if self.nmt_state == "OPERATIONAL":
                self._rx_pending = bytes(msg.data)
            return False
        if fid == 0x700 + dl.MASTER_NODE_ID:
            self.t_master = time.monotonic()
            return False
        if fid == 0x000:
            before = self.nmt_state
            self.network.notify(fid, msg.data, msg.timestamp)
            if before == "OPERATIONAL" and self.nmt_state != "OPERATIONAL":
                self.current = self.target_A = 0.0
            return False
        if fid == 0x600 + self.node_id:
            self.network.notify(fid, msg.data, msg.timestamp)  # SDO: canopen's server answers
            return False
        if fid == self.codec["DRIVE_CMD"].frame_id:
            return False  # (0x80 is SYNC here; a DRIVE_CMD carries data and is not for this drive)
        return super()._handle(msg)

    def _send_sensor(self) -> None:
        if self._synced:  # after a SYNC: the synchronous TPDOs first, then the bench's SENSOR frame
            self._synced = False
            self._fill_tpdos()
            for m in self.tpdo_sync:
                self._transmit(m)
        super()._send_sensor()

    def service(self) -> None:
        """In the loop's thread (rig.twin_node.TwinNode.service): the heartbeat when due. The consumer heartbeat
        is not checked here: a node served by the master's own thread cannot outlive it, and a stall of that
        thread under load is not a lost master. The check runs where the node has its own thread (_serve), and
        watch_master(now) can be called with any clock."""
        self.heartbeat(time.monotonic())
        super().service()

    def _serve(self) -> None:
        """Its own thread: lockstep on SYNC; the consumer heartbeat checked whenever no frame is waiting (at least
        every 5 ms of quiet), so that a stall of this process, after which the master's heartbeats wait in
        the queue, is not taken for a lost master."""
        while not self.stop_event.is_set() and self.k < self.max_steps:
            msg = self.bus.recv(timeout=0.005)
            if msg is None:
                self.watch_master()
                continue
            self._on_frame(msg)
