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


def os_error(path: Path, exc: OSError, what: str = "cannot write") -> UserError:
    reason = exc.strerror or str(exc)
    if exc.errno == errno.ENOSPC:
        reason = "no space left on the device"
    return UserError(f"{path}: {what} ({reason})")


def run_dir(out: str | Path | None, command: str) -> Path:
    """``out`` if given, else a fresh ``remsa-out/<command>-<timestamp>`` folder."""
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
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise os_error(d, exc, "cannot create the output folder") from None
    if not os.access(d, os.W_OK):
        raise UserError(f"{d}: output folder is not writable")
    return d


def claim(path: str | Path, force: bool) -> Path:
    """A path that may be written: refuses an existing file unless ``force``."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a file")
    if path.exists() and not force:
        raise UserError(f"{path}: exists; set force to overwrite it, or choose another output folder", "force")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise os_error(path.parent, exc, "cannot create the folder") from None
    return path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same extension); rename it to ``path`` when the
    block completes, remove it if the block fails. OSError becomes one UserError."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise os_error(path, exc) from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def write_text(path: str | Path, text: str, force: bool = False) -> Path:
    """Write a text file atomically (refusing an existing file unless ``force``)."""
    path = claim(path, force)
    with atomic_path(path) as tmp:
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
    with atomic_path(path) as tmp:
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
