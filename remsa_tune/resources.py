"""Locate the built-in data files (the package ``remsa_tune.data``, installed from data/).

There is one place they come from: the installed package. A missing package or file is an
incomplete installation and is said so, rather than guessed at from another folder.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import UserError


def data_path(name: str) -> Path:
    """Path of a built-in data file, e.g. ``data_path("nominal.toml")``."""
    try:
        root = resources.files("remsa_tune.data")
    except ModuleNotFoundError:
        raise UserError(
            "the built-in data package remsa_tune.data is not installed (a source tree on the path "
            "without installing it?); install remsa-tune with: python3 -m pip install ."
        ) from None
    p = Path(str(root.joinpath(name)))
    if not p.is_file():
        raise UserError(
            f"built-in data file '{name}' is missing from {root}: the installation is incomplete; "
            "reinstall remsa-tune (python3 -m pip install .)"
        )
    return p
