"""The library's one exception type for bad input."""

from __future__ import annotations


class ImpError(Exception):
    """An error whose message is meant for the user: one clear line, no traceback."""
