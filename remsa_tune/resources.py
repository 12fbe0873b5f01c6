"""Locate the built-in data files (data/ in the source tree, remsa_tune.data when installed)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def data_path(name: str) -> Path:
    """Path of a built-in data file, e.g. ``data_path("nominal.toml")``."""
    try:
        p = Path(str(resources.files("remsa_tune.data").joinpath(name)))
        if p.exists():
            return p
    except ModuleNotFoundError:  # running from a source tree that shadows the installed package
        pass
    return Path(__file__).resolve().parent.parent / "data" / name
