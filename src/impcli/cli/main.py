"""The `imp` command: a click group with one module per command.

Adding a command takes one line at the bottom: `cli.add_command(<command>)`. Command modules
import only click (and `cli.common`) at module level and everything heavy (numpy, torch, the
library) inside their functions, so that `imp --version` and `imp --help` stay fast.
"""

from __future__ import annotations

import atexit
import gc
import warnings
from typing import TextIO

import click

from .. import __version__
from ..allocator import keep_freed_memory
from ..errors import ImpWarning
from .average import average_command
from .batch import batch
from .bench import bench
from .compare import compare_command
from .data import data
from .eval import eval_command
from .finetune import finetune_command
from .info import info
from .match import match
from .reconstruct import reconstruct_command
from .train import train_command
from .validate import validate_command
from .viz import viz

HELP = """Match local features between two images and estimate their two-view geometry
with IMP / EIMP (iterative matching and pose estimation, CVPR 2023).

\b
Examples:
  imp match a.jpg b.jpg                          summary of one pair
  imp match a.jpg b.jpg --K0 K.txt --K1 K.txt --out res.json
  imp viz res.json --iterations                  plot inliers and the per-block trace
  imp batch pairs.txt --images DIR --out OUT     many pairs, cached, resumable
  imp batch pairs.txt --images DIR --out OUT --colmap OUT/database.db
  imp reconstruct PHOTOS --out DIR               cameras and 3D points (pycolmap)
  imp eval SETDIR                                accuracy on pairs with ground truth
  imp eval --sfm SCENE                           reconstructions against true cameras
  imp compare eval.json --set S --methods A,B    is the AUC gap real? (paired bootstrap)
  imp data synthetic CACHE --textures PHOTOS     build a training cache of synthetic pairs
  imp train --data CACHE --out RUN --generate N  train the matcher on synthetic scenes
  imp validate RUN/model.pt --val CACHE          held-out accuracy of trained weights
  imp finetune PHOTOS --out MINE.pt              adapt the matcher to your own photos
  imp average A.pt B.pt --out SOUP.pt            weight average of fine-tunes of one model
  imp bench --threads 2                          matcher speed and memory, IMP vs EIMP
  imp info                                       versions, devices, weight files

Run 'imp COMMAND --help' for the options of a command. Errors are one line on
stderr and exit status 1; `imp batch` exits with 2 when some pairs failed.
"""


@click.group(help=HELP, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, "--version", "-V", prog_name="imp", message="%(prog)s (impcli) %(version)s")
def cli() -> None:
    # A command owns its process: freed tensors' memory is kept for reuse (allocator.py says why).
    keep_freed_memory()
    show_warnings_as_one_line()


def show_warnings_as_one_line() -> None:
    """ImpWarning (a request the library adjusted) as one line on stderr, `Warning: ...`, as
    errors are; every other warning as Python shows it."""
    if getattr(warnings.showwarning, "_impcli", False):
        return
    shown = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        if issubclass(category, ImpWarning):
            click.echo(f"Warning: {message}", err=True)
        else:
            shown(message, category, filename, lineno, file, line)

    show._impcli = True  # type: ignore[attr-defined]
    warnings.showwarning = show


cli.add_command(match)
cli.add_command(batch)
cli.add_command(reconstruct_command)
cli.add_command(viz)
cli.add_command(eval_command)
cli.add_command(compare_command)
cli.add_command(data)
cli.add_command(train_command)
cli.add_command(finetune_command)
cli.add_command(validate_command)
cli.add_command(average_command)
cli.add_command(bench)
cli.add_command(info)


def main() -> None:
    """The `imp` script and `python -m impcli`: `cli` in a process of its own.

    Such a process ends without the cyclic collector's last passes over everything torch
    created (`_end_without_final_collection`).
    """
    atexit.register(_end_without_final_collection)
    cli(prog_name="imp")


def _end_without_final_collection() -> None:
    """Collect the garbage once more (its finalizers run), then freeze what is left.

    At interpreter shutdown the collector passes over every tracked object again, after the
    exit handlers: with torch imported that is about 180,000 objects, and a bare `import torch`
    took 0.45 s to exit against 0.2 s this way (0.13 s with nothing collected first; AMD, 2
    cores). What is left is reachable: module teardown still releases it by reference counting,
    and what sits in cycles goes with the process.
    """
    gc.collect()
    gc.freeze()
