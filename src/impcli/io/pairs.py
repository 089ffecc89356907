"""Pairs files: which image pairs to match, with intrinsics and ground truth when given.

One pair per line, whitespace-separated; the layout is told by the column count:

- ``name0 name1`` (hloc's).
- ``name0 name1 H[9]`` (11 columns): a homography, row-major, mapping image-0 pixels to
  image-1 pixels.
- ``name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]`` (38 columns, SuperGlue's pairs_with_gt):
  K for the image as stored, T_0to1 (row-major 4x4) maps camera-0 coordinates to camera-1.
  rot0 / rot1 (SuperGlue's upright rotations, in quarter turns) are read and kept. K and T
  hold for the images as stored, so ``imp batch`` matches them as stored; ``imp eval``
  refuses non-zero rotations, because its scores would follow another protocol than the
  file asks for.

Blank lines and comments (``#`` to the end of the line) are skipped. This module is the one
parser: ``imp batch``, ``imp viz`` and ``imp eval`` all read pairs files through it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ImpError
from ..geometry.pose import intrinsics_from_array
from .text import read_text

#: Columns of a pairs_with_gt line and of a homography line.
GT_COLUMNS = 2 + 2 + 9 + 9 + 16
HOMOGRAPHY_COLUMNS = 2 + 9

#: Tolerance on R^T R = I and on the last row of T_0to1; files store about 10 digits.
_RIGID_TOL = 1e-4


@dataclass(frozen=True)
class PairEntry:
    """One line of a pairs file; `line` is its 1-based number, for messages."""

    name0: str
    name1: str
    line: int
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    T_0to1: np.ndarray | None = None
    H: np.ndarray | None = None
    rotations: tuple[int, int] = (0, 0)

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


def _numbers(fields: list[str], where: str) -> np.ndarray:
    values = []
    for text in fields:
        try:
            values.append(float(text))
        except ValueError:
            raise ImpError(f"{where}: {text!r} is not a number (expected numbers after the two image names)") from None
    array = np.array(values, np.float64)
    if not np.all(np.isfinite(array)):
        raise ImpError(f"{where}: NaN or infinity in the numbers")
    return array


def _rotation(value: float, label: str, where: str) -> int:
    if value != int(value):
        raise ImpError(f"{where}: {label} must be an integer number of quarter turns, got {value:g}")
    return int(value)


def _intrinsics(values: np.ndarray, label: str, where: str) -> np.ndarray:
    try:
        return intrinsics_from_array(values)
    except ImpError as exc:
        raise ImpError(f"{where}: {label}: {exc}") from None


def rigid_transform(values: np.ndarray, where: str, label: str = "T_0to1") -> np.ndarray:
    """16 numbers (row-major) as a 4x4 rigid transform; ImpError starting with `where` otherwise."""
    T = np.asarray(values, np.float64).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise ImpError(f"{where}: NaN or infinity in {label}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_TOL):
        raise ImpError(f"{where}: the last row of {label} must be 0 0 0 1")
    if not np.allclose(R.T @ R, np.eye(3), atol=_RIGID_TOL) or np.linalg.det(R) < 0:
        raise ImpError(f"{where}: the rotation part of {label} is not a rotation matrix")
    return T


def _homography(values: np.ndarray, where: str) -> np.ndarray:
    H = values.reshape(3, 3)
    scale = np.abs(H).max()
    if scale == 0 or abs(np.linalg.det(H / scale)) < 1e-12:
        raise ImpError(f"{where}: the homography is singular")
    return H


def parse_pair_line(text: str, where: str, line: int = 0) -> PairEntry | None:
    """Parse one line; None for a blank or comment line; an ImpError starting with `where`
    (e.g. "pairs.txt:3") for anything malformed."""
    fields = _strip_comment(text).split()
    if not fields:
        return None
    name0, name1, rest = fields[0], fields[1] if len(fields) > 1 else "", fields[2:]
    if "\0" in name0 + name1:
        # No file system allows it, and the OS calls that would look the file up refuse it.
        raise ImpError(f"{where}: an image name holds a NUL character")
    if len(fields) == 2:
        return PairEntry(name0, name1, line)
    if len(fields) == HOMOGRAPHY_COLUMNS:
        return PairEntry(name0, name1, line, H=_homography(_numbers(rest, where), where))
    if len(fields) == GT_COLUMNS:
        numbers = _numbers(rest, where)
        rotations = (_rotation(numbers[0], "rot0", where), _rotation(numbers[1], "rot1", where))
        return PairEntry(
            name0, name1, line,
            K0=_intrinsics(numbers[2:11], "K0", where),
            K1=_intrinsics(numbers[11:20], "K1", where),
            T_0to1=rigid_transform(numbers[20:36], where),
            rotations=rotations,
        )
    raise ImpError(
        f"{where}: expected 2 columns (name0 name1), {HOMOGRAPHY_COLUMNS} (name0 name1 H[9]) or {GT_COLUMNS} "
        f"(pairs_with_gt: name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]), got {len(fields)} columns"
    )


def read_pairs(path: str | os.PathLike[str], unique: bool = True) -> list[PairEntry]:
    """All pairs of a file, in order; with `unique`, each (name0, name1) once (the first wins)."""
    path = Path(path)
    lines = read_text(path, "pairs file").splitlines()
    entries: list[PairEntry] = []
    seen: set[tuple[str, str]] = set()
    for number, text in enumerate(lines, start=1):
        entry = parse_pair_line(text, f"{path}:{number}", number)
        if entry is None or (unique and entry.names in seen):
            continue
        seen.add(entry.names)
        entries.append(entry)
    return entries
