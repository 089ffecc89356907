"""Reading the small text files a user writes (pairs, intrinsics, cameras, ground truth).

One reader, so that every such file gets the same treatment: UTF-8, with or without the byte
order mark Windows editors put first (it is not part of the first name), UTF-16 when it
starts with its byte order mark (Notepad's "Unicode"), and one ImpError line for a file
that is missing, a folder, unreadable or not text.
"""

from __future__ import annotations

import codecs
import os
from pathlib import Path

from ..errors import ImpError


def read_text(path: str | os.PathLike[str], what: str = "file") -> str:
    """The text of `path`; ImpError naming `what` ("pairs file", say) for anything else."""
    path = Path(path)
    if path.is_dir():
        raise ImpError(f"{what} is a directory: {path}")
    if not path.is_file():
        raise ImpError(f"{what} not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ImpError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    encoding = "utf-16" if data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) else "utf-8-sig"
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise ImpError(f"{path}: not a text file ({exc.reason} at byte {exc.start}; save it as UTF-8)") from None


def user_path(value: str | os.PathLike[str]) -> Path:
    """`value` as a Path with a leading ~ expanded; as given when there is no such home folder
    (pathlib raises RuntimeError for '~nosuchuser')."""
    path = Path(value)
    try:
        return path.expanduser()
    except RuntimeError:
        return path
