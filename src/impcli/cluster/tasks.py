"""The worker side of a distributed batch: one task per shard, on the batch engine's stages.

`extract_shard` and `match_shard` are what the client submits to Dask. Each runs the
one-machine code (`batch.runner.extract_all` / `match_all`) on its slice into a shard file
(:mod:`.shards`), so a pair is matched by exactly the same calls as in `imp batch` without a
cluster, and gives the same numbers. The matcher (network and extractor) is loaded once per
worker process and kept for every later task with the same options (`worker_matcher`).

The functions are module-level, so Dask sends them by reference: every worker needs the
same impcli installed. Both tasks check that the worker's matcher has the client's settings
(same weights, same version), and refuse to write a shard otherwise.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from ..batch.runner import BatchCounts, NoProgress, extract_all, feature_settings, match_all, match_settings
from ..batch.stores import FeatureStore
from ..errors import ImpError
from ..io.pairs import PairEntry
from ..io.results import to_json
from .shards import FEATURES, MATCHES, ShardResult, read_failures, set_failures, writing_shard

if TYPE_CHECKING:
    from ..features.base import Features
    from ..pipeline.matcher import Matcher
    from ..pipeline.options import MatcherOptions


@dataclass(frozen=True)
class ExtractSpec:
    """One features shard: extract `names` from `images` into `path`."""

    path: str
    names: tuple[str, ...]
    images: str
    options: "MatcherOptions"
    settings: dict[str, Any]


@dataclass(frozen=True)
class MatchSpec:
    """One matches shard: match `entries` into `path`, with features from `features` (the
    run's features.h5) or from the features shards this task depends on. `bad_images`: the
    images known to have failed already (their pairs fail with that reason)."""

    path: str
    entries: tuple[PairEntry, ...]
    images: str
    features: str
    json_dir: str | None
    options: "MatcherOptions"
    settings: dict[str, Any]
    bad_images: dict[str, str]


# --- one matcher per worker process --------------------------------------------------------------

_matchers: dict[str, "Matcher"] = {}
_matchers_lock = threading.Lock()


def worker_matcher(options: "MatcherOptions") -> "Matcher":
    """The matcher for these options, built on the first task of this process and kept.

    A worker with several threads shares it; the lock only keeps two first tasks from both
    loading the network. `device` is the client's (`auto`: CUDA where the worker has it).
    """
    key = to_json(options.to_dict())
    with _matchers_lock:
        if key not in _matchers:
            from ..pipeline.matcher import Matcher

            if options.threads:
                import cv2

                # As build_matcher does for `imp batch`: OpenCV (SIFT, RANSAC) has its own pool.
                cv2.setNumThreads(int(options.threads))
            _matchers[key] = Matcher(options)
        return _matchers[key]


def _check_settings(kind: str, mine: dict[str, Any], client: dict[str, Any]) -> None:
    """Refuse to work with another matcher than the client's (other weights, other version)."""
    import json
    import socket

    mine = json.loads(to_json(mine))
    differing = sorted(k for k in set(mine) | set(client) if mine.get(k) != client.get(k))
    if differing:
        raise ImpError(f"worker on {socket.gethostname()}: its {kind} settings differ from the client's "
                       f"({differing[0]}: {mine.get(differing[0])!r}, client {client.get(differing[0])!r}); "
                       "every worker needs the same impcli and weights")


# --- the tasks -------------------------------------------------------------------------------------


def extract_shard(spec: ExtractSpec) -> ShardResult:
    """Extract a features shard (or return the one already on disk)."""
    path = Path(spec.path)
    if not path.is_file():
        matcher = worker_matcher(spec.options)
        _check_settings(FEATURES, feature_settings(matcher), spec.settings)
        counts = BatchCounts()
        with writing_shard(path, FEATURES, spec.settings) as store:
            extract_all(matcher, store, Path(spec.images), spec.names, NoProgress(), counts)
            set_failures(store, counts.bad_images)
    return ShardResult(str(path), spec.names, read_failures(path))


class FeatureSources:
    """Reads each image's features from the file that holds it: the run's features.h5 or a
    features shard. It stands in for the FeatureStore that `match_all` reads from (it only
    calls `read`)."""

    def __init__(self, features: str, shards: Sequence[ShardResult]):
        self.base = features
        self.where = {name: shard.path for shard in shards for name in shard.items}
        self._stores: dict[str, FeatureStore] = {}

    def read(self, name: str) -> "Features":
        path = self.where.get(name, self.base)
        if path not in self._stores:
            self._stores[path] = FeatureStore.open(path)
        return self._stores[path].read(name)


class _CollectedFailures:
    """Stands in for the FailureLog of `match_all`: the shard's failures, in pair order."""

    def __init__(self) -> None:
        self.items: list[tuple[str, str, str]] = []

    def add(self, entry: PairEntry, reason: str) -> None:
        self.items.append((entry.name0, entry.name1, " ".join(str(reason).split())))


def match_shard(spec: MatchSpec, feature_shards: Sequence[ShardResult] = ()) -> ShardResult:
    """Match a shard of pairs (or return the one already on disk).

    `feature_shards` are the results of the extraction tasks this shard waits for: where the
    new features are, and which images failed (their pairs fail with the image's reason, as
    they do on one machine).
    """
    path = Path(spec.path)
    if not path.is_file():
        matcher = worker_matcher(spec.options)
        _check_settings(MATCHES, match_settings(matcher), spec.settings)
        counts = BatchCounts(bad_images={**spec.bad_images, **{name: reason for shard in feature_shards
                                                               for name, reason in shard.failures.items()}})
        failures = _CollectedFailures()
        json_dir = Path(spec.json_dir) if spec.json_dir else None
        with writing_shard(path, MATCHES, spec.settings) as store:
            match_all(matcher, FeatureSources(spec.features, feature_shards), store,  # type: ignore[arg-type]
                      Path(spec.images), spec.entries, json_dir, failures, NoProgress(), counts)  # type: ignore[arg-type]
            set_failures(store, failures.items)
    items = tuple((e.name0, e.name1) for e in spec.entries)
    return ShardResult(str(path), items, [tuple(f) for f in read_failures(path)])
