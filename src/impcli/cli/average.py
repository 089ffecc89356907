"""`imp average A.pt B.pt ... --out SOUP.pt`: the uniform weight average of fine-tunes of one model."""

from __future__ import annotations

import click

from .common import user_errors


@click.command("average")
@click.argument("weights", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="Where to write the averaged weights.")
@click.option("--allow-different-init", is_flag=True,
              help="Average runs even if their records name different starting weights.")
@user_errors
def average_command(weights: tuple[str, ...], out: str, allow_different_init: bool) -> None:
    """Average the weights of two or more fine-tunes of one model ("model soup").

    The files must describe the same network and, unless --allow-different-init, record the
    same starting weights (runs from different starts share no basin of the loss).

    \b
    Example:
      imp average runs/a/model.pt runs/b/model.pt --out runs/soup.pt
    """
    from pathlib import Path

    from ..models.imp import save_model
    from ..training.average import average_models

    model, meta = average_models(list(weights), allow_different_init)
    save_model(model, Path(out), meta)
    click.echo(f"wrote {out}: the average of {len(weights)} files")
