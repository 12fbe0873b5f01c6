"""The monitor as its own process (multiprocessing, spawn): start, URL, close."""

from __future__ import annotations

import logging
import multiprocessing as mp
import socket
import time
from typing import Any, Self

from ..errors import UserError
from .link import MonitorLink

log = logging.getLogger(__name__)
DEFAULT_PORT = 5006


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Monitor:
    """The monitor page's process and its link to the loop::

        with Monitor(port, "run.blf") as mon:
            run_rig(..., telemetry=mon.link, stop_event=mon.link.stop_event)

    ``port`` 0 picks a free port. Serving happens in a spawned process (its own interpreter and
    GIL): the loop's process only writes snapshots into shared memory.
    """

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        title: str = "",
        live: bool = True,
        capacity: int = 1024,
        start_timeout_s: float = 60.0,
        history=None,
        speed: float = 1.0,
    ):
        if not 0 <= int(port) <= 65535:
            raise UserError(f"monitor_port {port}: a TCP port is 0..65535 (0: any free port)", "monitor_port")
        self.port = int(port) or free_port()
        self.title, self.live, self.start_timeout_s = title, live, start_timeout_s
        self.history, self.speed = history, speed  # a replay: the whole run, played by each tab
        self.ctx = mp.get_context("spawn")
        self.link = MonitorLink(capacity, self.ctx)
        self.proc: mp.process.BaseProcess | None = None
        self.url: str | None = None

    def start(self) -> Self:
        from .server import serve, serve_replay

        here, there = self.ctx.Pipe(duplex=False)
        target: Any
        args: tuple
        if self.history is not None:
            target, args = serve_replay, (self.history, self.link, self.port, self.title, self.speed, there)
        else:
            target, args = serve, (self.link, self.port, self.title, self.live, there)
        proc = self.proc = self.ctx.Process(target=target, args=args, name="remsa-monitor", daemon=True)
        proc.start()
        there.close()
        if not here.poll(self.start_timeout_s):
            self.close(0)
            raise UserError(f"monitor_port {self.port}: the monitor did not start within {self.start_timeout_s:g} s", "monitor_port")
        try:
            kind, text = here.recv()
        except EOFError:
            kind, text = "error", f"the monitor process exited with code {proc.exitcode}"
        if kind != "ok":
            self.close(0)
            raise UserError(f"monitor_port {self.port}: cannot serve on 127.0.0.1:{self.port} ({text})", "monitor_port")
        self.url = text
        log.info("live monitor on %s", self.url)
        return self

    def close(self, linger_s: float = 1.0) -> None:
        """Let the page show the last snapshots (up to linger_s), then end the process."""
        if self.proc is None:
            return
        end = time.monotonic() + linger_s
        try:
            while self.proc.is_alive() and self.link.pending and time.monotonic() < end:
                time.sleep(0.02)
            if self.proc.is_alive() and linger_s > 0:
                time.sleep(min(0.3, linger_s))  # one page update after the last drain
        except KeyboardInterrupt:  # a second Ctrl-C: the run has ended already; do not wait for the page
            pass
        self.proc.terminate()
        self.proc.join(5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        self.proc = None

    def __enter__(self) -> Self:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.close()
