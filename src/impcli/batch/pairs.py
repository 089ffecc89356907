"""The pairs and images a batch works on, and the files it writes for them.

A batch takes its pairs from a pairs file (read by the one parser, :mod:`impcli.io.pairs`) or
from Python: `PairEntry` objects or `(name0, name1)` tuples. Image names are relative to the
image folder, as hloc's are, and must stay inside it: `image_path` refuses absolute names and
names that lead out of the folder through `..` or a symbolic link.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Iterable, Sequence, Union
from urllib.parse import quote

from ..errors import ImpError
from ..io.pairs import PairEntry, read_pairs

#: What the API takes as pairs: a pairs file, or the pairs themselves.
PairsLike = Union[str, os.PathLike, Iterable[Union[PairEntry, Sequence[str]]]]

#: The reason every refused name starts with, so that failures.txt tells it apart from an
#: image that is missing ("image not found") or unreadable ("corrupt").
OUTSIDE = "outside the image folder"

#: Longest per-pair file name, in UTF-8 bytes. File systems allow 255; the rest is room for
#: the temporary name of an atomic write (`.NAME.xxxxxxxx.tmp`).
MAX_FILENAME_BYTES = 200

# Names Windows reserves for devices, with any extension ("CON.jpg+b.jpg.json" is one).
_WINDOWS_DEVICES = {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(10)), *(f"LPT{i}" for i in range(10))}
_DIGEST_CHARS = 16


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


def image_path(images: Path, name: str) -> Path:
    """The file of image `name` in the folder `images`; ImpError if it lies outside the folder.

    The path is checked after resolving `..` and symbolic links, so a link inside the folder
    that points elsewhere is refused too. A missing file is not an error here: it is reported
    as "not found" when it is read.
    """
    if "\0" in name:
        raise ImpError(f"not a file name: {name!r} holds a NUL character")
    if PurePosixPath(name).is_absolute() or PureWindowsPath(name).is_absolute():
        raise ImpError(f"{OUTSIDE}: {name} is an absolute name; names are relative to the image folder")
    path = images / name
    resolved = path.resolve()
    if not resolved.is_relative_to(images.resolve()):
        how = "leads to" if ".." in PurePosixPath(name).parts else "links to"
        raise ImpError(f"{OUTSIDE}: {name} {how} {resolved}")
    return path


def pair_filename(name0: str, name1: str, suffix: str = ".json") -> str:
    """A file name for a pair that every file system accepts.

    Normally the escaped names joined by '+' (escaping leaves only letters, digits, `_.-~`
    and `%XX`, and never produces '+'). A name longer than MAX_FILENAME_BYTES, or one Windows
    reserves, is cut and ends in '=' and a hash of both names ('=' is never produced by
    escaping either), so it stays unique and stable between runs. The file itself holds the
    full names.
    """
    stem = f"{quote(name0, safe='')}+{quote(name1, safe='')}"
    reserved = stem.split(".", 1)[0].split("+", 1)[0].upper() in _WINDOWS_DEVICES
    if len(stem) + len(suffix.encode("utf-8")) <= MAX_FILENAME_BYTES and not reserved:
        return stem + suffix
    digest = hashlib.sha256(f"{name0}\0{name1}".encode("utf-8")).hexdigest()[:_DIGEST_CHARS]
    room = MAX_FILENAME_BYTES - len(suffix.encode("utf-8")) - 1 - _DIGEST_CHARS
    head = (f"_{stem}" if reserved else stem)[:room]
    if "%" in head[-2:]:  # do not end inside an escape
        head = head[: head.rindex("%")]
    return f"{head}={digest}{suffix}"
