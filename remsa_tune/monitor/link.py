"""The link between the rig loop and the monitor process: a bounded single-producer,
single-consumer queue of snapshots in shared memory, and the Stop flag.

The loop's side (:meth:`MonitorLink.publish`, :meth:`StopFlag.is_set`) takes no lock, makes no
system call and starts no thread: it writes one row of floats into a ``multiprocessing``
RawArray and advances a counter. When the monitor process lags so far that the queue is full,
the snapshot is dropped (and counted); the loop never waits for it. The monitor process reads
the rows in order and advances its own counter. Each side writes only its own counter; the row
is written before the counter that publishes it (x86 and ARM64 keep stores from one thread in
this order for aligned 8-byte words, which is all a monitor needs).
"""

from __future__ import annotations

import math
import multiprocessing as mp

import numpy as np

from ..rig.loop import TELEMETRY_FIELDS

#: the snapshot's numeric fields, in row order (SI units in the names, as the loop sends them)
FIELDS = tuple(f for f in TELEMETRY_FIELDS if f != "watchdog_state")
STATE_BYTES = 96  # the watchdog state text, utf-8, truncated
_WRITE, _READ, _STOP, _DROPPED, _HEADER = 0, 1, 2, 3, 8


class StopFlag:
    """The Stop button's flag: ``is_set()`` for the loop, ``set()`` for the page (any process)."""

    def __init__(self, header: np.ndarray):
        self._h = header

    def is_set(self) -> bool:
        return bool(self._h[_STOP])

    def set(self) -> None:
        self._h[_STOP] = 1


class MonitorLink:
    """Shared-memory snapshot queue (``capacity`` rows) plus the Stop flag; picklable into a
    ``spawn`` child at its start (the RawArrays travel with it)."""

    def __init__(self, capacity: int = 4096, ctx=None):
        ctx = ctx or mp.get_context("spawn")
        self.capacity = int(capacity)
        self._raw = (
            ctx.RawArray("q", _HEADER),
            ctx.RawArray("d", self.capacity * len(FIELDS)),
            ctx.RawArray("B", self.capacity * STATE_BYTES),
        )
        self._views()

    def _views(self) -> None:
        h, v, s = self._raw
        self.header = np.frombuffer(h, dtype=np.int64)
        self.values = np.frombuffer(v, dtype=np.float64).reshape(self.capacity, len(FIELDS))
        self.states = np.frombuffer(s, dtype=np.uint8).reshape(self.capacity, STATE_BYTES)
        self.stop_event = StopFlag(self.header)
        self._index = {name: i for i, name in enumerate(FIELDS)}

    def __getstate__(self):
        return {"capacity": self.capacity, "_raw": self._raw}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._views()

    # --- the loop's side ---------------------------------------------------------------------
    def publish(self, snapshot: dict) -> None:
        """Queue one snapshot; never blocks: dropped (and counted) when the queue is full."""
        h = self.header
        w = int(h[_WRITE])
        if w - int(h[_READ]) >= self.capacity:
            h[_DROPPED] += 1
            return
        slot = w % self.capacity
        self.values[slot] = [float(snapshot.get(name, math.nan)) for name in FIELDS]
        text = str(snapshot.get("watchdog_state", "")).encode("utf-8", "replace")[:STATE_BYTES]
        row = self.states[slot]
        row[:] = 0
        row[: len(text)] = np.frombuffer(text, dtype=np.uint8)
        h[_WRITE] = w + 1

    # --- the monitor's side ------------------------------------------------------------------
    def drain(self, limit: int | None = None) -> list[dict]:
        """Every snapshot queued since the last drain (oldest first), as dicts."""
        h = self.header
        r, w = int(h[_READ]), int(h[_WRITE])
        if limit is not None:
            w = min(w, r + limit)
        out = []
        for j in range(r, w):
            slot = j % self.capacity
            snap = dict(zip(FIELDS, self.values[slot].tolist()))
            snap["watchdog_state"] = bytes(self.states[slot]).rstrip(b"\0").decode("utf-8", "replace")
            out.append(snap)
        h[_READ] = w
        return out

    @property
    def pending(self) -> int:
        return int(self.header[_WRITE] - self.header[_READ])

    @property
    def dropped(self) -> int:
        return int(self.header[_DROPPED])
