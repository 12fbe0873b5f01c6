"""Output folders and files: nothing a user recorded is overwritten without asking (--force)."""

from __future__ import annotations

import json
import math
from datetime import datetime
from pathlib import Path

import numpy as np

from ..errors import UserError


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
    d.mkdir(parents=True, exist_ok=True)
    return d


def claim(path: str | Path, force: bool) -> Path:
    """A path that may be written: refuses an existing file unless ``force``."""
    path = Path(path)
    if path.exists() and not force:
        raise UserError(f"{path}: exists; pass --force to overwrite it, or choose another --out")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_table(df, path: Path, force: bool) -> Path:
    """Write a time history as CSV or Parquet, by the file's extension."""
    path = claim(path, force)
    if path.suffix == ".parquet":
        try:
            df.to_parquet(path, index=False)
        except ImportError:
            raise UserError(f"{path}: writing Parquet needs pyarrow (pip install 'remsa-tune[parquet]'); "
                            "use --format csv") from None
    else:
        df.to_csv(path, index=False, float_format="%.9g")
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


def to_json(obj) -> str:
    """JSON with NaN/inf as null and numpy scalars as plain numbers."""
    return json.dumps(_clean(obj), indent=2)
