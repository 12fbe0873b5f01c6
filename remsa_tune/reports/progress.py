"""One updating progress line on a terminal (tqdm on stderr); nothing when not a terminal."""

from __future__ import annotations

import sys


def progress_bar(total: int | None, desc: str, enabled: bool = True):
    """A tqdm bar on stderr, disabled when ``enabled`` is false or stderr is not a terminal."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, disable=not enabled or not sys.stderr.isatty(), dynamic_ncols=True)
