"""Output folders and files: nothing a user recorded is overwritten without asking (``force``),
and nothing is left half-written under its final name.

Every file is written to a temporary name beside its destination and renamed into place when
it is complete (:func:`atomic_path`); a failure (full disk, read-only folder, Ctrl-C) removes
the temporary file and raises one :class:`UserError` naming the file.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import numpy as np

from ..errors import UserError

_UMASK = os.umask(0o022)
os.umask(_UMASK)


def os_error(path: Path, exc: OSError, what: str = "cannot write") -> UserError:
    reason = exc.strerror or str(exc)
    if exc.errno == errno.ENOSPC:
        reason = "no space left on the device"
    return UserError(f"{path}: {what} ({reason})")


def foreign_files(folder: str | Path, manifest: str = "manifest.json") -> str | None:
    """Why ``folder`` is not wholly a folder remsa-tune made (None: it is, or it is empty): it has no
    manifest of ours (``manifest``, with a ``files`` table), or it holds entries the manifest does not list
    (a user's files). What ``force`` may replace is only what the tool itself wrote."""
    folder = Path(folder)
    entries = sorted(p.name for p in folder.iterdir()) if folder.is_dir() else []
    if not entries:
        return None
    try:
        man = json.loads((folder / manifest).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        man = None
    if not isinstance(man, dict) or not isinstance(man.get("files"), dict):
        return f"it has no {manifest} of remsa-tune, so remsa-tune did not make it"
    foreign = [n for n in entries if n != manifest and (n not in man["files"] or (folder / n).is_symlink() or not (folder / n).is_file())]
    if foreign:
        return f"it holds files its {manifest} does not list ({', '.join(foreign[:5])}{', ...' if len(foreign) > 5 else ''})"
    return None


#: the folders run_dir made in this process (with the parents it made for them): the command line
#: removes those a refused command left empty (remove_empty_made)
MADE: list[Path] = []


def remove_empty_made(since: int = 0) -> None:
    """Remove the folders of ``MADE[since:]`` that are still empty (deepest first); a folder that holds
    anything, or that another process has filled meanwhile, stays."""
    made, MADE[since:] = MADE[since:], []
    for d in sorted(set(made), key=lambda p: len(p.absolute().parts), reverse=True):
        with contextlib.suppress(OSError):
            d.rmdir()  # only an empty folder: rmdir refuses any other


def run_dir(out: str | Path | None, command: str) -> Path:
    """``out`` if given, else a fresh ``remsa-out/<command>-<timestamp>`` folder (recorded in MADE
    when this call makes it)."""
    if out is not None:
        d = Path(out)
    else:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        d = Path("remsa-out") / f"{command}-{stamp}"
        k = 1
        while d.exists():
            d = Path("remsa-out") / f"{command}-{stamp}-{k}"
            k += 1
    if d.exists() and not d.is_dir():
        raise UserError(f"{d}: exists and is not a folder")
    new = [a for a in (d, *d.parents) if not a.exists()]
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise os_error(d, exc, "cannot create the output folder") from None
    MADE.extend(new)
    if not os.access(d, os.W_OK):
        raise UserError(f"{d}: output folder is not writable")
    return d


def claim(path: str | Path, force: bool) -> Path:
    """A path that may be written: refuses an existing file unless ``force``."""
    path = Path(path)
    if path.is_symlink():
        raise UserError(f"{path}: is a symbolic link; remsa-tune never writes through one (name the file itself)")
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a file")
    if path.exists() and not force:
        raise UserError(f"{path}: exists; set force to overwrite it, or choose another output folder", "force")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise os_error(path.parent, exc, "cannot create the folder") from None
    return path


def hold(path: str | Path, force: bool) -> tuple[int, bool]:
    """Claim ``path`` for one writer for as long as the returned descriptor is open: created
    exclusively (O_EXCL: of two runs started together exactly one gets it) unless ``force`` (then
    an existing file is taken over), never through a symbolic link (O_NOFOLLOW), and locked
    (flock), so that a second writer is refused while this one holds it, even with ``force``.
    Returns (descriptor, whether this call created the file)."""
    import fcntl

    path = claim(path, force)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        created = True
    except FileExistsError:
        if not force:
            raise UserError(f"{path}: exists; set force to overwrite it, or choose another output folder", "force") from None
        try:
            fd = os.open(path, os.O_WRONLY | os.O_NOFOLLOW)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise UserError(f"{path}: is a symbolic link; remsa-tune never writes through one (name the file itself)") from None
            raise os_error(path, exc) from None
        created = False
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise UserError(f"{path}: is a symbolic link; remsa-tune never writes through one (name the file itself)") from None
        raise os_error(path, exc) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise UserError(f"{path}: in use by another run of remsa-tune; choose another output") from None
    return fd, created


def _unique_tmp(path: Path) -> Path:
    """A new, empty temporary file beside ``path`` (same extension), created exclusively: its name is this writer's alone."""
    import tempfile

    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.partial-", suffix=path.suffix)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # the mode a plain open() would give (mkstemp makes it private)
    finally:
        os.close(fd)
    return Path(name)


@contextlib.contextmanager
def atomic_path(path: str | Path, exclusive: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same extension, a name of its own); rename it to
    ``path`` when the block completes, remove it if the block fails. ``exclusive``: the file appears
    only if ``path`` does not exist by then (a hard link, which never replaces), so a writer that
    started later and finished first is never overwritten. OSError becomes one UserError."""
    path = Path(path)
    tmp: Path | None = None
    try:
        tmp = _unique_tmp(path)
        yield tmp
        if path.is_symlink():
            raise UserError(f"{path}: is a symbolic link; remsa-tune never writes through one (name the file itself)")
        if exclusive:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise UserError(f"{path}: was created by another writer meanwhile; nothing was overwritten", "force") from None
        else:
            os.replace(tmp, path)
    except OSError as exc:
        raise os_error(path, exc) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                tmp.unlink()


def write_text(path: str | Path, text: str, force: bool = False) -> Path:
    """Write a text file atomically (refusing an existing file unless ``force``)."""
    path = claim(path, force)
    with atomic_path(path, exclusive=not force) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def write_table(columns, path: Path, force: bool) -> Path:
    """Write a table (a dict of name -> 1-D array, or a pandas DataFrame) as CSV or Parquet, by
    the file's extension, with pyarrow's writers."""
    import pyarrow as pa

    path = claim(path, force)
    if isinstance(columns, dict):  # float columns straight from their buffers (pa.array would import pandas)
        arrays = [np.ascontiguousarray(v, dtype=np.float64) for v in columns.values()]
        table = pa.Table.from_arrays(
            [pa.Array.from_buffers(pa.float64(), len(a), [None, pa.py_buffer(a)]) for a in arrays], names=list(columns)
        )
    else:
        table = pa.Table.from_pandas(columns, preserve_index=False)
    with atomic_path(path, exclusive=not force) as tmp:
        if path.suffix == ".parquet":
            import pyarrow.parquet as pq

            pq.write_table(table, tmp)
        else:
            import csv
            import io

            import pyarrow.csv as pc

            head = io.StringIO()
            csv.writer(head, lineterminator="\n").writerow(table.column_names)  # quoted only where needed
            with open(tmp, "wb") as fh:
                fh.write(head.getvalue().encode("utf-8"))
                pc.write_csv(table, fh, pc.WriteOptions(include_header=False))
    return path


def _clean(o):
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    return o


def _number_or_null(o):
    """A value JSON has no type for (an array, a Decimal): its float, or null if not finite."""
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    v = float(o)
    return v if math.isfinite(v) else None


def to_json(obj, indent: int | None = 2) -> str:
    """Strict JSON, the one way remsa-tune writes JSON: NaN and +-inf as explicit nulls, numpy
    scalars and arrays as plain numbers and lists, paths as strings, anything else by its float.
    ``allow_nan=False``: no ``NaN`` or ``Infinity`` token can reach a file (they are not JSON)."""
    return json.dumps(_clean(obj), indent=indent, allow_nan=False, default=_number_or_null)
