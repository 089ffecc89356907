"""`imp reconstruct IMAGES --out DIR`: cameras and 3D points from a folder of photos.

Thin: parses the options, calls :func:`impcli.reconstruction.reconstruct`, draws its stages
with rich bars (the batch command's) and prints the summary.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from ..pipeline.options import RECONSTRUCTION_DEFAULTS
from .cluster import cluster_engine, cluster_options, pop_cluster_options
from .common import (EXIT_INTERRUPTED, fail, matcher_options, parse_intrinsics, pop_matcher_options, stdout_console,
                     user_errors)

EXAMPLES = """
\b
Examples:
  imp reconstruct photos/ --out model/
  imp reconstruct photos/ --out model/ --pairs retrieval:20 --mode eimp
  imp reconstruct frames/ --out model/ --pairs sequential:10 --camera shared
  imp reconstruct photos/ --out model/ --K 1380,1382,760,503 --mapper global
  imp reconstruct /shared/photos --out /shared/model --scheduler tcp://head:8786
  imp reconstruct photos/ --out aliked/ --features aliked --reference model/model

\b
--pairs: exhaustive (every pair; up to a few hundred images), sequential:N (each
image with the N after it in name order), retrieval:K (each image with its K most
similar, by VLAD on its own features), or a pairs file ('name0 name1' lines).

\b
Writes DIR/model (COLMAP binary), DIR/model-text, DIR/summary.json, DIR/topview.png
(cameras and points from above), DIR/pairs.txt, and the batch files DIR/features.h5,
DIR/matches.h5 (hloc's layout) and DIR/database.db. Rerunning the same command reuses
the features and matches already done.

\b
Pose-guided matching is off here (--pose-guided turns it on): the matches it adds
are less precise, and bundle adjustment pays for them.

\b
--reference MODEL keeps the cameras of a COLMAP model of the same photos (poses and
intrinsics, as hloc's triangulation does): the matches are triangulated into it and
nothing is mapped, so --camera, --K, --cameras and --mapper do not apply.
"""


@click.command("reconstruct", epilog=EXAMPLES, short_help="Cameras and 3D points from a folder of photos.")
@click.argument("images", type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Output folder.")
@click.option("--pairs", default="exhaustive", show_default=True,
              help="exhaustive, sequential:N, retrieval:K, or a pairs file.")
@click.option("--camera", "camera_mode", type=click.Choice(["auto", "shared", "per-image"]), default="auto",
              show_default=True, help="One camera for all images or one each (auto: shared when sizes and focal priors agree).")
@click.option("--K", "K_value", default=None, metavar="K",
              help="Known intrinsics of every image: 'fx,fy,cx,cy', nine numbers, or a 3x3 file.")
@click.option("--cameras", "cameras_file", default=None, type=click.Path(dir_okay=False, path_type=Path),
              help="Known intrinsics per image: lines 'name fx fy cx cy' (a scene's cameras.txt reads too).")
@click.option("--no-exif", is_flag=True, help="Ignore EXIF focal lengths.")
@click.option("--refine-intrinsics/--fix-intrinsics", default=None,
              help="Refine intrinsics in bundle adjustment [default: refine unless all are known].")
@click.option("--mapper", type=click.Choice(["incremental", "global"]), default="incremental", show_default=True,
              help="pycolmap's incremental mapper or its global one (GLOMAP).")
@click.option("--mapper-threads", type=int, default=-1, show_default=True, help="Mapper threads (-1: all).")
@click.option("--reference", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="A COLMAP model of these photos: triangulate into its cameras instead of mapping.")
@matcher_options(defaults=RECONSTRUCTION_DEFAULTS)
@cluster_options
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or summary; only errors.")
@user_errors
def reconstruct_command(images: Path, out_dir: Path, pairs: str, camera_mode: str, K_value: str | None,
                        cameras_file: Path | None, no_exif: bool, refine_intrinsics: bool | None, mapper: str,
                        mapper_threads: int, reference: Path | None, quiet: bool, **kwargs: Any) -> None:
    """Reconstruct the photos under IMAGES: matches by IMP / EIMP, mapping by pycolmap."""
    from ..batch import output_lock
    from ..reconstruction import CameraOptions, MapperOptions, reconstruct
    from ..reconstruction.cameras import read_intrinsics_file
    from .common import sigterm_as_interrupt
    from .progress import RichStages, stage_bars
    from .common import build_matcher

    if reference is not None:
        clashing = [name for name, given in (("--K", K_value), ("--cameras", cameras_file),
                                              ("--camera", camera_mode != "auto"), ("--mapper", mapper != "incremental"),
                                              ("--refine-intrinsics", refine_intrinsics is not None)) if given]
        if clashing:
            fail(f"--reference keeps the model's cameras and maps nothing: drop {', '.join(clashing)}")
    cameras = CameraOptions(
        mode=camera_mode, K=parse_intrinsics(K_value, "--K") if K_value else None,
        known=read_intrinsics_file(cameras_file) if cameras_file else None, use_exif=not no_exif,
        refine=refine_intrinsics,
    )
    mapping = MapperOptions(mapper=mapper, threads=mapper_threads)
    out_dir.mkdir(parents=True, exist_ok=True)
    with output_lock(out_dir), cluster_engine(**pop_cluster_options(kwargs), quiet=quiet) as engine:
        matcher = build_matcher(pop_matcher_options(kwargs))
        try:
            with sigterm_as_interrupt(), stage_bars(quiet) as bars:
                run = reconstruct(images, out_dir, matcher, pairs=pairs, cameras=cameras, mapper=mapping,
                                  progress=RichStages(bars), engine=engine, reference=reference)
        except KeyboardInterrupt:
            fail("interrupted; rerun the same command to resume from the features and matches done",
                 EXIT_INTERRUPTED)
    if quiet:
        return
    m, console = run.mapping, stdout_console()
    console.print(f"registered: {m.registered} / {m.images} images ({run.cameras} camera{'s' if run.cameras != 1 else ''})")
    if run.reference:
        console.print(f"cameras:    kept from {run.reference} (points triangulated, nothing mapped)")
    console.print(f"points:     {m.points:,} (mean track length {m.mean_track_length:.2f}, "
                  f"mean reprojection error {m.mean_reprojection_error:.2f} px)")
    times = ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in run.stage_s.items())
    console.print(f"time:       {run.total_s:.1f} s ({times})")
    if m.unregistered:
        console.print(f"unregistered: {', '.join(m.unregistered)}")
    for name, reason in run.failed_images.items():
        console.print(f"failed: {name}: {reason}")
    console.print(f"model: {m.model_dir} (text: {m.text_dir}), summary: {out_dir / 'summary.json'}, "
                  f"top view: {out_dir / 'topview.png'}")
