"""The rig's CAN frames: the DBC (data/remsa_rig.dbc, read with cantools), fast per-tick
codecs derived from it, the counter/checksum rules, and bus-load arithmetic.

cantools is the reference for every frame (tests decode the logs with it); the per-tick path
uses :class:`FrameCodec`, which packs and unpacks the same signals with integer bit operations
(start bit, length, sign, scale and offset taken from the DBC), a few microseconds per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cantools

from ..errors import UserError
from ..resources import data_path

STATES = {"idle": 0, "armed": 1, "running": 2, "stopping": 3, "safe": 4, "fault": 5}
FAULTS = {"none": 0, "sensor_timeout": 1, "stale_counter": 2, "checksum": 3, "angle_limit": 4,
          "pressure_limit": 5, "current_limit": 6, "estop": 7, "interrupted": 8, "error": 9,
          "operator_stop": 10}


@lru_cache(maxsize=None)
def database(path: str | None = None) -> cantools.database.can.Database:
    p = path or str(data_path("remsa_rig.dbc"))
    try:
        return cantools.database.load_file(p)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise UserError(f"{p}: cannot load the DBC ({exc})") from None


def frame_checksum(payload: int, length: int, frame_id: int, start: int, width: int) -> int:
    """width-bit checksum: the complement of (sum of the frame's nibbles, checksum bits zeroed,
    + the ID's low byte) mod 2^width."""
    m = (1 << width) - 1
    payload &= ~(m << start)
    s = frame_id & 0xFF
    for k in range(8 * length // width):
        s += (payload >> (width * k)) & m
    return m - (s & m)


@dataclass(frozen=True)
class _Sig:
    name: str
    start: int
    mask: int
    signed: bool
    scale: float
    offset: float
    length: int
    mux: int | None


class FrameCodec:
    """Encode/decode one DBC message (little-endian signals) with integer arithmetic."""

    def __init__(self, message):
        self.message = message
        self.frame_id = message.frame_id
        self.length = message.length
        sigs = []
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise ValueError(f"{message.name}.{s.name}: only little-endian signals are supported")
            mux = s.multiplexer_ids[0] if s.multiplexer_ids else None
            sigs.append(_Sig(s.name, s.start, (1 << s.length) - 1, s.is_signed, float(s.scale), float(s.offset),
                             s.length, mux))
        self.sigs = {s.name: s for s in sigs}
        self._mux = next((s.name for s in message.signals if s.is_multiplexer), None)
        ck = [s for s in sigs if s.name.endswith("Checksum")]
        self.checksum = ck[0] if ck else None

    def encode_raw(self, values: dict) -> int:
        raw = 0
        for name, v in values.items():
            s = self.sigs[name]
            q = int(round((v - s.offset) / s.scale))
            lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.signed else (0, s.mask)
            q = min(max(q, lo), hi)  # saturate at the signal's range
            raw |= (q & s.mask) << s.start
        return raw

    def encode(self, values: dict, with_checksum: bool = True) -> bytes:
        raw = self.encode_raw(values)
        if with_checksum and self.checksum is not None:
            ck = self.checksum
            c = frame_checksum(raw, self.length, self.frame_id, ck.start, ck.length)
            raw = (raw & ~(ck.mask << ck.start)) | (c << ck.start)
        return raw.to_bytes(self.length, "little")

    def decode(self, data: bytes) -> dict:
        raw = int.from_bytes(data, "little")
        mux = None
        if self._mux is not None:
            m = self.sigs[self._mux]
            mux = (raw >> m.start) & m.mask
        out = {}
        for s in self.sigs.values():
            if s.mux is not None and s.mux != mux:
                continue
            q = (raw >> s.start) & s.mask
            if s.signed and q >> (s.length - 1):
                q -= 1 << s.length
            out[s.name] = q * s.scale + s.offset if (s.scale != 1 or s.offset) else q
        return out

    def checksum_ok(self, data: bytes) -> bool:
        if self.checksum is None:
            return True
        raw = int.from_bytes(data, "little")
        ck = self.checksum
        return (raw >> ck.start) & ck.mask == frame_checksum(raw, self.length, self.frame_id, ck.start, ck.length)


@lru_cache(maxsize=None)
def codecs(path: str | None = None) -> dict:
    db = database(path)
    return {m.name: FrameCodec(m) for m in db.messages}


# --- bus load ------------------------------------------------------------------------------------

#: frames and rates of the rig loop: name -> ticks between frames (1 = every 0.25 ms)
SCHEDULE = {"SENSOR": 1, "DRIVE_CMD": 1, "STATUS": 40, "REMSA_CMD": 40}


def classic_frame_bits(dlc: int, worst_case: bool) -> int:
    """Bits on the wire of a classic CAN data frame with an 11-bit ID, including the 3-bit
    interframe space; worst-case bit stuffing adds one bit per 4 after the first."""
    bits = 44 + 8 * dlc + 3
    if worst_case:
        bits += (34 + 8 * dlc - 1) // 4
    return bits


FD_DLC = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_frame_seconds(dlc: int, bitrate: float, data_bitrate: float, worst_case: bool) -> float:
    """Duration of a CAN FD frame (11-bit ID, bit-rate switch): arbitration and end at the
    nominal rate, control/data/CRC at the data rate (ISO 11898-1 field sizes)."""
    n = next(d for d in FD_DLC if d >= dlc)
    crc = 17 if n <= 16 else 21
    arb = 1 + 11 + 1 + 1 + 1 + 1  # SOF, ID, RRS, IDE, FDF, res
    tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK, ACK delimiter, EOF, IFS
    data = 1 + 1 + 4 + 8 * n + 4 + crc  # BRS, ESI, DLC, data, stuff count, CRC
    if worst_case:
        arb += arb // 4
        data += data // 4
    return (arb + tail) / bitrate + data / data_bitrate


def bus_load(bitrate: float = 1e6, fd: bool = False, data_bitrate: float = 5e6, Ts: float = 2.5e-4,
             schedule: dict | None = None, worst_case: bool = True) -> dict:
    """Share of the bus the rig loop's frames take, for classic CAN or CAN FD."""
    if not (bitrate > 0 and math.isfinite(bitrate)):
        raise UserError(f"--bitrate {bitrate}: must be > 0 bit/s")
    if fd and not data_bitrate >= bitrate:
        raise UserError(f"--data-bitrate {data_bitrate}: must be >= the nominal bit rate")
    db = database()
    rows = []
    total = 0.0
    for name, every in (schedule or SCHEDULE).items():
        m = db.get_message_by_name(name)
        t = fd_frame_seconds(m.length, bitrate, data_bitrate, worst_case) if fd else \
            classic_frame_bits(m.length, worst_case) / bitrate
        share = t / (every * Ts)
        total += share
        rows.append({"frame": name, "dlc": m.length, "rate_hz": 1 / (every * Ts), "frame_us": t * 1e6,
                     "load_pct": 100 * share})
    return {"bitrate": bitrate, "fd": fd, "data_bitrate": data_bitrate if fd else None, "worst_case_stuffing": worst_case,
            "frames": rows, "load_pct": 100 * total}
