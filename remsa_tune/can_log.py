"""A rig-loop run's files, and its CAN log read back through the DBC: the one reader and the one
checksum policy.

A run writes three files side by side (:func:`run_files`): the CAN log, the signal table and the
events file. :func:`signal_table_beside` finds the table next to a log (the reference and the
loop's own signals are not on the bus), and :class:`CanLog` decodes the log frame by frame.

Checksum policy: a SENSOR frame that fails its checksum (or has the wrong length) is refused, one
UserError naming its sample, unless the reader is told ``skip_bad_checksums=True``; then it is
left out and counted in :attr:`CanLog.skipped_checksums`, which the caller reports.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

from .can_frames import codecs
from .errors import UserError

#: the signal table's names beside a log ``<stem>.<ext>``, in the order they are looked for
TABLE_SUFFIXES = (".csv", ".signals.csv", ".parquet", ".signals.parquet")
#: the CAN log formats python-can reads back, by extension
READERS = {".blf": "BLFReader", ".asc": "ASCReader", ".mf4": "MF4Reader"}


def mf4_support():
    """python-can's MF4 module, usable. asammdf imports python-can while it is itself being imported:
    when asammdf is imported first, ``can.io.mf4`` finds a half-made asammdf and disables its MF4
    reader and writer for the process. Re-running that module's code once asammdf is complete
    fills in its globals (the classes python-can has already handed out read them from there)."""
    import importlib

    import can.io.mf4 as mf4

    if getattr(mf4, "asammdf", None) is None:
        import asammdf  # noqa: F401 - complete now

        importlib.reload(mf4)
    return mf4


class RunFiles(NamedTuple):
    """The files of one run of the rig loop, beside each other."""

    log: Path
    table: Path
    events: Path


def _stem(log: Path) -> str:
    return log.name[: -len(log.suffix)] if log.suffix else log.name


def run_files(log_path: str | Path, table_path: str | Path | None = None) -> RunFiles:
    """The names of a run's files: the CAN log, the signal table (``table_path``, else
    ``<stem>.csv``, or ``<stem>.signals.csv`` when the log itself is .csv) and ``<stem>.events.json``."""
    log = Path(log_path)
    default = log.with_name(_stem(log) + (".signals.csv" if log.suffix == ".csv" else ".csv"))
    return RunFiles(log, Path(table_path) if table_path else default, log.with_name(_stem(log) + ".events.json"))


def signal_table_beside(log_path: str | Path) -> Path | None:
    """The run's signal table next to the log (:data:`TABLE_SUFFIXES`, never the log itself), or None."""
    log = Path(log_path)
    for suffix in TABLE_SUFFIXES:
        p = log.with_name(_stem(log) + suffix)
        if p != log and p.exists():
            return p
    return None


class Frame:
    """One frame of the log the DBC defines: its message name, the raw message and its signals
    (decoded when first asked for: a reader that skips a frame pays nothing for it)."""

    __slots__ = ("_signals", "codec", "message", "name")

    def __init__(self, name: str, codec, message):
        self.name, self.codec, self.message = name, codec, message
        self._signals: dict | None = None

    @property
    def signals(self) -> dict:
        if self._signals is None:
            self._signals = self.codec.decode(bytes(self.message.data))
        return self._signals


class CanLog:
    """A rig-loop CAN log (BLF, ASC or MF4, by ``kind`` or the extension), frame by frame.

    Iterating yields a :class:`Frame` for every frame whose ID the DBC defines, in log order
    (frames of other IDs are passed over). SENSOR frames are checked (length and checksum) by the
    module's policy; ``sensor_frames`` counts those accepted so far. Errors of python-can's
    readers (a damaged file) propagate: the caller says which file and what kind it is.
    """

    def __init__(self, path: str | Path, kind: str | None = None, *, skip_bad_checksums: bool = False):
        self.path = Path(path)
        self.kind = (kind or self.path.suffix.lstrip(".")).lower()
        if "." + self.kind not in READERS:
            raise UserError(f"{self.path}: a CAN log is read back from {', '.join(READERS)}", "log_path")
        self.skip_bad_checksums = skip_bad_checksums
        self.skipped_checksums = 0
        self.sensor_frames = 0

    def __iter__(self) -> Iterator[Frame]:
        import can

        cd = codecs()
        by_id = {c.frame_id: (name, c) for name, c in cd.items()}
        sens = cd["SENSOR"]
        module = mf4_support() if self.kind == "mf4" else can
        reader = getattr(module, READERS["." + self.kind])(str(self.path))
        try:
            for msg in reader:
                hit = by_id.get(msg.arbitration_id)
                if hit is None:
                    continue
                name, codec = hit
                data = bytes(msg.data)
                if codec is sens:
                    if len(data) != sens.length:
                        if self.skip_bad_checksums:
                            self.skipped_checksums += 1
                            continue
                        raise UserError(
                            f"{self.path}: SENSOR frame of {len(data)} bytes at sample {self.sensor_frames} (DBC: {sens.length})"
                        )
                    if not sens.checksum_ok(data):
                        if self.skip_bad_checksums:
                            self.skipped_checksums += 1
                            continue
                        raise UserError(f"{self.path}: SENSOR frame at sample {self.sensor_frames} fails its checksum")
                    self.sensor_frames += 1
                yield Frame(name, codec, msg)
        finally:
            reader.stop()
