"""Ctrl-C while the command line imports: kept, and never swallowed by a library's import.

Imported first by ``cli`` when it runs as the program (``remsa-tune``, ``python -m remsa_tune.cli``).
Until ``main`` starts, SIGINT only records itself, so an early Ctrl-C is never a traceback. From then
on SIGINT is KeyboardInterrupt again (caught by ``main``), with one exception: while a module is being
imported it is recorded and raised when the outermost import returns. Some libraries wrap their
optional imports in a bare ``except:`` (asammdf, which python-can imports, around ``import sympy``:
about a second of the start-up), which swallowed a KeyboardInterrupt raised there: the command then
ran on as if no Ctrl-C had come (issue 20, a campaign signalled 1 s after its start ran to exit 0).
Every SIGINT this handler sees is kept in ``seen()``: a stop handler installed later (the campaign's)
treats one that the process survived as a stop request. (The interpreter's own start-up, before any
of this package runs, cannot be covered.)
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType

_seen: list[int] = []
_installed = False
_live = False  # main has started: outside an import, SIGINT raises KeyboardInterrupt
_deferred = False  # a SIGINT came during an import: raised when the outermost import returns

_IMPORT = "<frozen importlib._bootstrap>"


def _outermost_import(frame: FrameType | None) -> FrameType | None:
    """The outermost frame of the import machinery on the stack, or None when no import runs."""
    outer = None
    while frame is not None:
        if frame.f_code.co_filename == _IMPORT and frame.f_code.co_name == "_find_and_load":
            outer = frame
        frame = frame.f_back
    return outer


def _handler(signum: int, frame: FrameType | None) -> None:
    global _deferred
    _seen.append(signum)
    if not _live:
        return  # still importing the command line: main answers it
    outer = _outermost_import(frame)
    if outer is None:
        raise KeyboardInterrupt
    if _deferred or sys.gettrace() is not None:
        return  # already due (or a debugger traces): kept in seen()
    _deferred = True

    def at_return(fr: FrameType, event: str, _arg):
        global _deferred
        if event == "return" and fr is outer and _deferred:
            _deferred = False
            sys.settrace(None)
            raise KeyboardInterrupt  # from the import statement that began it, outside the library's try
        return at_return

    outer.f_trace = at_return  # a local trace on that frame: its 'return' event raises
    sys.settrace(lambda *_: None)  # tracing on (for the frame above), no frame traced besides it


def install() -> None:
    """Keep Ctrl-C from now on (main thread, and only over Python's own default handler: an embedding
    program's handler, or a SIGINT a background job ignores, is left alone)."""
    global _installed
    if (
        not _installed
        and threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    ):
        signal.signal(signal.SIGINT, _handler)
        _installed = True


# the program (remsa-tune, python -m remsa_tune.cli): from the package's first import on; cli/__main__.py
# installs it too, for a runner (runpy.run_module) whose argv[0] is not yet the program's while the package imports
if sys.argv and sys.argv[0].endswith(("remsa-tune", "cli.py", "-m")):
    install()


def interrupted() -> bool:
    """True if Ctrl-C came while importing; from now on Ctrl-C is KeyboardInterrupt (caught by main),
    raised after the import it came in, if one runs."""
    global _live
    _live = True
    return bool(_seen)


def seen() -> bool:
    """A SIGINT came to this program (with the early handler installed) at any time so far."""
    return bool(_seen)
