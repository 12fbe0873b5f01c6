"""What stops the rig loop and how: the watchdog's settings, the limits and their hard bounds, stop
requests from outside the loop (signals, a full disk, the monitor's Stop button) and the exit codes.

Every stop, whatever its cause, goes through the loop's ONE safe stop (``RigLoop._safe_stop``):
ramp the current to 0, REmSA off, STATUS with the fault code, every log finished. A signal
handler only records the request (:class:`StopRequest`); the loop acts on it between ticks, so a
handler never re-enters the bus or a log writer.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, fields

from ..limits import Limits, _number  # noqa: F401 (Limits re-exported: the schema lives in remsa_tune/limits.py)

#: exit code of each way a run ends (the README's table); the watchdog's faults share 3
WATCHDOG_FAULTS = ("sensor_timeout", "stale_counter", "checksum", "angle_limit", "pressure_limit", "current_limit", "estop")
EXIT_CODES = {
    "completed": 0,
    **{f: 3 for f in WATCHDOG_FAULTS},
    "error": 4,
    "safe_stop_failed": 5,
    "bus_lost": 6,
    "disk_full": 7,
    "foreign_controller": 8,
    "overrun": 9,
    "operator_stop": 10,
    "hangup": 128 + signal.SIGHUP,
    "interrupted": 128 + signal.SIGINT,
    "terminated": 128 + signal.SIGTERM,
}
#: the node-side command time-out (docs/real-bench.md): a drive whose DRIVE_CMD frames stop for this long
#: sets its current to 0 by itself and sends its own STATUS (state fault, fault bus_lost). The digital
#: twin node implements it (rig.twin_node); a real drive must. It equals the longest a tick may be late
#: before the loop stops itself (the hard bound of Watchdog.overrun_late_s, 0.1 s), so a loop within its
#: own limits never trips it, and a dead loop leaves a current on for at most this long.
DRIVE_CMD_TIMEOUT_MS = 100.0
#: the same time-out for a lockstep twin (tests, twins slower than real time): there time is the commands'
#: own, and the loop itself waits this long for a frame (Watchdog.lockstep_timeout_s, its default)
LOCKSTEP_DRIVE_CMD_TIMEOUT_MS = 1000.0
#: the signals the loop turns into a safe stop, and the stop reason of each
SIGNAL_REASONS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated", signal.SIGHUP: "hangup"}


class Fault(Exception):
    """The loop stops: ``reason`` is a STATUS fault name (data/remsa_rig.dbc), ``detail`` one line."""

    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


class StopRequest:
    """A stop asked for from outside the tick (a signal handler, the log's disk, a test hook).

    ``request`` only records: the first reason wins; later ones (a second Ctrl-C during the ramp)
    are kept in ``later`` for the events file and change nothing else.
    """

    __slots__ = ("detail", "later", "reason")

    def __init__(self) -> None:
        self.reason: str | None = None
        self.detail = ""
        self.later: list[str] = []

    def request(self, reason: str, detail: str) -> None:
        if self.reason is None:
            self.reason, self.detail = reason, detail
        else:
            self.later.append(f"{reason}: {detail}")


@contextmanager
def stop_on_signals(stop: StopRequest):
    """SIGINT, SIGTERM and SIGHUP set ``stop`` instead of raising or killing (main thread only:
    Python delivers signals there; a loop run from another thread leaves them alone)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, _frame):
        stop.request(SIGNAL_REASONS[signum], signal.Signals(signum).name)

    previous = {s: signal.signal(s, handler) for s in SIGNAL_REASONS}
    from .. import _early

    if _early.seen():  # a Ctrl-C this program survived (a library swallowed it): a stop before anything moves
        stop.request(SIGNAL_REASONS[signal.SIGINT], "SIGINT")
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


# --- watchdog settings and limits ------------------------------------------------------------


@dataclass(frozen=True)
class Watchdog:
    """When the loop stops on its own. Timeouts of the wall clock are counted in ticks."""

    sensor_timeout_ticks: int = 4  # wall clock: consecutive ticks without a fresh SENSOR frame
    lockstep_timeout_s: float = LOCKSTEP_DRIVE_CMD_TIMEOUT_MS * 1e-3  # lockstep, and the first frame of any run: wait for a SENSOR frame
    stale_ticks: int = 4  # consecutive frames with the same counter
    checksum_failures: int = 3  # consecutive SENSOR frames failing their checksum
    current_ticks: int = 40  # consecutive ticks with the current command beyond the limit
    ramp_s: float = 0.05  # the safe stop's ramp of the current to 0
    overrun_late_s: float = 0.02  # wall clock: a tick that starts later than this after its deadline
    overrun_misses: int = 80  # wall clock: consecutive ticks whose command misses the deadline

    def checked(self, Ts: float) -> Watchdog:
        """This watchdog if every setting is within its hard bounds, else a UserError naming it."""
        bounds = {
            "sensor_timeout_ticks": (1, 40, "ticks", "at most 10 ms without a reading", True),
            "lockstep_timeout_s": (0, 600, "s", "a wait, not a hold", False),
            "stale_ticks": (1, 16, "frames", "the counter's period", True),
            "checksum_failures": (1, 16, "frames", "at most 4 ms on bad readings", True),
            "current_ticks": (1, 400, "ticks", "at most 0.1 s beyond the current limit", True),
            "ramp_s": (Ts, 1.0, "s", "at least one tick, at most 1 s", False),
            "overrun_late_s": (Ts, DRIVE_CMD_TIMEOUT_MS * 1e-3, "s", "a tick later than 0.1 s is a lost loop", False),
            "overrun_misses": (1, 400, "ticks", "at most 0.1 s of late commands", True),
        }
        for f in fields(self):
            lo, hi, unit, why, integer = bounds[f.name]
            # inclusive bounds ("at least one tick" holds at one tick), except a wait, which must be > 0
            _number(f"watchdog {f.name}", getattr(self, f.name), lo, hi, unit, why, integer, open_lo=f.name == "lockstep_timeout_s")
        return self
