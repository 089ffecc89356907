"""`imp data`: build training caches, from synthetic scenes (`synthetic`) or real images with depth (`scenes`)."""

from __future__ import annotations

from pathlib import Path

import click

from ..features import EXTRACTORS
from ..pipeline.options import MatcherOptions
from .common import matcher_options, stderr_console, user_errors
from .progress import progress_bar

#: The defaults of datasets.synthetic.CameraRange, restated so that `imp --help` imports no numpy;
#: a test checks that they agree.
BASELINE = (0.05, 0.8)
MAX_ROTATION_DEG = 45.0
GAZE_OFFSET = 0.08
COLOUR_HELP = ("ALIKED: extract from the colour images (default: grey, three equal channels); recorded in the "
               "cache. RootSIFT and SuperPoint read grey only.")
#: The matching commands' help (one source: MatcherOptions), and where the value goes here.
THRESHOLD_HELP = MatcherOptions.__dataclass_fields__["detection_threshold"].metadata["help"] + " Recorded in the cache."


def texture_options(func):
    """--textures DIR and --procedural-textures, for every command that renders synthetic pairs."""
    func = click.option("--procedural-textures", "procedural", is_flag=True,
                        help="No photographs: procedural surfaces only (works anywhere; less natural "
                             "surfaces than photos).")(func)
    return click.option("--textures", type=click.Path(exists=True, file_okay=False), default=None, metavar="DIR",
                        help="Folder of photographs (any photos) cropped into surface textures.")(func)


def texture_folder(textures: str | None, procedural: bool) -> str | None:
    """The texture folder to render with, None for procedural textures; ImpError if neither is chosen."""
    from ..errors import ImpError

    if textures and procedural:
        raise ImpError("give --textures DIR or --procedural-textures, not both")
    if not textures and not procedural:
        raise ImpError("synthetic pairs need textures: give --textures DIR (a folder of photographs) "
                       "or --procedural-textures")
    return textures


def _log_lines(quiet: bool) -> bool:
    """A line per shard where no bar can be drawn (stderr is a log file), unless --quiet."""
    return not quiet and not stderr_console().is_terminal


#: --feature-weights of the commands that build caches or train (the matching commands' is a
#: MatcherOptions field): a missing file or unknown name is the extractor's one-line error.
feature_weights_option = click.option(
    "--feature-weights", metavar="PATH", default=None,
    help="Extractor weights: your superpoint_v1.pth for --features superpoint; for ALIKED a file, or a published "
         "model by name (aliked-n16rot, aliked-n32; default: aliked-n16, found as `imp info` says).")


@click.group("data")
def data() -> None:
    """Build a training cache (features and ground-truth matches, in shards) for `imp train --data`.

    \b
    Examples:
      imp data synthetic cache/train --num 4000 --textures photos/
      imp data synthetic cache/wide --start 2000000 --num 1600 --baseline 0.3 1.1 --max-rotation 60 --textures photos/
      imp data scenes my_scene/ cache/my_scene
      imp data scenes scene_info/0015.npz cache/md0015 --root /data/megadepth
      imp data sfm photos/buddha photos/sceaux --out cache/sfm     real photos, no depth (SfM)
    """


@data.command("synthetic")
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--start", type=click.IntRange(min=0), default=0, show_default=True, help="First seed.")
@click.option("--num", type=click.IntRange(min=1), default=4000, show_default=True, help="Number of pairs (seeds).")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Processes.")
@click.option("--max-keypoints", type=click.IntRange(1, 32767), default=1024, show_default=True,
              help="Keypoints per view.")
@click.option("--features", type=click.Choice(EXTRACTORS), default="rootsift", show_default=True,
              help="Local features stored in the cache.")
@feature_weights_option
@texture_options
@click.option("--shard-size", type=click.IntRange(min=1), default=200, show_default=True, help="Pairs per shard file.")
@click.option("--width", type=click.IntRange(min=16), default=640, show_default=True)
@click.option("--height", type=click.IntRange(min=16), default=480, show_default=True)
@click.option("--baseline", type=(float, float), default=BASELINE, show_default=True, metavar="LOW HIGH",
              help="Camera distance as a fraction of the distance to the scene (log-uniform).")
@click.option("--max-rotation", type=float, default=MAX_ROTATION_DEG, show_default=True, help="Degrees.")
@click.option("--gaze-offset", type=float, default=GAZE_OFFSET, show_default=True,
              help="Spread of the second camera's looked-at point, as a fraction of the distance (larger: "
                   "the common structure moves further across the image).")
@click.option("--repeated", type=click.FloatRange(0.0, 1.0), default=0.0, show_default=True,
              help="Probability that a surface carries a repeated pattern (facade windows, tiles).")
@click.option("--colour", is_flag=True, help=COLOUR_HELP)
@click.option("--detection-threshold", type=click.FloatRange(min=0.0), default=None, help=THRESHOLD_HELP)
@click.option("--quiet", is_flag=True, help="No progress bar (or lines, where stderr is not a terminal).")
@user_errors
def synthetic(out: str, start: int, num: int, workers: int, max_keypoints: int, features: str,
              feature_weights: str | None, textures: str | None,
              procedural: bool, shard_size: int, width: int, height: int, baseline: tuple[float, float],
              max_rotation: float, gaze_offset: float, repeated: float, colour: bool,
              detection_threshold: float | None, quiet: bool) -> None:
    """Render NUM synthetic pairs (seeds START on) into the cache folder OUT.

    A rerun resumes: shards that exist are kept. The same seeds and textures give the same
    pairs, whatever --workers is.
    """
    from ..errors import ImpError
    from ..datasets.cache import build_cache
    from ..datasets.synthetic import CameraRange

    folder = texture_folder(textures, procedural)
    try:
        cameras = CameraRange((baseline[0], baseline[1]), max_rotation, gaze_offset)
    except ValueError as exc:
        raise ImpError(str(exc)) from None
    with progress_bar(f"building {Path(out).name}", quiet) as update:
        try:
            paths = build_cache(out, start, num, workers=workers, max_keypoints=max_keypoints, texture_dir=folder,
                                shard_size=shard_size, progress=_log_lines(quiet), size=(width, height), cameras=cameras,
                                repeated=repeated, on_progress=update, extractor=features,
                                extractor_weights=feature_weights, colour=colour,
                                detection_threshold=detection_threshold)
        except ValueError as exc:  # a folder built with other settings
            raise ImpError(str(exc)) from None
    click.echo(f"{len(paths)} shards in {out}", err=True)


@data.command("scenes")
@click.argument("source", type=click.Path(exists=True))
@click.argument("out", type=click.Path(file_okay=False))
@click.option("--root", type=click.Path(file_okay=False), default=None,
              help="MegaDepth root the scene_info paths are relative to (default: the .npz file's folder).")
@click.option("--min-overlap", type=click.FloatRange(0.0, 1.0), default=0.1, show_default=True)
@click.option("--max-overlap", type=click.FloatRange(0.0, 1.0), default=0.7, show_default=True)
@click.option("--features", type=click.Choice(EXTRACTORS), default="rootsift", show_default=True,
              help="Local features stored in the cache.")
@feature_weights_option
@click.option("--max-keypoints", type=click.IntRange(1, 32767), default=1024, show_default=True)
@click.option("--resize", type=click.IntRange(min=0), default=640, show_default=True,
              help="Long side for extraction, in pixels; 0 keeps the full size.")
@click.option("--colour", is_flag=True, help=COLOUR_HELP)
@click.option("--detection-threshold", type=click.FloatRange(min=0.0), default=None, help=THRESHOLD_HELP)
@click.option("--quiet", is_flag=True, help="No progress bar (or lines, where stderr is not a terminal).")
@user_errors
def scenes(source: str, out: str, root: str | None, min_overlap: float, max_overlap: float, features: str,
           feature_weights: str | None, max_keypoints: int, resize: int, colour: bool,
           detection_threshold: float | None, quiet: bool) -> None:
    """Build a training cache from real images with depth and poses: a scene folder, or a
    MegaDepth scene_info .npz (module impcli.datasets.scenes describes both layouts)."""
    from ..errors import ImpError
    from ..datasets.scenes import build_scene_cache, read_scene_folder, read_scene_info

    path = Path(source)
    if path.is_dir():
        pairs = read_scene_folder(path)
    else:
        pairs = read_scene_info(path, root or path.parent, min_overlap, max_overlap)
    if not pairs:
        raise ImpError(f"no pairs in {path}")
    with progress_bar(f"building {Path(out).name}", quiet) as update:
        paths = build_scene_cache(out, pairs, features, max_keypoints, resize or None,
                                  feature_weights=feature_weights, progress=_log_lines(quiet), on_progress=update,
                                  colour=colour, detection_threshold=detection_threshold)
    click.echo(f"{len(paths)} shards in {out}", err=True)


def _auto_pairs(count: int) -> str:
    """Exhaustive pairs for small folders; retrieval beyond, where n^2 pairs cost too much."""
    return "exhaustive" if count <= 30 else "retrieval:15"


def _reference_for(root: Path | None, name: str) -> Path | None:
    """The reference model of photo folder `name`: ROOT itself, ROOT/<name>/model or ROOT/<name>."""
    from ..reconstruction.mapping import is_model_folder

    if root is None or is_model_folder(root):
        return root
    for candidate in (root / name / "model", root / name):
        if is_model_folder(candidate):
            return candidate
    from ..errors import ImpError

    raise ImpError(f"no reference model for {name} under {root} (looked for {root / name / 'model'} and {root / name})")


@data.command("sfm")
@click.argument("photos", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Cache root: each photo folder's cache goes to OUT/<folder name>.")
@click.option("--work", "work_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where the reconstructions are kept (features, matches, model; a rerun reuses them). "
                   "Default: OUT/.sfm")
@click.option("--pairs", default="auto", show_default=True,
              help="Pairs to match for the reconstruction: auto (exhaustive up to 30 images, else "
                   "retrieval:15), exhaustive, sequential:N, retrieval:K, or a pairs file.")
@click.option("--max-pairs", type=click.IntRange(min=1), default=400, show_default=True,
              help="Labelled pairs per folder, drawn evenly across relative rotation.")
@click.option("--min-shared", type=click.IntRange(min=1), default=30, show_default=True,
              help="A pair must share this many 3D points.")
@click.option("--match-px", type=click.FloatRange(min=0.0, min_open=True), default=3.0, show_default=True,
              help="A track's keypoints are a match when both reproject within this many pixels.")
@click.option("--unmatched-px", type=click.FloatRange(min=0.0, min_open=True), default=8.0, show_default=True,
              help="A triangulated keypoint is unmatched when no keypoint lies this close to its projection.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the pair draw.")
@click.option("--reference", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Known cameras: a COLMAP model of the photos (one folder), or a folder holding one per "
                   "photo folder as REFERENCE/<name>/model (another run's --work). Matches are triangulated "
                   "into it; nothing is mapped.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the per-folder report here.")
@matcher_options(only=("features", "mode", "max_keypoints", "resize", "device", "threads", "weights",
                       "feature_weights", "colour"))
@click.option("--quiet", is_flag=True, help="No progress bars.")
@user_errors
def sfm(photos: tuple[Path, ...], out_dir: Path, work_dir: Path | None, pairs: str, max_pairs: int, min_shared: int,
        match_px: float, unmatched_px: float, seed: int, reference: Path | None, json_path: Path | None, quiet: bool,
        **kwargs) -> None:
    """Label real photographs for training, with no depth and no poses: reconstruct each PHOTOS
    folder with our keypoints (imp reconstruct), then turn the model's tracks into matches and
    unmatched keypoints, and its cameras into poses (module impcli.datasets.sfm).

    \b
    Example (every scene of a collection, one cache each, then train on them):
      imp data sfm photos/* --out cache/sfm
      imp train --data cache/sfm/buddha --data cache/sfm/sceaux --data cache/train --init weights/imp_rootsift.pt --out runs/ft
      # the same folders for ALIKED, on the cameras of the models made above
      imp data sfm photos/* --out cache/sfm_aliked --features aliked --reference cache/sfm/.sfm
    """
    from rich.table import Table

    from ..errors import ImpError
    from ..datasets.sfm import build_sfm_cache
    from ..io.results import write_json_atomic
    from ..reconstruction import MapperOptions
    from ..reconstruction.pairs import list_images
    from .progress import RichStages, stage_bars
    from .common import build_matcher, pop_matcher_options, stdout_console

    names = [folder.resolve().name for folder in photos]
    if len(set(names)) != len(names):
        raise ImpError("two photo folders share a name; their caches would collide under --out")
    from ..reconstruction.mapping import is_model_folder

    if reference is not None and is_model_folder(reference) and len(photos) > 1:
        raise ImpError(f"--reference {reference} is one model; for several folders give a folder of models "
                       "(REFERENCE/<name>/model)")
    work_root = work_dir or out_dir / ".sfm"
    matcher = build_matcher(pop_matcher_options(kwargs))
    # --threads bounds the mapper too (and one thread makes its models reproducible).
    mapper = MapperOptions(threads=matcher.options.threads or -1)
    reports, failures = [], {}
    for folder, name in zip(photos, names):
        try:
            spec = pairs if pairs != "auto" else _auto_pairs(len(list_images(folder)))
            with stage_bars(quiet) as bars:
                report = build_sfm_cache(folder, out_dir / name, work_root / name, matcher, pairs=spec,
                                         max_pairs=max_pairs, min_shared=min_shared, seed=seed, match_px=match_px,
                                         unmatched_px=unmatched_px, mapper=mapper,
                                         progress=RichStages(bars), reference=_reference_for(reference, name))
        except (ImpError, OSError) as exc:  # a folder with no model or no pairs must not stop the others
            failures[name] = str(exc).splitlines()[0]
            stderr_console(quiet).print(f"{name}: {failures[name]}")
            continue
        reports.append(report)
    table = Table(title="labelled pairs per photo folder (matches and unmatched: mean per pair)")
    for header in ("scene", "images", "registered", "3D points", "pairs", "matches", "unmatched", "recon. s",
                   "label s"):
        table.add_column(header)
    for r in reports:
        table.add_row(r.scene, str(r.images), str(r.registered), f"{r.points:,}", f"{r.pairs} of {r.candidate_pairs}",
                      f"{r.matches_per_pair:.0f}", f"{r.unmatched_per_pair:.0f}", f"{r.reconstruct_s:.0f}",
                      f"{r.label_s:.1f}")
    console = stdout_console()
    if not console.is_terminal:
        console.width = 160  # piped into a log: no column squeezed to 80
    console.print(table)
    if json_path:
        write_json_atomic(json_path, {"scenes": [r.to_dict() for r in reports], "failed": failures})
    if failures:
        from .common import EXIT_PARTIAL

        raise SystemExit(EXIT_PARTIAL)
