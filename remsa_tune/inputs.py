"""Files the user names, checked before they are opened: a regular file (symlinks followed), not
a folder, a FIFO or a device (a FIFO blocks the reader forever, ``/dev/zero`` never ends), and
not absurdly large for what it should be."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import UserError

#: the largest parameter, tuning, campaign or events file read whole (they are a few kB)
SMALL_FILE_BYTES = 16 * 2**20


def regular_file(path: str | Path, what: str, max_bytes: int | None = SMALL_FILE_BYTES) -> Path:
    """``path`` if it is a regular file of at most ``max_bytes`` (None: any size); else one
    UserError naming it and saying what it is instead. The file is not opened."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise UserError(f"{p}: {what} not found") from None
    except OSError as exc:
        raise UserError(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise UserError(f"{p}: is a folder, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{p}: is not a regular file (a FIFO, a socket or a device), so not a {what}")
    if max_bytes is not None and st.st_size > max_bytes:
        raise UserError(f"{p}: {st.st_size} bytes is too large for a {what} (at most {max_bytes // 2**20} MiB)")
    return p
