"""Pairs files: which image pairs to match, optionally with intrinsics and ground truth.

Two layouts, one pair per line:

- hloc's: `name0 name1`
- SuperGlue's pairs_with_gt: `name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]` (38 columns).
  The intrinsics are used for matching; T_0to1 is kept for evaluation and plots. rot0 / rot1
  (SuperGlue's upright rotations) are read and ignored: keypoints and K both stay in the frame
  of the image as stored, where the two agree anyway.

Blank lines and comments (`#` to the end of the line) are skipped.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import ImpError
from ..geometry.pose import intrinsics_from_array

#: Columns of a pairs_with_gt line.
GT_COLUMNS = 2 + 2 + 9 + 9 + 16


@dataclass(frozen=True)
class PairEntry:
    """One line of a pairs file; `line` is its 1-based number, for messages."""

    name0: str
    name1: str
    line: int
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_0to1: np.ndarray | None = None

    @property
    def names(self) -> tuple[str, str]:
        return self.name0, self.name1


def _strip_comment(line: str) -> str:
    # A '#' starts a comment at the start of a line or after whitespace, so that an image
    # called 'shot#3.jpg' keeps its name.
    if line.lstrip().startswith("#"):
        return ""
    for i, ch in enumerate(line):
        if ch == "#" and line[i - 1].isspace():
            return line[:i]
    return line


def parse_pair_line(text: str, line: int, source: str = "pairs") -> PairEntry | None:
    """Parse one line; None for a blank or comment line; ImpError naming the line otherwise."""
    fields = _strip_comment(text).split()
    if not fields:
        return None
    where = f"{source}:{line}"
    if len(fields) == 2:
        return PairEntry(fields[0], fields[1], line)
    if len(fields) != GT_COLUMNS:
        raise ImpError(
            f"{where}: expected 2 columns 'name0 name1' or {GT_COLUMNS} (pairs_with_gt: name0 name1 "
            f"rot0 rot1 K0[9] K1[9] T_0to1[16]), got {len(fields)}"
        )
    try:
        numbers = np.array([float(v) for v in fields[2:]], np.float64)
    except ValueError:
        bad = next(v for v in fields[2:] if not _is_number(v))
        raise ImpError(f"{where}: {bad!r} is not a number") from None
    try:
        K0 = intrinsics_from_array(numbers[2:11])
        K1 = intrinsics_from_array(numbers[11:20])
    except ImpError as exc:
        raise ImpError(f"{where}: {exc}") from None
    T = numbers[20:36].reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise ImpError(f"{where}: T_0to1 contains NaN or infinity")
    return PairEntry(fields[0], fields[1], line, K0, K1, T)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_pairs(path: str | os.PathLike[str]) -> list[PairEntry]:
    """All pairs of a file, in order, each (name0, name1) once (the first line wins)."""
    path = Path(path)
    if not path.is_file():
        raise ImpError(f"pairs file not found: {path}" if not path.is_dir() else f"pairs file is a directory: {path}")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise ImpError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from None
    entries: list[PairEntry] = []
    seen: set[tuple[str, str]] = set()
    for number, text in enumerate(lines, start=1):
        entry = parse_pair_line(text, number, str(path))
        if entry is not None and entry.names not in seen:
            seen.add(entry.names)
            entries.append(entry)
    return entries
