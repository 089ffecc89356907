"""`imp train`: train the matcher from scratch on synthetic scenes (or a cache you built)."""

from __future__ import annotations

import click

from ..features import EXTRACTORS, extractor_class
from ..pipeline.options import MatcherOptions
from .common import user_errors
from .data import feature_weights_option, texture_folder, texture_options


@click.command("train")
@click.option("--data", "train_dirs", required=True, multiple=True, type=click.Path(file_okay=False),
              help="Training cache folder (built with --generate, or by `imp data synthetic`); "
                   "repeat to train on several caches at once.")
@click.option("--val", "val_dir", type=click.Path(file_okay=False), default=None,
              help="Validation cache folder: precision / recall per block are logged.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Run folder: checkpoint.pt (resumable), model.pt (weights), log.jsonl.")
@click.option("--generate", type=int, default=0, show_default=True,
              help="Build this many synthetic training pairs into --data first (existing shards are kept).")
@click.option("--generate-val", type=int, default=0, show_default=True,
              help="Build this many validation pairs into --val first.")
@texture_options
@click.option("--workers", type=int, default=1, show_default=True, help="Processes for building data.")
@click.option("--features", type=click.Choice(EXTRACTORS), default=MatcherOptions.features, show_default=True,
              help="Feature type the matcher is trained for.")
@feature_weights_option
@click.option("--steps", type=int, default=6000, show_default=True)
@click.option("--batch-size", type=int, default=4, show_default=True)
@click.option("--keypoints", "num_keypoints", type=int, default=512, show_default=True,
              help="Keypoints per image in a training sample.")
@click.option("--blocks", "num_blocks", type=int, default=6, show_default=True, help="Iterative blocks T.")
@click.option("--lr", type=float, default=3e-4, show_default=True)
@click.option("--warmup", "warmup_steps", type=int, default=200, show_default=True, help="Steps of linear warm-up.")
@click.option("--decay-start", type=float, default=0.7, show_default=True,
              help="Fraction of the steps after which the rate decays (cosine) to a tenth.")
@click.option("--init", "init_weights", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Start from these matcher weights (fine-tuning); the network is theirs, --blocks is ignored.")
@click.option("--no-pose-loss", is_flag=True, help="Assignment loss only (the ablation).")
@click.option("--group-by-size", is_flag=True,
              help="Batch pairs of similar keypoint counts, so samples are not cut to the smallest pair.")
@click.option("--crop", "crop_probability", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Fraction of training pairs whose views are cropped to random windows, so the overlap "
                   "moves around the images (breaks a position prior of synthetic cameras).")
@click.option("--crop-min", "crop_min_fraction", type=click.FloatRange(0, 1, min_open=True), default=0.6,
              show_default=True, help="Smallest crop window, as a fraction of the image side.")
@click.option("--device", default="auto", show_default=True, help="cpu, cuda or auto.")
@click.option("--threads", type=int, default=None, help="CPU threads for torch.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--val-every", type=int, default=500, show_default=True)
@user_errors
def train_command(train_dirs, val_dir, out_dir, generate, generate_val, textures, procedural, workers, features, feature_weights,
                  steps, batch_size, num_keypoints, num_blocks, lr, warmup_steps, decay_start, init_weights,
                  no_pose_loss, group_by_size, crop_probability, crop_min_fraction, device, threads, seed, val_every):
    """Train the IMP matcher. Rerun the same command to resume from the last checkpoint.

    \b
    Example (build 4000 synthetic pairs, then train):
      imp train --data cache/train --val cache/val --generate 4000 --generate-val 200 --out runs/imp
    Fine-tuning on two caches:
      imp train --data cache/train --data cache/wide --init weights/imp_rootsift.pt --out runs/ft --lr 1e-4
    The weights to ship are OUT/model.pt (copy to weights/imp_<features>.pt).
    For SuperPoint, give your own superpoint_v1.pth with --feature-weights.
    """
    from ..models.imp import IMPConfig
    from ..training.losses import LossWeights
    from ..training.run import run_training
    from ..training.trainer import TrainConfig

    cfg = TrainConfig(
        train_dir=train_dirs[0] if len(train_dirs) == 1 else list(train_dirs), val_dir=val_dir, out_dir=out_dir,
        steps=steps, batch_size=batch_size, num_keypoints=num_keypoints, lr=lr, warmup_steps=warmup_steps, decay_start=decay_start,
        init_weights=init_weights, seed=seed, device=device, threads=threads, val_every=val_every,
        loss=LossWeights(use_pose=not no_pose_loss), group_by_size=group_by_size,
        crop_probability=crop_probability, crop_min_fraction=crop_min_fraction,
        model=IMPConfig(features=features, num_blocks=num_blocks, descriptor_dim=extractor_class(features).descriptor_dim),
    )
    import torch

    from ..errors import ImpError
    from ..devices import resolve_device

    # Textures matter only when pairs are rendered; training on built caches needs none.
    folder = texture_folder(textures, procedural) if (generate or generate_val) else None
    try:
        path = run_training(cfg, generate=generate, generate_val=generate_val, workers=workers, texture_dir=folder,
                            feature_weights=feature_weights, log=lambda line: click.echo(line, err=True))
    except torch.OutOfMemoryError:
        # Memory grows with the batch and the square of the keypoint count (attention, Sinkhorn).
        raise ImpError(f"out of memory on {resolve_device(device)} at --batch-size {batch_size} --keypoints {num_keypoints}: lower "
                       "either; the same command resumes from the last checkpoint") from None
    click.echo(f"weights: {path}")
