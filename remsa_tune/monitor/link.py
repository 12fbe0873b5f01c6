"""The link between the rig loop and the monitor process: a bounded single-producer,
single-consumer queue of snapshots in shared memory, and the Stop flag.

The loop's side (:meth:`MonitorLink.publish_rows`, :meth:`StopFlag.is_set`) takes no lock, makes
no system call and starts no thread: every 100th tick it copies the record's rows since the last
snapshot (100 rows of floats, one contiguous copy) and the snapshot's fields into a
``multiprocessing`` RawArray and advances a counter. The monitor process computes everything
from those rows (each 25 ms bin's min/max envelope, the peaks, the RMS), outside the loop. When
the monitor lags so far that the queue is full, the snapshot is dropped (and counted); the loop
never waits for it. Each side writes only its own counter; the row is written before the counter
that publishes it (x86 and ARM64 keep stores from one thread in this order for aligned 8-byte
words, which is all a monitor needs).

Once per run (before the loop starts) the run's context (scenario, tuning, limits) goes in as
JSON (:meth:`MonitorLink.describe`); the safe stop's outcome record travels the same way.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp

import numpy as np

from ..rig.loop import COLUMNS, TELEMETRY_EVERY, TELEMETRY_FIELDS

#: the snapshot's numeric fields, in row order (SI units in the names, as the loop sends them),
#: then what a stop adds (exit code; phase 0 running, 1 stopping, 2 done) and the rows it carries
FIELDS = tuple(f for f in TELEMETRY_FIELDS if f != "watchdog_state")
_EXTRA = ("exit_code", "phase", "n_rows")
PHASES = ("running", "stopping", "done")
#: text fields and their bytes (utf-8, truncated)
TEXTS = {"watchdog_state": 96, "reason": 32, "detail": 224}
BLOCK = 2 * TELEMETRY_EVERY  # record rows a snapshot carries at most (the loop sends 100)
JSON_BYTES = 16384
_WRITE, _READ, _STOP, _DROPPED, _CTX_LEN, _CTX_SEQ, _OUT_LEN, _TRUNC, _PLAYED, _ENDED, _HEADER = range(11)


class StopFlag:
    """The Stop button's flag: ``is_set()`` for the loop, ``set()`` for the page (any process)."""

    def __init__(self, header: np.ndarray):
        self._h = header

    def is_set(self) -> bool:
        return bool(self._h[_STOP])

    def set(self) -> None:
        self._h[_STOP] = 1


class MonitorLink:
    """Shared-memory snapshot queue (``capacity`` snapshots, each with up to BLOCK record rows)
    plus the Stop flag; picklable into a ``spawn`` child at its start (the RawArrays travel with it)."""

    def __init__(self, capacity: int = 1024, ctx=None):
        ctx = ctx or mp.get_context("spawn")
        self.capacity = int(capacity)
        n_val, n_txt = len(FIELDS) + len(_EXTRA), sum(TEXTS.values())
        self._raw = (
            ctx.RawArray("q", _HEADER),
            ctx.RawArray("d", self.capacity * n_val),
            ctx.RawArray("B", self.capacity * n_txt),
            ctx.RawArray("d", self.capacity * BLOCK * len(COLUMNS)),
            ctx.RawArray("B", 2 * JSON_BYTES),
        )
        self._views()

    def _views(self) -> None:
        h, v, s, r, j = self._raw
        self.header = np.frombuffer(h, dtype=np.int64)
        self.values = np.frombuffer(v, dtype=np.float64).reshape(self.capacity, len(FIELDS) + len(_EXTRA))
        self.texts = np.frombuffer(s, dtype=np.uint8).reshape(self.capacity, sum(TEXTS.values()))
        self.rows = np.frombuffer(r, dtype=np.float64).reshape(self.capacity, BLOCK, len(COLUMNS))
        self.json = np.frombuffer(j, dtype=np.uint8).reshape(2, JSON_BYTES)
        self.stop_event = StopFlag(self.header)

    def __getstate__(self):
        return {"capacity": self.capacity, "_raw": self._raw}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._views()

    # --- the loop's side ---------------------------------------------------------------------
    def describe(self, context: dict) -> None:
        """The run's context (JSON-able dict: scenario, tuning, limits), once before the loop starts."""
        self._put_json(0, _CTX_LEN, context)
        self.header[_CTX_SEQ] += 1

    def publish(self, snapshot: dict) -> None:
        """Queue one snapshot without record rows (a replay, a test); never blocks."""
        self.publish_rows(snapshot, np.empty((0, len(COLUMNS))), {})

    def publish_rows(self, snapshot: dict, rows: np.ndarray, extra: dict) -> None:
        """Queue one snapshot with the record's rows since the last one and the stop's ``extra``
        (see rig.loop.RigLoop); never blocks: dropped (and counted) when the queue is full."""
        h = self.header
        w = int(h[_WRITE])
        if w - int(h[_READ]) >= self.capacity:
            h[_DROPPED] += 1
            return
        slot = w % self.capacity
        n = len(rows)
        if n > BLOCK:  # never from the loop (it sends 100 rows); keep the newest
            h[_TRUNC] += n - BLOCK
            rows, n = rows[-BLOCK:], BLOCK
        self.rows[slot, :n] = rows
        vals = self.values[slot]
        for i, name in enumerate(FIELDS):
            vals[i] = float(snapshot.get(name, math.nan))
        vals[len(FIELDS)] = float(extra.get("exit_code", math.nan))
        vals[len(FIELDS) + 1] = PHASES.index(extra.get("phase", "running"))
        vals[len(FIELDS) + 2] = n
        row, a = self.texts[slot], 0
        row[:] = 0
        for name, size in TEXTS.items():
            text = str(snapshot.get(name, extra.get(name, ""))).encode("utf-8", "replace")[:size]
            row[a : a + len(text)] = np.frombuffer(text, dtype=np.uint8)
            a += size
        if "safe_stop" in extra:  # the outcome: the safe stop's record
            self._put_json(1, _OUT_LEN, extra["safe_stop"])
        h[_WRITE] = w + 1

    def _put_json(self, i: int, len_index: int, obj) -> None:
        data = json.dumps(obj, default=str).encode()[:JSON_BYTES]
        self.json[i, : len(data)] = np.frombuffer(data, dtype=np.uint8)
        self.header[len_index] = len(data)

    # --- the monitor's side ------------------------------------------------------------------
    def context(self) -> dict | None:
        """The run's context, or None before the loop described it."""
        return self._get_json(0, _CTX_LEN) if self.header[_CTX_SEQ] else None

    def _get_json(self, i: int, len_index: int):
        n = int(self.header[len_index])
        try:
            return json.loads(bytes(self.json[i, :n])) if n else None
        except ValueError:
            return None

    def drain(self, limit: int | None = None) -> list[dict]:
        """Every snapshot queued since the last drain (oldest first), as dicts; each has its
        record rows as ``rows`` (a copy) and its stop fields (``phase``, ``exit_code``, ``reason``,
        ``detail``; the outcome also ``safe_stop``)."""
        h = self.header
        r, w = int(h[_READ]), int(h[_WRITE])
        if limit is not None:
            w = min(w, r + limit)
        out = []
        for j in range(r, w):
            slot = j % self.capacity
            v = self.values[slot].tolist()
            snap: dict = dict(zip(FIELDS, v))
            snap["exit_code"], phase, n = v[len(FIELDS)], int(v[len(FIELDS) + 1]), int(v[len(FIELDS) + 2])
            snap["phase"] = PHASES[phase]
            raw, a = bytes(self.texts[slot]), 0
            for name, size in TEXTS.items():
                snap[name] = raw[a : a + size].rstrip(b"\0").decode("utf-8", "replace")
                a += size
            snap["rows"] = self.rows[slot, :n].copy()
            if snap["phase"] == "done":
                snap["safe_stop"] = self._get_json(1, _OUT_LEN)
            out.append(snap)
        h[_READ] = w
        return out

    @property
    def context_seq(self) -> int:
        return int(self.header[_CTX_SEQ])

    # --- a replay's page reports how far a tab has played ----------------------------------------
    def report_played(self, snapshots: int, ended: bool) -> None:
        self.header[_PLAYED], self.header[_ENDED] = snapshots, int(ended)

    @property
    def played(self) -> int:
        return int(self.header[_PLAYED])

    @property
    def ended(self) -> bool:
        return bool(self.header[_ENDED])

    @property
    def pending(self) -> int:
        return int(self.header[_WRITE] - self.header[_READ])

    @property
    def dropped(self) -> int:
        return int(self.header[_DROPPED])
