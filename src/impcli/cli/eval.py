"""`imp eval SETDIR [SETDIR...]`: accuracy of IMP, EIMP and the baselines on sets with ground truth."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from ..errors import ImpError
from .common import matcher_options


@click.command("eval")
@click.argument("set_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "--methods",
    default="imp,eimp,mnn,nnrt",
    show_default=True,
    help="Comma-separated: imp, eimp, mnn (mutual NN), nnrt (NN + ratio test), lightglue (LightGlue's own "
    "procedure: confidence exit and pruning, on our LightGlue network; aliked); options after colons, e.g. "
    "imp:early_stop=false, nnrt:ratio=0.9, imp:network=lightglue (LightGlue's network under IMP's procedure) or "
    "lightglue:depth_confidence=-1 (all 9 layers).",
)
@matcher_options(only=("features", "network", "max_keypoints", "resize", "device", "threads", "weights",
                       "feature_weights", "colour", "detection_threshold"),
                 defaults={"device": "cpu"})
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write summaries and per-pair records here.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option("--sfm", is_flag=True, help="The folders are SfM scenes (images/, cameras.txt): reconstruct each "
              "(methods imp, eimp, colmap; default all three; matched as imp reconstruct matches, without "
              "pose-guided matching) and score the cameras.")
@click.option("--sfm-out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="With --sfm: keep the models under this folder (scene/method); a rerun reuses its matches.")
@click.option("--sfm-intrinsics", type=click.Choice(["known", "estimated"]), default="known", show_default=True,
              help="With --sfm: give every method the true intrinsics (fixed), or none (estimated, refined).")
@click.pass_context
def eval_command(
    ctx: click.Context,
    set_dirs: tuple[Path, ...],
    methods: str,
    features: str,
    network: str | None,
    max_keypoints: int,
    resize: int,
    device: str,
    threads: int | None,
    weights: str | None,
    feature_weights: str | None,
    colour: bool,
    detection_threshold: float | None,
    json_path: Path | None,
    quiet: bool,
    sfm: bool,
    sfm_out: Path | None,
    sfm_intrinsics: str,
) -> None:
    """Evaluate matchers on SETDIR folders, each holding images and a pairs.txt with ground truth.

    Prints one table per set: pose AUC at 5/10/20 degrees (homography sets: corner-error AUC
    at 3/5/10 px), precision, matching score, mean blocks run and median time per pair.
    """
    # Imported here so that `imp --help` does not pay for torch and OpenCV.
    from rich.console import Console

    from ..evaluation.evaluate import evaluate
    from ..evaluation.report import print_report, write_json

    # Piped output (logs, CI) would otherwise be cut at 80 columns.
    console = Console() if sys.stdout.isatty() else Console(width=160)
    if sfm:
        from .eval_sfm import run_sfm

        default_methods = ctx.get_parameter_source("methods") == click.core.ParameterSource.DEFAULT
        matcher = dict(features=features, network=network, max_keypoints=max_keypoints, resize=resize or None,
                       device=device, threads=threads,
                       weights=weights, feature_weights=feature_weights, colour=colour,
                       detection_threshold=detection_threshold)
        run_sfm(list(set_dirs), None if default_methods else methods, matcher, sfm_out, sfm_intrinsics, json_path,
                console, quiet)
        return
    options = dict(methods=methods, features=features, max_keypoints=max_keypoints, resize=resize or None,
                   device=device, weights=weights)
    if network not in (None, "imp"):  # recorded in the report's matcher options only when not the default
        options["network"] = network
    if threads is not None:
        from ..devices import set_threads

        set_threads(threads)  # for the baselines too, which build no Matcher
        options["threads"] = threads
    if feature_weights:  # recorded in the report's matcher options only when given
        options["feature_weights"] = feature_weights
    if colour:
        options["colour"] = True
    if detection_threshold is not None:
        options["detection_threshold"] = detection_threshold
    try:
        report = _run(evaluate, list(set_dirs), options, console, quiet)
        if json_path is not None:
            write_json(report, json_path)
    except ImpError as exc:
        raise click.ClickException(str(exc)) from None
    print_report(report, console)
    if json_path is not None and not quiet:
        console.print(f"wrote {json_path}")


def _run(evaluate: Callable[..., Any], set_dirs: list[Path], options: dict[str, Any], console: Any,
         quiet: bool) -> Any:
    """evaluate(), with a progress bar over the pairs of each set unless quiet."""
    if quiet:
        return evaluate(set_dirs, **options)

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as bar:
        current: dict[str, Any] = {}

        def progress(name: str, done: int, total: int) -> None:
            if done == 0:  # a new set starts
                current["task"] = bar.add_task(name, total=total)
            bar.update(current["task"], completed=done)

        return evaluate(set_dirs, progress=progress, **options)
