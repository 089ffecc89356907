"""`imp batch PAIRS --images DIR --out OUTDIR`: many pairs, features cached once per image.

The run has three stages: extract the features of every image not yet in features.h5, match
every pair not yet complete in matches.h5, and (with --colmap) export everything to a COLMAP
database. The engine is the library's (:mod:`impcli.batch`); this command parses the options,
calls it, and draws its progress and summary with rich.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from .common import (
    EXIT_INTERRUPTED,
    EXIT_PARTIAL,
    build_matcher,
    check_output_path,
    fail,
    matcher_options,
    pop_matcher_options,
    sigterm_as_interrupt,
    stdout_console,
    user_errors,
)
from .cluster import cluster_engine, cluster_options, pop_cluster_options
from .progress import RichStages, stage_bars

if TYPE_CHECKING:
    from ..batch import BatchCounts

EXAMPLES = """
\b
Examples:
  imp batch pairs.txt --images scene/ --out results/
  imp batch pairs_with_gt.txt --images scene/ --out results/ --json-dir results/json
  imp batch pairs.txt --images scene/ --out results/ --colmap results/database.db
  imp batch pairs.txt --images scene/ --out results/ --workers 4
  imp batch pairs.txt --images /shared/scene --out /shared/out --scheduler tcp://head:8786

\b
PAIRS holds one pair per line, 'name0 name1' (hloc), or SuperGlue's pairs_with_gt
lines 'name0 name1 rot0 rot1 K0[9] K1[9] T_0to1[16]' whose intrinsics are used
(rot0/rot1 are ignored: images are matched as stored, where K and T hold).
Names are relative to --images; '#' starts a comment.

\b
Writes OUTDIR/features.h5 (per image: keypoints, descriptors, scores) and
OUTDIR/matches.h5 (per pair 'name0/name1': matches, scores, inliers, F, E, R, t).
Rerunning the same command skips finished images and pairs. Pairs that fail
(missing or unreadable image, a name outside --images) are listed in
OUTDIR/failures.txt with the reason, in pairs-file format, and the exit status
is 2. One run at a time per OUTDIR: a second one exits at once, naming the first.

\b
--workers N (local processes) or --scheduler ADDRESS (a running Dask cluster)
split the work into shards run as Dask tasks; the files written are the same.
A rerun merges the shards an interrupted run finished and does the rest.
"""


# --- the command -----------------------------------------------------------------------------


@click.command(epilog=EXAMPLES, short_help="Match many pairs from a pairs file (cached, resumable).")
@click.argument("pairs_file", metavar="PAIRS")
@click.option("--images", "images_dir", required=True, metavar="DIR", help="Folder the image names are relative to.")
@click.option("--out", "out_dir", required=True, metavar="OUTDIR", help="Output folder (created if needed).")
@click.option("--json-dir", default=None, metavar="DIR", help="Also write one JSON result per pair into this folder.")
@click.option("--colmap", default=None, metavar="DATABASE.db",
              help="Also write a COLMAP database (needs pycolmap); rebuilt at the end of each run.")
@matcher_options
@cluster_options
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or summary; only errors.")
@user_errors
def batch(pairs_file: str, images_dir: str, out_dir: str, json_dir: str | None, colmap: str | None,
          quiet: bool, **kwargs: Any) -> None:
    """Match every pair of a pairs file; resumable, with a feature cache."""
    from ..errors import ImpError
    from ..pipeline.options import MatcherOptions
    from ..batch import (FAILURES_FILE, FEATURES_FILE, MATCHES_FILE, BatchCounts, as_entries, export_colmap,
                         output_lock, run_batch)

    options = pop_matcher_options(kwargs)
    cluster = pop_cluster_options(kwargs)
    entries = as_entries(pairs_file)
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
    if json_dir:
        Path(json_dir).mkdir(parents=True, exist_ok=True)
    check_output_path(colmap, "--colmap")

    counts = BatchCounts()
    features, matches = out / FEATURES_FILE, out / MATCHES_FILE
    # The lock first, before a cluster or the model: a second run on OUTDIR stops at once.
    with output_lock(out), cluster_engine(**cluster, quiet=quiet) as engine:
        # On a cluster the workers load the model; the client only needs its settings.
        matcher = build_matcher(options) if engine is None else MatcherOptions(**options)
        run = run_batch if engine is None else engine.run_batch
        try:
            with sigterm_as_interrupt(), stage_bars(quiet) as bars:
                run(entries, images, out, matcher, json_dir=json_dir, progress=RichStages(bars), counts=counts)
        except KeyboardInterrupt:
            done = counts.skipped + counts.matched
            fail(f"interrupted after {done} of {len(entries)} pairs; rerun the same command to resume",
                 EXIT_INTERRUPTED)
        exported = export_colmap(colmap, entries, features, matches) if colmap else None
    if not quiet:
        _print_summary(counts, (features, matches), colmap, exported)
    if counts.failed:
        click.echo(f"{counts.failed} of {counts.pairs} pairs failed; reasons in {out / FAILURES_FILE}", err=True)
        raise SystemExit(EXIT_PARTIAL)


def _print_summary(counts: "BatchCounts", results: tuple[Path, Path], colmap: str | None,
                   exported: tuple[int, int] | None) -> None:
    console = stdout_console()
    console.print(
        f"images: {counts.images} ({counts.images_cached} cached, "
        f"{counts.images - counts.images_cached - counts.images_failed} extracted, {counts.images_failed} failed)"
    )
    console.print(
        f"pairs:  {counts.pairs} ({counts.matched} matched, {counts.skipped} already done, {counts.failed} failed)"
    )
    console.print(f"results: {results[0]}, {results[1]}")
    if colmap and exported is not None:
        console.print(f"colmap: {colmap} ({exported[0]} images, {exported[1]} pairs)")
