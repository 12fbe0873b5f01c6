"""Locate the built-in data files: the package ``remsa_tune.data`` (installed from data/), or,
when the package is imported from a source checkout, that checkout's own data/ folder.

A file that is in neither is an incomplete installation and is said so, rather than guessed at
from another folder.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from .errors import UserError

#: a source checkout: remsa_tune/ beside data/ and pyproject.toml (``python -m pytest`` from a clone
#: imports remsa_tune from the checkout, where remsa_tune.data is the data/ folder, not a package)
_CHECKOUT = Path(__file__).resolve().parent.parent


def _roots() -> list[Path]:
    out = []
    try:
        out.append(Path(str(resources.files("remsa_tune.data"))))
    except ModuleNotFoundError:
        pass
    if (_CHECKOUT / "pyproject.toml").is_file() and (_CHECKOUT / "data").is_dir():
        out.append(_CHECKOUT / "data")
    return out


def data_path(name: str) -> Path:
    """Path of a built-in data file, e.g. ``data_path("nominal.toml")``."""
    roots = _roots()
    for root in roots:
        p = root / name
        if p.is_file():
            return p
    where = ", ".join(str(r) for r in roots) or "no remsa_tune.data package and no source checkout"
    raise UserError(
        f"built-in data file '{name}' is missing ({where}): the installation is incomplete; reinstall remsa-tune (python3 -m pip install .)"
    )
