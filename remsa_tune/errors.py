"""Errors that reach the user as one line and an exit code, never a traceback."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user (file, option, value). The CLI prints it as one line, exit 2."""

    exit_code = 2


class InfeasibleError(Exception):
    """A well-formed request that has no acceptable answer (for example no stable tuning). Exit 1."""

    exit_code = 1
