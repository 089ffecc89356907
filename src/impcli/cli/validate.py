"""`imp validate WEIGHTS --val CACHE`: held-out accuracy of trained weights (or of a nearest-neighbour
baseline, `--baseline mnn`) on a cache."""

from __future__ import annotations

import sys

import click

from .common import stdout_console, user_errors
from .progress import progress_bar


def _option(text: str) -> tuple[str, object]:
    """KEY=VALUE of --option: a Matcher option with its value parsed as imp eval parses them."""
    from ..errors import ImpError
    from ..evaluation.methods import parse_value

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ImpError(f"--option: expected KEY=VALUE, got {text!r}")
    return key.strip(), parse_value(value)


@click.command("validate")
@click.argument("weights", type=click.Path(dir_okay=False), required=False)
@click.option("--val", "val_dir", required=True, type=click.Path(file_okay=False),
              help="Validation cache folder (imp data synthetic, scenes or sfm).")
@click.option("--baseline", default=None, metavar="METHOD",
              help="Score a nearest-neighbour baseline instead of weights: mnn, nnrt or nnrt:ratio=0.9 "
                   "(the cache's features, the Matcher's robust estimator).")
@click.option("--pairs", "num_pairs", type=int, default=200, show_default=True, help="Pairs scored (the first ones).")
@click.option("--threads", type=click.IntRange(min=1), default=None, help="CPU threads for torch.")
@click.option("--option", "options", multiple=True, metavar="KEY=VALUE",
              help="A Matcher option, e.g. early_stop=false or mode=eimp (repeatable).")
@click.option("--no-blocks", is_flag=True, help="Skip the per-block precision / recall.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the report (imp eval's format, every pair's error) here.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@user_errors
def validate_command(weights: str | None, val_dir: str, baseline: str | None, num_pairs: int, threads: int | None,
                     options: tuple[str, ...], no_blocks: bool, json_path: str | None, quiet: bool) -> None:
    """Score matcher WEIGHTS on the first pairs of a held-out cache: pose AUC at 5/10/20 degrees
    with the true intrinsics and, per block, precision and recall of the matches against the
    depth ground truth. With --baseline instead of WEIGHTS: the same pose scores for plain
    nearest-neighbour matching of the same features.

    \b
    Example:
      imp validate runs/ft/model.pt --val cache/val --pairs 200 --json val_ft.json
      imp compare val_ft.json val_base.json      (two weight files, pair by pair)
      imp validate --baseline mnn --val cache/val --pairs 200 --json val_mnn.json
      imp compare val_ft.json val_mnn.json --methods imp,mnn
    """
    from ..evaluation.report import print_report, write_json
    from ..training.validate import validate

    matcher_options = dict(_option(o) for o in options)
    with progress_bar("validating", quiet) as update:
        report = validate(weights, val_dir, num_pairs, threads, blocks=not no_blocks, progress=update,
                          baseline=baseline, **matcher_options)
    if json_path:
        write_json(report, json_path)
    # As imp eval: piped output (logs, CI) would otherwise be cut at 80 columns.
    console = stdout_console()
    if not sys.stdout.isatty():
        console.width = 160
    print_report(report, console)
    summary = report.sets[0].summaries[0]
    if summary.precision_per_block is not None and summary.recall_per_block is not None:
        console.print("per block  precision " + " ".join(f"{100 * p:.1f}" for p in summary.precision_per_block))
        console.print("           recall    " + " ".join(f"{100 * r:.1f}" for r in summary.recall_per_block))
