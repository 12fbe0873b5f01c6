"""Progress of long work: ``logging`` for the record, one updating tqdm line on a terminal.

The library reports through the ``remsa_tune`` logger (a front end decides where it goes; the CLI
sends INFO to stderr unless ``--quiet``) and draws a progress bar only when stderr is a terminal,
so a log file, a pipe or a notebook cell gets a few lines, not one per iteration.
"""

from __future__ import annotations

import logging
import sys

log = logging.getLogger("remsa_tune")


def bar(total: int | None = None, desc: str = "", enabled: bool = True, unit: str = "it"):
    """A tqdm progress bar on stderr, disabled unless ``enabled`` and stderr is a terminal."""
    from tqdm import tqdm

    on = enabled and hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not on, leave=False, dynamic_ncols=True)
