"""Signals by name: an index map built from a tuple of names (``COL.theta_ref_deg`` is a column)."""

from __future__ import annotations

from collections import namedtuple
from typing import Any


def index_map(name: str, names) -> Any:
    """name -> position, as attributes: ``index_map("Y", ("a", "b")).b == 1``.

    Typed ``Any``: its attributes are the names given at run time, which a type checker cannot see.
    """
    return namedtuple(name, names)(*range(len(names)))
