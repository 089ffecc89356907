"""`imp batch PAIRS --images DIR --out OUTDIR`: many pairs, features cached once per image.

The run has three stages: extract the features of every image not yet in features.h5, match
every pair not yet complete in matches.h5, and (with --colmap) export everything to a COLMAP
database. Each image and each pair is written as soon as it is done, so an interrupted run
resumes where it stopped. A bad image or pair is written to failures.txt and the run goes on.
"""

from __future__ import annotations

import contextlib
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import click

from .common import (
    EXIT_INTERRUPTED,
    EXIT_PARTIAL,
    build_matcher,
    check_output_path,
    fail,
    matcher_options,
    pop_matcher_options,
    stderr_console,
    stdout_console,
    user_errors,
)

if TYPE_CHECKING:
    from ..io.pairs import PairEntry
    from ..io.results import FeatureStore, MatchStore
    from ..pipeline.matcher import Matcher
    from ..pipeline.result import MatchResult

FEATURES_FILE = "features.h5"
MATCHES_FILE = "matches.h5"
FAILURES_FILE = "failures.txt"

EXAMPLES = """
\b
Examples:
  imp batch pairs.txt --images scene/ --out results/
  imp batch pairs_with_gt.txt --images scene/ --out results/ --json-dir results/json
  imp batch pairs.txt --images scene/ --out results/ --colmap results/database.db

\b
PAIRS holds one pair per line, 'name0 name1' (hloc), or SuperGlue's pairs_with_gt
lines 'name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]' whose intrinsics are used
(rot0/rot1 are ignored: images are matched as stored, where K and T hold).
Names are relative to --images; '#' starts a comment.

\b
Writes OUTDIR/features.h5 (per image: keypoints, descriptors, scores) and
OUTDIR/matches.h5 (per pair 'name0/name1': matches, scores, inliers, F, E, R, t).
Rerunning the same command skips finished images and pairs. Pairs that fail
(missing or unreadable image) are listed in OUTDIR/failures.txt with the reason,
in pairs-file format, and the exit status is 2.
"""


# --- bookkeeping -----------------------------------------------------------------------------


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

    def add(self, entry: "PairEntry", reason: str) -> None:
        line = " ".join(str(reason).split())  # one line, whatever the message
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(f"{entry.name0} {entry.name1}  # {line}\n")
        self.count += 1


@dataclass
class BatchCounts:
    """What a run did, for the closing summary."""

    images: int = 0
    images_cached: int = 0
    images_failed: int = 0
    pairs: int = 0
    matched: int = 0
    skipped: int = 0
    failed: int = 0
    bad_images: dict[str, str] = field(default_factory=dict)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Let `kill` stop the run like Ctrl-C does: between writes, with a message."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _progress(quiet: bool) -> Any:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    console = stderr_console(quiet)
    return Progress(
        TextColumn("{task.description:<9}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("eta"), TimeRemainingColumn(), TextColumn("{task.fields[note]}"),
        console=console, disable=quiet or not console.is_terminal,
    )


# --- settings that must match to reuse earlier results ----------------------------------------


def feature_settings(matcher: "Matcher", options: dict[str, Any]) -> dict[str, Any]:
    o = matcher.options
    return {"features": o.features, "max_keypoints": o.max_keypoints, "resize": o.resize,
            "feature_weights": options["feature_weights"]}


def match_settings(matcher: "Matcher") -> dict[str, Any]:
    """The matcher's configuration, minus what does not change results (device, threads)."""
    settings = {k: v for k, v in matcher.options.to_dict().items() if k not in ("device", "threads")}
    settings["model"] = matcher.model.config.to_dict()
    settings["weights"] = str(matcher.weights_path) if matcher.weights_path else None
    return settings


# --- the stages ------------------------------------------------------------------------------


def image_names(entries: Sequence["PairEntry"]) -> list[str]:
    """Every image of the pairs once, in order of first appearance."""
    return list(dict.fromkeys(name for entry in entries for name in entry.names))


def extract_all(matcher: "Matcher", store: "FeatureStore", images: Path, names: Sequence[str],
                progress: Any, counts: BatchCounts) -> None:
    """Features of every image not yet in the store; failures are remembered per image."""
    todo = [name for name in names if name not in store]
    counts.images, counts.images_cached = len(names), len(names) - len(todo)
    task = progress.add_task("features", total=len(todo), note="")
    for name in todo:
        progress.update(task, note=name)
        try:
            store.write(name, matcher.extract(images / name))
        except Exception as exc:  # noqa: BLE001 - one bad image must not stop the batch
            counts.bad_images[name] = _reason(exc)
            counts.images_failed += 1
        progress.advance(task)
    progress.update(task, note="")


def _reason(exc: BaseException) -> str:
    from .. import ImpError

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, ImpError):
        return text
    # Not a user error: keep the type so that the bug can be reported.
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def match_all(matcher: "Matcher", features: "FeatureStore", matches: "MatchStore", images: Path,
              entries: Sequence["PairEntry"], json_dir: Path | None, failures: FailureLog,
              progress: Any, counts: BatchCounts) -> None:
    """Match every pair not yet complete; write each result (and its JSON) as it comes."""
    from ..io.results import pair_filename, write_json_atomic

    counts.pairs = len(entries)
    task = progress.add_task("matching", total=len(entries), note="")
    for entry in entries:
        json_path = json_dir / pair_filename(entry.name0, entry.name1) if json_dir else None
        progress.update(task, note=f"{entry.name0} {entry.name1}")
        if matches.is_complete(entry.name0, entry.name1):
            counts.skipped += 1
            if json_path is not None and not json_path.exists():
                write_json_atomic(json_path, _json_of(stored_result(features, matches, entry, images), entry))
            progress.advance(task)
            continue
        try:
            result = _match_pair(matcher, features, images, entry, counts.bad_images)
        except Exception as exc:  # noqa: BLE001 - record, go on with the next pair
            failures.add(entry, _reason(exc))
            counts.failed += 1
            progress.advance(task)
            continue
        matches.write(entry.name0, entry.name1, result, entry.K0, entry.K1)
        if json_path is not None:
            write_json_atomic(json_path, _json_of(result, entry))
        counts.matched += 1
        progress.advance(task)
    progress.update(task, note="")


def _match_pair(matcher: "Matcher", features: "FeatureStore", images: Path, entry: "PairEntry",
                bad_images: dict[str, str]) -> "MatchResult":
    from .. import ImpError

    if entry.name0 == entry.name1:
        raise ImpError("an image paired with itself")
    for name in entry.names:
        if name in bad_images:
            raise ImpError(bad_images[name])
    result = matcher.match_features(features.read(entry.name0), features.read(entry.name1), entry.K0, entry.K1)
    result.paths = (str(images / entry.name0), str(images / entry.name1))
    result.timing["total_s"] = result.timing.get("match_s", 0.0)
    return result


def stored_result(features: "FeatureStore", matches: "MatchStore", entry: "PairEntry", images: Path) -> "MatchResult":
    """A MatchResult rebuilt from the two HDF5 files."""
    from ..pipeline.result import MatchResult

    f0, f1 = features.read(entry.name0), features.read(entry.name1)
    m = matches.read(entry.name0, entry.name1)
    return MatchResult(
        keypoints0=f0.keypoints, keypoints1=f1.keypoints, matches=m["matches"], scores=m["scores"],
        inliers=m["inliers"], image_size0=f0.image_size, image_size1=f1.image_size,
        F=m["F"], E=m["E"], R=m["R"], t=m["t"], iterations=m["iterations"], flags=m["flags"],
        timing=m["timing"], config=m["config"],
        paths=(str(images / entry.name0), str(images / entry.name1)),
    )


def _json_of(result: "MatchResult", entry: "PairEntry") -> dict[str, Any]:
    from .match import result_dict

    data = result_dict(result, entry.K0, entry.K1)
    data["T_0to1"] = None if entry.T_0to1 is None else entry.T_0to1.tolist()
    return data


def export_colmap(path: Path, features: "FeatureStore", matches: "MatchStore",
                  entries: Sequence["PairEntry"]) -> tuple[int, int]:
    """Write the COLMAP database from what the two stores hold for these pairs."""
    from ..io.colmap import ColmapImage, ColmapPair, import_pycolmap, write_colmap_database

    import_pycolmap()  # fail before reading anything when pycolmap is missing
    done = [e for e in entries if e.name0 != e.name1 and matches.is_complete(e.name0, e.name1)]
    intrinsics: dict[str, Any] = {}
    for entry in done:
        for name, K in ((entry.name0, entry.K0), (entry.name1, entry.K1)):
            if K is not None:
                intrinsics.setdefault(name, K)

    def images() -> Iterator[ColmapImage]:
        for name in image_names(done):
            f = features.read(name)
            yield ColmapImage(name, f.image_size, f.keypoints, intrinsics.get(name))

    def pairs() -> Iterator[ColmapPair]:
        for entry in done:
            m = matches.read(entry.name0, entry.name1)
            yield ColmapPair(entry.name0, entry.name1, m["matches"], m["inliers"], m["F"], m["E"], m["R"], m["t"])

    return write_colmap_database(path, images(), pairs())


# --- the command -----------------------------------------------------------------------------


@click.command(epilog=EXAMPLES, short_help="Match many pairs from a pairs file (cached, resumable).")
@click.argument("pairs_file", metavar="PAIRS")
@click.option("--images", "images_dir", required=True, metavar="DIR", help="Folder the image names are relative to.")
@click.option("--out", "out_dir", required=True, metavar="OUTDIR", help="Output folder (created if needed).")
@click.option("--json-dir", default=None, metavar="DIR", help="Also write one JSON result per pair into this folder.")
@click.option("--colmap", default=None, metavar="DATABASE.db",
              help="Also write a COLMAP database (needs pycolmap); rebuilt at the end of each run.")
@matcher_options
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or summary; only errors.")
@user_errors
def batch(pairs_file: str, images_dir: str, out_dir: str, json_dir: str | None, colmap: str | None,
          quiet: bool, **kwargs: Any) -> None:
    """Match every pair of a pairs file; resumable, with a feature cache."""
    from .. import ImpError
    from ..io.pairs import read_pairs
    from ..io.results import FeatureStore, MatchStore

    options = pop_matcher_options(kwargs)
    entries = read_pairs(pairs_file)
    if not entries:
        raise ImpError(f"no pairs in {pairs_file}")
    images = Path(images_dir)
    if not images.is_dir():
        raise ImpError(f"--images: not a folder: {images_dir}")
    if colmap:
        from ..io.colmap import import_pycolmap

        import_pycolmap()  # before hours of matching, not after
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = Path(json_dir) if json_dir else None
    if json_path is not None:
        json_path.mkdir(parents=True, exist_ok=True)
    check_output_path(colmap, "--colmap")

    matcher = build_matcher(options)
    features = FeatureStore(out / FEATURES_FILE, feature_settings(matcher, options))
    matches = MatchStore(out / MATCHES_FILE, match_settings(matcher))
    failures = FailureLog(out / FAILURES_FILE)
    counts = BatchCounts()
    try:
        with _sigterm_as_interrupt(), _progress(quiet) as progress:
            extract_all(matcher, features, images, image_names(entries), progress, counts)
            match_all(matcher, features, matches, images, entries, json_path, failures, progress, counts)
    except KeyboardInterrupt:
        done = counts.skipped + counts.matched
        fail(f"interrupted after {done} of {len(entries)} pairs; rerun the same command to resume",
             EXIT_INTERRUPTED)

    exported = export_colmap(Path(colmap), features, matches, entries) if colmap else None
    if not quiet:
        _print_summary(counts, out, failures, colmap, exported)
    if counts.failed:
        click.echo(f"{counts.failed} of {counts.pairs} pairs failed; reasons in {failures.path}", err=True)
        raise SystemExit(EXIT_PARTIAL)


def _print_summary(counts: BatchCounts, out: Path, failures: FailureLog, colmap: str | None,
                   exported: tuple[int, int] | None) -> None:
    console = stdout_console()
    console.print(
        f"images: {counts.images} ({counts.images_cached} cached, "
        f"{counts.images - counts.images_cached - counts.images_failed} extracted, {counts.images_failed} failed)"
    )
    console.print(
        f"pairs:  {counts.pairs} ({counts.matched} matched, {counts.skipped} already done, {counts.failed} failed)"
    )
    console.print(f"results: {out / FEATURES_FILE}, {out / MATCHES_FILE}")
    if colmap and exported is not None:
        console.print(f"colmap: {colmap} ({exported[0]} images, {exported[1]} pairs)")
