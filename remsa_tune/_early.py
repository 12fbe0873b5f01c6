"""Ctrl-C while the command line is still importing: kept, and answered by ``cli.main`` in one line.

Imported first by ``cli`` when it runs as the program (``remsa-tune``, ``python -m remsa_tune.cli``):
until ``main`` starts, SIGINT only records itself, so an early Ctrl-C is never a traceback. (The
interpreter's own start-up, before any of this package runs, cannot be covered.)
"""

from __future__ import annotations

import signal
import sys
import threading

_seen: list[int] = []
_installed = False
if (
    sys.argv
    and sys.argv[0].endswith(("remsa-tune", "cli.py", "-m"))
    and threading.current_thread() is threading.main_thread()
    and signal.getsignal(signal.SIGINT) is signal.default_int_handler
):
    signal.signal(signal.SIGINT, lambda signum, _frame: _seen.append(signum))
    _installed = True


def interrupted() -> bool:
    """True if Ctrl-C came while importing; from now on Ctrl-C is KeyboardInterrupt again (caught by main)."""
    global _installed
    if _installed and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
        _installed = False
    return bool(_seen)
