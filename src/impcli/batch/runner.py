"""Running a batch: extract the features of every image, match every pair, log what failed.

Three entry points, in hloc's spirit (paths in, paths out):

- `extract(images, names_or_pairs, out, matcher)` -> OUT/features.h5
- `match(pairs, features, out, matcher)` -> OUT/matches.h5 (and OUT/failures.txt)
- `run_batch(pairs, images, out, matcher)`: both, as `imp batch` runs them.

Each image and each pair is written as soon as it is done, and what is already complete is
skipped, so an interrupted run resumes where it stopped. A bad image or pair is written to
failures.txt and the run goes on. Progress is reported to a `Progress` object (the CLI draws
it with rich); the library itself prints nothing.
"""

from __future__ import annotations

import contextlib
import os
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Protocol, Sequence, Union, cast

from ..errors import ImpError
from ..io.pairs import PairEntry
from ..io.results import write_json_atomic
from .lock import output_lock
from .pairs import PairsLike, as_entries, image_names, image_path, pair_filename
from .stores import FeatureStore, MatchStore, check_match_indices

if TYPE_CHECKING:
    from ..pipeline.matcher import Matcher
    from ..pipeline.options import MatcherOptions
    from ..pipeline.result import MatchResult

FEATURES_FILE = "features.h5"
MATCHES_FILE = "matches.h5"
FAILURES_FILE = "failures.txt"

#: A Matcher, its options, or the keyword arguments to build one with (None: the defaults).
MatcherLike = Union["Matcher", "MatcherOptions", Mapping[str, Any], None]


# --- reporting ---------------------------------------------------------------------------------


class Progress(Protocol):
    """Receives the progress of a run: one stage after the other, item by item."""

    def start(self, stage: str, total: int) -> None:
        """A stage ("features", "matching") begins with `total` items to do."""

    def update(self, note: str) -> None:
        """The item now worked on (an image name or a pair), or "" at the end of the stage."""

    def advance(self) -> None:
        """One item is done."""


class NoProgress:
    """Reports nothing (the default)."""

    def start(self, stage: str, total: int) -> None:
        pass

    def update(self, note: str) -> None:
        pass

    def advance(self) -> None:
        pass


@dataclass
class BatchCounts:
    """What a run did, for the closing summary; `bad_images` maps an image to its failure."""

    images: int = 0
    images_cached: int = 0
    images_failed: int = 0
    pairs: int = 0
    matched: int = 0
    skipped: int = 0
    failed: int = 0
    bad_images: dict[str, str] = field(default_factory=dict)


class FailureLog:
    """failures.txt: `name0 name1  # reason`, one line per failed pair, written as it happens.

    The format is a pairs file, so the failures can be rerun once fixed. The log of an
    earlier run is removed at the start: its pairs are retried.
    """

    def __init__(self, path: Path):
        self.path = path
        self.count = 0
        with contextlib.suppress(FileNotFoundError):
            path.unlink()

    def add(self, entry: PairEntry, reason: str) -> None:
        line = " ".join(str(reason).split())  # one line, whatever the message
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(f"{entry.name0} {entry.name1}  # {line}\n")
        self.count += 1


def failure_reason(exc: BaseException) -> str:
    """One line for failures.txt: the message of a user error, the type and message of a bug."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, ImpError):
        return text
    if isinstance(exc, OSError) and exc.strerror and exc.filename:
        return f"{exc.strerror}: {exc.filename}"
    # Not a user error: keep the type so that the bug can be reported.
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# --- settings that must match to reuse earlier results ------------------------------------------


def _reads_colour(matcher: "Matcher") -> bool:
    from ..features.base import wants_colour

    return wants_colour(getattr(matcher, "extractor", None))


def feature_settings(matcher: "Matcher") -> dict[str, Any]:
    """What makes features differ: the type, the budget, the working size, the weights, and
    colour input where the extractor reads it."""
    from ..features import takes_detection_threshold

    o = matcher.options
    settings = {"features": o.features, "max_keypoints": o.max_keypoints, "resize": o.resize,
                "feature_weights": o.feature_weights}
    # Recorded only when on (given), so that stores made before the options existed still resume.
    if _reads_colour(matcher):
        settings["colour"] = True
    if o.detection_threshold is not None and takes_detection_threshold(o.features):
        settings["detection_threshold"] = o.detection_threshold
    return settings


def match_settings(matcher: "Matcher") -> dict[str, Any]:
    """The matcher's configuration, minus what does not change results (device, threads; colour
    where the extractor reads grey only), and `colour` only when on, as in `feature_settings`."""
    skipped = ("device", "threads") if _reads_colour(matcher) else ("device", "threads", "colour")
    settings = {k: v for k, v in matcher.options.to_dict().items() if k not in skipped}
    settings["model"] = matcher.model.config.to_dict()
    settings["weights"] = str(matcher.weights_path) if matcher.weights_path else None
    return settings


def as_matcher(matcher: MatcherLike) -> "Matcher":
    """A Matcher from a Matcher (as it is), MatcherOptions, keyword arguments or None."""
    from ..pipeline.matcher import Matcher
    from ..pipeline.options import MatcherOptions

    if isinstance(matcher, Matcher):
        return matcher
    if isinstance(matcher, MatcherOptions):
        return Matcher(matcher)
    return Matcher(**dict(matcher or {}))


# --- the stages --------------------------------------------------------------------------------


def extract_all(matcher: "Matcher", store: FeatureStore, images: Path, names: Sequence[str],
                progress: Progress, counts: BatchCounts) -> None:
    """Features of every image not yet in the store; failures are remembered per image."""
    todo = [name for name in names if name not in store]
    counts.images, counts.images_cached = len(names), len(names) - len(todo)
    progress.start("features", len(todo))
    with matcher.extraction_pool() as pool:
        # The next images are extracted while this one is written (two side by side for an
        # extractor that gains from it); results are stored in order, one at a time, and at
        # most LOOKAHEAD images' features wait in memory.
        def submit(name: str) -> tuple[str, Future]:
            return name, pool.submit(_extract_or_error, matcher, images, name)

        pending = deque(submit(name) for name in todo[:LOOKAHEAD])
        upcoming = iter(todo[LOOKAHEAD:])
        while pending:
            name, future = pending.popleft()
            following = next(upcoming, None)
            if following is not None:
                pending.append(submit(following))
            progress.update(name)
            features, exc = future.result()
            try:
                if exc is not None:
                    raise exc
                store.write(name, features)
            except Exception as exc:  # noqa: BLE001 - one bad image must not stop the batch
                counts.bad_images[name] = failure_reason(exc)
                counts.images_failed += 1
            progress.advance()
    progress.update("")


#: Images extracted ahead of the one being written (`extract_all`).
LOOKAHEAD = 4


def _extract_or_error(matcher: "Matcher", images: Path, name: str) -> tuple[Any, Exception | None]:
    """The features of one image, or the error that stopped them (raised where they are written)."""
    try:
        return matcher.extract(image_path(images, name)), None
    except Exception as exc:  # noqa: BLE001 - handed to the writing loop, which records it
        return None, exc


def match_all(matcher: "Matcher", features: FeatureStore, matches: MatchStore, images: Path,
              entries: Sequence[PairEntry], json_dir: Path | None, failures: FailureLog,
              progress: Progress, counts: BatchCounts) -> None:
    """Match every pair not yet complete; write each result (and its JSON) as it comes.

    Whatever goes wrong with one pair, its outputs included (a JSON file that cannot be
    written, say), goes to the failure log, and the next pair runs.
    """
    counts.pairs = len(entries)
    progress.start("matching", len(entries))
    for entry in entries:
        progress.update(f"{entry.name0} {entry.name1}")
        try:
            if _match_one(matcher, features, matches, images, entry, json_dir, counts.bad_images):
                counts.matched += 1
            else:
                counts.skipped += 1
        except Exception as exc:  # noqa: BLE001 - record, go on with the next pair
            failures.add(entry, failure_reason(exc))
            counts.failed += 1
        progress.advance()
    progress.update("")


def _match_one(matcher: "Matcher", features: FeatureStore, matches: MatchStore, images: Path,
               entry: PairEntry, json_dir: Path | None, bad_images: Mapping[str, str]) -> bool:
    """Match one pair and write its outputs; False when it was already done (then only a
    missing JSON is written)."""
    json_path = json_dir / pair_filename(entry.name0, entry.name1) if json_dir else None
    if matches.is_complete(entry.name0, entry.name1):
        if json_path is not None and not json_path.exists():
            write_json_atomic(json_path, pair_json(stored_result(features, matches, entry, images), entry))
        return False
    if entry.name0 == entry.name1:
        raise ImpError("an image paired with itself")
    for name in entry.names:
        if name in bad_images:
            raise ImpError(bad_images[name])
    result = matcher.match_features(features.read(entry.name0), features.read(entry.name1), entry.K0, entry.K1)
    result.paths = (str(images / entry.name0), str(images / entry.name1))
    result.timing["total_s"] = result.timing.get("match_s", 0.0)
    matches.write(entry.name0, entry.name1, result, entry.K0, entry.K1)
    if json_path is not None:
        write_json_atomic(json_path, pair_json(result, entry))
    return True


def stored_result(features: FeatureStore, matches: MatchStore, entry: PairEntry, images: Path) -> "MatchResult":
    """A MatchResult rebuilt from the two HDF5 files."""
    from ..pipeline.result import MatchResult
    from ..pipeline.trace import trace_from_dicts

    f0, f1 = features.read(entry.name0), features.read(entry.name1)
    m = matches.read(entry.name0, entry.name1)
    check_match_indices(m["matches"], (len(f0), len(f1)), f"{matches.path}: {entry.name0} {entry.name1}")
    return MatchResult(
        keypoints0=f0.keypoints, keypoints1=f1.keypoints, matches=m["matches"], scores=m["scores"],
        inliers=m["inliers"], image_size0=f0.image_size, image_size1=f1.image_size,
        F=m["F"], E=m["E"], R=m["R"], t=m["t"], iterations=trace_from_dicts(m["iterations"]), flags=m["flags"],
        timing=m["timing"], config=m["config"],
        paths=(str(images / entry.name0), str(images / entry.name1)),
    )


def pair_json(result: "MatchResult", entry: PairEntry) -> dict[str, Any]:
    """The JSON of one pair: the result, the image names, the intrinsics and pose given."""
    data = result.to_dict()
    for image, name in zip(data["images"], entry.names):
        image["name"] = name  # the file name of the JSON may be shortened; this never is
    data.update({key: None if value is None else value.tolist()
                 for key, value in (("K0", entry.K0), ("K1", entry.K1), ("T_0to1", entry.T_0to1))})
    return data


# --- the API -----------------------------------------------------------------------------------


def _folder(out: str | os.PathLike[str]) -> Path:
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _image_folder(images: str | os.PathLike[str]) -> Path:
    path = Path(images)
    if not path.is_dir():
        raise ImpError(f"image folder not found: {images}")
    return path


def _names(names_or_pairs: PairsLike | Sequence[str]) -> list[str]:
    if not isinstance(names_or_pairs, (str, os.PathLike)):
        listed = list(names_or_pairs)
        if all(isinstance(name, str) for name in listed):
            return list(dict.fromkeys(cast("list[str]", listed)))
        names_or_pairs = listed
    return image_names(as_entries(names_or_pairs))


def extract(images: str | os.PathLike[str], names_or_pairs: PairsLike | Sequence[str],
            out: str | os.PathLike[str], matcher: MatcherLike = None, *, progress: Progress | None = None,
            counts: BatchCounts | None = None) -> Path:
    """Extract the features of images (names, or the images of pairs) into OUT/features.h5.

    `matcher` is a Matcher, MatcherOptions or keyword arguments for one. Images already in
    the file are skipped; images that fail are listed in `counts.bad_images` (pass the same
    `counts` to `match` and their pairs fail with that reason). Returns the path of features.h5.
    """
    matcher = as_matcher(matcher)
    image_folder, folder = _image_folder(images), _folder(out)
    counts = counts if counts is not None else BatchCounts()
    with output_lock(folder):
        store = FeatureStore(folder / FEATURES_FILE, feature_settings(matcher))
        extract_all(matcher, store, image_folder, _names(names_or_pairs), progress or NoProgress(), counts)
    return store.path


def match(pairs: PairsLike, features: str | os.PathLike[str], out: str | os.PathLike[str],
          matcher: MatcherLike = None, *, images: str | os.PathLike[str] = ".",
          json_dir: str | os.PathLike[str] | None = None, progress: Progress | None = None,
          counts: BatchCounts | None = None) -> Path:
    """Match pairs with the features in `features` (a features.h5) into OUT/matches.h5.

    Failed pairs go to OUT/failures.txt (see `counts.failed`); pairs already in the file are
    skipped. `images` is the image folder the names are relative to (recorded in the
    results); `json_dir` also writes one JSON per pair. Returns the path of matches.h5.
    """
    matcher = as_matcher(matcher)
    feature_store = FeatureStore.open(features)
    if feature_store.settings.get("features") != matcher.options.features:
        raise ImpError(f"{features} holds {feature_store.settings.get('features')} features, "
                       f"the matcher is for {matcher.options.features}")
    entries, folder = as_entries(pairs), _folder(out)
    counts = counts if counts is not None else BatchCounts()
    with output_lock(folder):
        store = MatchStore(folder / MATCHES_FILE, match_settings(matcher))
        failures = FailureLog(folder / FAILURES_FILE)
        match_all(matcher, feature_store, store, Path(images), entries, _folder(json_dir) if json_dir else None,
                  failures, progress or NoProgress(), counts)
    return store.path


def run_batch(pairs: PairsLike, images: str | os.PathLike[str], out: str | os.PathLike[str],
              matcher: MatcherLike = None, *, json_dir: str | os.PathLike[str] | None = None,
              progress: Progress | None = None, counts: BatchCounts | None = None) -> BatchCounts:
    """Extract and match, as `imp batch` does: both stores are checked before any work.

    Returns the counts (pass your own `counts` to read them after an interrupt).
    """
    matcher = as_matcher(matcher)
    entries = as_entries(pairs)
    image_folder, folder = _image_folder(images), _folder(out)
    json_folder = _folder(json_dir) if json_dir else None
    counts = counts if counts is not None else BatchCounts()
    progress = progress or NoProgress()
    with output_lock(folder):
        features = FeatureStore(folder / FEATURES_FILE, feature_settings(matcher))
        matches = MatchStore(folder / MATCHES_FILE, match_settings(matcher))
        failures = FailureLog(folder / FAILURES_FILE)
        extract_all(matcher, features, image_folder, image_names(entries), progress, counts)
        match_all(matcher, features, matches, image_folder, entries, json_folder, failures, progress, counts)
    return counts
