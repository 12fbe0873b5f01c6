"""The parser of every command (one module each under ``commands/``), and ``main``: dispatch, one-line errors, exit codes."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from .. import __version__, _early
from ..errors import InfeasibleError, UserError
from .commands import (
    analyse,
    busload,
    campaign,
    capability,
    codegen,
    demo,
    identify,
    monitor,
    optimise,
    params,
    rtcheck,
    run,
    simulate,
    sweep,
    tuning,
    twin,
)
from .flags import cli_message
from .options import _Parser

#: the commands in the order --help lists them
MODULES = (
    demo,
    campaign,
    analyse,
    simulate,
    sweep,
    identify,
    optimise,
    capability,
    codegen,
    tuning,
    busload,
    run,
    twin,
    rtcheck,
    monitor,
    params,
)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="remsa-tune",
        description="Hardware-in-the-loop testing of rotary electromagnetic "
        "shock absorbers on an electro-hydrostatic bench (after Tornabene et al., IEEE Access "
        "2024): model, identify, tune, generate code, run the rig loop over CAN.",
    )
    ap.add_argument("--version", action="version", version=f"remsa-tune {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for m in MODULES:
        m.add_parser(sub)
    return ap


COMMANDS = {
    "demo": demo.cmd_demo,
    "campaign": campaign.cmd_campaign,
    "analyse": analyse.cmd_analyse,
    "analyze": analyse.cmd_analyse,
    "simulate": simulate.cmd_simulate,
    "params": params.cmd_params,
    "sweep": sweep.cmd_sweep,
    "identify": identify.cmd_identify,
    "optimise": optimise.cmd_optimise,
    "optimize": optimise.cmd_optimise,
    "capability": capability.cmd_capability,
    "codegen": codegen.cmd_codegen,
    "tuning": tuning.cmd_tuning,
    "busload": busload.cmd_busload,
    "run": run.cmd_run,
    "twin": twin.cmd_twin,
    "rtcheck": rtcheck.cmd_rtcheck,
    "monitor": monitor.cmd_monitor,
}


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is at the time (tests and notebooks swap it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value):
        pass

    def format(self, record):
        kind = "" if record.levelno < logging.WARNING else f"{record.levelname.lower()}: "
        return f"remsa-tune: {kind}{record.getMessage()}"


def _setup_logging(quiet: bool) -> None:
    """The library's progress log (logger ``remsa_tune``) on stderr: INFO, or WARNING with --quiet."""
    lg = logging.getLogger("remsa_tune")
    if not any(isinstance(h, _StderrHandler) for h in lg.handlers):
        lg.addHandler(_StderrHandler())
        lg.propagate = False
    lg.setLevel(logging.WARNING if quiet else logging.INFO)


def main(argv: list[str] | None = None) -> int:
    if _early.interrupted():  # Ctrl-C while the program was importing
        print("remsa-tune: interrupted", file=sys.stderr)
        return 130
    try:
        args = build_parser().parse_args(argv)
    except UserError as exc:
        print(f"remsa-tune: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C while the parser is built (it imports gettext, locale): one line too
        print("remsa-tune: interrupted", file=sys.stderr)
        return 130
    _setup_logging(getattr(args, "quiet", False))
    out = sys.modules.get("remsa_tune.reports.output")
    made = len(out.MADE) if out else 0
    code = 1
    try:
        code = _dispatch(args)
        return code
    finally:
        out = sys.modules.get("remsa_tune.reports.output")  # imported by a command that makes a folder
        if code and out is not None:  # a refused or failed command leaves no empty output folder
            out.remove_empty_made(made)


def _dispatch(args) -> int:
    """The command, with the library's refusals and the interrupts as one line and an exit code."""
    try:
        return COMMANDS[args.command](args)
    except UserError as exc:
        print(f"remsa-tune: error: {cli_message(exc, args.command)}", file=sys.stderr)
        return exc.exit_code
    except InfeasibleError as exc:
        print(f"remsa-tune: {cli_message(exc, args.command)}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("remsa-tune: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (`| head`): stop quietly, as a shell tool does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit flush cannot fail again
        return 141  # 128 + SIGPIPE
    except OSError as exc:  # a file the library did not expect to fail (full disk, read-only, gone)
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"remsa-tune: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
