"""The pairs and images a batch works on, and the files it writes for them.

A batch takes its pairs from a pairs file (read by the one parser, :mod:`impcli.io.pairs`) or
from Python: `PairEntry` objects or `(name0, name1)` tuples. Image names are relative to the
image folder, as hloc's are.
"""

from __future__ import annotations

import os
from typing import Iterable, Sequence, Union
from urllib.parse import quote

from .. import ImpError
from ..io.pairs import PairEntry, read_pairs

#: What the API takes as pairs: a pairs file, or the pairs themselves.
PairsLike = Union[str, os.PathLike, Iterable[Union[PairEntry, Sequence[str]]]]


def as_entries(pairs: PairsLike) -> list[PairEntry]:
    """The pairs as PairEntry objects, each (name0, name1) once (the first wins)."""
    if isinstance(pairs, (str, os.PathLike)):
        return read_pairs(pairs)
    entries: list[PairEntry] = []
    seen: set[tuple[str, str]] = set()
    for number, pair in enumerate(pairs, start=1):
        if not isinstance(pair, PairEntry):
            if isinstance(pair, str) or len(pair) != 2:
                raise ImpError(f"pair {number}: expected (name0, name1), got {pair!r}")
            pair = PairEntry(str(pair[0]), str(pair[1]), number)
        if pair.names not in seen:
            seen.add(pair.names)
            entries.append(pair)
    return entries


def image_names(entries: Sequence[PairEntry]) -> list[str]:
    """Every image of the pairs once, in order of first appearance."""
    return list(dict.fromkeys(name for entry in entries for name in entry.names))


def pair_filename(name0: str, name1: str, suffix: str = ".json") -> str:
    """A file name for a pair: the escaped names joined by '+', which escaping never produces."""
    return f"{quote(name0, safe='')}+{quote(name1, safe='')}{suffix}"
