"""`imp finetune PHOTOS --out WEIGHTS.pt`: adapt the matcher to your own photos (impcli.training.finetune)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from .common import matcher_options, pop_matcher_options, sigterm_as_interrupt, stdout_console, user_errors

#: The library's defaults (training.finetune.FinetuneConfig), written out so that `imp --help`
#: imports no numpy; tests/test_finetune.py checks that the two agree.
DEFAULTS = {"max_keypoints": 1024, "resize": 640, "mode": "eimp", "holdout": 0.3, "seed": 0, "steps": 300,
            "batch_size": 4, "num_keypoints": 512, "lr": 5e-5, "warmup_steps": 30, "decay_start": 0.5,
            "crop_probability": 0.0, "data_fraction": 0.5, "pairs": "auto", "max_pairs": 400, "min_shared": 30,
            "min_train_pairs": 8, "min_heldout_pairs": 3, "modes": ("imp", "eimp")}


def _modes(ctx: click.Context, param: click.Parameter, value: str) -> tuple[str, ...]:
    modes = tuple(m.strip().lower() for m in value.split(",") if m.strip())
    if not modes or any(m not in ("imp", "eimp") for m in modes):
        raise click.BadParameter("give imp, eimp or imp,eimp")
    return modes


@click.command("finetune")
@click.argument("photos", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The fine-tuned weights (then: imp match --weights OUT). A report goes beside them (OUT with .json).")
@click.option("--work", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where reconstructions are kept, one folder per photo folder (imp data sfm --work's layout): "
                   "a rerun reuses them. Default: RUN/sfm.")
@click.option("--run", "run_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run folder: labels, split, training checkpoints, validation reports. Default: OUT's name "
                   "with .finetune, beside it. Rerunning the command resumes it.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The report (default: OUT with .json).")
@click.option("--force", is_flag=True, help="Overwrite an existing OUT and report.")
@click.option("--init", "init", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Weights to start from (default: the shipped imp_<features>.pt; an untrained network where none "
                   "exist). They also match the photos for the reconstruction.")
@click.option("--data", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="A training cache (imp data synthetic) to mix in against forgetting; repeatable.")
@click.option("--data-fraction", type=click.FloatRange(0, 1, max_open=True), default=DEFAULTS["data_fraction"],
              show_default=True, help="Fraction of training draws from the --data caches.")
@click.option("--holdout", type=click.FloatRange(0, 1, min_open=True, max_open=True), default=DEFAULTS["holdout"],
              show_default=True, help="Fraction of each folder's images held out: only pairs of two held-out "
                                      "images validate, and no held-out image is trained on.")
@click.option("--seed", type=int, default=DEFAULTS["seed"], show_default=True, help="Seed of the split, the pair draw "
              "and training.")
@click.option("--steps", type=click.IntRange(min=1), default=DEFAULTS["steps"], show_default=True,
              help="Training steps (a rerun with more steps continues the run).")
@click.option("--batch-size", type=click.IntRange(min=1), default=DEFAULTS["batch_size"], show_default=True)
@click.option("--keypoints", "num_keypoints", type=click.IntRange(min=1), default=DEFAULTS["num_keypoints"],
              show_default=True, help="Keypoints per image in a training sample.")
@click.option("--lr", type=click.FloatRange(0, min_open=True), default=DEFAULTS["lr"], show_default=True)
@click.option("--warmup", "warmup_steps", type=click.IntRange(min=0), default=DEFAULTS["warmup_steps"],
              show_default=True, help="Steps of linear warm-up.")
@click.option("--decay-start", type=click.FloatRange(0, 1), default=DEFAULTS["decay_start"], show_default=True,
              help="Fraction of the steps after which the rate decays (cosine) to a tenth.")
@click.option("--crop", "crop_probability", type=click.FloatRange(0, 1), default=DEFAULTS["crop_probability"],
              show_default=True, help="Fraction of training pairs cropped to random windows.")
@click.option("--pairs", default=DEFAULTS["pairs"], show_default=True,
              help="Pairs matched for the reconstruction: auto (exhaustive up to 30 images, else retrieval:15), "
                   "exhaustive, sequential:N, retrieval:K, or a pairs file.")
@click.option("--max-pairs", type=click.IntRange(min=1), default=DEFAULTS["max_pairs"], show_default=True,
              help="Labelled pairs per folder, drawn evenly across relative rotation.")
@click.option("--min-shared", type=click.IntRange(min=1), default=DEFAULTS["min_shared"], show_default=True,
              help="A labelled pair shares this many 3D points.")
@click.option("--min-train-pairs", type=click.IntRange(min=1), default=DEFAULTS["min_train_pairs"],
              show_default=True, help="Fewer training pairs than this is an error.")
@click.option("--min-heldout-pairs", type=click.IntRange(min=1), default=DEFAULTS["min_heldout_pairs"],
              show_default=True, help="Fewer held-out pairs than this is an error.")
@click.option("--modes", default="imp,eimp", show_default=True, callback=_modes,
              help="Matcher modes validated before and after.")
@matcher_options(only=("features", "mode", "max_keypoints", "resize", "device", "threads", "feature_weights",
                       "colour"),
                 defaults={"max_keypoints": DEFAULTS["max_keypoints"], "resize": DEFAULTS["resize"],
                           "mode": DEFAULTS["mode"]})
@click.option("--quiet", is_flag=True, help="No progress bars or notes; the table and the verdict only.")
@user_errors
def finetune_command(photos: tuple[Path, ...], out: Path, work: Path | None, run_dir: Path | None,
                     json_path: Path | None, force: bool, quiet: bool, **kwargs: Any) -> None:
    """Adapt the matcher to a photo collection of your own (a building, a product line, a drone
    survey): reconstruct and label PHOTOS through Structure-from-Motion, hold out a part of the
    images, fine-tune from the shipped weights, and validate before and after on the held-out
    pairs. No depth, no poses, no downloads. --mode, --max-keypoints and --resize are the
    reconstruction's matcher settings (and the labels' keypoints).

    The weights are written whatever the outcome; the report and the last line say whether
    they beat the starting weights on the held-out pairs, and whether the gap is beyond the
    noise of so few pairs (paired bootstrap).

    \b
    Example:
      imp finetune photos/facade --out facade.pt --threads 2
      imp match a.jpg b.jpg --weights facade.pt
    """
    import torch

    from ..devices import resolve_device
    from ..errors import ImpError
    from ..training.finetune import finetune
    from .progress import RichStages, stage_bars

    changes = {**kwargs, **pop_matcher_options(kwargs)}
    with sigterm_as_interrupt(), stage_bars(quiet) as bars:
        def log(line: str) -> None:
            if quiet:
                return
            if bars.disable:
                click.echo(line, err=True)
            else:
                bars.console.print(line, markup=False, highlight=False)

        # Piped (nohup, CI): a line as each stage starts instead of bars.
        progress = _StageLines(log) if bars.disable else RichStages(bars)
        try:
            report = finetune(list(photos), out, work=work, run=run_dir, json_path=json_path, force=force,
                              progress=progress, log=log, **changes)
        except torch.OutOfMemoryError:
            raise ImpError(f"out of memory on {resolve_device(changes.get('device', 'auto'))} at --batch-size "
                           f"{changes['batch_size']} --keypoints {changes['num_keypoints']}: lower either; the same "
                           "command resumes from the last checkpoint") from None
    console = stdout_console()
    if not console.is_terminal:
        console.width = 160
    console.print(_table(report))
    console.print(f"weights: {report.out}  report: {report.json}")
    console.print(report.message)


class _StageLines:
    """The library's stage reports as one line per stage (where no bar can be drawn)."""

    def __init__(self, log: Any):
        self.log = log

    def start(self, stage: str, total: int) -> None:
        self.log(f"{stage} ({total})" if total > 1 else stage)

    def update(self, note: str) -> None:
        pass

    def advance(self) -> None:
        pass


def _table(report: Any) -> Any:
    from rich.table import Table

    split = report.split
    images = sum(len(v) for v in split["heldout_images"].values())
    table = Table(title=f"held-out pairs: {split['heldout_pairs']} (among {images} images never trained on); "
                        f"training pairs: {split['train_pairs']}")
    for header in ("mode", "weights", "AUC@5", "AUC@10", "AUC@20", "precision", "recall", "no pose"):
        table.add_column(header, justify="left" if header in ("mode", "weights") else "right")
    start = {"shipped": "start (shipped)", "given": "start (--init)", "untrained": "start (untrained)"}[report.init_source]
    for m in report.modes:
        rows = []
        for label, s in ((start, m.before), ("fine-tuned", m.after)):
            rows.append((label, [100 * s["auc"][k] for k in ("5", "10", "20")],
                         [100 * s["precision_per_block"][-1], 100 * s["recall_per_block"][-1]], s["failures"]))
        for label, auc, blocks, failures in rows:
            table.add_row(m.mode.upper(), label, *(f"{a:.1f}" for a in auc), *(f"{b:.1f}" for b in blocks),
                          str(failures))
        change = [a - b for a, b in zip(rows[1][1], rows[0][1])] + [a - b for a, b in zip(rows[1][2], rows[0][2])]
        table.add_row("", "change", *(f"{c:+.1f}" for c in change), f"{rows[1][3] - rows[0][3]:+d}")
    table.caption = ("AUC: pose error max(R, t) against the SfM cameras; precision / recall: the last block's "
                     "matches against the tracks (%)")
    return table
