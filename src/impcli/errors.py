"""The library's one exception type for bad input."""

from __future__ import annotations


class ImpError(Exception):
    """An error whose message is meant for the user: one clear line, no traceback.

    The line is kept a line whatever the message quotes: a name or value holding a line break
    (a key of a planted weights file, an option value) has it replaced by a space.
    """

    def __init__(self, message: object = "") -> None:
        text = str(message)
        super().__init__(" ".join(part.strip() for part in text.splitlines()) if len(text.splitlines()) > 1 else text)


class ImpWarning(UserWarning):
    """A warning meant for the user (the CLI prints it as one line): the request was adjusted."""
