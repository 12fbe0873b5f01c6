"""Errors that reach the user as one line and an exit code, never a traceback.

Library errors name what the library knows: a file, a key, a field (``duration_s``,
``force``). ``fields`` lists the field names a message mentions, so that a front end can say
them in its own terms (the CLI turns ``duration_s`` into ``--duration``, see ``cli.FLAGS``).
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user (file, option, value). The CLI prints it as one line, exit 2."""

    exit_code = 2

    def __init__(self, message: str, *fields: str) -> None:
        super().__init__(message)
        self.fields = fields


class InfeasibleError(Exception):
    """A well-formed request that has no acceptable answer (for example no stable tuning). Exit 1.

    ``fields`` as for :class:`UserError` (a refusal may say which field overrides it)."""

    exit_code = 1

    def __init__(self, message: str, *fields: str) -> None:
        super().__init__(message)
        self.fields = fields
