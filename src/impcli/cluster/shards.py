"""Shard files: the unit of work of a distributed batch, and how it survives a crash.

A shard is a slice of the images (features) or of the pairs (matches) of a run. Its task
writes one file in OUT/shards/, which is an ordinary store of the batch engine
(:class:`~impcli.batch.FeatureStore` or :class:`~impcli.batch.MatchStore`, with the run's
settings recorded), plus one attribute, `failures` (JSON), written last. The file is written
under a temporary name and renamed into place, so a shard file that exists is finished:

- a worker killed mid-shard leaves only a temporary file (removed by the next run), and the
  shard is run again elsewhere;
- a shard file left by a client that was killed is merged by the next run, never redone;
- a task whose shard file already exists returns at once (Dask may rerun a finished task
  whose small result was lost with a worker).

The name holds a digest of the kind, the settings and the items (with their intrinsics), so
a shard of other settings or other pairs never stands in for this one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import h5py

from ..batch.stores import FeatureStore, MatchStore
from ..errors import ImpError
from ..io.pairs import PairEntry
from ..io.results import to_json

#: The folder of OUT that holds the shard files while a run is under way.
SHARDS_DIR = "shards"
FEATURES, MATCHES = "features", "matches"
#: Attribute of a shard file: what failed in it, as JSON (images: {name: reason}; pairs:
#: [[name0, name1, reason], ...]).
FAILURES_ATTR = "failures"

_DIGEST_CHARS = 16
_STORES = {FEATURES: FeatureStore, MATCHES: MatchStore}


@dataclass(frozen=True)
class ShardResult:
    """What a finished shard task hands back: small, so Dask moves it cheaply.

    `items` are the shard's image names, or its pairs as (name0, name1); `failures` maps an
    image to its reason (features), or lists (name0, name1, reason) in pair order (matches).
    """

    path: str
    items: tuple[Any, ...]
    failures: Any


def pair_item(entry: PairEntry) -> list[Any]:
    """A pair as it enters the shard digest: the names and the intrinsics it is matched with."""
    return [entry.name0, entry.name1,
            None if entry.K0 is None else entry.K0.tolist(), None if entry.K1 is None else entry.K1.tolist()]


def shard_path(folder: Path, kind: str, settings: dict[str, Any], items: Sequence[Any]) -> Path:
    """OUT/shards/<kind>-<digest>.h5 for these settings and items."""
    text = to_json([kind, settings, list(items)])
    return folder / f"{kind}-{hashlib.sha256(text.encode('utf-8')).hexdigest()[:_DIGEST_CHARS]}.h5"


@contextlib.contextmanager
def writing_shard(path: Path, kind: str, settings: dict[str, Any]) -> Iterator[Any]:
    """Yield the store of a shard under a temporary name; rename it to `path` on success.

    The temporary name is unique to this attempt, so two workers running the same shard
    (a retry beside a slow first try) never write the same file.
    """
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        yield _STORES[kind](tmp, settings)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    os.replace(tmp, path)


def set_failures(store: Any, failures: Any) -> None:
    """Record the shard's failures in its file (the last write before the rename)."""
    with h5py.File(store.path, "a") as f:
        f.attrs[FAILURES_ATTR] = to_json(failures)


def read_failures(path: Path) -> Any:
    """The failures recorded in a finished shard file."""
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs[FAILURES_ATTR])


def open_shard(path: Path, kind: str, settings: dict[str, Any]) -> Any:
    """The store of a finished shard file, or None when it is unreadable or of other settings."""
    try:
        store = _STORES[kind].open(path)
    except (ImpError, OSError):
        return None
    return store if store.settings == json.loads(to_json(settings)) else None


def leftovers(folder: Path, kind: str, settings: dict[str, Any]) -> list[Any]:
    """The finished shard files of `kind` with these settings in `folder` (an earlier run's)."""
    found = (open_shard(path, kind, settings) for path in sorted(folder.glob(f"{kind}-*.h5")))
    return [store for store in found if store is not None]


def remove_temporary(folder: Path) -> int:
    """Delete the temporary files of interrupted shard writes; the number deleted.

    Only called while this run's client holds the output folder and no task of its own runs.
    """
    removed = 0
    for path in folder.glob(".*.tmp"):
        with contextlib.suppress(OSError):
            path.unlink()
            removed += 1
    return removed


def remove_shard(path: Path) -> None:
    """Delete a shard file once merged (its content is in features.h5 / matches.h5 now)."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
