"""What the user gives, checked before it is used.

* Files the user names, checked before they are opened: a regular file (symlinks followed), not
  a folder, a FIFO or a device (a FIFO blocks the reader forever, ``/dev/zero`` never ends), and
  not absurdly large for what it should be.
* :func:`bounded`, the one check of a number against its range (options, file keys, watchdog
  settings, header values).
* :func:`parse_toml` and :func:`parse_json`, which read a file's text with its nesting depth and
  its integers' size limited (one line, exit 2, instead of a RecursionError or a ValueError).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import stat
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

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


# --- one bounded-number check ------------------------------------------------------------------

#: what went wrong with a value (the keys of ``say``): not a number (a string, a bool), too large to
#: be a float, NaN or infinite, below the low end, above the high end, not a whole number
VIOLATIONS = ("type", "overflow", "finite", "low", "high", "integer")


def violation(value: Any, lo: float = -math.inf, hi: float = math.inf, *, low_open=False, high_open=False, integer=False) -> str | None:
    """Which rule of :data:`VIOLATIONS` ``value`` breaks (the first), or None if it is a number
    within the interval (``low_open``/``high_open``: that end excluded)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return "type"
    try:
        v = float(value)
    except OverflowError:
        return "overflow"
    if not math.isfinite(v):
        return "finite"
    if (v <= lo) if low_open else (v < lo):
        return "low"
    if (v >= hi) if high_open else (v > hi):
        return "high"
    if integer and not v.is_integer():
        return "integer"
    return None


def interval(lo: float, hi: float, low_open: bool = False, high_open: bool = False, unit: str = "") -> str:
    """``[lo, hi] unit``, with ``(`` or ``)`` at an open end."""
    return f"{'(' if low_open else '['}{lo:g}, {hi:g}{')' if high_open else ']'}" + (f" {unit}" if unit else "")


def bounded(
    field: str,
    value: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    unit: str = "",
    *,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    why: str = "",
    label: str | None = None,
    say: str | Mapping[str, str] | None = None,
    fields: Iterable[str] | None = None,
) -> float:
    """``value`` as a float if it is a finite number in the interval, else one UserError naming
    ``field`` (or ``fields``). The ONE bound check of the package: every option, file key,
    watchdog setting and header value goes through it.

    The message is ``say`` (one template, or one per :data:`VIOLATIONS` kind with ``"*"`` for the
    rest), formatted with ``label`` (default ``field``), ``value``, ``lo``, ``hi``, ``unit``,
    ``range`` (:func:`interval`), ``why`` and ``kind`` ("a number" or "a whole number"); without
    it: ``label value: must be a number in [lo, hi] unit (why)``."""
    bad = violation(value, lo, hi, low_open=low_open, high_open=high_open, integer=integer)
    if bad is None:
        return float(value)
    if isinstance(say, Mapping):
        template = say.get(bad, say.get("*"))
    else:
        template = say
    if template is None:
        template = "{label} {value!r}: must be {kind} in {range}" + (" ({why})" if why else "")
    msg = template.format(
        label=label or field,
        value=value,
        lo=lo,
        hi=hi,
        unit=unit,
        range=interval(lo, hi, low_open, high_open, unit),
        why=why,
        kind="a whole number" if integer else "a number",
    )
    raise UserError(msg, *(fields if fields is not None else (field,)))


# --- TOML and JSON read with their nesting and number sizes limited ----------------------------

#: deepest nesting of tables/arrays a parameter, tuning, campaign or events file may have (they
#: use 4); without a limit a hand-made file of 5000 ``[`` ends the parser in a RecursionError
MAX_NESTING = 32
#: most digits of an integer in a file (a seed is at most 19): Python refuses to convert more than
#: 4300 digits with a ValueError, and a smaller huge integer overflows every float that follows
MAX_INT_DIGITS = 30


_TOO_LARGE = f"an integer of more than {MAX_INT_DIGITS} digits is too large for any setting"
_TOO_DEEP = f"nested deeper than {MAX_NESTING} levels of tables or lists (no remsa-tune file is)"


class _TooManyDigits:
    """Stands for an integer too long to convert, so that the tree walk names its key."""


def _json_int(s: str) -> int | _TooManyDigits:
    return _TooManyDigits() if len(s.lstrip("-")) > MAX_INT_DIGITS else int(s)


def _check_tree(data: Any, where: str) -> Any:
    """``data`` if no container nests deeper than MAX_NESTING and no integer is longer than
    MAX_INT_DIGITS (walked without recursion: the tree itself may be deep). The key of a too
    large integer is named (``bench.k_h``)."""
    stack: list[tuple[Any, int, str]] = [(data, 0, "")]
    while stack:
        obj, depth, key = stack.pop()
        if isinstance(obj, dict):
            children = [(v, f"{key}.{k}" if key else str(k)) for k, v in obj.items()]
        elif isinstance(obj, list):
            children = [(v, f"{key}[{i}]") for i, v in enumerate(obj)]
        else:
            huge = isinstance(obj, int) and not isinstance(obj, bool) and abs(obj) >= 10**MAX_INT_DIGITS
            if huge or isinstance(obj, _TooManyDigits):
                raise UserError(f"{where}: {key or 'a value'}: {_TOO_LARGE}")
            continue
        if depth >= MAX_NESTING:
            raise UserError(f"{where}: {_TOO_DEEP}")
        stack.extend((c, depth + 1, k) for c, k in children)
    return data


def parse_toml(text: str, where: str) -> dict[str, Any]:
    """``tomllib.loads(text)`` with nesting and integers limited: one UserError naming ``where``
    for those; a syntax error stays a ``tomllib.TOMLDecodeError`` for the caller to word."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        raise
    except RecursionError:
        raise UserError(f"{where}: {_TOO_DEEP}") from None
    except ValueError:  # int(): more than 4300 digits
        raise UserError(f"{where}: {_TOO_LARGE}") from None
    return _check_tree(data, where)


def parse_json(text: str, where: str) -> Any:
    """``json.loads(text)`` with nesting and integers limited: one UserError naming ``where`` for
    those; a syntax error stays a ``json.JSONDecodeError`` for the caller to word."""
    try:
        data = json.loads(text, parse_int=_json_int)
    except RecursionError:
        raise UserError(f"{where}: {_TOO_DEEP}") from None
    return _check_tree(data, where)
