"""The rig's CAN frames: the DBC (data/remsa_rig.dbc, read with cantools), fast per-tick
codecs derived from it, the counter/checksum rules, and bus-load arithmetic.

cantools is the reference for every frame (tests decode the logs with it); the per-tick path
uses :class:`FrameCodec`, which packs and unpacks the same signals with integer bit operations
(start bit, length, sign, scale and offset taken from the DBC), a few microseconds per frame.
The DBC is the one source of the frame rates (attribute ``CycleTime_us``), the counter and
checksum rules (signal comments, attributes ``CounterModulo`` and ``ChecksumGroupBits``), and the
state and fault codes of STATUS (its value tables).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import NamedTuple

import cantools

from .errors import UserError
from .resources import data_path


@cache
def database(path: str | None = None) -> cantools.database.can.Database:
    p = path or str(data_path("remsa_rig.dbc"))
    try:
        db = cantools.database.load_file(p)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise UserError(f"{p}: cannot load the DBC ({exc})") from None
    if not isinstance(db, cantools.database.can.Database):
        raise UserError(f"{p}: not a CAN database (a diagnostics file?); give a DBC")
    return db


def _choices(signal: str) -> dict:
    sig = database().get_message_by_name("STATUS").get_signal_by_name(signal)
    assert sig.choices is not None, f"the DBC has no value table for STATUS.{signal}"
    return {str(name): int(code) for code, name in sig.choices.items()}


#: STATUS codes, from the DBC's value tables: state name -> code, fault name -> code
STATES = _choices("ST_State")
FAULTS = _choices("ST_Fault")
#: frames the rig loop itself sends (transmitter RT in the DBC): seen on the bus, another controller sent them
OWN_FRAMES = tuple(m.name for m in database().messages if "RT" in m.senders)


def cycle_ticks(name: str, Ts: float = 2.5e-4) -> int:
    """Ticks between two frames of a message: its DBC ``CycleTime_us`` over the sample time."""
    dbc = database().get_message_by_name(name).dbc
    assert dbc is not None  # a message read from a DBC carries its DBC attributes
    us = dbc.attributes["CycleTime_us"].value
    assert isinstance(us, (int, float)), f"{name}: CycleTime_us is not a number"
    return max(1, int(round(us * 1e-6 / Ts)))


def frame_checksum(payload: int, length: int, frame_id: int, start: int, width: int) -> int:
    """width-bit checksum, the rule in the DBC's comment of each checksum signal:
    (2^width - 1) - ((sum of the frame's width-bit groups, checksum bits zeroed) + the ID's low
    byte) mod 2^width. SENSOR sums 4-bit groups (nibbles), DRIVE_CMD 2-bit groups."""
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
            sigs.append(_Sig(s.name, s.start, (1 << s.length) - 1, s.is_signed, float(s.scale), float(s.offset), s.length, mux))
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

    def packer(self, names: tuple) -> Packer:
        return Packer(self, names)

    def unpacker(self, fields: dict) -> Unpacker:
        return Unpacker(self, fields)

    def checksum_ok(self, data: bytes) -> bool:
        if self.checksum is None:
            return True
        raw = int.from_bytes(data, "little")
        ck = self.checksum
        return (raw >> ck.start) & ck.mask == frame_checksum(raw, self.length, self.frame_id, ck.start, ck.length)


class Packer:
    """The per-tick encoder of one message: writes named signals (by the loop's convention the
    first is its counter) and the checksum into a frame's preallocated ``bytearray``. No dict, no
    new frame; values saturate at the signal's range as in ``FrameCodec.encode``."""

    def __init__(self, codec: FrameCodec, names: tuple):
        sigs = [codec.sigs[n] for n in names]
        self._sigs = tuple(
            (s.start, s.mask, s.scale, s.offset, *((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.signed else (0, s.mask)))
            for s in sigs
        )
        self._n = len(sigs)
        ck = codec.checksum
        self._ck = None if ck is None else (ck.start, ck.length, ck.mask)
        self.frame_id, self.length = codec.frame_id, codec.length

    def _field(self, j: int, v: float) -> int:
        start, mask, scale, offset, lo, hi = self._sigs[j]
        q = int(round((v - offset) / scale))
        q = lo if q < lo else min(q, hi)
        return (q & mask) << start

    def __call__(self, data: bytearray, *values: float) -> None:
        """Pack ``values`` in the order of the names (missing ones are 0; extra ones are ignored)."""
        raw = 0
        given = len(values)
        for j in range(self._n):
            raw |= self._field(j, values[j] if j < given else 0.0)
        if self._ck is not None:
            start, width, mask = self._ck
            raw |= frame_checksum(raw, self.length, self.frame_id, start, width) << start
        data[:] = raw.to_bytes(self.length, "little")


class TxFrame(NamedTuple):
    """A frame a node sends, as the DBC defines it: its counter, the signals it carries after the
    counter (the DBC's order; the checksum is computed) and the counter's modulo."""

    name: str
    counter: str
    values: tuple
    modulo: int


def transmit_table(sender: str = "RT") -> dict[str, TxFrame]:
    """name -> :class:`TxFrame` of every message ``sender`` transmits (the rig loop: RT), read from the DBC."""
    out = {}
    for m in database().messages:
        if sender not in m.senders:
            continue
        counters = [s for s in m.signals if s.dbc is not None and "CounterModulo" in s.dbc.attributes]
        if len(counters) != 1:
            raise ValueError(f"{m.name}: the DBC gives {len(counters)} counter signals (CounterModulo), the loop needs one")
        counter = counters[0]
        modulo = counter.dbc.attributes["CounterModulo"].value
        if not isinstance(modulo, int):
            raise ValueError(f"{m.name}.{counter.name}: CounterModulo is not an integer")
        values = tuple(s.name for s in m.signals if s is not counter and not s.name.endswith("Checksum"))
        out[m.name] = TxFrame(m.name, counter.name, values, modulo)
    return out


class Unpacker:
    """The per-tick decoder of one message into the named attributes of an object (``fields``:
    signal -> attribute); multiplexed signals only when their selector is in the frame. A frame
    that fails its checksum is not decoded (the object keeps the last good values)."""

    def __init__(self, codec: FrameCodec, fields: dict):
        self._sigs = tuple(
            (
                attr,
                s.start,
                s.mask,
                (1 << (s.length - 1)) if s.signed else 0,
                s.scale,
                s.offset,
                -1 if s.mux is None else s.mux,
                s.scale == 1 and s.offset == 0,
            )
            for name, attr in fields.items()
            for s in (codec.sigs[name],)
        )
        m = codec.sigs[codec._mux] if codec._mux else None
        self._mux = None if m is None else (m.start, m.mask)
        ck = codec.checksum
        self._ck = None if ck is None else (ck.start, ck.length, ck.mask)
        self.frame_id, self.length = codec.frame_id, codec.length

    def __call__(self, data, out) -> bool:
        """Decode ``data`` into ``out``; False (and nothing decoded) when the checksum fails."""
        raw = int.from_bytes(data, "little")
        if self._ck is not None:
            start, width, mask = self._ck
            if (raw >> start) & mask != frame_checksum(raw, self.length, self.frame_id, start, width):
                return False
        mux = -1 if self._mux is None else (raw >> self._mux[0]) & self._mux[1]
        for attr, start, mask, sign, scale, offset, m, plain in self._sigs:
            if m >= 0 and m != mux:
                continue
            q = (raw >> start) & mask
            if q & sign:
                q -= sign << 1
            setattr(out, attr, q if plain else q * scale + offset)
        return True


def frame_value(x, message: str, signal: str):
    """What ``signal`` of ``message`` carries for the value x, as a CasADi expression: the
    :class:`FrameCodec` encode (round half to even of (x - offset) / scale, as Python's ``round``;
    saturated at the signal's range) followed by its decode (q * scale + offset), the same
    floating-point operations in the same order. Models that record what a CAN frame carries (the
    offline sweep, :func:`remsa_tune.twin.sweep_step`) quantise through this, so that a recording
    over the bus and one without it agree to the last bit (tests/test_rig_sweep.py checks it
    against the codec on random values and exact ties)."""
    import casadi as ca

    s = codecs()[message].sigs[signal]
    v = (x - s.offset) / s.scale if s.offset else (x / s.scale if s.scale != 1 else x)
    r = ca.floor(v)
    d = v - r  # exact: v and floor(v) are within a factor 2 of each other (Sterbenz)
    q = r + (d > 0.5) + (d == 0.5) * (ca.fmod(r, 2) != 0)  # ties to even
    lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.signed else (0, s.mask)
    q = ca.fmin(ca.fmax(q, lo), hi)
    return q * s.scale + s.offset if (s.scale != 1 or s.offset) else q


@cache
def codecs(path: str | None = None) -> dict:
    db = database(path)
    return {m.name: FrameCodec(m) for m in db.messages}


# --- bus load ------------------------------------------------------------------------------------

#: frames and rates of the rig loop (the DBC's CycleTime_us): name -> ticks between frames (1 = every 0.25 ms)
SCHEDULE = {name: cycle_ticks(name) for name in ("SENSOR", "DRIVE_CMD", "STATUS", "REMSA_CMD")}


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


#: the nominal (arbitration) bit rate of CAN and CAN FD is at most 1 Mbit/s; a CAN FD data phase
#: runs up to 8 Mbit/s on today's transceivers (20 Mbit/s allowed here, for CAN SIC/XL parts)
MAX_BITRATE, MAX_DATA_BITRATE = 1e6, 20e6


def bus_load(
    bitrate: float = 1e6,
    fd: bool = False,
    data_bitrate: float = 5e6,
    Ts: float = 2.5e-4,
    schedule: dict | None = None,
    worst_case: bool = True,
) -> dict:
    """Share of the bus the rig loop's frames take, for classic CAN or CAN FD."""
    if not (0 < bitrate <= MAX_BITRATE):
        raise UserError(f"bitrate {bitrate:g}: must be > 0 and at most {MAX_BITRATE:g} bit/s (ISO 11898-1)", "bitrate")
    if not 0 < data_bitrate <= MAX_DATA_BITRATE or (fd and not bitrate <= data_bitrate):  # (nan too; checked without fd as well)
        raise UserError(
            f"data_bitrate {data_bitrate:g}: must be at least the nominal bit rate and at most {MAX_DATA_BITRATE:g} bit/s",
            "data_bitrate",
        )
    db = database()
    rows = []
    total = 0.0
    for name, every in (schedule or SCHEDULE).items():
        m = db.get_message_by_name(name)
        t = fd_frame_seconds(m.length, bitrate, data_bitrate, worst_case) if fd else classic_frame_bits(m.length, worst_case) / bitrate
        share = t / (every * Ts)
        total += share
        rows.append({"frame": name, "dlc": m.length, "rate_hz": 1 / (every * Ts), "frame_us": t * 1e6, "load_pct": 100 * share})
    return {
        "bitrate": bitrate,
        "fd": fd,
        "data_bitrate": data_bitrate if fd else None,
        "worst_case_stuffing": worst_case,
        "frames": rows,
        "load_pct": 100 * total,
    }


#: the bus load above which the rig loop does not start (run, sweep, campaign; ``busload`` refuses it too)
MAX_BUS_LOAD_PCT = 80.0


def check_loop_on_bus(Ts: float, c_em: float, cfg: dict | None = None) -> dict:
    """What the rig loop would put on the bus, checked against the DBC before anything moves; the
    :func:`bus_load` of the loop's schedule at ``Ts`` if it is usable, else one UserError naming
    the field:

    * ``c_em`` within REMSA_CMD's REM_Damping range (the frame saturates beyond it, so the REmSA
      would get another damping than the run records);
    * the bus load of the loop at ``Ts`` on the bus of ``cfg`` (a resolved python-can
      configuration; no bit rate: 1 Mbit/s, classic CAN's best) at most MAX_BUS_LOAD_PCT;
    * ``Ts`` not shorter than the DBC's cycle time of the frames sent every tick (SENSOR and
      DRIVE_CMD): the nodes are specified for that rate, not faster.
    """
    from .inputs import bounded

    db = database()
    rem = db.get_message_by_name("REMSA_CMD").get_signal_by_name("REM_Damping")
    assert rem.minimum is not None and rem.maximum is not None, "the DBC gives REMSA_CMD.REM_Damping no range"
    bounded(
        "c_em_N_s_m",
        c_em,
        float(rem.minimum),
        float(rem.maximum),
        "N*s/m",
        say="c_em_N_s_m = {value:g}: outside the REMSA_CMD frame's range {range} (data/remsa_rig.dbc); "
        "the REmSA would get another damping than the run records",
    )
    cfg = cfg or {}
    bitrate = float(cfg.get("bitrate") or MAX_BITRATE)
    fd = bool(cfg.get("fd"))
    data_bitrate = float(cfg.get("data_bitrate") or max(bitrate, 5e6))
    every_tick = ("SENSOR", "DRIVE_CMD")
    schedule = {n: (1 if n in every_tick else cycle_ticks(n, Ts)) for n in SCHEDULE}
    load = bus_load(bitrate, fd, data_bitrate, Ts=Ts, schedule=schedule)
    if load["load_pct"] > MAX_BUS_LOAD_PCT:
        kind = f"CAN FD {bitrate / 1e6:g}/{data_bitrate / 1e6:g} Mbit/s" if fd else f"classic CAN {bitrate / 1e6:g} Mbit/s"
        raise UserError(
            f"controller.Ts = {Ts:g} s: the loop's bus load would be {load['load_pct']:.1f} % of {kind}, above "
            f"{MAX_BUS_LOAD_PCT:g} % (see remsa-tune busload)",
        )
    for name in every_tick:
        dbc = db.get_message_by_name(name).dbc
        assert dbc is not None
        us = float(dbc.attributes["CycleTime_us"].value)
        if Ts < us * 1e-6 * (1 - 1e-9):
            raise UserError(
                f"controller.Ts = {Ts:g} s: the loop would send {name} frames every {Ts * 1e6:g} us, faster than the "
                f"DBC's cycle time of {us:g} us (data/remsa_rig.dbc)",
            )
    return load
