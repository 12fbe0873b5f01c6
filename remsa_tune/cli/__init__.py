"""Command-line interface: a thin layer over the library (params, analysis, sim, reports).

One module per command under ``commands/`` (its options and what it does with them), the option
groups several commands share in ``options.py``, their shared readers and printers in ``common.py``,
the library's field names said as options in ``flags.py``, and the dispatch in ``app.py``.
"""

from __future__ import annotations

import os

# Before numpy loads OpenBLAS: its idle threads sleep at once instead of spinning for about 0.1 s
# after each call on a large matrix. Spinning is lost CPU on a shared or busy machine (identify:
# about 11 % of its CPU time); the threads and how they split the work, so the numbers, are the same.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")  # isort: skip

from .. import _early as _early  # first: a Ctrl-C during the imports is kept, not a traceback  # isort: skip

from .app import COMMANDS, build_parser, main
from .common import _check as _check  # tests/test_limits.py reads its source
from .flags import COMMAND_FLAGS, FLAGS, cli_message
from .options import COMPENSATIONS, RIG_OPTIONS, SCENARIO

__all__ = [
    "COMMANDS",
    "COMMAND_FLAGS",
    "COMPENSATIONS",
    "FLAGS",
    "RIG_OPTIONS",
    "SCENARIO",
    "build_parser",
    "cli_message",
    "main",
]
