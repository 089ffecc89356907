"""Evaluation pairs: every line of the file must carry ground truth, of one kind per file.

The lines are read by the one pairs parser, :mod:`impcli.io.pairs`:

* Pose:       ``name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]`` (38 columns).
* Homography: ``name0 name1 H[9]`` (11 columns).

Stricter than matching: a line without ground truth is an error, and so are non-zero
rot0 / rot1 (see :func:`_check_upright`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import numpy as np

from ..errors import ImpError
from ..io.pairs import PairEntry
from ..io.pairs import read_pairs as read_entries

POSE = "pose"
HOMOGRAPHY = "homography"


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


def _check_upright(entry: PairEntry, where: str) -> None:
    for label, value in zip(("rot0", "rot1"), entry.rotations):
        if value != 0:
            # SuperGlue turns the image upright by rot x 90 degrees before matching and rotates
            # K and T_0to1 to that frame, so its scores are those of upright images. We match
            # images as stored; accepting the column silently would report numbers under a
            # different protocol than the file asks for.
            raise ImpError(
                f"{where}: {label} = {value} is not supported (only 0): impcli evaluates images "
                "as stored; rotate them upright and rotate K and T_0to1 to match beforehand"
            )


def _with_ground_truth(entry: PairEntry, where: str) -> Pair:
    if entry.T_0to1 is not None:
        assert entry.K0 is not None and entry.K1 is not None  # io.pairs reads K0, K1 with T_0to1
        _check_upright(entry, where)
        return PosePair(entry.name0, entry.name1, entry.K0, entry.K1, entry.T_0to1, line=entry.line)
    if entry.H is not None:
        return HomographyPair(entry.name0, entry.name1, entry.H, line=entry.line)
    raise ImpError(f"{where}: no ground truth on this line (an image pair only)")


def read_pairs(path: Union[str, os.PathLike]) -> PairsFile:
    """Parse a pairs file; ImpError naming file and line for anything malformed."""
    path = Path(path)
    pairs: list[Pair] = []
    for entry in read_entries(path, unique=False):
        where = f"{path}:{entry.line}"
        pair = _with_ground_truth(entry, where)
        if pairs and pair.kind != pairs[0].kind:
            raise ImpError(
                f"{where}: a {pair.kind} pair in a file of {pairs[0].kind} pairs (line {pairs[0].line})"
            )
        pairs.append(pair)
    if not pairs:
        raise ImpError(f"no pairs in {path}")
    return PairsFile(path=path, kind=pairs[0].kind, pairs=pairs)
