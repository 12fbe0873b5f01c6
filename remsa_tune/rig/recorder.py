"""The rig loop's files: the CAN log (every frame, in log order, timestamps never going back), the
decoded signal table and the events file, written so that a full disk loses nothing recorded.

Before anything is armed the run reserves, beside the log, the space it needs to finish (the
signal table, the events file, the CAN log's last container): a file of that size allocated with
``posix_fallocate``. When a write meets a full disk the reserve is freed, the write completes,
and the loop is asked to stop (reason ``disk_full``); the logs are then finished in the freed
space. The BLF goes through an unbuffered file whose ``write`` never returns short, so a container
is never half on disk.
"""

from __future__ import annotations

import errno
import io
import os
import shutil
from pathlib import Path

import can
from can.io.generic import MessageWriter

from ..errors import UserError
from ..reports.output import to_json

#: upper bounds for the reserve: bytes per CSV row per column, per BLF frame, fixed overheads
CSV_BYTES_PER_VALUE = 17
BLF_BYTES_PER_FRAME = 48
BLF_CONTAINER_BYTES = 2 * 32 * 1024
EVENTS_BYTES = 256 * 1024


class Reserve:
    """Disk space held for the end of the run (a preallocated file), freed on the first full-disk error."""

    def __init__(self, path: Path, nbytes: int, need_total: int, on_release):
        self.path, self.nbytes, self.on_release = path, int(nbytes), on_release
        self.released = False
        free = shutil.disk_usage(path.parent).free
        if free < need_total:
            raise UserError(
                f"{path.parent}: {free / 1e6:.1f} MB free, the logs of this run need up to "
                f"{need_total / 1e6:.1f} MB; free some space or log elsewhere (log_path)",
                "log_path",
            )
        path.unlink(missing_ok=True)  # a reserve left by a killed run holds nothing
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.posix_fallocate(fd, 0, self.nbytes)
        except OSError as exc:
            os.close(fd)
            path.unlink(missing_ok=True)
            raise UserError(f"{path.parent}: cannot reserve {self.nbytes / 1e6:.1f} MB for the logs ({exc.strerror})") from None
        os.close(fd)

    def release(self) -> bool:
        """Free the space (once); True when that gave space back."""
        if self.released:
            return False
        self.released = True
        self.path.unlink(missing_ok=True)
        self.on_release()
        return True

    def discard(self) -> None:
        self.released = True
        self.path.unlink(missing_ok=True)


class ReservedFile(io.FileIO):
    """An unbuffered binary file whose ``write`` writes everything or raises: on a full disk it
    frees the reserve and carries on where it stopped."""

    def __init__(self, path: Path, reserve: Reserve):
        super().__init__(path, "wb+")
        self.reserve = reserve

    def write(self, b) -> int:
        view = memoryview(b).cast("B")
        done = 0
        while done < len(view):
            try:
                done += super().write(view[done:]) or 0
            except OSError as exc:
                if exc.errno != errno.ENOSPC or not self.reserve.release():
                    raise
        return done

    def close(self) -> None:
        if not self.closed:
            try:
                os.fsync(self.fileno())  # on the disk, not only in the page cache
            except OSError:
                pass
        super().close()


def retry_on_full_disk(reserve: Reserve, write, *args):
    """Call ``write``; on a full disk free the reserve and call it once more."""
    try:
        return write(*args)
    except OSError as exc:
        if exc.errno != errno.ENOSPC or not reserve.release():
            raise
        return write(*args)


#: CAN log extensions python-can writes (BLF through :class:`ReservedFile`); compressed logs are not written live
LOG_SUFFIXES = (".blf", ".asc", ".csv", ".log", ".mf4", ".trc", ".txt")


def check_log_path(path: str | Path) -> Path:
    """``path`` if the rig loop can write a CAN log there (by its extension); else one UserError."""
    p = Path(path)
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise UserError(
            f"log_path {p}: a CAN log is {', '.join(LOG_SUFFIXES)} by its extension"
            + (" (compress it after the run)" if p.suffix.lower() in (".gz", ".bz2", ".xz", ".zip") else ""),
            "log_path",
        )
    return p


class Recorder:
    """The CAN log: BLF (python-can's BLFWriter on a :class:`ReservedFile`) or, by extension,
    python-can's ASC/CSV/log writers. Calling it logs one frame; it never raises: a write error
    it cannot recover from is kept in ``error`` and ends the logging (the loop stops on it)."""

    def __init__(self, path: Path, reserve: Reserve):
        self.path, self.reserve = Path(path), reserve
        self.error: str | None = None
        self.last_ts = 0.0
        self.clamped = 0
        self._file: ReservedFile | None
        self.writer: MessageWriter
        if self.path.suffix.lower() == ".blf":
            self._file = ReservedFile(self.path, reserve)
            # uncompressed, 32 KB containers: zlib on python-can's 128 KB containers stalls a tick by up to 3 ms
            self.writer = can.BLFWriter(self._file, compression_level=0, max_container_size=BLF_CONTAINER_BYTES // 2)
        else:
            self._file = None
            self.writer = can.Logger(str(self.path))

    def __call__(self, msg: can.Message) -> None:
        """Log one frame; a timestamp older than the previous frame's is raised to it."""
        if msg.timestamp < self.last_ts:
            msg.timestamp = self.last_ts
            self.clamped += 1
        self.last_ts = msg.timestamp
        if self.error is not None:
            return
        try:
            retry_on_full_disk(self.reserve, self.writer.on_message_received, msg)
        except Exception as exc:  # noqa: BLE001 - a log error must stop the run, not crash it
            self.error = f"{self.path}: {type(exc).__name__}: {exc}"
            self.reserve.release()  # asks the loop to stop

    def close(self) -> str | None:
        """Finish the log (last container, BLF header); the error, if any."""
        try:
            retry_on_full_disk(self.reserve, self.writer.stop)
        except Exception as exc:  # noqa: BLE001
            self.error = self.error or f"{self.path}: {type(exc).__name__}: {exc}"
            if self._file is not None and not self._file.closed:
                self._file.close()
        return self.error


def write_atomically(path: Path, write) -> None:
    """``write(tmp_path)``, then rename over ``path``: a reader never sees a half-written file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_outputs(table_path: Path, events_path: Path, df, summary: dict) -> list[str]:
    """The signal table (CSV or Parquet) and the events file; returns the errors (empty: both written)."""
    errors = []

    def table(p):
        if table_path.suffix == ".parquet":
            df.to_parquet(p, index=False)
        else:
            df.to_csv(p, index=False, float_format="%.9g")

    for path, write in ((table_path, table), (events_path, lambda p: p.write_text(to_json(summary) + "\n"))):
        try:
            write_atomically(path, write)
        except (OSError, ValueError, ImportError) as exc:
            errors.append(f"{path}: {type(exc).__name__}: {exc}")
    return errors


def reserve_sizes(rows: int, columns: int, frames_per_row: float) -> tuple[int, int]:
    """(bytes to reserve for the end of the run, bytes the whole run may write)."""
    tail = rows * columns * CSV_BYTES_PER_VALUE + EVENTS_BYTES + BLF_CONTAINER_BYTES
    return tail, tail + int(rows * frames_per_row * BLF_BYTES_PER_FRAME)
