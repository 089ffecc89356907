"""Which image pairs to match for a reconstruction, and how well retrieval finds them.

Four strategies, named as on the command line (`parse_pairs_spec`):

- ``exhaustive``: every pair, n (n - 1) / 2 of them (fine up to a few hundred images);
- ``sequential:N``: each image with the N that follow it in name order (video, walk-throughs);
- ``retrieval:K``: each image with its K most similar images by VLAD (:mod:`.retrieval`);
- a path: a pairs file, read by the project's parser (:mod:`impcli.io.pairs`).

Pairs are (name0, name1) with name0 < name1 for the generated ones, each pair once.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ImpError
from ..io.pairs import read_pairs
from .retrieval import DEFAULT_WORDS, global_descriptors, most_similar

#: Image files a reconstruction picks up from a folder.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")

Pair = tuple[str, str]


def list_images(folder: str | Path) -> list[str]:
    """Names (relative, '/'-separated, sorted) of the image files under a folder, subfolders included."""
    root = Path(folder)
    if not root.is_dir():
        raise ImpError(f"image folder not found: {folder}")
    names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))
    if not names:
        raise ImpError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return names


def _ordered(name0: str, name1: str) -> Pair:
    return (name0, name1) if name0 < name1 else (name1, name0)


def exhaustive_pairs(names: Sequence[str]) -> list[Pair]:
    """Every pair of distinct images once."""
    return [_ordered(a, b) for a, b in itertools.combinations(sorted(set(names)), 2)]


def sequential_pairs(names: Sequence[str], overlap: int) -> list[Pair]:
    """Each image with the `overlap` images after it in name order."""
    if overlap < 1:
        raise ImpError(f"sequential pairs need an overlap >= 1, got {overlap}")
    ordered = sorted(set(names))
    return [(ordered[i], ordered[j]) for i in range(len(ordered)) for j in range(i + 1, min(i + 1 + overlap, len(ordered)))]


def retrieval_pairs(descriptors: Mapping[str, np.ndarray], k: int, words: int = DEFAULT_WORDS) -> list[Pair]:
    """Each image with its k most similar images by VLAD; a pair found from both sides counts once."""
    neighbours = most_similar(global_descriptors(descriptors, words=words), k)
    return unique_pairs((name, other) for name, others in neighbours.items() for other in others)


def unique_pairs(pairs: Iterable[Sequence[str]]) -> list[Pair]:
    """Pairs in (smaller, larger) order, each once, self-pairs dropped, first-seen order kept."""
    out = dict.fromkeys(_ordered(str(a), str(b)) for a, b in pairs if a != b)
    return list(out)


@dataclass(frozen=True)
class PairsSpec:
    """A parsed --pairs value: kind is exhaustive, sequential, retrieval or file."""

    kind: str
    number: int = 0
    path: Path | None = None

    @property
    def needs_features(self) -> bool:
        """Retrieval compares the images' descriptors, so features come first."""
        return self.kind == "retrieval"

    def __str__(self) -> str:
        if self.kind == "file":
            return str(self.path)
        return self.kind if self.kind == "exhaustive" else f"{self.kind}:{self.number}"


def parse_pairs_spec(text: str) -> PairsSpec:
    """`exhaustive`, `sequential:N`, `retrieval:K` or the path of an existing pairs file."""
    value = text.strip()
    if value == "exhaustive":
        return PairsSpec("exhaustive")
    kind, sep, number = value.partition(":")
    if sep and kind in ("sequential", "retrieval"):
        try:
            n = int(number)
        except ValueError:
            raise ImpError(f"--pairs {text}: expected {kind}:N with a whole number N") from None
        if n < 1:
            raise ImpError(f"--pairs {text}: N must be at least 1")
        return PairsSpec(kind, n)
    path = Path(value)
    if path.is_file():
        return PairsSpec("file", path=path)
    raise ImpError(f"--pairs {text}: expected exhaustive, sequential:N, retrieval:K or an existing pairs file")


def pairs_from_file(path: str | Path, names: Sequence[str]) -> list[Pair]:
    """The pairs of a pairs file, as (name0, name1); a name that is not an image of the folder is an error."""
    known = set(names)
    pairs = []
    for entry in read_pairs(path):
        missing = [n for n in entry.names if n not in known]
        if missing:
            raise ImpError(f"{path} line {entry.line}: {missing[0]} is not an image of the folder")
        pairs.append(entry.names)
    return unique_pairs(pairs)


def make_pairs(spec: PairsSpec, names: Sequence[str], descriptors: Mapping[str, np.ndarray] | None = None) -> list[Pair]:
    """The pairs a spec asks for among `names`; retrieval needs each image's descriptors."""
    if spec.kind == "exhaustive":
        return exhaustive_pairs(names)
    if spec.kind == "sequential":
        return sequential_pairs(names, spec.number)
    if spec.kind == "retrieval":
        if descriptors is None:
            raise ImpError("retrieval pairs need the images' features first")
        return retrieval_pairs({n: descriptors[n] for n in names if n in descriptors}, spec.number)
    assert spec.path is not None
    return pairs_from_file(spec.path, names)


def retrieval_recall(candidates: Iterable[Sequence[str]], verified: Mapping[Pair, int], min_inliers: int = 15) -> float:
    """Of the pairs exhaustive matching verified with >= min_inliers inliers, the fraction
    among `candidates` (order within a pair ignored); 1.0 when none was verified."""
    good = {_ordered(*pair) for pair, inliers in verified.items() if inliers >= min_inliers}
    if not good:
        return 1.0
    found = {_ordered(str(a), str(b)) for a, b in candidates}
    return len(good & found) / len(good)
