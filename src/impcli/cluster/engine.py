"""The client side of a distributed batch: plan the shards, submit them, follow them, merge.

`ClusterEngine(client)` has the batch engine's three calls, `extract`, `match` and
`run_batch`, with the same arguments, files and counts; the work runs as Dask tasks
(:mod:`.tasks`) and only this process writes features.h5, matches.h5 and failures.txt:

1. The stores are opened with the run's settings (a store of other settings is the same
   error as on one machine), and the finished shards an interrupted run left in OUT/shards
   are merged: their images and pairs are done, never redone. Their failures are retried,
   as a rerun on one machine retries the pairs in failures.txt.
2. The images not in features.h5 are cut into shards, one extraction task each; the pairs
   not in matches.h5 are cut into shards, one matching task each, which waits for the
   extraction tasks of its images only (Dask runs it as soon as they are done).
3. Finished pair shards are merged in plan order, group by group (`MatchStore.copy_from`,
   bit for bit), with their failures logged in pair order; so matches.h5 and failures.txt
   come out as a one-process run of the same pairs writes them. Feature shards are merged
   into features.h5 when no task reads it any more, at the end.

Dask does the scheduling, the retries of a shard lost with a worker, and the dashboard;
this module only decides what a shard is and where its result goes.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

import numpy as np

from ..batch.lock import output_lock
from ..batch.pairs import PairsLike, as_entries, image_names, pair_filename
# The batch API's own argument handling (_folder, _image_folder, _names), so that both engines
# take the same arguments and fail the same way.
from ..batch.runner import (FAILURES_FILE, FEATURES_FILE, MATCHES_FILE, BatchCounts, FailureLog, MatcherLike,
                            NoProgress, Progress, _folder, _image_folder, _names, as_matcher, feature_settings,
                            match_settings, pair_json, stored_result)
from ..batch.stores import FeatureStore, MatchStore
from ..errors import ImpError
from ..io.pairs import PairEntry
from ..io.results import write_json_atomic
from .connect import GPU_RESOURCE, worker_summary
from .shards import (FEATURES, MATCHES, SHARDS_DIR, ShardResult, leftovers, pair_item, remove_shard,
                     remove_temporary, shard_path)
from .tasks import ExtractSpec, MatchSpec, extract_shard, match_shard

if TYPE_CHECKING:
    from distributed import Client, Future

    from ..pipeline.matcher import Matcher
    from ..pipeline.options import MatcherOptions

#: Most images / pairs in one shard: a worker killed mid-shard loses at most this much work.
MAX_SHARD_IMAGES = 32
MAX_SHARD_PAIRS = 64
#: Shards per worker thread when the size is chosen here: enough to even out the load.
SHARDS_PER_THREAD = 4


def client_matcher(matcher: MatcherLike) -> tuple["Matcher", "MatcherOptions"]:
    """The matcher whose settings the stores record, and the options the workers build theirs from.

    A Matcher is used as it is. Options are loaded on the CPU here, for the settings only (the
    network and the weights are read, nothing runs), so the client needs no GPU; the workers
    get the options as given (device `auto`: their GPU where they have one). The workers get
    the weights file resolved here, so they cannot pick another one from their own
    environment; it must be on the shared file system.
    """
    from ..pipeline.matcher import Matcher
    from ..pipeline.options import MatcherOptions

    if isinstance(matcher, Matcher):
        local, options = matcher, matcher.options
    else:
        options = matcher if isinstance(matcher, MatcherOptions) else MatcherOptions(**dict(matcher or {}))
        local = as_matcher(options.replace(device="cpu"))
    if local.weights_path is None:
        raise ImpError("a Matcher built from a model object cannot be sent to workers; give it a weights file")
    return local, options.replace(weights=str(local.weights_path))


def _chunks(items: Sequence[Any], size: int) -> list[Sequence[Any]]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _same_intrinsics(stored: dict[str, Any], entry: PairEntry) -> bool:
    """Whether a stored pair was matched with the intrinsics this run gives it."""
    def same(a: Any, b: Any) -> bool:
        return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))

    return same(stored["K0"], entry.K0) and same(stored["K1"], entry.K1)


@dataclass
class _Submitted:
    """A submitted shard: its future and how many items (images or pairs) it holds."""

    future: "Future"
    size: int


class ClusterEngine:
    """The batch engine on a Dask cluster: `extract`, `match` and `run_batch` as in :mod:`impcli.batch`.

    `shard_size` is the number of images or pairs per task (None: chosen from the cluster's
    threads, at most MAX_SHARD_IMAGES / MAX_SHARD_PAIRS). `gpu` asks each task for one
    `GPU` resource (None: when every worker declares one). The image folder, OUT and the
    weights must be on a file system the workers share, under the same paths.
    """

    def __init__(self, client: "Client", *, shard_size: int | None = None, gpu: bool | None = None,
                 poll_s: float = 0.2):
        if shard_size is not None and shard_size < 1:
            raise ImpError(f"the shard size must be at least 1, not {shard_size}")
        self.client = client
        self.shard_size = shard_size
        self.gpu = gpu
        self.poll_s = poll_s

    # --- the API, as impcli.batch's -------------------------------------------------------------

    def run_batch(self, pairs: PairsLike, images: str | os.PathLike[str], out: str | os.PathLike[str],
                  matcher: MatcherLike = None, *, json_dir: str | os.PathLike[str] | None = None,
                  progress: Progress | None = None, counts: BatchCounts | None = None) -> BatchCounts:
        """Extract and match on the cluster, as `impcli.batch.run_batch` does on one machine."""
        entries = as_entries(pairs)
        image_folder, folder = _image_folder(images), _folder(out)
        json_folder = _folder(json_dir) if json_dir else None
        counts = counts if counts is not None else BatchCounts()
        with output_lock(folder):
            run = _Run(self, folder, matcher, progress, counts)
            features = FeatureStore(folder / FEATURES_FILE, feature_settings(run.matcher))
            matches = MatchStore(folder / MATCHES_FILE, match_settings(run.matcher))
            failures = FailureLog(folder / FAILURES_FILE)
            with run.cancelling():
                run.merge_leftover_features(features, image_names(entries))
                extraction = run.submit_features(features, image_folder, image_names(entries))
                matching = run.submit_matches(matches, features.path, image_folder, entries, json_folder,
                                              extraction.by_image)
                run.follow_features(extraction)
                run.follow_matches(matching, matches, failures)
                run.merge_features(features, extraction.results)
            run.write_missing_json(features, matches, image_folder, entries, json_folder)
            run.tidy()
        return counts

    def extract(self, images: str | os.PathLike[str], names_or_pairs: PairsLike | Sequence[str],
                out: str | os.PathLike[str], matcher: MatcherLike = None, *, progress: Progress | None = None,
                counts: BatchCounts | None = None) -> Path:
        """Features of the images into OUT/features.h5, as `impcli.batch.extract` does."""
        image_folder, folder = _image_folder(images), _folder(out)
        counts = counts if counts is not None else BatchCounts()
        names = _names(names_or_pairs)
        with output_lock(folder):
            run = _Run(self, folder, matcher, progress, counts)
            features = FeatureStore(folder / FEATURES_FILE, feature_settings(run.matcher))
            with run.cancelling():
                run.merge_leftover_features(features, names)
                extraction = run.submit_features(features, image_folder, names)
                run.follow_features(extraction)
                run.merge_features(features, extraction.results)
            run.tidy()
        return features.path

    def match(self, pairs: PairsLike, features: str | os.PathLike[str], out: str | os.PathLike[str],
              matcher: MatcherLike = None, *, images: str | os.PathLike[str] = ".",
              json_dir: str | os.PathLike[str] | None = None, progress: Progress | None = None,
              counts: BatchCounts | None = None) -> Path:
        """Match pairs with the features of `features` into OUT/matches.h5, as `impcli.batch.match` does."""
        feature_store = FeatureStore.open(features)
        entries, folder = as_entries(pairs), _folder(out)
        json_folder = _folder(json_dir) if json_dir else None
        counts = counts if counts is not None else BatchCounts()
        with output_lock(folder):
            run = _Run(self, folder, matcher, progress, counts)
            if feature_store.settings.get("features") != run.options.features:
                raise ImpError(f"{features} holds {feature_store.settings.get('features')} features, "
                               f"the matcher is for {run.options.features}")
            matches = MatchStore(folder / MATCHES_FILE, match_settings(run.matcher))
            failures = FailureLog(folder / FAILURES_FILE)
            with run.cancelling():
                matching = run.submit_matches(matches, feature_store.path, Path(images), entries, json_folder, {})
                run.follow_matches(matching, matches, failures)
            run.write_missing_json(feature_store, matches, Path(images), entries, json_folder)
            run.tidy()
        return matches.path


@dataclass
class _Extraction:
    """The submitted extraction shards: their futures, each image's, and (once followed) results."""

    shards: list[_Submitted]
    by_image: dict[str, "Future"]
    results: list[ShardResult]


@dataclass
class _Matching:
    """The submitted pair shards, in plan order, and the pairs already done before them."""

    shards: list[_Submitted]
    entries: dict[tuple[str, str], PairEntry]
    total: int
    done_before: int


class _Run:
    """One call of the engine: its matcher, shard folder, futures and counts."""

    def __init__(self, engine: ClusterEngine, folder: Path, matcher: MatcherLike, progress: Progress | None,
                 counts: BatchCounts):
        self.client = engine.client
        self.engine = engine
        self.matcher, self.options = client_matcher(matcher)
        self.progress = progress or NoProgress()
        self.counts = counts
        self.folder = folder / SHARDS_DIR
        self.folder.mkdir(exist_ok=True)
        # The output lock is ours, so no task of this run is writing yet: what is half-written
        # was left by a worker or client that died.
        remove_temporary(self.folder)
        workers, self.threads, all_gpu = worker_summary(self.client)
        gpu = engine.gpu if engine.gpu is not None else all_gpu
        self.resources = {GPU_RESOURCE: 1} if gpu else None
        self.futures: list["Future"] = []
        self._note_at = 0.0
        self._note = ""

    # --- planning and submitting ------------------------------------------------------------------

    def _size(self, count: int, largest: int) -> int:
        if self.engine.shard_size is not None:
            return self.engine.shard_size
        return max(1, min(largest, math.ceil(count / (SHARDS_PER_THREAD * max(1, self.threads)))))

    def merge_leftover_features(self, store: FeatureStore, names: Sequence[str]) -> None:
        """Merge the finished feature shards of an interrupted run (only the images asked for)."""
        wanted = set(names)
        for shard in leftovers(self.folder, FEATURES, store.settings):
            for name in shard.names():
                if name in wanted and name not in store:
                    store.copy_from(shard, name)
            remove_shard(shard.path)

    def submit_features(self, store: FeatureStore, images: Path, names: Sequence[str]) -> _Extraction:
        """One extraction task per shard of the images not in `store`."""
        todo = [name for name in names if name not in store]
        self.counts.images, self.counts.images_cached = len(names), len(names) - len(todo)
        shards: list[_Submitted] = []
        by_image: dict[str, "Future"] = {}
        for chunk in _chunks(todo, self._size(len(todo), MAX_SHARD_IMAGES)):
            path = shard_path(self.folder, FEATURES, store.settings, chunk)
            spec = ExtractSpec(str(path), tuple(chunk), str(images.absolute()), self.options, store.settings)
            future = self._submit(extract_shard, spec, key=f"imp-features-{path.stem}")
            shards.append(_Submitted(future, len(chunk)))
            by_image.update((name, future) for name in chunk)
        return _Extraction(shards, by_image, [])

    def submit_matches(self, store: MatchStore, features: Path, images: Path, entries: Sequence[PairEntry],
                       json_dir: Path | None, by_image: dict[str, "Future"]) -> _Matching:
        """One matching task per shard of the pairs not in `store`, after the leftovers are merged."""
        wanted = {entry.names: entry for entry in entries}
        for shard in leftovers(self.folder, MATCHES, store.settings):
            for names in shard.pairs():
                entry = wanted.get(names)
                if entry is not None and not store.is_complete(*names) and _same_intrinsics(shard.read(*names), entry):
                    store.copy_from(shard, *names)
            remove_shard(shard.path)
        todo = [entry for entry in entries if not store.is_complete(*entry.names)]
        self.counts.pairs = len(entries)
        self.counts.skipped = len(entries) - len(todo)
        shards: list[_Submitted] = []
        for chunk in _chunks(todo, self._size(len(todo), MAX_SHARD_PAIRS)):
            path = shard_path(self.folder, MATCHES, store.settings, [pair_item(e) for e in chunk])
            bad = {name: self.counts.bad_images[name] for e in chunk for name in e.names
                   if name in self.counts.bad_images}
            spec = MatchSpec(str(path), tuple(chunk), str(images.absolute()), str(features.absolute()),
                             str(json_dir.absolute()) if json_dir else None, self.options, store.settings, bad)
            needs = list(dict.fromkeys(by_image[name] for e in chunk for name in e.names if name in by_image))
            future = self._submit(match_shard, spec, needs, key=f"imp-matches-{path.stem}")
            shards.append(_Submitted(future, len(chunk)))
        return _Matching(shards, wanted, len(entries), len(entries) - len(todo))

    def _submit(self, function: Callable[..., ShardResult], *args: Any, key: str) -> "Future":
        future = self.client.submit(function, *args, key=key, pure=False, resources=self.resources)
        self.futures.append(future)
        return future

    # --- following ------------------------------------------------------------------------------

    def follow_features(self, extraction: _Extraction) -> None:
        """Report the extraction shards as they finish; note the images that failed."""
        total = sum(s.size for s in extraction.shards)
        self.progress.start("features", total)

        def finished(result: ShardResult) -> None:
            extraction.results.append(result)
            self.counts.bad_images.update(result.failures)
            self.counts.images_failed += len(result.failures)

        self._follow(extraction.shards, finished)

    def follow_matches(self, matching: _Matching, store: MatchStore, failures: FailureLog) -> None:
        """Report the pair shards as they finish; merge each, in plan order, into the stores."""
        self.progress.start("matching", matching.total)
        for _ in range(matching.done_before):
            self.progress.advance()

        def finished(result: ShardResult) -> None:
            shard = MatchStore.open(result.path)
            failed = {(n0, n1): reason for n0, n1, reason in result.failures}
            for names in result.items:
                if names in failed:
                    failures.add(matching.entries[names], failed[names])
                    self.counts.failed += 1
                else:
                    store.copy_from(shard, *names)
                    self.counts.matched += 1
            remove_shard(Path(result.path))

        self._follow(matching.shards, finished)

    def _follow(self, shards: Sequence[_Submitted], finished: Callable[[ShardResult], None]) -> None:
        """Advance the bar as each shard finishes (any order) and hand the results over in plan
        order; the note shows what the cluster is doing."""
        reported: set[int] = set()
        merged = 0
        while merged < len(shards):
            for index, shard in enumerate(shards):
                if index in reported:
                    continue
                status = shard.future.status
                if status == "finished":
                    reported.add(index)
                    for _ in range(shard.size):
                        self.progress.advance()
                elif status in ("error", "cancelled"):
                    _raise_task_error(shard.future)
            while merged < len(shards) and merged in reported:
                finished(shards[merged].future.result())
                merged += 1
            if merged < len(shards):
                self.progress.update(self._cluster_note())
                time.sleep(self.engine.poll_s)
        self.progress.update("")

    def _cluster_note(self) -> str:
        """'3 shards processing on 2 workers': the scheduler's task states, asked once a second."""
        now = time.monotonic()
        if now - self._note_at >= 1.0:
            processing = self.client.processing()
            count = sum(len(keys) for keys in processing.values())
            self._note = (f"{count} shard{'s' if count != 1 else ''} processing on {len(processing)} "
                          f"worker{'s' if len(processing) != 1 else ''}")
            self._note_at = now
        return self._note

    # --- finishing ------------------------------------------------------------------------------

    def merge_features(self, store: FeatureStore, results: Sequence[ShardResult]) -> None:
        """The new features into features.h5, once no task reads it (the end of the run)."""
        for result in results:
            shard = FeatureStore.open(result.path)
            for name in result.items:
                if name not in result.failures:
                    store.copy_from(shard, name)
            remove_shard(Path(result.path))

    def write_missing_json(self, features: FeatureStore, matches: MatchStore, images: Path,
                           entries: Sequence[PairEntry], json_dir: Path | None) -> None:
        """The JSON of pairs done by an earlier run whose file is missing (as `imp batch` writes it)."""
        if json_dir is None:
            return
        for entry in entries:
            path = json_dir / pair_filename(entry.name0, entry.name1)
            if not path.exists() and matches.is_complete(entry.name0, entry.name1):
                write_json_atomic(path, pair_json(stored_result(features, matches, entry, images), entry))

    @contextlib.contextmanager
    def cancelling(self) -> Iterator[None]:
        """Cancel this run's tasks when it is left early (an error, Ctrl-C): a shard that
        finished stays on disk for the next run, the others are not worth finishing."""
        try:
            yield
        except BaseException:
            if self.futures:
                self.client.cancel(self.futures)
            raise

    def tidy(self) -> None:
        """Release the futures; remove the shard folder when nothing is left in it."""
        self.futures.clear()
        remove_temporary(self.folder)
        try:
            self.folder.rmdir()
        except OSError:
            pass  # shards of other settings, kept for a run that asks for them


def _raise_task_error(future: "Future") -> None:
    """A task that failed as a whole (not one pair: those are in the failures file) ends the run."""
    from distributed import KilledWorker

    if future.status == "cancelled":
        raise ImpError(f"the cluster cancelled task {future.key}; rerun to resume")
    error = future.exception()
    if isinstance(error, ImpError):
        raise ImpError(str(error))
    if isinstance(error, KilledWorker):
        raise ImpError(f"task {future.key} was lost with every worker that ran it ({error}); "
                       "finished shards are kept: rerun to resume") from None
    future.result()  # a bug: raise it with the worker's traceback
