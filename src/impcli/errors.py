"""The library's one exception type for bad input."""

from __future__ import annotations


class ImpError(Exception):
    """An error whose message is meant for the user: one clear line, no traceback."""


class ImpWarning(UserWarning):
    """A warning meant for the user (the CLI prints it as one line): the request was adjusted."""
