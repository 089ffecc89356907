"""Pairs files with ground truth: relative poses (SuperGlue's pairs_with_gt) or homographies.

One pair per line, whitespace-separated; blank lines and lines starting with '#' are skipped.

* Pose:       ``name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]`` (38 columns). K is row-major
  for the image as stored; T_0to1 (row-major 4x4) maps camera-0 coordinates to camera-1.
* Homography: ``name0 name1 H[9]`` (11 columns). H (row-major) maps image-0 pixels to
  image-1 pixels.

The format is told by the column count, and one file holds one format.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import numpy as np

from .. import ImpError
from ..geometry.pose import intrinsics_from_array

POSE = "pose"
HOMOGRAPHY = "homography"
POSE_COLUMNS = 38
HOMOGRAPHY_COLUMNS = 11

#: Tolerance on R^T R = I and on the last row of T_0to1; files store about 10 digits.
_RIGID_TOL = 1e-4


@dataclass(frozen=True)
class PosePair:
    """Two images with intrinsics and the ground-truth relative pose X1 = R X0 + t."""

    name0: str
    name1: str
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    line: int

    kind = POSE


@dataclass(frozen=True)
class HomographyPair:
    """Two images of a plane (or a pure rotation) with x1 ~ H x0."""

    name0: str
    name1: str
    H: np.ndarray
    line: int

    kind = HOMOGRAPHY


Pair = Union[PosePair, HomographyPair]


@dataclass(frozen=True)
class PairsFile:
    """The pairs of one file, all of one kind."""

    path: Path
    kind: str
    pairs: list[Pair]


def _numbers(fields: list[str], where: str) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise ImpError(f"{where}: expected numbers after the two image names") from None
    if not np.all(np.isfinite(values)):
        raise ImpError(f"{where}: NaN or infinity in the ground truth")
    return values


def _rotation(field: str, label: str, where: str) -> int:
    try:
        value = float(field)
    except ValueError:
        raise ImpError(f"{where}: {label} must be an integer, got {field!r}") from None
    if value != 0:
        # SuperGlue turns the image upright by rot x 90 degrees before matching and rotates
        # K and T_0to1 to that frame, so its scores are those of upright images. We match
        # images as stored; accepting the column silently would report numbers under a
        # different protocol than the file asks for.
        raise ImpError(
            f"{where}: {label} = {field} is not supported (only 0): impcli evaluates images "
            "as stored; rotate them upright and rotate K and T_0to1 to match beforehand"
        )
    return 0


def _intrinsics(values: np.ndarray, label: str, where: str) -> np.ndarray:
    try:
        return intrinsics_from_array(values)
    except ImpError as exc:
        raise ImpError(f"{where}: {label}: {exc}") from None


def _rigid_transform(values: np.ndarray, where: str) -> np.ndarray:
    T = values.reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=_RIGID_TOL):
        raise ImpError(f"{where}: the last row of T_0to1 must be 0 0 0 1")
    if not np.allclose(R.T @ R, np.eye(3), atol=_RIGID_TOL) or np.linalg.det(R) < 0:
        raise ImpError(f"{where}: the rotation part of T_0to1 is not a rotation matrix")
    return T


def _homography(values: np.ndarray, where: str) -> np.ndarray:
    H = values.reshape(3, 3)
    scale = np.abs(H).max()
    if scale == 0 or abs(np.linalg.det(H / scale)) < 1e-12:
        raise ImpError(f"{where}: the homography is singular")
    return H


def parse_pair(line: str, where: str, line_number: int = 0) -> Pair:
    """One pair from one line of text; `where` (e.g. "pairs.txt:3") prefixes errors."""
    fields = line.split()
    if len(fields) == POSE_COLUMNS:
        name0, name1 = fields[:2]
        _rotation(fields[2], "rot0", where)
        _rotation(fields[3], "rot1", where)
        values = _numbers(fields[4:], where)
        return PosePair(
            name0=name0,
            name1=name1,
            K0=_intrinsics(values[0:9], "K0", where),
            K1=_intrinsics(values[9:18], "K1", where),
            T_0to1=_rigid_transform(values[18:34], where),
            line=line_number,
        )
    if len(fields) == HOMOGRAPHY_COLUMNS:
        values = _numbers(fields[2:], where)
        return HomographyPair(fields[0], fields[1], _homography(values, where), line=line_number)
    if len(fields) in (2, 4):
        raise ImpError(f"{where}: no ground truth on this line (an image pair only)")
    raise ImpError(
        f"{where}: {len(fields)} columns; expected {POSE_COLUMNS} "
        f"(name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]) or {HOMOGRAPHY_COLUMNS} (name0 name1 H[9])"
    )


def read_pairs(path: Union[str, os.PathLike]) -> PairsFile:
    """Parse a pairs file; ImpError naming file and line for anything malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ImpError(f"pairs file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ImpError(f"cannot read pairs file {path}: {exc}") from None

    pairs: list[Pair] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        where = f"{path}:{number}"
        pair = parse_pair(stripped, where, number)
        if pairs and pair.kind != pairs[0].kind:
            raise ImpError(
                f"{where}: a {pair.kind} pair in a file of {pairs[0].kind} pairs (line {pairs[0].line})"
            )
        pairs.append(pair)
    if not pairs:
        raise ImpError(f"no pairs in {path}")
    return PairsFile(path=path, kind=pairs[0].kind, pairs=pairs)
